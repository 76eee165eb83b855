"""`semsafe inspect`: what a Gaussian map file holds."""


def add_parser(sub):
    p = sub.add_parser('inspect', help='summarise a Gaussian map PLY (counts, extents, fields)',
                       description='Read a 3DGS PLY and print its size, extent, opacity '
                                   'statistics and which optional fields it carries.')
    p.add_argument('--map', required=True, help='3DGS PLY file')
    p.add_argument('--opacity-min', type=float, default=0.1,
                   help='opacity threshold for counting obstacles (default 0.1)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def summarise(gmap, opacity_min=0.1) -> dict:
    import numpy as np
    lo, hi = gmap.bounds()
    scales = gmap.scales.max(axis=1) if len(gmap) else np.zeros(0)
    return {
        'gaussians': len(gmap),
        'above_opacity_min': int(gmap.opacity_mask(opacity_min).sum()),
        'opacity_min': opacity_min,
        'bounds_min': lo.tolist(),
        'bounds_max': hi.tolist(),
        'extent': (hi - lo).tolist(),
        'median_opacity': float(np.median(gmap.opacity)) if len(gmap) else 0.0,
        'median_max_scale': float(np.median(scales)) if len(gmap) else 0.0,
        'sh_rest_coeffs': 0 if gmap.f_rest is None else int(gmap.f_rest.shape[1]),
        'fields': [n for n in gmap.array_names() if getattr(gmap, n) is not None],
    }


def run(args):
    import json
    from semsafe_ros.map import read_ply
    s = summarise(read_ply(args.map), args.opacity_min)
    if args.json:
        print(json.dumps(s))
    else:
        for k, v in s.items():
            print(f'{k:>20}: {v}')
    return 0
