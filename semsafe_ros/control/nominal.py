"""Nominal (task) controllers that produce u_ref for the CBF-QP filter.

- :class:`PDGoal`: PD to a goal for the double integrator (the nominal
  controller SAFER-Splat's benchmark uses), with a speed cap.
- :class:`PurePursuit`: path following for the unicycle and the Ackermann
  model; curvature limited by omega_max/v (unicycle) or tan(steer_max)/L
  (Ackermann) and speed limited by a lateral-acceleration bound and a slow-down
  radius at the goal.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .dynamics import Ackermann, DoubleIntegrator, Dynamics, Unicycle


@dataclass
class PDGoal:
    """u = k_d (v_des - v), v_des = sat_{v_max}((k_p / k_d) (goal - p)), clipped to the box."""

    kp: float = 1.0
    kd: float = 2.0
    v_max: float = 1.0

    def __call__(self, dyn: DoubleIntegrator, x, goal) -> np.ndarray:
        p, v = np.asarray(x[:3], float), np.asarray(x[3:6], float)
        v_des = (self.kp / self.kd) * (np.asarray(goal, float)[:3] - p)
        sp = float(np.linalg.norm(v_des))
        if sp > self.v_max:
            v_des *= self.v_max / sp
        u = self.kd * (v_des - v)
        lo, hi = dyn.input_bounds(x)
        # Scale (not clip) so the direction is kept.
        s = max(1.0, float(np.max(np.maximum(u / np.maximum(hi, 1e-12), u / np.minimum(lo, -1e-12)))))
        return u / s


@dataclass
class PurePursuit:
    """Pure pursuit along a polyline path (K, 2+) toward its last point."""

    lookahead: float = 0.3        # L_d [scene units]
    v_des: float = 0.5            # cruise speed
    a_lat_max: float = 1.0        # v <= sqrt(a_lat / |kappa|)
    goal_tolerance: float = 0.05  # stop inside this radius of the goal
    slow_radius: float = 0.5      # speed ramps down linearly inside this radius
    speed_gain: float = 2.0       # Ackermann: a_ref = k (v_target - v)
    reverse_factor: float = 2.0   # Ackermann: reverse when the target needs > this x kappa_max

    def __post_init__(self):
        self.reset()

    def reset(self):
        self._progress = 0
        self._path_id = None
        self._reversing = False

    def target(self, xy, path) -> tuple[np.ndarray, float]:
        """Lookahead point on the path and the remaining distance to its end."""
        path = np.asarray(path, float)[:, :2]
        if self._path_id is not id(path) or self._progress >= len(path):
            self._progress = 0
        self._path_id = id(path)
        # Closest vertex at or after the last progress (never go back along the path).
        d = np.linalg.norm(path[self._progress:] - xy, axis=1)
        k = self._progress + int(np.argmin(d))
        self._progress = k
        seg = np.linalg.norm(np.diff(path[k:], axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        remaining = float(cum[-1] + np.linalg.norm(path[k] - xy))
        j = int(np.searchsorted(cum, self.lookahead))
        if j >= len(cum):
            return path[-1].copy(), remaining
        # Interpolate between vertices k+j-1 and k+j.
        t = (self.lookahead - cum[j - 1]) / max(seg[j - 1], 1e-12) if j > 0 else 0.0
        pt = path[k + j - 1] + t * (path[k + j] - path[k + j - 1]) if j > 0 else path[k]
        return pt, remaining

    def __call__(self, dyn: Dynamics, x, path) -> np.ndarray:
        xy = np.asarray(x[:2], float)
        th = float(x[2])
        tgt, remaining = self.target(xy, path)
        goal_d = float(np.linalg.norm(np.asarray(path, float)[-1, :2] - xy))
        dx, dy = tgt - xy
        ld = max(math.hypot(dx, dy), 1e-6)
        alpha = math.atan2(dy, dx) - th
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        kappa = 2.0 * math.sin(alpha) / ld
        v = self.v_des * min(1.0, goal_d / self.slow_radius)
        if goal_d < self.goal_tolerance:
            v = 0.0
        if abs(kappa) > 1e-9:
            v = min(v, math.sqrt(self.a_lat_max / abs(kappa)))
        if isinstance(dyn, Unicycle):
            if abs(alpha) > math.pi / 2 and goal_d >= self.goal_tolerance:
                return np.array([0.0, math.copysign(dyn.omega_max, alpha)])  # turn in place
            w = v * kappa
            if abs(w) > dyn.omega_max:   # keep the curvature, slow down
                v *= dyn.omega_max / abs(w)
                w = math.copysign(dyn.omega_max, w)
            return np.array([min(v, dyn.v_max), w])
        if isinstance(dyn, Ackermann):
            k_max = dyn.tan_max / dyn.wheelbase
            vx = float(x[3])
            # Target sharper than the steering allows, or behind: circling would not reach it,
            # so a car that can reverse backs up with opposite lock (a multi-point turn) until
            # the target is reachable forward again (with hysteresis).
            if dyn.v_min < 0 and goal_d >= self.goal_tolerance:
                if abs(kappa) > self.reverse_factor * k_max or abs(alpha) > math.pi / 2:
                    self._reversing = True
                elif abs(kappa) < 0.7 * k_max:
                    self._reversing = False
            else:
                self._reversing = False
            if self._reversing:
                v = max(dyn.v_min, -0.5 * self.v_des)
                lock = math.copysign(k_max, alpha)
                kappa = lock if vx > 1e-3 else -lock      # still rolling forward: keep turning in
            elif abs(alpha) > math.pi / 2:      # target behind, no reverse: full lock, creep
                kappa = math.copysign(k_max, alpha)
                v = min(v, 0.3 * dyn.v_max)
            kappa = float(np.clip(kappa, -k_max, k_max))
            v = min(v, dyn.v_max)
            a = self.speed_gain * (v - vx)
            lo, hi = dyn.input_bounds(x)
            return np.array([float(np.clip(a, lo[0], hi[0])), kappa * dyn.wheelbase])
        raise TypeError(f'pure pursuit drives unicycle or Ackermann models, not {type(dyn).__name__}')
