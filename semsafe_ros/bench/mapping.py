"""`semsafe bench mapping`: RGB-D Gaussian mapping and labelling (issue 5 evidence).

On data/icl_livingroom1 (640x480, PrimeSense intrinsics, Open3D poses):

1. speed: the default mapper (stride 1, pixel stride 4, 3 cm voxels) over the
   whole sequence, without H_i, with H_i from every view (default: computed by a
   worker thread while the next frame is fused), the same computed in line
   (``info_async`` off, one core), and from every 5th view (frames/s with image
   reading included, Gaussians, map and process memory, ms per frame of the
   information model: its own time and what it cost the mapping thread);
2. accuracy against an Open3D ScalableTSDFVolume (1 cm voxels, 4 cm
   truncation) of the same frames, exact point-to-mesh distance of the means
   and coverage of 200k area-uniform surface samples within 3 cm, with the
   naive baseline (depth points of every 10th frame, 3 cm voxel-downsampled)
   side by side;
3. held-out rendered depth: the map built without every 10th frame, rendered
   at 640x480 by the shared renderer from those frames; median |error| over
   covered valid pixels and coverage (silhouette >= 0.5);
4. uncertainty: trace of Sigma_pos of the Gaussians seen in frame 0 after
   each of the first views, and edge-vs-centre ratio of the final map;
5. labelling on a synthetic room with known classes: accuracy and expected
   calibration error of the confidence, clean and with 30% pixel noise.
"""
import argparse


