"""`semsafe bench barrier`: the safety barrier against the per-Gaussian baseline.

Maps of each size are built by tiling the real splat ``plant.ply`` with random
poses (yaw about the up axis, jittered positions on a grid), so the scale and
opacity statistics stay real. Queries run along a trajectory that weaves
between the plants. Reported per size: median (and p95 for the culled path)
time of exact numpy, exact torch, certified-culled value + gradient + Hessian
(the compiled single-query kernel by default, and the numpy path for comparison),
and the SAFER-Splat-style baseline (ellipsoid distances + one CBF row per
Gaussian + piqp), both as the safety table runs it (``baseline``: the exact active set,
the same answer from the rows it may violate) and as SAFER-Splat builds it
(``baseline full``: every row), plus index build and incremental update (+5 %) times.
"""
import argparse

from semsafe_ros.bench.common import machine

DEFAULT_SIZES = '100000,200000,300000,500000,1000000'


def add_parser(sub):
    p = sub.add_parser('barrier', help='benchmark the safety barrier (exact, torch, culled) '
                                       'against the per-Gaussian CBF baseline',
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--sizes', default=DEFAULT_SIZES,
                   help=f'comma-separated map sizes (default {DEFAULT_SIZES})')
    p.add_argument('--queries', type=int, default=200,
                   help='culled queries per size along the trajectory (default 200)')
    p.add_argument('--exact-queries', type=int, default=20,
                   help='queries for the exact numpy and torch paths (default 20)')
    p.add_argument('--baseline-queries', type=int, default=5,
                   help='queries for the per-Gaussian baseline (default 5; it is slow)')
    p.add_argument('--map', default=None, help='splat to tile (default: shared plant.ply)')
    p.add_argument('--seed', type=int, default=0, help='tiling and trajectory seed')
    p.add_argument('--device', default=None, help='torch device (default cuda if present)')
    p.add_argument('--torch-threads', type=int, default=1,
                   help='torch CPU threads (default 1: with other work on the cores, more '
                        'threads spin and slow down badly; 0 = torch default)')
    p.add_argument('--backend', default='auto', choices=('auto', 'numba', 'numpy'),
                   help='single-query culled path (BarrierParams.backend, default auto: numba '
                        'where it imports); the numpy path is timed alongside either way')
    p.add_argument('--json', action='store_true', help='print a JSON list, one object per size')
    p.add_argument('--avar-mc', action='store_true',
                   help='instead: print the AV@R linearisation vs Monte Carlo table')
    p.set_defaults(func=run)
    return p


def default_splat():
    import pathlib
    here = pathlib.Path(__file__).resolve()
    for up in here.parents:
        cand = up.parent / 'shared' / 'data' / 'splats' / 'plant.ply'
        if cand.exists():
            return cand
    raise FileNotFoundError('plant.ply not found next to the repository; pass --map')


