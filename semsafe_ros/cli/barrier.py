"""`semsafe barrier`: evaluate the composite safety barrier h_s at one position."""


def add_parser(sub):
    p = sub.add_parser('barrier', help='evaluate the safety barrier h_s (value, gradient, '
                                       'Hessian, certified bounds) at a position',
                       description='Load a Gaussian map PLY, build the certified-culling index '
                                   'and evaluate h_s at --at. Kappa comes from the map\'s '
                                   'kappa field when present, else 1. time_ms is the query '
                                   'alone (not the load or the index build).')
    p.add_argument('--map', required=True, help='3DGS PLY file')
    p.add_argument('--at', required=True, help='query position X,Y,Z (scene units)')
    p.add_argument('--epsilon', type=float, default=0.1, help='AV@R level eps (default 0.1)')
    p.add_argument('--beta', type=float, default=None,
                   help='soft-min sharpness (default: log(M) / margin, see docs/safety.md)')
    p.add_argument('--margin', type=float, default=0.02,
                   help='tolerated soft-min conservatism when beta is derived (default 0.02)')
    p.add_argument('--robot-radius', type=float, default=0.05, help='robot radius (default 0.05)')
    p.add_argument('--opacity-min', type=float, default=0.1,
                   help='Gaussians below this opacity are ignored (default 0.1)')
    p.add_argument('--tolerance', type=float, default=1e-4,
                   help='certified interval width (default 1e-4)')
    p.add_argument('--exact', action='store_true', help='evaluate every Gaussian')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def parse_point(text: str):
    try:
        vals = [float(v) for v in text.split(',')]
    except ValueError:
        raise ValueError(f'--at must be X,Y,Z (three numbers), got {text!r}') from None
    if len(vals) != 3:
        raise ValueError(f'--at must be X,Y,Z (three numbers), got {text!r}')
    return vals


def run(args):
    import time
    import pathlib

    from semsafe_ros.map import read_ply
    from semsafe_ros.safety import BarrierParams, SafetyBarrier

    p = parse_point(args.at)
    if not pathlib.Path(args.map).exists():
        raise FileNotFoundError(f'map file not found: {args.map}')
    params = BarrierParams(epsilon=args.epsilon, beta=args.beta, robot_radius=args.robot_radius,
                           opacity_min=args.opacity_min, tolerance=args.tolerance,
                           margin=args.margin)
    bar = SafetyBarrier(read_ply(args.map), params)
    bar.evaluate(p, exact=args.exact)  # warm-up: first-call allocations are not the query
    t0 = time.perf_counter()
    v = bar.evaluate(p, exact=args.exact)
    time_ms = (time.perf_counter() - t0) * 1e3
    out = v.to_dict()
    out['time_ms'] = time_ms
    if args.json:
        from semsafe_ros.cli import strict_json
        print(strict_json(out))
    else:
        print(f'h_s        {v.h_s:.8g}   certified [{v.bound_low:.8g}, {v.bound_high:.8g}]')
        print(f'min rho    {v.min_rho:.6g}   beta {v.beta:.4g}')
        print(f'grad       {" ".join(f"{x:.6g}" for x in v.grad)}')
        for row in v.hessian:
            print(f'hessian    {" ".join(f"{x:.6g}" for x in row)}')
        print(f'evaluated  {v.evaluated} of {v.total} Gaussians in {time_ms:.3f} ms')
    return 0
