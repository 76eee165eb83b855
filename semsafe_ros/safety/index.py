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

Two levels: cells are grouped in blocks of BLOCK^3 cells with the same kind
of bounds, so a query scans the few hundred blocks, then the cells of the
blocks it cannot skip (cells created by incremental updates, outside any
block, are scanned directly until the next rebuild).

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
BLOCK = 4               # cells per block edge (the coarse level of the two-level index)


def _cell_ijk(means: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    ijk = np.floor((means - origin) / cell).astype(np.int64) + _OFF
    np.clip(ijk, 0, (1 << _BITS) - 1, out=ijk)
    return ijk


def _pack(ijk: np.ndarray) -> np.ndarray:
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def _cell_keys(means: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    return _pack(_cell_ijk(means, origin, cell))


def _expand_ranges(owner: np.ndarray, start: np.ndarray, end: np.ndarray):
    """Concatenate the integer ranges [start_j, end_j): returns (owner per item, items)."""
    lens = end - start
    tot = int(lens.sum())
    offs = np.cumsum(lens) - lens
    items = np.arange(tot, dtype=np.int64) + np.repeat(start - offs, lens)
    return np.repeat(owner, lens), items


def _box_bound(P, lo, hi, lo_in, hi_in, rmax, kmin, kmax, uniform, kconst):
    """Lower bound on rho of every member: P (..., 3) against boxes (..., 3), broadcasting."""
    d = np.maximum(lo_in - P, P - hi_in)
    np.maximum(d, 0.0, out=d)
    x_in = np.sqrt(np.einsum('...j,...j->...', d, d))
    d = np.maximum(lo - P, P - hi)
    np.maximum(d, 0.0, out=d)
    X = np.sqrt(np.einsum('...j,...j->...', d, d))
    X -= rmax
    np.maximum(X, np.where(x_in > 0.0, x_in, -np.inf), out=X)
    if uniform:
        X *= kconst
        return X
    return np.where(X >= 0.0, kmin * X, kmax * X)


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
        ijk = _cell_ijk(means, self.origin, self.cell)
        ckeys, bkeys = _pack(ijk), _pack(ijk // BLOCK)
        order = np.lexsort((ckeys, bkeys))        # by block, then cell: blocks own cell ranges
        ckeys, bkeys = ckeys[order], bkeys[order]
        new = np.ones(n, bool)
        new[1:] = ckeys[1:] != ckeys[:-1]
        starts = np.nonzero(new)[0]
        C = len(starts)
        cell_of = np.cumsum(new) - 1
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
        ukeys = ckeys[starts]
        ko = np.argsort(ukeys)
        self.keys, self.key_cell = ukeys[ko], ko.astype(np.int64)
        self.main_start = starts.astype(np.int64)
        self.main_end = np.append(starts[1:], n).astype(np.int64)
        self.delta_start = np.zeros(C, np.int64)
        self.delta_end = np.zeros(C, np.int64)
        self.count = (self.main_end - self.main_start).astype(np.float64)
        if C:
            red = lambda fn, a, at: fn.reduceat(a, at, axis=0)  # noqa: E731
            self.lo = red(np.minimum, means, starts)
            self.hi = red(np.maximum, means, starts)
            self.lo_in = red(np.minimum, means - rad[:, None], starts)
            self.hi_in = red(np.maximum, means + rad[:, None], starts)
            self.rmax = red(np.maximum, rad, starts)
            self.kmin = red(np.minimum, kappa, starts)
            self.kmax = red(np.maximum, kappa, starts)
            cb = bkeys[starts]
            bnew = np.ones(C, bool)
            bnew[1:] = cb[1:] != cb[:-1]
            bst = np.nonzero(bnew)[0]
            self.block_cell_start = bst.astype(np.int64)
            self.block_cell_end = np.append(bst[1:], C).astype(np.int64)
            self.cell_block = np.cumsum(bnew) - 1
            self.b_lo = red(np.minimum, self.lo, bst)
            self.b_hi = red(np.maximum, self.hi, bst)
            self.b_lo_in = red(np.minimum, self.lo_in, bst)
            self.b_hi_in = red(np.maximum, self.hi_in, bst)
            self.b_rmax = red(np.maximum, self.rmax, bst)
            self.b_kmin = red(np.minimum, self.kmin, bst)
            self.b_kmax = red(np.maximum, self.kmax, bst)
            self.b_count = red(np.add, self.count, bst)
        else:
            self.lo = self.hi = self.lo_in = self.hi_in = np.zeros((0, 3))
            self.rmax = self.kmin = self.kmax = np.zeros(0)
            self.block_cell_start = self.block_cell_end = np.zeros(0, np.int64)
            self.cell_block = np.zeros(0, np.int64)
            self.b_lo = self.b_hi = self.b_lo_in = self.b_hi_in = np.zeros((0, 3))
            self.b_rmax = self.b_kmin = self.b_kmax = self.b_count = np.zeros(0)
        self.loose = np.zeros(0, np.int64)     # cells created by updates: not in any block
        n_src = int(src.max()) + 1 if (n_src is None and n) else int(n_src or 0)
        self.slot_of = np.full(max(n_src, 0), -1, np.int64)
        self.slot_of[st.src] = np.arange(n)
        self.n_alive = n
        self._refresh_derived()

    def _refresh_derived(self):
        self.log_count = np.log(np.maximum(self.count, 1.0))
        self.b_log_count = np.log(np.maximum(self.b_count, 1.0))
        self.uniform_kappa = bool(len(self.kmin) == 0 or
                                  (self.kmin.min() == self.kmax.max()))
        self.kappa_const = float(self.kmin[0]) if len(self.kmin) else 1.0

    @property
    def n_cells(self) -> int:
        return len(self.count)

    @property
    def n_blocks(self) -> int:
        return len(self.b_count)

    def rows_alive(self) -> np.ndarray:
        return np.isfinite(self.store.logw) if self.n_alive < self.store.n else slice(None)

    # ---- bounds and selection ---------------------------------------------
    def cell_bounds(self, P: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Lower bound on the clearance of every Gaussian of cell ``cells[j]`` at ``P[j]``."""
        return _box_bound(P, self.lo[cells], self.hi[cells], self.lo_in[cells], self.hi_in[cells],
                          self.rmax[cells], self.kmin[cells], self.kmax[cells],
                          self.uniform_kappa, self.kappa_const)

    def block_bounds(self, P: np.ndarray) -> np.ndarray:
        """(K, B) lower bound on the clearance of every Gaussian of each block."""
        return _box_bound(P[:, None, :], self.b_lo[None], self.b_hi[None], self.b_lo_in[None],
                          self.b_hi_in[None], self.b_rmax[None], self.b_kmin[None],
                          self.b_kmax[None], self.uniform_kappa, self.kappa_const)

    def expand(self, qids: np.ndarray, cells: np.ndarray):
        """Store rows of the given (query, cell) pairs: returns (q, rows), sorted by query."""
        st = np.concatenate([self.main_start[cells], self.delta_start[cells]])
        en = np.concatenate([self.main_end[cells], self.delta_end[cells]])
        qq = np.concatenate([qids, qids])
        if len(qids) and qids[-1] != qids[0]:
            o = np.argsort(qq, kind='stable')
            st, en, qq = st[o], en[o], qq[o]
        return _expand_ranges(qq, st, en)

    def rho_of(self, P, q, rows, order=0):
        st = self.store
        r = (P[q].T if len(P) > 1 else P[0][:, None]) - st.means[:, rows]
        return clearance_terms(r, st.s6[:, rows], st.kappa[rows], self.c_eps,
                               self.robot_radius, order)

    def _candidates(self, P, beta, log_b, min_only=False):
        """Stage 1 (blocks): rho_hat per query, the (query, cell) pairs of the blocks that are
        not skipped (plus loose cells), and the skipped block mass relative to exp(-beta rho_hat)."""
        K, B = len(P), self.n_blocks
        Lb = self.block_bounds(P) if B else np.zeros((K, 0))
        if B:
            b1 = np.argmin(Lb, axis=1)
            # rho_hat: exact minimum over the best block's Gaussians (an upper bound on min rho)
            c_lo, c_hi = self.block_cell_start[b1], self.block_cell_end[b1]
            qc, cells1 = _expand_ranges(np.arange(K), c_lo, c_hi)
        else:
            qc, cells1 = np.zeros(0, np.int64), np.zeros(0, np.int64)
        if len(self.loose):   # plus the most promising loose cell (cells created by updates)
            Ll = self.cell_bounds(P[:, None, :], self.loose[None, :])
            qc = np.concatenate([qc, np.arange(K)])
            cells1 = np.concatenate([cells1, self.loose[np.argmin(Ll, axis=1)]])
            o = np.argsort(qc, kind='stable')
            qc, cells1 = qc[o], cells1[o]
        q1, rows1 = self.expand(qc, cells1)
        rho_hat = np.full(K, np.inf)
        if len(rows1):
            np.minimum.at(rho_hat, q1, self.rho_of(P, q1, rows1) - self.store.logw[rows1])
        finite = np.isfinite(rho_hat)
        rh = np.where(finite, rho_hat, 0.0)
        skipped = np.zeros(K)
        if B and min_only:
            keepb = (Lb < rho_hat[:, None]) | ~finite[:, None]
            qb, bb = np.nonzero(keepb)
            qc, cells = _expand_ranges(qb, self.block_cell_start[bb], self.block_cell_end[bb])
        elif B:
            a = Lb
            a *= -beta
            a += (beta * rh)[:, None]
            a += self.b_log_count[None]
            thr = log_b - math.log(2.0 * B)     # blocks may use half of the budget
            keepb = a > thr
            keepb[np.arange(K), b1] = True
            keepb[~finite] = True
            ea = np.exp(np.minimum(a, thr) - log_b)
            ea[keepb] = 0.0
            skipped = ea.sum(axis=1)
            qb, bb = np.nonzero(keepb)
            qc, cells = _expand_ranges(qb, self.block_cell_start[bb], self.block_cell_end[bb])
        else:
            qc, cells = np.zeros(0, np.int64), np.zeros(0, np.int64)
        if len(self.loose):
            qc = np.concatenate([qc, np.repeat(np.arange(K), len(self.loose))])
            cells = np.concatenate([cells, np.tile(self.loose, K)])
            o = np.argsort(qc, kind='stable')
            qc, cells = qc[o], cells[o]
        return rho_hat, finite, rh, skipped, qc, cells

    @staticmethod
    def log_budget(beta: float, tolerance: float, budget_share: float = 0.5) -> float:
        """log B, B = min(budget_share expm1(beta tol), 1/2): the skipped mass a query may
        leave out, relative to exp(-beta rho_hat). B <= 1/2 keeps the cell of the rho_hat
        minimiser (bound >= 0 > log B) evaluated."""
        return math.log(min(budget_share * math.expm1(beta * tolerance), 0.5))

    def select(self, P: np.ndarray, beta: float, tolerance: float, budget_share: float = 0.5):
        """Rows to evaluate for each query so that the skipped mass is certified negligible.

        With ``rho_hat`` an upper bound on min_i rho_i (so the evaluated mass is at
        least ``exp(-beta rho_hat)``) and ``B = budget_share * expm1(beta tol)``,
        blocks and then cells are skipped while the sum of their bounds
        ``count exp(-beta (L - rho_hat))`` stays at most B: blocks whose bound is
        below ``B / (2 n_blocks)``, cells whose bound is below ``B / (2 n_cells)``,
        then, greedily, the smallest remaining cell bounds. The interval width is
        then at most ``log1p(B) / beta < tol``. Returns ``(q, rows, log_skipped)``:
        the (query, row) pairs sorted by query and, per query, the log of the bound
        on the skipped mass ``sum exp(-beta rho_i)`` (-inf when nothing was skipped).
        """
        K, C = len(P), self.n_cells
        log_b = self.log_budget(beta, tolerance, budget_share)
        rho_hat, finite, rh, skipped, qc, cells = self._candidates(P, beta, log_b)
        a = self.cell_bounds(P[qc], cells)
        a *= -beta
        a += beta * rh[qc]
        a += self.log_count[cells]
        thr = log_b - math.log(2.0 * max(C, 1))
        keep = (a > thr) | ~finite[qc]
        ea = np.exp(np.minimum(a, thr) - log_b)
        ea[keep] = 0.0
        skipped += np.bincount(qc, weights=ea, minlength=K)
        # greedy: the smallest remaining bounds while the running total stays <= B
        cand = np.nonzero(keep & (a <= log_b))[0]
        if len(cand):
            qk, av = qc[cand], a[cand]
            o = np.lexsort((av, qk))
            cand, qk, av = cand[o], qk[o], av[o]
            val = np.exp(av - log_b)
            cs = np.cumsum(val)
            first = np.searchsorted(qk, qk, 'left')
            drop = cs - (cs[first] - val[first]) + skipped[qk] <= 1.0
            keep[cand[drop]] = False
            skipped += np.bincount(qk[drop], weights=val[drop], minlength=K)
        with np.errstate(divide='ignore'):
            log_skipped = np.where(finite & (skipped > 0), np.log(skipped) + log_b - beta * rh,
                                   -np.inf)
        sel = np.nonzero(keep)[0]
        q, rows = self.expand(qc[sel], cells[sel])
        return q, rows, log_skipped

    def select_min(self, P: np.ndarray):
        """(q, rows, rho_hat): the certified min_i rho_i of query k is
        ``min(rho_hat[k], min over its rows)`` (every other cell has ``L_c >= rho_hat``)."""
        rho_hat, finite, rh, _, qc, cells = self._candidates(P, 1.0, 0.0, min_only=True)
        L = self.cell_bounds(P[qc], cells)
        sel = np.nonzero((L < rho_hat[qc]) | ~finite[qc])[0]
        q, rows = self.expand(qc[sel], cells[sel])
        return q, rows, rho_hat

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
            self.loose = np.concatenate([self.loose, C0 + np.arange(m)])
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
        self.cell_block = np.concatenate([self.cell_block, np.full(m, -1, np.int64)])

    def _widen(self, cells, means, rad, kappa):
        """Grow the bounds of ``cells`` (and their blocks) to cover the given members."""
        o = np.argsort(cells, kind='stable')
        cs = cells[o]
        first = np.ones(len(cs), bool)
        first[1:] = cs[1:] != cs[:-1]
        st = np.nonzero(first)[0]
        uc = cs[st]
        mu, rd, kp = means[o], rad[o], kappa[o]
        groups = (('lo', np.minimum, mu), ('hi', np.maximum, mu),
                  ('lo_in', np.minimum, mu - rd[:, None]), ('hi_in', np.maximum, mu + rd[:, None]),
                  ('rmax', np.maximum, rd), ('kmin', np.minimum, kp), ('kmax', np.maximum, kp))
        red = {name: fn.reduceat(v, st, axis=0) for name, fn, v in groups}
        for name, fn, _ in groups:
            arr = getattr(self, name)
            arr[uc] = fn(arr[uc], red[name])
        blk = self.cell_block[uc]
        inb = blk >= 0
        if inb.any():   # cells sorted by id, so blocks (contiguous cell ranges) come sorted too
            b = blk[inb]
            bfirst = np.ones(len(b), bool)
            bfirst[1:] = b[1:] != b[:-1]
            bst = np.nonzero(bfirst)[0]
            ub = b[bst]
            for name, fn, _ in groups:
                arr = getattr(self, 'b_' + name)
                arr[ub] = fn(arr[ub], fn.reduceat(red[name][inb], bst, axis=0))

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
        self.count += np.bincount(cells, minlength=self.n_cells)
        blk = self.cell_block[cells]
        self.b_count += np.bincount(blk[blk >= 0], minlength=self.n_blocks)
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
        counts = np.bincount(st.cell[d0:], minlength=self.n_cells)
        self.delta_end = d0 + np.cumsum(counts)
        self.delta_start = self.delta_end - counts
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
