"""`semsafe bench render`: the splat renderer and the Fisher information model.

Timings (median of --repeats runs, wall and process CPU time, torch threads as set):
for the real splat ``plant.ply`` (113,648 Gaussians, seen from 1.5 units), a random
--subset of it (the size of a masked set active perception renders), and a
synthetic ICL-like room of --room-size surface Gaussians (seen from inside,
everything in view is surface), at each --resolutions:
``render`` (colour, depth, silhouette; no gradient), ``info`` (per-Gaussian 3x3
Fisher blocks of the means, depth + colour), and at low resolution
``info_pose_grad`` (differentiable blocks, I = tr(H H_prior^-1), backward to the
pose: what active perception runs) and ``render_backward`` (render + backward to
all Gaussian parameters). ``pairs`` counts the composited (pixel, Gaussian) pairs,
``pairs_all`` also those behind the early-termination transmittance --t-min
(default 1e-4; --t-min 0 turns termination off).

Block approximation (--no-error skips it): on small scenes the exact full
``J^T Sigma^-1 J`` (from the exact sparse mean Jacobian) against the per-Gaussian
blocks: off-diagonal Frobenius fraction, utility error, and the relative error of
each Gaussian's posterior position-covariance trace under a prior
``P = f * median(tr H_i)/3 * I`` for f in --prior-factors.
"""
import argparse


