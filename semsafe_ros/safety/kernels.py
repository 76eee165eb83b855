"""Compiled (numba) single-query path of the certified-culled barrier.

The control loop asks for h_s, its gradient and Hessian at one position. In numpy
that query (:meth:`CellIndex.select` and :meth:`SafetyBarrier._softmin` with K = 1)
is a few hundred small array operations over about a thousand rows, so its cost is
per-call overhead, not arithmetic. :func:`query_one` does the same steps in one
compiled pass: the block and cell bounds, the skip decisions with their certified
mass, the clearances, the shifted log-sum-exp and the weighted derivatives. It
follows the numpy path operation by operation (the same skipped cells, the same
bound); only summation order differs, so results agree to rounding (tested).

Imported only when numba is; the barrier falls back to numpy without it
(``BarrierParams.backend``). ``compile_kernels`` fills numba's on-disk cache
(``scripts/setup.sh`` calls it) so that no node pays the compile mid-run.
"""
from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from .avar import M_FLOOR, S2_FLOOR

# out[] layout of query_one
OUT_H, OUT_GRAD, OUT_HESS6, OUT_HMEAN6 = 0, 1, 4, 10
OUT_MIN_RHO, OUT_LOW, OUT_EVALUATED = 16, 17, 18
OUT_SIZE = 19

_MF2 = M_FLOOR * M_FLOOR
_CUT_BASE = 40.0


@njit(cache=True, nogil=True)
def _logaddexp(a, b):
    m = max(a, b)
    if m == -np.inf:
        return -np.inf
    return m + math.log1p(math.exp(-abs(a - b)))


@njit(cache=True, nogil=True)
def _box_bound(px, py, pz, lo, hi, lo_in, hi_in, rmax, kmin, kmax, j, uniform, kconst):
    """index._box_bound for box j: a lower bound on rho of every member."""
    d0 = max(lo_in[j, 0] - px, px - hi_in[j, 0], 0.0)
    d1 = max(lo_in[j, 1] - py, py - hi_in[j, 1], 0.0)
    d2 = max(lo_in[j, 2] - pz, pz - hi_in[j, 2], 0.0)
    x_in = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    d0 = max(lo[j, 0] - px, px - hi[j, 0], 0.0)
    d1 = max(lo[j, 1] - py, py - hi[j, 1], 0.0)
    d2 = max(lo[j, 2] - pz, pz - hi[j, 2], 0.0)
    X = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - rmax[j]
    if x_in > 0.0 and x_in > X:
        X = x_in
    if uniform:
        return X * kconst
    return kmin[j] * X if X >= 0.0 else kmax[j] * X


@njit(cache=True, nogil=True)
def _offset(px, py, pz, means, i):
    """p - mu_i and its squared norm; a robot closer than M_FLOOR to the mean is moved to
    mu + M_FLOOR e_x (as avar.clearance_terms)."""
    r0 = px - means[0, i]
    r1 = py - means[1, i]
    r2 = pz - means[2, i]
    t = r0 * r0 + r1 * r1 + r2 * r2
    if t < _MF2:
        return M_FLOOR, 0.0, 0.0, _MF2
    return r0, r1, r2, t


@njit(cache=True, nogil=True)
def _rho(px, py, pz, means, s6, i, kappa, c_eps, r_rob):
    """avar.clearance_terms(order=0) of row i."""
    r0, r1, r2, t = _offset(px, py, pz, means, i)
    q = (s6[0, i] * r0 * r0 + s6[1, i] * r1 * r1 + s6[2, i] * r2 * r2
         + 2.0 * (s6[3, i] * r0 * r1 + s6[4, i] * r0 * r2 + s6[5, i] * r1 * r2))
    q /= t
    s = math.sqrt(max(q, S2_FLOOR))
    return ((-c_eps * s + math.sqrt(t)) - r_rob) * kappa


@njit(cache=True, nogil=True)
def _hess_term(k, hm, hs, ai, aj, gi, gj, kappa, c_eps, inv_ts, aa, w, beta, acc):
    H = kappa * (hm - c_eps * (hs * inv_ts - ai * aj * aa))
    acc[OUT_HMEAN6 + k] += w * H
    acc[OUT_HESS6 + k] += w * (H - beta * gi * gj)


