"""The car's body as the safety row sees it: balls along its axis, ahead of the rear axle.

The Ackermann model's state is the rear axle; a car reaches ``length - rear_overhang``
ahead of it. :class:`CarFootprint` covers the ``length x width`` rectangle with ``n``
balls of one radius centred on the axis (the simulator's ground-truth body is the same
balls), and :func:`critical_point` evaluates the barrier at each ball centre
``p + d e(theta)`` and returns the lowest, with its offset ``d``: the controller builds its
safety row there (:func:`semsafe_ros.control.rows.safety_row`, ``offset``). The body is
clear when every ball is, i.e. when the lowest h is >= 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Tuple

import numpy as np

from .dynamics import Ackermann


@dataclass(frozen=True)
class CarFootprint:
    length: float                 # [m] bumper to bumper
    width: float                  # [m]
    rear_overhang: float = 0.0    # [m] rear edge behind the rear axle
    n: Optional[int] = None       # balls (default: ceil(length / width))

    def __post_init__(self):
        if not (self.length > 0 and self.width > 0 and self.rear_overhang >= 0
                and self.rear_overhang < self.length and (self.n is None or self.n >= 1)):
            raise ValueError(f'CarFootprint: invalid dimensions {self}')

    @classmethod
    def of(cls, wheelbase: float, radius: float) -> 'CarFootprint':
        """The default car of a wheelbase and a half-width ``radius`` (what the simulator
        gives an Ackermann robot of that ``robot_radius``): 1.5 wheelbases plus the radius
        long, 2 radii wide, its rear edge a quarter wheelbase behind the axle."""
        return cls(1.5 * wheelbase + radius, 2.0 * radius, 0.25 * wheelbase)

    @property
    def count(self) -> int:
        return self.n or max(1, int(math.ceil(self.length / self.width)))

    @property
    def ball_radius(self) -> float:
        """The radius that makes the balls cover the rectangle."""
        return math.hypot(0.5 * self.width, 0.5 * self.length / self.count)

    @property
    def offsets(self) -> np.ndarray:
        """(n,) [m] ball centres ahead of the rear axle."""
        step = self.length / self.count
        return -self.rear_overhang + step * (np.arange(self.count) + 0.5)


def footprint_of(dyn, radius: float) -> Optional[CarFootprint]:
    """The simulator's car of an Ackermann model (:meth:`CarFootprint.of`), or None for the
    point models, whose barrier is the ball of ``radius`` at their position."""
    return CarFootprint.of(dyn.wheelbase, radius) if isinstance(dyn, Ackermann) else None


def body_point(x, offset: float, z: float) -> np.ndarray:
    """The point ``offset`` m ahead of the rear axle of a car at state x = (x, y, theta, v)
    (offset 0: the position itself, for any planar state)."""
    if offset == 0:
        return np.array([x[0], x[1], z], dtype=float)
    return np.array([x[0] + offset * math.cos(x[2]), x[1] + offset * math.sin(x[2]), z])


def critical_point(evaluate: Callable, x, offsets, z: float) -> Tuple[object, float]:
    """(barrier value, offset) of the body point with the lowest certified h (``bound_low``):
    ``evaluate`` maps a position (3,) to a BarrierValue."""
    best, best_d = None, 0.0
    for d in offsets:
        val = evaluate(body_point(x, float(d), z))
        if best is None or not val.bound_low >= best.bound_low:   # NaN wins: it stops the car
            best, best_d = val, float(d)
    return best, best_d
