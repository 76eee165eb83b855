"""Perception yields to task progress.

The paper's QP relaxes the perception row "when it conflicts with safety or task progress";
the slack does that only as far as its price allows. Against a nominal that turns in place
(pure pursuit: v_ref = 0 while the heading error is large) a perception row that holds the
heading can win that trade for good: omega rests where the slack's price balances the
nominal (omega = 0 at h_p = -|omega_ref| / (lambda_delta gamma_p |d h_p / d yaw|)), the
robot does not move, the view and so the row do not change (CAAP in the hall scenes,
docs/simulator.md). :class:`ProgressGuard` breaks that: when the robot has moved less than
``min_progress`` in the last ``window`` seconds, the perception row is left out for ``hold``
seconds. Where the robot is held by the safety barrier instead, leaving the perception row
out changes nothing.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class ProgressParams:
    window: float = 5.0          # [s] progress is measured over this long; <= 0: never yield
    min_progress: float = 0.1    # [scene units] of displacement in the window
    hold: float = 5.0            # [s] the perception row stays out after a stall

    def __post_init__(self):
        if not (math.isfinite(self.window) and self.min_progress >= 0 and self.hold >= 0):
            raise ValueError(f'invalid progress parameters {self}')


class ProgressGuard:
    """Feed it (time, position) each control step; :meth:`update` says whether the
    perception row may be sent."""

    def __init__(self, params: ProgressParams = ProgressParams()):
        self.params = params
        self._hist: deque = deque()
        self._off_until = -math.inf
        self.stalls = 0              # times the row was left out for want of progress

    def update(self, t: float, position) -> bool:
        p = self.params
        if p.window <= 0:
            return True
        xy = np.asarray(position, float)[:2].copy()
        if self._hist and t < self._hist[-1][0]:   # time went back (a replayed clock): restart
            self._hist.clear()
        self._hist.append((float(t), xy))
        while len(self._hist) > 1 and self._hist[1][0] <= t - p.window:
            self._hist.popleft()
        t0, xy0 = self._hist[0]
        if t - t0 >= p.window and float(np.linalg.norm(xy - xy0)) < p.min_progress:
            self._off_until = t + p.hold
            self.stalls += 1
            self._hist.clear()        # the next stall is measured afresh
            self._hist.append((float(t), xy))
        return t >= self._off_until
