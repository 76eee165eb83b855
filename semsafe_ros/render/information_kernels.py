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
