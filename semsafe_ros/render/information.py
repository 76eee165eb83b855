"""Fisher information of the Gaussian means for an RGB-D view, and visibility (DESIGN.md §4).

With independent Gaussian pixel noise the observed Fisher information of the
means is ``H = J^T Sigma_noise^-1 J`` (FisherRF's model, here with depth), J the
Jacobian of the rendered depth and colour w.r.t. the means. It needs no image,
only the map and the pose. We keep the per-Gaussian 3x3 diagonal blocks

    H_i = sum_p  g_D(p,i) g_D(p,i)^T / sigma_z(D_p)^2  +  sum_p sum_c g_c(p,i) g_c(p,i)^T / sigma_c^2

with ``g(p,i) = d out_p / d mu_i`` evaluated analytically on the renderer's own
(pixel, Gaussian) pairs (:mod:`semsafe_ros.render.splat`): the derivative of the
front-to-back composite w.r.t. alpha_i (through the suffix sums behind i), of
alpha_i w.r.t. the camera-frame mean (through the projected centre and the EWA
Jacobian inside the 2D conic), and the direct dependence of the depth on z_i.
The blocks equal the diagonal blocks of the exact ``J^T J`` (test_render_information
checks it against torch.autograd.functional.jacobian); docs/render.md measures what
the off-diagonal blocks that are dropped are worth.

Depth pixels count only where the render is opaque enough (``SensorNoise.depth_alpha_min``):
an RGB-D sensor returns no depth through empty space, and the normalised depth of a
faint pixel is ill-conditioned.

Speed (:func:`position_information`): the pair terms are summed per Gaussian as moments of
the pixel offset (:func:`_band_moments`) and the per-Gaussian gradient coefficients are
applied once (:func:`_blocks_from_moments`); pairs behind transmittance ``t_min`` (early
termination) contribute to the sums behind the live pairs but not terms of their own, so
the blocks are exact at ``t_min=0`` and within ~1e-8 relative at the default 1e-4.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from semsafe_ros.compiled import optional_kernels

from .camera import PinholeCamera
from .splat import (DEFAULT_BLUR, DEFAULT_MAX_PAIRS, T_MIN, Projected, band_pairs,
                    check_render_inputs, gather, map_tensors, pose_tensor, project, render,
                    row_bands, segment_cumsum, segment_sum)


@dataclass
class SensorNoise:
    """Pixel noise of the RGB-D sensor: sigma_z(z) = depth_sigma0 + depth_sigma_quad z^2 [m]
    (structured-light / ToF-like growth with range), colour sigma in [0, 1] units."""
    depth_sigma0: float = 0.005
    depth_sigma_quad: float = 0.0025
    color_sigma: float = 0.05
    depth_alpha_min: float = 0.5   # depth pixels need at least this silhouette
    use_depth: bool = True
    use_color: bool = True

    def __post_init__(self):
        if not (self.depth_sigma0 > 0 and self.depth_sigma_quad >= 0 and self.color_sigma > 0):
            raise ValueError(f'invalid SensorNoise {self}: need depth_sigma0 > 0, '
                             'depth_sigma_quad >= 0, color_sigma > 0')
        if not 0.0 <= self.depth_alpha_min <= 1.0:
            raise ValueError(f'SensorNoise.depth_alpha_min must be in [0, 1], got {self.depth_alpha_min}')

    def depth_sigma(self, z):
        return self.depth_sigma0 + self.depth_sigma_quad * z * z


def _tensors(gmap_or_tensors, device, dtype):
    if isinstance(gmap_or_tensors, dict):
        ts = gmap_or_tensors
        return {k: ts[k] for k in ('means', 'quats', 'log_scales', 'opacity', 'colors')}, None
    n = len(gmap_or_tensors)
    return map_tensors(gmap_or_tensors, device, dtype), n


def _band_gradients(proj: Projected, bp, camera: PinholeCamera, noise: SensorNoise, bg, per_k):
    """Per-pair derivatives of one band, camera frame: d alpha / d p, d colour / d alpha,
    d depth / d p and the depth weight.

    ``per_k`` is the (K, 15) packed per-Gaussian data: colour, camera-frame mean, camera
    covariance (6 unique entries), gathered once per pair."""
    fx, fy = camera.fx, camera.fy
    S = bp.seg_pix.shape[0]
    k, seg, starts, a, T, w = bp.k, bp.seg, bp.starts, bp.alpha, bp.T, bp.w
    # columns by unbind, not slicing: each slice's backward fills a whole (P, 15) buffer
    G = gather(per_k, k)
    c = G[:, 0:3]
    _, _, _, x, y, z, s00, s01, s02, s11, s12, s22 = G.unbind(1)
    cn0, cn1, cn2 = gather(proj.conic, k).unbind(1)
    inv1ma = 1.0 / (1.0 - a)

    # composite sums per pixel and the suffix behind each pair (exclusive of it)
    A = segment_sum(w, seg, S)
    Apix = gather(A, seg)
    S1 = Apix - segment_cumsum(w, seg, starts)

    # d alpha / d p_cam: alpha = o exp(-q/2), q = d^T Q d, d = pixel - m2d(p),
    # Q = (J Sigma_c J^T + b I)^-1 with J the pinhole Jacobian at p
    dx, dy = bp.dx, bp.dy
    v0 = cn0 * dx + cn1 * dy                              # v = Q d
    v1 = cn1 * dx + cn2 * dy
    iz = 1.0 / z
    iz2 = iz * iz
    # J^T v (also d m2d/dp ^T v)
    t0 = fx * iz * v0
    t1 = fy * iz * v1
    t2 = -(fx * x * v0 + fy * y * v1) * iz2
    # g = Sigma_c J^T v
    g0 = s00 * t0 + s01 * t1 + s02 * t2
    g1 = s01 * t0 + s11 * t1 + s12 * t2
    g2 = s02 * t0 + s12 * t1 + s22 * t2
    # v^T (dJ/dp_k) g for k = x, y, z
    u0 = -v0 * fx * iz2 * g2
    u1 = -v1 * fy * iz2 * g2
    u2 = (v0 * fx * (2 * x * iz * g2 - g0) + v1 * fy * (2 * y * iz * g2 - g1)) * iz2
    scale = a * bp.unclamped.to(a.dtype)                  # d alpha/dq = -alpha/2, dq = -2(Jtv + u)
    dalpha = torch.stack([t0 + u0, t1 + u1, t2 + u2], dim=1) * scale[:, None]   # (P, 3)

    out = {'dalpha': dalpha}
    if noise.use_color:
        # every channel's gradient is (dC_c/d alpha) d alpha / dp: one rank-1 term
        Cw = segment_sum(w[:, None] * c, seg, S)
        Sc = gather(Cw, seg) - segment_cumsum(w[:, None] * c, seg, starts)
        out['dC_da'] = T[:, None] * (c - bg) - (Sc - bg * S1[:, None]) * inv1ma[:, None]  # (P, 3)
    if noise.use_depth:
        Uz = segment_sum(w * z, seg, S)
        Sz = gather(Uz, seg) - segment_cumsum(w * z, seg, starts)
        dA_da = T - S1 * inv1ma
        dU_da = T * z - Sz * inv1ma
        ok = Apix >= max(noise.depth_alpha_min, 1e-10)
        Asafe = torch.where(ok, Apix, torch.ones_like(Apix))
        D = gather(Uz, seg) / Asafe
        dD_da = (dU_da - D * dA_da) / Asafe
        gD = dD_da[:, None] * dalpha
        out['gD'] = gD + torch.stack([torch.zeros_like(z), torch.zeros_like(z), w / Asafe], dim=1)
        sig = noise.depth_sigma(D)
        out['depth_weight'] = ok.to(a.dtype) / (sig * sig)   # 1/sigma_z^2 on depth pixels, else 0
    return out


# Moments of the pixel offset d = (dx, dy) that the per-pair Fisher terms need, see
# _band_moments: m = (dx, dy, dx^2, dx dy, dy^2), and the 12 distinct entries of m m^T
_M_HI = ('xx', 'xy', 'yy', 'xxx', 'xxy', 'xyy', 'yyy', 'xxxx', 'xxxy', 'xxyy', 'xyyy', 'yyyy')
_M_LO = ('x', 'y', 'xx', 'xy', 'yy')
_MMT = [[_M_HI.index(''.join(sorted(a + b))) for b in _M_LO] for a in _M_LO]   # (5, 5) -> 12
NUM_MOMENTS = len(_M_HI) + len(_M_LO) + 1


def _band_moments(bp, noise: SensorNoise, bg, cz: torch.Tensor) -> torch.Tensor:
    """Per-pair moment terms of the live pairs of one band (NUM_MOMENTS, P_live), for the
    caller to sum per Gaussian (``bp.live_pairs(bp.k)``).

    Every per-pair gradient direction is a polynomial in the pixel offset d with per-Gaussian
    coefficients C (5 x 3, :func:`_alpha_coefficients`): d alpha/d p = a' C^T m(d), a' = alpha
    (0 where alpha is clamped). So each pair's information,
    ``s_c (d alpha/dp)(d alpha/dp)^T + s_z g_D g_D^T`` with ``g_D = dD/d alpha d alpha/dp +
    e_z w/A``, is ``C^T (alpha2 m m^T) C + (C^T beta m) e_z^T + e_z (beta m^T C) +
    gamma e_z e_z^T``, and only the scalars alpha2, beta, gamma times monomials of d are
    summed per pair. ``cz`` is the (4, K) colour and camera depth of each Gaussian.

    The sums over what lies behind a pair run over all pairs, terminated ones included, so
    the gradients of the live pairs are exact; only the terminated pairs' own terms (each
    pixel's weights behind T < t_min total at most t_min) are left out.
    """
    starts, w = bp.starts, bp.w
    dt = w.dtype
    # Rows, not columns, throughout: elementwise ops on strided columns are ~10x slower.
    # Suffix sums behind each pair (exclusive) and per-pixel totals of w, w c, w z over all
    # pairs, from one float64 cumulative sum: suffix_i = cs[last pair of i's pixel] - cs_i
    X = torch.cat([w[None], w[None] * torch.index_select(cz, 1, bp.k)], 0).double()   # (5, P)
    cs = torch.cumsum(X, 1)
    ends = torch.cat([starts[1:] - 1, starts.new_tensor([X.shape[1] - 1])])
    cs_end = torch.index_select(cs, 1, ends)
    tot = (cs_end - torch.index_select(cs, 1, starts) + torch.index_select(X, 1, starts)).to(dt)
    # the rest only for the live pairs
    k, seg, a, T, w = bp.live_pairs(bp.k, bp.seg, bp.alpha, bp.T, w)
    dx, dy, unclamped = bp.dx, bp.dy, bp.unclamped
    if bp.live is not None:
        cs = torch.index_select(cs, 1, bp.live)
    S1, Sc0, Sc1, Sc2, Sz = (torch.index_select(cs_end, 1, seg) - cs).to(dt).unbind(0)
    c0, c1, c2, z = torch.index_select(cz, 1, k).unbind(0)
    inv1ma = 1.0 / (1.0 - a)
    scale = a * unclamped.to(dt)                              # d alpha / d q = -alpha / 2
    alpha2 = torch.zeros_like(a)
    beta = gamma = None
    if noise.use_color:
        for ch, (cc, Sc) in enumerate(((c0, Sc0), (c1, Sc1), (c2, Sc2))):
            b = float(bg[ch])
            dC = T * (cc - b) - (Sc - b * S1) * inv1ma        # d colour_ch / d alpha
            alpha2 = alpha2 + dC * dC
        alpha2 = alpha2 * (1.0 / noise.color_sigma ** 2)
    if noise.use_depth:
        A, U = tot[0], tot[4]
        ok = A >= max(noise.depth_alpha_min, 1e-10)
        Asafe = torch.where(ok, A, torch.ones_like(A))
        D = U / Asafe
        sig = noise.depth_sigma(D)
        D, iA, wt = torch.index_select(torch.stack([D, 1.0 / Asafe, ok.to(dt) / (sig * sig)], 0),
                                       1, seg).unbind(0)
        dD = (T * z - Sz * inv1ma - D * (T - S1 * inv1ma)) * iA   # d depth / d alpha
        wA = w * iA                                                # d depth / d z (direct)
        alpha2 = alpha2 + wt * dD * dD
        beta = wt * dD * scale * wA
        gamma = wt * wA * wA
    alpha2 = alpha2 * scale * scale
    xx, xy, yy = dx * dx, dx * dy, dy * dy
    ax, ay = alpha2 * xx, alpha2 * yy       # the 12 monomials m_i m_j, weighted, one stack
    rows = [ax, alpha2 * xy, ay, ax * dx, ax * dy, ay * dx, ay * dy,
            ax * xx, ax * xy, ax * yy, ay * xy, ay * yy]
    if beta is None:
        rows += [torch.zeros_like(a)] * (len(_M_LO) + 1)
    else:
        rows += [beta * dx, beta * dy, beta * xx, beta * xy, beta * yy, gamma]
    return torch.stack(rows, 0)


# Per-Gaussian math below runs on (..., K) tensors, K last: every op is then one contiguous,
# vectorised pass (batches of tiny 3x3 matrix products are slow on CPU).
def _rows(x: torch.Tensor) -> torch.Tensor:
    """(K, ...) -> (..., K) contiguous."""
    return x.permute(*range(1, x.dim()), 0).contiguous()


def _quad(a0, a1, b0, b1):
    """Coefficients of (a . d)(b . d) on (dx^2, dx dy, dy^2), (3, K)."""
    return torch.stack([a0 * b0, a0 * b1 + a1 * b0, a1 * b1], 0)


def _alpha_coefficients(proj: Projected, camera: PinholeCamera) -> torch.Tensor:
    """(5, 3, K): d alpha / d p_cam = alpha C^T m(d), m = (dx, dy, dx^2, dx dy, dy^2).

    alpha = o exp(-q/2), q = d^T Q d, d = pixel - m2d(p), Q = (J Sigma_c J^T + b I)^-1, J
    the pinhole Jacobian at p: -dq/dp / 2 = J^T Q d (through m2d) + the change of Q with J,
    v^T (dJ/dp_k) Sigma_c J^T v with v = Q d, quadratic in d."""
    fx, fy = camera.fx, camera.fy
    x, y, z = _rows(proj.pc).unbind(0)
    q0, q1, q2 = _rows(proj.conic).unbind(0)                # Q = [[q0, q1], [q1, q2]]
    iz = 1.0 / z
    iz2 = iz * iz
    # L = J^T Q (3 x 2): J^T v = L d
    L = torch.stack([fx * iz * q0, fx * iz * q1,
                     fy * iz * q1, fy * iz * q2,
                     -(fx * x * q0 + fy * y * q1) * iz2, -(fx * x * q1 + fy * y * q2) * iz2],
                    0).view(3, 2, -1)
    Gm = (_rows(proj.cov_cam)[:, :, None] * L[None]).sum(1)  # Sigma_c J^T v = Gm d, (3, 2, K)
    (g00, g01), (g10, g11), (g20, g21) = (g.unbind(0) for g in Gm.unbind(0))
    u0 = _quad(q0, q1, g20, g21) * (-fx * iz2)
    u1 = _quad(q1, q2, g20, g21) * (-fy * iz2)
    h0 = 2 * x * iz
    h1 = 2 * y * iz
    u2 = (_quad(q0, q1, h0 * g20 - g00, h0 * g21 - g01) * fx
          + _quad(q1, q2, h1 * g20 - g10, h1 * g21 - g11) * fy) * iz2
    return torch.cat([L.transpose(0, 1), torch.stack([u0, u1, u2], 1)], 0)


_MMT_FLAT = [i for row in _MMT for i in row]


def _blocks_from_moments(E: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """(3, 3, K) camera-frame blocks from the summed moments (NUM_MOMENTS, K) and C."""
    nh, nl = len(_M_HI), len(_M_LO)
    M = torch.index_select(E, 0, torch.tensor(_MMT_FLAT, device=E.device)).view(nl, nl, -1)
    MC = (M[:, :, None] * C[None]).sum(1)                    # (5, 3, K)
    H = (C[:, :, None] * MC[:, None]).sum(0)                 # C^T M C, (3, 3, K)
    cb = (C * E[nh:nh + nl, None]).sum(0)                    # C^T b, (3, K)
    zero = torch.zeros_like(cb)
    cross = torch.stack([zero, zero, cb], 1)                 # (C^T b) e_z^T
    ezz = torch.zeros_like(H)
    ezz[2, 2] = E[-1]
    return H + cross + cross.transpose(0, 1) + ezz


def _per_k(proj: Projected) -> torch.Tensor:
    cc = proj.cov_cam
    return torch.cat([proj.colors, proj.pc, cc[:, 0, 0:3], cc[:, 1, 1:3], cc[:, 2, 2:3]], dim=1)


def _bg(background, dt, dev):
    return (torch.zeros(3, dtype=dt, device=dev) if background is None
            else torch.as_tensor(background, dtype=dt, device=dev).reshape(3))


@dataclass
class MeanJacobian:
    """The sparse Jacobian of the rendered depth and colour w.r.t. the means (world frame),
    one row per composited (pixel, Gaussian) pair: d out_pixel / d mu_gaussian."""
    gaussian: torch.Tensor       # (P,) input index
    pixel: torch.Tensor          # (P,) flat pixel index
    depth: torch.Tensor          # (P, 3) d depth / d mu (0 rows where the pixel has no depth)
    color: torch.Tensor          # (P, 3, 3) d colour_c / d mu (channel, xyz)
    depth_weight: torch.Tensor   # (P,) 1 / sigma_z^2 of the pixel's depth (0: not a depth pixel)


def mean_jacobian(gmap_or_tensors, camera: PinholeCamera, cam_to_world,
                  noise: SensorNoise = SensorNoise(), device=None, dtype=torch.float32,
                  near=0.05, far=50.0, background=None, max_pairs=DEFAULT_MAX_PAIRS,
                  **kw) -> MeanJacobian:
    """Every non-zero entry of the exact Jacobian of depth and colour w.r.t. the means
    (the blocks of :func:`position_information` are ``sum_pixels`` of its outer products; the
    full ``J^T J`` built from it is the exact reference for any scene size)."""
    ts, _ = _tensors(gmap_or_tensors, device, dtype)
    dt, dev = ts['means'].dtype, ts['means'].device
    full = SensorNoise(**{**noise.__dict__, 'use_depth': True, 'use_color': True})
    lists = []
    with torch.no_grad():
        proj = project(ts['means'], ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'],
                       camera, cam_to_world, near, far, **kw)
        per_k = _per_k(proj)
        bg = _bg(background, dt, dev)
        Rt = proj.R.T
        for r0, r1 in row_bands(proj, max_pairs):
            bp = band_pairs(proj, r0, r1, 0.0)   # every pair: the exact reference
            if bp is None:
                continue
            g = _band_gradients(proj, bp, camera, full, bg, per_k)
            da_w = g['dalpha'] @ Rt
            lists.append((proj.ids[bp.k], bp.pix, g['gD'] @ Rt, g['dC_da'][:, :, None] * da_w[:, None, :],
                          g['depth_weight']))
    if not lists:
        z = torch.zeros(0, dtype=torch.long, device=dev)
        f = torch.zeros(0, dtype=dt, device=dev)
        return MeanJacobian(z, z, f.view(0, 3), f.view(0, 3, 3), f)
    return MeanJacobian(*(torch.cat(x) for x in zip(*lists)))


def fisher_from_jacobian(mj: MeanJacobian, n: int, num_pixels: int,
                         noise: SensorNoise = SensorNoise()):
    """The exact full ``J^T Sigma^-1 J`` (3n x 3n scipy sparse CSR) from :func:`mean_jacobian`."""
    import scipy.sparse as sp
    g = mj.gaussian.cpu().numpy()
    p = mj.pixel.cpu().numpy()
    cols = (3 * g[:, None] + np.arange(3)[None]).ravel()
    blocks = []
    if noise.use_depth:
        vals = (mj.depth.double() * mj.depth_weight.double().sqrt()[:, None]).cpu().numpy().ravel()
        blocks.append(sp.csr_matrix((vals, (np.repeat(p, 3), cols)), shape=(num_pixels, 3 * n)))
    if noise.use_color:
        vals = (mj.color.double() / noise.color_sigma).cpu().numpy()     # (P, 3ch, 3)
        for ch in range(3):
            blocks.append(sp.csr_matrix((vals[:, ch].ravel(), (np.repeat(p, 3), cols)),
                                        shape=(num_pixels, 3 * n)))
    J = sp.vstack(blocks).tocsr()
    return (J.T @ J).tocsr()


def position_information(gmap_or_tensors, camera: PinholeCamera, cam_to_world,
                         noise: SensorNoise = SensorNoise(), ids=None, differentiable=False,
                         device=None, dtype=torch.float32, near=0.05, far=50.0, background=None,
                         max_pairs=DEFAULT_MAX_PAIRS, t_min=T_MIN, threads=1,
                         backend: str = 'auto', **kw):
    """Per-Gaussian Fisher blocks of the means for one RGB-D view, (N, 3, 3).

    ``gmap_or_tensors``: a GaussianMap, or a dict of render tensors (``map_tensors``).
    ``ids``: optional index array; then only those rows are returned (M, 3, 3), in that order.
    Returns numpy float64 by default; with ``differentiable=True`` a torch tensor carrying a
    gradient w.r.t. ``cam_to_world`` (pass a torch pose with requires_grad) and the map tensors.
    ``threads`` > 1 (not with ``differentiable``): the image is cut into at least that many
    row bands, processed by that many Python threads (torch kernels release the GIL; no
    OpenMP pool that spins on busy cores); the same blocks up to summation order.
    ``backend``: how the per-pair moment sums run without ``differentiable`` on the CPU:
    ``'numba'`` (one compiled pass, :mod:`.information_kernels`; ``threads`` unused),
    ``'torch'`` (the row bands above), or ``'auto'`` (numba where it imports).
    """
    if backend not in INFO_BACKENDS:
        raise ValueError(f'backend must be one of {INFO_BACKENDS}, got {backend!r}')
    ts, n = _tensors(gmap_or_tensors, device, dtype)
    n = ts['means'].shape[0] if n is None else n
    dt, dev = ts['means'].dtype, ts['means'].device
    bg = _bg(background, dt, dev)
    ctx = torch.enable_grad() if differentiable else torch.no_grad()
    sensed = noise.use_color or noise.use_depth
    kernel = (_info_kernels(backend == 'numba')
              if sensed and not differentiable and dev.type == 'cpu' and backend != 'torch'
              else None)
    H = None if kernel is None else _information_compiled(
        kernel, ts, n, camera, cam_to_world, noise, bg, t_min, max_pairs, near, far, **kw)
    if H is not None:
        return H if ids is None else H[_checked_ids(ids, n)]
    with ctx:
        proj = project(ts['means'], ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'],
                       camera, cam_to_world, near, far, **kw)
        cz = torch.cat([proj.colors.T, proj.pc[:, 2][None]], 0)      # (4, K)
        E = torch.zeros(NUM_MOMENTS, proj.ids.shape[0], dtype=dt, device=dev)

        def band(rows):
            bp = band_pairs(proj, rows[0], rows[1], t_min)
            return None if bp is None else (bp.live_pairs(bp.k)[0], _band_moments(bp, noise, bg, cz))
        if sensed:
            if threads > 1 and not differentiable:
                wdt = (proj.box[:, 1] - proj.box[:, 0] + 1) * (proj.box[:, 3] - proj.box[:, 2] + 1)
                per = min(max_pairs, int(wdt.sum()) // int(threads) + 1)
                parts = _band_pool(int(threads)).map(_in_thread(band), row_bands(proj, per))
            else:
                parts = map(band, row_bands(proj, max_pairs))
            for part in parts:
                if part is not None:
                    E = E.index_add(1, *part)
        Hc = _blocks_from_moments(E, _alpha_coefficients(proj, camera))
        # camera frame -> world: d/dmu = (d/dp_cam) R^T, H_world = R H_cam R^T
        R = proj.R
        A = (Hc[None] * R[:, None, :, None]).sum(2)                   # A[l, j] = (H_cam R^T)[j, l]
        Hw = (R[:, None, :, None] * A[None]).sum(2)                   # (3, 3, K)
        H = torch.zeros(9, n, dtype=dt, device=dev).index_add(1, proj.ids, Hw.reshape(9, -1))
        H = H.T.reshape(n, 3, 3)
        if ids is not None:
            H = H[torch.as_tensor(_checked_ids(ids, n), device=dev)]
    if differentiable:
        return H
    return H.double().cpu().numpy()


INFO_BACKENDS = ('auto', 'numba', 'torch')


def _info_kernels(required: bool):
    """information_kernels (projection, moment sums, blocks), or None without numba."""
    return optional_kernels('semsafe_ros.render.information_kernels',
                            'information backend numba', required)


def _checked_ids(ids, n: int) -> np.ndarray:
    idx = np.ascontiguousarray(np.asarray(ids, dtype=np.int64).ravel())
    if idx.size and (idx.min() < -n or idx.max() >= n):
        raise ValueError(f'position_information: ids out of range for {n} Gaussians')
    return idx


def _project_compiled(kernel, ts, camera: PinholeCamera, cam_to_world, near, far,
                      blur=DEFAULT_BLUR):
    """:func:`.splat.project` by the compiled kernel, float64 numpy: (ids, pc, mean2d,
    conic, cov_cam, box, R) of the projected Gaussians, front to back."""
    check_render_inputs(ts['means'], ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'])
    if not (0 < near < far):
        raise ValueError(f'need 0 < near < far, got near={near}, far={far}')
    T = pose_tensor(cam_to_world, torch.float64, ts['means'].device).detach().numpy()
    R = np.ascontiguousarray(T[:3, :3])
    return kernel.project(
        _f64(ts['means']), _f64(ts['quats']), _f64(ts['log_scales']), _f64(ts['opacity']), R,
        np.ascontiguousarray(T[:3, 3]), float(camera.fx), float(camera.fy), float(camera.cx),
        float(camera.cy), int(camera.width), int(camera.height), float(near), float(far),
        float(blur)) + (R,)


def _f64(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)


def _information_compiled(kernel, ts, n: int, camera: PinholeCamera, cam_to_world,
                          noise: SensorNoise, bg, t_min, max_pairs, near, far, **kw):
    """The blocks (n, 3, 3) of :func:`position_information` by the compiled kernels, float64
    from projection to world frame: project, the moment sums per Gaussian, the blocks. None
    when the boxes hold more than ``max_pairs`` pairs (the torch bands then bound the
    memory). The torch projection and per-Gaussian algebra were about 40% of an ICL view's
    time around the compiled moment sums (their ~100 small ops per call)."""
    ids, pc, mean2d, conic, cov, box, R = _project_compiled(kernel, ts, camera, cam_to_world,
                                                            near, far, **kw)
    K = len(ids)
    H = np.zeros((n, 3, 3))
    if K == 0:
        return H

    def rows(x):   # (K, c) -> c contiguous rows
        return tuple(np.ascontiguousarray(c) for c in x.T)
    col = _f64(ts['colors'])[ids]
    bg0, bg1, bg2 = (float(v) for v in bg)
    E = np.zeros((K, NUM_MOMENTS))   # the kernel adds a Gaussian's sums together
    done = kernel.moments(
        *rows(mean2d), *rows(conic), _f64(ts['opacity'])[ids], *rows(box), *rows(col),
        np.ascontiguousarray(pc[:, 2]), int(camera.width), int(camera.height), float(t_min),
        bool(noise.use_color), bool(noise.use_depth), bg0, bg1, bg2,
        1.0 / float(noise.color_sigma) ** 2, float(noise.depth_alpha_min),
        float(noise.depth_sigma0), float(noise.depth_sigma_quad), int(max_pairs), E)
    if not done:
        return None
    Hw = np.empty((K, 3, 3))
    kernel.world_blocks(pc, conic, cov, E, float(camera.fx), float(camera.fy), R, _MMT_ARRAY,
                        Hw)
    H[ids] = Hw
    return H


_MMT_ARRAY = np.array(_MMT, dtype=np.int64)


_POOL = {}


def _band_pool(n: int):
    """A shared pool of ``n`` threads for the row bands of :func:`position_information`."""
    if n not in _POOL:
        from concurrent.futures import ThreadPoolExecutor
        _POOL[n] = ThreadPoolExecutor(n, thread_name_prefix='semsafe-bands')
    return _POOL[n]


def _in_thread(fn):
    """fn run in a pool thread with the caller's grad mode and torch thread count."""
    grad, n = torch.is_grad_enabled(), torch.get_num_threads()

    def run(*a):
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
        with torch.set_grad_enabled(grad):
            return fn(*a)
    return run


