"""Differentiable RGB-D Gaussian splatting in pure torch (CPU; CUDA when present).

The model is the 3DGS rasteriser (Kerbl et al. 2023), written as batched tensor
ops so that autograd differentiates it w.r.t. every Gaussian parameter and the
camera pose:

1. cull: Gaussians in front of the camera (near < z < far), opacity >= 1/255,
   whose 3D bound can reach the image;
2. EWA projection: ``Sigma_2d = J W Sigma W^T J^T + blur I`` with J the pinhole
   Jacobian at the camera-frame mean and W the world-to-camera rotation;
3. depth sort (by camera z), and a per-Gaussian pixel box that provably holds
   every pixel where ``alpha >= 1/255`` (opacity-aware radius);
4. (pixel, Gaussian) pairs inside those boxes, generated in bands of image rows
   so that memory stays bounded; pairs with alpha < 1/255 are dropped;
5. front-to-back compositing per pixel: ``alpha = min(0.99, o exp(-q/2))``,
   ``T_k = prod_{j<k} (1 - alpha_j)`` as a segmented cumulative sum of
   ``log(1 - alpha)`` (float64 accumulation), weights ``w_k = T_k alpha_k``;
   early ray termination as in 3DGS: pairs behind a transmittance ``T < t_min``
   (default ``T_MIN = 1e-4``) are marked (``BandPairs.live``) and not composited,
   so each pixel's weights lose at most ``t_min`` in total (``t_min=0`` keeps all).

Outputs: colour ``sum w c + (1 - A) bg``, silhouette ``A = sum w`` and the
expected depth ``sum w z / A`` (0 where A = 0), plus per-Gaussian visibility
``sum_pixels w`` (the depth-tested weight used by the labeller and mapper).
The pair lists of step 4-5 are reused by :mod:`semsafe_ros.render.information`
for the analytic Fisher blocks, so there is a single compositing model.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import torch

from .camera import PinholeCamera

ALPHA_MIN = 1.0 / 255.0   # contributions below this are skipped (as in 3DGS)
ALPHA_MAX = 0.99          # per-Gaussian alpha clamp (keeps log(1 - alpha) finite)
DEFAULT_BLUR = 0.3        # low-pass dilation of the 2D covariance [px^2] (3DGS)
DEFAULT_MAX_PAIRS = 3_000_000  # pairs composited per band (bounds memory)
# Early ray termination (3DGS stops at 1e-4): the pairs of a pixel behind this transmittance
# together weigh at most T_MIN, but behind opaque surfaces they are most of the pairs.
T_MIN = 1e-4


def default_device() -> torch.device:
    from semsafe_ros.mapping.refine import cuda_available  # at call time: no import cycle
    return torch.device('cuda' if cuda_available() else 'cpu')


@dataclass
class RenderResult:
    color: torch.Tensor      # (H, W, 3)
    depth: torch.Tensor      # (H, W) expected depth [m], 0 where nothing was rendered
    alpha: torch.Tensor      # (H, W) accumulated opacity (silhouette)
    ids: torch.Tensor        # (K,) long: input indices of Gaussians that touch >= 1 pixel
    weights: torch.Tensor    # (K,) sum over pixels of T*alpha for those Gaussians
    num_pairs: int = 0       # composited (pixel, Gaussian) pairs
    pairs: Optional['PixelContributions'] = None  # with return_pairs=True

    def visibility(self, n: int) -> torch.Tensor:
        """Per-Gaussian visibility weight for all ``n`` input Gaussians (0 where unseen)."""
        out = torch.zeros(n, dtype=self.weights.dtype, device=self.weights.device)
        return out.index_put((self.ids,), self.weights.detach())


@dataclass
class PixelContributions:
    """Every composited (pixel, Gaussian) pair: which Gaussian a pixel's value came from."""
    gaussian: torch.Tensor   # (P,) long input index of the Gaussian
    pixel: torch.Tensor      # (P,) long flat pixel index v * width + u
    weight: torch.Tensor     # (P,) T*alpha (sums to the pixel's alpha)


