#!/usr/bin/env python3
"""Step-by-step trace of one active-perception trial (the QP's inputs and answer per step).

Runs one trial of ``semsafe experiment active-perception`` in process (the experiment's own
``run_trial``) with every control step (``step_with_row``) recorded and prints, every ``--every``-th
step (and each step in ``--from``..``--to`` s): time, pose, nominal (v_ref, omega_ref), the
QP's (v, omega), h_s and its derivative along the heading (the safety row's v coefficient),
the perception row's h_p and d h_p / d yaw (its omega coefficient), the slack and the active
rows. Summary at the end: the time spent with omega against omega_ref's sign while the
perception row is active (the row holding the heading against pure pursuit's turn).

    .venv/bin/python scripts/ap_trace_steps.py room 2 ours --set risk_inflation=false \
        --set ours_position_gradient=false --every 5
"""
import math

import numpy as np

from semsafe_ros.experiments import active_perception as ap


def main():
    p = ap.trial_parser(__doc__.split('\n')[0])
    p.add_argument('--every', type=int, default=5)
    p.add_argument('--from', dest='t0', type=float, default=math.inf)
    p.add_argument('--to', dest='t1', type=float, default=-math.inf)
    a = p.parse_args()
    s = ap.trial_settings(a)
    rec = []

    def record(x, u_ref, bv, row, r, sent):
        c, sn = math.cos(x[2]), math.sin(x[2])
        g = np.asarray(bv.grad, float)
        hp = dyaw = math.nan
        if sent is not None:
            hp, dyaw = float(sent[0]), float(np.asarray(sent[1])[3])
        rec.append(dict(x=np.array(x, float), u_ref=np.array(u_ref, float), u=np.array(r.u),
                        h_s=float(bv.bound_low), ge=float(g[0] * c + g[1] * sn), hp=hp,
                        dyaw=dyaw, delta=float(r.delta), active=set(r.active),
                        held=row is not None and sent is None))
    with ap.recorded_steps(record):
        tr = ap.run_trial(s, a.kind, a.seed, a.method)
    print(f'{a.kind} {a.seed} {a.method} {" ".join(a.set)}: goal time {tr.goal_time:.1f} s, '
          f'{len(rec)} steps, reached {tr.reached}')
    print('   t     x     y    yaw | v_ref w_ref |    v     w |   h_s  dh_s/df |    h_p  dh_p/dyaw'
          '  delta | active')
    for k, r in enumerate(rec):
        t = k * s.dt
        if k % a.every and not (a.t0 <= t <= a.t1):
            continue
        x = r['x']
        act = ','.join(sorted(n[0] for n in r['active'] if n in ('safety', 'perception')))
        act += ' (row held back)' if r['held'] else ''
        print(f'{t:5.1f} {x[0]:5.2f} {x[1]:5.2f} {x[2]:6.2f} | {r["u_ref"][0]:5.2f} '
              f'{r["u_ref"][1]:5.2f} | {r["u"][0]:5.2f} {r["u"][1]:5.2f} | {r["h_s"]:6.3f} '
              f'{r["ge"]:7.3f} | {r["hp"]:7.3f} {r["dyaw"]:8.3f} {r["delta"]:6.3f} | {act}')
    w_ref = np.array([r['u_ref'][1] for r in rec])
    w = np.array([r['u'][1] for r in rec])
    v = np.array([r['u'][0] for r in rec])
    pa = np.array(['perception' in r['active'] for r in rec])
    sa = np.array(['safety' in r['active'] for r in rec])
    against = pa & (np.abs(w_ref) > 0.1) & (w * np.sign(w_ref) < 0.5 * np.abs(w_ref))
    held = np.array([r['held'] for r in rec])
    print(f'row held back (yield to safety) {held.mean():.2f} of steps')
    v_against = v[against].mean() if against.any() else math.nan
    print(f'perception active {pa.mean():.2f} of steps; with |omega_ref| > 0.1 and omega short '
          f'of half of it: {against.mean():.2f} ({against.sum()} steps, v {v_against:.2f}); '
          f'safety active {sa.mean():.2f}; both {np.mean(pa & sa):.2f}')


if __name__ == '__main__':
    main()
