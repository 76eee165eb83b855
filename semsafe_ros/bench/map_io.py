"""`semsafe bench map`: PLY read/write and PointCloud2 encode/decode of large maps.

Maps are the real splat ``plant.ply`` tiled to each size (with class_id, kappa
and the six information fields, as a labelled, mapped map carries them);
each operation is repeated and the median reported.
"""
import argparse


def add_parser(sub):
    p = sub.add_parser('map', help='benchmark PLY and PointCloud2 I/O of large maps',
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--sizes', default='100000,500000',
                   help='comma-separated map sizes (default 100000,500000)')
    p.add_argument('--repeats', type=int, default=5, help='repetitions per operation (default 5)')
    p.add_argument('--map', default=None, help='splat to tile (default: shared plant.ply)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def _median_ms(fn, repeats):
    import time
    import numpy as np
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


def run(args):
    import json
    import os
    import tempfile

    import numpy as np

    from semsafe_ros.bench.barrier import default_splat, tile_map
    from semsafe_ros.bench.common import machine
    from semsafe_ros.map import read_ply, write_ply
    from semsafe_ros.map.cloud import decode_cloud, encode_cloud

    base = read_ply(args.map or default_splat())
    rows = []
    for size in [int(s) for s in args.sizes.split(',') if s]:
        m = tile_map(base, size)
        m.class_id = np.zeros(len(m), dtype=np.int32)
        m.kappa = np.ones(len(m))
        m.info = np.broadcast_to(np.eye(3), (len(m), 3, 3)).copy()
        body = encode_cloud(m)
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, 'm.ply')
            row = {
                'size': len(m),
                'ply_write_ms': _median_ms(lambda: write_ply(path, m), args.repeats),
                'ply_read_ms': _median_ms(lambda: read_ply(path), args.repeats),
                'cloud_encode_ms': _median_ms(lambda: encode_cloud(m), args.repeats),
                'cloud_decode_ms': _median_ms(
                    lambda: decode_cloud(body.fields, body.point_step, body.width, 1, body.data),
                    args.repeats),
                'cloud_mb': len(body.data) / 1e6,
            }
        rows.append(row)
    info = machine()
    if args.json:
        print(json.dumps({'machine': info, 'results': rows}))
        return 0
    print(f'machine: {info}')
    print(f'{"size":>9} {"PLY write":>10} {"PLY read":>9} {"encode":>8} {"decode":>8} {"MB":>6}')
    for r in rows:
        print(f'{r["size"]:>9,} {r["ply_write_ms"]:>8.1f}ms {r["ply_read_ms"]:>7.1f}ms '
              f'{r["cloud_encode_ms"]:>6.1f}ms {r["cloud_decode_ms"]:>6.1f}ms {r["cloud_mb"]:>6.1f}')
    return 0