# ---------------------------------------------------------------------------
# projection
# ---------------------------------------------------------------------------
@dataclass
class Projected:
    """Culled, projected, depth-sorted Gaussians (index k = depth rank)."""
    ids: torch.Tensor        # (K,) input index
    pc: torch.Tensor         # (K, 3) camera-frame mean
    mean2d: torch.Tensor     # (K, 2) pixel coordinates
    conic: torch.Tensor      # (K, 3) inverse 2D covariance (a, b, c): q = a dx^2 + 2 b dx dy + c dy^2
    cov_cam: torch.Tensor    # (K, 3, 3) camera-frame 3D covariance
    opacity: torch.Tensor    # (K,)
    colors: torch.Tensor     # (K, 3)
    box: torch.Tensor        # (K, 4) long x0, x1, y0, y1 (inclusive, clipped to the image)
    R: torch.Tensor          # (3, 3) camera-to-world rotation
    camera: PinholeCamera


def pose_tensor(cam_to_world, dtype, device) -> torch.Tensor:
    if isinstance(cam_to_world, torch.Tensor):
        T = cam_to_world.to(dtype=dtype, device=device)
    else:
        T = torch.as_tensor(np.asarray(cam_to_world, dtype=np.float64), dtype=dtype, device=device)
    if T.shape != (4, 4):
        raise ValueError(f'cam_to_world must be 4x4, got shape {tuple(T.shape)}')
    if not torch.isfinite(T.detach()).all():
        raise ValueError('cam_to_world has non-finite entries')
    return T


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions wxyz (normalised here) -> (N, 3, 3)."""
    return _rotmat_rows(q.T.contiguous()).permute(2, 0, 1)


def _rotmat_rows(q: torch.Tensor) -> torch.Tensor:
    """(4, N) quaternion rows wxyz (normalised here) -> (3, 3, N). Per-Gaussian algebra runs
    on N-last rows: batches of tiny 3x3 matrix products are slow on CPU."""
    w, x, y, z = q.unbind(0)
    n = (w * w + x * x + y * y + z * z).sqrt().clamp_min(1e-12)  # (norm over dim 0 is slow)
    w, x, y, z = w / n, x / n, y / n, z / n
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=0).view(3, 3, -1)


def check_render_inputs(means, quats, log_scales, opacity, colors):
    n = means.shape[0]
    shapes = {'means': (means, (n, 3)), 'quats': (quats, (n, 4)), 'log_scales': (log_scales, (n, 3)),
              'opacity': (opacity, (n,)), 'colors': (colors, (n, 3))}
    for name, (t, want) in shapes.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f'render: {name} must be a torch tensor')
        if tuple(t.shape) != want:
            raise ValueError(f'render: {name} has shape {tuple(t.shape)}, expected {want}')
        if not torch.isfinite(t.detach()).all():
            raise ValueError(f'render: {name} has non-finite values')


def project(means, quats, log_scales, opacity, colors, camera: PinholeCamera, cam_to_world,
            near=0.05, far=50.0, blur=DEFAULT_BLUR) -> Projected:
    """Cull, EWA-project and depth-sort; differentiable w.r.t. all inputs and the pose."""
    check_render_inputs(means, quats, log_scales, opacity, colors)
    if not (0 < near < far):
        raise ValueError(f'need 0 < near < far, got near={near}, far={far}')
    dtype, device = means.dtype, means.device
    T = pose_tensor(cam_to_world, dtype, device)
    R, t = T[:3, :3], T[:3, 3]
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    W_, H_ = camera.width, camera.height

    with torch.no_grad():  # cheap conservative cull on all Gaussians
        pc = (means - t) @ R
        z = pc[:, 2]
        r3 = 3.5 * torch.exp(log_scales.max(dim=1).values)  # 3D radius covering alpha >= 1/255
        zc = z.clamp_min(near)
        u = fx * pc[:, 0] / zc + cx
        v = fy * pc[:, 1] / zc + cy
        ru = fx * r3 / zc + 1.0
        rv = fy * r3 / zc + 1.0
        # 3DGS keeps the EWA Jacobian well-conditioned with a guard band of 1.3x the FOV
        lim_x = 1.3 * max(cx + 0.5, W_ - 0.5 - cx) / fx
        lim_y = 1.3 * max(cy + 0.5, H_ - 0.5 - cy) / fy
        keep = ((z > near) & (z < far) & (opacity >= ALPHA_MIN)
                & (u + ru >= -0.5) & (u - ru <= W_ - 0.5) & (v + rv >= -0.5) & (v - rv <= H_ - 0.5)
                & ((pc[:, 0] / zc).abs() <= lim_x) & ((pc[:, 1] / zc).abs() <= lim_y))
        ids = torch.nonzero(keep).squeeze(1)
        ids = ids[torch.argsort(z[ids], stable=True)]  # front to back

    mu, o, col = gather(means, ids), gather(opacity, ids), gather(colors, ids)
    pc = (mu - t) @ R                                   # (K, 3) camera frame
    # camera-frame covariance W Rg diag(s^2) Rg^T W^T, W = R^T, on K-last rows
    Wg = (R[:, :, None, None] * _rotmat_rows(gather(quats, ids).T.contiguous())[:, None]).sum(0)
    Ws = Wg * torch.exp(2.0 * gather(log_scales, ids)).T[None]
    cov_c = (Ws[:, None] * Wg[None]).sum(2)             # (3, 3, K)
    x, y, z = pc.T.contiguous().unbind(0)
    iz = 1.0 / z
    # Sigma_2d = J cov_c J^T, J = [[ja, 0, jb], [0, jc, jd]] the pinhole Jacobian
    ja, jb, jc, jd = fx * iz, -fx * x * iz * iz, fy * iz, -fy * y * iz * iz
    (s00, s01, s02), (_, s11, s12), (_, _, s22) = (r.unbind(0) for r in cov_c.unbind(0))
    a = ja * (ja * s00 + 2.0 * jb * s02) + jb * jb * s22 + blur
    b = ja * (jc * s01 + jd * s02) + jb * (jc * s12 + jd * s22)
    c = jc * (jc * s11 + 2.0 * jd * s12) + jd * jd * s22 + blur
    cov_c = cov_c.permute(2, 0, 1)                      # (K, 3, 3) view
    det = (a * c - b * b).clamp_min(1e-12)
    conic = torch.stack([c / det, -b / det, a / det], dim=1)
    mean2d = torch.stack([fx * x * iz + cx, fy * y * iz + cy], dim=1)

    with torch.no_grad():  # pixel box holding every pixel with alpha >= ALPHA_MIN
        # alpha >= 1/255 inside the ellipse d^T Sigma^-1 d <= k^2, k^2 = 2 ln(255 o), whose
        # bounding box has half-widths k sqrt(Sigma_xx), k sqrt(Sigma_yy)
        k = torch.sqrt(2.0 * torch.log((o.clamp(max=ALPHA_MAX) / ALPHA_MIN).clamp_min(1.0)))
        rx = k * torch.sqrt(a)
        ry = k * torch.sqrt(c)
        x0 = torch.ceil(mean2d[:, 0] - rx).clamp(min=0)
        x1 = torch.floor(mean2d[:, 0] + rx).clamp(max=W_ - 1)
        y0 = torch.ceil(mean2d[:, 1] - ry).clamp(min=0)
        y1 = torch.floor(mean2d[:, 1] + ry).clamp(max=H_ - 1)
        box = torch.stack([x0, x1, y0, y1], dim=1).long()
        ok = (box[:, 0] <= box[:, 1]) & (box[:, 2] <= box[:, 3])
    if not bool(ok.all()):
        sel = torch.nonzero(ok).squeeze(1)
        ids, pc, mean2d, conic, cov_c, o, col, box = (
            gather(x, sel) for x in (ids, pc, mean2d, conic, cov_c, o, col, box))
    return Projected(ids, pc, mean2d, conic, cov_c, o, col, box, R, camera)


# ---------------------------------------------------------------------------
# rasterisation in bands of rows
# ---------------------------------------------------------------------------
def _key_limit(width: int) -> int:
    """Rows per band such that band-local pixel keys fit int16 (radix sort, ~5x faster)."""
    return max(1, 32767 // width)


def row_bands(proj: Projected, max_pairs: int) -> List[tuple]:
    """Split the image rows into bands whose (pixel, Gaussian) box pairs stay near max_pairs."""
    H, W = proj.camera.height, proj.camera.width
    box = proj.box
    if box.shape[0] == 0:
        return []
    wdt = (box[:, 1] - box[:, 0] + 1)
    diff = torch.zeros(H + 1, dtype=torch.long, device=box.device)
    diff.index_add_(0, box[:, 2], wdt)
    diff.index_add_(0, box[:, 3] + 1, -wdt)
    per_row = torch.cumsum(diff[:H], 0).cpu().numpy()
    max_rows = _key_limit(W) if W <= 32767 else H
    bands, start, acc = [], 0, 0
    for r in range(H):
        if r > start and (acc + per_row[r] > max_pairs or r - start >= max_rows):
            bands.append((start, r))
            start, acc = r, 0
        acc += int(per_row[r])
    bands.append((start, H))
    return bands


@dataclass
class BandPairs:
    """The pairs of one band, sorted by pixel then depth. ``dx``, ``dy`` and ``unclamped``
    are only needed for the live pairs and are held only for those (``live`` order)."""
    k: torch.Tensor          # (P,) depth rank of the Gaussian (index into Projected)
    pix: torch.Tensor        # (P,) flat pixel index in the full image
    seg: torch.Tensor        # (P,) 0..S-1 segment (= pixel) id within the band
    starts: torch.Tensor     # (S,) index of each pixel's first pair
    seg_pix: torch.Tensor    # (S,) flat pixel index of each segment
    alpha: torch.Tensor      # (P,) clamped alpha
    T: torch.Tensor          # (P,) transmittance before this Gaussian
    w: torch.Tensor          # (P,) T * alpha
    live: Optional[torch.Tensor]  # indices of the pairs with T >= t_min (None: all)
    dx: torch.Tensor         # (P_live,) pixel minus projected mean, x
    dy: torch.Tensor         # (P_live,) and y
    unclamped: torch.Tensor  # (P_live,) bool: alpha below the clamp (has a gradient)

    def live_pairs(self, *xs: torch.Tensor):
        """``xs`` (tensors over all P pairs) restricted to the live pairs."""
        return xs if self.live is None else tuple(gather(x, self.live) for x in xs)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x[idx] along dim 0; index_select's backward is an index_add (advanced indexing's is a
    much slower accumulating index_put on CPU)."""
    return torch.index_select(x, 0, idx)


