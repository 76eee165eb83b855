#!/usr/bin/env python3
"""Which QP rows hold the robot back in one active-perception trial.

Runs one trial of ``semsafe experiment active-perception`` (in process, the experiment's own
``run_trial``) with every control step (``step_with_row``) recorded, and prints, over the
steps where the QP drove > 0.05 m/s below the nominal speed ("slowed", as slowed_fraction) and the
others: how often each row was active, and for the perception row the derivative of h_p
along the heading (d h_p / d forward, its coefficient of v in the unicycle's row) and in yaw
(of omega), and h_p.

    .venv/bin/python scripts/ap_trace_rows.py room 2 ours --set info_noise_scale=30
"""
import math

import numpy as np

from semsafe_ros.experiments import active_perception as ap


def main():
    a = ap.trial_parser(__doc__.split('\n')[0]).parse_args()
    s = ap.trial_settings(a)
    rec = []

    def record(x, u_ref, bv, row, r, sent):
        fwd = yaw = h_p = math.nan
        if sent is not None:
            g = np.asarray(sent[1], float)
            fwd = float(g[:2] @ [math.cos(x[2]), math.sin(x[2])])
            yaw, h_p = float(g[3]), float(sent[0])
        rec.append((set(r.active), fwd, yaw, h_p))
    with ap.recorded_steps(record):
        tr = ap.run_trial(s, a.kind, a.seed, a.method)
    slow = tr.u[:, 0] < tr.u_ref[:, 0] - 0.05
    print(f'{a.kind} {a.seed} {a.method} {" ".join(a.set)}: goal time {tr.goal_time:.1f} s, '
          f'{len(tr.h_s)} steps, slowed {slow.mean():.2f}')
    names = sorted(set().union(*(r[0] for r in rec)))
    for part, sel in (('slowed', slow), ('other', ~slow)):
        if not sel.any():
            continue
        act = ', '.join(f'{n} {np.mean([n in rec[i][0] for i in np.flatnonzero(sel)]):.2f}'
                        for n in names)
        fwd, yaw, hp = (np.array([r[j] for r in rec])[sel] for j in (1, 2, 3))
        line = (f'  {part} steps ({sel.sum()}): active {act}; mean h_s {tr.h_s[sel].mean():.3f}, '
                f'mean v {tr.u[sel, 0].mean():.2f} (nominal {tr.u_ref[sel, 0].mean():.2f})')
        if np.isfinite(fwd).any():
            line += (f'; with a perception row: median d h_p / d forward {np.nanmedian(fwd):.3g}'
                     f' (< 0 in {np.nanmean(fwd[np.isfinite(fwd)] < 0):.2f}), median '
                     f'|d h_p / d yaw| {np.nanmedian(np.abs(yaw)):.3g}, median h_p '
                     f'{np.nanmedian(hp):.3g}')
        print(line)


if __name__ == '__main__':
    main()
