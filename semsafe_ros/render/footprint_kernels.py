"""Compiled (numba) kernels of the footprint model's no-gradient part: the point scatter
and the front-to-back compositing of the footprint buffer, and the occlusion factors
K_grad, K_dir (:mod:`semsafe_ros.render.footprint`, which holds the torch reference of
each and picks a backend with ``FootprintParams.backend``).

The kernels are plain loops over the same formulas as the torch code, in float64, on CPU
arrays; they are compiled on first use (``cache=True``: once per machine, the compiled
code is stored next to this module; docs/perception.md, "Speed", gives the compile time)
and release the GIL. Importing this module imports numba; footprint.py does so only when
the numba backend is used.
"""
from __future__ import annotations

import math
import threading
import types
from contextlib import contextmanager

import numba
import numpy as np
from numba import njit, prange

from .splat import ALPHA_MAX, ALPHA_MIN

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_LOG_ALPHA_MIN = math.log(ALPHA_MIN)

_LOCK = threading.Lock()
_THREADSAFE = []   # [True] once a parallel launch showed a thread-safe layer (omp, tbb)


@contextmanager
def threads(n):
    """Run the parallel kernels (``<name>_par``) of this module on ``n`` threads (at most
    numba's pool; the setting is per calling thread) inside the block. Until a launch has
    shown a thread-safe threading layer (omp or tbb; numba's fallback, workqueue, aborts on
    concurrent launches from two threads) the blocks of different threads are serialised."""
    n = max(1, min(int(n), numba.config.NUMBA_NUM_THREADS))
    locked = not (_THREADSAFE and _THREADSAFE[0])
    if locked:
        _LOCK.acquire()
    try:
        numba.set_num_threads(n)
        yield n
        if not _THREADSAFE:
            try:
                _THREADSAFE.append(numba.threading_layer() in ('omp', 'tbb'))
            except ValueError:   # no parallel launch yet
                pass
    finally:
        if locked:
            _LOCK.release()


@njit(cache=True, nogil=True, inline='always')
def _to_camera(X, i, R, t):
    """The camera-frame position (x, y, z) of the mean in row ``i`` of ``X``: R^T (X[i] - t)."""
    d0 = X[i, 0] - t[0]
    d1 = X[i, 1] - t[1]
    d2 = X[i, 2] - t[2]
    return (d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0],
            d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1],
            d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2])


@njit(cache=True, nogil=True, inline='always')
def _project2d(x, y, iz, cov, fx, fy, cx, cy, blur):
    """Pixel centre (u, v) and blurred 2D covariance (a, b, c) of a splat at camera-frame
    (x, y, 1/iz) with camera-frame covariance ``cov`` (6 unique entries, xx xy xz yy yz zz):
    the EWA projection J Sigma J^T with the pinhole Jacobian J."""
    s0, s1, s2, s3, s4, s5 = cov
    tx = x * iz
    ty = y * iz
    kx = fx * iz
    ky = fy * iz
    return (fx * tx + cx, fy * ty + cy,
            kx * kx * (s0 - 2 * tx * s2 + tx * tx * s5) + blur,
            kx * ky * (s1 - tx * s4 - ty * s2 + tx * ty * s5),
            ky * ky * (s3 - 2 * ty * s4 + ty * ty * s5) + blur)


def project_keep(X, R, t, rot6, fx, fy, cx, cy, W, H, near, far, blur, near_px, point_sigma,
                 levels):
    """The splats the buffer scatters, as ``FootprintModel.buffer`` up to its bins: the rows
    of ``X`` (packed mean, covariance, ...) in front (near < z < far) whose 3-sigma box meets
    the image and, for a small one (level 0), whose centre's 3 x 3 meets a read pixel
    (``near_px``, (H * W,) bool; all True for every pixel). Returns their row indices and
    u, v, a, b, c, 1/z (float64) and pyramid level (as ``_project`` and ``_level``).
    Parallel over the rows (the selection, then a serial compaction in row order)."""
    N = X.shape[0]
    full = np.empty((6, N))
    levf = np.empty(N, dtype=np.int64)
    ok = np.zeros(N, dtype=np.bool_)
    for i in prange(N):
        x, y, zc = _to_camera(X, i, R, t)
        if not (zc > near and zc < far):
            continue
        iz = 1.0 / zc
        u, v, a, b, c = _project2d(x, y, iz, _row6_times(X, i, 3, rot6), fx, fy, cx, cy, blur)
        ra = 3.0 * math.sqrt(a)
        rc = 3.0 * math.sqrt(c)
        if not ((u + ra > -0.5) and (u - ra < W - 0.5) and (v + rc > -0.5)
                and (v - rc < H - 0.5)):
            continue
        sig = math.sqrt(0.5 * (a + c))
        L = 0
        if levels > 1 and not sig <= point_sigma:
            Lf = math.floor(math.log2(max(sig / 0.8, 1.0)))
            L = int(min(max(Lf, 1.0), levels - 1.0))
        if L == 0:
            py = min(max(np.rint(v), 0.0), H - 1.0)
            px = min(max(np.rint(u), 0.0), W - 1.0)
            if not near_px[int(py) * W + int(px)]:
                continue
        ok[i] = True
        full[0, i] = u
        full[1, i] = v
        full[2, i] = a
        full[3, i] = b
        full[4, i] = c
        full[5, i] = iz
        levf[i] = L
    m = 0
    for i in range(N):
        m += ok[i]
    keep = np.empty(m, dtype=np.int64)
    out = np.empty((6, m))
    lev = np.empty(m, dtype=np.int64)
    m = 0
    for i in range(N):
        if ok[i]:
            keep[m] = i
            for j in range(6):
                out[j, m] = full[j, i]
            lev[m] = levf[i]
            m += 1
    return keep, out, lev


