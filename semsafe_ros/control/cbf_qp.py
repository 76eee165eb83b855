"""The unified safe-active CBF-QP (paper eq. 14) on piqp's dense solver.

    min_{u, delta}  1/2 |u - u_ref|^2 + lambda_delta/2 delta^2
    s.t.            a_s . u          >= b_s     (safety, never relaxed)
                    a_p . u + delta  >= b_p     (perception, slack delta >= 0)
                    u_min <= u <= u_max,  delta >= 0

One :class:`CbfQpController` per robot: the piqp workspace is set up once
with the problem's fixed sparsity (m + 1 variables, 2 rows) and each
:meth:`CbfQpController.step` only calls ``update`` with the new vectors and
rows, so nothing is re-allocated at 100 Hz. Without a perception barrier the
perception row becomes ``delta >= -1`` (same workspace, never active). piqp is
an interior-point method without a user-supplied primal warm start; reusing
the factorisation workspace is what it offers.

Every returned command is checked (bounds and safety row, with tolerance)
before it leaves; when the safety row is infeasible over the input box, the
solver fails, the check fails or any input is not finite, the controller
returns the model's hardest braking input (steering toward the barrier's
ascent direction where the model can) and says so in ``status``/``ok``. It
never forwards u_ref unchecked.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import piqp

from .dynamics import Ackermann, DoubleIntegrator, Dynamics
from .rows import (RowGains, braking_barrier, braking_psi1, braking_row, perception_row,
                   safety_row)

SOLVED = 'solved'
INFEASIBLE = 'infeasible'          # safety row cannot hold anywhere in the input box
SOLVER_FAILED = 'solver_failed'    # piqp returned a status other than solved
CHECK_FAILED = 'check_failed'      # piqp's answer violated a bound or the safety row
NAN_INPUT = 'nan_input'            # state, reference or barrier not finite: safe stop
UNCERTIFIED = 'uncertified'        # the answer's next sampled state leaves the braking set


@dataclass
class QpParams:
    gains: RowGains = field(default_factory=RowGains)
    lambda_delta: float = 10.0    # weight of the perception slack
    tol: float = 1e-6             # feasibility tolerance of the post-solve check
    dt: float = 0.01              # control period: bounds the braking fallback near rest
    max_iter: int = 50
    # What a failed step returns: 'max_row' = the input maximising the safety row over the
    # box (braking when approaching, steering toward the ascent direction); 'brake' = the
    # model's hardest braking input only.
    fallback: str = 'max_row'
    # The safety row of the double integrator: 'hocbf' (eq. 14) or 'braking' (the HOCBF with
    # the braking-distance standoff h - L D(v) in its zeroth-order term, rows.braking_row).
    # With 'braking' every fallback is the straight brake along -v.
    safety_form: str = 'hocbf'
    # The perception row enters only while h_s >= this [m]: near an obstacle the controller
    # stops trading progress for information (a car steered toward what it wants to see can
    # come to rest at h_s = 0 facing it, where it cannot turn without moving). -inf: always.
    perception_min_h_s: float = -math.inf
    # Opt-in, safety_form='braking' with a certificate only: when the braking row cannot hold
    # anywhere in the input box, retry it with its outer gain k2 raised to 1/dt (the weakest
    # sampled-data form, psi_1 >= 0 at the next sample to first order) before braking; the
    # answer still has to pass the certificate. At a soft-min ridge the Hessian spikes
    # (v^T H v down to -16 on the tiled plant, far from any obstacle) while psi_1 is large:
    # the exponential row asks for more than the box gives and the straight brake was sent.
    relax_infeasible: bool = False
    # Opt-in: the Hessian the relative-degree-2 rows use. 'full' (default): the barrier's
    # Hessian. 'mean': BarrierValue.hessian_mean, the soft-min's weighted mean of the
    # Gaussians' own Hessians without the switching term -beta Cov_w(grad rho_i) (concave,
    # spiking on the ridges between Gaussians, where the exact min has a kink that a
    # row per Gaussian never sees). Only the row's local model changes: meant with the
    # sampled-data certificate, which does not use the curvature (docs/control.md).
    row_hessian: str = 'full'
    # The relative-degree-2 row (the car's HOCBF; not the braking form) that no input in the
    # box can meet at h >= this [m] is retried once with BarrierValue.hessian_mean (the rows
    # 'mean' builds) before the fallback; inf: never (the runs before this setting). At a
    # soft-min ridge the switching term -beta Cov_w(grad rho_i) makes v^T H v ~ -beta |dg|^2
    # over ~1/beta: with the car at 0.5 m/s 0.38-0.71 m from anything the full row was
    # infeasible and the fallback sent full brake and full lock for a step or two. The mean
    # Hessian is the weighted mean of the Gaussians' own second-order terms, the row a
    # per-Gaussian barrier builds in the limit of a sharp soft-min. Below this h the
    # fallback stays (the input that comes closest to the exact row).
    mean_hessian_retry_h: float = 0.1

    def __post_init__(self):
        if not (self.lambda_delta > 0 and self.tol > 0 and self.dt > 0 and self.max_iter > 0):
            raise ValueError(f'invalid QpParams {self}')
        if self.fallback not in ('max_row', 'brake'):
            raise ValueError(f"QpParams.fallback must be 'max_row' or 'brake', got {self.fallback!r}")
        if self.safety_form not in ('hocbf', 'braking'):
            raise ValueError(f"QpParams.safety_form must be 'hocbf' or 'braking', got {self.safety_form!r}")
        if self.row_hessian not in ('full', 'mean'):
            raise ValueError(f"QpParams.row_hessian must be 'full' or 'mean', got {self.row_hessian!r}")
        if math.isnan(self.mean_hessian_retry_h):
            raise ValueError('QpParams.mean_hessian_retry_h must be a number (inf: never)')


@dataclass
class QpResult:
    u: np.ndarray                 # the command to apply (checked, or the braking fallback)
    delta: float                  # perception slack
    status: str
    ok: bool                      # True iff u is the verified QP optimum
    fallback_used: bool
    stop: bool                    # the state was not usable: downstream should command zero speed
    h_s: float
    h_p: Optional[float]
    active: tuple                 # names of active constraints: 'safety', 'perception', 'u_min[j]', 'u_max[j]'; 'safety_relaxed' (QpParams.relax_infeasible), 'safety_mean_hessian' (QpParams.mean_hessian_retry_h)
    solve_ms: float               # piqp update + solve, wall clock
    step_ms: float                # whole step: rows, solve, check
    iterations: int
    u_ref: np.ndarray
    safety_margin: float          # a_s . u - b_s at the returned u (>= 0 when the row holds)

    def to_dict(self) -> dict:
        """Plain-JSON diagnostics (non-finite numbers become None)."""
        def num(v):
            return float(v) if v is not None and math.isfinite(v) else None
        return {'u': [float(v) for v in self.u], 'u_ref': [float(v) for v in self.u_ref],
                'delta': float(self.delta), 'status': self.status, 'ok': bool(self.ok),
                'fallback_used': bool(self.fallback_used), 'stop': bool(self.stop),
                'h_s': num(self.h_s), 'h_p': num(self.h_p), 'active': list(self.active),
                'solve_ms': float(self.solve_ms), 'step_ms': float(self.step_ms),
                'iterations': int(self.iterations), 'safety_margin': num(self.safety_margin)}


def _finite(*arrays) -> bool:
    # Called several times a step on a handful of numbers, so no ufunc reduction (~7 us of
    # dispatch each): plain floats through math, arrays by the Python sum of their entries,
    # which is NaN or inf iff an entry is (or, near 1e308, the sum overflows: no physical
    # state, gradient or input either), without numpy's warnings.
    for a in arrays:
        if a is None:
            continue
        if isinstance(a, float):
            if not math.isfinite(a):
                return False
        elif not math.isfinite(sum(np.asarray(a, dtype=float).ravel().tolist())):
            return False
    return True


def unpack_safety(safety):
    """(h, grad, hess) from a tuple (h, grad, hess[, hess_mean]) or a BarrierValue (whose
    certified ``bound_low`` is used as h)."""
    if hasattr(safety, 'bound_low'):
        return float(safety.bound_low), np.asarray(safety.grad, float), np.asarray(safety.hessian, float)
    h, grad, hess = safety[:3]
    return float(h), np.asarray(grad, float), np.asarray(hess, float)


def _hessian_mean(safety):
    """BarrierValue.hessian_mean, the 4th item of a tuple, or None."""
    if hasattr(safety, 'bound_low'):
        return getattr(safety, 'hessian_mean', None)
    return safety[3] if len(safety) > 3 else None


class CbfQpController:
    """Safety filter for one dynamics model; call :meth:`step` every control period."""

    def __init__(self, dynamics: Dynamics, params: Optional[QpParams] = None):
        self.dyn = dynamics
        self.params = params or QpParams()
        m = dynamics.m
        self._m = m
        self._P = np.asfortranarray(np.diag(np.r_[np.ones(m), self.params.lambda_delta]))
        self._c = np.zeros(m + 1)
        self._G = np.zeros((2, m + 1), order='F')
        self._G[1, m] = 1.0                      # the slack enters the perception row only
        # Lower bounds stay finite: piqp fixes which bounds exist at setup time. Without a
        # perception barrier its row reads delta >= -1, never active.
        self._hl = np.array([0.0, -1.0])
        self._hu = np.array([np.inf, np.inf])
        self._xl = np.zeros(m + 1)
        self._xu = np.full(m + 1, np.inf)
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.verbose = False
        s.max_iter = self.params.max_iter
        lo, hi = dynamics.input_bounds(np.zeros(dynamics.n))
        self._xl[:m], self._xu[:m] = lo, hi
        self._solver.setup(self._P, self._c, None, None, self._G, self._hl, self._hu, self._xl, self._xu)
        self.braking = self.params.safety_form == 'braking'
        self._straight_brake = self.braking
        if self.braking and not isinstance(dynamics, DoubleIntegrator):
            raise ValueError(f"safety_form='braking' is defined for the double integrator, not {dynamics.name}")

    # --- fallback ---------------------------------------------------------------------------
    def _fallback(self, x, grad, status, u_ref, h_s, h_p, t0, stop=False, solve_ms=0.0, iters=0,
                  a_s=None, b_s=None):
        ascent = grad if grad is not None and _finite(grad) else None
        if _finite(x):
            u = self.dyn.brake_input(x, ascent=ascent, dt=self.params.dt)
            lo, hi = self.dyn.input_bounds(x)
            u = np.clip(u, lo, hi)
            # With the braking barrier the backup is the straight brake: its stopping path is
            # what the braking set certifies (a box corner would bend it).
            if (self.params.fallback == 'max_row' and not self._straight_brake
                    and a_s is not None and _finite(a_s, b_s)):
                # The input that comes closest to the safety row: maximise a_s . u over the box;
                # inputs the row does not involve keep the braking value.
                tol = 1e-9 * (1.0 + float(np.abs(a_s).max()))
                u = np.where(a_s > tol, hi, np.where(a_s < -tol, lo, u))
        else:
            u = np.zeros(self._m)
        margin = float(a_s @ u - b_s) if a_s is not None and _finite(a_s, b_s) else float('nan')
        return QpResult(u=u, delta=0.0, status=status, ok=False, fallback_used=True, stop=stop,
                        h_s=h_s, h_p=h_p, active=(), solve_ms=solve_ms,
                        step_ms=(time.perf_counter() - t0) * 1e3, iterations=iters,
                        u_ref=np.asarray(u_ref, float), safety_margin=margin)

    def _certified(self, x, u, certify) -> bool:
        """Is the state one period after applying u in the braking set h - L D(v) >= 0?"""
        if not isinstance(self.dyn, DoubleIntegrator):
            raise ValueError(f'certify is defined for the double integrator, not {self.dyn.name}')
        x_next = self.dyn.step(x, u, self.params.dt)
        val = certify(self.dyn.position(x_next))
        h_next = float(val.bound_low) if hasattr(val, 'bound_low') else float(val)
        if h_next == math.inf:
            return True
        hb = braking_barrier(self.dyn, x_next, h_next, self.params.gains, self.params.dt)
        return math.isfinite(hb) and hb >= 0.0

    # --- one control step -------------------------------------------------------------------
    def step(self, x, u_ref, safety, perception=None, certify=None,
             safety_offset: float = 0.0) -> QpResult:
        """Filter u_ref at state x.

        safety: (h_s, grad (3,), hess (3,3)[, hess_mean (3,3)]) w.r.t. the position, or a
        BarrierValue (hess_mean: its ``hessian_mean``, QpParams.row_hessian and
        mean_hessian_retry_h).
        safety_offset (Ackermann): the barrier is that of the body point this far ahead of
        the rear axle (:func:`semsafe_ros.control.body.critical_point`); the row is built
        there with the nominal's curvature held in its second-order terms
        (:func:`~semsafe_ros.control.rows.safety_row`). 0: the axle.
        perception: None or (h_p, grad w.r.t. (x, y, z, yaw)).
        certify: None, or a callable position (3,) -> certified lower bound of h there (a
        float or a BarrierValue, whose ``bound_low`` is used). Given, the sampled-data check
        runs (double integrator): the answer is sent only if the state it reaches after one
        control period (``QpParams.dt``, the model's own integrator) is in the braking set
        ``h - L D(v) >= 0``; otherwise the controller brakes along -v (status
        ``uncertified``). By induction every state then either is in the set or lies on the
        stopping path of one that is, so h >= 0 holds at every sample, whatever the
        curvature of h, as long as |grad h| <= ``RowGains.lipschitz`` (docs/control.md).
        """
        t0 = time.perf_counter()
        m, tol = self._m, self.params.tol
        self._straight_brake = self.braking or certify is not None
        x = np.asarray(x, dtype=float)
        u_ref = np.asarray(u_ref, dtype=float).reshape(-1)
        h, grad, hess = unpack_safety(safety)
        hess_mean = _hessian_mean(safety)
        if self.params.row_hessian == 'mean' and hess_mean is not None:
            hess = np.asarray(hess_mean, float)
        if perception is not None and not h >= self.params.perception_min_h_s:
            perception = None   # too close for information seeking (QpParams.perception_min_h_s)
        h_p, grad_p = (None, None) if perception is None else (float(perception[0]),
                                                               np.asarray(perception[1], float))
        if x.shape != (self.dyn.n,) or u_ref.shape != (m,):
            raise ValueError(f'{self.dyn.name}: expected x of shape ({self.dyn.n},) and u_ref of '
                             f'shape ({m},), got {x.shape} and {u_ref.shape}')
        # h = +inf with zero derivatives is the barrier of a map without obstacles: no row.
        no_obstacle = h == math.inf and _finite(grad, hess) and not np.any(grad) and not np.any(hess)
        if not _finite(x, u_ref, None if no_obstacle else h, grad, hess, h_p, grad_p):
            return self._fallback(x, grad, NAN_INPUT, u_ref, h, h_p, t0, stop=True)

        if safety_offset and (not isinstance(self.dyn, Ackermann)
                              or not math.isfinite(safety_offset)):
            raise ValueError(f'safety_offset is a finite body-point offset of the Ackermann '
                             f'model, got {safety_offset!r} for {self.dyn.name}')

        def row(hess):
            if no_obstacle:
                return np.zeros(m), -1.0
            if self.braking:
                return braking_row(self.dyn, x, h, grad, hess, self.params.gains, self.params.dt)
            if safety_offset:
                kappa = min(max(float(u_ref[1]), -self.dyn.tan_max), self.dyn.tan_max)
                return safety_row(self.dyn, x, h, grad, hess, self.params.gains,
                                  offset=safety_offset, curvature=kappa)
            return safety_row(self.dyn, x, h, grad, hess, self.params.gains)

        a_s, b_s = row(hess)
        lo, hi = self.dyn.input_bounds(x)
        # Best achievable a_s . u over the box: if it is short of b_s no input keeps the row.
        best = float(np.maximum(a_s * lo, a_s * hi).sum())
        relaxed = mean_retry = False
        if (best < b_s - tol and not self.braking and not no_obstacle
                and h >= self.params.mean_hessian_retry_h and self.params.row_hessian == 'full'
                and hess_mean is not None and _finite(hess_mean)):
            # QpParams.mean_hessian_retry_h: the ridge's switching term out of the row
            a_m, b_m = row(np.asarray(hess_mean, float))
            best_m = float(np.maximum(a_m * lo, a_m * hi).sum())
            if best_m >= b_m - tol:
                a_s, b_s, best, mean_retry = a_m, b_m, best_m, True
        if best < b_s - tol and self.braking and self.params.relax_infeasible \
                and certify is not None and not no_obstacle:
            # QpParams.relax_infeasible: d/dt psi_1 + k2 psi_1 >= 0 becomes
            # d/dt psi_1 + psi_1 / dt >= 0 (only ever weaker: psi_1 > 0 and 1/dt > k2).
            g = self.params.gains
            psi1 = braking_psi1(self.dyn, x, h, grad, g, self.params.dt)
            b_r = b_s - max(1.0 / self.params.dt - g.k2, 0.0) * max(psi1, 0.0)
            if best >= b_r - tol:
                b_s, relaxed = b_r, True
        if best < b_s - tol:
            return self._fallback(x, grad, INFEASIBLE, u_ref, h, h_p, t0, a_s=a_s, b_s=b_s)

        G, hl = self._G, self._hl
        G[0, :m] = a_s
        hl[0] = b_s
        if perception is not None:
            a_p, b_p = perception_row(self.dyn, x, h_p, grad_p, self.params.gains)
            G[1, :m] = a_p
            hl[1] = b_p
        else:
            G[1, :m] = 0.0
            hl[1] = -1.0
        self._c[:m] = -u_ref
        self._xl[:m], self._xu[:m] = lo, hi

        ts = time.perf_counter()
        self._solver.update(c=self._c, G=G, h_l=hl, x_l=self._xl, x_u=self._xu)
        status = self._solver.solve()
        solve_ms = (time.perf_counter() - ts) * 1e3
        res = self._solver.result
        iters = int(res.info.iter)
        if status != piqp.PIQP_SOLVED:
            return self._fallback(x, grad, SOLVER_FAILED, u_ref, h, h_p, t0, solve_ms=solve_ms,
                                  iters=iters, a_s=a_s, b_s=b_s)
        z = np.array(res.x)
        u = np.minimum(np.maximum(z[:m], lo), hi)   # np.clip's wrapper costs more here
        # Given u the optimal slack is exact; an interior-point delta at an active bound
        # with zero multiplier only converges like sqrt(mu).
        delta = max(float(b_p - a_p @ u), 0.0) if perception is not None else 0.0
        margin = float(a_s @ u - b_s)
        scale = 1.0 + abs(b_s) + float(np.abs(a_s).sum())
        if not (_finite(u) and margin >= -tol * scale and (np.abs(z[:m] - u) <= 1e-5 * (1 + np.abs(u))).all()):
            return self._fallback(x, grad, CHECK_FAILED, u_ref, h, h_p, t0, solve_ms=solve_ms,
                                  iters=iters, a_s=a_s, b_s=b_s)

        if certify is not None and not no_obstacle and not self._certified(x, u, certify):
            return self._fallback(x, grad, UNCERTIFIED, u_ref, h, h_p, t0, solve_ms=solve_ms,
                                  iters=iters, a_s=a_s, b_s=b_s)

        act_tol = 1e-5 * scale
        active = []
        if margin <= act_tol:
            active.append('safety')
        if relaxed:
            active.append('safety_relaxed')
        if mean_retry:
            active.append('safety_mean_hessian')
        if perception is not None and (delta > 1e-6 or float(G[1, :m] @ u) + delta - hl[1] <= act_tol):
            active.append('perception')
        span = np.maximum(hi - lo, 1e-12)
        for j in range(m):
            if u[j] - lo[j] <= 1e-6 * span[j]:
                active.append(f'u_min[{j}]')
            elif hi[j] - u[j] <= 1e-6 * span[j]:
                active.append(f'u_max[{j}]')
        return QpResult(u=u, delta=delta, status=SOLVED, ok=True, fallback_used=False, stop=False,
                        h_s=h, h_p=h_p, active=tuple(active), solve_ms=solve_ms,
                        step_ms=(time.perf_counter() - t0) * 1e3, iterations=iters,
                        u_ref=u_ref, safety_margin=margin)
