"""Closed-form per-Gaussian Fisher blocks of the means: the fast approximation of
:func:`semsafe_ros.render.information.position_information` (the exact reference).

The exact blocks are sums over the (pixel, Gaussian) pairs of the renderer. For a
Gaussian i with 2D footprint ``alpha(p) = o exp(-d^T Q d / 2)`` (``d`` = pixel minus
projected centre, ``Q = Sigma_2d^-1``) every per-pixel term is the footprint times
factors that vary slowly across it (transmittance in front, what lies behind, the
pixel's depth). Holding those at their value at the centre and replacing the pixel
sum by the integral over the image plane gives, in the camera frame,

    sum_p alpha^2                      = o^2 pi sqrt(det Sigma_2d)            =: m_i
    sum_p (d alpha/dp)(d alpha/dp)^T   = m_i / 2  J^T Q J      (J: pinhole Jacobian)
    sum_p alpha (d alpha/dp)           = 0                      (odd in d)

so that, with T_i the transmittance in front of i,

    H_i = m_i T_i^2 [ 1/2 J^T Q J (|c_i - C_behind|^2 / sigma_c^2 + g_D^2 / sigma_z^2)
                      + e_z e_z^T / (A^2 sigma_z^2) ]

``C_behind`` is the colour composited behind i (background included), ``g_D =
(z_i - U_behind - D (1 - A_behind)) / A`` the depth derivative through alpha_i
divided by T_i (A, D the pixel's silhouette and depth, A_behind, U_behind the
silhouette and weighted depth behind i), and the depth terms count only where
``A >= depth_alpha_min`` (as in the exact model). The last term is the direct
dependence of the expected depth on z_i. Dropped: the change of Q with the mean
(second order for small footprints), the alpha clamp and the 1/255 cut.

T_i, A, D and the behind-terms come from a **footprint buffer**, a low-resolution
volume (render pixels x log-spaced depth bins) into which every Gaussian in the
frustum scatters its footprint-integrated optical depth ``-log(1 - alpha)``
(bilinear in the image), with the optical-depth-weighted first and second depth
moments and colour. Compositing the bins front to back gives per pixel the
transmittance in front of each bin and the silhouette, depth and colour behind
it; inside its own bin a Gaussian sees the fraction ``Phi((z_i - mean) / std)`` of
the bin's optical depth (its depth order among the bin's Gaussians, smooth). The
buffer is built without a gradient (a few scatter ops over all Gaussians in view);
the masked Gaussians' own terms, their lookups in the buffer and the soft image
border are differentiable w.r.t. the camera pose, so autograd gives a smooth
pointwise pose gradient (no pixel-sampling ripple: the integral has none). What
the gradient does not see is occluders moving in the image (the buffer is held
fixed under the derivative).

docs/perception.md measures the approximation against the exact blocks.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .camera import PinholeCamera
from .splat import ALPHA_MAX, ALPHA_MIN, DEFAULT_BLUR, pose_tensor, quat_to_rotmat


@dataclass
class FootprintParams:
    depth_bin: float = 0.05       # width of the buffer's depth bins in log depth (5 %)
    max_bins: int = 64            # at most this many bins (the width doubles until they fit)
    levels: int = 4               # pyramid levels of the buffer (cells of 1, 2, 4, 8 px)
    edge_px: float = 0.5          # extra softening [px] of the image border (visible fraction)
    blur: float = DEFAULT_BLUR    # the renderer's 2D low-pass dilation [px^2]

    def __post_init__(self):
        if not (self.depth_bin > 0 and int(self.max_bins) == self.max_bins and self.max_bins >= 1
                and int(self.levels) == self.levels and self.levels >= 1
                and self.edge_px >= 0 and self.blur >= 0):
            raise ValueError(f'invalid FootprintParams {self}')


def _ndtr(x):
    return 0.5 * (1.0 + torch.erf(x * (1.0 / math.sqrt(2.0))))


def _binomial_blur(x):
    """[1, 2, 1] / 4 in both image axes of (C..., H, W), zero outside: averages the buffer
    over about a pixel, so that a lookup does not depend on the sub-pixel phase of its
    neighbours' scatter."""
    p = torch.nn.functional.pad(x, (1, 1, 1, 1))
    y = 0.25 * (p[..., :-2, :] + 2.0 * p[..., 1:-1, :] + p[..., 2:, :])
    return 0.25 * (y[..., :-2] + 2.0 * y[..., 1:-1] + y[..., 2:])


