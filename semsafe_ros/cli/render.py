"""`semsafe render`: what a Gaussian map looks like from a camera pose (colour, depth, silhouette)."""


def add_parser(sub):
    p = sub.add_parser('render', help='render colour / depth / silhouette of a map from a camera pose',
                       description='Render a 3DGS PLY with the project\'s splat renderer. Each --out '
                                   'file gets the image its name asks for: a name containing "depth" '
                                   'gets a 16-bit PNG in millimetres (0 = nothing rendered, as the '
                                   'ICL data), "alpha" or "silhouette" an 8-bit silhouette, any other '
                                   'name the 8-bit RGB image. A .npy name gets the float array.')
    p.add_argument('--map', required=True, help='3DGS PLY file')
    pose = p.add_mutually_exclusive_group(required=True)
    pose.add_argument('--pose', help='camera-to-world pose (optical frame: x right, y down, z '
                                     'forward): a text file with a 4x4 matrix, or 16 / 12 numbers '
                                     '(row-major), or x,y,z,qw,qx,qy,qz')
    pose.add_argument('--look-at', help='ex,ey,ez,tx,ty,tz[,ux,uy,uz]: camera at e looking at t, '
                                        'with u up in the image (default up 0,0,1)')
    p.add_argument('--intrinsics', default=None,
                   help='fx,fy,cx,cy for --size (default: PrimeSense 525,525,319.5,239.5 scaled to --size)')
    p.add_argument('--size', default='640x480', help='image size WxH (default 640x480)')
    p.add_argument('--out', nargs='+', default=[], metavar='FILE',
                   help='output images (kind chosen by name, see above)')
    p.add_argument('--near', type=float, default=0.05, help='near plane [m] (default 0.05)')
    p.add_argument('--far', type=float, default=50.0, help='far plane [m] (default 50)')
    p.add_argument('--background', default='0,0,0', help='background RGB in [0,1] (default 0,0,0)')
    p.add_argument('--device', default=None, help='torch device (default cuda if present)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def _floats(s: str, what: str, counts):
    try:
        v = [float(x) for x in s.split(',')]
    except ValueError:
        raise ValueError(f'{what} must be comma-separated numbers, got {s!r}') from None
    if len(v) not in counts:
        raise ValueError(f'{what} needs {" or ".join(map(str, counts))} numbers, got {len(v)}')
    return v


def write_outputs(result, paths):
    import pathlib
    import numpy as np
    from PIL import Image
    written = []
    for path in paths:
        name = pathlib.Path(path).name.lower()
        if 'depth' in name:
            kind, arr = 'depth', result.depth.detach().cpu().numpy()
        elif 'alpha' in name or 'silhouette' in name:
            kind, arr = 'alpha', result.alpha.detach().cpu().numpy()
        else:
            kind, arr = 'color', result.color.detach().cpu().numpy()
        if name.endswith('.npy'):
            np.save(path, arr.astype(np.float32))
        elif kind == 'depth':
            mm = np.clip(np.round(arr * 1000.0), 0, 65535).astype(np.uint16)
            Image.fromarray(mm).save(path)
        else:
            Image.fromarray(np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8)).save(path)
        written.append({'path': str(path), 'kind': kind})
    return written


def run(args):
    import json
    import time

    import numpy as np

    from semsafe_ros.map import read_ply
    from semsafe_ros.render import PinholeCamera, look_at, parse_pose, render_map

    from semsafe_ros.cli import parse_size
    w, h = parse_size(args.size)
    cam = (PinholeCamera.primesense(w, h) if args.intrinsics is None
           else PinholeCamera.from_intrinsics_string(args.intrinsics, w, h))
    if args.pose is not None:
        T = parse_pose(args.pose)
    else:
        v = _floats(args.look_at, '--look-at', (6, 9))
        T = look_at(v[0:3], v[3:6], v[6:9] if len(v) == 9 else (0.0, 0.0, 1.0))
    bg = _floats(args.background, '--background', (3,))
    gmap = read_ply(args.map)
    gmap.validate()
    t = time.perf_counter()
    r = render_map(gmap, cam, T, device=args.device, near=args.near, far=args.far, background=bg)
    ms = (time.perf_counter() - t) * 1e3
    written = write_outputs(r, args.out)
    alpha = r.alpha.cpu().numpy()
    depth = r.depth.cpu().numpy()
    solid = depth[alpha > 0.5]
    s = {'gaussians': len(gmap), 'in_view': int(r.ids.numel()), 'pairs': int(r.num_pairs),
         'width': w, 'height': h, 'intrinsics': [cam.fx, cam.fy, cam.cx, cam.cy],
         'coverage': float((alpha > 0.5).mean()),
         'depth_median': float(np.median(solid)) if solid.size else 0.0,
         'depth_min': float(solid.min()) if solid.size else 0.0,
         'depth_max': float(solid.max()) if solid.size else 0.0,
         'render_ms': ms, 'outputs': written}
    if args.json:
        print(json.dumps(s))
    else:
        for k, v in s.items():
            print(f'{k:>12}: {v}')
    return 0