def add_parser(sub):
    p = sub.add_parser('render', help='benchmark the splat renderer and the Fisher information blocks',
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--map', default=None, help='splat (default: shared plant.ply)')
    p.add_argument('--room-size', type=int, default=300_000,
                   help='Gaussians in the synthetic room (default 300000; 0 skips it)')
    p.add_argument('--subset', type=int, default=10_000,
                   help='also time a random subset of the plant this large (default 10000; 0 skips)')
    p.add_argument('--resolutions', default='80x60,160x120,640x480',
                   help='comma-separated WxH (default 80x60,160x120,640x480)')
    p.add_argument('--repeats', type=int, default=3, help='runs per measurement (default 3)')
    p.add_argument('--prior-factors', default='0.1,1,10',
                   help='prior strengths for the block-error study (default 0.1,1,10)')
    p.add_argument('--no-error', action='store_true', help='skip the block-approximation study')
    p.add_argument('--no-timings', action='store_true', help='only the block-approximation study')
    p.add_argument('--device', default=None, help='torch device (default cuda if present)')
    p.add_argument('--threads', type=int, default=None,
                   help='torch intra-op threads (default: torch\'s own; 1 is much faster when '
                        'other processes share the cores)')
    p.add_argument('--t-min', type=float, default=None,
                   help='early-termination transmittance (default: the renderer\'s, 1e-4; 0: off)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def _time(fn, repeats):
    import time
    import numpy as np
    fn()  # warm up (allocator, first-call overheads)
    wall, cpu = [], []
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {'wall_ms': 1e3 * float(np.median(wall)), 'cpu_ms': 1e3 * float(np.median(cpu))}, out


def _scenes(args):
    import numpy as np
    from semsafe_ros.bench.barrier import default_splat
    from semsafe_ros.map import read_ply
    from semsafe_ros.render import look_at
    from semsafe_ros.render.synthetic import room_map
    gmap = read_ply(args.map or default_splat())
    lo, hi = gmap.bounds()
    c = 0.5 * (lo + hi)
    T_plant = look_at(c + [0, 0, 1.5], c, up=[0, -1, 0])
    scenes = [('plant', gmap, T_plant)]
    if 0 < args.subset < len(gmap):  # the size of a masked set active perception renders
        keep = np.random.default_rng(0).choice(len(gmap), args.subset, replace=False)
        scenes.append((f'plant{args.subset // 1000}k', gmap.subset(np.sort(keep)), T_plant))
    if args.room_size > 0:
        room = room_map(args.room_size)
        scenes.append((f'room{args.room_size // 1000}k', room,
                       look_at([0.6, 0.5, 1.4], [4.0, 3.5, 0.9], up=[0, 0, 1])))
    return scenes


def bench_timings(args, device) -> list:
    import torch
    from semsafe_ros.cli import parse_size
    from semsafe_ros.render import PinholeCamera, map_tensors, render
    from semsafe_ros.render.information import information_utility, position_information
    from semsafe_ros.render.splat import T_MIN
    t_min = T_MIN if args.t_min is None else args.t_min

    rows = []
    for name, gmap, T in _scenes(args):
        ts = map_tensors(gmap, device)
        for res in args.resolutions.split(','):
            w, h = parse_size(res, '--resolutions')
            cam = PinholeCamera.primesense(w, h)

            def do_render():
                with torch.no_grad():
                    return render(**ts, camera=cam, cam_to_world=T, t_min=t_min)
            t_r, r = _time(do_render, args.repeats)
            t_i, _ = _time(lambda: position_information(ts, cam, T, t_min=t_min), args.repeats)
            with torch.no_grad():
                all_pairs = render(**ts, camera=cam, cam_to_world=T, t_min=0.0).num_pairs
            row = {'scene': name, 'gaussians': len(gmap), 'resolution': f'{w}x{h}', 't_min': t_min,
                   'in_view': int(r.ids.numel()), 'pairs': int(r.num_pairs), 'pairs_all': int(all_pairs),
                   'coverage': float((r.alpha > 0.5).float().mean()),
                   'render': t_r, 'info': t_i}
            if w * h <= 160 * 120:
                prior = torch.eye(3, device=device).expand(len(gmap), 3, 3) * 1e3

                def pose_grad():
                    pose = torch.as_tensor(T, dtype=torch.float32, device=device).requires_grad_(True)
                    H = position_information(ts, cam, pose, differentiable=True, t_min=t_min)
                    information_utility(H, prior).backward()
                    return pose.grad
                row['info_pose_grad'], _ = _time(pose_grad, args.repeats)

                def render_backward():
                    p = {k: v.clone().requires_grad_(True) for k, v in ts.items()}
                    out = render(**p, camera=cam, cam_to_world=T, t_min=t_min)
                    (out.depth.sum() + out.color.sum()).backward()
                    return p['means'].grad
                row['render_backward'], _ = _time(render_backward, args.repeats)
            rows.append(row)
            if not args.json:
                print(_fmt_timing(row), flush=True)
    return rows


def _fmt_timing(row):
    s = (f"{row['scene']:>10} {row['resolution']:>8} in_view {row['in_view']:>7} "
         f"pairs {row['pairs']:>9} (of {row['pairs_all']:>9}) cover {row['coverage']:.2f} | "
         f"render {row['render']['wall_ms']:8.1f} ms (cpu {row['render']['cpu_ms']:8.1f}) | "
         f"info {row['info']['wall_ms']:8.1f} ms")
    if 'info_pose_grad' in row:
        s += (f" | info+pose grad {row['info_pose_grad']['wall_ms']:8.1f} ms"
              f" | render+backward {row['render_backward']['wall_ms']:8.1f} ms")
    return s


def bench_block_error(args) -> list:
    import numpy as np
    import torch
    from semsafe_ros.bench.barrier import default_splat
    from semsafe_ros.map import read_ply
    from semsafe_ros.render import PinholeCamera, look_at, map_tensors
    from semsafe_ros.render.information import (SensorNoise, block_approximation_error,
                                                fisher_from_jacobian, mean_jacobian)
    from semsafe_ros.render.synthetic import plane_map

    f64 = torch.float64
    cases = []
    rng = np.random.default_rng(0)
    # a wall patch of surface-aligned Gaussians (3 cm grid) 2 m away, at three resolutions:
    # from ~1 Gaussian per pixel to ~10 pixels per Gaussian
    wall = plane_map([0, 0, 2.0], [1, 0, 0], [0, 1, 0], 0.6, 0.6, spacing=0.03, rng=rng)
    T_wall = look_at([0.15, 0.1, 0.0], [0, 0, 2.0], up=[0, -1, 0])
    for w, h in ((32, 24), (80, 60), (160, 120)):
        cases.append((f'wall 3cm grid, 2 m, {w}x{h}', wall, PinholeCamera.primesense(w, h), T_wall))
    # a crop of the real plant seen from close by
    plant = read_ply(args.map or default_splat())
    c = np.array([0.0, -0.15, 0.0])
    near = np.linalg.norm(plant.means - c, axis=1) < 0.06
    crop = plant.subset(near & plant.opacity_mask(0.1))
    T_plant = look_at(c + [0, 0, 0.5], c, up=[0, -1, 0])
    for w, h in ((40, 30), (80, 60)):
        cases.append((f'plant crop ({len(crop)} G), 0.5 units, {w}x{h}', crop,
                      PinholeCamera.primesense(w, h), T_plant))
    factors = [float(f) for f in args.prior_factors.split(',')]
    out = []
    for label, gmap, cam, T in cases:
        for nname, noise in (('rgbd', SensorNoise()), ('depth', SensorNoise(use_color=False)),
                             ('colour', SensorNoise(use_depth=False))):
            ts = map_tensors(gmap, 'cpu', f64)
            mj = mean_jacobian(ts, cam, T, noise)
            seen = np.unique(mj.gaussian.numpy())
            H = fisher_from_jacobian(mj, len(gmap), cam.num_pixels, noise)
            idx = (3 * seen[:, None] + np.arange(3)).ravel()
            Hs = H[idx][:, idx].toarray()
            tr = np.array([np.trace(Hs[3 * i:3 * i + 3, 3 * i:3 * i + 3]) for i in range(len(seen))])
            base = float(np.median(tr[tr > 0]) / 3) if (tr > 0).any() else 1.0
            for f in factors:
                e = block_approximation_error(Hs, f * base)
                e.update({'case': label, 'noise': nname, 'prior_factor': f, 'seen': int(len(seen)),
                          'pixels': cam.num_pixels})
                out.append(e)
                if not args.json:
                    print(f"{label:>38} {nname:>6} prior x{f:<5g} offdiag {e['offdiag_frobenius']:.3f} "
                          f"utility err {e['utility_error']:.1e} cov-trace err median "
                          f"{e['marginal_cov_trace_error_median']:+.3f} max "
                          f"{e['marginal_cov_trace_error_max']:.3f}", flush=True)
    return out


def run(args):
    import json
    import torch
    from semsafe_ros.bench.barrier import machine
    from semsafe_ros.render import default_device
    device = torch.device(args.device) if args.device else default_device()
    if args.threads:
        torch.set_num_threads(args.threads)
    info = dict(machine(), torch=torch.__version__, threads=torch.get_num_threads(), device=str(device))
    if not args.json:
        print(f'machine: {info}', flush=True)
    result = {'machine': info, 'timings': [] if args.no_timings else bench_timings(args, device)}
    if not args.no_error:
        result['block_error'] = bench_block_error(args)
    if args.json:
        print(json.dumps(result))
    return 0