@njit(cache=True, nogil=True)
def _by_bin(bins, level, nb, small):
    """(start (nb + 1,), order): the small splats (``level`` 0; else the larger ones) sorted
    by depth bin, each bin in splat order (a stable counting sort); bin j's are
    ``order[start[j]:start[j + 1]]``."""
    start = np.zeros(nb + 1, dtype=np.int64)
    for g in range(bins.shape[0]):
        if (level[g] == 0) == small:
            start[bins[g] + 1] += 1
    for j in range(nb):
        start[j + 1] += start[j]
    order = np.empty(start[nb], dtype=np.int64)
    fill = start[:nb].copy()
    for g in range(bins.shape[0]):
        if (level[g] == 0) == small:
            order[fill[bins[g]]] = g
            fill[bins[g]] += 1
    return start, order


def point_scatter(out, u, v, a, b, c, iz, level, X, kk, bins, colpad, npix, W, H, nch=1,
                  hidden_tau=np.inf):
    """Adds the point samples of the small splats (``level`` 0; the rows ``X[kk]`` of the
    packed map, opacity in column 9, colour in 10-12, log opacity in 13) into ``out`` (bins x
    read pixels, 6), as ``footprint._point_scatter``: at the 3 x 3 pixel centres around
    round(u, v), row ``bin * npix + read column`` gains tau (1, z, z^2, colour)
    (tau = -log(1 - alpha));
    samples off the image, on pixels not read (``colpad`` -1) or below alpha 1/255 are
    dropped.

    Hidden samples are dropped too: the splats go bin by bin from the front, and a sample
    whose pixel has more than ``hidden_tau`` of point optical depth in the bins before the
    one in front of its own adds nothing. A masked Gaussian in front of such a bin reads it
    through its own T^2 and the transmittance between: a weight of at most
    e^(4.6 - hidden_tau) (4.6 = -log(1 - ALPHA_MAX), its own optical depth at most; 3e-18 at
    the default of ``FootprintParams.hidden_tau``), and one in it or in the bin before has
    lam2 > hidden_tau (skipped by the occlusion factors); docs/perception.md, "Hidden
    samples". On the plant many of the samples in view. With ``hidden_tau`` inf every
    sample is added.

    Parallel without races: each of ``nch`` threads owns a band of image rows (balanced by
    the number of small splats centred in it; its read pixels are a run of columns) and adds
    only the samples that land in it; every output row is summed in splat order by one
    thread, as the serial loop does (the same values, bit for bit, for any number of
    threads)."""
    Wp = W + 2
    n = u.shape[0]
    nb = out.shape[0] // max(npix, 1)
    # band boundaries in padded rows (0 .. H + 1; rows 0 and H + 1 are off the image)
    lim = np.empty(nch + 1, dtype=np.int64)
    lim[0] = 0
    lim[nch] = H + 2
    if nch > 1:
        hist = np.zeros(H + 2, dtype=np.int64)
        tot = 0
        for g in range(n):
            if level[g] == 0:
                hist[int(min(max(np.rint(v[g]), -1.0), float(H))) + 1] += 1
                tot += 1
        acc = 0
        q = 1
        for r in range(H + 2):
            acc += hist[r]
            while q < nch and acc * nch >= q * tot:
                lim[q] = r + 1
                q += 1
        while q < nch:
            lim[q] = H + 2
            q += 1
    start, order = _by_bin(bins, level, nb, True)
    m = order.shape[0]
    # what the samples need of each, in that order (read in sequence, not gathered per band)
    S = np.empty((m, 11))
    for j in prange(m):
        g = order[j]
        det = max(a[g] * c[g] - b[g] * b[g], 1e-12)
        k = -0.5 / det
        S[j, 0] = u[g]
        S[j, 1] = v[g]
        S[j, 2] = c[g] * k
        S[j, 3] = -2.0 * b[g] * k
        S[j, 4] = a[g] * k
        S[j, 5] = X[kk[g], 9]
        S[j, 6] = 1.0 / iz[g]
        # alpha = o exp(e) < 1/255 for e below this (a margin keeps the exact test decisive;
        # column 13 of the packed rows is log o)
        S[j, 7] = _LOG_ALPHA_MIN - X[kk[g], 13] - 1e-9
        S[j, 8] = X[kk[g], 10]
        S[j, 9] = X[kk[g], 11]
        S[j, 10] = X[kk[g], 12]
    # per read column: point optical depth through the last finished bin, and through the one
    # before it (what the test reads)
    depth = np.zeros(npix)
    front = np.zeros(npix)
    for ch in prange(nch):
        lo = lim[ch]
        hi = lim[ch + 1]
        # the band's read columns: read pixels are numbered in row-major order
        c_lo = npix
        c_hi = 0
        for py in range(max(lo, 1), min(hi, H + 1)):
            for px in range(1, W + 1):
                cc = colpad[py * Wp + px]
                if cc >= 0:
                    c_lo = min(c_lo, cc)
                    c_hi = max(c_hi, cc + 1)
        for bb in range(nb):
            base = bb * npix
            for j in range(start[bb], start[bb + 1]):
                vg = S[j, 1]
                rv = np.rint(vg)
                if min(max(rv + 1.0, -1.0), float(H)) + 1.0 < lo \
                        or min(max(rv - 1.0, -1.0), float(H)) + 1.0 >= hi:
                    continue
                ug = S[j, 0]
                ru = np.rint(ug)
                ka = S[j, 2]
                kb = S[j, 3]
                kc = S[j, 4]
                o = S[j, 5]
                z = S[j, 6]
                zz = z * z
                e_min = S[j, 7]
                for dy in range(3):
                    ey = (rv - vg) + (dy - 1.0)
                    py = min(max(rv + (dy - 1.0), -1.0), float(H)) + 1.0
                    if py < lo or py >= hi:   # another thread's band
                        continue
                    rowoff = int(py * Wp)
                    for dx in range(3):
                        px = min(max(ru + (dx - 1.0), -1.0), float(W)) + 1.0
                        col = colpad[rowoff + int(px)]
                        if col < 0:   # off the image or not read: most samples, no exp needed
                            continue
                        if front[col] > hidden_tau:
                            continue
                        ex = (ru - ug) + (dx - 1.0)
                        e = (kc * ey * ey + ka * ex * ex) + (kb * ey) * ex
                        if e < e_min:
                            continue
                        al = math.exp(e) * o
                        if al < ALPHA_MIN:
                            continue
                        tau = -math.log1p(-min(al, ALPHA_MAX))
                        r = col + base
                        out[r, 0] += tau
                        out[r, 1] += z * tau
                        out[r, 2] += zz * tau
                        out[r, 3] += S[j, 8] * tau
                        out[r, 4] += S[j, 9] * tau
                        out[r, 5] += S[j, 10] * tau
            for cc in range(c_lo, c_hi):   # the bin is done: move the depths on by one bin
                front[cc] = depth[cc]
                depth[cc] += out[base + cc, 0]