@njit(cache=True, nogil=True)
def _accumulate(px, py, pz, means, s6, i, kappa, c_eps, r_rob, w, beta, acc):
    """Add row i's weighted gradient, Hessian and switching term (clearance_terms order 2;
    scalars throughout: a per-row array allocation would cost more than the arithmetic)."""
    r0, r1, r2, t = _offset(px, py, pz, means, i)
    S00, S11, S22, S01, S02, S12 = s6[0, i], s6[1, i], s6[2, i], s6[3, i], s6[4, i], s6[5, i]
    u0 = S00 * r0 + S01 * r1 + S02 * r2
    u1 = S01 * r0 + S11 * r1 + S12 * r2
    u2 = S02 * r0 + S12 * r1 + S22 * r2
    inv_t = 1.0 / t
    f = (r0 * u0 + r1 * u1 + r2 * u2) * inv_t
    s = math.sqrt(max(f, S2_FLOOR))
    m = math.sqrt(t)
    inv_m = 1.0 / m
    inv_ts = 0.0 if f < S2_FLOOR else inv_t / s
    a0, a1, a2 = u0 - f * r0, u1 - f * r1, u2 - f * r2
    cg = c_eps * inv_ts
    g0 = kappa * (r0 * inv_m - cg * a0)
    g1 = kappa * (r1 * inv_m - cg * a1)
    g2 = kappa * (r2 * inv_m - cg * a2)
    acc[OUT_GRAD] += w * g0
    acc[OUT_GRAD + 1] += w * g1
    acc[OUT_GRAD + 2] += w * g2
    inv_m3 = inv_m * inv_m * inv_m
    tt = 2.0 * inv_t
    aa = inv_ts * inv_t / (s * s)
    # SYM6 order: (0,0) (1,1) (2,2) (0,1) (0,2) (1,2)
    _hess_term(0, -r0 * r0 * inv_m3 + inv_m, S00 - tt * (r0 * a0 + a0 * r0) - f, a0, a0, g0, g0,
               kappa, c_eps, inv_ts, aa, w, beta, acc)
    _hess_term(1, -r1 * r1 * inv_m3 + inv_m, S11 - tt * (r1 * a1 + a1 * r1) - f, a1, a1, g1, g1,
               kappa, c_eps, inv_ts, aa, w, beta, acc)
    _hess_term(2, -r2 * r2 * inv_m3 + inv_m, S22 - tt * (r2 * a2 + a2 * r2) - f, a2, a2, g2, g2,
               kappa, c_eps, inv_ts, aa, w, beta, acc)
    _hess_term(3, -r0 * r1 * inv_m3, S01 - tt * (r0 * a1 + a0 * r1), a0, a1, g0, g1,
               kappa, c_eps, inv_ts, aa, w, beta, acc)
    _hess_term(4, -r0 * r2 * inv_m3, S02 - tt * (r0 * a2 + a0 * r2), a0, a2, g0, g2,
               kappa, c_eps, inv_ts, aa, w, beta, acc)
    _hess_term(5, -r1 * r2 * inv_m3, S12 - tt * (r1 * a2 + a1 * r2), a1, a2, g1, g2,
               kappa, c_eps, inv_ts, aa, w, beta, acc)


@njit(cache=True, nogil=True)
def _cell_rows_min(px, py, pz, c, main_start, main_end, delta_start, delta_end,
                   means, s6, kappa, logw, c_eps, r_rob, best):
    for i in range(main_start[c], main_end[c]):
        v = _rho(px, py, pz, means, s6, i, kappa[i], c_eps, r_rob) - logw[i]
        if v < best:
            best = v
    for i in range(delta_start[c], delta_end[c]):
        v = _rho(px, py, pz, means, s6, i, kappa[i], c_eps, r_rob) - logw[i]
        if v < best:
            best = v
    return best