def _mean_exp(t, lo, hi):
    """E[exp(-t s)] for s uniform on [lo, hi] (smooth through hi = lo)."""
    w = (hi - lo).clamp_min(1e-6)
    x = t * w
    small = x < 1e-4
    xs = torch.where(small, torch.ones_like(x), x)
    ratio = torch.where(small, 1.0 - 0.5 * x, -torch.expm1(-xs) / xs)
    return torch.exp(-t * lo) * ratio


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
            self.cov = (Rg * S2[:, None, :]) @ Rg.transpose(1, 2)    # (N, 3, 3) world
        self.renderable = torch.nonzero(ts['opacity'] >= ALPHA_MIN).squeeze(1)

    def __len__(self):
        return self.means.shape[0]

    # ---- projection shared by the buffer and the target terms ------------------
    @staticmethod
    def _project(mu, cov, R, t, cam: PinholeCamera, blur):
        """Camera-frame mean, projected centre, 2D covariance (a, b, c) and the Jacobian
        pieces (1/z, x/z, y/z)."""
        pc = (mu - t) @ R
        n = cov.shape[0]
        cc = (R.T @ (cov @ R).reshape(n, 3, 3)) if n else cov   # R^T Sigma R
        x, y, z = pc.unbind(1)
        iz = 1.0 / z
        tx, ty = x * iz, y * iz
        fx, fy = cam.fx, cam.fy
        # J = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]: rows jx = fx/z (1, 0, -tx), jy
        s00, s01, s02 = cc[:, 0, 0], cc[:, 0, 1], cc[:, 0, 2]
        s11, s12, s22 = cc[:, 1, 1], cc[:, 1, 2], cc[:, 2, 2]
        kx, ky = fx * iz, fy * iz
        a = kx * kx * (s00 - 2 * tx * s02 + tx * tx * s22) + blur
        b = kx * ky * (s01 - tx * s12 - ty * s02 + tx * ty * s22)
        c = ky * ky * (s11 - 2 * ty * s12 + ty * ty * s22) + blur
        u = fx * tx + cam.cx
        v = fy * ty + cam.cy
        return pc, u, v, a, b, c, iz, tx, ty

    # ---- the footprint buffer -----------------------------------------------------
    def buffer(self, R, t, cam: PinholeCamera, near, far, background=None):
        """Composited footprint volume for one view (no gradient).

        Each Gaussian scatters at the pyramid level whose cell matches its footprint (level
        L: cells of 2^L pixels; bilinear there), so a large splat covers its area instead of
        saturating four pixels; the levels are upsampled to pixels and summed (optical
        depth and its moments add)."""
        import torch.nn.functional as F
        p = self.params
        W, H = cam.width, cam.height
        dev = self.means.device
        acc = torch.float64   # the volume is small; float64 keeps exp(-lambda) ratios finite
        with torch.no_grad():
            R, t = R.detach(), t.detach()
            ids = self.renderable
            pc = (self.means[ids] - t) @ R
            z = pc[:, 2]
            zc = z.clamp_min(near)
            u = cam.fx * pc[:, 0] / zc + cam.cx
            v = cam.fy * pc[:, 1] / zc + cam.cy
            # generous in-image test on the centre; the 3-sigma footprint test follows
            keep = (z > near) & (z < far)
            ids, u, v = ids[keep], u[keep], v[keep]
            _, u, v, a, b, c, iz, _, _ = self._project(self.means[ids], self.cov[ids], R, t, cam,
                                                       p.blur)
            ra, rc = 3.0 * a.sqrt(), 3.0 * c.sqrt()
            keep = (u + ra > -0.5) & (u - ra < W - 0.5) & (v + rc > -0.5) & (v - rc < H - 0.5)
            ids, u, v, a, b, c, iz = (x[keep] for x in (ids, u, v, a, b, c, iz))
            z = (1.0 / iz).to(acc)
            det = (a * c - b * b).clamp_min(1e-12)
            mass = (self.opacity[ids] * (2.0 * math.pi) * det.sqrt()).to(acc)   # sum_p alpha
            # bins of a fixed log-depth width on a fixed grid (so that a bin boundary does not
            # move with the pose), doubled until the depth range fits max_bins
            width = p.depth_bin
            lz = torch.log(z)
            lo = float(lz.min()) if z.numel() else math.log(near)
            hi = float(lz.max()) if z.numel() else math.log(far)
            while (math.floor(hi / width) - math.floor(lo / width) + 1) > p.max_bins:
                width *= 2.0
            lz0 = math.floor(lo / width) * width
            B = int(math.floor(hi / width) - math.floor(lo / width) + 1)
            scale = 1.0 / width
            bins = ((lz - lz0) * scale).long().clamp(0, B - 1)
            sig = (0.5 * (a + c)).sqrt()
            level = torch.floor(torch.log2((sig / 0.8).clamp_min(1.0))).long().clamp(
                max=p.levels - 1)
            col = self.colors[ids].to(acc)
            per_g = torch.cat([z[:, None], (z * z)[:, None], col], dim=1)   # moments per tau
            total = torch.zeros(B, 6, H, W, dtype=acc, device=dev)
            for L in range(p.levels):
                sel = torch.nonzero(level == L).squeeze(1)
                if sel.numel() == 0:
                    continue
                s = float(2 ** L)
                WL, HL = -(-W // 2 ** L), -(-H // 2 ** L)
                uL = (u[sel].to(acc) + 0.5) / s - 0.5
                vL = (v[sel].to(acc) + 0.5) / s - 0.5
                x0, y0 = torch.floor(uL), torch.floor(vL)
                fu, fv = uL - x0, vL - y0
                x0, y0 = x0.long(), y0.long()
                mL = mass[sel] / (s * s)
                base = bins[sel] * (HL * WL)
                rows, taus = [], []
                for dx, dy, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                                  (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
                    xx, yy = x0 + dx, y0 + dy
                    ok = (xx >= 0) & (xx < WL) & (yy >= 0) & (yy < HL)
                    rows.append(base + yy.clamp(0, HL - 1) * WL + xx.clamp(0, WL - 1))
                    taus.append(-torch.log1p(-(mL * w).clamp(max=ALPHA_MAX)) * ok.to(acc))
                rows, tau = torch.cat(rows), torch.cat(taus)
                feat = torch.cat([tau[:, None], tau[:, None] * per_g[sel].repeat(4, 1)], dim=1)
                volL = torch.zeros(B * HL * WL, 6, dtype=acc, device=dev).index_add_(0, rows, feat)
                volL = volL.view(B, HL, WL, 6).permute(0, 3, 1, 2)        # (B, 6, HL, WL)
                volL = _binomial_blur(volL)
                if L:
                    volL = F.interpolate(volL, size=(HL * 2 ** L, WL * 2 ** L), mode='bilinear',
                                         align_corners=False)[:, :, :H, :W]
                total += volL
            vol = total.reshape(B, 6, H * W).permute(0, 2, 1)   # (B, HW, 6): tau, tau z, tau z^2, tau c
            tb = vol[..., 0]
            has = tb > 1e-12
            tsafe = torch.where(has, tb, torch.ones_like(tb))
            zm = vol[..., 1] / tsafe
            cm = vol[..., 3:] / tsafe[..., None]
            ab = 1.0 - torch.exp(-tb)                        # bin alpha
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
            bg = (torch.zeros(3, dtype=acc, device=dev) if background is None
                  else torch.as_tensor(background, dtype=acc, device=dev).reshape(3))
            C_b = C_b + (1.0 - A_b)[..., None] * bg
            A = wb.sum(0)
            U = (wb * zm).sum(0)
            dt = self.means.dtype
            vol = torch.cat([lam[..., None], vol, A_b[..., None], U_b[..., None], C_b],
                            dim=-1).reshape(B * H * W, -1).to(dt)
            pix = torch.stack([A, U], dim=1).to(dt)          # (H W, 2)
        return {'vol': vol, 'pix': pix, 'lz0': lz0, 'scale': scale, 'bins': B,
                'rendered': int(ids.numel())}

    # ---- the closed-form blocks -----------------------------------------------------
    def information(self, cam_to_world, ids, camera: PinholeCamera, noise, near=0.05, far=50.0,
                    background=None, frame='world'):
        """(M, 3, 3) Fisher blocks of the means ``ids`` for the view ``cam_to_world``
        (a torch 4x4 with requires_grad gives a differentiable result), plus a dict of
        diagnostics (``visible``: masked Gaussians whose footprint meets the image,
        ``rendered``: Gaussians scattered into the buffer)."""
        p = self.params
        dev, dt = self.means.device, self.means.dtype
        T = pose_tensor(cam_to_world, dt, dev)
        R, t = T[:3, :3], T[:3, 3]
        idx = torch.as_tensor(np.asarray(ids, dtype=np.int64), device=dev)
        M = idx.numel()
        buf = self.buffer(R, t, camera, near, far, background)
        W, H = camera.width, camera.height
        Hout = torch.zeros(M, 3, 3, dtype=dt, device=dev)
        with torch.no_grad():
            z_all = (self.means[idx] - t.detach()) @ R.detach()[:, 2]
            front = torch.nonzero((z_all > near) & (z_all < far)
                                  & (self.opacity[idx] >= ALPHA_MIN)).squeeze(1)
        if front.numel() == 0:
            return Hout + 0.0 * T.sum(), {'visible': 0, 'rendered': buf['rendered']}
        k = idx[front]
        pc, u, v, a, b, c, iz, tx, ty = self._project(self.means[k], self.cov[k], R, t, camera,
                                                      p.blur)
        z = pc[:, 2]
        det = (a * c - b * b).clamp_min(1e-12)
        o = self.opacity[k]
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
        # buffer lookup: bilinear in the image at the (clamped) centre, the Gaussian's own bin
        uc = u.clamp(0.0, W - 1.0)
        vc = v.clamp(0.0, H - 1.0)
        x0 = torch.floor(uc.detach()).clamp(max=max(W - 2, 0))
        y0 = torch.floor(vc.detach()).clamp(max=max(H - 2, 0))
        # held fixed under the derivative: the buffer holds the Gaussian's own scatter, which
        # moves with it, so differentiating the lookup position would see a spurious slope
        fu, fv = (uc - x0).detach(), (vc - y0).detach()
        x0, y0 = x0.long(), y0.long()
        with torch.no_grad():
            bins = ((torch.log(z.detach()) - buf['lz0']) * buf['scale']).long().clamp(
                0, buf['bins'] - 1)
        x1 = (x0 + 1).clamp(max=W - 1)
        y1 = (y0 + 1).clamp(max=H - 1)
        vol, pix = buf['vol'], buf['pix']
        base = bins * (H * W)
        look, lookp = 0.0, 0.0
        for xx, yy, w in ((x0, y0, (1 - fu) * (1 - fv)), (x1, y0, fu * (1 - fv)),
                          (x0, y1, (1 - fu) * fv), (x1, y1, fu * fv)):
            cell = yy * W + xx
            look = look + w[:, None] * vol[base + cell]
            lookp = lookp + w[:, None] * pix[cell]
        lam, tb, tz, tz2 = look[:, :4].unbind(1)
        tc = look[:, 4:7]
        A_b, U_b = look[:, 7], look[:, 8]
        C_b = look[:, 9:12]
        A, U = lookp.unbind(1)
        # the Gaussian's own optical depth at its centre (its scatter at its pyramid level),
        # taken out of its bin: the rest of the bin are its neighbours at about its depth
        with torch.no_grad():   # a small correction of buffer values: held fixed
            mass = o * (2.0 * math.pi) * det.sqrt()
            sig = (0.5 * (a + c)).sqrt()
            lev = torch.floor(torch.log2((sig / 0.8).clamp_min(1.0))).clamp(max=p.levels - 1)
            s = torch.pow(2.0, lev)
            uL, vL = (uc + 0.5) / s - 0.5, (vc + 0.5) / s - 0.5
            gu, gv = uL - torch.floor(uL), vL - torch.floor(vL)
            # own scatter (bilinear) -> binomial blur -> bilinear lookup at the centre: the
            # weight of own cell (0 or 1) per axis is (2 - f)/4, (1 + f)/4
            own = 0.0
            for (wu, ku), (wv, kv) in itertools.product(
                    ((1 - gu, (2 - gu) / 4), (gu, (1 + gu) / 4)),
                    ((1 - gv, (2 - gv) / 4), (gv, (1 + gv) / 4))):
                own = own + ku * kv * -torch.log1p(-(mass * wu * wv / (s * s)).clamp(max=ALPHA_MAX))
            own = torch.minimum(own, tb)
        to = (tb - own).clamp_min(0.0)                      # the bin without i
        with torch.no_grad():   # the neighbours' depth and colour statistics
            tod = to.detach()
            has = tod > 1e-9
            tos = torch.where(has, tod, torch.ones_like(tod))
            zi, ci = z.detach(), self.colors[k]
            tz, tz2, tc = tz.detach(), tz2.detach(), tc.detach()
            zm = torch.where(has, (tz - own * zi) / tos, zi)
            zv = torch.where(has, (tz2 - own * zi * zi) / tos - zm * zm, torch.zeros_like(zi))
            cm = torch.where(has[:, None], (tc - own[:, None] * ci) / tos[:, None], ci)
            zstd = torch.maximum(zv.clamp_min(0.0).sqrt(), 1e-3 * zi)
            rz = R.detach()[:, 2]
            ext = 2.0 * ((self.cov[k] @ rz) @ rz).clamp_min(0.0).sqrt()   # 2 std along the ray
            sd = (zstd * zstd + 0.25 * ext * ext).sqrt()
        # i's depth order among them: the fraction s of their optical depth in front of it is
        # uncertain by i's own depth extent (a coplanar surface: any order, s uniform in
        # [0, 1]; a deep volume of small splats: s = Phi), and what enters H is E[T_i^2]
        s_lo = _ndtr((z - zm - ext) / sd)
        s_hi = _ndtr((z - zm + ext) / sd)
        Ti2 = torch.exp(-2.0 * lam) * _mean_exp(2.0 * to, s_lo, s_hi)
        front_frac = 0.5 * (s_lo + s_hi)
        # behind i: the rest of its bin, then the bins behind (background included)
        a_in = 1.0 - torch.exp(-(1.0 - front_frac) * to)
        C_b = a_in[:, None] * cm + (1.0 - a_in)[:, None] * C_b
        U_b = a_in * zm + (1.0 - a_in) * U_b
        A_b = a_in + (1.0 - a_in) * A_b
        # noise weights
        # depth pixels (A >= depth_alpha_min): a ramp, since A is a mean over the footprint
        amin = max(noise.depth_alpha_min, 1e-10)
        ok = ((A - 0.75 * amin) / (0.5 * amin)).clamp(0.0, 1.0) if amin < 1.0 else (A >= 1.0).to(dt)
        Asafe = torch.where(ok > 0, A, torch.ones_like(A))
        D = U / Asafe
        sz = noise.depth_sigma(D)
        bg = (torch.zeros(3, dtype=dt, device=dev) if background is None
              else torch.as_tensor(background, dtype=dt, device=dev).reshape(3))
        contrast = torch.zeros_like(z)
        if noise.use_color:
            contrast = contrast + ((self.colors[k] - C_b) ** 2).sum(1) / noise.color_sigma ** 2
        direct = torch.zeros_like(z)
        if noise.use_depth:
            gD = (z - U_b - D * (1.0 - A_b)) / Asafe
            contrast = contrast + ok * gD * gD / (sz * sz)
            direct = ok / (Asafe * Asafe * sz * sz)
        scale = mass2 * Ti2 * vis * seen.to(dt)

        # J^T Q J, Q = Sigma_2d^-1 = [[c, -b], [-b, a]] / det; J rows fx/z (1, 0, -tx), fy/z (0, 1, -ty)
        kx, ky = camera.fx * iz, camera.fy * iz
        qa, qb, qc = c / det * kx * kx, -b / det * kx * ky, a / det * ky * ky
        h00 = qa
        h01 = qb
        h02 = -(qa * tx + qb * ty)
        h11 = qc
        h12 = -(qb * tx + qc * ty)
        h22 = qa * tx * tx + 2 * qb * tx * ty + qc * ty * ty
        f = 0.5 * contrast * scale
        zero = torch.zeros_like(z)
        Hc = torch.stack([h00, h01, h02, h01, h11, h12, h02, h12, h22], dim=1).view(-1, 3, 3) \
            * f[:, None, None]
        Hc = Hc + torch.stack([zero] * 8 + [direct * scale], dim=1).view(-1, 3, 3)
        if frame == 'world':
            Hc = R @ Hc @ R.T
        Hout = Hout.index_put((front,), Hc)
        return Hout, {'visible': int(seen.sum()), 'rendered': buf['rendered']}


def footprint_information(gmap_or_tensors, camera: PinholeCamera, cam_to_world, noise=None,
                          ids=None, device=None, dtype=None, near=0.05, far=50.0,
                          background=None, params: Optional[FootprintParams] = None):
    """Drop-in for :func:`position_information` (numpy (N or M, 3, 3) float64, world frame)
    with the closed-form model; for repeated views build one :class:`FootprintModel`."""
    from .information import SensorNoise
    from .splat import map_tensors
    dtype = torch.float32 if dtype is None else dtype
    ts = gmap_or_tensors if isinstance(gmap_or_tensors, dict) else map_tensors(
        gmap_or_tensors, device, dtype)
    model = FootprintModel(ts, params)
    ids = np.arange(len(model)) if ids is None else np.asarray(ids, dtype=np.int64)
    with torch.no_grad():
        H, _ = model.information(cam_to_world, ids, camera, SensorNoise() if noise is None else noise,
                                 near, far, background)
    return H.double().cpu().numpy()
