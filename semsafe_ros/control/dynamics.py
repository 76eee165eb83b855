"""Control-affine robot models ``x_dot = f(x) + g(x) u`` (paper section IV, DESIGN.md section 5).

Three models, each with its input box (possibly state dependent), an
integrator for simulation, and the "brake as hard as allowed" input the
CBF-QP falls back to:

- :class:`DoubleIntegrator`: 3D, x = (p, v), u = acceleration. Exact integration.
- :class:`Unicycle`: x = (x, y, theta), u = (v, omega), planar at a fixed
  height ``z``. Exact (arc) integration.
- :class:`Ackermann`: kinematic bicycle, x = (x, y, theta, v),
  u = (a, tan(steer)), ``theta_dot = v u_2 / L``; bounded acceleration,
  braking, speed (forward and reverse) and steering. RK4.

Ground robots move in the plane z = ``z`` (the sensor/robot height); only the
x, y components of a 3D barrier gradient act on them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class Dynamics:
    """Interface shared by the models. ``n`` states, ``m`` inputs."""

    name = 'base'
    n = 0
    m = 0

    def f(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def g(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def xdot(self, x, u) -> np.ndarray:
        return self.f(x) + self.g(x) @ u

    def position(self, x) -> np.ndarray:
        """Robot position in the world (3,), the argument of the safety barrier."""
        raise NotImplementedError

    def pose(self, x) -> np.ndarray:
        """(x, y, z, yaw): the argument of the perception barrier."""
        raise NotImplementedError

    def velocity(self, x) -> np.ndarray:
        """World-frame velocity of the position (3,) at state x (for the ground models: at the last input)."""
        raise NotImplementedError

    def input_bounds(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(u_min, u_max) at state x."""
        raise NotImplementedError

    def brake_input(self, x, ascent=None, dt: float = 0.01) -> np.ndarray:
        """The hardest braking input allowed at x, steering toward ``ascent`` (3,) where possible."""
        raise NotImplementedError

    def step(self, x, u, dt: float) -> np.ndarray:
        """Integrate one zero-order-hold step of length dt."""
        raise NotImplementedError


def _rk4(fun, x, u, dt):
    k1 = fun(x, u)
    k2 = fun(x + 0.5 * dt * k1, u)
    k3 = fun(x + 0.5 * dt * k2, u)
    k4 = fun(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass
class DoubleIntegrator(Dynamics):
    """3D double integrator: x = (p, v) in R^6, u = a in the box |a_j| <= a_max."""

    a_max: float = 2.0

    name = 'double-integrator'
    n = 6
    m = 3

    def __post_init__(self):
        if not self.a_max > 0:
            raise ValueError(f'DoubleIntegrator: a_max must be > 0, got {self.a_max}')
        self._g = np.vstack([np.zeros((3, 3)), np.eye(3)])
        self._lo = np.full(3, -self.a_max)
        self._hi = np.full(3, self.a_max)

    def f(self, x):
        return np.concatenate([x[3:6], np.zeros(3)])

    def g(self, x):
        return self._g

    def position(self, x):
        return np.asarray(x[:3], dtype=float)

    def pose(self, x):
        # No yaw state: the camera keeps a fixed world orientation (yaw 0).
        return np.array([x[0], x[1], x[2], 0.0])

    def velocity(self, x):
        return np.asarray(x[3:6], dtype=float)

    def input_bounds(self, x):
        return self._lo, self._hi

    def brake_input(self, x, ascent=None, dt=0.01):
        v = np.asarray(x[3:6], dtype=float)
        if not np.all(np.isfinite(v)):
            return np.zeros(3)
        # Deceleration opposite to v, as hard as the box allows but not past rest within dt.
        sp = float(np.linalg.norm(v))
        if sp < 1e-12:
            return np.zeros(3)
        amax_dir = self.a_max / max(np.abs(v).max() / sp, 1e-12)  # largest |a| along -v inside the box
        mag = min(amax_dir, sp / max(dt, 1e-6))
        return -v / sp * mag

    def step(self, x, u, dt):
        x = np.asarray(x, dtype=float)
        p, v = x[:3], x[3:6]
        u = np.asarray(u, dtype=float)
        return np.concatenate([p + v * dt + 0.5 * u * dt * dt, v + u * dt])


@dataclass
class Unicycle(Dynamics):
    """Unicycle x = (x, y, theta), u = (v, omega), at fixed height z."""

    v_min: float = 0.0
    v_max: float = 0.5
    omega_max: float = 1.5
    z: float = 0.0

    name = 'unicycle'
    n = 3
    m = 2

    def __post_init__(self):
        if not (self.v_min <= 0 <= self.v_max and self.omega_max > 0):
            raise ValueError(f'Unicycle: need v_min <= 0 <= v_max and omega_max > 0, got {self}')
        self._lo = np.array([self.v_min, -self.omega_max])
        self._hi = np.array([self.v_max, self.omega_max])

    def f(self, x):
        return np.zeros(3)

    def g(self, x):
        c, s = math.cos(x[2]), math.sin(x[2])
        return np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])

    def position(self, x):
        return np.array([x[0], x[1], self.z])

    def pose(self, x):
        return np.array([x[0], x[1], self.z, x[2]])

    def velocity(self, x):
        return np.zeros(3)  # velocity is an input, not a state

    def input_bounds(self, x):
        return self._lo, self._hi

    def brake_input(self, x, ascent=None, dt=0.01):
        # Stop (v = 0 keeps h constant) and turn to face the barrier's ascent direction.
        w = 0.0
        if ascent is not None and np.all(np.isfinite(ascent)) and np.all(np.isfinite(x)):
            gx, gy = float(ascent[0]), float(ascent[1])
            if gx * gx + gy * gy > 1e-18:
                err = _wrap(math.atan2(gy, gx) - float(x[2]))
                w = float(np.clip(err / max(dt, 1e-6), -self.omega_max, self.omega_max))
        return np.array([0.0, w])

    def step(self, x, u, dt):
        px, py, th = (float(a) for a in x)
        v, w = float(u[0]), float(u[1])
        if abs(w) < 1e-9:
            px += v * dt * math.cos(th + 0.5 * w * dt)
            py += v * dt * math.sin(th + 0.5 * w * dt)
        else:  # exact arc
            r = v / w
            px += r * (math.sin(th + w * dt) - math.sin(th))
            py -= r * (math.cos(th + w * dt) - math.cos(th))
        return np.array([px, py, _wrap(th + w * dt)])


