#!/usr/bin/env python3
"""Where the car's body meets what the rear axle's barrier clears (docs/control.md).

    .venv/bin/python scripts/ackermann_body_gap.py [KIND SEED METHOD] [--set KEY=VALUE ...]

Runs one active-perception trial with the car (defaults: room 0 safety-only, the settings
of run `active-perception-ackermann`) and prints, at the step of least ground-truth
clearance, h_s at the critical body point (what the safety row keeps >= 0; the rear axle before the body rows) and the clearance of each
ball of the car's footprint against the scene meshes.
"""
import sys

import numpy as np


def main(argv=None):
    from semsafe_ros.control.dynamics import Ackermann
    from semsafe_ros.experiments import active_perception as ap
    from semsafe_ros.sim.collision import MeshCollision
    from semsafe_ros.sim.scenes import make_scene
    from semsafe_ros.sim.sensors import pose_matrix
    from semsafe_ros.sim.world import default_body
    argv = sys.argv[1:] if argv is None else argv
    pos = [a for a in argv if not a.startswith('--') and '=' not in a]
    kind, seed, method = (pos + ['room', '0', 'safety-only'][len(pos):])[:3]
    sets = [a for a in argv if '=' in a]
    car = dict(dynamics='ackermann', dt=0.05, steps=1600, camera_every=6,
               perception_every=6, actuator_delay=0.05, kinds=(kind,))
    from semsafe_ros.cli.experiment import parse_overrides
    car.update(parse_overrides(ap.Settings, sets))
    s = ap.Settings(**car)
    tr = ap.run_trial(s, kind, int(seed), method)
    k = int(np.argmin(tr.clearance))
    bad = np.flatnonzero(tr.clearance < 0)
    print(f'{kind} {seed} {method}: reached={tr.reached} min clearance {tr.clearance[k]:+.3f} m '
          f'at t = {tr.t[k + 1]:.2f} s, h_s there {tr.h_s[k]:.3f}; '
          f'{len(bad)} steps in contact' + (f' (t = {tr.t[bad[0] + 1]:.2f}-{tr.t[bad[-1] + 1]:.2f} s)'
                                           if len(bad) else ''))
    scene = make_scene(kind, int(seed))
    mc = MeshCollision(scene)
    body = default_body(Ackermann(), s.robot_radius)
    P = tr.pose[k + 1]
    T = pose_matrix(P[0], P[1], P[2], P[3])
    for i, (b, r) in enumerate(zip(body.balls[:, :3], body.radii)):
        c = T[:3, :3] @ b + T[:3, 3]
        name, d = min(mc.distance_by_class(c[None]).items(), key=lambda kv: kv[1][0])
        print(f'  ball {i}: {b[0]:.3f} m ahead of the axle, radius {r:.3f}: '
              f'clearance {float(d[0]) - float(r):+.3f} m to {name}')


if __name__ == '__main__':
    main()