def composite(total, B, npix, bg, hidden_tau=np.inf):
    """Front-to-back compositing of the (bins x read pixels, 7) volume (tau, tau2, tau z,
    tau z^2, tau c) as ``FootprintModel.buffer``: returns ``vol`` (B * npix, 13) (lam2, the
    7 inputs, A_behind, U_behind, C_behind) and ``pix`` (2, npix) (silhouette, sum w z).
    A bin behind more than ``hidden_tau`` of optical depth is hidden, as in the point
    scatter: it weighs 0 in the silhouette and in the composites in front (for them its weight
    was below e^-hidden_tau) and its own composites are those of an opaque bin (only hidden
    samples, which the occlusion factors skip, read them; its lam2 stays exact, they test
    it). Parallel over the pixels."""
    vol = np.empty((B * npix, 13))
    pix = np.empty((2, npix))
    for p in prange(npix):
        lam = np.empty(B)
        wb = np.empty(B)
        Tp = np.empty(B)   # the transmittance past each bin
        zm = np.empty(B)
        cm = np.empty((B, 3))
        cs = 0.0
        cs2 = 0.0
        S_w = 0.0
        S_wz = 0.0
        S_wc0 = 0.0
        S_wc1 = 0.0
        S_wc2 = 0.0
        for j in range(B):
            r = j * npix + p
            tb = total[r, 0]
            tb2 = total[r, 1]
            ts = tb if tb > 1e-12 else 1.0
            zm[j] = total[r, 2] / ts
            for ch in range(3):
                cm[j, ch] = total[r, 4 + ch] / ts
            cs2 += tb2
            vol[r, 0] = cs2 - tb2
            cs += tb
            lam[j] = cs - tb
            if lam[j] > hidden_tau:
                wb[j] = 0.0
                Tp[j] = 0.0
            else:
                e_front = math.exp(-lam[j])
                e_bin = math.exp(-tb)
                wb[j] = e_front * (1.0 - e_bin)
                Tp[j] = e_front * e_bin
            for ch in range(7):
                vol[r, 1 + ch] = total[r, ch]
            S_w += wb[j]
            S_wz += wb[j] * zm[j]
            S_wc0 += wb[j] * cm[j, 0]
            S_wc1 += wb[j] * cm[j, 1]
            S_wc2 += wb[j] * cm[j, 2]
        pix[0, p] = S_w
        pix[1, p] = S_wz
        c_w = 0.0
        c_wz = 0.0
        c_wc0 = 0.0
        c_wc1 = 0.0
        c_wc2 = 0.0
        for j in range(B):
            r = j * npix + p
            c_w += wb[j]
            c_wz += wb[j] * zm[j]
            c_wc0 += wb[j] * cm[j, 0]
            c_wc1 += wb[j] * cm[j, 1]
            c_wc2 += wb[j] * cm[j, 2]
            Tpast = Tp[j]
            if Tpast > 1e-12:
                A_b = min(max((S_w - c_w) / Tpast, 0.0), 1.0)
                U_b = (S_wz - c_wz) / Tpast
                C0 = (S_wc0 - c_wc0) / Tpast
                C1 = (S_wc1 - c_wc1) / Tpast
                C2 = (S_wc2 - c_wc2) / Tpast
            else:
                A_b = 1.0
                U_b = zm[j]
                C0 = cm[j, 0]
                C1 = cm[j, 1]
                C2 = cm[j, 2]
            vol[r, 8] = A_b
            vol[r, 9] = U_b
            vol[r, 10] = C0 + (1.0 - A_b) * bg[0]
            vol[r, 11] = C1 + (1.0 - A_b) * bg[1]
            vol[r, 12] = C2 + (1.0 - A_b) * bg[2]
    return vol, pix


# ---- erf and (1 - e^-x) / x, to a few ulp but cheaper than libm's ---------------------------
# libm's erf and expm1 cost the occlusion factors much of their time: with these the kernel
# takes 0.76x (scripts/footprint_kernels_ab.py; docs/perception.md, "Cheaper erf").

_ERF_H = 64.0        # table nodes x_j = j / 64 on [0, 6]; erf(x) rounds to 1 for x >= 5.93
_ERF_END = 6.0


def _erf_taylor_table(h=_ERF_H, end=_ERF_END, order=7):
    """Row j: erf(x_j) and the Taylor coefficients erf^(k)(x_j) / k!, k = 1..order, at
    x_j = j / h, from erf^(k)(x) = 2/sqrt(pi) (-1)^(k-1) H_(k-1)(x) e^(-x^2) (H the
    physicists' Hermite polynomials, by their recurrence). With |x - x_j| <= 1 / (2 h) the
    next term is below 1e-19, so the polynomial is as exact as its float64 rounding."""
    n = int(end * h) + 1
    T = np.zeros((n, order + 1))
    for j in range(n):
        x = j / h
        Hm = [1.0, 2.0 * x]
        for m in range(1, order):
            Hm.append(2.0 * x * Hm[m] - 2.0 * m * Hm[m - 1])
        g = 2.0 / math.sqrt(math.pi) * math.exp(-x * x)
        T[j, 0] = math.erf(x)
        for k in range(1, order + 1):
            T[j, k] = g * (-1.0) ** (k - 1) * Hm[k - 1] / math.factorial(k)
    return T


_ERF_TABLE = _erf_taylor_table()