@dataclass
class Ackermann(Dynamics):
    """Kinematic bicycle x = (x, y, theta, v), u = (a, tan(steer)), at fixed height z.

    ``a_max`` is the largest speed-increasing acceleration, ``a_brake`` the
    largest deceleration (braking authority), both magnitudes; speed stays in
    [v_min, v_max] (v_min < 0 allows reverse) through the state-dependent
    speed-up bounds ``k_v (v_min - v) <= a <= k_v (v_max - v)``. Braking ends at
    rest within a step; reversing starts from rest.
    """

    wheelbase: float = 0.33
    v_min: float = -0.3
    v_max: float = 1.0
    a_max: float = 1.0
    a_brake: float = 2.0
    steer_max: float = 0.45          # [rad]
    speed_gain: float = 5.0          # k_v of the speed-limit bounds [1/s]
    z: float = 0.0

    name = 'ackermann'
    n = 4
    m = 2

    def __post_init__(self):
        if not (self.wheelbase > 0 and self.v_min <= 0 <= self.v_max and self.a_max > 0
                and self.a_brake > 0 and 0 < self.steer_max < math.pi / 2 and self.speed_gain > 0):
            raise ValueError(f'Ackermann: invalid parameters {self}')
        self.tan_max = math.tan(self.steer_max)

    def f(self, x):
        c, s = math.cos(x[2]), math.sin(x[2])
        v = x[3]
        return np.array([v * c, v * s, 0.0, 0.0])

    def g(self, x):
        return np.array([[0.0, 0.0], [0.0, 0.0], [0.0, x[3] / self.wheelbase], [1.0, 0.0]])

    def position(self, x):
        return np.array([x[0], x[1], self.z])

    def pose(self, x):
        return np.array([x[0], x[1], self.z, x[2]])

    def velocity(self, x):
        return np.array([x[3] * math.cos(x[2]), x[3] * math.sin(x[2]), 0.0])

    def input_bounds(self, x):
        v = float(x[3])
        # Speeding up is limited by a_max and the speed limits, slowing down by a_brake
        # (a brake ends at rest: see step()); at rest either direction is speeding up.
        up_fwd = min(self.a_max, max(0.0, self.speed_gain * (self.v_max - v)))
        up_rev = max(-self.a_max, min(0.0, self.speed_gain * (self.v_min - v)))
        if v > 0:
            lo, hi = -self.a_brake, up_fwd
        elif v < 0:
            lo, hi = up_rev, self.a_brake
        else:
            lo, hi = up_rev, up_fwd
        return np.array([lo, -self.tan_max]), np.array([hi, self.tan_max])

    def brake_input(self, x, ascent=None, dt=0.01):
        if not np.all(np.isfinite(x)):
            return np.zeros(2)
        v, th = float(x[3]), float(x[2])
        a = -math.copysign(min(self.a_brake, abs(v) / max(dt, 1e-6)), v) if v != 0 else 0.0
        t = 0.0
        if ascent is not None and np.all(np.isfinite(ascent)) and abs(v) > 1e-9:
            # Turning rate sign that rotates the heading toward the ascent direction
            # (toward its opposite when reversing, since the rear then leads).
            lateral = -float(ascent[0]) * math.sin(th) + float(ascent[1]) * math.cos(th)
            t = math.copysign(self.tan_max, lateral * v) if abs(lateral) > 1e-12 else 0.0
        return np.array([a, t])

    def _rhs(self, x, u):
        c, s = math.cos(x[2]), math.sin(x[2])
        v = x[3]
        return np.array([v * c, v * s, v * u[1] / self.wheelbase, u[0]])

    def step(self, x, u, dt):
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        v0 = x[3]
        # Braking ends at rest: the speed never changes sign during a step with
        # deceleration (a real car stops, it does not reverse on the brake).
        if v0 != 0 and u[0] * v0 < 0 and abs(u[0]) * dt >= abs(v0):
            t_stop = abs(v0 / u[0])
            xs = _rk4(self._rhs, x, u, t_stop)
            xs[3] = 0.0
            xs[2] = _wrap(xs[2])
            return xs
        xn = _rk4(self._rhs, x, u, dt)
        xn[3] = float(np.clip(xn[3], self.v_min, self.v_max))
        xn[2] = _wrap(xn[2])
        return xn


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


MODELS = {'double-integrator': DoubleIntegrator, 'unicycle': Unicycle, 'ackermann': Ackermann}


def make_dynamics(name: str, **kwargs) -> Dynamics:
    """Build a model by its CLI name (``double-integrator``, ``unicycle``, ``ackermann``)."""
    try:
        cls = MODELS[name]
    except KeyError:
        raise ValueError(f'unknown dynamics {name!r}; choose one of {sorted(MODELS)}') from None
    return cls(**kwargs)