def add_parser(sub):
    p = sub.add_parser('mapping', help='benchmark RGB-D mapping and labelling on icl_livingroom1',
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--data', default=None, help='icl_livingroom1 folder (default: shared data)')
    p.add_argument('--stride', type=int, default=1)
    p.add_argument('--heldout-frames', type=int, default=None,
                   help='render only this many of the held-out frames (default: all)')
    p.add_argument('--skip-info-run', action='store_true', help='skip the run with H_i')
    p.add_argument('--speed-only', action='store_true',
                   help='only the speed runs (1), not accuracy, held-out depth and labelling')
    p.add_argument('--max-frames', type=int, default=None,
                   help='map only the first N frames of the sequence in the speed runs')
    p.add_argument('--info-backend', default='auto', choices=('auto', 'numba', 'torch'),
                   help="the information model (FusionParams.info_backend; default auto: "
                        'numba where it imports)')
    p.add_argument('--fusion-backend', default='auto', choices=('auto', 'numba', 'numpy'),
                   help="the fusion's per-frame passes (FusionParams.fusion_backend; default "
                        'auto: numba where it imports)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def _machine():
    from semsafe_ros.bench.common import machine
    from semsafe_ros.mapping.refine import cuda_available
    import torch
    m = machine()
    m['torch_threads'] = torch.get_num_threads()
    m['device'] = 'cuda' if cuda_available() else 'cpu'
    return m


def _ece(conf, correct, bins=10):
    import numpy as np
    b = np.minimum((conf * bins).astype(int), bins - 1)
    return float(sum((b == k).mean() * abs(correct[b == k].mean() - conf[b == k].mean())
                     for k in range(bins) if (b == k).any()))


def bench_labelling(noise_levels=(0.0, 0.3), views=8, seed=3):
    import numpy as np

    from semsafe_ros.mapping.fusion import FusionParams, GaussianFusion
    from semsafe_ros.mapping.semantics import ClassTable, SemanticLabeler
    from semsafe_ros.mapping.synthetic import living_room, render_view
    from semsafe_ros.render.camera import PinholeCamera, look_at
    cam = PinholeCamera.primesense().scaled(160, 120)
    scene = living_room()
    poses = [look_at((0.6 + 0.25 * k, 0.4, 1.4), (2.5 + 0.1 * k, 2.6, 0.8)) for k in range(views)]
    vs = [render_view(scene, cam, T) for T in poses]
    f = GaussianFusion(FusionParams(pixel_stride=1, information=False, voxel_size=0.05))
    for (d, rgb, _), T in zip(vs, poses):
        f.integrate(rgb, d, cam, T)
    g = f.map
    truth = scene.contains(g.means)
    rng = np.random.default_rng(seed)
    rows = []
    for noise in noise_levels:
        lab = SemanticLabeler(ClassTable.default())
        for k, ((d, _, cls), T) in enumerate(zip(vs, poses)):
            c = cls.copy()
            flip = rng.random(c.shape) < noise
            c[flip] = rng.integers(0, len(lab.table), int(flip.sum()))
            lab.integrate_label_image(g, c.astype(np.uint16), d, cam, T)
            if k + 1 in (2, 4, views):
                out = lab.result(g)
                seen = lab.evidence.sum(axis=1) > 0
                ok = out.class_id[seen] == truth[seen]
                rows.append({'pixel_noise': noise, 'views': k + 1, 'gaussians': int(seen.sum()),
                             'accuracy': float(ok.mean()),
                             'mean_confidence': float(out.confidence[seen].mean()),
                             'ece': _ece(out.confidence[seen], ok)})
    return rows


def run(args):
    import resource
    import time
    from pathlib import Path

    import numpy as np

    from semsafe_ros.map.gaussians import PositionUncertainty
    from semsafe_ros.mapping import evaluation as ev
    from semsafe_ros.mapping.frames import RGBDSequence
    from semsafe_ros.mapping.fusion import FusionParams, GaussianFusion, map_sequence
    from semsafe_ros.render.camera import PinholeCamera

    data = Path(args.data) if args.data else Path(__file__).resolve().parents[3] / 'shared' / 'data' / 'icl_livingroom1'
    seq = RGBDSequence(str(data / 'image/*.jpg'), str(data / 'depth/*.png'),
                       str(data / 'trajectory.log'))
    cam = PinholeCamera.primesense()
    out = {'machine': _machine(), 'sequence': str(data), 'stride': args.stride,
           'params': {**FusionParams().__dict__, 'info_backend': args.info_backend,
                      'fusion_backend': args.fusion_backend}}

    def mb(g):
        return sum(getattr(g, n).nbytes for n in g.array_names() if getattr(g, n) is not None) / 2**20

    runs = {}
    for name, info, every, pipelined in (('without_info', False, 1, True),
                                         ('with_info', True, 1, True),
                                         ('with_info_in_line', True, 1, False),
                                         ('with_info_every_5', True, 5, True)):
        if info and args.skip_info_run:
            continue
        fusion, st = map_sequence(seq, cam, FusionParams(information=info, info_every=every,
                                                         info_async=pipelined,
                                                         info_backend=args.info_backend,
                                                         fusion_backend=args.fusion_backend),
                                  args.stride,
                                  max_frames=args.max_frames)
        runs[name] = (fusion, st)
        n = max(st['frames'], 1)
        out[name] = {'frames': st['frames'], 'fps': st['fps'], 'integrate_fps': st['integrate_fps'],
                     'info_async': pipelined,
                     'info_seconds_per_frame': st['info_seconds'] / n,
                     'info_compute_seconds_per_frame': st['info_compute_seconds'] / n,
                     'gaussians': len(fusion), 'map_megabytes': mb(fusion.map)}
    out['peak_rss_megabytes'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.speed_only:
        return _report(out, args)
    fusion, st = runs.get('with_info', runs['without_info'])
    t = time.perf_counter()
    mesh = ev.tsdf_reconstruction((seq.frame(i) for i in st['indices']), cam)
    out['tsdf'] = {'triangles': len(mesh.triangles), 'seconds': time.perf_counter() - t,
                   'voxel_length': 0.01, 'sdf_trunc': 0.04}
    out['accuracy'] = {
        'gaussian_map': ev.surface_accuracy(fusion.map.means, mesh),
        'naive_map': ev.surface_accuracy(ev.naive_map((seq.frame(i) for i in st['indices']), cam),
                                         mesh)}
    # Uncertainty: how Sigma_pos of what frame 0 saw shrinks as views are added.
    if 'with_info' in runs:
        model = PositionUncertainty()
        f = GaussianFusion(FusionParams())
        traces, probe = [], None
        for i in seq.indices(args.stride)[:12]:
            fr = seq.frame(i)
            f.integrate(fr.rgb, fr.depth, cam, fr.cam_to_world)
            g = f.map
            if probe is None and len(g):
                probe = f.s['keys'][f._map_rows].copy()
            if probe is not None:
                keys = f.s['keys'][f._map_rows]
                sel = np.isin(keys, probe)
                traces.append(float(np.median(np.trace(g.position_covariance(model)[sel],
                                                       axis1=1, axis2=2))))
        out['uncertainty'] = {'median_trace_sigma_pos_by_view': traces,
                              'monotone': bool(np.all(np.diff(traces) <= 0))}
        g = fusion.map
        tr = np.trace(g.position_covariance(model), axis1=1, axis2=2)
        info_tr = np.trace(g.info, axis1=1, axis2=2)
        out['uncertainty']['final_trace_quantiles'] = np.quantile(tr, [0.1, 0.5, 0.9]).tolist()
        # "Edges of what was seen": Gaussians with few fused samples nearest to the unseen.
        hits = fusion.s['hits'][fusion._map_rows]
        few = hits <= np.quantile(hits, 0.1)
        out['uncertainty']['median_trace_least_seen_10pct'] = float(np.median(tr[few]))
        out['uncertainty']['median_trace_rest'] = float(np.median(tr[~few]))
        out['uncertainty']['zero_info_fraction'] = float((info_tr <= 0).mean())
    # Held-out rendered depth.
    held_fusion, hst = map_sequence(seq, cam, FusionParams(information=False), args.stride,
                                    skip=lambda i: i % 10 == 0)
    held = [i for i in seq.indices(args.stride) if i % 10 == 0][:args.heldout_frames]
    t = time.perf_counter()
    hd = ev.heldout_depth_error(held_fusion.map, (seq.frame(i) for i in held), cam)
    hd['render_seconds_per_frame'] = (time.perf_counter() - t) / max(len(held), 1)
    hd['mapped_frames'] = hst['frames']
    hd['gaussians'] = len(held_fusion)
    out['heldout_depth'] = hd
    out['labelling'] = bench_labelling()
    return _report(out, args)


def _report(out, args):
    import json
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"machine: {out['machine']}")
    for name in ('without_info', 'with_info', 'with_info_in_line', 'with_info_every_5'):
        if name in out:
            r = out[name]
            print(f"{name:>17}: {r['frames']} frames, {r['fps']:.1f} frames/s "
                  f"(integrate only {r['integrate_fps']:.1f}), {r['gaussians']} Gaussians, "
                  f"{r['map_megabytes']:.1f} MB map, info {1000 * r['info_compute_seconds_per_frame']:.0f} "
                  f"ms/frame ({1000 * r['info_seconds_per_frame']:.0f} in the mapping thread)")
    if 'accuracy' not in out:
        return 0
    a = out['accuracy']
    for name in ('gaussian_map', 'naive_map'):
        r = a[name]
        print(f"{name:>13}: {r['points']} points, mean {1000 * r['mean_distance_m']:.2f} mm, "
              f"median {1000 * r['median_distance_m']:.2f} mm, coverage@3cm {100 * r['surface_coverage']:.2f} %")
    hd = out['heldout_depth']
    print(f"held-out depth: {hd['frames']} frames, median |err| {100 * hd['median_abs_error_m']:.2f} cm, "
          f"coverage {100 * hd['coverage']:.2f} %, {hd['render_seconds_per_frame']:.1f} s/render")
    if 'uncertainty' in out:
        print(f"uncertainty: {out['uncertainty']}")
    for r in out['labelling']:
        print(f"labels noise {r['pixel_noise']:.1f} views {r['views']}: acc {r['accuracy']:.3f} "
              f"conf {r['mean_confidence']:.3f} ECE {r['ece']:.3f}")
    return 0
