"""The A* grid kept in step with an uncertain Gaussian map (DESIGN.md section 5).

With ``GridParams.risk_inflation`` each obstacle Gaussian is inflated by the
robot radius, the margin and its own AV@R uncertainty term
(:func:`uncertainty_clearance`), so the path keeps off where the barrier's h_s
is 0 near uncertain obstacles. That term is direction-free: it takes the
largest std of Sigma_pos, and a view informs a surface point along its normal
only, so an observed wall keeps its in-plane std and its radius. The barrier
itself is directional; :func:`barrier_cleared` (``check`` of :class:`RiskGrid`)
lets through the cells that only the risk radii block where the barrier's own
clearance min_i rho_i reaches the plain inflation's margin.

Plain numpy; no rclpy (the planner node and the experiments share it).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .planner import OccupancyGrid


def uncertainty_clearance(gmap, params, std: str = 'max') -> np.ndarray:
    """(N,) the barrier's AV@R uncertainty term of each Gaussian, direction-free:
    ``c_eps s`` with Sigma_pos from ``params.uncertainty`` (BarrierParams) as the barrier
    forms it and ``s`` its largest std (``std='max'``: sqrt(lambda_max), the barrier's ``s``
    at its largest) or the std along the Gaussian's normal (``'normal'``; the largest for
    those without one)."""
    from semsafe_ros.safety.avar import c_epsilon, max_std, sym6
    if std not in ('max', 'normal'):
        raise ValueError(f"uncertainty_clearance: std must be 'max' or 'normal', got {std!r}")
    if len(gmap) == 0:
        return np.zeros(0)
    cov = gmap.position_covariance(params.uncertainty)
    s = max_std(sym6(cov))
    if std == 'normal' and gmap.normals is not None:
        n = np.asarray(gmap.normals, float)
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 0.5
        u = n[ok] / norm[ok, None]
        s[ok] = np.sqrt(np.maximum(np.einsum('ni,nij,nj->n', u, cov[ok], u), 0.0))
    return c_epsilon(params.epsilon) * s


def barrier_cleared(grid: OccupancyGrid, barrier, height: float,
                    min_clearance: float) -> np.ndarray:
    """(nx, ny) bool: the grid's risk-band cells where the barrier's clearance
    min_i rho_i at ``height`` is at least ``min_clearance``: passable by the barrier's
    directional AV@R clearance though a direction-free risk radius blocks them."""
    band = grid.risk_band()
    out = np.zeros_like(band)
    ij = np.argwhere(band)
    if len(ij):
        xy = grid.center_of(ij)
        P = np.column_stack([xy, np.full(len(xy), float(height))])
        out[ij[:, 0], ij[:, 1]] = barrier.clear_at(P, min_clearance)
    return out


class RiskGrid:
    """An :class:`OccupancyGrid` that follows the latest map: :meth:`update` takes out the
    previous map's Gaussians and puts in the new one's, each with its uncertainty clearance
    when the grid has ``risk_inflation``; with ``check`` it then clears the risk band where
    the given barrier (built on the same map) lets the robot's centre at ``height`` through
    with clearance ``check_margin`` (default: the grid's ``inflation_margin``)."""

    def __init__(self, grid: OccupancyGrid, barrier_params, std: str = 'max',
                 check: bool = False, height: float = 0.0,
                 check_margin: Optional[float] = None):
        self.grid = grid
        self.barrier_params = barrier_params
        self.std = std
        self.check = bool(check)
        self.height = float(height)
        self.check_margin = (grid.params.inflation_margin if check_margin is None
                             else float(check_margin))
        self._added = None

    def update(self, gmap, barrier=None) -> None:
        g = self.grid
        if self._added is not None:
            g.remove(*self._added)
        self._added = (gmap.means.copy(), gmap.opacity.copy())
        if g.params.risk_inflation:
            self._added += (uncertainty_clearance(gmap, self.barrier_params, self.std),)
        g.add(*self._added)
        if g.params.risk_inflation and self.check and barrier is not None:
            g.clear_risk(barrier_cleared(g, barrier, self.height, self.check_margin))
