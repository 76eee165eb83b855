"""Compiled (numba) passes of :class:`.fusion.GaussianFusion`: sampling a frame's points
and normals, the per-voxel sums and their merge into the fused Gaussians, and the
Gaussians' shapes on export.

Each replaces a few dozen numpy passes over a frame's points or the Gaussians in view
(fancy indexing, (N, 3, 3) einsums, masks), whose per-call cost filled the mapping thread
(scripts/bench_fusion_passes.py times both paths on an ICL frame). numpy
divides by zero into inf and NaN, so the kernels do too (``error_model='numpy'``).

Exporting a fused Gaussian turns its voxel's point statistics into a surface-aligned shape:
tangents of the normal, the principal axes of the points' spread in the tangent plane,
the three scales and the rotation's quaternion. In numpy that is a few dozen passes over
(N, 3) and (N, 3, 3) arrays plus Shepperd's method by masks, spent in the mapping thread
for every view's snapshot of the information model. :func:`surface_shapes` is the same arithmetic
in one pass per Gaussian (the principal angle's cosine and sine by half-angle formulas
instead of atan2, cos and sin). The numpy path stays the reference and the fallback
without numba; test/test_mapping_fusion_kernels.py checks that the two give the same
Gaussians.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model='numpy')
def surface_shapes(m2, w, nrm, foot, tangent_scale, footprint_scale, cap, thickness_ratio,
                   min_thickness, tangent_info, quats, log_scales, info):
    """Fill ``quats`` (N, 4, wxyz, w >= 0), ``log_scales`` (N, 3) and, where
    ``tangent_info`` > 0, add ``tangent_info (I - n n^T)`` to ``info`` (N, 3, 3).

    ``m2`` (N, 3, 3) weighted scatter and ``w`` (N,) weight of the voxel's points, ``nrm``
    (N, 3) unit normals, ``foot`` (N,) pixel footprints. The rotation's columns are the
    two principal tangents and the normal; as ``fusion._build`` computes them."""
    n = w.shape[0]
    C = np.empty((3, 3))
    t1 = np.empty(3)
    t2 = np.empty(3)
    Rm = np.empty((3, 3))
    for i in range(n):
        for a in range(3):
            for b in range(3):
                C[a, b] = m2[i, a, b] / w[i]
        n0, n1, n2 = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        # tangents: n x e_x, or n x e_y when n is near e_x (fusion._orthonormal_tangents)
        if abs(n0) < 0.9:
            u0, u1, u2 = 0.0, n2, -n1
        else:
            u0, u1, u2 = -n2, 0.0, n0
        un = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        t1[0], t1[1], t1[2] = u0 / un, u1 / un, u2 / un
        t2[0] = n1 * t1[2] - n2 * t1[1]
        t2[1] = n2 * t1[0] - n0 * t1[2]
        t2[2] = n0 * t1[1] - n1 * t1[0]
        qa = 0.0
        qb = 0.0
        qc = 0.0
        for a in range(3):
            for b in range(3):
                qa += t1[a] * C[a, b] * t1[b]
                qb += t1[a] * C[a, b] * t2[b]
                qc += t2[a] * C[a, b] * t2[b]
        # the half angle th = atan2(2 qb, qa - qc) / 2 of the principal axis, by its cosine
        # and sine from cos 2th without the trigonometric calls (a third of the pass)
        half = 0.5 * (qa + qc)
        dif = 0.5 * (qa - qc)
        rad = math.sqrt(dif * dif + qb * qb)
        if rad > 0.0:
            cos2 = dif / rad
            ct = math.sqrt(max(0.5 * (1.0 + cos2), 0.0))
            st = math.sqrt(max(0.5 * (1.0 - cos2), 0.0))
            if qb < 0.0:
                st = -st
        else:
            ct, st = 1.0, 0.0
        var1, var2 = max(half + rad, 0.0), max(half - rad, 0.0)
        f = footprint_scale * foot[i]
        s1 = min(max(max(tangent_scale * math.sqrt(var1), f), 1e-4), cap)
        s2 = min(max(max(tangent_scale * math.sqrt(var2), f), 1e-4), cap)
        s3 = max(thickness_ratio * min(s1, s2), min_thickness)
        log_scales[i, 0] = math.log(s1)
        log_scales[i, 1] = math.log(s2)
        log_scales[i, 2] = math.log(s3)
        for a in range(3):
            Rm[a, 0] = ct * t1[a] + st * t2[a]
            Rm[a, 1] = -st * t1[a] + ct * t2[a]
            Rm[a, 2] = nrm[i, a]
        _quaternion(Rm, quats, i)
        if tangent_info > 0.0:
            for a in range(3):
                for b in range(3):
                    info[i, a, b] += tangent_info * ((1.0 if a == b else 0.0) - nrm[i, a] * nrm[i, b])


@njit(cache=True, nogil=True, error_model='numpy', inline='always')
def _quaternion(R, q, i):
    """Row i of q: the unit quaternion (wxyz, w >= 0) of rotation R by Shepperd's method
    (the largest of the four squared components first), as gaussians.rotmat_to_quat."""
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    c0 = 1.0 + m00 + m11 + m22
    c1 = 1.0 + m00 - m11 - m22
    c2 = 1.0 - m00 + m11 - m22
    c3 = 1.0 - m00 - m11 + m22
    k, best = 0, c0
    if c1 > best:
        k, best = 1, c1
    if c2 > best:
        k, best = 2, c2
    if c3 > best:
        k, best = 3, c3
    s = math.sqrt(max(best, 1e-12)) * 2.0
    r21_12, r02_20, r10_01 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    r01_10, r02p20, r12p21 = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    if k == 0:
        w, x, y, z = 0.25 * s, r21_12 / s, r02_20 / s, r10_01 / s
    elif k == 1:
        w, x, y, z = r21_12 / s, 0.25 * s, r01_10 / s, r02p20 / s
    elif k == 2:
        w, x, y, z = r02_20 / s, r01_10 / s, 0.25 * s, r12p21 / s
    else:
        w, x, y, z = r10_01 / s, r02p20 / s, r12p21 / s, 0.25 * s
    sign = -1.0 if w < 0.0 else 1.0
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    q[i, 0] = sign * w / norm
    q[i, 1] = sign * x / norm
    q[i, 2] = sign * y / norm
    q[i, 3] = sign * z / norm


@njit(cache=True, nogil=True, error_model='numpy')
def sample_points(D, rgb, k, fx, fy, cx, cy, edge_jump, sigma0, sigma2, R, t):
    """:meth:`.fusion.GaussianFusion._sample` in one pass over the sampled pixel grid: every
    k-th pixel's back-projected point and unit normal (central differences on the grid; none
    across a relative depth jump above ``edge_jump``), in the world frame, for the pixels
    with finite depth, in row-major order. Returns (points, normals, normal_ok, colours,
    footprints, weights, Z) with Z the (rows, cols) grid of sampled depths."""
    o = k // 2
    Hs = (D.shape[0] - o + k - 1) // k
    Ws = (D.shape[1] - o + k - 1) // k
    Z = np.empty((Hs, Ws))
    P = np.empty((Hs, Ws, 3))
    nv = 0
    for r in range(Hs):
        v = o + r * k
        for c in range(Ws):
            u = o + c * k
            z = np.float64(D[v, u])
            Z[r, c] = z
            P[r, c, 0] = (u - cx) / fx * z
            P[r, c, 1] = (v - cy) / fy * z
            P[r, c, 2] = z
            if math.isfinite(z):
                nv += 1
    pts = np.empty((nv, 3))
    nrm = np.zeros((nv, 3))
    nok = np.zeros(nv, np.bool_)
    col = np.empty((nv, 3))
    foot = np.empty(nv)
    w = np.empty(nv)
    s1 = sigma0 + sigma2
    fscale = k / math.sqrt(fx * fy)
    j = 0
    for r in range(Hs):
        for c in range(Ws):
            z = Z[r, c]
            if not math.isfinite(z):
                continue
            lim = edge_jump * k * 2 * z
            n0 = n1 = n2 = math.nan
            if 0 < c < Ws - 1 and 0 < r < Hs - 1:
                a0 = P[r, c + 1, 0] - P[r, c - 1, 0]
                a1 = P[r, c + 1, 1] - P[r, c - 1, 1]
                a2 = P[r, c + 1, 2] - P[r, c - 1, 2]
                b0 = P[r + 1, c, 0] - P[r - 1, c, 0]
                b1 = P[r + 1, c, 1] - P[r - 1, c, 1]
                b2 = P[r + 1, c, 2] - P[r - 1, c, 2]
                if abs(a2) < lim and abs(b2) < lim:
                    n0 = a1 * b2 - a2 * b1
                    n1 = a2 * b0 - a0 * b2
                    n2 = a0 * b1 - a1 * b0
                    nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
                    n0, n1, n2 = n0 / nn, n1 / nn, n2 / nn
                    if n0 * P[r, c, 0] + n1 * P[r, c, 1] + n2 * P[r, c, 2] > 0:   # face the camera
                        n0, n1, n2 = -n0, -n1, -n2
            x, y = P[r, c, 0], P[r, c, 1]
            for a in range(3):
                pts[j, a] = R[a, 0] * x + R[a, 1] * y + R[a, 2] * z + t[a]
            if math.isfinite(n0) and math.isfinite(n1) and math.isfinite(n2):
                nok[j] = True
                for a in range(3):
                    nrm[j, a] = R[a, 0] * n0 + R[a, 1] * n1 + R[a, 2] * n2
            v, u = o + r * k, o + c * k
            for a in range(3):
                col[j, a] = rgb[v, u, a] / 255.0
            sz = sigma0 + sigma2 * z * z
            w[j] = (s1 / sz) ** 2
            foot[j] = fscale * z
            j += 1
    return pts, nrm, nok, col, foot, w, Z


@njit(cache=True, nogil=True, error_model='numpy')
def voxel_sums(inv, m, pts, nrm, nok, col, foot, w):
    """Per-voxel statistics of one frame's points, ``inv`` their voxel (0..m-1): weight,
    weighted mean, scatter about that mean, normal sum (points with a normal), mean colour
    and mean footprint, as the bincounts of :meth:`.fusion.GaussianFusion._fuse`."""
    Wb = np.zeros(m)
    mb = np.zeros((m, 3))
    m2b = np.zeros((m, 3, 3))
    nb = np.zeros((m, 3))
    cb = np.zeros((m, 3))
    zb = np.zeros(m)
    for p in range(inv.shape[0]):
        b = inv[p]
        wp = w[p]
        Wb[b] += wp
        for a in range(3):
            mb[b, a] += wp * pts[p, a]
            cb[b, a] += wp * col[p, a]
            if nok[p]:
                nb[b, a] += wp * nrm[p, a]
        zb[b] += wp * foot[p]
    for b in range(m):
        for a in range(3):
            mb[b, a] /= Wb[b]
            cb[b, a] /= Wb[b]
        zb[b] /= Wb[b]
    for p in range(inv.shape[0]):
        b = inv[p]
        wp = w[p]
        d0, d1, d2 = pts[p, 0] - mb[b, 0], pts[p, 1] - mb[b, 1], pts[p, 2] - mb[b, 2]
        m2b[b, 0, 0] += wp * d0 * d0
        m2b[b, 0, 1] += wp * d0 * d1
        m2b[b, 0, 2] += wp * d0 * d2
        m2b[b, 1, 1] += wp * d1 * d1
        m2b[b, 1, 2] += wp * d1 * d2
        m2b[b, 2, 2] += wp * d2 * d2
    for b in range(m):
        m2b[b, 1, 0] = m2b[b, 0, 1]
        m2b[b, 2, 0] = m2b[b, 0, 2]
        m2b[b, 2, 1] = m2b[b, 1, 2]
    return Wb, mb, m2b, nb, cb, zb


@njit(cache=True, nogil=True, error_model='numpy')
def merge_voxels(rows, sel, Wb, mb, m2b, nb, cb, zb, s_w, s_mean, s_m2, s_nsum, s_rgb, s_foot,
                 s_lo, s_hits, max_weight, log_odds_hit, log_odds_max):
    """Merge the frame's voxel statistics ``sel`` into the fused Gaussians ``rows`` (unique)
    in place: Chan's parallel mean and scatter update, forgetting beyond ``max_weight``,
    the occupancy hit, as :meth:`.fusion.GaussianFusion._fuse`."""
    for q in range(rows.shape[0]):
        i, b = rows[q], sel[q]
        Wa, Wn = s_w[i], Wb[b]
        Wt = Wa + Wn
        fn = Wn / Wt
        fc = Wa * Wn / Wt
        d0, d1, d2 = mb[b, 0] - s_mean[i, 0], mb[b, 1] - s_mean[i, 1], mb[b, 2] - s_mean[i, 2]
        s_mean[i, 0] += d0 * fn
        s_mean[i, 1] += d1 * fn
        s_mean[i, 2] += d2 * fn
        f = min(1.0, max_weight / Wt)
        for a in range(3):
            da = (d0, d1, d2)[a]
            for c in range(3):
                s_m2[i, a, c] = (s_m2[i, a, c] + (m2b[b, a, c] + da * (d0, d1, d2)[c] * fc)) * f
            s_rgb[i, a] += (cb[b, a] - s_rgb[i, a]) * fn
            s_nsum[i, a] = (s_nsum[i, a] + nb[b, a]) * f
        s_foot[i] += (zb[b] - s_foot[i]) * fn
        s_w[i] = Wt * f
        s_lo[i] = min(s_lo[i] + log_odds_hit, log_odds_max)
        s_hits[i] += 1


def compile_kernels() -> float:
    """Compile (or load from numba's cache) the kernels through two small frames fused and
    exported (the signatures real frames use); returns seconds."""
    import time

    from semsafe_ros.render.camera import PinholeCamera

    from .fusion import FusionParams, GaussianFusion
    t0 = time.perf_counter()
    cam = PinholeCamera(20.0, 20.0, 7.5, 5.5, 16, 12)
    depth = np.full((12, 16), 1.5, np.float32)
    rgb = np.full((12, 16, 3), 128, np.uint8)
    fusion = GaussianFusion(FusionParams(information=False, pixel_stride=1, fusion_backend='numba',
                                         tangent_position_std=0.01))
    for _ in range(2):   # the second frame merges into the first's Gaussians
        fusion.integrate(rgb, depth, cam, np.eye(4))
    fusion.map
    fusion._build({k: v for k, v in fusion.s.items() if k != 'info'})   # a view snapshot
    return time.perf_counter() - t0
