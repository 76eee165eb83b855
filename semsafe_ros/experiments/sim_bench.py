"""Simulator component timings: `python -m semsafe_ros.experiments.sim_bench [--json]`.

Raycast RGB-D/class render (320x240 and 160x120), the same views rendered from
the scene's ground-truth splat (``SplatCamera``, ``WorldConfig.camera_model='splat'``;
fewer repetitions, it is slower), mesh and splat ground-truth checks, and one world step, each as median and p95 over repeated calls, with
the machine's core count. Numbers go in docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _timed(fn, reps):
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        t.append((time.perf_counter() - t0) * 1e3)
    return {'median_ms': float(np.median(t)), 'p95_ms': float(np.percentile(t, 95))}


def bench(reps: int = 30) -> dict:
    from semsafe_ros.bench.barrier import default_splat, tile_map
    from semsafe_ros.control.dynamics import Unicycle
    from semsafe_ros.map import read_ply
    from semsafe_ros.sim.collision import MeshCollision, RobotBody, SplatCollision
    from semsafe_ros.sim.scenes import make_scene
    from semsafe_ros.sim.sensors import (CameraIntrinsics, DepthNoise, RaycastCamera,
                                         SplatCamera, pose_matrix)
    from semsafe_ros.sim.world import World, WorldConfig
    from .common import machine
    out = {'machine': machine()}
    scene = make_scene('office', 0)
    T = pose_matrix(*scene.start[:3], scene.start[3])
    noise = DepthNoise(0.002, 0.002, 0.01)
    for w, h, f in ((320, 240, 262.5), (160, 120, 131.25)):
        cam = RaycastCamera(scene.mesh, CameraIntrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2), noise)
        cam.render_from_base(T)
        out[f'render_{w}x{h}'] = _timed(lambda: cam.render_from_base(T), reps)
        intr = CameraIntrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
        spl = SplatCamera(scene.splat, intr, noise)
        spl.render_from_base(T)
        out[f'splat_render_{w}x{h}'] = _timed(lambda: spl.render_from_base(T), max(3, reps // 10))
    out['splat_gaussians'] = len(scene.splat)
    mc = MeshCollision(scene)
    body = RobotBody.ball(0.2, 0.25)
    out['mesh_check'] = _timed(lambda: mc.check(body, T), reps * 5)
    out['mesh_triangles'] = len(scene.mesh)
    g = tile_map(read_ply(str(default_splat())), 500_000, 0)
    t0 = time.perf_counter()
    sc = SplatCollision(g)
    out['splat_index_build_ms_500k'] = (time.perf_counter() - t0) * 1e3
    rng = np.random.default_rng(0)
    lo, hi = g.bounds()
    pts = rng.uniform(lo, hi, (reps * 5, 3))
    it = iter(pts)
    out['splat_check_500k'] = _timed(lambda: sc.nearest(next(it), 0.5), len(pts))
    world = World(scene, Unicycle(z=0.25), np.r_[scene.start[:2], scene.start[3]],
                  WorldConfig(), with_camera=False)
    out['world_step_mesh'] = _timed(lambda: world.step(np.array([0.1, 0.1])), reps * 5)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--reps', type=int, default=30)
    ap.add_argument('--json', action='store_true')
    args = ap.parse_args(argv)
    r = bench(args.reps)
    if args.json:
        print(json.dumps(r))
    else:
        for k, v in r.items():
            print(f'{k:>28}: {v}')


if __name__ == '__main__':
    main()
