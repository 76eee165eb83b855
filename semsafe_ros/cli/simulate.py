"""`semsafe simulate`: closed loop on a known map: nominal controller -> CBF-QP -> dynamics."""


def _vec(text, n_min, n_max, name):
    try:
        vals = [float(t) for t in text.split(',')]
    except ValueError:
        raise ValueError(f'{name} must be comma-separated numbers, got {text!r}') from None
    if not n_min <= len(vals) <= n_max:
        raise ValueError(f'{name} needs {n_min}..{n_max} numbers, got {len(vals)} in {text!r}')
    if not all(v == v and abs(v) != float('inf') for v in vals):
        raise ValueError(f'{name} must be finite, got {text!r}')
    return vals


def add_parser(sub):
    p = sub.add_parser(
        'simulate', help='closed-loop CBF-QP simulation on a known Gaussian map',
        description='Drive a robot model from --start toward --goal on a known 3DGS map: a nominal '
                    'controller (PD to the goal for the double integrator; A* on the projected '
                    'occupancy grid + pure pursuit for the ground models) filtered by the CBF-QP '
                    'on the map\'s certified safety barrier. Ground models move in the plane at '
                    'the start\'s Z; the goal\'s Z is then ignored.')
    # Let "--start -1,0,0" parse: argparse would otherwise take "-1,0,0" for an option
    # ("--start=-1,0,0" always works).
    import re
    p._negative_number_matcher = re.compile(r'^-\.?\d[\d.,eE+-]*$')
    p.add_argument('--dynamics', required=True, choices=['double-integrator', 'unicycle', 'ackermann'])
    p.add_argument('--map', required=True, help='3DGS PLY file')
    p.add_argument('--start', required=True, help='X,Y,Z[,YAW] (yaw in rad, ground models)')
    p.add_argument('--goal', required=True, help='X,Y,Z')
    p.add_argument('--steps', type=int, default=1000, help='control periods (default 1000)')
    p.add_argument('--dt', type=float, default=0.02, help='control period [s] (default 0.02)')
    p.add_argument('--epsilon', type=float, default=0.1, help='AV@R level, c = 1 - epsilon (default 0.1)')
    p.add_argument('--beta', type=float, default=None,
                   help='soft-min sharpness (default: the barrier\'s rule log(M)/margin)')
    p.add_argument('--robot-radius', type=float, default=0.05, help='r_rob, scene units (default 0.05)')
    p.add_argument('--opacity-min', type=float, default=0.1, help='obstacle opacity threshold (default 0.1)')
    p.add_argument('--trajectory-out', help='write the executed trajectory as CSV')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    g = p.add_argument_group('controller and model (optional)')
    g.add_argument('--v-max', type=float, default=0.5, help='speed limit (default 0.5)')
    g.add_argument('--a-max', type=float, default=1.0, help='acceleration limit (default 1.0)')
    g.add_argument('--a-brake', type=float, default=2.0, help='Ackermann braking limit (default 2.0)')
    g.add_argument('--omega-max', type=float, default=1.5, help='unicycle turn-rate limit (default 1.5)')
    g.add_argument('--wheelbase', type=float, default=0.33, help='Ackermann wheelbase (default 0.33)')
    g.add_argument('--steer-max', type=float, default=0.45, help='Ackermann steering limit [rad] (default 0.45)')
    g.add_argument('--gamma', type=float, default=1.0, help='relative-degree-1 CBF gain (default 1.0)')
    g.add_argument('--k1', type=float, default=2.0, help='HOCBF gain k1 (default 2.0)')
    g.add_argument('--k2', type=float, default=2.0, help='HOCBF gain k2 (default 2.0)')
    g.add_argument('--curvature-budget', type=float, default=None,
                   help='HOCBF curvature budget kappa_bar, a speed-dependent standoff (default: 10 '
                        'for the double integrator, which PD drives along the splat\'s bumpy '
                        'surface; 0 for the A*-guided ground models)')
    g.add_argument('--grid-resolution', type=float, default=0.025, help='A* cell size (default 0.025)')
    g.add_argument('--z-band', type=float, default=0.2,
                   help='obstacles for A*: Gaussians within this height of the robot (default 0.2)')
    g.add_argument('--inflation-margin', type=float, default=0.1,
                   help='A* inflation beyond the robot radius (default 0.1)')
    g.add_argument('--goal-tolerance', type=float, default=0.05, help='goal radius (default 0.05)')
    p.set_defaults(func=run)
    return p


def _budget(args) -> float:
    if args.curvature_budget is not None:
        return args.curvature_budget
    return 10.0 if args.dynamics == 'double-integrator' else 0.0


