"""The composite soft-min safety barrier h_s (paper eq. 5-9, DESIGN.md section 3).

``h_s(p) = -(1/beta) log sum_i exp(-beta rho_i(p))`` over the Gaussians that
pass the opacity filter, evaluated in the shifted (log-sum-exp) form, with its
gradient ``sum_i w_i grad rho_i`` and Hessian
``sum_i w_i hess rho_i - beta (sum_i w_i g_i g_i^T - grad h grad h^T)``.

Two evaluation modes:

* certified-culled (default): a :class:`~semsafe_ros.safety.index.CellIndex`
  picks the Gaussians whose soft-min mass is not provably negligible; the
  skipped mass is bounded, giving ``bound_low <= exact h_s <= bound_high``
  with ``bound_high - bound_low <= tolerance``. Controllers use ``bound_low``.
* exact: every Gaussian's clearance is computed; exponentials are taken for
  those within ``(40 + log n)/beta`` of the minimum and the rest (total below
  e^-40 relative, i.e. below double precision) is bounded in ``bound_low``, so
  the interval has width ~1e-20.

In both modes, derivative terms of Gaussians whose soft-min weight is below
``DERIV_WEIGHT_FLOOR`` (1e-14) are dropped (total effect below 1e-14 n |g|).

The beta rule (docs/safety.md): unless ``beta`` is given,
``beta = log(M) / margin`` with M the number of Gaussians that pass the
opacity filter, so that ``min rho - margin <= h_s <= min rho`` holds on any
map (paper eq. 9). It is recomputed when the map grows.

An empty map (or one where every Gaussian is filtered out) has no obstacle:
``h_s = min_rho = bound_low = bound_high = +inf``, zero gradient and Hessian.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from semsafe_ros.compiled import optional_kernels
from semsafe_ros.map.gaussians import (GaussianMap, PositionUncertainty,
                                       regularised_inverse, sigmoid)

from .avar import (M_FLOOR, S2_FLOOR, SYM6, SYM6_COLS, SYM6_ROWS, c_epsilon, clearance_terms,
                   sym6, sym6_to_matrices)
from .index import CellIndex, smax_bound

DERIV_WEIGHT_FLOOR = 1e-14
BACKENDS = ('auto', 'numba', 'numpy')


@dataclass
class BarrierParams:
    epsilon: float = 0.1          # AV@R level; c = 1 - epsilon = 0.90
    beta: float | None = None     # None: beta = log(M) / margin (the documented rule)
    robot_radius: float = 0.05    # r_rob, scene units
    opacity_min: float = 0.1      # Gaussians below this opacity are not obstacles
    tolerance: float = 1e-4       # certified interval width (scene units)
    uncertainty: PositionUncertainty = field(default_factory=PositionUncertainty)
    margin: float = 0.02          # tolerated soft-min conservatism log(M)/beta (scene units)
    cell_size: float | None = None  # index cell edge; None: chosen from the map
    # single-query culled path: 'numba' (compiled, safety/kernels.py), 'numpy', or 'auto'
    # (numba where it imports); batches and the exact path are numpy either way
    backend: str = 'auto'

    def __post_init__(self):
        c_epsilon(self.epsilon)  # validates epsilon
        if self.beta is not None and not (self.beta > 0 and math.isfinite(self.beta)):
            raise ValueError(f'beta must be a positive finite number, got {self.beta}')
        if not (self.robot_radius >= 0 and math.isfinite(self.robot_radius)):
            raise ValueError(f'robot_radius must be >= 0, got {self.robot_radius}')
        if not (self.tolerance > 0 and math.isfinite(self.tolerance)):
            raise ValueError(f'tolerance must be > 0, got {self.tolerance}')
        if not self.margin > 0:
            raise ValueError(f'margin must be > 0, got {self.margin}')
        if self.cell_size is not None and not self.cell_size > 0:
            raise ValueError(f'cell_size must be > 0, got {self.cell_size}')
        if self.backend not in BACKENDS:
            raise ValueError(f'backend must be one of {BACKENDS}, got {self.backend!r}')

    def beta_for(self, n_gaussians: int) -> float:
        """The beta rule: the given beta, else log(max(M, 2)) / margin."""
        if self.beta is not None:
            return float(self.beta)
        return math.log(max(int(n_gaussians), 2)) / self.margin


@dataclass
class BarrierValue:
    h_s: float            # best estimate (exact when exact=True)
    grad: np.ndarray      # (3,) d h_s / d p
    hessian: np.ndarray   # (3,3)
    min_rho: float        # certified min_i rho_i
    bound_low: float      # certified: bound_low <= exact h_s <= bound_high
    bound_high: float
    evaluated: int        # Gaussians evaluated
    total: int            # Gaussians in the (opacity-filtered) map
    position: np.ndarray  # (3,) where it was evaluated
    beta: float
    # sum_i w_i hess rho_i: ``hessian`` without the soft-min's switching term
    # -beta (sum_i w_i g_i g_i^T - grad grad^T), which is negative semidefinite and spikes on
    # the ridges where the dominant Gaussian changes (None where not computed)
    hessian_mean: np.ndarray = None

    def to_dict(self) -> dict:
        return {'h_s': float(self.h_s), 'grad': [float(x) for x in self.grad],
                'hessian': [[float(x) for x in row] for row in self.hessian],
                'min_rho': float(self.min_rho), 'bound_low': float(self.bound_low),
                'bound_high': float(self.bound_high), 'evaluated': int(self.evaluated),
                'total': int(self.total), 'position': [float(x) for x in self.position],
                'beta': float(self.beta)}


def _load_kernel(backend: str):
    """The compiled single-query module for ``backend`` (None: numpy)."""
    if backend == 'numpy':
        return None
    return optional_kernels('semsafe_ros.safety.kernels', 'barrier backend numba',
                            required=backend == 'numba')


def warm_up(backend: str = 'auto'):
    """Load (or compile) the compiled single query that ``backend`` uses, before the first
    query: numba holds the GIL while it compiles. Seconds it took; None on the numpy path."""
    kernels = _load_kernel(backend)
    return None if kernels is None else kernels.compile_kernels()


MAX_QUERY_COORD = 1e9   # |coordinate| bound of a query: squared distances stay finite


def _as_points(P) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 1:
        P = P.reshape(1, -1)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f'query positions must be (3,) or (K, 3), got shape {P.shape}')
    if not np.isfinite(P).all():
        raise ValueError('query position contains NaN or inf')
    if P.size and np.abs(P).max() > MAX_QUERY_COORD:
        raise ValueError(f'query position {np.abs(P).max():.3g} from the origin is beyond '
                         f'{MAX_QUERY_COORD:.0e}: its squared distances would overflow')
    return P


def gaussian_rows(gmap: GaussianMap, rows: np.ndarray, params: BarrierParams):
    """Per-Gaussian quantities the barrier needs for the given map rows:
    (means, total covariance Sigma_geo + Sigma_pos in SYM6 order, kappa, smax bound).
    Computed from the rows alone (no full-map temporaries), so updates stay cheap."""
    rows = np.asarray(rows, dtype=np.int64)
    means = gmap.means[rows]
    ls = gmap.log_scales[rows]
    s6 = geometric_sym6(gmap.quats[rows], ls)
    unc = params.uncertainty
    if gmap.info is None:
        tr_pos = np.full(len(rows), 3.0 * unc.prior_var)
        if unc.prior_var:
            s6[:, :3] += unc.prior_var
    else:
        pos = unc.noise_var * regularised_inverse(gmap.info[rows], unc.reg)
        s6 += sym6(pos)
        tr_pos = np.trace(pos, axis1=1, axis2=2)
    kappa = np.ones(len(rows)) if gmap.kappa is None else gmap.kappa[rows]
    if len(kappa) and not (kappa > 0).all():
        raise ValueError('GaussianMap.kappa must be > 0 (smaller = more hazardous)')
    smax = smax_bound(np.exp(ls.max(axis=1)) if len(rows) else np.zeros(0), tr_pos)
    return means, s6, np.asarray(kappa, dtype=np.float64), smax


def geometric_sym6(quats: np.ndarray, log_scales: np.ndarray) -> np.ndarray:
    """Sigma_geo = R diag(exp(2 log_s)) R^T as (N, 6) SYM6 entries, straight from the
    (normalised) quaternions: no (N, 3, 3) temporaries (10x faster than einsum on 3x3s)."""
    q = np.asarray(quats, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    R = ((1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)),
         (2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)),
         (2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)))
    s2 = np.exp(2.0 * np.asarray(log_scales, dtype=np.float64))
    out = np.empty((len(q), 6))
    for k, (a, b) in enumerate(SYM6):
        out[:, k] = (R[a][0] * R[b][0] * s2[:, 0] + R[a][1] * R[b][1] * s2[:, 1]
                     + R[a][2] * R[b][2] * s2[:, 2])
    return out


def _opaque(gmap: GaussianMap, rows: np.ndarray, opacity_min: float) -> np.ndarray:
    return sigmoid(gmap.opacity_logits[rows]) >= opacity_min


# the map fields the barrier reads: a change anywhere else needs no index update
BARRIER_FIELDS = ('means', 'quats', 'log_scales', 'opacity_logits', 'kappa', 'info')


def changed_rows(old, new):
    """Indices of the rows of ``old`` that differ in ``new`` (barrier fields only),
    or None when ``new`` does not extend ``old`` (fewer rows, or a barrier field
    present in one map and not the other): then the barrier must be rebuilt."""
    n_old = len(old)
    if n_old == 0 or len(new) < n_old:   # nothing to update from: build
        return None
    diff = np.zeros(n_old, bool)
    for name in BARRIER_FIELDS:
        a, b = getattr(old, name), getattr(new, name)
        if (a is None) != (b is None):
            return None
        if a is None:
            continue
        d = a != b[:n_old]
        diff |= d.reshape(n_old, -1).any(axis=1)
    return np.nonzero(diff)[0]


class SafetyBarrier:
    """h_s over a Gaussian map with a certified-culling index (see module doc)."""

    def __init__(self, gmap: GaussianMap, params: BarrierParams = BarrierParams()):
        self.params = params
        self.c_eps = c_epsilon(params.epsilon)
        # a flag, not the module: barriers are deep-copied and pickled (workers, snapshots)
        self._compiled = _load_kernel(params.backend) is not None
        self._build(gmap)

    # ---- map handling ------------------------------------------------------
    def _build(self, gmap: GaussianMap) -> None:
        gmap.validate()
        rows = np.nonzero(gmap.opacity_mask(self.params.opacity_min))[0]
        means, s6, kappa, smax = gaussian_rows(gmap, rows, self.params)
        self.index = CellIndex(means, s6, kappa, smax, rows, self.c_eps,
                               self.params.robot_radius, self.params.cell_size, len(gmap))
        self._n_map = len(gmap)

    def rebuild(self, gmap: GaussianMap) -> None:
        """Full rebuild (tightens bounds loosened by incremental updates)."""
        self._build(gmap)

    def update(self, gmap: GaussianMap, changed: np.ndarray | None = None) -> None:
        """Bring the index up to date with ``gmap`` without a full rebuild.

        Rows at or beyond the previously seen map length are new (a growing map
        appends). ``changed`` (indices or a boolean mask over the map) names
        existing rows whose mean, covariance, information, opacity or kappa
        changed; ``None`` means no existing row changed. A map that shrank is
        rebuilt.
        """
        n_old, n = self._n_map, len(gmap)
        if n < n_old:
            self._build(gmap)
            return
        omin = self.params.opacity_min
        if changed is not None:
            changed = np.asarray(changed)
            if changed.dtype == bool:
                changed = np.nonzero(changed)[0]
            changed = changed.astype(np.int64)
            if len(changed) and (changed.min() < 0 or changed.max() >= n):
                raise ValueError('update: changed indices out of range of the map')
            changed = np.unique(changed[changed < n_old])
        else:
            changed = np.zeros(0, np.int64)
        fresh = np.arange(n_old, n)
        idx = self.index
        if len(idx.slot_of) < n:
            idx.slot_of = np.concatenate([idx.slot_of, np.full(n - len(idx.slot_of), -1,
                                                               np.int64)])
        if len(changed):
            slots = idx.slot_of[changed]
            have = slots >= 0
            if have.any():
                ch = changed[have]
                means, s6, kappa, smax = gaussian_rows(gmap, ch, self.params)
                if not np.isfinite(means).all() or not np.isfinite(s6).all():
                    raise ValueError('update: changed Gaussians have non-finite values')
                idx.modify(slots[have], means, s6, kappa, smax, _opaque(gmap, ch, omin))
            # previously filtered rows that now count are indexed like new ones
            back = changed[~have]
            fresh = np.concatenate([back[_opaque(gmap, back, omin)], fresh])
        fresh = fresh[_opaque(gmap, fresh, omin)]
        if len(fresh):
            means, s6, kappa, smax = gaussian_rows(gmap, fresh, self.params)
            if not (np.isfinite(means).all() and np.isfinite(s6).all()):
                raise ValueError('update: new Gaussians have non-finite values')
            idx.append(means, s6, kappa, smax, fresh, n)
        self._n_map = n

    @property
    def total(self) -> int:
        return int(self.index.n_alive)

    @property
    def beta(self) -> float:
        return self.params.beta_for(self.total)

    # ---- evaluation ----------------------------------------------------------
    def evaluate(self, p, exact: bool = False) -> BarrierValue:
        P = _as_points(p)
        if P.shape[0] != 1:
            raise ValueError(f'evaluate takes one position, got {P.shape[0]}; use evaluate_batch')
        out = self.evaluate_batch(P, exact)
        return BarrierValue(h_s=float(out['h_s'][0]), grad=out['grad'][0],
                            hessian=out['hessian'][0], min_rho=float(out['min_rho'][0]),
                            hessian_mean=out['hessian_mean'][0],
                            bound_low=float(out['bound_low'][0]),
                            bound_high=float(out['bound_high'][0]),
                            evaluated=int(out['evaluated'][0]), total=self.total,
                            position=P[0].copy(), beta=self.beta)

    def evaluate_batch(self, P, exact: bool = False, chunk: int | None = None) -> dict:
        """h_s, grad (K,3), hessian (K,3,3), min_rho, bound_low, bound_high, evaluated per row of P."""
        P = _as_points(P)
        K = P.shape[0]
        beta = self.beta
        if self.total == 0:
            inf = np.full(K, np.inf)
            return {'h_s': inf, 'grad': np.zeros((K, 3)), 'hessian': np.zeros((K, 3, 3)),
                    'hessian_mean': np.zeros((K, 3, 3)),
                    'min_rho': inf.copy(), 'bound_low': inf.copy(), 'bound_high': inf.copy(),
                    'evaluated': np.zeros(K, np.int64), 'total': self.total, 'beta': beta}
        idx = self.index
        if K == 1 and not exact and self._compiled:
            return self._query_compiled(P[0], beta)
        if exact:   # one query at a time through the preallocated all-rows path
            parts = [self._softmin(P[k:k + 1], None, None, np.full(1, -np.inf), beta)
                     for k in range(K)]
        else:
            if chunk is None:  # keep the (K, blocks) temporaries to a few tens of MB
                chunk = max(1, int(2_000_000 // max(idx.n_blocks + len(idx.loose), 1)))
            parts = []
            for k0 in range(0, K, chunk):
                Pk = P[k0:k0 + chunk]
                q, rows, log_skipped = idx.select(Pk, beta, self.params.tolerance)
                parts.append(self._softmin(Pk, q, rows, log_skipped, beta))
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        out['total'] = self.total
        out['beta'] = beta
        return out

    @property
    def backend(self) -> str:
        """The single-query culled path in use: 'numba' or 'numpy'."""
        return 'numba' if self._compiled else 'numpy'

    def _query_compiled(self, p, beta) -> dict:
        """kernels.query_one: select + _softmin for one query, in one compiled pass."""
        from . import kernels as k
        idx = self.index
        st = idx.store
        cat = np.ascontiguousarray
        out = np.empty(k.OUT_SIZE)
        log_b = idx.log_budget(beta, self.params.tolerance)
        k.query_one(cat(p, dtype=np.float64), beta, log_b, DERIV_WEIGHT_FLOOR, self.c_eps,
                    float(self.params.robot_radius), idx.uniform_kappa, idx.kappa_const,
                    idx.n_alive < st.n,
                    cat(idx.b_lo), cat(idx.b_hi), cat(idx.b_lo_in), cat(idx.b_hi_in),
                    cat(idx.b_rmax), cat(idx.b_kmin), cat(idx.b_kmax), cat(idx.b_log_count),
                    cat(idx.block_cell_start), cat(idx.block_cell_end),
                    cat(idx.lo), cat(idx.hi), cat(idx.lo_in), cat(idx.hi_in), cat(idx.rmax),
                    cat(idx.kmin), cat(idx.kmax), cat(idx.log_count), cat(idx.loose),
                    cat(idx.main_start), cat(idx.main_end), cat(idx.delta_start),
                    cat(idx.delta_end), st._means, st._s6, st._kappa, st._logw, out)
        h = out[k.OUT_H:k.OUT_H + 1].copy()
        return {'h_s': h, 'grad': out[None, k.OUT_GRAD:k.OUT_GRAD + 3].copy(),
                'hessian': sym6_to_matrices(out[k.OUT_HESS6:k.OUT_HESS6 + 6]),
                'hessian_mean': sym6_to_matrices(out[k.OUT_HMEAN6:k.OUT_HMEAN6 + 6]), 'min_rho': out[k.OUT_MIN_RHO:k.OUT_MIN_RHO + 1].copy(),
                'bound_low': out[k.OUT_LOW:k.OUT_LOW + 1].copy(), 'bound_high': h.copy(),
                'evaluated': np.array([int(out[k.OUT_EVALUATED])], np.int64),
                'total': self.total, 'beta': beta}

    def _softmin(self, P, q, rows, log_skipped, beta) -> dict:
        """Shifted log-sum-exp over (query, row) pairs sorted by query (rows=None: all rows,
        one query)."""
        K = len(P)
        idx = self.index
        st = idx.store
        if rows is None:
            rho = self._exact_rho(P[0])
        else:
            r = (P[q].T if K > 1 else P[0][:, None]) - st.means[:, rows]
            kv = idx.kappa_const if idx.uniform_kappa else st.kappa[rows]
            rho = clearance_terms(r, st.s6[:, rows], kv, self.c_eps, self.params.robot_radius,
                                  order=0)
            if idx.n_alive < st.n:
                rho -= st.logw[rows]               # rows that no longer count: rho = +inf
        if K == 1:
            # Only rows within (40 + log n)/beta of the minimum get an exponential: the others
            # have weight < e^-40 / n each and their total, below double precision, is added
            # to the skipped mass so the certificate stays exact.
            n = len(rho)
            mn = float(rho.min())
            zmax = np.array([-beta * mn])
            min_rho = np.array([mn])
            evaluated = np.array([n])
            cut_z = 40.0 + math.log(max(n, 1))
            near = np.nonzero(rho <= mn + cut_z / beta)[0]
            e = np.exp((mn - rho[near]) * beta)
            S = np.array([e.sum()])
            far = n - len(near)
            if far:
                log_skipped = np.logaddexp(log_skipped, math.log(far) - cut_z - beta * mn)
            keep = near[e > DERIV_WEIGHT_FLOOR]
            e_keep = e[e > DERIV_WEIGHT_FLOOR]
        else:
            z = rho * -beta
            starts = np.searchsorted(q, np.arange(K))
            zmax = np.maximum.reduceat(z, starts)
            e = np.exp(z - zmax[q])
            S = np.add.reduceat(e, starts)
            min_rho = np.minimum.reduceat(rho, starts)
            evaluated = np.diff(np.append(starts, len(q)))
            keep = np.nonzero(e > DERIV_WEIGHT_FLOOR)[0]
            e_keep = e[keep]
        with np.errstate(divide='ignore'):
            log_s = zmax + np.log(S)
        h = -log_s / beta
        low = -np.logaddexp(log_s, log_skipped) / beta
        # Derivatives only where the weight is representable.
        rk = keep if rows is None else rows[keep]
        pk = P[0][:, None] if K == 1 else P[q[keep]].T
        _, g, H6 = clearance_terms(pk - st.means[:, rk], st.s6[:, rk], st.kappa[rk], self.c_eps,
                                   self.params.robot_radius, order=2)
        gg6 = g[SYM6_ROWS] * g[SYM6_COLS]
        if K == 1:
            w = e_keep / S[0]
            hm6 = (H6 @ w)[None]
            H6 -= beta * gg6
            grad = (g @ w)[None]
            hs6 = (H6 @ w)[None]
        else:
            qk = q[keep]
            w = e_keep / S[qk]
            hm6 = np.stack([np.bincount(qk, weights=H6[k] * w, minlength=K) for k in range(6)],
                           axis=1)
            H6 -= beta * gg6
            grad = np.stack([np.bincount(qk, weights=g[k] * w, minlength=K) for k in range(3)],
                            axis=1)
            hs6 = np.stack([np.bincount(qk, weights=H6[k] * w, minlength=K) for k in range(6)],
                           axis=1)
        hs6 += beta * grad[:, SYM6_ROWS] * grad[:, SYM6_COLS]
        # hessian_mean, sum_i w_i hess rho_i: the Hessian without the switching term
        # -beta (sum_i w_i g_i g_i^T - grad grad^T) (negative semidefinite; large at ridges)
        return {'h_s': h, 'grad': grad, 'hessian': sym6_to_matrices(hs6),
                'hessian_mean': sym6_to_matrices(hm6), 'min_rho': min_rho,
                'bound_low': np.minimum(low, h), 'bound_high': h.copy(),
                'evaluated': evaluated.astype(np.int64)}

    def _exact_rho(self, p) -> np.ndarray:
        """rho of every stored row at one position (dead rows +inf), in preallocated buffers:
        large fresh temporaries cost page faults that dominate the exact path otherwise."""
        st = self.index.store
        n = st.n
        ws = getattr(self, '_ws', None)
        if ws is None or ws.shape[1] < n:
            ws = self._ws = np.empty((6, max(n, 1)))
        r0, r1, r2, t, qq, tmp = (w[:n] for w in ws)
        M, S = st.means, st.s6
        np.subtract(p[0], M[0], out=r0)
        np.subtract(p[1], M[1], out=r1)
        np.subtract(p[2], M[2], out=r2)
        np.multiply(r0, r0, out=t)
        t += np.multiply(r1, r1, out=tmp)
        t += np.multiply(r2, r2, out=tmp)
        if (t < M_FLOOR * M_FLOOR).any():          # robot on a mean: the general kernel
            r = np.stack([r0, r1, r2])
            kv = self.index.kappa_const if self.index.uniform_kappa else st.kappa
            rho = clearance_terms(r, S, kv, self.c_eps, self.params.robot_radius, order=0)
            return rho - st.logw if self.index.n_alive < n else rho
        np.multiply(S[3], r1, out=qq)              # cross terms: 2 (S01 r1 + S02 r2) r0 + 2 S12 r1 r2
        qq += np.multiply(S[4], r2, out=tmp)
        qq *= r0
        qq += np.multiply(np.multiply(S[5], r1, out=tmp), r2, out=tmp)
        qq *= 2.0
        for k, rk in ((0, r0), (1, r1), (2, r2)):
            qq += np.multiply(np.multiply(S[k], rk, out=tmp), rk, out=tmp)
        qq /= t
        np.maximum(qq, S2_FLOOR, out=qq)
        np.sqrt(qq, out=qq)
        np.sqrt(t, out=t)
        qq *= self.c_eps
        t -= qq
        t -= self.params.robot_radius
        if not self.index.uniform_kappa or self.index.kappa_const != 1.0:
            t *= st.kappa
        if self.index.n_alive < n:
            t -= st.logw
        return t

    def _rho_rows(self, P, q, rows):
        st = self.index.store
        r = (P[q].T if len(P) > 1 else P[0][:, None]) - st.means[:, rows]
        return clearance_terms(r, st.s6[:, rows], st.kappa[rows], self.c_eps,
                               self.params.robot_radius, order=0) - st.logw[rows]

    # ---- other queries ---------------------------------------------------------
    def attention(self, p, top_k: int | None = None):
        """Soft-min weights (paper eq. 10) for visualisation: (map indices, weights),
        largest first. Culled Gaussians are omitted (their weight is certified tiny)."""
        P = _as_points(p)[:1]
        if self.total == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        beta = self.beta
        q, rows, _ = self.index.select(P, beta, self.params.tolerance)
        st = self.index.store
        z = -beta * self._rho_rows(P, q, rows)
        e = np.exp(z - z.max())
        w = e / e.sum()
        order = np.argsort(-w, kind='stable')
        if top_k is not None:
            order = order[:int(top_k)]
        return st.src[rows[order]].copy(), w[order]

    def clear_at(self, P, threshold: float) -> np.ndarray:
        """(K,) bool: whether min_i rho_i >= ``threshold`` at each row of P, with the rho of
        :meth:`min_rho`. rho_i < threshold needs |p - mu_i| < threshold / kappa_i + r +
        c_eps s_max,i (the row's reach), so only the (point, Gaussian) pairs within reach,
        found by two KD-trees, are evaluated: for many points against one threshold (an A*
        grid's cells) several times faster than min_rho's cell index."""
        from scipy.spatial import cKDTree
        P = _as_points(P)
        st = self.index.store
        alive = np.nonzero(np.isfinite(st.logw))[0]
        out = np.ones(len(P), bool)
        if len(alive) == 0 or len(P) == 0:
            return out
        reach = max(threshold, 0.0) / st.kappa[alive] + st.rad[alive]
        pairs = cKDTree(P).sparse_distance_matrix(cKDTree(st.means[:, alive].T),
                                                  float(reach.max()), output_type='ndarray')
        q, j = pairs['i'].astype(np.int64), pairs['j'].astype(np.int64)
        keep = pairs['v'] < reach[j]
        q, rows = q[keep], alive[j[keep]]
        if len(q):
            out[q[self._rho_rows(P, q, rows) < threshold]] = False
        return out

    def min_rho(self, P) -> np.ndarray:
        """Certified min_i rho_i at each row of P (+inf for an empty map)."""
        P = _as_points(P)
        K = len(P)
        if self.total == 0:
            return np.full(K, np.inf)
        out = np.full(K, np.inf)
        chunk = max(1, int(2_000_000 // max(self.index.n_blocks + len(self.index.loose), 1)))
        for k0 in range(0, K, chunk):
            Pk = P[k0:k0 + chunk]
            q, rows, rho_hat = self.index.select_min(Pk)
            out[k0:k0 + len(Pk)] = rho_hat
            np.minimum.at(out, q + k0, self._rho_rows(Pk, q, rows))
        return out
