"""`semsafe info`: the trajectory-relevant information utility I, h_p and its pose gradient."""


def add_parser(sub):
    p = sub.add_parser(
        'info', help='information utility I, h_p = I - I_c and dh_p/d(x, y, z, yaw) at a pose',
        description='Evaluate the active-perception barrier (paper eq. 10-13) of a Gaussian map '
                    'for a robot pose: the Gaussians near the nominal path (mask), the Fisher '
                    'information a view from the robot camera would add to them, I, h_p and '
                    'the gradient w.r.t. (x, y, z, yaw). Without --path the nominal path is a '
                    'straight segment of --path-length (2 scene units) ahead along YAW.')
    p.add_argument('--map', required=True, help='3DGS PLY file (info_* fields used as H_prior)')
    p.add_argument('--pose', required=True, metavar='X,Y,Z,YAW',
                   help='robot base pose: position (scene units, world z up) and yaw [rad]')
    p.add_argument('--path', metavar='FILE.csv',
                   help='nominal path, one waypoint per line: x,y,z (or x,y at the pose height); '
                        'a header line is allowed')
    p.add_argument('--resolution', default='80x60', metavar='WxH',
                   help='render resolution of the information model (default 80x60)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--path-length', type=float, default=2.0,
                   help='length of the default straight path (default 2.0)')
    p.add_argument('--intrinsics', default='525,525,319.5,239.5', metavar='FX,FY,CX,CY',
                   help='sensor intrinsics at --sensor-size (default PrimeSense 525 at 640x480)')
    p.add_argument('--sensor-size', default='640x480', metavar='WxH',
                   help='image size the intrinsics refer to (default 640x480)')
    p.add_argument('--mount', default='0,0,0,0', metavar='X,Y,Z,TILT',
                   help='camera on the robot: position in the base frame and downward tilt [rad] '
                        '(default 0,0,0,0: at the base origin, looking along the heading)')
    p.add_argument('--info-threshold', type=float, default=None,
                   help='I_c (default the library default, 0.2: docs/perception.md)')
    p.add_argument('--model', choices=('footprint', 'exact'), default=None,
                   help='information model: footprint (closed form per Gaussian, fast; the '
                        'default) or exact (the pair renderer; docs/perception.md)')
    p.add_argument('--gradient', choices=('auto', 'fd', 'autograd'), default='auto',
                   help="auto (default): the model's own (footprint: autograd, exact: fd); "
                        'fd: central differences over a few pixels (smoothed); '
                        'autograd: pointwise derivative')
    p.add_argument('--r-min', type=float, default=0.3, help='mask radius far from hazards')
    p.add_argument('--beta1', type=float, default=0.5, help='extra mask radius at contact')
    p.add_argument('--beta2', type=float, default=2.0, help='decay of the extra radius')
    p.add_argument('--no-barrier', action='store_true',
                   help='skip the safety barrier: every mask ball gets the contact radius')
    p.set_defaults(func=run)
    return p


def parse_numbers(s: str, n: int, what: str):
    import math
    try:
        vals = [float(v) for v in str(s).split(',')]
    except ValueError:
        raise ValueError(f'{what} must be {n} comma-separated numbers, got {s!r}') from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ValueError(f'{what} must be {n} finite comma-separated numbers, got {s!r}')
    return vals


def read_path_csv(path: str, z_default: float):
    """(K, 3) waypoints from a CSV of x,y[,z] rows; non-numeric lines (a header) are skipped."""
    import os

    import numpy as np
    if not os.path.isfile(path):
        raise FileNotFoundError(f'path file not found: {path}')
    rows = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith('#'):
                continue
            cells = [c.strip() for c in line.split(',')]
            try:
                vals = [float(c) for c in cells]
            except ValueError:
                if not rows:
                    continue  # header
                raise ValueError(f'{path}:{lineno}: not a number in {line!r}') from None
            if len(vals) == 2:
                vals.append(z_default)
            if len(vals) < 3:
                raise ValueError(f'{path}:{lineno}: expected x,y[,z], got {line!r}')
            rows.append(vals[:3])
    if not rows:
        raise ValueError(f'{path}: no waypoints')
    P = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(P).all():
        raise ValueError(f'{path}: non-finite waypoints')
    return P


def run(args):
    import json
    import time

    from semsafe_ros.map import read_ply
    from semsafe_ros.perception import (CameraMount, MaskParams, PerceptionParams,
                                        PerceptionUtility)
    from semsafe_ros.render.camera import PinholeCamera

    pose = parse_numbers(args.pose, 4, '--pose')
    from semsafe_ros.cli import parse_size
    res = parse_size(args.resolution, '--resolution')
    sw, sh = parse_size(args.sensor_size, '--sensor-size')
    camera = PinholeCamera.from_intrinsics_string(args.intrinsics, sw, sh)
    mx, my, mz, tilt = parse_numbers(args.mount, 4, '--mount')
    gmap = read_ply(args.map)
    if len(gmap) == 0:
        raise ValueError(f'{args.map}: the map has no Gaussians')
    kw = {} if args.info_threshold is None else {'info_threshold': args.info_threshold}
    if args.model is not None:
        kw['model'] = args.model
    params = PerceptionParams(mask=MaskParams(r_min=args.r_min, beta_1=args.beta1,
                                              beta_2=args.beta2),
                              resolution=res, gradient=args.gradient,
                              path_length=args.path_length, **kw)
    min_rho = None
    if not args.no_barrier:
        from semsafe_ros.safety import BarrierParams, SafetyBarrier
        min_rho = SafetyBarrier(gmap, BarrierParams(opacity_min=params.opacity_min)).min_rho
    util = PerceptionUtility(gmap, camera=camera, mount=CameraMount((mx, my, mz), tilt),
                             params=params, min_rho_fn=min_rho)
    path = None if args.path is None else read_path_csv(args.path, pose[2])
    t0 = time.perf_counter()
    if path is None:
        path = util.nominal_path(pose)
    v = util.evaluate(pose, path=path)
    out = v.as_dict()
    out['time_ms'] = 1e3 * (time.perf_counter() - t0)  # mask (with min rho) + I + gradient
    out.update({'info_threshold': params.info_threshold, 'waypoints': int(len(path)),
                'resolution': f'{res[0]}x{res[1]}', 'gradient': params.gradient_mode,
                'model': params.model})
    if args.json:
        print(json.dumps(out))
    else:
        g = out['grad_pose']
        print(f"{'info':>12}: {out['info']:.6g}  (I_c = {params.info_threshold:g})")
        print(f"{'h_p':>12}: {out['h_p']:.6g}")
        print(f"{'grad_pose':>12}: d/dx {g[0]:.6g}  d/dy {g[1]:.6g}  d/dz {g[2]:.6g}  "
              f"d/dyaw {g[3]:.6g}")
        print(f"{'masked':>12}: {out['masked']} Gaussians ({out['visible']} in view, "
              f"{out['rendered']} rendered)")
        print(f"{'time_ms':>12}: {out['time_ms']:.1f}  ({out['resolution']}, {out['model']} model, "
              f"{out['gradient']} gradient)")
    return 0