def build(args):
    """Map, barrier, dynamics, controller and nominal controller from parsed arguments."""
    import math
    import pathlib

    import numpy as np

    from semsafe_ros.control.cbf_qp import CbfQpController, QpParams
    from semsafe_ros.control.closed_loop import GoalNominal
    from semsafe_ros.control.dynamics import make_dynamics
    from semsafe_ros.control.nominal import PDGoal, PurePursuit
    from semsafe_ros.control.planner import GridParams, OccupancyGrid, ReplanningPlanner
    from semsafe_ros.control.rows import RowGains
    from semsafe_ros.map import read_ply
    from semsafe_ros.safety import BarrierParams, SafetyBarrier

    if not pathlib.Path(args.map).exists():
        raise FileNotFoundError(f'map not found: {args.map}')
    if args.steps < 1 or not args.dt > 0:
        raise ValueError('--steps must be >= 1 and --dt > 0')
    start = _vec(args.start, 3, 4, '--start')
    goal = np.array(_vec(args.goal, 3, 3, '--goal'))
    yaw0 = start[3] if len(start) == 4 else None
    gmap = read_ply(args.map)
    barrier = SafetyBarrier(gmap, BarrierParams(epsilon=args.epsilon, beta=args.beta,
                                                robot_radius=args.robot_radius,
                                                opacity_min=args.opacity_min))
    name = args.dynamics
    z = start[2]
    if name == 'double-integrator':
        dyn = make_dynamics(name, a_max=args.a_max)
        x0 = np.array(start[:3] + [0.0, 0.0, 0.0])
    elif name == 'unicycle':
        dyn = make_dynamics(name, v_max=args.v_max, omega_max=args.omega_max, z=z)
    else:
        dyn = make_dynamics(name, wheelbase=args.wheelbase, v_max=args.v_max, a_max=args.a_max,
                            a_brake=args.a_brake, steer_max=args.steer_max, z=z)
    if name != 'double-integrator':
        if yaw0 is None:
            yaw0 = math.atan2(goal[1] - start[1], goal[0] - start[0])
        x0 = np.array(start[:2] + [yaw0] + ([0.0] if name == 'ackermann' else []))
    params = QpParams(gains=RowGains(gamma_s=args.gamma, k1=args.k1, k2=args.k2,
                                     curvature_budget=_budget(args)), dt=args.dt)
    ctl = CbfQpController(dyn, params)
    planner = None
    if name != 'double-integrator':
        gp = GridParams(resolution=args.grid_resolution, z_min=z - args.z_band, z_max=z + args.z_band,
                        opacity_min=args.opacity_min, robot_radius=args.robot_radius,
                        inflation_margin=args.inflation_margin)
        lo, hi = gmap.bounds() if len(gmap) else (np.zeros(3), np.zeros(3))
        pad = gp.padding
        bounds = (min(lo[0], start[0], goal[0]) - pad, min(lo[1], start[1], goal[1]) - pad,
                  max(hi[0], start[0], goal[0]) + pad, max(hi[1], start[1], goal[1]) + pad)
        planner = ReplanningPlanner(OccupancyGrid.from_map(gmap, gp, bounds))
    nominal = GoalNominal(dyn, goal, planner, pd=PDGoal(v_max=args.v_max),
                          pursuit=PurePursuit(v_des=args.v_max, goal_tolerance=args.goal_tolerance))
    return gmap, barrier, dyn, ctl, nominal, x0, goal


def run(args):
    import json
    import math

    import numpy as np

    from semsafe_ros.control.closed_loop import run_closed_loop
    from semsafe_ros.control.dynamics import DoubleIntegrator

    gmap, barrier, dyn, ctl, nominal, x0, goal = build(args)
    log = run_closed_loop(dyn, ctl, barrier.evaluate, nominal, x0, goal, args.steps, args.dt,
                          goal_tolerance=args.goal_tolerance)
    rho = barrier.min_rho(log.positions)
    out = log.metrics(planar=not isinstance(dyn, DoubleIntegrator))
    out = {'min_h_s': out.pop('min_h_s'), 'min_rho': float(np.min(rho)), **out}
    out['dynamics'] = dyn.name
    out['beta'] = float(barrier.beta)
    if nominal.planner is not None:
        out['replans'] = int(nominal.planner.replans)
        out['no_path_steps'] = int(nominal.no_path_steps)
    if args.trajectory_out:
        _write_csv(args.trajectory_out, dyn, log, rho)
    if args.json:
        # Strict JSON: NaN (nothing measured) and inf (no obstacle in the map) become null.
        print(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                          for k, v in out.items()}))
    else:
        for k, v in out.items():
            print(f'{k:>20}: {v}')
    return 0


def _write_csv(path, dyn, log, rho):
    import csv

    import numpy as np

    from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator

    m = dyn.m
    header = ['t', 'x', 'y', 'z', 'yaw', 'speed', 'h_s', 'min_rho'] + [f'u{j}' for j in range(m)] + \
             [f'u_ref{j}' for j in range(m)] + ['delta', 'status']
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(header)
        for k, x in enumerate(log.states):
            p = log.positions[k]
            if isinstance(dyn, DoubleIntegrator):
                yaw, speed = float('nan'), float(np.linalg.norm(x[3:6]))
            elif isinstance(dyn, Ackermann):
                yaw, speed = float(x[2]), float(x[3])
            else:
                yaw = float(x[2])
                speed = float(log.u[k, 0]) if k < log.steps else 0.0
            row = [k * log.dt, *p, yaw, speed, log.h_s[k], rho[k]]
            if k < log.steps:
                row += list(log.u[k]) + list(log.u_ref[k]) + [log.delta[k], log.status[k]]
            else:
                row += [''] * (2 * m + 1) + ['end']
            w.writerow([f'{v:.6g}' if isinstance(v, float) else v for v in row])
