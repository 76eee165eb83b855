"""`semsafe bench perception`: time of one evaluation of I and its pose gradient.

For each scene, each target masked-set size (--masked) and each render
resolution (--resolutions), the mask radius is set (bisection on r_min, no
barrier term) so that the trajectory mask of the robot's default path (2 units
straight ahead) holds about that many Gaussians; then the median wall time of
``PerceptionUtility.evaluate`` over --repeats runs (after one warm-up), and its
process CPU time (all torch threads; less sensitive to a shared machine), for:

- ``value``: mask + I only;
- ``fd``: I and the smoothed central-difference gradient (the exact model's default;
  9 evaluations);
- ``autograd``: I and the pointwise gradient by autograd (the footprint model's default;
  1 evaluation + backward);

for each information model of --models: ``footprint`` (closed form per Gaussian,
render/footprint.py, the default) and ``exact`` (the pair renderer). Keys are
``<model>_<mode>_ms`` (wall) and ``<model>_<mode>_cpu_ms``.

The footprint rows are cold: the model's reuse of the last view's occlusion factors
(``FootprintParams.reuse_px``) is cleared before every timed run, so each one builds its
occlusion buffer. ``footprint_<mode>_reuse_ms`` / ``_reuse_cpu_ms`` time the next
evaluation after the cold one, at a pose 0.25 px away (yaw + 0.25 / fx) along the same
nominal path (the path of the cold pose, as a controller following one plan), which
reuses them: the cost in a control loop whose camera moves less than ``reuse_px``
between evaluations (mask included, as in every row).

``--agreement N`` instead compares the two models (perception/agreement.py) over N
random poses around each scene's masked set: I ratio, rank correlation across poses,
gradient cosine against the exact model's FD gradient, per-Gaussian trace agreement
(``--gradient-poses K``: gradients at the first K poses, default N // 3), and what reusing
the occlusion factors costs: |I change| and gradient cosine, reused vs fresh, after a
0.45 px camera move (``reuse_*`` keys).

Scenes: ``plant`` (the real splat, 113,648 Gaussians, robot 1.2 units from it,
looking at it) and ``room`` (synthetic ICL-like room of --room-size surface
Gaussians, robot inside looking along the room). Every row also reports how
many Gaussians the view set rendered (masked ones in view plus those sharing
their pixels) and the machine.
"""
import argparse


