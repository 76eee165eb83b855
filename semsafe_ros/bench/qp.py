"""`semsafe bench qp`: one CBF-QP step (row assembly + piqp + check) and A* planning.

QP: for each dynamics model, barrier states (h, grad, Hessian) are taken from
the real splat ``plant.ply`` (SafetyBarrier at random points 0.05-0.6 units
from the plant, computed beforehand so barrier time is excluded), with random
states and references; each sample is one ``CbfQpController.step`` on the
same (reused) piqp workspace, with and without the perception row.
Reported: median and p99 of the whole step and of piqp's update + solve,
iterations, and how often the safety row was active or the step fell back.

A*: the plant projected onto a 200 x 200 occupancy grid (0.02 units/cell,
height band |z| <= 0.1, inflation 0.1), random free start/goal pairs; median
and p99 plan time (A* + smoothing) for the optimal (weight 1) and the default
weighted (1.5) heuristic, plus the full grid build and an incremental update
(+1 % Gaussians).

``--crossings N``: N random closed-loop crossings of the plant per model
through ``semsafe simulate``'s setup (start on a ~1-unit circle, goal on the
far side, 1000 steps): min_h_s and whether the goal was reached.
"""
import argparse

from semsafe_ros.bench.common import machine


def add_parser(sub):
    p = sub.add_parser('qp', help='benchmark one CBF-QP step and A* planning',
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--samples', type=int, default=3000, help='QP steps per model and mode (default 3000)')
    p.add_argument('--plans', type=int, default=40, help='A* queries per heuristic weight (default 40)')
    p.add_argument('--map', default=None, help='splat (default: shared plant.ply)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--crossings', type=int, default=0,
                   help='also run N random closed-loop crossings of the plant per model through '
                        '`semsafe simulate` (min_h_s, goal progress; default 0: skip)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def _stats(ms):
    import numpy as np
    ms = np.asarray(ms, float)
    return {'median_ms': float(np.median(ms)), 'p99_ms': float(np.percentile(ms, 99)),
            'mean_ms': float(ms.mean())}


def bench_qp(gmap, samples: int, seed: int) -> list:
    import numpy as np
    import piqp

    from semsafe_ros.control.cbf_qp import SOLVED, CbfQpController, QpParams
    from semsafe_ros.control.dynamics import Ackermann, DoubleIntegrator, Unicycle
    from semsafe_ros.safety import BarrierParams, SafetyBarrier

    rng = np.random.default_rng(seed)
    barrier = SafetyBarrier(gmap, BarrierParams())
    # Points around the plant: random directions, 0.05..0.6 beyond its bounding sphere's core.
    d = rng.normal(size=(samples, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = d * rng.uniform(0.3, 0.9, (samples, 1)) * np.array([0.6, 1.0, 0.6])
    bv = barrier.evaluate_batch(P)
    states = [(float(bv['bound_low'][k]), bv['grad'][k], bv['hessian'][k]) for k in range(samples)]
    rows = []
    for dyn in (DoubleIntegrator(), Unicycle(v_min=-0.2), Ackermann()):
        for perception in (False, True):
            ctl = CbfQpController(dyn, QpParams())
            step, solve, iters, active, fallback = [], [], [], 0, 0
            for k in range(samples):
                if isinstance(dyn, DoubleIntegrator):
                    x = np.r_[P[k], rng.uniform(-0.5, 0.5, 3)]
                    u_ref = rng.uniform(-2, 2, 3)
                elif isinstance(dyn, Unicycle):
                    x = np.r_[P[k, :2], rng.uniform(-np.pi, np.pi)]
                    u_ref = np.r_[rng.uniform(0, 0.5), rng.uniform(-1.5, 1.5)]
                else:
                    x = np.r_[P[k, :2], rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.8)]
                    u_ref = np.r_[rng.uniform(-1, 1), rng.uniform(-0.4, 0.4)]
                per = (rng.uniform(-0.2, 0.2), rng.normal(size=4)) if perception else None
                r = ctl.step(x, u_ref, states[k], per)
                step.append(r.step_ms)
                if r.solve_ms > 0:
                    solve.append(r.solve_ms)
                    iters.append(r.iterations)
                active += 'safety' in r.active
                fallback += r.status != SOLVED
            rows.append({'dynamics': dyn.name, 'perception_row': perception, 'samples': samples,
                         'step': _stats(step), 'piqp_update_solve': _stats(solve),
                         'iterations_median': float(np.median(iters)),
                         'safety_active_frac': active / samples, 'fallback_frac': fallback / samples})
    rows.append({'piqp': piqp.__version__})
    return rows


def bench_astar(gmap, plans: int, seed: int) -> dict:
    import time

    import numpy as np

    from semsafe_ros.control.planner import AStarPlanner, GridParams, OccupancyGrid

    rng = np.random.default_rng(seed)
    params = GridParams(resolution=0.02, z_min=-0.1, z_max=0.1, robot_radius=0.05, inflation_margin=0.05)
    bounds = (-2.0, -2.0, 2.0, 2.0)
    OccupancyGrid.from_map(gmap.subset(np.arange(min(len(gmap), 1000))), params, bounds)  # warm up
    t = time.perf_counter()
    grid = OccupancyGrid.from_map(gmap, params, bounds)
    build_ms = (time.perf_counter() - t) * 1e3
    n_add = max(1, len(gmap) // 100)
    idx = rng.choice(len(gmap), n_add)
    t = time.perf_counter()
    grid.add(gmap.means[idx] + rng.normal(scale=0.05, size=(n_add, 3)), gmap.opacity[idx])
    update_ms = (time.perf_counter() - t) * 1e3
    out = {'grid': [grid.nx, grid.ny], 'blocked_cells': int(grid.blocked.sum()),
           'build_ms': build_ms, f'incremental_add_{n_add}_ms': update_ms}
    pairs = []
    while len(pairs) < plans:
        a = rng.uniform(0, 2 * np.pi)
        s = 1.8 * np.array([np.cos(a), np.sin(a)])
        g = -s + rng.uniform(-0.5, 0.5, 2)
        if grid.is_free(s) and grid.is_free(g):
            pairs.append((s, g))
    for w in (1.0, 1.5):
        planner = AStarPlanner(grid, heuristic_weight=w)
        ms, expanded, ok = [], [], 0
        for s, g in pairs:
            r = planner.plan(s, g)
            ms.append(r.plan_ms)
            expanded.append(r.expanded)
            ok += r.ok
        out[f'weight_{w}'] = {**_stats(ms), 'expanded_median': float(np.median(expanded)), 'found': ok,
                              'plans': len(pairs)}
    return out


def bench_crossings(map_path, n: int, seed: int, steps: int = 1000) -> list:
    """Random crossings: start on a ~1-unit circle around the plant, goal on the far side."""
    import numpy as np

    from semsafe_ros.cli import build_parser
    from semsafe_ros.cli.simulate import build
    from semsafe_ros.control.closed_loop import run_closed_loop
    from semsafe_ros.control.dynamics import DoubleIntegrator

    out = []
    for name in ('double-integrator', 'unicycle', 'ackermann'):
        rng = np.random.default_rng(seed)
        runs = []
        for _ in range(n):
            a = rng.uniform(0, 2 * np.pi)
            s = [np.cos(a), np.sin(a), rng.uniform(-0.2, 0.2)]
            g = [-np.cos(a) + rng.uniform(-0.2, 0.2), -np.sin(a) + rng.uniform(-0.2, 0.2), s[2]]
            args = build_parser().parse_args(
                ['simulate', '--dynamics', name, '--map', str(map_path), '--steps', str(steps),
                 '--start=' + ','.join(map(str, s)), '--goal=' + ','.join(map(str, g))])
            gmap, barrier, dyn, ctl, nominal, x0, goal = build(args)
            log = run_closed_loop(dyn, ctl, barrier.evaluate, nominal, x0, goal, args.steps, args.dt)
            m = log.metrics(planar=not isinstance(dyn, DoubleIntegrator))
            runs.append({k: m[k] for k in ('min_h_s', 'goal_progress', 'qp_failures', 'steps', 'reached_goal')})
        out.append({'dynamics': name, 'runs': runs,
                    'min_h_s': min(r['min_h_s'] for r in runs),
                    'reached': sum(r['reached_goal'] for r in runs)})
    return out


def run(args):
    import json

    from semsafe_ros.bench.barrier import default_splat
    from semsafe_ros.map import read_ply

    if args.samples < 1 or args.plans < 1:
        raise ValueError('--samples and --plans must be >= 1')
    map_path = args.map or default_splat()
    gmap = read_ply(map_path)
    res = {'machine': machine(), 'map_gaussians': len(gmap), 'qp': bench_qp(gmap, args.samples, args.seed),
           'astar': bench_astar(gmap, args.plans, args.seed)}
    if args.crossings > 0:
        res['crossings'] = bench_crossings(map_path, args.crossings, args.seed)
    if args.json:
        print(json.dumps(res))
        return 0
    m = res['machine']
    print(f"machine: {m['cpu']}, {m['cores']} cores, load {m['loadavg_1min']}; map {res['map_gaussians']} Gaussians")
    print(f"{'dynamics':>18} {'perc':>5} {'step med':>9} {'step p99':>9} {'piqp med':>9} {'iters':>6} "
          f"{'active':>7} {'fallbk':>7}   [ms]")
    for r in res['qp']:
        if 'dynamics' not in r:
            continue
        print(f"{r['dynamics']:>18} {str(r['perception_row']):>5} {r['step']['median_ms']:9.3f} "
              f"{r['step']['p99_ms']:9.3f} {r['piqp_update_solve']['median_ms']:9.3f} "
              f"{r['iterations_median']:6.0f} {r['safety_active_frac']:7.2f} {r['fallback_frac']:7.2f}")
    a = res['astar']
    print(f"A* grid {a['grid'][0]}x{a['grid'][1]}, {a['blocked_cells']} blocked; build {a['build_ms']:.1f} ms; "
          + ', '.join(f'{k} {v:.1f} ms' for k, v in a.items() if k.startswith('incremental')))
    for w in ('weight_1.0', 'weight_1.5'):
        r = a[w]
        print(f"  A* {w}: median {r['median_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, "
              f"expanded {r['expanded_median']:.0f}, found {r['found']}/{r['plans']}")
    for c in res.get('crossings', []):
        hs = ', '.join(f"{r['min_h_s']:.3f}" for r in c['runs'])
        print(f"  crossings {c['dynamics']}: min_h_s [{hs}], reached {c['reached']}/{len(c['runs'])}")
    return 0