@njit(cache=True, nogil=True)
def query_one(p, beta, log_b, deriv_floor, c_eps, r_rob, uniform, kconst, check_dead,
              b_lo, b_hi, b_lo_in, b_hi_in, b_rmax, b_kmin, b_kmax, b_log_count,
              block_cell_start, block_cell_end,
              lo, hi, lo_in, hi_in, rmax, kmin, kmax, log_count, loose,
              main_start, main_end, delta_start, delta_end,
              means, s6, kappa, logw, out):
    """Certified-culled h_s and its derivatives at p (3,); writes ``out`` (OUT_SIZE,)."""
    px, py, pz = p[0], p[1], p[2]
    B = b_lo.shape[0]
    C = lo.shape[0]
    L = loose.shape[0]
    # --- stage 1 (blocks): rho_hat from the best block's cells and the best loose cell
    Lb = np.empty(B)
    b1 = 0
    for b in range(B):
        Lb[b] = _box_bound(px, py, pz, b_lo, b_hi, b_lo_in, b_hi_in, b_rmax, b_kmin, b_kmax,
                           b, uniform, kconst)
        if Lb[b] < Lb[b1]:
            b1 = b
    rho_hat = np.inf
    if B:
        for c in range(block_cell_start[b1], block_cell_end[b1]):
            rho_hat = _cell_rows_min(px, py, pz, c, main_start, main_end, delta_start,
                                     delta_end, means, s6, kappa, logw, c_eps, r_rob, rho_hat)
    if L:
        cl = loose[0]
        bl = np.inf
        for j in range(L):
            v = _box_bound(px, py, pz, lo, hi, lo_in, hi_in, rmax, kmin, kmax, loose[j],
                           uniform, kconst)
            if v < bl:
                bl, cl = v, loose[j]
        rho_hat = _cell_rows_min(px, py, pz, cl, main_start, main_end, delta_start, delta_end,
                                 means, s6, kappa, logw, c_eps, r_rob, rho_hat)
    finite = rho_hat < np.inf
    rh = rho_hat if finite else 0.0
    skipped = 0.0
    # --- blocks that cannot be skipped: their cells, then every loose cell
    cells = np.empty(C, np.int64)
    nc = 0
    if B:
        thr = log_b - math.log(2.0 * B)
        for b in range(B):
            ab = Lb[b] * -beta + beta * rh + b_log_count[b]
            if ab > thr or b == b1 or not finite:
                for c in range(block_cell_start[b], block_cell_end[b]):
                    cells[nc] = c
                    nc += 1
            else:
                skipped += math.exp(min(ab, thr) - log_b)
    for j in range(L):
        cells[nc] = loose[j]
        nc += 1
    # --- stage 2 (cells)
    thr = log_b - math.log(2.0 * max(C, 1))
    a = np.empty(nc)
    keep = np.empty(nc, np.bool_)
    ncand = 0
    for j in range(nc):
        c = cells[j]
        a[j] = _box_bound(px, py, pz, lo, hi, lo_in, hi_in, rmax, kmin, kmax, c,
                          uniform, kconst) * -beta + beta * rh + log_count[c]
        keep[j] = a[j] > thr or not finite
        if not keep[j]:
            skipped += math.exp(min(a[j], thr) - log_b)
        elif a[j] <= log_b:
            ncand += 1
    # greedy: drop the smallest remaining bounds while the running total stays <= B
    if ncand:
        cand = np.empty(ncand, np.int64)
        av = np.empty(ncand)
        k = 0
        for j in range(nc):
            if keep[j] and a[j] <= log_b:
                cand[k] = j
                av[k] = a[j]
                k += 1
        order = np.argsort(av, kind='mergesort')
        cs = 0.0
        dropped = 0.0
        for k in range(ncand):
            val = math.exp(av[order[k]] - log_b)
            cs += val
            if cs + skipped > 1.0:
                break
            keep[cand[order[k]]] = False
            dropped += val
        skipped += dropped
    if finite and skipped > 0.0:
        log_skipped = math.log(skipped) + log_b - beta * rh
    else:
        log_skipped = -np.inf
    # --- the kept cells' rows (main segments, then delta segments, as index.expand)
    n = 0
    for j in range(nc):
        if keep[j]:
            c = cells[j]
            n += main_end[c] - main_start[c] + delta_end[c] - delta_start[c]
    rows = np.empty(n, np.int64)
    rho = np.empty(n)
    k = 0
    for seg in range(2):
        for j in range(nc):
            if keep[j]:
                c = cells[j]
                s0 = main_start[c] if seg == 0 else delta_start[c]
                s1 = main_end[c] if seg == 0 else delta_end[c]
                for i in range(s0, s1):
                    rows[k] = i
                    k += 1
    mn = np.inf
    for k in range(n):
        i = rows[k]
        v = _rho(px, py, pz, means, s6, i, kconst if uniform else kappa[i], c_eps, r_rob)
        if check_dead:
            v -= logw[i]
        rho[k] = v
        if v < mn:
            mn = v
    out[:] = 0.0
    out[OUT_EVALUATED] = n
    out[OUT_MIN_RHO] = mn
    if n == 0 or not mn < np.inf:
        out[OUT_H] = np.inf
        out[OUT_LOW] = np.inf
        return
    # --- shifted log-sum-exp; rows beyond (40 + log n)/beta of the minimum go to the
    # skipped mass (each below e^-40 / n), as in barrier._softmin
    cut_z = _CUT_BASE + math.log(max(n, 1))
    lim = mn + cut_z / beta
    S = 0.0
    far = 0
    for k in range(n):
        if rho[k] <= lim:
            e = math.exp((mn - rho[k]) * beta)
            rho[k] = e          # reuse: the weight, or -1 for far rows
            S += e
        else:
            rho[k] = -1.0
            far += 1
    if far:
        log_skipped = _logaddexp(log_skipped, math.log(far) - cut_z - beta * mn)
    for k in range(n):
        if rho[k] > deriv_floor:
            i = rows[k]
            _accumulate(px, py, pz, means, s6, i, kappa[i], c_eps, r_rob, rho[k] / S, beta,
                        out)
    for k in range(6):
        ii, jj = (k, k) if k < 3 else ((0, 1) if k == 3 else ((0, 2) if k == 4 else (1, 2)))
        out[OUT_HESS6 + k] += beta * out[OUT_GRAD + ii] * out[OUT_GRAD + jj]
    log_s = -beta * mn + math.log(S)
    h = -log_s / beta
    out[OUT_H] = h
    out[OUT_LOW] = min(-_logaddexp(log_s, log_skipped) / beta, h)


def compile_kernels() -> float:
    """Compile (or load from numba's cache) the kernel on a two-Gaussian index; seconds."""
    from .barrier import BarrierParams, SafetyBarrier
    from semsafe_ros.map.gaussians import GaussianMap
    t0 = time.perf_counter()
    gmap = GaussianMap(means=np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
                       quats=np.tile([1.0, 0.0, 0.0, 0.0], (2, 1)),
                       log_scales=np.full((2, 3), -3.0), opacity_logits=np.full(2, 5.0),
                       f_dc=np.zeros((2, 3)))
    SafetyBarrier(gmap, BarrierParams(backend='numba')).evaluate([0.5, 1.0, 0.0])
    return time.perf_counter() - t0
