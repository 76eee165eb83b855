#!/usr/bin/env python3
"""What holds the robot in an h_s ~ 0 stand-off of one active-perception trial.

Runs one trial (the experiment's own ``run_trial``) and, at every ``--every``-th step where
h_s (bound_low) is below ``--h`` and the QP's speed is below 0.05 m/s, prints the barrier's
dominant Gaussians there (``SafetyBarrier.attention``, top ``--top``): soft-min weight,
normalised position std (1 = prior), distance to the robot centre, bearing from the heading
(in the camera's horizontal FOV or not) and whether the surface faces the robot
(normal . (robot - mean) > 0), and its elevation from the (level) camera against the vertical
half-FOV: outside it no heading of the robot sees it from there. A stand-off whose dominant
Gaussians are uncertain, facing and in view would end as the views inform them; one whose
are out of view or turned away does not, whatever the robot looks at straight ahead.

    .venv/bin/python scripts/ap_standoff.py room 1 safety-only --set risk_inflation=false
"""
import math

import numpy as np

from semsafe_ros.experiments import active_perception as ap


def main():
    p = ap.trial_parser(__doc__.split('\n')[0])
    p.add_argument('--h', type=float, default=0.02)
    p.add_argument('--every', type=int, default=20)
    p.add_argument('--top', type=int, default=4)
    a = p.parse_args()
    s = ap.trial_settings(a)
    from semsafe_ros.perception.caap import normalised_uncertainty
    intr = ap.camera_intrinsics(s)
    hfov = 2 * math.atan2(s.width / 2, intr.fx)
    vfov = 2 * math.atan2(s.height_px / 2, intr.fy)
    from semsafe_ros.sim.sensors import CameraMount
    cam_dx, cam_z = CameraMount().xyz[0], s.height + CameraMount().xyz[2]   # level camera
    held = {}
    update = ap._Maps.update

    def keep(self, gmap):
        update(self, gmap)
        held['maps'] = self
    step = ap.step_with_row
    count = {'k': 0, 'hits': 0}

    def probe(ctrl, x, u_ref, bv, row, yield_to_safety, keep_turn=False):
        r, sent = step(ctrl, x, u_ref, bv, row, yield_to_safety, keep_turn)
        k = count['k']
        count['k'] += 1
        if bv.bound_low < a.h and r.u[0] < 0.05:
            count['hits'] += 1
            if (count['hits'] - 1) % a.every == 0:
                maps = held['maps']
                g = maps.gmap
                sig = normalised_uncertainty(g, maps.unc)
                pos = np.array([x[0], x[1], s.height])
                ids, w = maps.barrier.attention(pos, top_k=a.top)
                print(f't {k * s.dt:5.1f} pose ({x[0]:.2f}, {x[1]:.2f}, {x[2]:.2f}) h_s '
                      f'{bv.bound_low:.3f} u_ref ({u_ref[0]:.2f}, {u_ref[1]:.2f}) u ({r.u[0]:.2f}, '
                      f'{r.u[1]:.2f}) row {"sent" if sent is not None else "none"}')
                for i, wi in zip(ids, w):
                    d = g.means[i] - pos
                    bearing = math.atan2(d[1], d[0]) - x[2]
                    bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
                    face = (float(g.normals[i] @ -d) > 0) if g.normals is not None else None
                    cx = np.array([x[0] + cam_dx * math.cos(x[2]), x[1] + cam_dx * math.sin(x[2])])
                    elev = math.atan2(g.means[i, 2] - cam_z, np.linalg.norm(g.means[i, :2] - cx))
                    print(f'    w {wi:.2f} sigma {sig[i]:.2f} dist {np.linalg.norm(d[:2]):.2f} m '
                          f'bearing {math.degrees(bearing):6.1f} deg '
                          f'({"in" if abs(bearing) <= hfov / 2 else "out of"} view) '
                          f'facing {face}, elevation {math.degrees(elev):5.1f} deg '
                          f'({"within" if abs(elev) <= vfov / 2 else "outside"} the '
                          f'{math.degrees(vfov / 2):.1f} deg vertical half-FOV)')
        return r, sent
    ap._Maps.update, ap.step_with_row = keep, probe
    try:
        tr = ap.run_trial(s, a.kind, a.seed, a.method)
    finally:
        ap._Maps.update, ap.step_with_row = update, step
    print(f'{a.kind} {a.seed} {a.method} {" ".join(a.set)}: goal time {tr.goal_time:.1f} s; '
          f'{count["hits"]} steps with h_s < {a.h} and v < 0.05 m/s')


if __name__ == '__main__':
    main()