def _yaw_matrices(yaw):
    import numpy as np
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def tile_map(base, size: int, seed: int = 0, spacing: float = 1.6):
    """A map of exactly ``size`` Gaussians: copies of ``base`` at random poses on a grid
    in the ground (x, z) plane (y is up in plant.ply); the last copy is a random subset."""
    import math
    import numpy as np
    from semsafe_ros.map.gaussians import GaussianMap, rotmat_to_quat
    rng = np.random.default_rng(seed)
    n = len(base)
    copies = math.ceil(size / n)
    cols = math.ceil(math.sqrt(copies))
    yaw = rng.uniform(0, 2 * np.pi, copies)
    Rs = _yaw_matrices(yaw)
    parts = []
    for k in range(copies):
        rows = np.arange(n) if (k + 1) * n <= size else np.sort(
            rng.choice(n, size - k * n, replace=False))
        sub = base.subset(rows)
        R = Rs[k]
        off = np.array([(k % cols) * spacing, 0.0, (k // cols) * spacing])
        off[[0, 2]] += rng.uniform(-0.15, 0.15, 2) * spacing
        sub.means = sub.means @ R.T + off
        sub.quats = rotmat_to_quat(np.einsum('ij,njk->nik', R, sub.rotations))
        sub.invalidate()
        parts.append(sub)
    out = parts[0]
    for part in parts[1:]:
        out = out.concatenate(part)
    assert len(out) == size
    return GaussianMap(**{a: getattr(out, a) for a in out.array_names()})


def trajectory(gmap, n: int, seed: int = 0, spacing: float = 1.6):
    """n positions along a path that weaves between the tiles at mid height."""
    import numpy as np
    lo, hi = gmap.bounds()
    rng = np.random.default_rng(seed + 1)
    s = np.linspace(0.0, 1.0, n)
    x = lo[0] - 0.2 + s * (hi[0] - lo[0] + 0.4)
    zc = 0.5 * (lo[2] + hi[2])
    z = zc + 0.5 * spacing * np.sin(2 * np.pi * s * max(1.0, (hi[0] - lo[0]) / spacing))
    y = 0.5 * (lo[1] + hi[1]) + 0.15 * np.sin(7 * np.pi * s + rng.uniform(0, np.pi))
    return np.stack([x, y, z], axis=1)


def _progress(msg: str, enabled: bool):
    import sys
    if enabled:
        sys.stderr.write('\r' + msg[:110].ljust(110))
        sys.stderr.flush()


def bench_size(base, size: int, args, show: bool) -> dict:
    import time
    import numpy as np
    from semsafe_ros.safety import BarrierParams, SafetyBarrier
    from semsafe_ros.safety.barrier_torch import TorchBarrier
    from semsafe_ros.safety.baseline import BaselineGains, PerGaussianCBF

    def timed(fn, reps):
        ts = []
        for i in range(reps):
            t0 = time.perf_counter()
            fn(i)
            ts.append((time.perf_counter() - t0) * 1e3)
        return np.array(ts)

    tag = f'size {size:>8}'
    _progress(f'{tag}: tiling', show)
    big = tile_map(base, int(size * 1.05), args.seed)
    gmap = big.subset(np.arange(size))
    P = trajectory(gmap, args.queries, args.seed)
    _progress(f'{tag}: index build', show)
    t0 = time.perf_counter()
    bar = SafetyBarrier(gmap, BarrierParams(backend=args.backend))
    build_ms = (time.perf_counter() - t0) * 1e3
    bar.evaluate(P[0])
    _progress(f'{tag}: culled queries', show)
    culled, culled_cpu = [], []
    for p in P:   # wall and thread CPU time: on a shared machine p95 wall is mostly preemption
        t0, c0 = time.perf_counter(), time.thread_time()
        bar.evaluate(p)
        culled_cpu.append((time.thread_time() - c0) * 1e3)
        culled.append((time.perf_counter() - t0) * 1e3)
    culled, culled_cpu = np.array(culled), np.array(culled_cpu)
    # the same queries through the numpy path (the one before the compiled kernel)
    if bar.backend == 'numpy':
        culled_np = culled
    else:
        _progress(f'{tag}: culled queries, numpy path', show)
        bar_np = SafetyBarrier(gmap, BarrierParams(backend='numpy'))
        culled_np = timed(lambda i: bar_np.evaluate(P[i]), len(P))
        del bar_np
    evaluated = [bar.evaluate(p).evaluated for p in P[:20]]
    kx = np.linspace(0, len(P) - 1, max(1, args.exact_queries)).astype(int)
    _progress(f'{tag}: exact numpy', show)
    exact = timed(lambda i: bar.evaluate(P[kx[i]], exact=True), len(kx))
    _progress(f'{tag}: exact torch', show)
    import torch
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    tb = TorchBarrier(bar, device=args.device)
    tb.evaluate(P[0])
    tb.synchronize()

    def torch_q(i):
        tb.evaluate(P[kx[i]])
        tb.synchronize()
    torch_t = timed(torch_q, len(kx))
    tb_device = tb.device
    del tb
    _progress(f'{tag}: per-Gaussian baseline', show)
    cbf = PerGaussianCBF(gmap, bar.params.robot_radius, bar.params.opacity_min)
    kb = np.linspace(0, len(P) - 1, max(1, args.baseline_queries)).astype(int)
    v = np.array([0.5, 0.0, 0.0])
    u_ref = np.array([1.0, 0.0, 0.0])
    base_t = timed(lambda i: cbf.filter(P[kb[i]], v, u_ref, BaselineGains()), len(kb))
    # The QP as SAFER-Splat builds it, a row for every Gaussian: what the issue-3 speed-up
    # target was set against; the exact active set above (cull=True, the safety table's) has
    # the same answer at a fraction of the cost.
    cbf.cull = False
    full_t = timed(lambda i: cbf.filter(P[kb[i]], v, u_ref, BaselineGains()), len(kb))
    del cbf
    total = bar.total
    _progress(f'{tag}: incremental update', show)
    t0 = time.perf_counter()
    bar.update(big)
    update_ms = (time.perf_counter() - t0) * 1e3
    out = {
        'size': size, 'exact_numpy_ms': float(np.median(exact)),
        'exact_torch_ms': float(np.median(torch_t)), 'culled_ms': float(np.median(culled)),
        'culled_p95_ms': float(np.percentile(culled, 95)), 'baseline_ms': float(np.median(base_t)),
        'culled_cpu_ms': float(np.median(culled_cpu)),
        'culled_numpy_ms': float(np.median(culled_np)), 'backend': bar.backend,
        'culled_cpu_p95_ms': float(np.percentile(culled_cpu, 95)),
        'index_build_ms': build_ms, 'index_update_ms': update_ms,
        'cores': machine()['cores'],
        'total_after_filter': total, 'evaluated_median': float(np.median(evaluated)),
        'beta': float(bar.params.beta_for(total)),
        'speedup_vs_baseline': float(np.median(base_t) / np.median(culled)),
        'baseline_full_ms': float(np.median(full_t)),
        'speedup_vs_full_baseline': float(np.median(full_t) / np.median(culled)),
        'queries': len(P), 'exact_queries': len(kx), 'baseline_queries': len(kb),
        'torch_device': str(tb_device), 'torch_threads': torch.get_num_threads(),
    }
    return out


def avar_table(ratios=(0.25, 0.5, 1, 2, 3, 5, 10, 20), eps: float = 0.1, samples: int = 400_000,
               seed: int = 0):
    """AV@R_eps of |p - X|, X ~ N(mu, Sigma), by Monte Carlo vs the linearised m - c_eps s.

    Two covariances with the same s along n: isotropic (s^2 I) and a disc
    facing p (s along n, 0.01 s across)."""
    import numpy as np
    from semsafe_ros.safety.avar import c_epsilon
    rng = np.random.default_rng(seed)
    c = c_epsilon(eps)
    rows = []
    s = 1.0
    for ratio in ratios:
        m = ratio * s
        row = {'m_over_s': ratio, 'linearised': m - c * s}
        for name, std in (('isotropic', np.array([s, s, s])),
                          ('disc', np.array([s, 0.01 * s, 0.01 * s]))):
            X = rng.normal(size=(samples, 3)) * std      # n = x axis, p at (m, 0, 0)
            d = np.linalg.norm(np.array([m, 0.0, 0.0]) - X, axis=1)
            var = np.quantile(d, eps)
            row[f'mc_{name}'] = float(d[d <= var].mean())
        rows.append(row)
    return rows


def run(args):
    import json
    import sys
    from semsafe_ros.map import read_ply

    if args.avar_mc:
        rows = avar_table()
        if args.json:
            print(json.dumps(rows))
        else:
            print(f'{"m/s":>6} {"linearised":>11} {"MC isotropic":>13} {"MC disc":>9}  (units of s)')
            for r in rows:
                print(f'{r["m_over_s"]:>6} {r["linearised"]:>11.3f} {r["mc_isotropic"]:>13.3f} '
                      f'{r["mc_disc"]:>9.3f}')
        return 0
    try:
        sizes = [int(float(s)) for s in args.sizes.split(',') if s.strip()]
    except ValueError:
        raise ValueError(f'--sizes must be comma-separated integers, got {args.sizes!r}') from None
    if not sizes or min(sizes) < 1:
        raise ValueError('--sizes needs at least one positive size')
    if args.queries < 1:
        raise ValueError('--queries must be >= 1')
    base = read_ply(args.map or default_splat())
    show = sys.stderr.isatty()
    results = []
    for size in sizes:
        results.append(bench_size(base, size, args, show))
    _progress('', show)
    if show:
        sys.stderr.write('\r')
    if args.json:
        print(json.dumps(results))
        return 0
    m = machine()
    print(f'machine: {m["cores"]} cores, {m["cpu"]}; queries {args.queries} culled, '
          f'{args.exact_queries} exact, {args.baseline_queries} baseline (medians, ms); torch '
          f'{results[0]["torch_device"]}, {results[0]["torch_threads"]} thread(s); culled '
          f'single query: {results[0]["backend"]}')
    cols = ['size', 'exact_numpy_ms', 'exact_torch_ms', 'culled_ms', 'culled_p95_ms',
            'culled_cpu_p95_ms', 'culled_numpy_ms', 'baseline_ms', 'baseline_full_ms', 'index_build_ms',
            'index_update_ms', 'evaluated_median', 'speedup_vs_baseline',
            'speedup_vs_full_baseline']
    heads = ['size', 'exact np', 'exact torch', 'culled', 'culled p95', 'cpu p95', 'culled np',
             'baseline', 'base. full', 'build', 'update +5%', 'evaluated', 'speedup', 'sp. full']
    print(' '.join(f'{h:>11}' for h in heads))
    for r in results:
        print(' '.join(f'{r[c]:>11.0f}' if c in ('size', 'evaluated_median')
                       else f'{r[c]:>11.3f}' for c in cols))
    return 0
