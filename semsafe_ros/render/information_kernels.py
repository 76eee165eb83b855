"""Compiled (numba) per-Gaussian moment sums of :func:`.information.position_information`.

The torch path builds every (pixel, Gaussian) pair of a band as tensors, sorts them by
pixel, and forms the moment terms of :func:`.information._band_moments` with a few dozen
gathers and cumulative sums over the pairs. On a CPU those passes over memory, not the
arithmetic, are the cost (the mapper's information worker, every view). :func:`moments`
does the same in one compiled pass: the box pairs above ``ALPHA_MIN`` in depth order, a
stable counting sort by pixel, then per pixel the transmittance, the pixel totals, the
sums behind each pair and the moment terms of the live pairs (``T >= t_min``), added to
their Gaussian's column. Float64 throughout; the torch path's float32 map tensors agree to
their rounding (test/test_render_information.py).

Imported only when numba is; ``position_information`` falls back to torch without it.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .splat import ALPHA_MAX, ALPHA_MIN


@njit(cache=True, nogil=True)
def moments(mx, my, ca, cb, cc, op, x0, x1, y0, y1, c0, c1, c2, z, W, H, t_min,
            use_color, use_depth, bg0, bg1, bg2, inv_color_var, depth_alpha_min, ds0, dsq,
            max_pairs, E):
    """Add every live pair's moment terms to ``E`` (K, information.NUM_MOMENTS: a
    Gaussian's sums together, the pairs come in pixel order); False (E untouched)
    when the boxes hold more than ``max_pairs`` pairs (the caller bands them instead)."""
    K = mx.shape[0]
    total = 0
    for k in range(K):
        total += (x1[k] - x0[k] + 1) * (y1[k] - y0[k] + 1)
    if total > max_pairs:
        return False
    npix = W * H
    # box pairs above ALPHA_MIN, Gaussians in depth order (k ascending)
    pix = np.empty(total, np.int64)
    pk = np.empty(total, np.int64)
    pa = np.empty(total)
    pdx = np.empty(total)
    pdy = np.empty(total)
    n = 0
    count = np.zeros(npix + 1, np.int64)
    for k in range(K):
        # alpha >= ALPHA_MIN <=> q <= 2 log(o / ALPHA_MIN): most box pixels fail it without
        # an exp (with a hair of slack, so the exact test below still decides)
        if op[k] < ALPHA_MIN:
            continue
        q_max = 2.0 * math.log(op[k] / ALPHA_MIN) * (1.0 + 1e-9) + 1e-12
        for py in range(y0[k], y1[k] + 1):
            dy = py - my[k]
            for px in range(x0[k], x1[k] + 1):
                dx = px - mx[k]
                qq = (ca[k] * dx + 2.0 * cb[k] * dy) * dx + cc[k] * dy * dy
                if qq > q_max:
                    continue
                raw = op[k] * math.exp(-0.5 * qq)
                if raw >= ALPHA_MIN:
                    p = py * W + px
                    pix[n] = p
                    pk[n] = k
                    pa[n] = raw
                    pdx[n] = dx
                    pdy[n] = dy
                    count[p + 1] += 1
                    n += 1
    for p in range(npix):
        count[p + 1] += count[p]
    # stable counting sort by pixel (each pixel's list stays in depth order), the pairs'
    # fields moved into that order: both passes below then read them in sequence
    sk = np.empty(n, np.int64)
    sa = np.empty(n)
    sdx = np.empty(n)
    sdy = np.empty(n)
    fill = count[:npix].copy()
    for j in range(n):
        q = fill[pix[j]]
        fill[pix[j]] = q + 1
        sk[q] = pk[j]
        sa[q] = pa[j]
        sdx[q] = pdx[j]
        sdy[q] = pdy[j]
    T = np.empty(n)
    w = np.empty(n)
    for p in range(npix):
        s, e = count[p], count[p + 1]
        if s == e:
            continue
        # front to back: transmittance before each pair, its weight, the pixel totals
        t = 1.0
        A = 0.0
        Uz = 0.0
        for q in range(s, e):
            a = min(sa[q], ALPHA_MAX)
            T[q] = t
            wq = t * a
            w[q] = wq
            A += wq
            Uz += wq * z[sk[q]]
            t *= 1.0 - a
        ok = A >= max(depth_alpha_min, 1e-10)
        Asafe = A if ok else 1.0
        D = Uz / Asafe
        sig = ds0 + dsq * D * D
        wt = (1.0 if ok else 0.0) / (sig * sig)
        iA = 1.0 / Asafe
        # back to front: the sums behind each pair (exclusive), then its terms if live
        S1 = 0.0
        Sc0 = 0.0
        Sc1 = 0.0
        Sc2 = 0.0
        Sz = 0.0
        for q in range(e - 1, s - 1, -1):
            k = sk[q]
            Tq = T[q]
            if Tq >= t_min or t_min <= 0.0:
                a = min(sa[q], ALPHA_MAX)
                inv1ma = 1.0 / (1.0 - a)
                scale = a if a < ALPHA_MAX else 0.0     # d alpha / d q = -alpha / 2
                alpha2 = 0.0
                if use_color:
                    d = Tq * (c0[k] - bg0) - (Sc0 - bg0 * S1) * inv1ma
                    alpha2 += d * d
                    d = Tq * (c1[k] - bg1) - (Sc1 - bg1 * S1) * inv1ma
                    alpha2 += d * d
                    d = Tq * (c2[k] - bg2) - (Sc2 - bg2 * S1) * inv1ma
                    alpha2 += d * d
                    alpha2 *= inv_color_var
                beta = 0.0
                gamma = 0.0
                if use_depth:
                    dD = (Tq * z[k] - Sz * inv1ma - D * (Tq - S1 * inv1ma)) * iA
                    wA = w[q] * iA
                    alpha2 += wt * dD * dD
                    beta = wt * dD * scale * wA
                    gamma = wt * wA * wA
                alpha2 *= scale * scale
                dx = sdx[q]
                dy = sdy[q]
                xx = dx * dx
                xy = dx * dy
                yy = dy * dy
                ax = alpha2 * xx
                ay = alpha2 * yy
                E[k, 0] += ax
                E[k, 1] += alpha2 * xy
                E[k, 2] += ay
                E[k, 3] += ax * dx
                E[k, 4] += ax * dy
                E[k, 5] += ay * dx
                E[k, 6] += ay * dy
                E[k, 7] += ax * xx
                E[k, 8] += ax * xy
                E[k, 9] += ax * yy
                E[k, 10] += ay * xy
                E[k, 11] += ay * yy
                E[k, 12] += beta * dx
                E[k, 13] += beta * dy
                E[k, 14] += beta * xx
                E[k, 15] += beta * xy
                E[k, 16] += beta * yy
                E[k, 17] += gamma
            wq = w[q]
            S1 += wq
            Sc0 += wq * c0[k]
            Sc1 += wq * c1[k]
            Sc2 += wq * c2[k]
            Sz += wq * z[k]
    return True


@njit(cache=True, nogil=True)
def project(means, quats, log_scales, opacity, R, t, fx, fy, cx, cy, W, H, near, far, blur):
    """:func:`.splat.project` without gradients: the same cull, EWA projection, depth sort
    (stable) and pixel boxes, in one pass per Gaussian, float64. Returns (ids, pc, mean2d,
    conic, cov_cam, box) of the K projected Gaussians, front to back."""
    N = means.shape[0]
    lim_x = 1.3 * max(cx + 0.5, W - 0.5 - cx) / fx
    lim_y = 1.3 * max(cy + 0.5, H - 0.5 - cy) / fy
    cand = np.empty(N, np.int64)
    cpc = np.empty((N, 3))   # camera-frame means of the candidates
    m = 0
    for i in range(N):   # the conservative cull of splat.project
        d0, d1, d2 = means[i, 0] - t[0], means[i, 1] - t[1], means[i, 2] - t[2]
        x = d0 * R[0, 0] + d1 * R[1, 0] + d2 * R[2, 0]
        y = d0 * R[0, 1] + d1 * R[1, 1] + d2 * R[2, 1]
        z = d0 * R[0, 2] + d1 * R[1, 2] + d2 * R[2, 2]
        if not (z > near and z < far and opacity[i] >= ALPHA_MIN):
            continue
        r3 = 3.5 * math.exp(max(log_scales[i, 0], log_scales[i, 1], log_scales[i, 2]))
        u = fx * x / z + cx
        v = fy * y / z + cy
        ru = fx * r3 / z + 1.0
        rv = fy * r3 / z + 1.0
        if (u + ru >= -0.5 and u - ru <= W - 0.5 and v + rv >= -0.5 and v - rv <= H - 0.5
                and abs(x / z) <= lim_x and abs(y / z) <= lim_y):
            cand[m] = i
            cpc[m, 0], cpc[m, 1], cpc[m, 2] = x, y, z
            m += 1
    order = np.argsort(cpc[:m, 2], kind='mergesort')
    ids = np.empty(m, np.int64)
    pc = np.empty((m, 3))
    mean2d = np.empty((m, 2))
    conic = np.empty((m, 3))
    cov = np.empty((m, 3, 3))
    box = np.empty((m, 4), np.int64)
    Wg = np.empty((3, 3))
    K = 0
    for r in range(m):
        i = cand[order[r]]
        x, y, z = cpc[order[r], 0], cpc[order[r], 1], cpc[order[r], 2]
        qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
        qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        g00, g01, g02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        g10, g11, g12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        g20, g21, g22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        for a in range(3):   # Wg = R^T Rg: the Gaussian's axes in the camera frame
            Wg[a, 0] = R[0, a] * g00 + R[1, a] * g10 + R[2, a] * g20
            Wg[a, 1] = R[0, a] * g01 + R[1, a] * g11 + R[2, a] * g21
            Wg[a, 2] = R[0, a] * g02 + R[1, a] * g12 + R[2, a] * g22
        e0 = math.exp(2.0 * log_scales[i, 0])
        e1 = math.exp(2.0 * log_scales[i, 1])
        e2 = math.exp(2.0 * log_scales[i, 2])
        for a in range(3):
            for b in range(a, 3):
                c = Wg[a, 0] * e0 * Wg[b, 0] + Wg[a, 1] * e1 * Wg[b, 1] + Wg[a, 2] * e2 * Wg[b, 2]
                cov[K, a, b] = c
                cov[K, b, a] = c
        s00, s01, s02 = cov[K, 0, 0], cov[K, 0, 1], cov[K, 0, 2]
        s11, s12, s22 = cov[K, 1, 1], cov[K, 1, 2], cov[K, 2, 2]
        iz = 1.0 / z
        ja, jb, jc, jd = fx * iz, -fx * x * iz * iz, fy * iz, -fy * y * iz * iz
        ca = ja * (ja * s00 + 2.0 * jb * s02) + jb * jb * s22 + blur
        cb = ja * (jc * s01 + jd * s02) + jb * (jc * s12 + jd * s22)
        cc = jc * (jc * s11 + 2.0 * jd * s12) + jd * jd * s22 + blur
        det = max(ca * cc - cb * cb, 1e-12)
        mx = fx * x * iz + cx
        my = fy * y * iz + cy
        kk = math.sqrt(2.0 * math.log(max(min(opacity[i], ALPHA_MAX) / ALPHA_MIN, 1.0)))
        rx = kk * math.sqrt(ca)
        ry = kk * math.sqrt(cc)
        x0 = max(math.ceil(mx - rx), 0.0)
        x1 = min(math.floor(mx + rx), W - 1.0)
        y0 = max(math.ceil(my - ry), 0.0)
        y1 = min(math.floor(my + ry), H - 1.0)
        if not (x0 <= x1 and y0 <= y1):
            continue   # (the row K is overwritten by the next one)
        ids[K] = i
        pc[K, 0], pc[K, 1], pc[K, 2] = x, y, z
        mean2d[K, 0], mean2d[K, 1] = mx, my
        conic[K, 0], conic[K, 1], conic[K, 2] = cc / det, -cb / det, ca / det
        box[K, 0], box[K, 1], box[K, 2], box[K, 3] = int(x0), int(x1), int(y0), int(y1)
        K += 1
    return ids[:K], pc[:K], mean2d[:K], conic[:K], cov[:K], box[:K]


@njit(cache=True, nogil=True, inline='always')
def _transpose_times(A, B, out):
    """out = A^T B for small dense matrices."""
    for i in range(A.shape[1]):
        for j in range(B.shape[1]):
            acc = 0.0
            for a in range(A.shape[0]):
                acc += A[a, i] * B[a, j]
            out[i, j] = acc


@njit(cache=True, nogil=True)
def world_blocks(pc, conic, cov, E, fx, fy, R, mmt, Hw):
    """Fill ``Hw`` (K, 3, 3) with the world-frame blocks ``R Hc R^T`` of the summed moments
    ``E`` (K, NUM_MOMENTS): Hc = C^T M C + (C^T b) e_z^T + e_z (b^T C) + E_zz e_z e_z^T, C
    the (5, 3) gradient coefficients of information._alpha_coefficients and M the (5, 5)
    moment matrix (``mmt`` indexes E), as information._blocks_from_moments."""
    K = pc.shape[0]
    nh = 12
    L = np.empty((3, 2))
    G = np.empty((3, 2))
    C = np.empty((5, 3))
    M = np.empty((5, 5))
    MC = np.empty((5, 3))
    Hc = np.empty((3, 3))
    A = np.empty((3, 3))
    for k in range(K):
        x, y, z = pc[k, 0], pc[k, 1], pc[k, 2]
        q0, q1, q2 = conic[k, 0], conic[k, 1], conic[k, 2]
        iz = 1.0 / z
        iz2 = iz * iz
        # L = J^T Q: d alpha / d p through the projected centre
        L[0, 0], L[0, 1] = fx * iz * q0, fx * iz * q1
        L[1, 0], L[1, 1] = fy * iz * q1, fy * iz * q2
        L[2, 0] = -(fx * x * q0 + fy * y * q1) * iz2
        L[2, 1] = -(fx * x * q1 + fy * y * q2) * iz2
        for a in range(3):   # Sigma_c L
            for c in range(2):
                G[a, c] = cov[k, a, 0] * L[0, c] + cov[k, a, 1] * L[1, c] + cov[k, a, 2] * L[2, c]
        for j in range(3):
            C[0, j] = L[j, 0]
            C[1, j] = L[j, 1]
        # through the conic's change with J: quadratic in the pixel offset
        s0 = -fx * iz2
        C[2, 0], C[3, 0], C[4, 0] = q0 * G[2, 0] * s0, (q0 * G[2, 1] + q1 * G[2, 0]) * s0, q1 * G[2, 1] * s0
        s1 = -fy * iz2
        C[2, 1], C[3, 1], C[4, 1] = q1 * G[2, 0] * s1, (q1 * G[2, 1] + q2 * G[2, 0]) * s1, q2 * G[2, 1] * s1
        h0, h1 = 2.0 * x * iz, 2.0 * y * iz
        p0, p1 = h0 * G[2, 0] - G[0, 0], h0 * G[2, 1] - G[0, 1]
        r0, r1 = h1 * G[2, 0] - G[1, 0], h1 * G[2, 1] - G[1, 1]
        C[2, 2] = (q0 * p0 * fx + q1 * r0 * fy) * iz2
        C[3, 2] = ((q0 * p1 + q1 * p0) * fx + (q1 * r1 + q2 * r0) * fy) * iz2
        C[4, 2] = (q1 * p1 * fx + q2 * r1 * fy) * iz2
        for a in range(5):
            for b in range(5):
                M[a, b] = E[k, mmt[a, b]]
        _transpose_times(M, C, MC)    # M C (M is symmetric)
        _transpose_times(C, MC, Hc)   # C^T M C
        for i in range(3):
            cb = 0.0
            for a in range(5):
                cb += C[a, i] * E[k, nh + a]
            Hc[i, 2] += cb
            Hc[2, i] += cb
        Hc[2, 2] += E[k, nh + 5]
        for i in range(3):   # camera -> world: R Hc R^T
            for j in range(3):
                A[i, j] = Hc[i, 0] * R[j, 0] + Hc[i, 1] * R[j, 1] + Hc[i, 2] * R[j, 2]
        for i in range(3):
            for j in range(3):
                Hw[k, i, j] = R[i, 0] * A[0, j] + R[i, 1] * A[1, j] + R[i, 2] * A[2, j]


def compile_kernels() -> float:
    """Compile (or load from numba's cache) the kernel through one view of a small map;
    seconds. numba holds the GIL while it compiles (about 5 s cold), so a mapper calls this
    at start-up rather than in its first view."""
    import time

    from semsafe_ros.map.gaussians import GaussianMap
    from semsafe_ros.render.camera import PinholeCamera

    from .information import SensorNoise, position_information
    t0 = time.perf_counter()
    n = 4
    gmap = GaussianMap(means=np.column_stack([np.linspace(-0.2, 0.2, n), np.zeros(n),
                                              np.full(n, 1.5)]),
                       quats=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
                       log_scales=np.full((n, 3), np.log(0.05)),
                       opacity_logits=np.full(n, 2.0), f_dc=np.zeros((n, 3)))
    position_information(gmap, PinholeCamera(20.0, 20.0, 7.5, 5.5, 16, 12), np.eye(4),
                         SensorNoise(), backend='numba')
    return time.perf_counter() - t0