@njit(cache=True, nogil=True, inline='always')
def erf(x):
    """erf(x) within 2e-16 of ``math.erf`` (a table of Taylor polynomials; ~4x cheaper)."""
    ax = abs(x)
    if ax < _ERF_END:
        j = int(ax * _ERF_H + 0.5)
        d = ax - j / _ERF_H
        T = _ERF_TABLE
        d2 = d * d
        # Estrin's scheme: a shorter dependency chain than Horner's (K 0.95x against
        # 372fb12's Horner, scripts/footprint_kernels_ab.py)
        r = (((T[j, 0] + T[j, 1] * d) + (T[j, 2] + T[j, 3] * d) * d2)
             + ((T[j, 4] + T[j, 5] * d) + (T[j, 6] + T[j, 7] * d) * d2) * (d2 * d2))
    elif ax >= _ERF_END:
        r = 1.0
    else:   # NaN
        return x
    return r if x >= 0.0 else -r


@njit(cache=True, nogil=True, inline='always')
def _ndtr(x):
    return 0.5 * (1.0 + erf(x * _INV_SQRT2))


# (1 - e^-x) / x = sum_k (-x)^k / (k + 1)!
_OMEO = np.array([1.0 / math.factorial(k + 1) for k in range(12)])


@njit(cache=True, nogil=True, inline='always')
def one_minus_exp_over(x):
    """(1 - e^-x) / x for x >= 0 (1 at 0), within 2e-15 relative: its Taylor series below
    1/8 (12 terms, the rest < 1e-21), the direct form above (rounding eps / x at most)."""
    if x < 0.125:
        r = _OMEO[11]
        for k in range(10, -1, -1):
            r = _OMEO[k] - x * r
        return r
    return (1.0 - math.exp(-x)) / x


def occlusion_factors(vol, pix, compact, lz0, scale, B, npix, zi, level, rows, alpha, d2, a,
                      det, o, col, use_color, use_depth, color_sigma, sigma0, sigma_quad,
                      depth_alpha_min, hidden_tau=np.inf):
    """(K_grad, K_dir) of each masked Gaussian from the composited buffer, as
    ``FootprintModel._occlusion_factors``, its samples ``rows``, ``alpha``, ``d2`` one row per
    Gaussian (n, 9) (samples with alpha 0 carry no weight and are skipped). A sample behind
    more than ``hidden_tau`` of T^2's optical depth (lam2) keeps its weight but adds nothing:
    its T^2 <= e^-lam2 (e^-45 = 3e-20 at the default of ``FootprintParams.hidden_tau``); on
    the plant 48 % of the samples (scripts/footprint_kernels_ab.py prints it), and the
    costly part of each (erf, exp, log1p). Parallel over the Gaussians."""
    n = zi.shape[0]
    K_grad = np.zeros(n)
    K_dir = np.zeros(n)
    amin = max(depth_alpha_min, 1e-10)
    inv_cs2 = 1.0 / color_sigma ** 2
    # per read pixel (a few hundred, against ~10 samples each): the depth D = U / A of the
    # rendered surface, 1 / A, the depth term's 1 / sigma_z^2 and the direct term
    px = np.empty((npix, 4))
    for cx in range(npix):
        A = pix[0, cx]
        okd = A >= amin
        Asafe = A if okd else 1.0
        D = pix[1, cx] / Asafe
        sz = sigma0 + sigma_quad * D * D
        inv_sz2 = 1.0 / (sz * sz) if okd else 0.0   # ok = 0: no depth term
        px[cx, 0] = D
        px[cx, 1] = 1.0 / Asafe
        px[cx, 2] = inv_sz2
        px[cx, 3] = inv_sz2 / (Asafe * Asafe)
    for i in prange(n):
        zg = zi[i]
        bi = math.floor((math.log(zg) - lz0) * scale)
        boff = int(min(max(bi, 0.0), B - 1.0)) * npix
        big = level[i] > 0
        if big:
            sL = 2.0 ** level[i]
            sd = math.sqrt(det[i])
            mass = o[i] * (2.0 * math.pi) * sd
            m_sq = 2.0 * mass - o[i] * o[i] * math.pi * sd
            wc = 0.25 / (sL * sL)
            own_big = -math.log1p(-min(mass * wc, ALPHA_MAX))
            own2_big = -math.log1p(-min(m_sq * wc, ALPHA_MAX))
        else:
            own_big = 0.0
            own2_big = 0.0
        c0, c1, c2 = col[i, 0], col[i, 1], col[i, 2]
        ext = 2e-3 * zg
        sw_g = 0.0
        sx_g = 0.0
        sw_d = 0.0
        sx_d = 0.0
        for k in range(9):
            al = alpha[i, k]
            if not al > 0.0:
                continue
            cx = max(compact[rows[i, k]], 0)
            r = cx + boff
            lam2 = vol[r, 0]
            wd = al * al
            wg = wd * d2[i, k]
            sw_d += wd
            sw_g += wg
            if lam2 > hidden_tau:
                continue
            tb = vol[r, 1]
            tb2 = vol[r, 2]
            tz = vol[r, 3]
            tz2 = vol[r, 4]
            A_after = vol[r, 8]
            U_after = vol[r, 9]
            if big:
                own = own_big
                own2 = own2_big
            else:
                own = -math.log1p(-min(al, ALPHA_MAX))
                own2 = 2.0 * own
            own = min(own, tb)
            own2 = min(own2, tb2)
            to = max(tb - own, 0.0)
            to2 = max(tb2 - own2, 0.0)
            has = to > 1e-9
            if has:
                ito = 1.0 / to
                zm = (tz - own * zg) * ito
                zv = (tz2 - own * zg * zg) * ito - zm * zm
                cm0 = (vol[r, 5] - own * c0) * ito
                cm1 = (vol[r, 6] - own * c1) * ito
                cm2 = (vol[r, 7] - own * c2) * ito
            else:
                zm = zg
                zv = 0.0
                cm0, cm1, cm2 = c0, c1, c2
            izstd = 1.0 / max(math.sqrt(max(zv, 0.0)), 1e-3 * zg)
            s_lo = _ndtr((zg - zm - ext) * izstd)
            s_hi = _ndtr((zg - zm + ext) * izstd)
            # E[exp(-to2 s)] for s uniform on [s_lo, s_hi]
            w = max(s_hi - s_lo, 1e-6)
            x = to2 * w
            ratio = one_minus_exp_over(x)
            T2 = math.exp(-(lam2 + to2 * s_lo)) * ratio   # one exp for exp(-lam2) exp(-to2 s_lo)
            front_frac = 0.5 * (s_lo + s_hi)
            a_in = 1.0 - math.exp(-(1.0 - front_frac) * to)
            U_b = a_in * zm + (1.0 - a_in) * U_after
            A_b = a_in + (1.0 - a_in) * A_after
            contrast = 0.0
            direct = 0.0
            if use_color:
                d0 = a_in * (c0 - cm0) + (1.0 - a_in) * (c0 - vol[r, 10])
                d1 = a_in * (c1 - cm1) + (1.0 - a_in) * (c1 - vol[r, 11])
                d2c = a_in * (c2 - cm2) + (1.0 - a_in) * (c2 - vol[r, 12])
                contrast = contrast + (d0 * d0 + d1 * d1 + d2c * d2c) * inv_cs2
            if use_depth:
                gD = (zg - U_b - px[cx, 0] * (1.0 - A_b)) * px[cx, 1]
                contrast = contrast + gD * gD * px[cx, 2]
                direct = px[cx, 3]
            sx_d += wd * (T2 * direct)
            sx_g += wg * (T2 * contrast)
        K_grad[i] = sx_g / max(sw_g, 1e-30)
        K_dir[i] = sx_d / max(sw_d, 1e-30)
    return K_grad, K_dir


