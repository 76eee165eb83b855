#!/usr/bin/env python3
"""What looking at the hall's doorway buys: the barrier against the A* grid's risk inflation.

Places the robot of ``semsafe experiment active-perception`` (its Settings, prior, camera,
mapper and maps) ``--distance`` metres in front of the doorway of a ``hall`` scene, facing
it, and fuses up to ``--frames`` views from there without moving. After 0, 1, 2, 4, ... views
it prints:

- ``h_s``: the composite barrier's certified lower bound at robot height in the doorway
  (0.3 m before, at and 0.3 m past the partition's plane);
- ``door``: whether the risk-inflated A* grid's plan from there to the goal goes through the
  doorway, and its length (the way round the partition's end is 1.5-2x the direct one);
- ``max clr``: the largest AV@R uncertainty clearance ``c_eps sqrt(lambda_max(Sigma_pos))``
  (what the grid inflates each Gaussian by, classes of 0.1 m up to 0.5 m) among the
  partition's Gaussians within 0.4 m of the doorway's edges, by face: ``front`` (facing
  the robot), ``back`` and ``ends`` (the faces across the doorway); ``front>cam`` is the front
  face above the camera's top view line at that distance.

Last, the front-face Gaussians still at the prior's largest std and their information
(trace of H_i): informed along the surface normal, the prior's std left in the plane.

    .venv/bin/python scripts/ap_doorway_views.py 0 --distance 3.5
    .venv/bin/python scripts/ap_doorway_views.py 0 --distance 1.5 --set camera_pitch_deg=15
"""
import argparse
import math

import numpy as np

from semsafe_ros.control.risk_grid import uncertainty_clearance
from semsafe_ros.experiments import active_perception as ap


def doorway(scene):
    """(x of the partition, y of the doorway's two edges) of a hall scene."""
    hi = scene.bounds[1]
    parts = [o for o in scene.objects if o.label == 'wall' and abs(abs(o.yaw) - math.pi / 2) < 1e-6
             and 1.0 < o.center[0] < hi[0] - 1.0]
    if not parts:
        raise SystemExit('not a hall scene: no partition wall')
    xp = float(parts[0].center[0])
    ys = np.sort([o.center[1] + sg * o.size[0] / 2 for o in parts for sg in (-1, 1)])
    k = int(np.argmin([abs(0.5 * (ys[i] + ys[i + 1]) - scene.start[1])
                       for i in range(1, len(ys) - 2, 2)]))
    return xp, (float(ys[1 + 2 * k]), float(ys[2 + 2 * k]))


def main():
    from semsafe_ros.cli.experiment import parse_overrides
    from semsafe_ros.control.planner import AStarPlanner, path_length
    from semsafe_ros.sim.scenes import WALL_T, make_scene

    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('seed', type=int, help='hall scene seed')
    p.add_argument('--distance', type=float, default=3.5, help='[m] from the partition')
    p.add_argument('--frames', type=int, default=32)
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    a = p.parse_args()
    s = ap.Settings(**parse_overrides(ap.Settings, a.set))
    scene = make_scene('hall', a.seed)
    xp, (y0, y1) = doorway(scene)
    yc = 0.5 * (y0 + y1)
    prior, _ = ap.start_map(scene, s, 'safety-only', a.seed)
    world, cam, mount, fusion, maps = ap.sensing(scene, s, prior, a.seed)
    world.x[:3] = [xp - a.distance, yc, 0.0]
    intr = ap.camera_intrinsics(s)
    astar = AStarPlanner(maps.grid)
    start = np.array([xp - a.distance, yc])
    probes = np.array([[xp + dx, yc, s.height] for dx in (-0.3, 0.0, 0.3)])
    # the camera's top view line at the partition (level camera: 24.6 deg half-FOV up)
    cam_z = float(mount.T_base_camera()[2, 3])
    top = cam_z + a.distance * math.tan(math.atan2(intr.height / 2, intr.fy)
                                        - math.radians(s.camera_pitch_deg))
    print(f'hall {a.seed}: doorway {y1 - y0:.2f} m at x {xp:.2f}, robot {a.distance} m in '
          f'front, camera sees the partition up to z {top:.2f} m; grid band z <= '
          f'{ap.OBSTACLE_Z[1]} m')
    print(' views | h_s before/in/past door  | door  path m | max clr: front front>cam  back  ends')
    marks = {0, a.frames} | {2 ** k for k in range(12) if 2 ** k < a.frames}
    for n in range(a.frames + 1):
        if n in marks:
            maps.update(fusion.map)
            hs = [maps.barrier.evaluate(q).bound_low for q in probes]
            r = astar.plan(start, scene.goal[:2])
            through = r.ok and bool(np.any((np.abs(r.poses[:, 0] - xp) < 0.2)
                                           & (r.poses[:, 1] > y0) & (r.poses[:, 1] < y1)))
            m = maps.gmap.means
            clr = uncertainty_clearance(maps.gmap, maps.bp)
            near = (np.abs(m[:, 0] - xp) < 0.3) & (np.minimum(np.abs(m[:, 1] - y0),
                                                              np.abs(m[:, 1] - y1)) < 0.4)
            face = {'front': near & (m[:, 0] < xp - 0.25 * WALL_T),
                    'back': near & (m[:, 0] > xp + 0.25 * WALL_T),
                    'ends': near & (np.abs(m[:, 0] - xp) <= 0.25 * WALL_T)}
            face['front>cam'] = face['front'] & (m[:, 2] > top)
            face['front'] &= m[:, 2] <= top

            def mx(k):
                return f'{clr[face[k]].max():.2f}' if face[k].any() else '  - '
            print(f' {n:5d} | {hs[0]:7.3f} {hs[1]:7.3f} {hs[2]:7.3f} | '
                  f'{"yes" if through else "no ":5s} {path_length(r.poses) if r.ok else math.nan:6.1f}'
                  f' | {mx("front"):>14s} {mx("front>cam"):>9s} {mx("back"):>5s} {mx("ends"):>5s}',
                  flush=True)
        if n < a.frames:
            fr = world.observe()
            fusion.integrate(fr.rgb, fr.depth, cam, fr.T_world_camera)
    # The aperture effect: informed along the normal, the prior's std left in the plane.
    front = face['front'] | face['front>cam']
    held = front & (clr >= 0.98 * uncertainty_clearance(prior.subset(np.arange(1)), maps.bp)[0])
    if held.any() and maps.gmap.info is not None:
        tr = np.trace(maps.gmap.info[held], axis1=1, axis2=2)
        print(f'front-face Gaussians at the prior largest std after {a.frames} views: '
              f'{held.sum()} of {front.sum()}, information trace up to {tr.max():.0f} m^-2 '
              f'(median {np.median(tr):.0f})')


if __name__ == '__main__':
    main()