def information_utility(H_view, H_prior) -> torch.Tensor:
    """I = tr(H H_prior^-1) for block-diagonal H and prior (sum of per-Gaussian traces).
    With a block-diagonal prior only the diagonal blocks of the view's J^T J enter I, so
    the block model gives I exactly."""
    H_view = torch.as_tensor(H_view)
    H_prior = torch.as_tensor(H_prior, dtype=H_view.dtype, device=H_view.device)
    X = torch.linalg.solve(H_prior, H_view)
    return X.diagonal(dim1=-2, dim2=-1).sum()


def visibility(gmap_or_tensors, camera: PinholeCamera, cam_to_world, device=None,
               dtype=torch.float32, **kw) -> np.ndarray:
    """Per-Gaussian depth-tested visibility weight, (N,) numpy: sum over pixels of T_i alpha_i
    (0 = not seen; a fully visible opaque Gaussian covering k pixels scores about k)."""
    ts, n = _tensors(gmap_or_tensors, device, dtype)
    n = ts['means'].shape[0] if n is None else n
    with torch.no_grad():
        r = render(ts['means'], ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'],
                   camera, cam_to_world, **kw)
    return r.visibility(n).double().cpu().numpy()



def dense_position_fisher(ts: dict, camera: PinholeCamera, cam_to_world,
                          noise: SensorNoise = SensorNoise(), background=None, **kw) -> torch.Tensor:
    """The exact, full ``J^T Sigma^-1 J`` (3N x 3N) of the means by autograd, for tiny scenes
    only (one backward pass per output pixel value): the reference the blocks approximate."""
    n = ts['means'].shape[0]
    rest = (ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'])
    kw = dict(kw, background=background)
    with torch.no_grad():
        r = render(ts['means'], *rest, camera, cam_to_world, **kw)
    H = torch.zeros(3 * n, 3 * n, dtype=ts['means'].dtype, device=ts['means'].device)
    if noise.use_depth:
        Jd = torch.autograd.functional.jacobian(
            lambda m: render(m, *rest, camera, cam_to_world, **kw).depth, ts['means']).reshape(-1, 3 * n)
        wd = ((r.alpha >= max(noise.depth_alpha_min, 1e-10)).to(Jd.dtype)
              / noise.depth_sigma(r.depth)).reshape(-1, 1)
        H += (Jd * wd).T @ (Jd * wd)
    if noise.use_color:
        Jc = torch.autograd.functional.jacobian(
            lambda m: render(m, *rest, camera, cam_to_world, **kw).color, ts['means']).reshape(-1, 3 * n)
        H += Jc.T @ Jc / noise.color_sigma ** 2
    return H


def block_approximation_error(H_full, prior_scale: float) -> dict:
    """What the per-Gaussian 3x3 blocks lose against the full ``H`` (3N x 3N, numpy or torch).

    - ``offdiag_frobenius``: ||H - blockdiag(H)||_F / ||H||_F;
    - ``utility_error``: relative error of I = tr(H P^-1) with a block-diagonal prior P
      (0 up to rounding: I only reads the diagonal blocks);
    - ``marginal_cov_trace_error_{median,max}``: per Gaussian, relative error of the trace of
      the posterior position covariance, block ``(P_i + H_i)^-1`` vs the exact marginal of
      ``(P + H)^-1``, with ``P = prior_scale I``. Positive = the block model is overconfident.
    """
    H = np.asarray(H_full.detach().cpu() if isinstance(H_full, torch.Tensor) else H_full, np.float64)
    n = H.shape[0] // 3
    blocks = np.stack([H[3 * i:3 * i + 3, 3 * i:3 * i + 3] for i in range(n)])
    Hb = np.zeros_like(H)
    for i in range(n):
        Hb[3 * i:3 * i + 3, 3 * i:3 * i + 3] = blocks[i]
    P = prior_scale * np.eye(3 * n)
    full_cov = np.linalg.inv(P + H)
    tr_full = np.array([np.trace(full_cov[3 * i:3 * i + 3, 3 * i:3 * i + 3]) for i in range(n)])
    tr_block = np.trace(np.linalg.inv(prior_scale * np.eye(3) + blocks), axis1=1, axis2=2)
    rel = (tr_full - tr_block) / tr_full
    u_full = np.trace(np.linalg.solve(P, H))
    u_block = np.trace(np.linalg.solve(P, Hb))
    return {'gaussians': n, 'prior_scale': prior_scale,
            'offdiag_frobenius': float(np.linalg.norm(H - Hb) / max(np.linalg.norm(H), 1e-300)),
            'utility_error': float(abs(u_full - u_block) / max(abs(u_full), 1e-300)),
            'marginal_cov_trace_error_median': float(np.median(rel)),
            'marginal_cov_trace_error_max': float(np.max(np.abs(rel)))}
