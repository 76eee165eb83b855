#!/usr/bin/env python3
"""The fusion's per-frame passes with each ``fusion_backend`` (numba and numpy) on the same
ICL frame: sampling the points, fusing them into the map (voxel sums and merge), and the
export of the Gaussians in view that every view's information snapshot makes.

    .venv/bin/python scripts/bench_fusion_passes.py [--frames 60] [--repeat 20]

The map is the default mapper's after --frames ICL frames (no H_i); the next frame is then
sampled and fused --repeat times (the fused state restored each time) and the map's
Gaussians exported, alternately with each backend; prints the median ms of each pass, the
sizes, and the machine.
"""
import argparse
import copy
import dataclasses
import time
from pathlib import Path

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--data', default=str(Path(__file__).resolve().parents[2] / 'shared' / 'data'
                                         / 'icl_livingroom1'))
    p.add_argument('--frames', type=int, default=60)
    p.add_argument('--repeat', type=int, default=20)
    a = p.parse_args(argv)
    from semsafe_ros.bench.common import machine
    from semsafe_ros.mapping.frames import RGBDSequence
    from semsafe_ros.mapping.fusion import FusionParams, map_sequence
    from semsafe_ros.mapping.fusion_kernels import compile_kernels
    from semsafe_ros.render.camera import PinholeCamera
    compile_kernels()
    d = Path(a.data)
    seq = RGBDSequence(str(d / 'image/*.jpg'), str(d / 'depth/*.png'), str(d / 'trajectory.log'))
    cam = PinholeCamera.primesense()
    fusion, _ = map_sequence(seq, cam, FusionParams(information=False), 1, max_frames=a.frames)
    frame = seq.frame(seq.indices(1)[a.frames])
    T = frame.cam_to_world
    R, t = T[:3, :3], T[:3, 3]
    D = fusion._depth_metres(frame.depth, cam)
    view = {k: v for k, v in fusion.s.items() if k != 'info'}
    times = {(b, part): [] for b in ('numba', 'numpy') for part in ('sample', 'fuse', 'export')}
    base = dataclasses.replace(fusion.params)
    for _ in range(a.repeat):
        for backend in ('numba', 'numpy'):
            fusion.params = dataclasses.replace(base, fusion_backend=backend)
            t0 = time.perf_counter()
            pts, nrm, nok, col, foot, w, _ = fusion._sample(frame.rgb, D, cam, R, t)
            t1 = time.perf_counter()
            state, order = copy.deepcopy(fusion.s), fusion._sorted
            t2 = time.perf_counter()
            fusion._fuse(pts, nrm, nok, col, foot, w)
            t3 = time.perf_counter()
            fusion.s, fusion._sorted = state, order
            t4 = time.perf_counter()
            fusion._build(view)
            t5 = time.perf_counter()
            for part, dt in (('sample', t1 - t0), ('fuse', t3 - t2), ('export', t5 - t4)):
                times[(backend, part)].append(dt * 1e3)
    print(f'machine: {machine()}')
    print(f'frame {a.frames} of ICL: {len(pts)} points; fused state of {len(view["keys"])} '
          f'Gaussians ({len(fusion)} confirmed), all exported; {a.repeat} repeats, medians [ms]')
    for part in ('sample', 'fuse', 'export'):
        print(f'  {part:7s} numba {np.median(times[("numba", part)]):7.2f}   '
              f'numpy {np.median(times[("numpy", part)]):7.2f}')


if __name__ == '__main__':
    main()
