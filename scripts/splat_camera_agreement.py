#!/usr/bin/env python3
"""How the splat camera's depth agrees with the raycast mesh camera's, view by view.

    .venv/bin/python scripts/splat_camera_agreement.py [--kind room] [--seed 0]
        [--density 150 600] [--views 8] [--width 160]

For each ground-truth splat density (Gaussians per m^2 of surface; the scenes'
own is 150) and each depth mode of ``SplatCamera``, renders ``--views`` poses
along the straight line from the scene's start to its goal, noise-free, and
prints over the pixels both cameras return: the median |depth difference|, the
share within 5 cm, the share more than 0.2 m nearer and farther than the mesh,
and the shares of pixels only one camera returns. Farther pixels are rays that
pass a gap of the randomly sampled splat surface (its coverage is a Poisson
process); nearer ones are splat footprints reaching past an edge.
"""
from __future__ import annotations

import argparse

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--kind', default='room')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--density', type=float, nargs='+', default=[150.0, 600.0])
    ap.add_argument('--views', type=int, default=8)
    ap.add_argument('--width', type=int, default=160)
    args = ap.parse_args(argv)
    from semsafe_ros.bench.common import machine
    from semsafe_ros.sim.scenes import make_scene, sample_splat
    from semsafe_ros.sim.sensors import (CameraIntrinsics, CameraMount, DepthNoise,
                                         RaycastCamera, SplatCamera, pose_matrix)
    scene = make_scene(args.kind, args.seed)
    w = args.width
    h = w * 3 // 4
    f = w * 131.25 / 160.0
    intr = CameraIntrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    exact = DepthNoise(0.0, 0.0, 0.0, max_range=6.0)
    mesh_cam = RaycastCamera(scene.mesh, intr, exact)
    s, g = scene.start, scene.goal
    yaw = float(np.arctan2(g[1] - s[1], g[0] - s[0]))
    poses = [pose_matrix(*(s[:2] + t * (g[:2] - s[:2])), 0.0, yaw)
             for t in np.linspace(0.0, 0.8, args.views)]
    mount = CameraMount()
    print(f'{args.kind} {args.seed}, {args.views} views {w}x{h}, machine {machine()}')
    print('| density [1/m^2] | Gaussians | depth mode | median abs diff [m] | within 5 cm '
          '| nearer > 0.2 m | farther > 0.2 m | splat only | mesh only |')
    print('|---|---|---|---|---|---|---|---|---|')
    for density in args.density:
        splat = sample_splat(scene.mesh, scene.classes, density, scene.seed)
        for mode in ('median', 'expected'):
            cam = SplatCamera(splat, intr, exact, depth_mode=mode)
            diff, only_s, only_m, n = [], 0, 0, 0
            for T in poses:
                a = mesh_cam.render_from_base(T, mount).depth_exact.astype(float).ravel()
                b = cam.render_from_base(T, mount).depth_exact.astype(float).ravel()
                fa, fb = np.isfinite(a), np.isfinite(b)
                diff.append(b[fa & fb] - a[fa & fb])
                only_s += int((fb & ~fa).sum())
                only_m += int((fa & ~fb).sum())
                n += a.size
            d = np.concatenate(diff)
            print(f'| {density:g} | {len(splat)} | {mode} | {np.median(np.abs(d)):.3f} | '
                  f'{np.mean(np.abs(d) <= 0.05):.3f} | {np.mean(d < -0.2):.3f} | '
                  f'{np.mean(d > 0.2):.3f} | {only_s / n:.3f} | {only_m / n:.3f} |')


if __name__ == '__main__':
    main()
