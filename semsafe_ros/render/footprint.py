"""Closed-form per-Gaussian Fisher blocks of the means: the fast approximation of
:func:`semsafe_ros.render.information.position_information` (the exact reference).

The exact blocks are sums over the (pixel, Gaussian) pairs of the renderer. For a
Gaussian i with 2D footprint ``alpha(p) = o exp(-d^T Q d / 2)`` (``d`` = pixel minus
projected centre, ``Q = Sigma_2d^-1``) every per-pixel term is the footprint times
factors that vary slowly across it (transmittance in front, what lies behind, the
pixel's depth). Replacing the pixel sum of the footprint part by the integral over the
image plane gives, in the camera frame,

    sum_p alpha^2                      = o^2 pi sqrt(det Sigma_2d)            =: m_i
    sum_p (d alpha/dp)(d alpha/dp)^T   = m_i / 2  J^T Q J      (J: pinhole Jacobian)
                                         + the footprint's shrinking with depth (z z)
    sum_p alpha (d alpha/dp)           = 0                      (odd in d)

so that

    H_i = m_i vis_i [ 1/2 K_grad J^T Q J (+ depth shrink)  +  K_dir e_z e_z^T ]

with ``vis_i`` the footprint's fraction inside the image (smooth in the pose), and the
per-pixel factors of the exact model averaged over 3 x 3 sample pixels of the footprint:
``K_grad = E[T^2 (|c_i - C_behind|^2 / sigma_c^2 + g_D^2 / sigma_z^2)]`` (weights alpha^2 q,
where the alpha gradient lives), ``K_dir = E[T^2 / (A^2 sigma_z^2)]`` on depth pixels
(weights alpha^2). ``C_behind`` is the colour composited behind i (background
included), ``g_D = (z_i - U_behind - D (1 - A_behind)) / A`` the depth derivative
through alpha_i divided by T_i (A, D the pixel's silhouette and depth), and the depth
terms count only where ``A >= depth_alpha_min`` (as in the exact model). Dropped: the
change of Q with the lateral position, the alpha clamp and the 1/255 cut.

T, A, D and the behind-terms come from a **footprint buffer**: a volume of render
pixels x log-depth bins into which every Gaussian in the frustum scatters its optical
depth -log(1 - alpha) (splats of about a pixel: their exact alpha at their 3 x 3 nearest
pixel centres, the renderer's own samples; larger ones bilinearly at the pyramid level
matching their footprint), the optical depth of T^2, and the optical-depth-weighted
depth, depth^2 and colour. Compositing the bins front to back gives per pixel the
transmittance in front of each bin and the silhouette, depth and colour behind it;
inside its own bin a Gaussian (its own scatter removed) sees the fraction
``Phi((z_i - mean) / std)`` of its bin-mates' optical depth in front of it (the
renderer sorts by centre depth; ties in any order). The buffer is built without a
gradient and the factors K are held fixed under the derivative; the footprint geometry
and the image border are differentiable w.r.t. the camera pose, so autograd gives a
pointwise pose gradient without the exact model's pixel-sampling ripple.

Cost (docs/perception.md, "Speed"): the buffer is held only at the pixels the masked
Gaussians read (bins x read pixels), the per-sample arithmetic runs on (9, n) arrays in
cache-sized chunks, and I = sum_i tr(H_i W_i) is summed from the blocks' 6 unique entries
without forming them (:meth:`FootprintModel.utility`). Because the factors K are held
fixed under the derivative, a view whose camera moved by at most
``FootprintParams.reuse_px`` pixels from the last one (same masked set) reuses them and
skips the buffer: only the differentiable geometry is evaluated. The no-gradient part (the
buffer's splat selection, projection, point scatter and compositing, and the factors K)
runs as compiled numba kernels (:mod:`.footprint_kernels`, float64) on CPU tensors when
numba imports, else (and on CUDA) as the torch code here, which is the reference
(``FootprintParams.backend``; the same values to float64 rounding).
:meth:`FootprintModel.utility_grad` (what ``PerceptionUtility`` calls for I and its pose
gradient) runs the whole view in those kernels when they are in use: the masked
Gaussians' samples, the buffer, K, and the closed-form entries with a hand-written
reverse-mode derivative (the same value and gradient as autograd through
:meth:`utility`), on as many threads as ``torch.get_num_threads()`` (docs/perception.md,
"Compiled I and gradient").

docs/perception.md measures the approximation against the exact blocks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .camera import PinholeCamera
from .splat import ALPHA_MAX, ALPHA_MIN, DEFAULT_BLUR, map_tensors, pose_tensor, quat_to_rotmat


@dataclass
class FootprintParams:
    depth_bin: float = 0.01       # width of the buffer's depth bins in log depth (1 %)
    max_bins: int = 128           # at most this many bins (the width doubles until they fit)
    levels: int = 4               # pyramid levels of the buffer (cells of 1, 2, 4, 8 px)
    point_sigma: float = 1.0      # [px] splats up to this footprint scatter exact point samples
    edge_px: float = 0.5          # extra softening [px] of the image border (visible fraction)
    blur: float = DEFAULT_BLUR    # the renderer's 2D low-pass dilation [px^2]
    # reuse the occlusion factors (K_grad, K_dir: the buffer's part, held fixed under the
    # derivative anyway) of the last view for a view of the same masked set whose camera
    # moved by at most this many pixels (rotation f theta + translation f |dt| / z_min of
    # the masked Gaussians); 0: never (docs/perception.md, "Reusing the occlusion factors")
    reuse_px: float = 0.5
    # the no-gradient part (buffer point scatter and compositing, occlusion factors K):
    # 'numba' compiled kernels (render/footprint_kernels.py, CPU tensors only), 'torch'
    # the reference, 'auto' numba when it imports and the map's tensors are on the CPU;
    # on CUDA tensors both 'auto' and 'numba' run torch (docs/perception.md, "Speed")
    backend: str = 'auto'
    # optical depth past which a sample is hidden (the compiled kernels skip its terms; their
    # weight in anything read is below e^(4.6 - hidden_tau), 3e-18 at 45; math.inf keeps
    # every sample, as the torch reference does; docs/perception.md, "Hidden samples")
    hidden_tau: float = 45.0

    def __post_init__(self):
        if self.backend not in ('auto', 'numba', 'torch'):
            raise ValueError(f"FootprintParams.backend must be 'auto', 'numba' or 'torch', "
                             f"got {self.backend!r}")
        if not (self.depth_bin > 0 and int(self.max_bins) == self.max_bins and self.max_bins >= 1
                and int(self.levels) == self.levels and self.levels >= 1
                and self.edge_px >= 0 and self.blur >= 0 and self.reuse_px >= 0
                and self.hidden_tau > 0):
            raise ValueError(f'invalid FootprintParams {self}')


_KERNELS = []   # the compiled kernels module once imported ([] untried, [None] unavailable)


def _kernels(required=False):
    """:mod:`footprint_kernels` (imports numba), or None when numba does not import
    (ImportError when ``required``)."""
    if not _KERNELS:
        try:
            from . import footprint_kernels
        except ImportError:
            footprint_kernels = None
        _KERNELS.append(footprint_kernels)
    if _KERNELS[0] is None and required:
        raise ImportError("FootprintParams(backend='numba') needs numba (pip install numba)")
    return _KERNELS[0]


_THREADS = object()   # in a _run argument list: the number of threads the kernel runs on


def _run(kernel, *args):
    """The compiled kernel named ``kernel`` on as many threads as torch's intra-op pool
    (``torch.set_num_threads``): the serial one on one thread, its parallel variant
    (``<kernel>_par``, :func:`footprint_kernels.threads`) on more."""
    nb = _KERNELS[0]
    n = min(torch.get_num_threads(), nb.numba.config.NUMBA_NUM_THREADS)
    if n <= 1:
        return getattr(nb, kernel)(*(1 if a is _THREADS else a for a in args))
    with nb.threads(n) as n:
        return getattr(nb, kernel + '_par')(*(n if a is _THREADS else a for a in args))


def _view_key(camera: PinholeCamera, noise, near, far, background):
    """What a view's occlusion factors depend on besides the pose and the masked set (the
    ``reuse_px`` check)."""
    return (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy,
            repr(noise), near, far,
            None if background is None else tuple(np.asarray(background, float).ravel()))


def _ndtr(x):
    return 0.5 * (1.0 + torch.erf(x * (1.0 / math.sqrt(2.0))))


def _mean_exp(t, lo, hi):
    """E[exp(-t s)] for s uniform on [lo, hi] (smooth through hi = lo)."""
    w = (hi - lo).clamp_min(1e-6)
    x = t * w
    small = x < 1e-4
    xs = torch.where(small, torch.ones_like(x), x)
    ratio = torch.where(small, 1.0 - 0.5 * x, -torch.expm1(-xs) / xs)
    return torch.exp(-t * lo) * ratio


_CHUNK = 8192   # splats per pass of the (9, n) sample arithmetic (L2-sized temporaries)
_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))   # the 6 unique entries of a 3x3


def _rot6(R):
    """(6, 6) matrix taking the 6 unique entries of a symmetric S (row vector) to those of
    R^T S R: (R^T S R)_kl = sum_ij R_ik R_jl S_ij over the unique (i, j)."""
    ii = torch.tensor([i for i, _ in _PAIRS], device=R.device)
    jj = torch.tensor([j for _, j in _PAIRS], device=R.device)
    m = R[ii][:, :, None] * R[jj][:, None, :]                    # (6, 3, 3): R_ik R_jl
    off = (ii != jj).to(R.dtype)[:, None, None]
    m = m + off * m.transpose(1, 2)
    return m[:, ii, jj]


_II = np.array([i for i, _ in _PAIRS])
_JJ = np.array([j for _, j in _PAIRS])
_OFF6 = (_II != _JJ).astype(np.float64)[:, None, None]


def _rot6_pair(A, B):
    """numpy (..., 6, 6): :func:`_rot6` with its two factors R, R replaced by A, B (so
    ``_rot6_pair(R, R)`` is ``_rot6(R)`` and, _rot6 being quadratic, its derivative along a
    tangent dR is ``_rot6_pair(dR, R) + _rot6_pair(R, dR)``); batched over leading axes."""
    m = A[..., _II, :][..., :, :, None] * B[..., _JJ, :][..., :, None, :]   # (..., 6, 3, 3)
    m = m + _OFF6 * np.swapaxes(m, -1, -2)
    return m[..., _II, _JJ]


def _sym6(A):
    """(..., 3, 3) symmetric -> (..., 6) unique entries (00, 01, 02, 11, 12, 22)."""
    return torch.stack([A[..., i, j] for i, j in _PAIRS], -1)


class FootprintModel:
    """Closed-form Fisher blocks of one map's means; world covariances built once.

    ``ts``: the render tensors of the map (:func:`semsafe_ros.render.splat.map_tensors`).
    """

    def __init__(self, ts: dict, params: Optional[FootprintParams] = None):
        self.params = FootprintParams() if params is None else params
        self.means = ts['means']
        self.opacity = ts['opacity'].clamp(max=ALPHA_MAX)
        self.colors = ts['colors']
        with torch.no_grad():
            Rg = quat_to_rotmat(ts['quats'])
            S2 = torch.exp(2.0 * ts['log_scales'])
            cov = (Rg * S2[:, None, :]) @ Rg.transpose(1, 2)    # (N, 3, 3) world
            # its 6 unique entries (00, 01, 02, 11, 12, 22): the camera-frame covariance is
            # then one (N, 6) @ (6, 6) product per view
            self.cov6 = _sym6(cov)
        self.renderable = torch.nonzero(ts['opacity'] >= ALPHA_MIN).squeeze(1)
        # what the buffer reads per renderable Gaussian, in one row: mean, covariance,
        # opacity, colour (gathered once, so that a view reads it without an index)
        self._packed = torch.cat([self.means, self.cov6, self.opacity[:, None], self.colors],
                                 1).index_select(0, self.renderable).contiguous()
        self._reuse = None       # the last view's occlusion factors (``reuse_px``)
        self.reused = 0          # how many views reused them (diagnostics)
        self._p64 = None         # the compiled path's float64 rows, built on first use:
        self._rp64 = None        # every Gaussian (_packed64), the renderable ones (buffer)
        # the compiled kernels of the no-gradient part, or None (torch)
        be = self.params.backend
        self._nb = None
        if be != 'torch':
            kern = _kernels(required=be == 'numba')
            if self.means.device.type == 'cpu':
                self._nb = kern

    def __len__(self):
        return self.means.shape[0]

    @property
    def compiled(self) -> bool:
        """Whether views run in the compiled kernels (numba, CPU) rather than in torch."""
        return self._nb is not None

    def clear_reuse(self):
        """Forget the last view's occlusion factors: the next view builds its buffer."""
        self._reuse = None

    # ---- projection shared by the buffer and the target terms ------------------
    @staticmethod
    def _project(mu, cov6, R, t, cam: PinholeCamera, blur):
        """Camera-frame mean, projected centre, 2D covariance (a, b, c) and the Jacobian
        pieces (1/z, x/z, y/z)."""
        pc = (mu - t) @ R
        cc = cov6 @ _rot6(R)                                 # (n, 6) camera frame
        x, y, z = pc.unbind(1)
        iz = 1.0 / z
        tx, ty = x * iz, y * iz
        fx, fy = cam.fx, cam.fy
        # J = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]: rows jx = fx/z (1, 0, -tx), jy
        s00, s01, s02, s11, s12, s22 = cc.unbind(1)
        kx, ky = fx * iz, fy * iz
        a = kx * kx * (s00 - 2 * tx * s02 + tx * tx * s22) + blur
        b = kx * ky * (s01 - tx * s12 - ty * s02 + tx * ty * s22)
        c = ky * ky * (s11 - 2 * ty * s12 + ty * ty * s22) + blur
        u = fx * tx + cam.cx
        v = fy * ty + cam.cy
        return pc, u, v, a, b, c, iz, tx, ty

    # ---- the footprint buffer -----------------------------------------------------
    def buffer(self, R, t, cam: PinholeCamera, near, far, background=None, depth_range=None,
               needed=None):
        """Composited footprint volume for one view (no gradient), at the read pixels only.

        A splat whose footprint is about a pixel (sigma <= ``point_sigma``) scatters its
        exact alpha at the 3 x 3 pixel centres around it, the renderer's own samples
        (a smeared, mass-preserving scatter makes the occlusion much too uniform: the
        renderer's sub-pixel splats leave holes that E[T] must see). A larger splat
        scatters bilinearly at the pyramid level whose cell matches its footprint (level
        L: cells of 2^L px), so it covers its area; the levels are upsampled to pixels and
        summed (optical depth and its moments add).

        ``needed``: optional (H * W,) bool of the pixels that will be read (default all);
        only those are held (a (bins, read pixels) volume, not (bins, H, W)): a small
        splat's samples elsewhere are dropped before the scatter, and a small splat none of
        whose samples lands on one is skipped (the values read are unchanged)."""
        if self._nb:
            return self._buffer_nb(R, t, cam, near, far, background, depth_range, needed)
        p = self.params
        W, H = cam.width, cam.height
        dev = self.means.device
        acc = self.means.dtype
        with torch.no_grad():
            R, t = R.detach(), t.detach()
            X = self._packed
            z = (X[:, 0:3] - t) @ R[:, 2]
            inz = (z > near) & (z < far)
            if not bool(inz.all()):
                X = torch.index_select(X, 0, torch.nonzero(inz).squeeze(1))
            _, u, v, a, b, c, iz, _, _ = self._project(X[:, 0:3], X[:, 3:9], R, t, cam,
                                                       p.blur)
            level = _level(a, c, p)
            ra, rc = 3.0 * a.sqrt(), 3.0 * c.sqrt()
            keep = ((u + ra > -0.5) & (u - ra < W - 0.5) & (v + rc > -0.5)
                    & (v - rc < H - 0.5))
            if needed is None:
                needed = torch.ones(H * W, dtype=torch.bool, device=dev)
            else:   # a small splat's samples: the 3 x 3 around round(u, v)
                near_px = torch.nn.functional.max_pool2d(
                    needed.view(1, 1, H, W).to(acc), 3, stride=1, padding=1).view(-1) > 0
                cpx = (torch.round(v).clamp(0, H - 1) * W
                       + torch.round(u).clamp(0, W - 1)).long()
                keep &= near_px[cpx] | (level > 0)
            if not bool(keep.all()):
                kk = torch.nonzero(keep).squeeze(1)
                u, v, a, b, c, iz, level, X = (torch.index_select(x, 0, kk)
                                               for x in (u, v, a, b, c, iz, level, X))
            rendered = int(u.numel())
            cols = torch.nonzero(needed).squeeze(1)          # the read pixels, in order
            npix = int(cols.numel())
            compact = torch.full((H * W,), -1, dtype=torch.long, device=dev)
            compact[cols] = torch.arange(npix, device=dev)
            z = 1.0 / iz
            det = (a * c - b * b).clamp_min(1e-12)
            o = X[:, 9]
            # bins of a fixed log-depth width on a fixed grid (so that a bin boundary does not
            # move with the pose), doubled until they fit max_bins, over ``depth_range`` (the
            # masked Gaussians' depths); what lies nearer is one bin in front, what lies
            # farther one bin behind (their order does not matter to the masked ones)
            width = p.depth_bin
            lz = torch.log(z)
            if depth_range is not None:
                lo, hi = (math.log(max(d, near)) for d in depth_range)
            else:
                lo = float(lz.min()) if z.numel() else math.log(near)
                hi = float(lz.max()) if z.numel() else math.log(far)
            while (math.floor(hi / width) - math.floor(lo / width) + 1) > p.max_bins - 2:
                width *= 2.0
            lz0 = (math.floor(lo / width) - 1) * width       # bin 0: everything nearer
            B = int(math.floor(hi / width) - math.floor(lo / width) + 3)
            scale = 1.0 / width
            bins = torch.floor((lz - lz0) * scale).long().clamp(0, B - 1)
            small = level == 0
            sel = None if bool(small.all()) else torch.nonzero(small).squeeze(1)
            # point samples of the small splats, at the read pixels only: per unit of optical
            # depth tau they carry (1, z, z^2, c); tau2 = 2 tau there (T^2 at a pixel)
            per_g = torch.cat([torch.ones_like(z)[:, None], z[:, None], (z * z)[:, None],
                               X[:, 10:13]], 1)
            point = torch.zeros(B * npix, 6, dtype=acc, device=dev)
            # read column of each pixel, padded by one pixel of -1 (off the image)
            colpad = torch.full((H + 2, W + 2), -1, dtype=torch.long, device=dev)
            colpad[1:-1, 1:-1] = compact.view(H, W)
            colpad = colpad.view(-1)
            sub = (u, v, a, b, c, det, o, bins, per_g) if sel is None else tuple(
                torch.index_select(x, 0, sel) for x in (u, v, a, b, c, det, o, bins, per_g))
            for s0 in range(0, sub[0].numel(), _CHUNK):   # (9, n) temporaries in cache
                _point_scatter(point, *(x[s0:s0 + _CHUNK] for x in sub), colpad, npix, W, H)
            # (bins x read pixels, 7): tau (E[T]), tau2 (E[T^2]), tau z, tau z^2, tau c
            total = torch.cat([point[:, :1], 2.0 * point[:, :1], point[:, 1:]], 1)
            if p.levels > 1 and sel is not None:
                mass = o * (2.0 * math.pi) * det.sqrt()          # sum_p alpha
                # sum_p alpha (2 - alpha): E[(1 - alpha)^2] = 1 - E[alpha (2 - alpha)] over a cell
                mass_sq = 2.0 * mass - o * o * math.pi * det.sqrt()
                coarse = None   # levels >= 1, summed top-down with one 2x upsample per step
                for L in range(p.levels - 1, 0, -1):
                    WL, HL = -(-W // 2 ** L), -(-H // 2 ** L)
                    sel = torch.nonzero(level == L).squeeze(1)
                    if sel.numel() == 0:
                        if coarse is not None:
                            coarse = _up2(coarse, HL, WL)
                        continue
                    s = float(2 ** L)
                    uL = (u[sel] + 0.5) / s - 0.5
                    vL = (v[sel] + 0.5) / s - 0.5
                    x0, y0 = torch.floor(uL), torch.floor(vL)
                    fu, fv = uL - x0, vL - y0
                    x0, y0 = x0.long(), y0.long()
                    mL = mass[sel] / (s * s)
                    m2L = mass_sq[sel] / (s * s)
                    base = bins[sel] * (HL * WL)
                    rows, taus, tau2s = [], [], []
                    for dx, dy, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                                      (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
                        xx, yy = x0 + dx, y0 + dy
                        ok = ((xx >= 0) & (xx < WL) & (yy >= 0) & (yy < HL)).to(acc)
                        rows.append(base + yy.clamp(0, HL - 1) * WL + xx.clamp(0, WL - 1))
                        taus.append(-torch.log1p(-(mL * w).clamp(max=ALPHA_MAX)) * ok)
                        tau2s.append(-torch.log1p(-(m2L * w).clamp(max=ALPHA_MAX)) * ok)
                    tau, tau2 = torch.cat(taus), torch.cat(tau2s)
                    pg = per_g[sel.repeat(4)]
                    feat = torch.cat([tau[:, None], tau2[:, None], tau[:, None] * pg[:, 1:]], 1)
                    volL = torch.zeros(B * HL * WL, 7, dtype=acc, device=dev).index_add_(
                        0, torch.cat(rows), feat)
                    volL = volL.view(B, HL, WL, 7).permute(0, 3, 1, 2)    # (B, 7, HL, WL)
                    coarse = volL if coarse is None else _up2(coarse, HL, WL) + volL
                if coarse is not None:   # the last 2x upsample, at the read pixels only
                    total += _up2_at(coarse, cols, W).permute(0, 2, 1).reshape(B * npix, 7)
            bg = (torch.zeros(3, dtype=acc, device=dev) if background is None
                  else torch.as_tensor(background, dtype=acc, device=dev).reshape(3))
            # composite the bins front to back at the read pixels
            vol = total.view(B, npix, 7)
            tb, tb2 = vol[..., 0], vol[..., 1]
            has = tb > 1e-12
            tsafe = torch.where(has, tb, torch.ones_like(tb))
            zm = vol[..., 2] / tsafe
            cm = vol[..., 4:] / tsafe[..., None]
            ab = 1.0 - torch.exp(-tb)                        # bin alpha
            lam2 = torch.cumsum(tb2, 0) - tb2                # optical depth of T^2 in front
            lam = torch.cumsum(tb, 0) - tb                   # optical depth in front of the bin
            wb = torch.exp(-lam) * ab

            def behind(x):                                   # composite of the bins after
                return x.sum(0, keepdim=True) - torch.cumsum(x, 0)
            Tpast = torch.exp(-(lam + tb))
            ok = Tpast > 1e-12
            Tp = torch.where(ok, Tpast, torch.ones_like(Tpast))
            A_b = torch.where(ok, behind(wb) / Tp, torch.ones_like(Tp)).clamp(0.0, 1.0)
            U_b = torch.where(ok, behind(wb * zm) / Tp, zm)
            C_b = torch.where(ok[..., None], behind(wb[..., None] * cm) / Tp[..., None], cm)
            C_b = C_b + (1.0 - A_b)[..., None] * bg
            A = wb.sum(0)
            U = (wb * zm).sum(0)
            dt = self.means.dtype
            # channel-first, one column per (bin, read pixel): lam2, tau, tau2, tau z,
            # tau z^2, tau c (3), A_behind, U_behind, C_behind (3)
            vol = torch.cat([lam2[..., None], vol, A_b[..., None],
                             U_b[..., None], C_b], dim=-1).reshape(B * npix, -1).T.contiguous()
            vol = vol.to(dt)
            pix = torch.stack([A, U], dim=0).to(dt)          # (2, P): silhouette, sum w z
        return {'vol': vol, 'pix': pix, 'lz0': lz0, 'scale': scale, 'bins': B,
                'compact': compact, 'npix': npix, 'rendered': rendered}

    def _buffer_nb(self, R, t, cam: PinholeCamera, near, far, background, depth_range, needed):
        """:meth:`buffer` with the compiled kernels (CPU, float64): selection and
        projection, point scatter, pyramid levels and compositing; the same values as the
        torch code to float64 rounding (test/test_perception_footprint_kernels.py)."""
        p = self.params
        W, H = cam.width, cam.height
        with torch.no_grad():
            R64 = R.detach().double().cpu().numpy()
            t64 = t.detach().double().cpu().numpy()
        if needed is None:
            need = np.ones(H * W, dtype=np.bool_)
            near_px = need
        else:
            need = needed.detach().cpu().numpy().astype(np.bool_).reshape(-1)
            pad = np.zeros((H + 2, W + 2), dtype=np.bool_)   # 3 x 3 dilation
            pad[1:-1, 1:-1] = need.reshape(H, W)
            near_px = np.zeros((H, W), dtype=np.bool_)
            for dy in range(3):
                for dx in range(3):
                    near_px |= pad[dy:dy + H, dx:dx + W]
            near_px = near_px.reshape(-1)
        if self._rp64 is None:
            self._rp64 = np.ascontiguousarray(self._packed64()[self.renderable.cpu().numpy()])
        X = self._rp64
        kk, proj, level = _run(
            'project_keep', X, R64, t64, _rot6_pair(R64, R64), float(cam.fx),
            float(cam.fy), float(cam.cx), float(cam.cy), W, H, float(near), float(far),
            float(p.blur), near_px, float(p.point_sigma), int(p.levels))
        u, v, a, b, c, iz = proj
        rendered = int(u.size)
        cols = np.flatnonzero(need)                          # the read pixels, in order
        npix = int(cols.size)
        compact = np.full(H * W, -1, dtype=np.int64)
        compact[cols] = np.arange(npix)
        lz = np.log(1.0 / iz)
        width = p.depth_bin
        if depth_range is not None:
            lo, hi = (math.log(max(d, near)) for d in depth_range)
        else:
            lo = float(lz.min()) if lz.size else math.log(near)
            hi = float(lz.max()) if lz.size else math.log(far)
        while (math.floor(hi / width) - math.floor(lo / width) + 1) > p.max_bins - 2:
            width *= 2.0
        lz0 = (math.floor(lo / width) - 1) * width
        B = int(math.floor(hi / width) - math.floor(lo / width) + 3)
        scale = 1.0 / width
        bins = np.clip(np.floor((lz - lz0) * scale), 0, B - 1).astype(np.int64)
        colpad = np.full((H + 2, W + 2), -1, dtype=np.int64)
        colpad[1:-1, 1:-1] = compact.reshape(H, W)
        point = np.zeros((B * npix, 6))
        _run('point_scatter', point, u, v, a, b, c, iz, level, X, kk, bins, colpad.reshape(-1),
             npix, W, H, _THREADS, float(p.hidden_tau))
        total = _run('pyramid_total', point, u, v, a, b, c, iz, level, X, kk, bins, B, npix,
                     cols, W, H, int(p.levels))
        bg = (np.zeros(3) if background is None
              else np.asarray(background, dtype=np.float64).reshape(3))
        vol, pix = _run('composite', total, B, npix, bg, float(p.hidden_tau))
        return {'vol': torch.from_numpy(vol).T, 'pix': torch.from_numpy(pix),
                'np': (vol, pix, compact), 'lz0': lz0, 'scale': scale, 'bins': B,
                'compact': torch.from_numpy(compact), 'npix': npix, 'rendered': rendered}

    # ---- the closed-form blocks -----------------------------------------------------
    def _terms(self, cam_to_world, ids, camera: PinholeCamera, noise, near, far, background):
        """What both :meth:`information` and :meth:`utility` need for the view: the pose
        tensor T, the positions ``front`` (into ``ids``) of the masked Gaussians in front,
        their camera-frame block entries (00, 01, 02, 11, 12, 22) as (n, 6) and the
        diagnostics; None for the entries when nothing is seen."""
        p = self.params
        dev, dt = self.means.device, self.means.dtype
        T = pose_tensor(cam_to_world, dt, dev)
        R, t = T[:3, :3], T[:3, 3]
        ids = self._checked_ids(ids)
        idx = torch.as_tensor(ids, device=dev)
        W, H = camera.width, camera.height
        none = (T, idx, None, None, {'visible': 0, 'rendered': 0})
        with torch.no_grad():
            z_all = (self.means[idx] - t.detach()) @ R.detach()[:, 2]
            front = torch.nonzero((z_all > near) & (z_all < far)
                                  & (self.opacity[idx] >= ALPHA_MIN)).squeeze(1)
        if front.numel() == 0:
            return none
        k = idx[front]
        pc, u, v, a, b, c, iz, tx, ty = self._project(self.means[k], self.cov6[k], R, t, camera,
                                                      p.blur)
        z = pc[:, 2]
        det = (a * c - b * b).clamp_min(1e-12)
        o = self.opacity[k]
        key = _view_key(camera, noise, near, far, background)
        Td = T.detach().double().cpu().numpy()
        if p.reuse_px > 0 and self._reusable(key, ids, Td, camera):
            self.reused += 1
            K_grad, K_dir = (torch.index_select(x, 0, front).to(dt) for x in self._reuse['K'])
            return self._entries(T, idx, front, u, v, a, b, c, det, o, iz, tx, ty, camera,
                                 K_grad, K_dir, self._reuse['rendered'])
        with torch.no_grad():   # the pixels the masked Gaussians' samples read
            ad, cd, dd = a.detach(), c.detach(), det.detach()
            level = _level(ad, cd, p)
            samples = _samples(u.detach(), v.detach(), ad, b.detach(), cd, dd, o,
                               _sample_step(ad, cd, p, level), W, H, with_q=True)
            needed = torch.zeros(W * H, dtype=torch.bool, device=dev)
            needed[samples[0][samples[1] > 0]] = True
            zf = z.detach()
        if not bool(needed.any()):   # no sample of a masked Gaussian lands in the image
            return none
        buf = self.buffer(R, t, camera, near, far, background,
                          depth_range=(float(zf.min()), float(zf.max())), needed=needed)
        K_grad, K_dir = self._occlusion_factors(buf, zf, level, samples, ad, dd, o,
                                                self.colors[k], noise)
        if p.reuse_px > 0:   # z_min of the masked Gaussians with a sample in the image
            had = (samples[1] > 0).any(0)
            # K over the whole masked set (0 for those behind the camera)
            Ks = tuple(torch.zeros(idx.numel(), dtype=dt, device=dev).index_copy_(0, front, x)
                       for x in (K_grad, K_dir))
            self._reuse = dict(key=key, ids=ids.copy(), T=Td, zmin=float(zf[had].min()), K=Ks,
                               rendered=buf['rendered'])
        return self._entries(T, idx, front, u, v, a, b, c, det, o, iz, tx, ty, camera,
                             K_grad, K_dir, buf['rendered'])

    def _reusable(self, key, ids, Td, camera):
        """Whether the last view's occlusion factors serve this one: same masked set, camera,
        noise and planes, and a camera motion of at most
        ``reuse_px`` pixels (rotation angle f theta plus translation f |dt| / z_min, z_min
        the nearest masked Gaussian with a sample in the image at the last view). A masked
        Gaussian that had no sample in the image then (or was behind the camera) keeps
        K = 0: one entering at the border within the move, about reuse_px / width of the
        view."""
        r = self._reuse
        if r is None or r['key'] != key or r['ids'].shape != ids.shape \
                or not np.array_equal(r['ids'], ids):
            return False
        T0 = r['T']
        theta = np.linalg.norm(Td[:3, :3] - T0[:3, :3]) / math.sqrt(2.0)   # ~ rotation angle
        shift = float(np.linalg.norm(Td[:3, 3] - T0[:3, 3])) / max(r['zmin'], 1e-6)
        return max(camera.fx, camera.fy) * (theta + shift) <= self.params.reuse_px

    def _entries(self, T, idx, front, u, v, a, b, c, det, o, iz, tx, ty, camera, K_grad, K_dir,
                 rendered):
        """The closed-form block entries (differentiable geometry, factors K fixed)."""
        p = self.params
        dt = self.means.dtype
        W, H = camera.width, camera.height
        mass2 = o * o * math.pi * det.sqrt()                # sum_p alpha^2
        # visible fraction of the footprint (alpha^2 has covariance Sigma_2d / 2)
        su = (0.5 * a + p.edge_px ** 2).sqrt()
        sv = (0.5 * c + p.edge_px ** 2).sqrt()
        vis = (_ndtr((u + 0.5) / su) * _ndtr((W - 0.5 - u) / su)
               * _ndtr((v + 0.5) / sv) * _ndtr((H - 0.5 - v) / sv))
        with torch.no_grad():   # the renderer's guard band: 1.3x the field of view
            lim_x = 1.3 * max(camera.cx + 0.5, W - 0.5 - camera.cx) / camera.fx
            lim_y = 1.3 * max(camera.cy + 0.5, H - 0.5 - camera.cy) / camera.fy
            seen = (vis > 1e-6) & (tx.abs() <= lim_x) & (ty.abs() <= lim_y)
        scale = mass2 * vis * seen.to(dt)
        # J^T Q J, Q = Sigma_2d^-1 = [[c, -b], [-b, a]] / det; J rows fx/z (1, 0, -tx), fy/z (0, 1, -ty)
        kx, ky = camera.fx * iz, camera.fy * iz
        qa, qb, qc = c / det * kx * kx, -b / det * kx * ky, a / det * ky * ky
        h02 = -(qa * tx + qb * ty)
        h12 = -(qb * tx + qc * ty)
        h22 = qa * tx * tx + 2 * qb * tx * ty + qc * ty * ty
        # the footprint shrinks as z grows (Sigma_2d - blur ~ 1/z^2): d alpha/dz gains
        # -alpha d^T Q Sigma_g Q d / z, whose square integrates (Gaussian moments) to
        # 2 m [(3/4) tr(Q Sigma_g)^2 - det(Q Sigma_g)] / z^2 (with the 1/2 of f below)
        blur = p.blur
        ga, gc = a - blur, c - blur
        trG = (c * ga - 2 * b * b + a * gc) / det            # tr(Q Sigma_g)
        detG = (ga * gc - b * b).clamp_min(0.0) / det
        h22 = h22 + 2.0 * (0.75 * trG * trG - detG) * iz * iz
        f = 0.5 * K_grad * scale
        E = torch.stack([qa, qb, h02, qc, h12, h22], 1) * f[:, None]
        E = E + torch.nn.functional.pad((K_dir * scale)[:, None], (5, 0))
        return T, idx, front, E, {'visible': int(seen.sum()), 'rendered': rendered}

    def information(self, cam_to_world, ids, camera: PinholeCamera, noise, near=0.05, far=50.0,
                    background=None, frame='world'):
        """(M, 3, 3) Fisher blocks of the means ``ids`` for the view ``cam_to_world``
        (a torch 4x4 with requires_grad gives a differentiable result), plus a dict of
        diagnostics (``visible``: masked Gaussians whose footprint meets the image,
        ``rendered``: Gaussians scattered into the buffer)."""
        T, idx, front, E, diag = self._terms(cam_to_world, ids, camera, noise, near, far,
                                             background)
        Hout = torch.zeros(idx.numel(), 3, 3, dtype=self.means.dtype, device=self.means.device)
        if E is None:
            return Hout + 0.0 * T.sum(), diag
        Hc = E[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].view(-1, 3, 3)
        if frame == 'world':
            R = T[:3, :3]
            Hc = R @ Hc @ R.T
        return Hout.index_put((front,), Hc), diag

    def utility(self, cam_to_world, ids, weights, camera: PinholeCamera, noise, near=0.05,
                far=50.0, background=None):
        """sum_i tr(H_i W_i) over the means ``ids`` (float64 scalar tensor, differentiable
        w.r.t. a torch ``cam_to_world`` with requires_grad) and the diagnostics of
        :meth:`information`, without forming the blocks: ``weights`` (M, 6) are the unique
        entries (00, 01, 02, 11, 12, 22) of the symmetric world-frame W_i (typically
        H_prior_i^-1), or (M, 3, 3); the trace is taken in the camera frame, R^T W_i R."""
        T, idx, front, E, diag = self._terms(cam_to_world, ids, camera, noise, near, far,
                                             background)
        if E is None:
            return (0.0 * T.sum()).double(), diag
        w = torch.as_tensor(weights, device=self.means.device)
        if w.dim() == 3:
            w = _sym6(w)
        w = w.to(E.dtype).index_select(0, front) @ _rot6(T[:3, :3])   # camera frame
        # tr(H W) of two symmetric matrices from their unique entries: off-diagonals twice
        mult = torch.tensor([1.0, 2.0, 2.0, 1.0, 2.0, 1.0], dtype=E.dtype, device=E.device)
        return ((E * w).double() @ mult.double()).sum(), diag

    def utility_grad(self, cam_to_world, ids, weights, camera: PinholeCamera, noise, near=0.05,
                     far=50.0, background=None, tangents=None):
        """:meth:`utility` (as a float) and its derivatives w.r.t. the camera pose, with the
        factors K held fixed as there: along each of ``tangents`` ((d, 4, 4) derivatives of
        ``cam_to_world``, e.g. :func:`~semsafe_ros.perception.pose.camera_pose_jacobian`
        moved to the front axis), or, without them, w.r.t. each entry of the 4 x 4 (a (4, 4)
        array, the bottom row 0). Returns (value, derivatives, diagnostics).

        With the compiled kernels (CPU) the whole view runs in them, in float64: the
        masked Gaussians' samples, the buffer, the factors and the closed-form entries with
        their reverse-mode adjoints, contracted with the tangents (no autograd graph; the
        same value and derivatives as autograd through :meth:`utility`, to float64
        rounding, test/test_perception_footprint_kernels.py). Otherwise (torch backend,
        CUDA) it is :meth:`utility` and autograd."""
        T0 = np.asarray(cam_to_world.detach().cpu().numpy() if isinstance(
            cam_to_world, torch.Tensor) else cam_to_world, dtype=np.float64)
        if T0.shape != (4, 4) or not np.isfinite(T0).all():
            raise ValueError('cam_to_world must be a finite 4x4')
        full = tangents is None
        tg = (np.eye(16)[:12].reshape(12, 4, 4) if full
              else np.asarray(tangents, dtype=np.float64).reshape(-1, 4, 4))
        if self._nb is None:   # torch: autograd through utility()
            T = torch.tensor(T0, dtype=torch.float64, device=self.means.device,
                             requires_grad=True)
            val, diag = self.utility(T, ids, weights, camera, noise, near, far, background)
            G = np.zeros((4, 4))
            if val.requires_grad:
                (g,) = torch.autograd.grad(val, T, allow_unused=True)
                if g is not None:
                    G = g.detach().cpu().numpy()
            return float(val.detach()), G if full else np.einsum('ij,kij->k', G, tg), diag
        p = self.params
        ids = self._checked_ids(ids)
        W, H = camera.width, camera.height
        R0, t0 = T0[:3, :3], T0[:3, 3]
        w = np.asarray(weights.detach().cpu().numpy() if isinstance(weights, torch.Tensor)
                       else weights, dtype=np.float64)
        if w.ndim == 3:
            w = w[:, (0, 0, 0, 1, 1, 2), (0, 1, 2, 1, 2, 2)]
        w = np.ascontiguousarray(w.reshape(len(ids), 6))
        X = self._packed64()                                # (N, 14) float64, read at ids
        rot6 = _rot6_pair(R0, R0)
        dR = np.ascontiguousarray(tg[:, :3, :3])
        dtr = np.ascontiguousarray(tg[:, :3, 3])
        drot6 = _rot6_pair(dR, R0) + _rot6_pair(R0, dR)   # the derivative of _rot6 along dR
        key = _view_key(camera, noise, near, far, background)
        nd = len(tg)

        def zero():
            return 0.0, np.zeros((4, 4)) if full else np.zeros(nd), {'visible': 0, 'rendered': 0}
        if not ids.size:
            return zero()
        if p.reuse_px > 0 and self._reusable(key, ids, T0, camera):
            self.reused += 1
            Kg, Kd = (x.double().cpu().numpy() for x in self._reuse['K'])
            rendered = self._reuse['rendered']
        else:
            front, z, a, det, level, rows, alpha, q, needed, zmin = _run(
                'masked_prep', X, ids, R0, t0, rot6, float(camera.fx), float(camera.fy),
                float(camera.cx), float(camera.cy), W, H, float(near), float(far),
                float(p.blur), float(p.point_sigma), int(p.levels))
            if not front.size or not needed.any():
                return zero()
            tt = torch.from_numpy
            shown = ids[front]                              # the masked rows in front
            buf = self.buffer(tt(R0), tt(t0), camera, near, far, background,
                              depth_range=(float(z.min()), float(z.max())), needed=tt(needed))
            Kf = self._occlusion_factors(buf, tt(z), tt(level),
                                         (tt(rows).T, tt(alpha).T, tt(q).T),
                                         tt(a), tt(det), tt(X[shown, 9]), tt(X[shown, 10:13]),
                                         noise)
            Kg, Kd = np.zeros(len(ids)), np.zeros(len(ids))
            Kg[front] = Kf[0].double().numpy()
            Kd[front] = Kf[1].double().numpy()
            rendered = buf['rendered']
            if p.reuse_px > 0:
                self._reuse = dict(key=key, ids=ids.copy(), T=T0, zmin=float(zmin),
                                   K=(torch.from_numpy(Kg), torch.from_numpy(Kd)),
                                   rendered=rendered)
        lim_x = 1.3 * max(camera.cx + 0.5, W - 0.5 - camera.cx) / camera.fx
        lim_y = 1.3 * max(camera.cy + 0.5, H - 0.5 - camera.cy) / camera.fy
        val, O, G, A, seen = _run(
            'utility_adjoint', X, ids, w, Kg, Kd, R0, t0, rot6, float(camera.fx),
            float(camera.fy), float(camera.cx), float(camera.cy), W, H, float(p.blur),
            float(p.edge_px), float(lim_x), float(lim_y), float(near), float(far), _THREADS,
            nd > 0)
        # along each tangent (dR, dt): sum(O dR) - dt . (R G) + sum(A d rot6)
        d = (np.einsum('ab,kab->k', O, dR) - dtr @ (R0 @ G)
             + np.einsum('jm,kjm->k', A, drot6))
        if full:
            d = np.vstack([d.reshape(3, 4), np.zeros((1, 4))])
        return float(val), d, {'visible': int(seen), 'rendered': rendered}

    def _checked_ids(self, ids) -> np.ndarray:
        """``ids`` as a flat int64 array, every one a Gaussian of this model."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= len(self)):
            raise ValueError(f'footprint information: ids out of range for {len(self)} Gaussians')
        return ids

    def _packed64(self):
        """The packed rows of every Gaussian (mean, covariance (6), opacity (clamped),
        colour, log opacity) as one (N, 14) float64 numpy array, built once (the compiled
        path)."""
        if self._p64 is None:
            with torch.no_grad():
                o = self.opacity.detach().double().cpu()
                self._p64 = np.ascontiguousarray(torch.cat(
                    [self.means.double().cpu(), self.cov6.double().cpu(), o[:, None],
                     self.colors.double().cpu(), torch.log(o.clamp_min(1e-300))[:, None]],
                    1).numpy())
        return self._p64

    def _occlusion_factors(self, buf, zi, level, samples, a, det, o, col, noise):
        """(K_grad, K_dir): the per-pixel factors of the footprint integral, averaged over the
        Gaussian's 3 x 3 sample pixels (spaced by its footprint, weighted by where each
        term lives: alpha^2 q for the alpha gradient, alpha^2 for the direct depth term).

        K_grad = E[T^2 (|c_i - C_behind|^2 / sigma_c^2 + g_D^2 / sigma_z^2)],
        K_dir = E[T^2 / (A^2 sigma_z^2)] on depth pixels. Held fixed under the pose
        derivative: the buffer holds the Gaussian's own scatter, which moves with it, so
        differentiating the lookups would see a spurious slope. Everything here is (9, n):
        samples x Gaussians, per-Gaussian values broadcast as (1, n) (the inner loop runs
        over the Gaussians, contiguous)."""
        n = zi.numel()
        if 'np' in buf:   # a compiled buffer (float64, bins x read pixels by 13)
            if type(noise).depth_sigma is _std_depth_sigma():
                with torch.no_grad():
                    vol, pix, compact = buf['np']

                    def f64(x):
                        return x.detach().double().contiguous().numpy()
                    # the kernel reads (n, 9): the transposes (a view where the samples
                    # came from masked_prep's (n, 9), a copy from the torch (9, n))
                    rows, alpha, d2 = (x.T for x in samples)
                    Kg, Kd = _run(
                        'occlusion_factors', vol, pix, compact, float(buf['lz0']),
                        float(buf['scale']),
                        int(buf['bins']), int(buf['npix']), f64(zi), level.contiguous().numpy(),
                        rows.contiguous().numpy(), f64(alpha), f64(d2), f64(a), f64(det),
                        f64(o), f64(col), bool(noise.use_color), bool(noise.use_depth),
                        float(noise.color_sigma), float(noise.depth_sigma0),
                        float(noise.depth_sigma_quad), float(noise.depth_alpha_min),
                        float(self.params.hidden_tau))
                return (torch.from_numpy(Kg).to(zi.dtype), torch.from_numpy(Kd).to(zi.dtype))
            # a noise model with its own depth_sigma: the torch factors on the same buffer
            buf = dict(buf, vol=buf['vol'].to(zi.dtype).contiguous(), pix=buf['pix'].to(zi.dtype))
            buf.pop('np')
        if n > _CHUNK:   # in chunks whose (9, n) temporaries stay in cache
            parts = [self._occlusion_factors(
                buf, zi[s0:s0 + _CHUNK], level[s0:s0 + _CHUNK],
                tuple(x[:, s0:s0 + _CHUNK] for x in samples), a[s0:s0 + _CHUNK],
                det[s0:s0 + _CHUNK], o[s0:s0 + _CHUNK], col[s0:s0 + _CHUNK], noise)
                for s0 in range(0, n, _CHUNK)]
            return tuple(torch.cat(k) for k in zip(*parts))
        dt = zi.dtype
        with torch.no_grad():
            bins = torch.floor((torch.log(zi) - buf['lz0']) * buf['scale']).long().clamp(
                0, buf['bins'] - 1)
            rows, alpha, d2 = samples                        # (9, n)
            valid = alpha > 0
            # pixel -> the buffer's column
            colx = torch.index_select(buf['compact'], 0, rows.reshape(-1)).clamp_min_(0)
            vr = (colx.view(9, n) + bins * buf['npix']).view(-1)
            V = torch.index_select(buf['vol'], 1, vr).view(-1, 9, n)   # (13, 9, n)
            P = torch.index_select(buf['pix'], 1, colx).view(2, 9, n)
            lam2, tb, tb2, tz, tz2 = V[0], V[1], V[2], V[3], V[4]
            tc = V[5:8]
            A_after, U_after, C_after = V[8], V[9], V[10:13]
            A, U = P[0], P[1]
            # own optical depth at the sample: exact for a point-sampled splat, the bilinear
            # scatter at its level (spread over its 2^L cell) for a large one
            own = -torch.log1p(-alpha.clamp(max=ALPHA_MAX))
            own2 = 2.0 * own
            big = level > 0
            if bool(big.any()):
                sL = torch.pow(2.0, level.to(dt))
                mass = o * (2.0 * math.pi) * det.sqrt()
                m_sq = 2.0 * mass - o * o * math.pi * det.sqrt()
                wc = 0.25 / (sL * sL)   # a quarter of its mass per cell, on average
                bg = big[None, :]
                own = torch.where(bg, -torch.log1p(-(mass * wc).clamp(max=ALPHA_MAX)), own)
                own2 = torch.where(bg, -torch.log1p(-(m_sq * wc).clamp(max=ALPHA_MAX)), own2)
            own = torch.minimum(own, tb)
            own2 = torch.minimum(own2, tb2)
            to = (tb - own).clamp_min(0.0)                  # i's bin without i
            to2 = (tb2 - own2).clamp_min(0.0)
            has = to > 1e-9
            tos = torch.where(has, to, torch.ones_like(to))
            zg, cg = zi[None, :], col.T[:, None, :]          # (1, n), (3, 1, n)
            zm = torch.where(has, (tz - own * zg) / tos, zg)
            zv = torch.where(has, (tz2 - own * zg * zg) / tos - zm * zm, torch.zeros_like(zm))
            cm = torch.where(has, (tc - own * cg) / tos, cg)               # (3, 9, n)
            zstd = torch.maximum(zv.clamp_min(0.0).sqrt(), 1e-3 * zg)
            ext = 2e-3 * zg   # ties (a coplanar surface) composite in any order
            # i's depth order among its bin-mates: the fraction s of their optical depth in
            # front of it, from their depth spread (the renderer sorts by centre depth)
            s_lo = _ndtr((zg - zm - ext) / zstd)
            s_hi = _ndtr((zg - zm + ext) / zstd)
            T2 = torch.exp(-lam2) * _mean_exp(to2, s_lo, s_hi)      # E[T_i^2] at the sample
            front_frac = 0.5 * (s_lo + s_hi)
            # behind i: the rest of its bin, then the bins behind (background included)
            a_in = 1.0 - torch.exp(-(1.0 - front_frac) * to)
            U_b = a_in * zm + (1.0 - a_in) * U_after
            A_b = a_in + (1.0 - a_in) * A_after
            amin = max(noise.depth_alpha_min, 1e-10)
            okd = A >= amin
            Asafe = torch.where(okd, A, torch.ones_like(A))
            ok = okd.to(dt)
            D = U / Asafe
            contrast = torch.zeros_like(zm)
            direct = torch.zeros_like(zm)
            if noise.use_color:
                # c_i - C_behind = a_in (c_i - cm) + (1 - a_in) (c_i - C_after)
                dc = a_in * (cg - cm) + (1.0 - a_in) * (cg - C_after)
                contrast = contrast + (dc * dc).sum(0) / noise.color_sigma ** 2
            if noise.use_depth:
                gD = (zg - U_b - D * (1.0 - A_b)) / Asafe
                sz = noise.depth_sigma(D)
                contrast = contrast + ok * gD * gD / (sz * sz)
                direct = ok / (Asafe * Asafe * sz * sz)
            w_dir = alpha * alpha * valid
            w_grad = w_dir * d2

            def mean(w, x):   # (9, n) -> (n,): weighted mean over each Gaussian's samples
                return (w * x).sum(0) / w.sum(0).clamp_min(1e-30)
            K_grad = mean(w_grad, T2 * contrast)
            K_dir = mean(w_dir, T2 * direct)
        return K_grad, K_dir


def _std_depth_sigma():
    from .information import SensorNoise
    return SensorNoise.depth_sigma


def _up2(x, h, w):
    """Bilinear 2x upsampling of (B, C, h', w') onto the next finer level (h, w) (pixel-centre
    convention, as the scatter's)."""
    return torch.nn.functional.interpolate(x, size=(2 * x.shape[-2], 2 * x.shape[-1]),
                                           mode='bilinear', align_corners=False)[..., :h, :w]


def _up2_at(x, cols, w):
    """:func:`_up2` of (B, C, h', w') evaluated only at the flat pixels ``cols`` of the finer
    level of width ``w``: (B, C, len(cols)) (the same bilinear weights: source coordinate
    (i + 1/2) / 2 - 1/2, clamped at 0 and at the last row/column)."""
    hs, ws = x.shape[-2], x.shape[-1]
    dt = x.dtype
    yy = torch.div(cols, w, rounding_mode='floor')
    xx = cols - yy * w
    sy = ((yy.to(dt) + 0.5) * 0.5 - 0.5).clamp_min(0.0)
    sx = ((xx.to(dt) + 0.5) * 0.5 - 0.5).clamp_min(0.0)
    y0, x0 = sy.floor().long(), sx.floor().long()
    ly, lx = sy - y0.to(dt), sx - x0.to(dt)
    y1, x1 = (y0 + 1).clamp_max(hs - 1), (x0 + 1).clamp_max(ws - 1)
    f = x.reshape(x.shape[0], x.shape[1], hs * ws)

    def at(yi, xi):
        return torch.index_select(f, 2, yi * ws + xi)
    return ((1 - ly) * ((1 - lx) * at(y0, x0) + lx * at(y0, x1))
            + ly * ((1 - lx) * at(y1, x0) + lx * at(y1, x1)))


def _point_scatter(out, u, v, a, b, c, det, o, bins, feat, colpad, npix, W, H):
    """Point samples of small splats into ``out`` (bins x read pixels, C): at the 3 x 3 pixel
    centres around each centre (as :func:`_samples`), row ``bin * npix + read column`` gains
    ``tau feat`` with tau = -log(1 - alpha); samples off the image, on pixels that are not
    read (``colpad``: the read column of each pixel of the image padded by one pixel, -1
    where not read) or below alpha 1/255 are dropped. (9, n) layout, as :func:`_samples`."""
    off = torch.tensor(_OFF, dtype=u.dtype, device=u.device)[:, None]
    ru, rv = torch.round(u), torch.round(v)
    ex = (ru - u)[None, :] + off                             # (3, n)
    ey = (rv - v)[None, :] + off
    k = -0.5 / det
    ka, kb, kc = c * k, -2.0 * b * k, a * k                  # alpha = o exp(ka ex^2 + ...)
    e = ((kc * ey * ey)[:, None, :] + (ka * ex * ex)[None, :, :]
         + (kb * ey)[:, None, :] * ex[None, :, :]).view(9, -1)
    al = torch.exp(e).mul_(o)
    cx = ((ru[None, :] + off).clamp_(-1, W) + 1).long()
    cy = ((rv[None, :] + off).clamp_(-1, H) + 1).mul_(W + 2).long()
    col = torch.index_select(colpad, 0, (cy[:, None, :] + cx[None, :, :]).view(-1)).view(9, -1)
    flat = col + bins * npix
    hit = torch.nonzero((col >= 0) & (al >= ALPHA_MIN))     # (m, 2): sample, splat
    g = hit[:, 1].contiguous()
    hit = torch.take(torch.arange(0, 9 * u.numel(), u.numel(), device=u.device), hit[:, 0]) + g
    tau = -torch.log1p(-torch.take(al, hit).clamp_(max=ALPHA_MAX))
    out.index_add_(0, torch.take(flat, hit), torch.index_select(feat, 0, g).mul_(tau[:, None]))


def _sample_step(a, c, params, level=None):
    """Spacing [px] of a masked Gaussian's 3 x 3 samples: 1 for a small splat (the buffer's
    own samples), about sigma for a larger one (its flank)."""
    sig = (0.5 * (a + c)).sqrt()
    level = _level(a, c, params) if level is None else level
    return torch.where(level == 0, torch.ones_like(sig), torch.round(sig).clamp_min(1.0))


def _level(a, c, params):
    """Pyramid level of each splat: 0 (point samples) for a footprint of about a pixel,
    else the level whose 2^L cell matches sigma."""
    sig = (0.5 * (a + c)).sqrt()
    L = torch.floor(torch.log2((sig / 0.8).clamp_min(1.0))).long().clamp(1, params.levels - 1)
    return torch.where(sig <= params.point_sigma, torch.zeros_like(L), L) if params.levels > 1 \
        else torch.zeros_like(L)


_OFF = (-1.0, 0.0, 1.0)


def _samples(u, v, a, b, c, det, o, step, W, H, with_q=False):
    """The 3 x 3 pixel centres around each projected centre (spaced by ``step`` px, None: 1):
    flat pixel index (9, n) (sample k = 3 dy + dx), the splat's alpha there (0 off the image
    or below 1/255) and, with ``with_q``, the Mahalanobis q there. Samples first: the
    per-Gaussian values broadcast along the contiguous inner dimension."""
    off = torch.tensor(_OFF, dtype=u.dtype, device=u.device)[:, None]
    d = off if step is None else off * step[None, :]         # (3, n) or (3, 1)
    px = torch.round(u)[None, :] + d                         # (3, n)
    py = torch.round(v)[None, :] + d
    ex, ey = px - u, py - v
    qa, qb, qc = c / det, b / det, a / det
    # q = qa ex^2 - 2 qb ex ey + qc ey^2 on the (dy, dx) grid
    q = ((qc * ey * ey)[:, None, :] + (qa * ex * ex)[None, :, :]
         - (2.0 * qb * ey)[:, None, :] * ex[None, :, :]).view(9, -1)
    al = torch.exp(-0.5 * q).mul_(o)
    inx = (px >= 0) & (px <= W - 1)
    iny = (py >= 0) & (py <= H - 1)
    inside = (iny[:, None, :] & inx[None, :, :]).view(9, -1) & (al >= ALPHA_MIN)
    rows = ((py.clamp(0, H - 1) * W).long()[:, None, :]
            + px.clamp(0, W - 1).long()[None, :, :]).view(9, -1)
    alpha = torch.where(inside, al, torch.zeros_like(al))
    if with_q:
        return rows, alpha, q
    return rows, alpha


def footprint_information(gmap_or_tensors, camera: PinholeCamera, cam_to_world, noise=None,
                          ids=None, device=None, dtype=None, near=0.05, far=50.0,
                          background=None, params: Optional[FootprintParams] = None):
    """Drop-in for :func:`position_information` (numpy (N or M, 3, 3) float64, world frame)
    with the closed-form model; for repeated views build one :class:`FootprintModel`."""
    from .information import SensorNoise
    dtype = torch.float32 if dtype is None else dtype
    ts = gmap_or_tensors if isinstance(gmap_or_tensors, dict) else map_tensors(
        gmap_or_tensors, device, dtype)
    model = FootprintModel(ts, params)
    ids = np.arange(len(model)) if ids is None else np.asarray(ids, dtype=np.int64)
    with torch.no_grad():
        H, _ = model.information(cam_to_world, ids, camera, SensorNoise() if noise is None else noise,
                                 near, far, background)
    return H.double().cpu().numpy()
