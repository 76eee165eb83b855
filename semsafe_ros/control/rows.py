"""CBF constraint rows ``a . u >= b`` for each dynamics model (paper eq. 8, 13; DESIGN.md section 5).

The safety barrier h_s(p) is given by its value, gradient and Hessian with
respect to the robot position p (3D). The perception barrier h_p(p, yaw) is
given by its value and its gradient with respect to the pose (x, y, z, yaw).
Derivations are in docs/control.md; in short, with e = (cos th, sin th),
e_perp = (-sin th, cos th), g = grad h_s, H = hess h_s:

- double integrator (relative degree 2, exponential HOCBF with gains k1, k2):
  ``g.u >= -(v^T H v + (k1+k2) g.v + k1 k2 h)``
- unicycle (relative degree 1): ``(g.e) v >= -gamma h``
- Ackermann with acceleration input (relative degree 2 in a, HOCBF):
  ``(g.e) a + (g.e_perp) v^2/L tan(steer) >= -(v^2 e^T H e + (k1+k2) v g.e + k1 k2 h)``

Perception rows are relative degree 1 in the steering/turn-rate input for the
ground robots (the camera turns with the robot, so the yaw derivative enters
through omega or v tan(steer)/L). For the double integrator (no yaw state) the
yaw component is unused and the soft row is the HOCBF of h_p with its Hessian
neglected (h_p comes with a gradient only); it is relaxed by the slack anyway.
All class-K functions are linear; gains are in :class:`RowGains`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .dynamics import Ackermann, DoubleIntegrator, Dynamics, Unicycle


@dataclass
class RowGains:
    gamma_s: float = 1.0    # relative-degree-1 safety gain (unicycle)  [1/s]
    k1: float = 2.0         # HOCBF gains (double integrator, Ackermann): poles at -k1, -k2 [1/s]
    k2: float = 2.0
    gamma_p: float = 1.0    # perception gain (ground robots) [1/s]
    k1_p: float = 1.0       # perception HOCBF gains (double integrator) [1/s]
    k2_p: float = 1.0
    # Curvature budget kappa_bar [1/scene unit] of the relative-degree-2 rows: they ask for
    # kappa_bar |v|^2 more h_ddot than the local Hessian does, i.e. they budget for the
    # barrier's level sets curving toward the robot faster ahead than where it is now (a
    # splat's soft-min is bumpy at the Gaussians' scale). Steady state: h >= kappa_bar |v|^2
    # / (k1 k2), a speed-dependent standoff. 0 gives the plain HOCBF of eq. 14.
    curvature_budget: float = 0.0
    # Braking set (double integrator, see braking_barrier): h_b = h - L D(v) >= 0, D the
    # stopping distance of a brake along -v at braking_decel * a_max plus half a control
    # period of reaction, L a bound on |grad h| along the stopping path.
    braking_decel: float = 1.0      # deceleration budgeted for the stop, fraction of a_max (<= 1)
    lipschitz: float = 1.1          # bound on |grad h_s| (measured <= 1.04 on the tiled plant)
    standoff: float = 0.04          # h the braking row keeps at rest (room to slide) [scene units]

    def __post_init__(self):
        for k, v in vars(self).items():
            if k in ('curvature_budget', 'standoff'):
                ok = isinstance(v, (int, float)) and v >= 0 and math.isfinite(v)
            else:
                ok = isinstance(v, (int, float)) and v > 0 and math.isfinite(v)
            if not ok:
                raise ValueError(f'RowGains.{k} must be a finite {"non-negative" if k in ("curvature_budget", "standoff") else "positive"} number, got {v!r}')
        if self.braking_decel > 1.0:
            raise ValueError(f'RowGains.braking_decel is a fraction of a_max (<= 1), got {self.braking_decel}')


def safety_row(dyn: Dynamics, x, h: float, grad, hess, gains: RowGains, offset: float = 0.0,
               curvature: float = 0.0):
    """(a, b) with the safety condition a . u >= b at state x.

    Ackermann: (h, grad, hess) are the barrier at the body point ``offset`` m ahead of the
    rear axle, c = p + offset e(theta) (0: the axle). Its velocity v (e + s e_perp),
    s = offset u_2 / L, carries the steering at first order, so the exponential HOCBF
    h_ddot + (k1 + k2) h_dot + k1 k2 h >= 0 is affine in u only with the steering of the
    second-order terms held: they take s_h = offset ``curvature`` / L (the curvature input
    tan(steer) expected this step), the first-order term (k1 + k2) h_dot keeps u_2 exact.
    With the steering held over the step (u_2 = curvature, constant) the row is exact
    (test/test_control_body.py); at offset 0 it is the axle's row, whatever ``curvature``.
    """
    grad = np.asarray(grad, dtype=float)
    if isinstance(dyn, DoubleIntegrator):
        v = np.asarray(x[3:6], dtype=float)
        hess = np.asarray(hess, dtype=float)
        hdot = float(grad @ v)
        b = -(float(v @ hess @ v) + (gains.k1 + gains.k2) * hdot + gains.k1 * gains.k2 * h) \
            + gains.curvature_budget * float(v @ v)
        return grad.copy(), b
    c, s = math.cos(x[2]), math.sin(x[2])
    ge = grad[0] * c + grad[1] * s
    if isinstance(dyn, Unicycle):
        return np.array([ge, 0.0]), -gains.gamma_s * h
    if isinstance(dyn, Ackermann):
        v = float(x[3])
        L = dyn.wheelbase
        hess = np.asarray(hess, dtype=float)
        gp = -grad[0] * s + grad[1] * c
        d = float(offset)
        sh = d * float(curvature) / L
        w0, w1 = c - sh * s, s + sh * c               # w = e + s_h e_perp
        wHw = hess[0, 0] * w0 * w0 + 2.0 * hess[0, 1] * w0 * w1 + hess[1, 1] * w1 * w1
        k12 = gains.k1 + gains.k2
        # h_ddot = a (ge + s_h gp) + v^2 w'Hw + (v^2 / L) u_2 (gp - s_h ge), and
        # h_dot = v ge + (v d / L) gp u_2
        a = np.array([ge + sh * gp, (v * v / L) * (gp - sh * ge) + k12 * v * d * gp / L])
        b = -(v * v * wHw + k12 * v * ge + gains.k1 * gains.k2 * h) \
            + gains.curvature_budget * v * v
        return a, b
    raise TypeError(f'no safety row for dynamics {type(dyn).__name__}')


def stopping_distance(dyn: Dynamics, x, gains: RowGains, dt: float) -> float:
    """An upper bound D(v) on the distance the double integrator travels while it brakes
    to rest along -v with ``Dynamics.brake_input`` (sampled every dt) from state x:

        D = |v|^2 / (2 a_b) + |v| dt / 2,   a_b = braking_decel a_max |v| / |v|_inf.

    The brake's magnitude along -v is a_dir = a_max |v| / |v|_inf (the most the box allows
    in that direction, >= a_max) until the last period, which is capped so as to end at
    rest and travels (speed) dt / 2. Each full braking step lowers D by at least the
    distance it travels, and the last one travels at most D: D(x_k) + (distance so far)
    never grows along the stop (tested in test/test_control_braking.py).
    """
    if not isinstance(dyn, DoubleIntegrator):
        raise TypeError(f'no braking set for dynamics {type(dyn).__name__}')
    v = np.asarray(x[3:6], dtype=float)
    sp = float(np.linalg.norm(v))
    if sp <= 0.0:
        return 0.0
    a_b = gains.braking_decel * dyn.a_max * sp / float(np.abs(v).max())
    return sp * sp / (2.0 * a_b) + 0.5 * sp * dt


def braking_barrier(dyn: Dynamics, x, h: float, gains: RowGains, dt: float) -> float:
    """h_b = h - L D(v): a state with h_b >= 0 can brake to rest with h >= 0 all the way
    (h is L-Lipschitz along the straight stopping path of length <= D)."""
    return float(h) - gains.lipschitz * stopping_distance(dyn, x, gains, dt)


def braking_row(dyn: Dynamics, x, h: float, grad, hess, gains: RowGains, dt: float):
    """(a, b): the double integrator's HOCBF row with the braking-distance standoff,

        g . u >= -(v^T H v + (k1 + k2) g . v + k1 k2 (h - L D(v))),

    i.e. the exponential HOCBF of eq. 14 whose zeroth-order term reads h_b = h - L D(v)
    instead of h. Its steady states (h_dot = h_ddot = 0, sliding along a surface) satisfy
    h >= L D(v): they are inside the braking set that the controller's sampled-data
    certificate (``CbfQpController.step(..., certify=...)``) admits, so the certificate only
    steps in where the HOCBF's local model fails (concave corners, input saturation).
    """
    D = stopping_distance(dyn, x, gains, dt)
    a, b = safety_row(dyn, x, h, grad, hess, gains)
    return a, b + gains.k1 * gains.k2 * (gains.standoff + gains.lipschitz * D)


def braking_psi1(dyn: Dynamics, x, h: float, grad, gains: RowGains, dt: float) -> float:
    """psi_1 = g . v + k1 (h - h_0 - L D(v)): the first-order term of the braking row's
    HOCBF (``braking_row`` is ``d/dt psi_1 + k2 psi_1 >= 0`` with D's own rate left out)."""
    v = np.asarray(x[3:6], dtype=float)
    D = stopping_distance(dyn, x, gains, dt)
    return float(np.asarray(grad, float) @ v) + gains.k1 * (float(h) - gains.standoff
                                                             - gains.lipschitz * D)


def perception_row(dyn: Dynamics, x, h_p: float, grad_pose, gains: RowGains):
    """(a, b) with the perception condition a . u + delta >= b (delta >= 0 is the QP's slack)."""
    gp = np.asarray(grad_pose, dtype=float)
    if gp.shape != (4,):
        raise ValueError(f'perception gradient must be (x, y, z, yaw), got shape {gp.shape}')
    if isinstance(dyn, DoubleIntegrator):
        v = np.asarray(x[3:6], dtype=float)
        b = -((gains.k1_p + gains.k2_p) * float(gp[:3] @ v) + gains.k1_p * gains.k2_p * h_p)
        return gp[:3].copy(), b
    c, s = math.cos(x[2]), math.sin(x[2])
    ge = gp[0] * c + gp[1] * s
    if isinstance(dyn, Unicycle):
        return np.array([ge, gp[3]]), -gains.gamma_p * h_p
    if isinstance(dyn, Ackermann):
        v = float(x[3])
        return np.array([0.0, gp[3] * v / dyn.wheelbase]), -gains.gamma_p * h_p - ge * v
    raise TypeError(f'no perception row for dynamics {type(dyn).__name__}')


def barrier_rates(dyn: Dynamics, x, u, grad, hess=None):
    """(h_dot, h_ddot) of a position barrier along x_dot = f + g u (h_ddot None for rel. degree 1).

    Used by tests and diagnostics to check the rows against finite differences.
    """
    grad = np.asarray(grad, dtype=float)
    if isinstance(dyn, DoubleIntegrator):
        v = np.asarray(x[3:6], dtype=float)
        return float(grad @ v), float(v @ np.asarray(hess) @ v + grad @ np.asarray(u))
    c, s = math.cos(x[2]), math.sin(x[2])
    if isinstance(dyn, Unicycle):
        return float((grad[0] * c + grad[1] * s) * u[0]), None
    if isinstance(dyn, Ackermann):
        v = float(x[3])
        hess = np.asarray(hess, dtype=float)
        eHe = hess[0, 0] * c * c + 2.0 * hess[0, 1] * c * s + hess[1, 1] * s * s
        ge, gp = grad[0] * c + grad[1] * s, -grad[0] * s + grad[1] * c
        return v * ge, float(v * v * eHe + ge * u[0] + gp * v * v * u[1] / dyn.wheelbase)
    raise TypeError(type(dyn).__name__)
