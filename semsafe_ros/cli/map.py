"""`semsafe map`: fuse a recorded RGB-D sequence into an attributed Gaussian map PLY."""
import argparse

from . import DefaultsHelpFormatter


def add_parser(sub):
    p = sub.add_parser('map', help='map a recorded RGB-D sequence into a Gaussian map PLY',
                       description='Incrementally fuse colour + depth frames with known camera-to-'
                                   'world poses into a Gaussian map (with per-Gaussian position '
                                   'information info_*) and write it as a 3DGS PLY.',
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument('--color', required=True, help="colour images, a quoted glob: 'DIR/*.jpg'")
    p.add_argument('--depth', required=True, help="depth images, a quoted glob: 'DIR/*.png'")
    p.add_argument('--poses', required=True,
                   help="pose file, or a quoted glob of per-frame 4x4 files for matrix-per-frame")
    p.add_argument('--pose-format', default='open3d-log',
                   choices=['open3d-log', 'tum', 'matrix-per-frame'])
    p.add_argument('--intrinsics', required=True, help='fx,fy,cx,cy in pixels')
    p.add_argument('--depth-scale', type=float, default=1000.0,
                   help='integer depth units per metre (float depth images are metres)')
    p.add_argument('--stride', type=int, default=1, help='integrate every N-th frame')
    p.add_argument('--out', required=True, help='output PLY')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--prior', default=None, help='prior 3DGS PLY to continue mapping on')
    p.add_argument('--voxel-size', type=float, default=0.03, help='[m] one Gaussian per voxel')
    p.add_argument('--pixel-stride', type=int, default=4, help='use every k-th pixel')
    p.add_argument('--min-depth', type=float, default=0.1, help='[m]')
    p.add_argument('--max-depth', type=float, default=6.0, help='[m]')
    p.add_argument('--max-gaussians', type=int, default=500_000, help='map size budget')
    p.add_argument('--no-information', action='store_true',
                   help='skip the per-view information H_i (faster; info_* stay zero)')
    p.add_argument('--info-every', type=int, default=1,
                   help='accumulate H_i from every k-th integrated view (1 = every view)')
    p.add_argument('--max-frames', type=int, default=None, help='stop after this many frames')
    p.add_argument('--holdout-every', type=int, default=0,
                   help='leave out every N-th frame (index %% N == 0) for --evaluate')
    g = p.add_mutually_exclusive_group()
    g.add_argument('--refine', dest='refine', action='store_true', default=None,
                   help='photometric + depth refinement of the Gaussians in view of a window of '
                        'keyframes with the torch renderer, every --refine-every frames '
                        '(default: on with CUDA, off on CPU)')
    g.add_argument('--no-refine', dest='refine', action='store_false',
                   help='no photometric refinement')
    p.add_argument('--refine-iters', type=int, default=None,
                   help='Adam iterations per refinement call (default: RefineParams, 10)')
    p.add_argument('--refine-every', type=int, default=None,
                   help='every k-th frame is a keyframe and triggers a refinement call '
                        '(default: RefineParams, 10)')
    p.add_argument('--refine-window', type=int, default=None,
                   help='keyframes in the refinement window (default: RefineParams, 4)')
    p.add_argument('--refine-resolution', default=None,
                   help='refinement render size WxH (default: RefineParams, 160x120)')
    p.add_argument('--evaluate', action='store_true',
                   help='also score the map: accuracy against an Open3D TSDF of the mapped '
                        'frames, the naive voxel-downsampled baseline, and (with '
                        '--holdout-every) rendered depth on the held-out frames')
    p.set_defaults(func=run)
    return p


def build(args):
    """(sequence, camera, FusionParams, skip) from the parsed arguments."""
    from semsafe_ros.mapping.frames import RGBDSequence
    from semsafe_ros.mapping.fusion import FusionParams
    from semsafe_ros.render.camera import PinholeCamera
    if args.stride < 1:
        raise ValueError(f'--stride must be >= 1, got {args.stride}')
    seq = RGBDSequence(args.color, args.depth, args.poses, args.pose_format, args.depth_scale,
                       args.min_depth, args.max_depth)
    h, w = seq.frame(0).depth.shape
    camera = PinholeCamera.from_intrinsics_string(args.intrinsics, w, h)
    params = FusionParams(voxel_size=args.voxel_size, pixel_stride=args.pixel_stride,
                          min_depth=args.min_depth, max_depth=args.max_depth,
                          depth_scale=args.depth_scale, max_gaussians=args.max_gaussians,
                          information=not args.no_information, info_every=args.info_every)
    k = args.holdout_every
    skip = (lambda i: i % k == 0) if k and k > 0 else None
    return seq, camera, params, skip


def refine_params(args):
    """RefineParams from the --refine* flags (None fields keep the dataclass defaults)."""
    from semsafe_ros.mapping.refine import RefineParams
    kw = {}
    if args.refine is not None:
        kw['enabled'] = args.refine
    for flag, name in (('refine_iters', 'iterations'), ('refine_every', 'every'),
                       ('refine_window', 'window')):
        if getattr(args, flag) is not None:
            kw[name] = getattr(args, flag)
    if args.refine_resolution:
        from semsafe_ros.cli import parse_size
        kw['width'], kw['height'] = parse_size(args.refine_resolution, '--refine-resolution')
    return RefineParams(**kw)


def run(args):
    import json
    import resource

    from semsafe_ros.map import read_ply, write_ply
    from semsafe_ros.mapping.fusion import map_sequence

    seq, camera, params, skip = build(args)
    rparams = refine_params(args)
    prior = read_ply(args.prior) if args.prior else None
    refiner = None
    if rparams.enabled:
        from semsafe_ros.mapping.refine import map_sequence_refined
        fusion, st, refiner = map_sequence_refined(seq, camera, params, rparams, args.stride,
                                                   skip, prior, args.max_frames)
    else:
        fusion, st = map_sequence(seq, camera, params, args.stride, skip, prior, args.max_frames)
    gmap = fusion.map
    write_ply(args.out, gmap)
    out = {'frames': st['frames'], 'gaussians': len(gmap), 'fps': round(st['fps'], 2),
           'integrate_fps': round(st['integrate_fps'], 2), 'seconds': round(st['seconds'], 3),
           'info_seconds': round(st['info_seconds'], 3), 'stride': args.stride,
           'sequence_frames': len(seq), 'tentative': fusion.tentative,
           'prior_gaussians': 0 if prior is None else len(prior),
           'map_megabytes': round(sum(getattr(gmap, n).nbytes for n in gmap.array_names()
                                      if getattr(gmap, n) is not None) / 2**20, 2),
           'peak_rss_megabytes': round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           'information': params.information, 'info_every': params.info_every, 'voxel_size': params.voxel_size,
           'pixel_stride': params.pixel_stride, 'out': args.out}
    out.update(refine_report(rparams, refiner))
    if args.evaluate:
        from semsafe_ros.mapping.evaluation import evaluate_map
        out['evaluation'] = evaluate_map(gmap, seq, camera, st['indices'],
                                         holdout_every=args.holdout_every, stride=args.stride)
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f'{k:>20}: {v}')
    return 0


def refine_report(rparams, refiner) -> dict:
    """The refine_* keys of the report (present with --no-refine too, with nulls)."""
    s = refiner.summary() if refiner is not None else {}

    def r(v, nd):
        return None if v is None else round(float(v), nd)
    return {'refine': rparams.enabled, 'refine_iters': rparams.iterations,
            'refine_every': rparams.every, 'refine_window': rparams.window,
            'refine_resolution': f'{rparams.width}x{rparams.height}',
            'refine_calls': s.get('calls', 0), 'refine_accepted_calls': s.get('accepted_calls', 0),
            'refine_seconds': r(s.get('seconds', 0.0), 3),
            'refine_ms_per_call': r(1e3 * s['seconds_per_call'], 1) if s.get('calls') else None,
            'refine_loss_before': r(s.get('loss_before'), 6),
            'refine_loss_after': r(s.get('loss_after'), 6),
            'refine_rejected_steps': s.get('rejected_steps', 0),
            'refine_reverted': s.get('reverted', 0),
            'refine_device': str(refiner.device) if refiner is not None else None}