def add_parser(sub):
    p = sub.add_parser('perception', help='benchmark the information utility I and its pose gradient',
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--map', default=None, help='splat for the plant scene (default: shared plant.ply)')
    p.add_argument('--scenes', default='plant,room', help='comma-separated: plant, room')
    p.add_argument('--room-size', type=int, default=300_000,
                   help='Gaussians in the synthetic room (default 300000)')
    p.add_argument('--masked', default='5000,20000,50000',
                   help='target masked-set sizes (default 5000,20000,50000)')
    p.add_argument('--resolutions', default='80x60,160x120', help='WxH list (default 80x60,160x120)')
    p.add_argument('--models', default='footprint,exact', help='footprint, exact')
    p.add_argument('--modes', default='value,fd,autograd', help='value, fd, autograd')
    p.add_argument('--agreement', type=int, default=0, metavar='N',
                   help='compare the models over N random poses per row instead of timing')
    p.add_argument('--gradient-poses', type=int, default=None, metavar='K',
                   help='with --agreement: compare gradients at the first K poses '
                        '(default N // 3, at least 1)')
    p.add_argument('--repeats', type=int, default=3, help='timed runs per row (default 3)')
    p.add_argument('--profile', action='store_true',
                   help='footprint rows: also where the CPU time of the cold runs goes (cProfile '
                        'with a process-time clock: ms per evaluation of the main functions)')
    p.add_argument('--with-info', action='store_true',
                   help='give every Gaussian accumulated information, as a map built online '
                        'carries (rank one, 1e4 1/m^2 along the ray from the bench camera), so '
                        'that each evaluation also inverts the masked prior H_i + reg I')
    p.add_argument('--threads', type=int, default=None, help='torch threads (default torch\'s)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def _scenes(args):
    import numpy as np
    from semsafe_ros.bench.barrier import default_splat
    from semsafe_ros.map import read_ply
    from semsafe_ros.render.synthetic import room_map
    out = []
    names = [s.strip() for s in args.scenes.split(',') if s.strip()]
    for name in names:
        if name == 'plant':
            g = read_ply(args.map or default_splat())
            c = 0.5 * np.add(*g.bounds())
            out.append(('plant', g, np.array([c[0] - 1.2, c[1], c[2], 0.0])))
        elif name == 'room':
            g = room_map(args.room_size)
            out.append((f'room{args.room_size // 1000}k', g, np.array([0.5, 2.0, 1.2, 0.0])))
        else:
            raise ValueError(f'unknown scene {name!r} (plant, room)')
    if getattr(args, 'with_info', False):
        for _, g, pose in out:
            d = g.means - pose[:3]
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
            g.info = 1e4 * d[:, :, None] * d[:, None, :]
            g.invalidate()
    return out


def _radius_for(gmap, pose, target, path_length=2.0):
    """r_min (beta_1 = 0) whose mask of the default path holds about ``target`` Gaussians."""
    import numpy as np
    from semsafe_ros.perception import MaskParams, TrajectoryMask, straight_path
    obst = gmap.means[gmap.opacity_mask(0.1)]
    lo, hi = 1e-3, float(np.linalg.norm(np.subtract(*gmap.bounds()))) + path_length
    tm = TrajectoryMask(obst, MaskParams(r_min=hi, beta_1=0.0, spacing=0.0))
    for _ in range(40):
        r = 0.5 * (lo + hi)
        tm.params = MaskParams(r_min=r, beta_1=0.0, spacing=min(0.5 * r, 0.15))
        n = len(tm(straight_path(pose[:3], pose[3], path_length, tm.params.spacing)))
        if abs(n - target) <= 0.01 * target:
            break
        lo, hi = (r, hi) if n < target else (lo, r)
    return r, n


# where the time of one footprint evaluation goes: function -> what it stands for
_PROFILED = (('evaluate', 'utility.py', 'evaluate (all)'),
             ('masked', 'utility.py', 'mask'),
             ('buffer', 'footprint.py', 'buffer (all)'),
             ('_point_scatter', 'footprint.py', 'buffer point scatter'),
             ('_project', 'footprint.py', 'projection (buffer + masked)'),
             ('_occlusion_factors', 'footprint.py', 'occlusion factors K'),
             ('_samples', 'footprint.py', 'masked samples'),
             ('_entries', 'footprint.py', 'closed-form entries'),
             ('run_backward', '', 'backward'),
             # the compiled path (FootprintModel.utility_grad; the torch rows above read ~0)
             ('masked_prep', 'footprint_kernels.py', 'masked samples (compiled)'),
             ('point_scatter', 'footprint_kernels.py', 'buffer point scatter (compiled)'),
             ('utility_adjoint', 'footprint_kernels.py', 'entries + gradient (compiled)'))


def _profile_split(prof, runs):
    """{part: CPU ms per evaluation} (cumulative time of the functions in _PROFILED)."""
    import pstats
    st = pstats.Stats(prof).stats
    out = {}
    for fn, file, label in _PROFILED:   # cumulative time (recursion counted once)
        ct = sum(v[3] for (f, _, name), v in st.items() if name.endswith(fn) and f.endswith(file))
        out[label] = round(1e3 * ct / runs, 1)
    return out


def _reuse_error(gmap, poses, ids, params, move_px=0.45):
    """What reusing the occlusion factors (``FootprintParams.reuse_px``) costs in accuracy: at
    each pose the factors are built, then the camera moves by ``move_px`` pixels (a yaw of
    move_px / fx, or a sideways step of move_px z_min / fx) and I and its gradient with the
    reused factors are compared with a fresh evaluation there; ``reuse_fresh_change_median``:
    how much the fresh I itself changes over the same move (the point-sampled buffer's pixel
    ripple), the scale to read the reuse error against."""
    from dataclasses import replace

    import numpy as np

    from semsafe_ros.perception import PerceptionUtility
    from semsafe_ros.perception.pose import camera_to_world
    from semsafe_ros.render.footprint import FootprintParams
    fp = params.footprint or FootprintParams()
    reuse = PerceptionUtility(gmap, params=replace(params, footprint=replace(
        fp, reuse_px=max(fp.reuse_px, move_px + 0.05))))
    fresh = PerceptionUtility(gmap, params=replace(params, footprint=replace(fp, reuse_px=0.0)))
    fm = reuse.footprint_model()
    f = reuse.render_camera.fx
    rel, cos, ripple = [], [], []
    for pose in np.asarray(poses, dtype=np.float64):
        T = camera_to_world(pose, reuse.mount)
        z = (gmap.means[ids] - T[:3, 3]) @ T[:3, 2]
        z = z[z > params.near]
        if not len(z):
            continue
        side = np.array([-np.sin(pose[3]), np.cos(pose[3]), 0.0, 0.0])
        for step in (np.array([0.0, 0.0, 0.0, move_px / f]), side * move_px * z.min() / f):
            fm.clear_reuse()
            i0 = reuse.evaluate(pose, ids=ids).info
            if i0 <= 1e-9:   # nothing of the mask seen (fully occluded): no relative error
                continue
            n0 = fm.reused
            a = reuse.evaluate(pose + step, ids=ids)
            b = fresh.evaluate(pose + step, ids=ids)
            if fm.reused == n0 or b.info <= 1e-9:
                continue
            rel.append(abs(a.info / b.info - 1.0))
            ripple.append(abs(b.info / i0 - 1.0))
            na, nb = np.linalg.norm(a.grad_pose), np.linalg.norm(b.grad_pose)
            if na > 0 and nb > 0:
                cos.append(float(a.grad_pose @ b.grad_pose / (na * nb)))
    nan = float('nan')
    return {'reuse_move_px': move_px, 'reuse_moves': len(rel),
            'reuse_rel_error_median': float(np.median(rel)) if rel else nan,
            'reuse_rel_error_max': float(np.max(rel)) if rel else nan,
            'reuse_grad_cosine_min': float(np.min(cos)) if cos else nan,
            'reuse_grad_cosine_median': float(np.median(cos)) if cos else nan,
            'reuse_fresh_change_median': float(np.median(ripple)) if ripple else nan}


def run(args):
    import json
    import time

    import numpy as np
    import torch

    from semsafe_ros.bench.common import machine
    from semsafe_ros.cli import parse_size
    from semsafe_ros.perception import MaskParams, PerceptionParams, PerceptionUtility
    from semsafe_ros.render.splat import default_device
    if args.threads:
        torch.set_num_threads(args.threads)
    info = dict(machine(), torch=torch.__version__, threads=torch.get_num_threads(),
                device=str(default_device()))
    if not args.json:
        print(f'machine: {info}', flush=True)
    modes = [m.strip() for m in args.modes.split(',') if m.strip()]
    for m in modes:
        if m not in ('value', 'fd', 'autograd'):
            raise ValueError(f'unknown mode {m!r} (value, fd, autograd)')
    models = [m.strip() for m in args.models.split(',') if m.strip()]
    for m in models:
        if m not in ('footprint', 'exact'):
            raise ValueError(f'unknown model {m!r} (footprint, exact)')
    columns = [(model, mode) for model in models for mode in modes]
    targets = [int(v) for v in args.masked.split(',')]
    rows = []
    for name, gmap, pose in _scenes(args):
        for target in targets:
            r, _ = _radius_for(gmap, pose, target)
            mask = MaskParams(r_min=r, beta_1=0.0, spacing=min(0.5 * r, 0.15))
            for res in args.resolutions.split(','):
                w, h = parse_size(res, '--resolutions')
                row = {'scene': name, 'gaussians': len(gmap), 'target_masked': target,
                       'r_min': r, 'resolution': f'{w}x{h}', 'with_info': bool(args.with_info)}
                if args.agreement:
                    from semsafe_ros.perception.agreement import compare_models, random_poses
                    util = PerceptionUtility(gmap, params=PerceptionParams(mask=mask))
                    ids = util.masked(util.nominal_path(pose))
                    centre = gmap.means[ids].mean(axis=0) if len(ids) else pose[:3]
                    t0 = time.perf_counter()
                    agr = compare_models(gmap, random_poses(centre, args.agreement, seed=0), ids,
                                         PerceptionParams(mask=mask, resolution=(w, h)),
                                         gradient_poses=(max(1, args.agreement // 3)
                                                         if args.gradient_poses is None
                                                         else args.gradient_poses))
                    row.update({k: v for k, v in agr.items()
                                if k not in ('info_footprint', 'info_exact')},
                               seconds=time.perf_counter() - t0)
                    row.update(_reuse_error(gmap, random_poses(centre, args.agreement, seed=0),
                                            ids, PerceptionParams(mask=mask, resolution=(w, h))))
                    rows.append(row)
                    if not args.json:
                        print(f"{name:>10} masked {agr['masked']:>6} {row['resolution']:>8} | "
                              f"ratio {agr['ratio_median']:.3f} (IQR {agr['ratio_iqr'][0]:.2f}-"
                              f"{agr['ratio_iqr'][1]:.2f}) rel.err {agr['rel_error_median']:.3f} "
                              f"spearman {agr['spearman']:.3f} grad cos "
                              f"{agr['grad_cosine_median']:.3f} (of {len(agr['grad_cosines'])}) "
                              f"trace spearman "
                              f"{agr['trace_spearman_median']:.3f} | reuse at "
                              f"{row['reuse_move_px']} px: |I rel. change| median "
                              f"{row['reuse_rel_error_median']:.3f} max "
                              f"{row['reuse_rel_error_max']:.3f} (fresh I itself "
                              f"{row['reuse_fresh_change_median']:.3f}), grad cos min "
                              f"{row['reuse_grad_cosine_min']:.3f}", flush=True)
                    continue
                for model, mode in columns:
                    params = PerceptionParams(mask=mask, resolution=(w, h), model=model,
                                              gradient='autograd' if mode == 'autograd' else 'fd')
                    util = PerceptionUtility(gmap, params=params)
                    grad = mode != 'value'
                    fm = util.footprint_model() if model == 'footprint' else None
                    v = util.evaluate(pose, gradient=grad)  # warm-up
                    times, cpu, rtimes, rcpu = [], [], [], []
                    near = pose + np.array([0.0, 0.0, 0.0, 0.25 / util.render_camera.fx])
                    prof = None
                    if args.profile and fm is not None:
                        import cProfile
                        prof = cProfile.Profile(time.process_time)
                    for _ in range(max(1, args.repeats)):
                        if fm is not None:
                            fm.clear_reuse()   # cold: build the occlusion buffer
                        t0, c0 = time.perf_counter(), time.process_time()
                        if prof is not None:
                            prof.enable()
                        v = util.evaluate(pose, gradient=grad)
                        if prof is not None:
                            prof.disable()
                        times.append(time.perf_counter() - t0)
                        cpu.append(time.process_time() - c0)
                        if fm is not None and fm.params.reuse_px > 0:
                            t0, c0 = time.perf_counter(), time.process_time()
                            util.evaluate(near, path=util.nominal_path(pose),
                                          gradient=grad)   # reuses the factors
                            rtimes.append(time.perf_counter() - t0)
                            rcpu.append(time.process_time() - c0)
                    key = f'{model}_{mode}'
                    row.update({'masked': v.masked, 'visible': v.visible,
                                f'{model}_rendered': v.rendered, f'{model}_info': v.info,
                                f'{key}_ms': 1e3 * float(np.median(times)),
                                f'{key}_cpu_ms': 1e3 * float(np.median(cpu))})
                    if rtimes:
                        row.update({f'{key}_reuse_ms': 1e3 * float(np.median(rtimes)),
                                    f'{key}_reuse_cpu_ms': 1e3 * float(np.median(rcpu))})
                    if prof is not None:
                        row[f'{key}_profile_cpu_ms'] = _profile_split(prof, max(1, args.repeats))
                        if not args.json:
                            print(f"  {name} {v.masked} {w}x{h} {key} cold, CPU ms per "
                                  f"evaluation: {row[f'{key}_profile_cpu_ms']}", flush=True)
                    if grad:
                        row[f'{key}_grad'] = [float(g) for g in v.grad_pose]
                rows.append(row)
                if not args.json:
                    ts = '  '.join(f"{mo}/{m} {row[f'{mo}_{m}_ms']:8.1f} ms "
                                   f"(cpu {row[f'{mo}_{m}_cpu_ms']:8.1f})"
                                   + (f" reuse {row[f'{mo}_{m}_reuse_ms']:6.1f} "
                                      f"({row[f'{mo}_{m}_reuse_cpu_ms']:6.1f})"
                                      if f'{mo}_{m}_reuse_ms' in row else '')
                                   for mo, m in columns)
                    rend = '/'.join(str(row.get(f'{mo}_rendered', '-')) for mo in models)
                    print(f"{name:>10} masked {row['masked']:>6} (visible {row['visible']:>6}, "
                          f"rendered {rend}) {row['resolution']:>8} | {ts}", flush=True)
    if args.json:
        print(json.dumps({'machine': info, 'rows': rows}))
    return 0
