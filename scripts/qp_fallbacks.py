#!/usr/bin/env python3
"""The QP fallbacks of one active-perception trial: where the safety row could not be met.

Runs one trial of ``semsafe experiment active-perception`` in process (its own
``run_trial``, every control step recorded) and prints each step whose QP fell back (and
the steps around it): time, state, nominal, h_s at the body point, status and the input
sent. ``--retry-h`` sets ``QpParams.mean_hessian_retry_h`` for the trial (inf: the ridge
retry off, as before it existed; docs/control.md, "Failure policy"). The `ackermann`
experiment's online runs are these settings:

    .venv/bin/python scripts/qp_fallbacks.py corridor 2 safety-only --retry-h inf \
        --set dynamics=ackermann --set dt=0.05 --set steps=1600 --set camera_every=6 \
        --set perception_every=6 --set actuator_delay=0.05
"""

import numpy as np

from semsafe_ros.control import cbf_qp
from semsafe_ros.experiments import active_perception as ap


def main():
    p = ap.trial_parser(__doc__.split('\n')[0])
    p.add_argument('--retry-h', type=float, default=cbf_qp.QpParams.mean_hessian_retry_h,
                   help='QpParams.mean_hessian_retry_h [m] (inf: no ridge retry)')
    p.add_argument('--around', type=int, default=1, help='steps shown either side')
    a = p.parse_args()
    s = ap.trial_settings(a)
    steps = []
    params = cbf_qp.QpParams
    # run_trial builds its own QpParams: the trial gets this retry threshold
    cbf_qp.QpParams = lambda **kw: params(**{**kw, 'mean_hessian_retry_h': a.retry_h})
    try:
        with ap.recorded_steps(lambda x, u_ref, bv, row, r, sent: steps.append(
                (np.asarray(x).copy(), np.asarray(u_ref).copy(), float(bv.bound_low), r))):
            tr = ap.run_trial(s, a.kind, a.seed, a.method)
    finally:
        cbf_qp.QpParams = params
    bad = [k for k, (_, _, _, r) in enumerate(steps) if not r.ok]
    print(f'{a.kind} {a.seed} {a.method} (mean_hessian_retry_h {a.retry_h:g}): '
          f'reached={tr.reached} goal time {tr.goal_time:.2f} s, {len(bad)} fallbacks in '
          f'{len(steps)} steps; {sum("safety_mean_hessian" in r.active for *_, r in steps)} '
          'steps solved by the retry')
    shown = sorted({j for k in bad for j in range(k - a.around, k + a.around + 1)
                    if 0 <= j < len(steps)})
    for j in shown:
        x, u_ref, h, r = steps[j]
        print(f'  t={j * s.dt:6.2f} s x={np.round(x, 3).tolist()} u_ref={np.round(u_ref, 3).tolist()} '
              f'h_s={h:.3f} {r.status:>13} u={np.round(r.u, 3).tolist()}')


if __name__ == '__main__':
    main()
