"""Backing up when the safety row holds the car against what it faces.

A car cannot turn on the spot. When the path turns sharper than the space ahead allows (a
tight start facing furniture, a corner cut too close) pure pursuit keeps asking for full
lock forward, the safety row at the car's front lets the speed fall to 0 as h_s -> 0, and
the car stands there for good: every forward motion at that steering lowers h at the body
point, and nothing in the nominal ever asks for anything else (room 0 in the
active-perception runs with the car, docs/simulator.md).

:class:`BackUpRecovery` watches for that and replaces the nominal for a while: once the
car has been *held* for ``hold_time`` s, i.e. at rest (``|v| < min_speed``), with h_s at the
body point below ``h_threshold`` and the nominal's forward motion at its steering lowering
h there, it asks to reverse at ``back_speed`` with the opposite lock (which turns the
heading the same way as the nominal's lock going forward: half of a multi-point turn) for
``back_distance`` m or ``max_time`` s, then hands back to the nominal. The replacement is a
*nominal*: the CBF-QP still filters it, and the safety row, built at the car's lowest body
point (the rear ball when that one is lowest), keeps the reverse safe.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .dynamics import Ackermann


@dataclass
class RecoveryParams:
    hold_time: float = 2.0        # [s] held this long before backing up; <= 0: never back up
    min_speed: float = 0.02       # [m/s] |v| below this is at rest
    h_threshold: float = 0.02     # [m] h_s at the body point below this is against it
    back_distance: float = 0.3    # [m] of reversing per back-up
    back_speed: float = 0.2       # [m/s] (at most the car's |v_min|)
    # [s] a back-up ends after this long whatever its distance; None: twice the time its
    # distance takes at its speed, at least 4 s
    max_time: Optional[float] = None

    def __post_init__(self):
        vals = (self.hold_time, self.min_speed, self.h_threshold, self.back_distance,
                self.back_speed, self.time_limit)
        if not (all(math.isfinite(v) for v in vals) and self.min_speed > 0
                and self.back_distance > 0 and self.back_speed > 0 and self.time_limit > 0):
            raise ValueError(f'invalid recovery parameters {self}')

    @property
    def time_limit(self) -> float:
        if self.max_time is not None:
            return float(self.max_time)
        return max(4.0, 2.0 * self.back_distance / self.back_speed)


class BackUpRecovery:
    """Feed it each control step; :meth:`update` returns the nominal input to filter:
    ``u_ref`` itself, or while backing up the reverse input."""

    def __init__(self, car: Ackermann, params: RecoveryParams = RecoveryParams()):
        if not isinstance(car, Ackermann):
            raise TypeError(f'backing up is for the Ackermann model, not {type(car).__name__}')
        self.car = car
        self.params = params
        self.backups = 0             # back-ups started
        self._held_since = None      # time the car was first seen held (None: not held)
        self._backing = None         # (start time, start xy, tan(steer)) of the back-up

    @property
    def enabled(self) -> bool:
        return self.params.hold_time > 0 and self.car.v_min < 0

    @property
    def backing(self) -> bool:
        return self._backing is not None

    def reset(self):
        self._held_since = None
        self._backing = None

    def held(self, x, u_ref, h: float, grad, offset: float = 0.0) -> bool:
        """At rest against the barrier: the nominal asks forward and forward at its steering
        lowers h at the body point ``offset`` m ahead of the axle (grad: dh/dp there)."""
        p = self.params
        if not (abs(float(x[3])) < p.min_speed and math.isfinite(h) and h < p.h_threshold
                and float(u_ref[0]) > 0):
            return False
        th, kappa = float(x[2]), float(u_ref[1]) / self.car.wheelbase
        c, s = math.cos(th), math.sin(th)
        # velocity of the body point per unit speed: e + offset kappa e_perp
        vel = np.array([c - offset * kappa * s, s + offset * kappa * c])
        g = np.asarray(grad, float)[:2]
        return bool(np.all(np.isfinite(g)) and float(g @ vel) < 0)

    def update(self, t: float, x, u_ref, h: float, grad, offset: float = 0.0) -> np.ndarray:
        u_ref = np.asarray(u_ref, float)
        if not self.enabled:
            return u_ref
        p, car = self.params, self.car
        if self._backing is not None:
            t0, xy0, steer = self._backing
            gone = float(np.linalg.norm(np.asarray(x[:2], float) - xy0))
            if gone < p.back_distance and t - t0 < p.time_limit and t >= t0:
                v = float(x[3])
                lo, hi = car.input_bounds(x)
                a = car.speed_gain * (-min(p.back_speed, -car.v_min) - v)
                return np.array([float(np.clip(a, lo[0], hi[0])), steer])
            self._backing = None
            self._held_since = None
        if not self.held(x, u_ref, h, grad, offset):
            self._held_since = None
            return u_ref
        if self._held_since is None or t < self._held_since:   # t back: a replayed clock
            self._held_since = t
        if t - self._held_since < p.hold_time:
            return u_ref
        # the opposite lock: reversing with it turns the heading as the nominal's lock does
        # going forward (straight back when the nominal steers straight)
        steer = (-math.copysign(car.tan_max, float(u_ref[1]))
                 if abs(float(u_ref[1])) > 0.1 * car.tan_max else 0.0)
        self._backing = (t, np.asarray(x[:2], float).copy(), steer)
        self.backups += 1
        return self.update(t, x, u_ref, h, grad, offset)