def _variants(f):
    """(serial, parallel) compilations of the kernel ``f`` (``prange`` runs as ``range`` in
    the serial one); the parallel one under the name ``<name>_par`` (numba's cache keys its
    files by the function's name). The serial one is what one thread runs: a parallel
    kernel on one thread still goes through the threading layer, whose OpenMP pool
    spin-waits (on a loaded machine that cost 2-3x the kernel's time)."""
    par = types.FunctionType(f.__code__, f.__globals__, f.__name__ + '_par', f.__defaults__,
                             f.__closure__)
    par.__qualname__ = f.__qualname__ + '_par'
    par.__doc__ = f.__doc__
    return (njit(cache=True, nogil=True)(f),
            njit(cache=True, nogil=True, parallel=True)(par))


project_keep, project_keep_par = _variants(project_keep)
point_scatter, point_scatter_par = _variants(point_scatter)
composite, composite_par = _variants(composite)
occlusion_factors, occlusion_factors_par = _variants(occlusion_factors)


# ---- the masked Gaussians: samples (no gradient) and I with its derivatives ----------------

@njit(cache=True, nogil=True, inline='always')
def _row6_times(A, i, j0, m6):
    """The six entries A[i, j0:j0 + 6] times the (6, 6) ``m6``: the unique entries of a
    symmetric matrix (a covariance at j0 = 3 of a packed row, a weight row at j0 = 0) times
    ``footprint._rot6`` (R^T S R) or its derivative along a rotation tangent."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    s4 = 0.0
    s5 = 0.0
    for j in range(6):
        cj = A[i, j0 + j]
        s0 += cj * m6[j, 0]
        s1 += cj * m6[j, 1]
        s2 += cj * m6[j, 2]
        s3 += cj * m6[j, 3]
        s4 += cj * m6[j, 4]
        s5 += cj * m6[j, 5]
    return s0, s1, s2, s3, s4, s5


def masked_prep(X, ids, R, t, rot6, fx, fy, cx, cy, W, H, near, far, blur, point_sigma,
                levels):
    """The no-gradient part of ``FootprintModel._terms`` for the masked Gaussians, the rows
    ``ids`` of the packed map ``X`` (mean, covariance (6), opacity, colour): which are in
    front (near < z < far, opacity >= 1/255), and for those, in order, their depth, 2D
    covariance (a, det), pyramid level and 3 x 3 samples as ``_samples(..., _sample_step(...), with_q=True)``, one row per
    Gaussian (flat pixel (n, 9), alpha (n, 9), Mahalanobis q (n, 9): the transposes of the
    torch code's (9, n), so that the occlusion factors read each Gaussian's samples in one
    run); and the (H * W,) pixels the samples read.
    Returns (front positions, z, a, det, level, rows, alpha, q, needed, z_min of those with a
    sample in the image (inf if none))."""
    M = ids.shape[0]
    infront = np.zeros(M, dtype=np.bool_)
    for i in prange(M):
        g = ids[i]
        d0 = X[g, 0] - t[0]
        d1 = X[g, 1] - t[1]
        d2 = X[g, 2] - t[2]
        zc = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        infront[i] = zc > near and zc < far and X[g, 9] >= ALPHA_MIN
    n = 0
    for i in range(M):
        n += infront[i]
    front = np.empty(n, dtype=np.int64)
    n = 0
    for i in range(M):
        if infront[i]:
            front[n] = i
            n += 1
    z = np.empty(n)
    aa = np.empty(n)
    dd = np.empty(n)
    lev = np.empty(n, dtype=np.int64)
    rows = np.empty((n, 9), dtype=np.int64)
    alpha = np.empty((n, 9))
    q = np.empty((n, 9))
    had = np.zeros(n, dtype=np.bool_)
    for j in prange(n):
        i = ids[front[j]]
        x, y, zc = _to_camera(X, i, R, t)
        iz = 1.0 / zc
        u, v, a, b, c = _project2d(x, y, iz, _row6_times(X, i, 3, rot6), fx, fy, cx, cy, blur)
        det = max(a * c - b * b, 1e-12)
        sig = math.sqrt(0.5 * (a + c))
        L = 0
        if levels > 1 and not sig <= point_sigma:
            Lf = math.floor(math.log2(max(sig / 0.8, 1.0)))
            L = int(min(max(Lf, 1.0), levels - 1.0))
        step = 1.0 if L == 0 else max(np.rint(sig), 1.0)
        z[j] = zc
        aa[j] = a
        dd[j] = det
        lev[j] = L
        qa = c / det
        qb = b / det
        qc = a / det
        ru = np.rint(u)
        rv = np.rint(v)
        o = X[i, 9]
        for dy in range(3):
            py = rv + (dy - 1.0) * step
            ey = py - v
            iny = py >= 0 and py <= H - 1
            pyc = min(max(py, 0.0), H - 1.0)
            for dx in range(3):
                px = ru + (dx - 1.0) * step
                ex = px - u
                qq = ((qc * ey * ey) + (qa * ex * ex)) - (2.0 * qb * ey) * ex
                al = math.exp(-0.5 * qq) * o
                k = 3 * dy + dx
                q[j, k] = qq
                rows[j, k] = int(pyc) * W + int(min(max(px, 0.0), W - 1.0))
                if iny and px >= 0 and px <= W - 1 and al >= ALPHA_MIN:
                    alpha[j, k] = al
                    had[j] = True
                else:
                    alpha[j, k] = 0.0
    needed = np.zeros(H * W, dtype=np.bool_)
    zmin = np.inf
    for j in range(n):
        if had[j]:
            zmin = min(zmin, z[j])
            for k in range(9):
                if alpha[j, k] > 0.0:
                    needed[rows[j, k]] = True
    return front, z, aa, dd, lev, rows, alpha, q, needed, zmin


_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)


masked_prep, masked_prep_par = _variants(masked_prep)


_NACC = 50   # utility_adjoint's per-thread sums: value, O (9), G (3), A (36), seen


def utility_adjoint(X, ids, Wt, Kg, Kd, R, t, rot6, fx, fy, cx, cy, W, H, blur, edge_px, lim_x,
                    lim_y, near, far, nch, with_grad=True):
    """sum_i tr(H_i W_i) of ``FootprintModel.utility`` with the factors K held fixed (the
    closed-form entries of ``_entries``) and what its derivative w.r.t. the camera pose
    needs, by reverse mode (every primal step has its adjoint line, in reverse order):
    with g_i the derivative w.r.t. Gaussian i's camera-frame mean and h_i those w.r.t. its
    camera-frame covariance and weights (6 unique entries each), the sums
    O = sum_i (mu_i - t) g_i^T (3, 3), G = sum_i g_i (3) and
    A = sum_i [cov6_i h_cov_i^T + w_i h_w_i^T] (6, 6), so that along a pose tangent
    (dR, dt) the derivative is sum(O * dR) - dt . (R G) + sum(A * d rot6)
    (:meth:`FootprintModel.utility_grad`).

    ``X[ids]`` (M, 14): the masked Gaussians' packed rows (log opacity last); ``Wt`` (M, 6) their
    world-frame weights' unique entries; ``Kg``, ``Kd`` (M,) their factors (0: none); ``R``, ``t``
    the camera-to-world rotation and position, ``rot6`` = ``_rot6(R)``; ``nch`` threads
    (each sums a contiguous block of Gaussians; the blocks are added in order); without
    ``with_grad`` only the value (O, G, A zero).
    Returns (value, O, G, A, number of masked Gaussians seen)."""
    M = ids.shape[0]
    acc = np.zeros((nch, _NACC))
    e2 = edge_px * edge_px
    for ch in prange(nch):
        for i in range(ch * M // nch, (ch + 1) * M // nch):
            g = ids[i]
            o = X[g, 9]
            if not o >= ALPHA_MIN:
                continue
            m0 = X[g, 0] - t[0]
            m1 = X[g, 1] - t[1]
            m2 = X[g, 2] - t[2]
            z = m0 * R[0, 2] + m1 * R[1, 2] + m2 * R[2, 2]
            if not (z > near and z < far):
                continue
            x = m0 * R[0, 0] + m1 * R[1, 0] + m2 * R[2, 0]
            y = m0 * R[0, 1] + m1 * R[1, 1] + m2 * R[2, 1]
            s00, s01, s02, s11, s12, s22 = _row6_times(X, g, 3, rot6)
            iz = 1.0 / z
            tx = x * iz
            ty = y * iz
            if not (abs(tx) <= lim_x and abs(ty) <= lim_y):
                continue
            kx = fx * iz
            ky = fy * iz
            A1 = s00 - 2 * tx * s02 + tx * tx * s22
            B1 = s01 - tx * s12 - ty * s02 + tx * ty * s22
            C1 = s11 - 2 * ty * s12 + ty * ty * s22
            a = kx * kx * A1 + blur
            b = kx * ky * B1
            c = ky * ky * C1 + blur
            u = fx * tx + cx
            v = fy * ty + cy
            det0 = a * c - b * b
            det = max(det0, 1e-12)
            sd = math.sqrt(det)
            mass2 = o * o * math.pi * sd
            su = math.sqrt(0.5 * a + e2)
            sv = math.sqrt(0.5 * c + e2)
            p1 = (u + 0.5) / su
            p2 = (W - 0.5 - u) / su
            p3 = (v + 0.5) / sv
            p4 = (H - 0.5 - v) / sv
            n1 = _ndtr(p1)
            n2 = _ndtr(p2)
            n3 = _ndtr(p3)
            n4 = _ndtr(p4)
            vis = n1 * n2 * n3 * n4
            if not vis > 1e-6:
                continue
            acc[ch, 49] += 1.0
            if Kg[i] == 0.0 and Kd[i] == 0.0:   # no factor: no information
                continue
            scale = mass2 * vis
            idet = 1.0 / det
            qa = c * idet * kx * kx
            qb = -b * idet * kx * ky
            qc = a * idet * ky * ky
            h02 = -(qa * tx + qb * ty)
            h12 = -(qb * tx + qc * ty)
            h22a = qa * tx * tx + 2 * qb * tx * ty + qc * ty * ty
            ga = a - blur
            gc = c - blur
            trN = c * ga - 2 * b * b + a * gc
            trG = trN * idet
            dG0 = ga * gc - b * b
            dGc = max(dG0, 0.0)
            detG = dGc * idet
            sh = 2.0 * (0.75 * trG * trG - detG)
            h22 = h22a + sh * iz * iz
            f = 0.5 * Kg[i] * scale
            E0 = qa * f
            E1 = qb * f
            E2 = h02 * f
            E3 = qc * f
            E4 = h12 * f
            E5 = h22 * f + Kd[i] * scale
            w0, w1, w2, w3, w4, w5 = _row6_times(Wt, i, 0, rot6)
            acc[ch, 0] += (E0 * w0 + 2.0 * E1 * w1 + 2.0 * E2 * w2 + E3 * w3 + 2.0 * E4 * w4
                           + E5 * w5)
            if not with_grad:
                continue
            # ---- adjoints (g_X = d value / d X), in reverse order ----
            gE0 = w0
            gE1 = 2.0 * w1
            gE2 = 2.0 * w2
            gE3 = w3
            gE4 = 2.0 * w4
            gE5 = w5
            g_qa = gE0 * f
            g_qb = gE1 * f
            g_h02 = gE2 * f
            g_qc = gE3 * f
            g_h12 = gE4 * f
            g_h22 = gE5 * f
            g_f = gE0 * qa + gE1 * qb + gE2 * h02 + gE3 * qc + gE4 * h12 + gE5 * h22
            g_scale = gE5 * Kd[i] + 0.5 * Kg[i] * g_f
            # h22 = h22a + sh iz^2
            g_h22a = g_h22
            g_sh = g_h22 * iz * iz
            g_iz = g_h22 * sh * 2.0 * iz
            g_trG = 3.0 * trG * g_sh
            g_detG = -2.0 * g_sh
            g_dGc = g_detG * idet
            g_idet = g_detG * dGc + g_trG * trN
            g_ga = 0.0
            g_gc = 0.0
            g_a = 0.0
            g_b = 0.0
            g_c = 0.0
            if dG0 >= 0.0:
                g_ga += g_dGc * gc
                g_gc += g_dGc * ga
                g_b += -2.0 * b * g_dGc
            g_trN = g_trG * idet
            g_c += g_trN * ga
            g_ga += g_trN * c
            g_b += -4.0 * b * g_trN
            g_a += g_trN * gc
            g_gc += g_trN * a
            g_a += g_ga
            g_c += g_gc
            # h22a, h12, h02
            g_qa += g_h22a * tx * tx - g_h02 * tx
            g_qb += g_h22a * 2.0 * tx * ty - g_h12 * tx - g_h02 * ty
            g_qc += g_h22a * ty * ty - g_h12 * ty
            g_tx = (g_h22a * (2.0 * qa * tx + 2.0 * qb * ty) - g_h12 * qb - g_h02 * qa)
            g_ty = (g_h22a * (2.0 * qb * tx + 2.0 * qc * ty) - g_h12 * qc - g_h02 * qb)
            # qa, qb, qc
            g_c += g_qa * idet * kx * kx
            g_idet += g_qa * c * kx * kx - g_qb * b * kx * ky + g_qc * a * ky * ky
            g_kx = g_qa * c * idet * 2.0 * kx - g_qb * b * idet * ky
            g_ky = -g_qb * b * idet * kx + g_qc * a * idet * 2.0 * ky
            g_b += -g_qb * idet * kx * ky
            g_a += g_qc * idet * ky * ky
            g_det = -g_idet * idet * idet
            # scale = mass2 vis
            g_mass2 = g_scale * vis
            g_vis = g_scale * mass2
            f1 = math.exp(-0.5 * p1 * p1) * _INV_SQRT2PI
            f2 = math.exp(-0.5 * p2 * p2) * _INV_SQRT2PI
            f3 = math.exp(-0.5 * p3 * p3) * _INV_SQRT2PI
            f4 = math.exp(-0.5 * p4 * p4) * _INV_SQRT2PI
            g_p1 = g_vis * f1 * (n2 * n3 * n4)
            g_p2 = g_vis * f2 * (n1 * n3 * n4)
            g_p3 = g_vis * f3 * (n1 * n2 * n4)
            g_p4 = g_vis * f4 * (n1 * n2 * n3)
            g_u = (g_p1 - g_p2) / su
            g_su = -(g_p1 * p1 + g_p2 * p2) / su
            g_v = (g_p3 - g_p4) / sv
            g_sv = -(g_p3 * p3 + g_p4 * p4) / sv
            g_a += g_su * 0.25 / su
            g_c += g_sv * 0.25 / sv
            g_det += g_mass2 * o * o * math.pi * 0.5 / sd
            if det0 >= 1e-12:
                g_a += g_det * c
                g_c += g_det * a
                g_b += -2.0 * b * g_det
            g_tx += fx * g_u
            g_ty += fy * g_v
            # a, b, c from A1, B1, C1
            g_kx += g_a * 2.0 * kx * A1 + g_b * ky * B1
            g_ky += g_b * kx * B1 + g_c * 2.0 * ky * C1
            g_A1 = g_a * kx * kx
            g_B1 = g_b * kx * ky
            g_C1 = g_c * ky * ky
            g_s00 = g_A1
            g_s01 = g_B1
            g_s02 = -2.0 * tx * g_A1 - ty * g_B1
            g_s11 = g_C1
            g_s12 = -tx * g_B1 - 2.0 * ty * g_C1
            g_s22 = tx * tx * g_A1 + tx * ty * g_B1 + ty * ty * g_C1
            g_tx += g_A1 * (-2.0 * s02 + 2.0 * tx * s22) + g_B1 * (-s12 + ty * s22)
            g_ty += g_B1 * (-s02 + tx * s22) + g_C1 * (-2.0 * s12 + 2.0 * ty * s22)
            g_iz += fx * g_kx + fy * g_ky + g_tx * x + g_ty * y
            g_x = g_tx * iz
            g_y = g_ty * iz
            g_z = -g_iz * iz * iz
            # accumulate: O = sum m g^T, G = sum g, A = sum cov6 h_cov^T + w h_w^T
            acc[ch, 1] += m0 * g_x
            acc[ch, 2] += m0 * g_y
            acc[ch, 3] += m0 * g_z
            acc[ch, 4] += m1 * g_x
            acc[ch, 5] += m1 * g_y
            acc[ch, 6] += m1 * g_z
            acc[ch, 7] += m2 * g_x
            acc[ch, 8] += m2 * g_y
            acc[ch, 9] += m2 * g_z
            acc[ch, 10] += g_x
            acc[ch, 11] += g_y
            acc[ch, 12] += g_z
            for j in range(6):
                cj = X[g, 3 + j]
                wj = Wt[i, j]
                r = 13 + 6 * j
                acc[ch, r] += cj * g_s00 + wj * E0
                acc[ch, r + 1] += cj * g_s01 + wj * (2.0 * E1)
                acc[ch, r + 2] += cj * g_s02 + wj * (2.0 * E2)
                acc[ch, r + 3] += cj * g_s11 + wj * E3
                acc[ch, r + 4] += cj * g_s12 + wj * (2.0 * E4)
                acc[ch, r + 5] += cj * g_s22 + wj * E5
    tot = np.zeros(_NACC)
    for ch in range(nch):
        for k in range(_NACC):
            tot[k] += acc[ch, k]
    return (tot[0], tot[1:10].copy().reshape(3, 3), tot[10:13].copy(),
            tot[13:49].copy().reshape(6, 6), int(tot[49]))


utility_adjoint, utility_adjoint_par = _variants(utility_adjoint)


# ---- the buffer's pyramid levels (the splats larger than a pixel) ---------------------------

def pyramid_total(point, u, v, a, b, c, iz, level, X, kk, bins, B, npix, cols, W, H, levels):
    """The (bins x read pixels, 7) volume of ``FootprintModel.buffer`` (tau, tau2, tau z,
    tau z^2, tau c) from the point samples ``point`` (bins x read pixels, 6: tau2 = 2 tau
    there) plus the splats of levels >= 1, as the torch code: each scatters bilinearly at
    its level (a cell of 2^L px gains -log(1 - mass w / 4^L) per corner), the levels are
    summed top-down with one 2x bilinear upsample per step (``_up2``) and the last upsample
    is evaluated at the read pixels ``cols`` only (``_up2_at``). Levels above a bin's
    coarsest splat are zero and skipped (zeros upsample to zeros). Parallel over the bins
    (each holds its own levels; the same sums in the same order as one pass)."""
    total = np.empty((B * npix, 7))
    for r in prange(B * npix):
        total[r, 0] = point[r, 0]
        total[r, 1] = 2.0 * point[r, 0]
        for ch in range(5):
            total[r, 2 + ch] = point[r, 1 + ch]
    if levels <= 1:
        return total
    start, order = _by_bin(bins, level, B, False)
    if order.shape[0] == 0:
        return total
    for bb in prange(B):
        if start[bb] == start[bb + 1]:
            continue
        coarse = np.zeros((1, 1, 7))
        hs = 1
        ws = 1
        have = False   # a coarser level of this bin holds a splat
        for L in range(levels - 1, 0, -1):
            s = float(2 ** L)
            WL = -(-W // 2 ** L)
            HL = -(-H // 2 ** L)
            vol = np.zeros((HL, WL, 7))
            if have:   # the coarser levels, upsampled 2x onto this one
                _up2(coarse, hs, ws, vol, HL, WL)
            for jj in range(start[bb], start[bb + 1]):
                g = order[jj]
                if level[g] != L:
                    continue
                have = True
                det = max(a[g] * c[g] - b[g] * b[g], 1e-12)
                o = X[kk[g], 9]
                mass = o * (2.0 * math.pi) * math.sqrt(det)
                mass_sq = 2.0 * mass - o * o * math.pi * math.sqrt(det)
                uL = (u[g] + 0.5) / s - 0.5
                vL = (v[g] + 0.5) / s - 0.5
                x0 = math.floor(uL)
                y0 = math.floor(vL)
                fu = uL - x0
                fv = vL - y0
                mL = mass / (s * s)
                m2L = mass_sq / (s * s)
                z = 1.0 / iz[g]
                for corner in range(4):
                    dx = corner % 2
                    dy = corner // 2
                    w = (fu if dx else 1.0 - fu) * (fv if dy else 1.0 - fv)
                    xx = int(x0) + dx
                    yy = int(y0) + dy
                    if not (xx >= 0 and xx < WL and yy >= 0 and yy < HL):
                        continue
                    tau = -math.log1p(-min(mL * w, ALPHA_MAX))
                    tau2 = -math.log1p(-min(m2L * w, ALPHA_MAX))
                    vol[yy, xx, 0] += tau
                    vol[yy, xx, 1] += tau2
                    vol[yy, xx, 2] += tau * z
                    vol[yy, xx, 3] += tau * (z * z)
                    for ch in range(3):
                        vol[yy, xx, 4 + ch] += tau * X[kk[g], 10 + ch]
            coarse = vol
            hs = HL
            ws = WL
        # the last upsample (level 1 -> pixels), at the read pixels
        for j in range(npix):
            yy = cols[j] // W
            xx = cols[j] - yy * W
            sy = max((yy + 0.5) * 0.5 - 0.5, 0.0)
            sx = max((xx + 0.5) * 0.5 - 0.5, 0.0)
            y0 = int(math.floor(sy))
            x0 = int(math.floor(sx))
            ly = sy - y0
            lx = sx - x0
            y1 = min(y0 + 1, hs - 1)
            x1 = min(x0 + 1, ws - 1)
            r = bb * npix + j
            for ch in range(7):
                total[r, ch] += ((1 - ly) * ((1 - lx) * coarse[y0, x0, ch]
                                             + lx * coarse[y0, x1, ch])
                                 + ly * ((1 - lx) * coarse[y1, x0, ch]
                                         + lx * coarse[y1, x1, ch]))
    return total


@njit(cache=True, nogil=True, inline='always')
def _up2(src, hs, ws, dst, h, w):
    """dst += the 2x bilinear upsample (align_corners False, clamped at the border, cropped
    to h x w) of src (hs x ws x 7), as ``torch.nn.functional.interpolate``."""
    for y in range(h):
        sy = max((y + 0.5) * 0.5 - 0.5, 0.0)
        y0 = int(math.floor(sy))
        ly = sy - y0
        y1 = min(y0 + 1, hs - 1)
        for x in range(w):
            sx = max((x + 0.5) * 0.5 - 0.5, 0.0)
            x0 = int(math.floor(sx))
            lx = sx - x0
            x1 = min(x0 + 1, ws - 1)
            for ch in range(7):
                dst[y, x, ch] += ((1 - ly) * ((1 - lx) * src[y0, x0, ch] + lx * src[y0, x1, ch])
                                  + ly * ((1 - lx) * src[y1, x0, ch] + lx * src[y1, x1, ch]))


pyramid_total, pyramid_total_par = _variants(pyramid_total)
