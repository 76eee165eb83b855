"""Spatial index for certified culling of the soft-min barrier (DESIGN.md section 3).

Gaussians are bucketed in a uniform voxel hash over their means. Each cell
keeps bounds that hold for every Gaussian in it:

* ``lo, hi``: the box of the members' means;
* ``lo_in, hi_in``: the box of the balls ``B(mu_i, c_eps smax_i + r_rob)``,
  ``smax_i >= s_i`` for every direction (largest standard deviation);
* ``rmax = max_i (c_eps smax_i + r_rob)``, ``kmin, kmax`` (kappa range), ``count``.

For a query p this gives a lower bound ``L_c`` on every member's clearance
``rho_i = kappa_i (m_i - c_eps s_i - r_rob)``: with ``X = dist(p, box_in)``
when p is outside the inflated box (then ``m_i - c s_i - r_rob >= m_i - R_i
>= X``), else ``X = dist(p, box) - rmax``; ``L_c = kmin X`` for ``X >= 0``,
``kmax X`` otherwise. A cell's total soft-min mass is at most
``count_c exp(-beta L_c)``, so a query can skip cells whose mass is provably
negligible and report the sum of the skipped bounds (see barrier.py and
docs/safety.md for the interval this gives).

Storage: per-Gaussian rows (mean, covariance, kappa, smax, a log-weight that
is -inf for rows that no longer count) live in one store; a *main* segment
sorted by cell and a *delta* segment (rows appended since the last build,
kept sorted by cell among themselves) so that a growing map is indexed
without a full rebuild. Cell bounds only ever widen on update, which keeps
them valid; a rebuild tightens them again.
"""
from __future__ import annotations

import math

import numpy as np

from .avar import S2_FLOOR, clearance_terms

_OFF = 1 << 20          # per-axis offset so cell keys of grown maps stay non-negative
_BITS = 21


