"""Per-Gaussian CBF safety filter in the style of SAFER-Splat (Chen et al. 2025).

The approach the composite barrier replaces: every Gaussian is an ellipsoid
(semi-axes ``sigma_level * scales``), the robot a ball of radius r_rob; for
each Gaussian, ``h_i = dist(p, E_i) - r_rob`` gives one CBF row, and a QP
over all rows (piqp) filters the nominal command of a 3D double integrator
(``p_dot = v, v_dot = u``):

    min 1/2 |u - u_ref|^2
    s.t. n_i . u >= -(g1 + g2) n_i . v - g1 g2 h_i    for every Gaussian i
         -u_max <= u <= u_max

(the exponential higher-order CBF ``h_ddot + (g1+g2) h_dot + g1 g2 h >= 0``
with ``h_dot = n_i . v`` and ``h_ddot = v^T hess(d_i) v + n_i . u >= n_i . u``:
the distance to a convex set is convex, so dropping the curvature term only
makes the row stricter). If the QP fails or is infeasible the filter brakes
as hard as the bounds allow and says so in the returned info.

Point-to-ellipsoid distance: in the ellipsoid frame, the closest point is
``x_j = a_j^2 y_j / (a_j^2 + t)`` with t >= 0 the root of
``sum_j (a_j y_j / (a_j^2 + t))^2 = 1``; Newton from the lower bound
``max(0, |a y| - a_max^2)`` converges monotonically.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from semsafe_ros.map.gaussians import GaussianMap


@dataclass
class BaselineGains:
    gamma1: float = 2.0     # exponential HOCBF gains (poles of h_ddot + (g1+g2) h_dot + g1 g2 h)
    gamma2: float = 2.0
    u_max: float = 5.0      # per-axis acceleration bound (scene units / s^2)


class PerGaussianCBF:
    """Ellipsoid distances and the one-row-per-Gaussian CBF-QP filter."""

    def __init__(self, gmap: GaussianMap, robot_radius: float = 0.05, opacity_min: float = 0.1,
                 sigma_level: float = 2.0, newton_iters: int = 12):
        keep = gmap.opacity_mask(opacity_min)
        self.means = np.ascontiguousarray(gmap.means[keep])
        self.R = np.ascontiguousarray(gmap.rotations[keep])
        self.axes = np.maximum(sigma_level * gmap.scales[keep], 1e-9)
        self.axes2 = self.axes ** 2
        self.robot_radius = float(robot_radius)
        self.newton_iters = int(newton_iters)
        self._solver = None

    def __len__(self):
        return len(self.means)

    def distances(self, p: np.ndarray):
        """Signed distance from p to every ellipsoid (N,) and its gradient w.r.t. p (N, 3).

        Inside an ellipsoid the distance is negative (scaled radial approximation)."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        if not np.isfinite(p).all():
            raise ValueError('query position contains NaN or inf')
        y = np.einsum('nji,nj->ni', self.R, p - self.means)        # R^T (p - mu)
        a2 = self.axes2
        ay = self.axes * y
        k = np.sqrt(np.einsum('ni,ni->n', y / self.axes, y / self.axes))
        outside = k > 1.0
        t = np.maximum(0.0, np.sqrt(np.einsum('ni,ni->n', ay, ay)) - a2.max(axis=1))
        for _ in range(self.newton_iters):
            den = a2 + t[:, None]
            q = ay / den
            F = np.einsum('ni,ni->n', q, q) - 1.0
            dF = -2.0 * np.einsum('ni,ni->n', q * q, 1.0 / den)
            step = np.divide(F, dF, out=np.zeros_like(F), where=dF < 0.0)  # dF = 0 at a centre
            t = np.maximum(t - step, 0.0)
        x = a2 * y / (a2 + t[:, None])
        diff = y - x
        d = np.sqrt(np.einsum('ni,ni->n', diff, diff))
        n_loc = diff / np.maximum(d, 1e-12)[:, None]
        inside = ~outside
        if inside.any():   # radial direction in the scaled frame, distance ~ (k - 1) a_min
            yi = y[inside] / a2[inside]
            n_loc[inside] = yi / np.maximum(np.linalg.norm(yi, axis=1), 1e-12)[:, None]
            d[inside] = (k[inside] - 1.0) * self.axes[inside].min(axis=1)
        grad = np.einsum('nij,nj->ni', self.R, n_loc)
        return d, grad

    def filter(self, p, v, u_ref, gains: BaselineGains = BaselineGains()):
        """Safe acceleration for the 3D double integrator: (u (3,), info dict)."""
        import piqp
        v = np.asarray(v, dtype=np.float64).reshape(3)
        u_ref = np.asarray(u_ref, dtype=np.float64).reshape(3)
        if not (np.isfinite(v).all() and np.isfinite(u_ref).all()):
            raise ValueError('state or nominal command contains NaN or inf')
        umax = np.full(3, gains.u_max)
        if len(self) == 0:
            return np.clip(u_ref, -umax, umax), {'status': 'solved', 'rows': 0, 'min_h': np.inf}
        d, n = self.distances(p)
        h = d - self.robot_radius
        g1, g2 = gains.gamma1, gains.gamma2
        # n.u >= -(g1+g2) n.v - g1 g2 h   <=>   (-n) u <= (g1+g2) n.v + g1 g2 h
        G = np.asfortranarray(-n)
        hu = (g1 + g2) * (n @ v) + g1 * g2 * h
        solver = piqp.DenseSolver()
        solver.settings.verbose = False
        solver.setup(np.asfortranarray(np.eye(3)), -u_ref, None, None, G, None, hu, -umax, umax)
        status = solver.solve()
        info = {'rows': int(len(h)), 'min_h': float(h.min()), 'status': str(status)}
        if status == piqp.PIQP_SOLVED:
            info['status'] = 'solved'
            return np.array(solver.result.x, dtype=np.float64), info
        # Safe stop: brake along -v as hard as the bounds allow.
        speed = np.linalg.norm(v)
        u = -umax * v / speed if speed > 1e-12 else np.zeros(3)
        info['status'] = f'braking ({status})'
        return np.clip(u, -umax, umax), info


def safer_splat_filter(gmap: GaussianMap, p, v, u_ref, gains: BaselineGains = BaselineGains(),
                       robot_radius: float = 0.05, opacity_min: float = 0.1):
    """One-shot convenience: build the per-Gaussian filter for gmap and filter u_ref."""
    return PerGaussianCBF(gmap, robot_radius, opacity_min).filter(p, v, u_ref, gains)