def segment_cumsum(x: torch.Tensor, seg: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """Inclusive cumulative sum along dim 0 restarting at each segment (float64 accumulation);
    ``starts`` are the indices of the segments' first elements."""
    xd = x.double()
    cs = torch.cumsum(xd, 0)
    base = gather(cs - xd, starts)  # exclusive prefix at each segment start
    return (cs - gather(base, seg)).to(x.dtype)


def _alpha(m2c: torch.Tensor, px: torch.Tensor, py: torch.Tensor):
    """d and raw alpha from gathered (6, P) rows [mean2d, conic, opacity] (rows, not columns:
    elementwise ops on strided columns are ~10x slower on CPU)."""
    mx, my, ca, cb, cc, o = m2c.unbind(0)
    dx = px.to(m2c.dtype) - mx
    dy = py.to(m2c.dtype) - my
    q = (ca * dx + 2.0 * cb * dy) * dx + cc * dy * dy
    return dx, dy, o * torch.exp(-0.5 * q)


def _transmittance(l: torch.Tensor, starts: torch.Tensor, seg: torch.Tensor) -> torch.Tensor:
    """T_k = exp(sum_{j<k} l_j) within each segment, from l = log(1 - alpha) (float64 sums)."""
    ld = l.double()
    excl = torch.cumsum(ld, 0) - ld
    return torch.exp(excl - gather(gather(excl, starts), seg)).to(l.dtype)


def band_pairs(proj: Projected, r0: int, r1: int, t_min: float = T_MIN) -> Optional[BandPairs]:
    """Every pair of image rows [r0, r1) with alpha >= ALPHA_MIN, sorted by pixel then depth;
    ``live`` marks those in front of transmittance ``t_min`` (early termination; the pairs
    behind still count in the sums over what lies behind a pair, see information.py)."""
    if not 0.0 <= t_min < 1.0:
        raise ValueError(f't_min must be in [0, 1), got {t_min}')
    W = proj.camera.width
    box = proj.box
    dev = box.device
    packed = torch.stack([*proj.mean2d.unbind(1), *proj.conic.unbind(1), proj.opacity], 0)  # (6, K)
    with torch.no_grad():
        sel = torch.nonzero((box[:, 2] < r1) & (box[:, 3] >= r0)).squeeze(1)
        if sel.numel() == 0:
            return None
        bs = gather(box, sel)
        by0 = bs[:, 2].clamp(min=r0)
        bw = bs[:, 1] - bs[:, 0] + 1
        cnt = bw * (bs[:, 3].clamp(max=r1 - 1) - by0 + 1)
        total = int(cnt.sum())
        rep = torch.repeat_interleave(torch.arange(sel.numel(), device=dev), cnt, output_size=total)
        # one gather per pair of everything the pair needs from its box (int32: half the traffic)
        per_box = torch.stack([bs[:, 0], by0, bw, sel, torch.cumsum(cnt, 0) - cnt], 0).int()
        x0, y0, bw, k, first_pair = torch.index_select(per_box, 1, rep).unbind(0)
        del rep
        off = torch.arange(total, device=dev, dtype=torch.int32) - first_pair
        row = torch.div(off, bw, rounding_mode='floor')
        px = x0 + off - row * bw
        py = y0 + row
        del x0, y0, bw, first_pair, off
        dx, dy, raw = _alpha(torch.index_select(packed.detach(), 1, k), px, py)
        keep = torch.nonzero(raw >= ALPHA_MIN).squeeze(1)
        if keep.numel() == 0:
            return None
        local = gather((py - r0) * W + px, keep)
        if (r1 - r0) * W <= 32767:
            local = local.to(torch.int16)
        # pairs were generated in depth order, so a stable sort by pixel keeps it per pixel
        local, order = torch.sort(local, stable=True)
        fin = gather(keep, order)
        del keep, order
        first = torch.ones_like(local, dtype=torch.bool)
        first[1:] = local[1:] != local[:-1]
        pix = local.long() + r0 * W
        seg = torch.cumsum(first, 0) - 1
        starts = torch.nonzero(first).squeeze(1)
        seg_pix = gather(pix, starts)
        raw = gather(raw, fin)
        T = _transmittance(torch.log1p(-raw.clamp(max=ALPHA_MAX)), starts, seg)
        live = None
        if t_min > 0:  # T falls along each pixel's list: the rest of the list lies behind
            live = torch.nonzero(T >= t_min).squeeze(1)
            if live.numel() == T.numel():
                live = None
        k = gather(k, fin).long()
    if torch.is_grad_enabled() and packed.requires_grad:  # recompute on the kept pairs, in the graph
        dx, dy, raw = _alpha(torch.index_select(packed, 1, k), gather(px, fin), gather(py, fin))
        alpha = raw.clamp(max=ALPHA_MAX)
        T = _transmittance(torch.log1p(-alpha), starts, seg)
        if live is not None:
            dx, dy = gather(dx, live), gather(dy, live)
    else:
        alpha = raw.clamp(max=ALPHA_MAX)
        at = fin if live is None else gather(fin, live)
        dx, dy = gather(dx, at), gather(dy, at)
    unclamped = (alpha if live is None else gather(alpha, live)).detach() < ALPHA_MAX
    return BandPairs(k, pix, seg, starts, seg_pix, alpha, T, T * alpha, live, dx, dy, unclamped)


def segment_sum(x: torch.Tensor, seg: torch.Tensor, n: int) -> torch.Tensor:
    out = torch.zeros((n,) + tuple(x.shape[1:]), dtype=x.dtype, device=x.device)
    return out.index_add(0, seg, x)


# ---------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------
def render(means, quats, log_scales, opacity, colors, camera: PinholeCamera, cam_to_world,
           near=0.05, far=50.0, background=None, blur=DEFAULT_BLUR, return_pairs=False,
           max_pairs=DEFAULT_MAX_PAIRS, t_min=T_MIN) -> RenderResult:
    """Render colour, expected depth and silhouette of Gaussians seen by ``camera``.

    Tensors: means (N,3) world, quats (N,4) wxyz (normalised here), log_scales (N,3),
    opacity (N,) in [0,1] (already through the sigmoid), colors (N,3) RGB in [0,1].
    ``cam_to_world`` is a 4x4 (numpy or torch; a torch pose with requires_grad gets a
    gradient). ``background`` is an RGB triple (default black). Differentiable w.r.t.
    all tensor inputs; the cull, sort and pair selection are piecewise constant.
    ``t_min``: early-termination transmittance (each pixel's weights lose at most this).
    """
    proj = project(means, quats, log_scales, opacity, colors, camera, cam_to_world, near, far, blur)
    dtype, device = means.dtype, means.device
    HW = camera.num_pixels
    bg = (torch.zeros(3, dtype=dtype, device=device) if background is None
          else torch.as_tensor(background, dtype=dtype, device=device).reshape(3))
    A = torch.zeros(HW, dtype=dtype, device=device)
    Cw = torch.zeros(HW, 3, dtype=dtype, device=device)
    Uz = torch.zeros(HW, dtype=dtype, device=device)
    vis = torch.zeros(proj.ids.shape[0], dtype=dtype, device=device)
    num_pairs = 0
    pair_lists = []
    cz_all = torch.cat([proj.colors, proj.pc[:, 2:3]], dim=1)  # (K, 4) colour and depth
    for r0, r1 in row_bands(proj, max_pairs):
        bp = band_pairs(proj, r0, r1, t_min)
        if bp is None:
            continue
        k, pix, w = bp.live_pairs(bp.k, bp.pix, bp.w)
        num_pairs += k.shape[0]
        A = A.index_add(0, pix, w)
        cz = torch.index_select(cz_all, 0, k)
        Cw = Cw.index_add(0, pix, w[:, None] * cz[:, :3])
        Uz = Uz.index_add(0, pix, w * cz[:, 3])
        vis = vis.index_add(0, k, w)
        if return_pairs:
            pair_lists.append((proj.ids[k], pix, w.detach()))
    has = A > 1e-10
    depth = torch.where(has, Uz / torch.where(has, A, torch.ones_like(A)), torch.zeros_like(A))
    color = Cw + (1.0 - A)[:, None] * bg
    H, W = camera.height, camera.width
    seen = vis.detach() > 0
    pairs = None
    if return_pairs:
        if pair_lists:
            g, p, w = (torch.cat(z) for z in zip(*pair_lists))
        else:
            g = p = torch.zeros(0, dtype=torch.long, device=device)
            w = torch.zeros(0, dtype=dtype, device=device)
        pairs = PixelContributions(g, p, w)
    return RenderResult(color.view(H, W, 3), depth.view(H, W), A.view(H, W), proj.ids[seen],
                        vis[seen], num_pairs, pairs)


def map_tensors(gmap, device=None, dtype=torch.float32) -> dict:
    """The render inputs of a GaussianMap as torch tensors (opacity through the sigmoid,
    colour from the degree-0 SH coefficients)."""
    device = default_device() if device is None else torch.device(device)
    if len(gmap) and not (np.isfinite(gmap.means).all() and np.isfinite(gmap.log_scales).all()
                          and np.isfinite(gmap.quats).all()):
        raise ValueError('map has non-finite means, scales or quaternions')

    def t(a):
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)
    return {'means': t(gmap.means), 'quats': t(gmap.quats), 'log_scales': t(gmap.log_scales),
            'opacity': t(gmap.opacity), 'colors': t(gmap.rgb)}


def render_map(gmap, camera: PinholeCamera, cam_to_world, device=None, dtype=torch.float32,
               **kw) -> RenderResult:
    """Render a :class:`~semsafe_ros.map.GaussianMap` (no gradient needed: wrap in your own
    graph via :func:`map_tensors` + :func:`render` when you need one)."""
    ts = map_tensors(gmap, device, dtype)
    with torch.no_grad():
        return render(ts['means'], ts['quats'], ts['log_scales'], ts['opacity'], ts['colors'],
                      camera, cam_to_world, **kw)


def pixel_contributions(gmap, camera: PinholeCamera, cam_to_world, device=None, **kw):
    """(gaussian, pixel, weight) of every composited pair, as numpy arrays: the depth-tested
    assignment of pixels to Gaussians (a label pixel's class goes to these Gaussians in
    proportion to weight)."""
    r = render_map(gmap, camera, cam_to_world, device=device, return_pairs=True, **kw)
    p = r.pairs
    return p.gaussian.cpu().numpy(), p.pixel.cpu().numpy(), p.weight.double().cpu().numpy()

