"""`semsafe bench refine`: photometric refinement of the fused map (mapping/refine.py).

On data/icl_livingroom1: frames 0, stride, 2 stride, ... (``--frames`` of the
sequence) are mapped twice with the default fusion, once plain and once with a
refinement call every ``--every`` mapped frames (``--iters`` Adam iterations at
``--resolution`` against the last ``--window`` keyframes). Reported:

1. time per refinement call, mean loss per call before/after (over that call's window);
2. the loss of the final map over all mapped frames at the refinement resolution,
   plain vs refined;
3. held-out rendered depth (frames halfway between the mapped ones, rendered at
   640x480 by the shared renderer): median |error| over covered valid pixels and
   coverage (silhouette >= 0.5), plain vs refined;
4. accuracy of the means against an Open3D TSDF of the mapped frames, plain vs refined.
"""
import argparse


def add_parser(sub):
    p = sub.add_parser('refine', help='benchmark photometric map refinement on icl_livingroom1',
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--data', default=None, help='icl_livingroom1 folder (default: shared data)')
    p.add_argument('--frames', type=int, default=100, help='use the first N frames')
    p.add_argument('--stride', type=int, default=10, help='map every k-th of them')
    p.add_argument('--iters', type=int, default=20, help='Adam iterations per call')
    p.add_argument('--every', type=int, default=2, help='a call every k mapped frames')
    p.add_argument('--window', type=int, default=4, help='keyframes per call')
    p.add_argument('--resolution', default='160x120', help='refinement render size WxH')
    p.add_argument('--max-normal-step', type=float, default=None,
                   help='[m] per call along the splat normal (default: RefineParams, 0)')
    p.add_argument('--heldout-resolution', default='640x480',
                   help='held-out render size WxH (the metric is defined at full size)')
    p.add_argument('--threads', type=int, default=1, help='torch threads (0 = leave)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def run(args):
    import json
    import os
    import time

    import numpy as np
    import torch

    from semsafe_ros.bench.common import machine
    from semsafe_ros.cli import parse_size
    from semsafe_ros.mapping.evaluation import (heldout_depth_error, surface_accuracy,
                                                tsdf_reconstruction)
    from semsafe_ros.mapping.frames import Frame, RGBDSequence
    from semsafe_ros.mapping.fusion import FusionParams, map_sequence
    from semsafe_ros.mapping.refine import (RefineParams, make_keyframe, map_loss,
                                            map_sequence_refined)
    from semsafe_ros.render.camera import PinholeCamera
    from semsafe_ros.render.splat import default_device

    d = args.data or os.path.join(os.path.dirname(__file__), '..', '..', '..', 'shared', 'data',
                                  'icl_livingroom1')
    if not os.path.isdir(d):
        raise FileNotFoundError(f'icl_livingroom1 not found at {d!r} (use --data)')
    if args.stride < 2:
        raise ValueError('--stride must be >= 2 (held-out frames lie between mapped ones)')
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    rw, rh = parse_size(args.resolution, '--resolution')
    hw, hh = parse_size(args.heldout_resolution, '--heldout-resolution')
    seq = RGBDSequence(os.path.join(d, 'image/*.jpg'), os.path.join(d, 'depth/*.png'),
                       os.path.join(d, 'trajectory.log'), max_depth=6.0)
    cam = PinholeCamera.primesense()
    n = min(args.frames, len(seq))
    mapped = list(range(0, n, args.stride))
    held = [i + args.stride // 2 for i in mapped if i + args.stride // 2 < n]
    fp = FusionParams(information=False)  # H_i is untouched by refinement: leave it out here
    extra = {} if args.max_normal_step is None else {'max_normal_step': args.max_normal_step}
    rp = RefineParams(enabled=True, iterations=args.iters, every=args.every, window=args.window,
                      width=rw, height=rh, torch_threads=0, **extra)
    t0 = time.perf_counter()
    plain, st_plain = map_sequence(seq, cam, fp, args.stride, None, None, len(mapped))
    refined, st_ref, refiner = map_sequence_refined(seq, cam, fp, rp, args.stride, None, None,
                                                    len(mapped))
    g0, g1 = plain.map, refined.map
    dev = default_device()

    kfs = [make_keyframe(f.rgb, f.depth, cam, f.cam_to_world, rw, rh, i, dev)
           for i, f in ((i, seq.frame(i)) for i in mapped)]

    def kf_loss(g):
        loss, terms = map_loss(g, kfs, rp, dev)
        return {'loss': loss, **terms}

    hcam = cam.scaled(hw, hh)

    def held_frame(i):
        f = seq.frame(i)
        if (hw, hh) == (cam.width, cam.height):
            return Frame(i, None, f.depth, f.cam_to_world)  # depth is all the metric reads
        k = make_keyframe(f.rgb, f.depth, cam, f.cam_to_world, hw, hh, i, 'cpu')
        dd = k.depth.numpy().copy()
        dd[~k.valid.numpy()] = np.nan
        return Frame(i, None, dd, f.cam_to_world)
    held_frames = [held_frame(i) for i in held]  # read once, scored against both maps

    def held_err(g):
        e = heldout_depth_error(g, held_frames, hcam)
        e.pop('per_frame')
        return e
    mesh = tsdf_reconstruction((seq.frame(i) for i in mapped), cam)
    s = refiner.summary()
    out = {'settings': {'frames': n, 'mapped': mapped, 'heldout': held, 'iterations': args.iters,
                        'every': args.every, 'window': args.window, 'resolution': f'{rw}x{rh}',
                        'heldout_resolution': f'{hw}x{hh}', 'device': str(dev),
                        'max_normal_step': rp.max_normal_step, 'max_mean_step': rp.max_mean_step,
                        'fusion': 'FusionParams defaults, information off'},
           'machine': {**machine(), 'torch_threads': torch.get_num_threads()},
           'refine_calls': s['calls'], 'refine_accepted_calls': s['accepted_calls'],
           'refine_seconds_per_call': s['seconds_per_call'],
           'refine_ms_per_iteration': 1e3 * s['seconds'] / max(s['calls'] * args.iters, 1),
           'refine_active_gaussians_mean': s['active_mean'],
           'call_loss_before': s['loss_before'], 'call_loss_after': s['loss_after'],
           'rejected_steps': s['rejected_steps'], 'reverted': s['reverted'],
           'mapping_seconds_plain': st_plain['seconds'],
           'mapping_seconds_refined': st_ref['seconds'],
           'gaussians': {'plain': len(g0), 'refined': len(g1)},
           'keyframe_loss': {'plain': kf_loss(g0), 'refined': kf_loss(g1)},
           'heldout_depth': {'plain': held_err(g0), 'refined': held_err(g1)},
           'surface_accuracy': {'plain': surface_accuracy(g0.means, mesh),
                                'refined': surface_accuracy(g1.means, mesh)},
           'wall_seconds': time.perf_counter() - t0}
    if args.json:
        print(json.dumps(out))
        return 0
    m = out['machine']
    print(f"machine: {m['cpu']}, {m['cores']} cores, load {m['loadavg_1min']}, torch "
          f"{m['torch_threads']} threads, device {dev}")
    print(f"frames {mapped[0]}..{mapped[-1]} every {args.stride} ({len(mapped)} mapped), "
          f"held out {len(held)} at {hw}x{hh}; refine {args.iters} iters at {rw}x{rh}, every "
          f"{args.every} frames, window {args.window}, max normal step {rp.max_normal_step} m")
    print(f"refinement: {s['calls']} calls ({s['accepted_calls']} accepted), "
          f"{s['seconds_per_call']:.2f} s/call, {out['refine_ms_per_iteration']:.0f} ms/iteration,"
          f" ~{s['active_mean']:.0f} Gaussians in view; loss per call "
          f"{s['loss_before']:.4f} -> {s['loss_after']:.4f}")
    print(f"{'':>10} {'gaussians':>9} {'kf loss':>8} {'kf depth':>8} {'held med':>9} "
          f"{'held cov':>8} {'mean dist':>9} {'surf cov':>8}")
    for k in ('plain', 'refined'):
        kl, he, sa = out['keyframe_loss'][k], out['heldout_depth'][k], out['surface_accuracy'][k]
        print(f"{k:>10} {out['gaussians'][k]:>9} {kl['loss']:>8.4f} {kl['depth']:>8.4f} "
              f"{1e3 * he['median_abs_error_m']:>7.2f}mm {100 * he['coverage']:>7.2f}% "
              f"{1e3 * sa['mean_distance_m']:>7.2f}mm {100 * sa['surface_coverage']:>7.2f}%")
    print(f"wall {out['wall_seconds']:.1f} s")
    return 0