def _cell_keys(means: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    ijk = np.floor((means - origin) / cell).astype(np.int64) + _OFF
    np.clip(ijk, 0, (1 << _BITS) - 1, out=ijk)
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def choose_cell_size(means: np.ndarray, target: float = 48.0) -> float:
    """Cell edge giving about ``target`` Gaussians per occupied cell (a few trials)."""
    n = len(means)
    if n == 0:
        return 1.0
    lo, hi = means.min(axis=0), means.max(axis=0)
    ext = float(np.max(hi - lo))
    if not ext > 0:
        return 1.0
    sample = means if n <= 200_000 else means[np.random.default_rng(0).choice(n, 200_000, False)]
    scale = len(sample) / n
    h = ext / max(1.0, (n / target) ** (1.0 / 2.0))  # surfaces: occupancy grows like h^2
    for _ in range(3):
        occ = len(np.unique(_cell_keys(sample, lo, h)))
        per = len(sample) / max(occ, 1) / scale if scale < 1 else n / max(occ, 1)
        if 0.7 * target < per < 1.4 * target:
            break
        h *= math.sqrt(target / max(per, 1e-9))
    return float(min(max(h, ext * 1e-4), ext))


class _Store:
    """Growable struct-of-arrays of per-Gaussian rows (amortised O(1) append)."""

    # Column layout (rows = components, columns = Gaussians): the kernels read
    # contiguous component rows, several times faster than (N, 3) strided access.
    FIELDS = (('means', (3,), np.float64), ('s6', (6,), np.float64), ('kappa', (), np.float64),
              ('rad', (), np.float64), ('logw', (), np.float64), ('src', (), np.int64),
              ('cell', (), np.int64))
    _NAMES = frozenset(f[0] for f in FIELDS)

    def __init__(self, capacity: int):
        self.n = 0
        self.cap = max(int(capacity), 16)
        for name, shape, dt in self.FIELDS:
            setattr(self, '_' + name, np.zeros(shape + (self.cap,), dtype=dt))

    def reserve(self, n: int) -> None:
        if n <= self.cap:
            return
        cap = max(n, int(self.cap * 1.5))
        for name, shape, dt in self.FIELDS:
            old = getattr(self, '_' + name)
            new = np.zeros(shape + (cap,), dtype=dt)
            new[..., :self.n] = old[..., :self.n]
            setattr(self, '_' + name, new)
        self.cap = cap

    def __getattr__(self, name):  # live views of the filled part: (3, n), (6, n) or (n,)
        if name in _Store._NAMES:
            return self.__dict__['_' + name][..., :self.__dict__['n']]
        raise AttributeError(name)


class CellIndex:
    """Voxel hash over Gaussian means with per-cell clearance bounds.

    ``means`` (N,3), ``s6`` (N,6) total covariances (SYM6 order), ``kappa`` (N,),
    ``smax`` (N,) upper bounds on the standard deviation in any direction,
    ``src`` (N,) the rows' indices in the caller's map.
    """

    def __init__(self, means, s6, kappa, smax, src, c_eps: float, robot_radius: float,
                 cell_size: float | None = None, n_src: int | None = None):
        self.c_eps = float(c_eps)
        self.robot_radius = float(robot_radius)
        self._fixed_cell = cell_size
        self._build(np.asarray(means, float).reshape(-1, 3), np.asarray(s6, float).reshape(-1, 6),
                    np.asarray(kappa, float).ravel(), np.asarray(smax, float).ravel(),
                    np.asarray(src, np.int64).ravel(), n_src)

    # ---- construction ----------------------------------------------------
    def _build(self, means, s6, kappa, smax, src, n_src=None):
        n = len(means)
        self.cell = float(self._fixed_cell) if self._fixed_cell else choose_cell_size(means)
        self.origin = means.min(axis=0) if n else np.zeros(3)
        keys = _cell_keys(means, self.origin, self.cell)
        order = np.argsort(keys, kind='stable')
        keys = keys[order]
        ukeys, starts = np.unique(keys, return_index=True)
        C = len(ukeys)
        cell_of = np.repeat(np.arange(C), np.diff(np.append(starts, n)))
        st = _Store(int(n * 1.3) + 16)
        st.n = n
        means = means[order]
        rad = self.c_eps * smax[order] + self.robot_radius
        kappa = kappa[order]
        st.means[:] = means.T
        st.s6[:] = s6[order].T
        st.kappa[:] = kappa
        st.rad[:] = rad
        st.logw[:] = 0.0
        st.src[:] = src[order]
        st.cell[:] = cell_of
        self.store = st
        self.n_main = n
        self.keys = ukeys                      # sorted: cell id == position in keys for a fresh build
        self.key_cell = np.arange(C, dtype=np.int64)
        self.main_start = starts.astype(np.int64)
        self.main_end = np.append(starts[1:], n).astype(np.int64)
        self.delta_start = np.zeros(C, np.int64)
        self.delta_end = np.zeros(C, np.int64)
        self.count = (self.main_end - self.main_start).astype(np.float64)
        if C:
            red = lambda fn, a: fn.reduceat(a, starts, axis=0)  # noqa: E731
            self.lo = red(np.minimum, means)
            self.hi = red(np.maximum, means)
            self.lo_in = red(np.minimum, means - rad[:, None])
            self.hi_in = red(np.maximum, means + rad[:, None])
            self.rmax = red(np.maximum, rad)
            self.kmin = red(np.minimum, kappa)
            self.kmax = red(np.maximum, kappa)
        else:
            self.lo = self.hi = self.lo_in = self.hi_in = np.zeros((0, 3))
            self.rmax = self.kmin = self.kmax = np.zeros(0)
        n_src = int(src.max()) + 1 if (n_src is None and n) else int(n_src or 0)
        self.slot_of = np.full(max(n_src, 0), -1, np.int64)
        self.slot_of[st.src] = np.arange(n)
        self.n_alive = n
        self._refresh_derived()

    def _refresh_derived(self):
        self.log_count = np.log(np.maximum(self.count, 1.0))
        self.uniform_kappa = bool(len(self.kmin) == 0 or
                                  (self.kmin.min() == self.kmax.max()))
        self.kappa_const = float(self.kmin[0]) if len(self.kmin) else 1.0

    @property
    def n_cells(self) -> int:
        return len(self.count)

    def rows_alive(self) -> np.ndarray:
        return np.isfinite(self.store.logw) if self.n_alive < self.store.n else slice(None)

    # ---- bounds and selection ---------------------------------------------
    def lower_bounds(self, P: np.ndarray) -> np.ndarray:
        """(K, C) lower bound on the clearance of every Gaussian of each cell."""
        Pq = P[:, None, :]
        d = np.maximum(self.lo_in[None] - Pq, Pq - self.hi_in[None])
        np.maximum(d, 0.0, out=d)
        X = np.sqrt(np.einsum('kcj,kcj->kc', d, d))
        ki, ci = np.nonzero(X <= 0.0)
        if len(ki):
            p = P[ki]
            db = np.maximum(np.maximum(self.lo[ci] - p, p - self.hi[ci]), 0.0)
            X[ki, ci] = np.sqrt(np.einsum('ij,ij->i', db, db)) - self.rmax[ci]
        if self.uniform_kappa:
            return X * self.kappa_const
        return np.where(X >= 0.0, self.kmin[None] * X, self.kmax[None] * X)

    def expand(self, qids: np.ndarray, cells: np.ndarray):
        """Store rows of the given (query, cell) pairs: returns (q, rows), sorted by query."""
        st = np.concatenate([self.main_start[cells], self.delta_start[cells]])
        en = np.concatenate([self.main_end[cells], self.delta_end[cells]])
        qq = np.concatenate([qids, qids])
        if len(qids) and qids[-1] != qids[0]:
            o = np.argsort(qq, kind='stable')
            st, en, qq = st[o], en[o], qq[o]
        lens = en - st
        tot = int(lens.sum())
        offs = np.cumsum(lens) - lens
        rows = np.arange(tot, dtype=np.int64) + np.repeat(st - offs, lens)
        return np.repeat(qq, lens), rows

    def rho_of(self, P, q, rows, order=0):
        st = self.store
        r = (P[q].T if len(P) > 1 else P[0][:, None]) - st.means[:, rows]
        return clearance_terms(r, st.s6[:, rows], st.kappa[rows], self.c_eps,
                               self.robot_radius, order)

    def _rho_hat(self, P, L):
        """An upper bound on min_i rho_i per query: the exact minimum over its most promising cell."""
        K = len(P)
        c1 = np.argmin(L, axis=1)
        q1, rows1 = self.expand(np.arange(K), c1)
        rho1 = self.rho_of(P, q1, rows1) - self.store.logw[rows1]
        rho_hat = np.full(K, np.inf)
        np.minimum.at(rho_hat, q1, rho1)
        return c1, rho_hat

    def select(self, P: np.ndarray, beta: float, tolerance: float, budget_share: float = 0.5):
        """Cells to evaluate for each query so the skipped mass is certified negligible.

        With ``rho_hat`` an upper bound on min_i rho_i (so the evaluated mass is at
        least ``exp(-beta rho_hat)``) and ``B = budget_share * expm1(beta tol)``, a
        set of cells whose bounds ``sum_c count_c exp(-beta (L_c - rho_hat))`` add
        up to at most B is skipped: every cell whose bound is below ``B / C``, then,
        among the rest, the smallest bounds while the running total stays below B.
        The interval width is then at most ``log1p(B) / beta < tol``. Returns
        ``(q, rows, log_skipped)``: the (query, row) pairs sorted by query and, per
        query, the log of the bound on the skipped mass ``sum exp(-beta rho_i)``
        (-inf when nothing was skipped).
        """
        K, C = len(P), self.n_cells
        L = self.lower_bounds(P)
        c1, rho_hat = self._rho_hat(P, L)
        log_b = math.log(budget_share * math.expm1(beta * tolerance))
        thr = log_b - math.log(max(C, 1))
        finite = np.isfinite(rho_hat)
        rh = np.where(finite, rho_hat, 0.0)
        a = L
        a *= -beta                        # L is a fresh array: reuse it
        a += (beta * rh)[:, None]
        a += self.log_count[None]
        mask = a > thr
        mask[np.arange(K), c1] = True
        mask[~finite] = True              # no usable reference: evaluate everything
        # skipped mass of the cheap rule, relative to B (each term <= 1 / C)
        ea = np.exp(np.minimum(a, thr) - log_b)
        ea[mask] = 0.0
        skipped = ea.sum(axis=1)
        # greedy second pass over candidates that could still be skipped
        qk, ck = np.nonzero(mask & (a <= log_b))
        if len(qk):
            av = a[qk, ck]
            keepc1 = ck != c1[qk]
            qk, ck, av = qk[keepc1], ck[keepc1], av[keepc1]
            o = np.lexsort((av, qk))
            qk, ck, av = qk[o], ck[o], av[o]
            val = np.exp(av - log_b)
            cs = np.cumsum(val)
            first = np.searchsorted(qk, qk, 'left')
            seg_cs = cs - (cs[first] - val[first]) + skipped[qk]
            drop = seg_cs <= 1.0
            mask[qk[drop], ck[drop]] = False
            skipped += np.bincount(qk[drop], weights=val[drop], minlength=K)
        with np.errstate(divide='ignore'):
            log_skipped = np.where(finite & (skipped > 0), np.log(skipped) + log_b - beta * rh,
                                   -np.inf)
        qs, cs_ = np.nonzero(mask)
        q, rows = self.expand(qs, cs_)
        return q, rows, log_skipped

    def select_min(self, P: np.ndarray):
        """Rows whose minimum is the certified min_i rho_i: cells with ``L_c < rho_hat``."""
        K = len(P)
        L = self.lower_bounds(P)
        c1, rho_hat = self._rho_hat(P, L)
        mask = L < rho_hat[:, None]
        mask[np.arange(K), c1] = True
        qk, ck = np.nonzero(mask)
        return self.expand(qk, ck)

    # ---- incremental update ------------------------------------------------
    def _cell_ids(self, means) -> np.ndarray:
        """Cell ids for the given means, creating cells (with empty bounds) as needed."""
        keys = _cell_keys(means, self.origin, self.cell)
        pos = np.searchsorted(self.keys, keys)
        pos_c = np.minimum(pos, max(len(self.keys) - 1, 0))
        found = (len(self.keys) > 0) & (self.keys[pos_c] == keys) if len(self.keys) else \
            np.zeros(len(keys), bool)
        ids = np.empty(len(keys), np.int64)
        ids[found] = self.key_cell[pos_c[found]]
        if (~found).any():
            newk, inv = np.unique(keys[~found], return_inverse=True)
            C0 = self.n_cells
            ids[~found] = C0 + inv
            m = len(newk)
            self._grow_cells(m)
            allk = np.concatenate([self.keys, newk])
            allc = np.concatenate([self.key_cell, C0 + np.arange(m)])
            o = np.argsort(allk, kind='stable')
            self.keys, self.key_cell = allk[o], allc[o]
        return ids

    def _grow_cells(self, m):
        inf3 = np.full((m, 3), np.inf)
        self.lo = np.concatenate([self.lo, inf3])
        self.hi = np.concatenate([self.hi, -inf3])
        self.lo_in = np.concatenate([self.lo_in, inf3])
        self.hi_in = np.concatenate([self.hi_in, -inf3])
        self.rmax = np.concatenate([self.rmax, np.full(m, -np.inf)])
        self.kmin = np.concatenate([self.kmin, np.full(m, np.inf)])
        self.kmax = np.concatenate([self.kmax, np.full(m, -np.inf)])
        self.count = np.concatenate([self.count, np.zeros(m)])
        z = np.zeros(m, np.int64)
        self.main_start = np.concatenate([self.main_start, z])
        self.main_end = np.concatenate([self.main_end, z])
        self.delta_start = np.concatenate([self.delta_start, z])
        self.delta_end = np.concatenate([self.delta_end, z])

    def _widen(self, cells, means, rad, kappa):
        np.minimum.at(self.lo, cells, means)
        np.maximum.at(self.hi, cells, means)
        np.minimum.at(self.lo_in, cells, means - rad[:, None])
        np.maximum.at(self.hi_in, cells, means + rad[:, None])
        np.maximum.at(self.rmax, cells, rad)
        np.minimum.at(self.kmin, cells, kappa)
        np.maximum.at(self.kmax, cells, kappa)

    def append(self, means, s6, kappa, smax, src, n_src: int) -> None:
        """Index new rows; rebuilds when the delta segment outgrows a quarter of the main one."""
        means = np.asarray(means, float).reshape(-1, 3)
        k = len(means)
        if len(self.slot_of) < n_src:
            self.slot_of = np.concatenate([self.slot_of,
                                           np.full(n_src - len(self.slot_of), -1, np.int64)])
        if k == 0:
            return
        st = self.store
        if (st.n - self.n_main + k) > 0.25 * max(self.n_main, 1):
            alive = self.rows_alive()
            rad = st.rad[alive]
            self._build(np.concatenate([st.means[:, alive].T, means]),
                        np.concatenate([st.s6[:, alive].T, s6]),
                        np.concatenate([st.kappa[alive], kappa]),
                        np.concatenate([(rad - self.robot_radius) / self.c_eps, smax]),
                        np.concatenate([st.src[alive], src]), n_src)
            return
        cells = self._cell_ids(means)
        rad = self.c_eps * np.asarray(smax, float) + self.robot_radius
        self._widen(cells, means, rad, np.asarray(kappa, float))
        np.add.at(self.count, cells, 1.0)
        # Rewrite the delta segment (old delta rows + new rows) sorted by cell.
        n0 = st.n
        st.reserve(n0 + k)
        st.n = n0 + k
        sl = slice(n0, n0 + k)
        st.means[:, sl], st.s6[:, sl], st.kappa[sl] = means.T, np.asarray(s6).T, kappa
        st.rad[sl], st.logw[sl], st.src[sl], st.cell[sl] = rad, 0.0, src, cells
        d0 = self.n_main
        order = np.argsort(st.cell[d0:], kind='stable')
        for name, _, _ in _Store.FIELDS:
            arr = getattr(st, name)
            arr[..., d0:] = arr[..., d0:][..., order]
        dcell = st.cell[d0:]
        ids = np.arange(self.n_cells)
        self.delta_start = d0 + np.searchsorted(dcell, ids, 'left')
        self.delta_end = d0 + np.searchsorted(dcell, ids, 'right')
        self.slot_of[st.src[d0:]] = np.arange(d0, st.n)
        self.n_alive += k
        self._refresh_derived()

    def modify(self, slots, means, s6, kappa, smax, alive) -> None:
        """Change rows in place (moved means, new covariance or kappa, (de)activated)."""
        slots = np.asarray(slots, np.int64)
        if len(slots) == 0:
            return
        st = self.store
        rad = self.c_eps * np.asarray(smax, float) + self.robot_radius
        was = np.isfinite(st.logw[slots])
        st.means[:, slots], st.s6[:, slots] = np.asarray(means).T, np.asarray(s6).T
        st.kappa[slots], st.rad[slots] = kappa, rad
        st.logw[slots] = np.where(alive, 0.0, -np.inf)
        self._widen(st.cell[slots], np.asarray(means, float), rad, np.asarray(kappa, float))
        self.n_alive += int(np.sum(alive)) - int(np.sum(was))
        self._refresh_derived()


def smax_bound(max_scale: np.ndarray, trace_pos: np.ndarray) -> np.ndarray:
    """Upper bound on sqrt(lambda_max(Sigma_geo + Sigma_pos)) (lambda_max(A+B) <= ... + tr B)."""
    return np.sqrt(max_scale ** 2 + np.maximum(trace_pos, 0.0) + S2_FLOOR) * (1.0 + 1e-12)
