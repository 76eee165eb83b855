"""`semsafe label`: attach semantic classes, confidence and kappa to a Gaussian map."""
import argparse

from . import DefaultsHelpFormatter


def add_parser(sub):
    p = sub.add_parser('label', help='label a Gaussian map from 3D boxes or 2D class-id images',
                       description='Give every Gaussian a class, a confidence and the risk weight '
                                   'kappa of config/semantics.yaml: from labelled oriented boxes '
                                   '(JSON), or by accumulating class-id images (mono8/mono16, '
                                   'aligned with the depth camera) over posed views.',
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument('--map', required=True, help='input 3DGS PLY')
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument('--boxes', help='JSON list of boxes: label, center, size, yaw or quaternion')
    src.add_argument('--labels', help="class-id images, a quoted glob: 'DIR/*.png'")
    p.add_argument('--poses', help='poses of the label images (file, or glob for matrix-per-frame)')
    p.add_argument('--pose-format', default='open3d-log',
                   choices=['open3d-log', 'tum', 'matrix-per-frame'])
    p.add_argument('--intrinsics', help='fx,fy,cx,cy of the label images')
    p.add_argument('--depth', default=None,
                   help="aligned depth images for the depth test, a quoted glob (optional)")
    p.add_argument('--depth-scale', type=float, default=1000.0)
    p.add_argument('--stride', type=int, default=1, help='use every N-th label image')
    p.add_argument('--classes', default=None, help='class table YAML (default config/semantics.yaml)')
    p.add_argument('--out', required=True, help='output PLY')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def run(args):
    import json
    import time

    import numpy as np

    from semsafe_ros.map import read_ply, write_ply
    from semsafe_ros.mapping.semantics import ClassTable, SemanticLabeler, load_boxes

    table = ClassTable.from_yaml(args.classes) if args.classes else ClassTable.default()
    gmap = read_ply(args.map)
    lab = SemanticLabeler(table)
    t0 = time.perf_counter()
    info = {'mode': 'boxes' if args.boxes else 'labels'}
    if args.boxes:
        boxes = load_boxes(args.boxes, table)
        out = lab.label_boxes(gmap, boxes)
        info['boxes'] = len(boxes)
    else:
        from semsafe_ros.mapping.frames import (depth_to_metres, expand_glob, load_image,
                                                read_poses)
        from semsafe_ros.render.camera import PinholeCamera
        if not args.poses or not args.intrinsics:
            raise ValueError('--labels needs --poses and --intrinsics')
        if args.stride < 1:
            raise ValueError('--stride must be >= 1')
        files = expand_glob(args.labels, 'label image')
        poses = read_poses(args.poses, args.pose_format, files)
        if len(poses) < len(files):
            raise ValueError(f'{len(files)} label images but {len(poses)} poses')
        depths = expand_glob(args.depth, 'depth image') if args.depth else None
        if depths is not None and len(depths) != len(files):
            raise ValueError(f'{len(files)} label images but {len(depths)} depth images')
        first = load_image(files[0])
        camera = PinholeCamera.from_intrinsics_string(args.intrinsics, first.shape[1], first.shape[0])
        used = 0
        for i in range(0, len(files), args.stride):
            d = depth_to_metres(load_image(depths[i]), args.depth_scale) if depths else None
            img = first if i == 0 else load_image(files[i])  # the first is read already
            lab.integrate_label_image(gmap, img, d, camera, poses[i])
            used += 1
        info['views'] = used
        out = lab.result(gmap)
    write_ply(args.out, out)
    counts = np.bincount(table.column(out.class_id), minlength=len(table))
    info.update({'gaussians': len(out), 'seconds': round(time.perf_counter() - t0, 3),
                 'classes': {table.classes[k].name: int(c) for k, c in enumerate(counts) if c},
                 'mean_confidence': float(out.confidence.mean()) if len(out) else 0.0,
                 'out': args.out})
    if args.json:
        print(json.dumps(info))
    else:
        for k, v in info.items():
            print(f'{k:>16}: {v}')
    return 0
