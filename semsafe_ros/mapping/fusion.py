"""Incremental RGB-D fusion into an attributed Gaussian map (issue 5, DESIGN.md section 1).

One Gaussian per occupied voxel of a hashed grid (the voxel budget that
bounds the map). Per integrated frame, vectorised:

1. back-project every ``pixel_stride``-th pixel with valid depth; normals from
   central differences on that pixel grid (none across depth jumps);
2. aggregate the frame's points per voxel (weighted by the depth-noise model,
   ``w = (sigma_z(1 m) / sigma_z(z))^2``): weight, mean, scatter, normal, colour;
3. merge into existing Gaussians with Chan's parallel mean/scatter update,
   create Gaussians in voxels seen for the first time;
4. free-space evidence: Gaussians whose projection lands on a pixel (and its
   neighbourhood) measured clearly *behind* them were seen through; their
   occupancy log-odds drop and they are pruned below ``prune_log_odds``;
5. per-Gaussian position information ``H_i`` of this view from the shared
   information model (:mod:`semsafe_ros.render.information`) is added. By
   default (``info_async``) a worker thread computes it on a snapshot of the
   Gaussians in view while the caller reads and fuses the next frame (the
   second core); it is added, by voxel key, after that frame's geometric
   update, and :attr:`GaussianFusion.map` waits for it.

A voxel seen in a single frame stays tentative (kept, not exported) until a
second frame confirms it (``min_observations``): single sightings are the
least accurate and most often noise.

Exported Gaussians are surface-aligned: the normal axis is thin, the two
tangent axes follow the spread of the points seen in the voxel, floored by the
pixel footprint at the depth they were seen from and capped by the voxel.
The opacity logit *is* the occupancy log-odds.

Steps 1-3 and the export's shapes run as compiled passes where numba imports
(``fusion_backend``, :mod:`.fusion_kernels`); the numpy code here is their
reference and the fallback.
"""
from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from semsafe_ros.compiled import optional_kernels
from semsafe_ros.map.gaussians import SH_C0, GaussianMap, rotmat_to_quat

log = logging.getLogger(__name__)

_OFF = 1 << 20          # voxel index offset so that packed keys are non-negative
_MASK = (1 << 21) - 1


@dataclass
class FusionParams:
    voxel_size: float = 0.03          # [m] one Gaussian per voxel: the map's resolution and budget
    pixel_stride: int = 4             # use every k-th pixel in u and v
    min_depth: float = 0.1            # [m] valid depth range; outside is ignored
    max_depth: float = 6.0
    depth_scale: float = 1000.0       # integer depth images are divided by this
    # Depth noise sigma_z(z) = depth_sigma0 + depth_sigma2 * z^2 (structured-light RGB-D).
    depth_sigma0: float = 0.0012
    depth_sigma2: float = 0.0019
    edge_jump: float = 0.04           # relative depth jump (per pixel) that breaks a normal
    max_weight: float = 2000.0        # cap on accumulated weight: old evidence slowly forgotten
    # Occupancy log-odds (the opacity logit).
    log_odds_hit: float = 0.85
    log_odds_miss: float = 0.4
    log_odds_init: float = 0.0
    log_odds_min: float = -3.0
    log_odds_max: float = 4.6         # opacity 0.99
    prune_log_odds: float = -1.0      # pruned when seen through until opacity < 0.27
    free_space_margin: float = 2.0    # [voxels] a measurement must lie this far behind (plus 3 sigma_z)
    # Shape of the exported Gaussians.
    # A voxel filled by a plane has point std v/sqrt(12) = 0.29 v; 1.7x that is about half a
    # voxel, so neighbouring splats overlap into a closed surface (held-out coverage 74% -> 99%).
    tangent_scale: float = 1.7        # tangent sigma = this * std of the voxel's points ...
    footprint_scale: float = 0.5      # ... but at least this * pixel footprint (pixel_stride * z / f)
    thickness_ratio: float = 0.1      # normal sigma = this * smallest tangent sigma
    min_thickness: float = 5e-4       # [m]
    max_gaussians: int = 500_000      # budget: weakest fused Gaussians are dropped beyond it
    min_observations: int = 2         # a fused Gaussian joins the map once seen in this many frames
    # [m] > 0: a fused Gaussian's exported information also has 1 / std^2 along its two
    # tangents. Its mean is the centroid of the points binned into its voxel, so its position
    # in the surface is known to about the voxel (0.29 v for a filled one) whatever the views'
    # Fisher information says: a view informs a surface point along its normal only.
    # 0: off (H_i from the views alone, DESIGN.md section 4).
    tangent_position_std: float = 0.0
    # Position information H_i from the shared information model, every integrated view.
    information: bool = True
    info_width: int = 80              # render resolution of the information model
    info_height: int = 60
    info_every: int = 1               # H_i from every k-th integrated view (1 = every view)
    # torch threads for the information model (0 = leave torch's setting). On the 2-core
    # machine, busy with other work, 1 thread took 54 ms per view and 2 threads 1.4-2.1 s.
    torch_threads: int = 1
    # H_i of a view computed in a worker thread while the next frame is fused (the pipeline
    # uses the second core; the result is the same as computing it in line).
    info_async: bool = True
    # Python threads for the row bands of one view's information (position_information's
    # ``threads``). 2 helps in line (12.3 -> 13.7 frames/s on ICL), but with info_async the
    # worker and the mapping thread already fill the 2 cores (15.0 -> 12.6 frames/s).
    info_threads: int = 1
    # How the information model sums its per-pair moments: 'numba' (one compiled pass,
    # render/information_kernels.py), 'torch' (row bands), or 'auto' (numba where it imports)
    info_backend: str = 'auto'
    # How the per-frame passes run (sampling the points, voxel sums and merge, the exported
    # Gaussians' shapes, which every view's snapshot for the information model needs):
    # 'numba' (mapping/fusion_kernels.py), 'numpy', or 'auto' (numba where it imports).
    fusion_backend: str = 'auto'

    def __post_init__(self):
        if self.fusion_backend not in FUSION_BACKENDS:
            raise ValueError(f'fusion_backend must be one of {FUSION_BACKENDS}, got '
                             f'{self.fusion_backend!r}')
        if self.info_backend not in ('auto', 'numba', 'torch'):  # (no torch import here)
            raise ValueError(f"info_backend must be 'auto', 'numba' or 'torch', got "
                             f'{self.info_backend!r}')
        if not self.voxel_size > 0:
            raise ValueError(f'voxel_size must be > 0, got {self.voxel_size}')
        if int(self.pixel_stride) < 1:
            raise ValueError(f'pixel_stride must be >= 1, got {self.pixel_stride}')
        if not 0 <= self.min_depth < self.max_depth:
            raise ValueError(f'need 0 <= min_depth < max_depth, got {self.min_depth}, '
                             f'{self.max_depth}')
        if self.max_gaussians < 1:
            raise ValueError('max_gaussians must be >= 1')
        if not self.tangent_position_std >= 0:
            raise ValueError(f'tangent_position_std must be >= 0, got {self.tangent_position_std}')

    def sigma_z(self, z):
        return self.depth_sigma0 + self.depth_sigma2 * np.square(z)


@dataclass
class FrameStats:
    frame: int                 # running count of integrated frames
    points: int                # valid sampled depth points used
    new: int                   # Gaussians created
    updated: int               # existing Gaussians re-observed
    seen_through: int          # Gaussians given free-space evidence
    pruned: int                # Gaussians removed (free space or budget)
    gaussians: int             # map size after the frame
    seconds: float             # wall time of integrate()
    info_seconds: float = 0.0  # of which the information model (with info_async: the
    #                            snapshot of the view, waiting for the worker, adding H_i)
    info_compute_seconds: float = 0.0  # the information model's own time for the view
    #                                    whose H_i was added during this call


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    ijk = ijk.astype(np.int64) + _OFF
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    return np.stack([(keys >> 42) & _MASK, (keys >> 21) & _MASK, keys & _MASK], 1) - _OFF


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    return pack_keys(np.floor(points / voxel))


def _orthonormal_tangents(n: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def _surface_shapes(C, nrm, foot, p: FusionParams):
    """Quaternions (N, 4) and log scales (N, 3) of surface-aligned Gaussians from the
    points' covariances C (N, 3, 3), unit normals and pixel footprints (numpy; the compiled
    twin is fusion_kernels.surface_shapes)."""
    t1, t2 = _orthonormal_tangents(nrm)
    # Principal axes of the points' spread within the tangent plane.
    a = np.einsum('ni,nij,nj->n', t1, C, t1)
    b = np.einsum('ni,nij,nj->n', t1, C, t2)
    c = np.einsum('ni,nij,nj->n', t2, C, t2)
    th = 0.5 * np.arctan2(2 * b, a - c)
    ct, st = np.cos(th)[:, None], np.sin(th)[:, None]
    e1, e2 = ct * t1 + st * t2, -st * t1 + ct * t2
    half = 0.5 * (a + c)
    rad = np.sqrt(np.square(0.5 * (a - c)) + b * b)
    var1, var2 = np.maximum(half + rad, 0), np.maximum(half - rad, 0)
    f = p.footprint_scale * foot
    cap = p.voxel_size
    s1 = np.clip(np.maximum(p.tangent_scale * np.sqrt(var1), f), 1e-4, cap)
    s2 = np.clip(np.maximum(p.tangent_scale * np.sqrt(var2), f), 1e-4, cap)
    s3 = np.maximum(p.thickness_ratio * np.minimum(s1, s2), p.min_thickness)
    Rm = np.stack([e1, e2, nrm], axis=2)  # columns: tangent, tangent, normal (right-handed)
    return rotmat_to_quat(Rm), np.log(np.stack([s1, s2, s3], 1))


def _voxel_sums(inv, m, pts, nrm, nok, col, foot, w):
    """Per-voxel weight, weighted mean, scatter, normal sum, mean colour and footprint of one
    frame's points (numpy; the compiled twin is fusion_kernels.voxel_sums)."""
    def bsum(x):
        return np.bincount(inv, weights=x, minlength=m)
    Wb = bsum(w)
    mb = np.stack([bsum(w * pts[:, a]) for a in range(3)], 1) / Wb[:, None]
    d = pts - mb[inv]
    m2b = np.empty((m, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            m2b[:, a, b] = m2b[:, b, a] = bsum(w * d[:, a] * d[:, b])
    wn = w * nok
    nb = np.stack([bsum(wn * nrm[:, a]) for a in range(3)], 1)
    cb = np.stack([bsum(w * col[:, a]) for a in range(3)], 1) / Wb[:, None]
    zb = bsum(w * foot) / Wb  # pixel footprint of the samples
    return Wb, mb, m2b, nb, cb, zb


FUSION_BACKENDS = ('auto', 'numba', 'numpy')


def _fusion_kernels(backend: str):
    """fusion_kernels where ``backend`` asks for it and numba imports (None: numpy)."""
    if backend == 'numpy':
        return None
    return optional_kernels('semsafe_ros.mapping.fusion_kernels', 'fusion_backend numba',
                            required=backend == 'numba')


class GaussianFusion:
    """Online RGB-D fusion; call :meth:`integrate` once per frame, read :attr:`map`."""

    # Per-Gaussian state arrays of the fused layer (kept in one dict so add/prune stay uniform).
    _STATE = {'keys': ((), np.int64), 'w': ((), float), 'mean': ((3,), float),
              'm2': ((3, 3), float), 'nsum': ((3,), float), 'rgb': ((3,), float),
              'foot': ((), float), 'lo': ((), float), 'hits': ((), np.int64),
              'info': ((3, 3), float)}

    def __init__(self, params: Optional[FusionParams] = None, noise=None):
        self.params = params or FusionParams()
        self.noise = noise
        self.s = {k: np.zeros((0,) + shp, dtype=dt) for k, (shp, dt) in self._STATE.items()}
        self._sorted = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        self.prior: Optional[GaussianMap] = None
        self._prior_keys = np.zeros(0, np.int64)
        self.frames = 0
        self._map: Optional[GaussianMap] = None
        self._map_rows = np.zeros(0, np.int64)  # fused-state rows of the exported Gaussians
        self._prior_ids = np.zeros(0, np.int64)  # stable ids of the prior rows (sorted)
        self._info_warned = False
        self._info_job = None       # future of the view's H_i in the worker thread
        self._executor: Optional[ThreadPoolExecutor] = None

    def __getstate__(self):
        self.finish_information()
        state = dict(self.__dict__)
        state['_executor'] = None
        return state

    # ---- public API ------------------------------------------------------
    def __len__(self) -> int:
        """Gaussians in the exported map (prior layer plus confirmed fused ones)."""
        return int((self.s['hits'] >= self.params.min_observations).sum()) + \
            (0 if self.prior is None else len(self.prior))

    @property
    def tentative(self) -> int:
        """Fused voxels seen too few times to be exported yet."""
        return int((self.s['hits'] < self.params.min_observations).sum())

    def load_prior(self, gmap: GaussianMap) -> None:
        """Continue mapping on top of a prior map (e.g. a splatfacto PLY).

        Prior Gaussians keep their trained shape and colour; their voxels count
        as observed (no fused Gaussian is created there); free-space evidence
        lowers their opacity logit and prunes them like fused ones; their
        ``info`` keeps accumulating.
        """
        gmap.validate()
        self.finish_information()
        self.prior = gmap.copy()
        self._prior_ids = np.arange(len(gmap), dtype=np.int64)
        if self.prior.info is None:
            self.prior.info = np.zeros((len(gmap), 3, 3))
        self._prior_keys = np.unique(voxel_keys(self.prior.means, self.params.voxel_size))
        # Fused Gaussians already inside prior voxels would duplicate them.
        if len(self.s['keys']):
            self._remove(np.isin(self.s['keys'], self._prior_keys))
        self._map = None

    @property
    def map(self) -> GaussianMap:
        """The current map as a :class:`GaussianMap` (prior layer first, then fused)."""
        self.finish_information()
        if self._map is None:
            self._map_rows = np.nonzero(self.s['hits'] >= self.params.min_observations)[0]
            fused = self._export(self._map_rows)
            self._map = fused if self.prior is None else self.prior.concatenate(fused)
        return self._map

    def integrate(self, rgb: np.ndarray, depth: np.ndarray, camera, cam_to_world) -> FrameStats:
        """Fuse one registered RGB-D frame.

        ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres (NaN/0/out of
        range invalid) or an integer image divided by ``params.depth_scale``;
        ``camera`` a PinholeCamera of that size; ``cam_to_world`` 4x4 (optical frame).
        """
        t0 = time.perf_counter()
        p = self.params
        D = self._depth_metres(depth, camera)
        T = np.asarray(cam_to_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f'cam_to_world must be a finite 4x4 matrix, got shape {T.shape}')
        rgb = np.asarray(rgb)
        if rgb.shape[:2] != D.shape or rgb.ndim != 3:
            raise ValueError(f'rgb shape {rgb.shape} does not match depth {D.shape}')
        R, t = T[:3, :3], T[:3, 3]

        pts, nrm, nok, col, foot, w, grid = self._sample(rgb, D, camera, R, t)
        new, updated, hit_idx = self._fuse(pts, nrm, nok, col, foot, w)
        seen, pruned = self._free_space(grid, camera, R, t, hit_idx)
        pruned += self._enforce_budget()
        self.frames += 1
        self._map = None
        t1 = time.perf_counter()
        t_compute = self.finish_information()  # the previous view's H_i, after this update
        if p.information and len(self) and (self.frames - 1) % max(int(p.info_every), 1) == 0:
            if p.info_async:
                self._info_job = self._submit_information(camera, T)
            else:
                t_compute += self._add_information(*self._view_information(
                    *self._view_snapshot(camera, T)))
        return FrameStats(self.frames, len(pts), new, updated, seen, pruned, len(self),
                          time.perf_counter() - t0, time.perf_counter() - t1, t_compute)

    # ---- steps -------------------------------------------------------------
    def _depth_metres(self, depth, camera) -> np.ndarray:
        p = self.params
        d = np.asarray(depth)
        if d.ndim != 2:
            raise ValueError(f'depth must be (H, W), got shape {d.shape}')
        if (d.shape[1], d.shape[0]) != (int(camera.width), int(camera.height)):
            raise ValueError(f'depth is {d.shape[1]}x{d.shape[0]} but the camera is '
                             f'{camera.width}x{camera.height}')
        if d.dtype.kind in 'ui':
            d = d.astype(np.float32) / np.float32(p.depth_scale)
        elif d.dtype.kind != 'f':
            raise ValueError(f'unsupported depth dtype {d.dtype}')
        d = d.astype(np.float32, copy=True)
        with np.errstate(invalid='ignore'):
            d[~((d >= p.min_depth) & (d <= p.max_depth))] = np.nan  # NaN fails both
        return d

    def _sample(self, rgb, D, camera, R, t):
        p = self.params
        k = int(p.pixel_stride)
        kernels = _fusion_kernels(p.fusion_backend)
        if kernels is not None and rgb.dtype == np.uint8:
            *sampled, Z = kernels.sample_points(
                np.ascontiguousarray(D), np.ascontiguousarray(rgb), k, float(camera.fx),
                float(camera.fy), float(camera.cx), float(camera.cy), float(p.edge_jump),
                float(p.depth_sigma0), float(p.depth_sigma2), np.ascontiguousarray(R),
                np.ascontiguousarray(t))
            return (*sampled, (Z, np.isfinite(Z)))
        o = k // 2
        Z = D[o::k, o::k].astype(np.float64)
        v = np.arange(o, D.shape[0], k, dtype=np.float64)[:, None]
        u = np.arange(o, D.shape[1], k, dtype=np.float64)[None, :]
        X = (u - camera.cx) / camera.fx * Z
        Y = (v - camera.cy) / camera.fy * Z
        P = np.stack([X, Y, Z], axis=-1)                      # camera frame, NaN where invalid
        # Central differences; a jump larger than edge_jump * z per pixel breaks the normal.
        du = np.full_like(P, np.nan)
        dv = np.full_like(P, np.nan)
        du[:, 1:-1] = P[:, 2:] - P[:, :-2]
        dv[1:-1] = P[2:] - P[:-2]
        lim = p.edge_jump * k * 2 * Z
        with np.errstate(invalid='ignore'):
            du[~(np.abs(du[..., 2]) < lim)] = np.nan
            dv[~(np.abs(dv[..., 2]) < lim)] = np.nan
        n = np.cross(du, dv)
        nn = np.linalg.norm(n, axis=-1, keepdims=True)
        with np.errstate(invalid='ignore', divide='ignore'):
            n = n / nn
            n *= np.where(np.sum(n * P, axis=-1, keepdims=True) > 0, -1.0, 1.0)  # face the camera
        valid = np.isfinite(Z)
        grid = (Z, valid)
        Pv, nv = P[valid], n[valid]
        nok = np.isfinite(nv).all(axis=1)
        nv[~nok] = 0.0
        zv = Z[valid]
        col = rgb[o::k, o::k][valid].astype(np.float64) / 255.0
        w = np.square(p.sigma_z(1.0) / p.sigma_z(zv))
        foot = k * zv / np.sqrt(camera.fx * camera.fy)  # [m] sample spacing on a fronto-parallel surface
        return Pv @ R.T + t, nv @ R.T, nok, col, foot, w, grid

    def _lookup(self, keys: np.ndarray) -> np.ndarray:
        """Index of the fused Gaussian for each key, -1 where none."""
        sk, si = self._sorted
        if len(sk) == 0:
            return np.full(len(keys), -1, np.int64)
        j = np.minimum(np.searchsorted(sk, keys), len(sk) - 1)
        return np.where(sk[j] == keys, si[j], -1)

    def _resort(self):
        order = np.argsort(self.s['keys'], kind='stable')
        self._sorted = (self.s['keys'][order], order)

    def _fuse(self, pts, nrm, nok, col, foot, w):
        p = self.params
        if len(pts) == 0:
            return 0, 0, np.zeros(0, np.int64)
        keys = voxel_keys(pts, p.voxel_size)
        uk, inv = np.unique(keys, return_inverse=True)
        m = len(uk)
        kernels = _fusion_kernels(p.fusion_backend)
        if kernels is not None:
            Wb, mb, m2b, nb, cb, zb = kernels.voxel_sums(
                np.ascontiguousarray(inv, dtype=np.int64), m, pts, nrm, nok, col, foot, w)
        else:
            Wb, mb, m2b, nb, cb, zb = _voxel_sums(inv, m, pts, nrm, nok, col, foot, w)

        # Voxels held by the prior layer are already mapped.
        if len(self._prior_keys):
            keep = ~np.isin(uk, self._prior_keys, assume_unique=True)
            uk, Wb, mb, m2b, nb, cb, zb = (a[keep] for a in (uk, Wb, mb, m2b, nb, cb, zb))
        idx = self._lookup(uk)
        old = idx >= 0
        s = self.s
        if old.any() and kernels is not None:
            kernels.merge_voxels(idx[old], np.nonzero(old)[0], Wb, mb, m2b, nb, cb, zb, s['w'],
                                 s['mean'], s['m2'], s['nsum'], s['rgb'], s['foot'], s['lo'],
                                 s['hits'], float(p.max_weight), float(p.log_odds_hit),
                                 float(p.log_odds_max))
        elif old.any():
            i = idx[old]
            Wa, Wn = s['w'][i], Wb[old]
            Wt = Wa + Wn
            delta = mb[old] - s['mean'][i]
            s['mean'][i] += delta * (Wn / Wt)[:, None]
            s['m2'][i] += m2b[old] + np.einsum('ni,nj->nij', delta, delta) * (Wa * Wn / Wt)[:, None, None]
            s['rgb'][i] += (cb[old] - s['rgb'][i]) * (Wn / Wt)[:, None]
            s['foot'][i] += (zb[old] - s['foot'][i]) * (Wn / Wt)
            s['nsum'][i] += nb[old]
            # Forgetting: beyond max_weight old and new evidence keep their ratio but not their sum.
            f = np.minimum(1.0, p.max_weight / Wt)
            s['w'][i] = Wt * f
            s['m2'][i] *= f[:, None, None]
            s['nsum'][i] *= f[:, None]
            s['lo'][i] = np.minimum(s['lo'][i] + p.log_odds_hit, p.log_odds_max)
            s['hits'][i] += 1
        nnew = int((~old).sum())
        if nnew:
            add = {'keys': uk[~old], 'w': Wb[~old], 'mean': mb[~old], 'm2': m2b[~old],
                   'nsum': nb[~old], 'rgb': cb[~old], 'foot': zb[~old],
                   'lo': np.full(nnew, p.log_odds_init + p.log_odds_hit),
                   'hits': np.ones(nnew, np.int64), 'info': np.zeros((nnew, 3, 3))}
            for k in s:
                s[k] = np.concatenate([s[k], add[k]])
            self._resort()
        hit_idx = np.concatenate([idx[old], np.arange(len(s['keys']) - nnew, len(s['keys']))])
        return nnew, int(old.sum()), hit_idx

    def _free_space(self, grid, camera, R, t, hit_idx):
        """Lower the occupancy of Gaussians that this frame saw through; prune the empty ones."""
        p = self.params
        Z, valid = grid
        k = int(p.pixel_stride)
        o = k // 2
        # Nearest depth around each sampled pixel: a Gaussian counts as seen through only if
        # the whole 3x3 neighbourhood of samples lies behind it (robust at silhouettes).
        from scipy.ndimage import minimum_filter
        Zn = minimum_filter(np.where(valid, Z, np.inf), size=3, mode='nearest')
        seen = 0
        masks = []
        layers = [('fused', self.s['mean'], self.s['lo'])]
        if self.prior is not None:
            layers.insert(0, ('prior', self.prior.means, self.prior.opacity_logits))
        hit = np.zeros(len(self.s['keys']), bool)
        hit[hit_idx] = True
        for name, means, lo in layers:
            if len(means) == 0:
                masks.append(np.zeros(0, bool))
                continue
            pc = (means - t) @ R  # world -> camera
            zc = pc[:, 2]
            with np.errstate(invalid='ignore', divide='ignore'):
                uu = np.rint((camera.fx * pc[:, 0] / zc + camera.cx - o) / k).astype(np.int64)
                vv = np.rint((camera.fy * pc[:, 1] / zc + camera.cy - o) / k).astype(np.int64)
            inside = (zc > p.min_depth) & (uu >= 0) & (uu < Z.shape[1]) & (vv >= 0) & (vv < Z.shape[0])
            if name == 'fused':
                inside &= ~hit
            ii = np.nonzero(inside)[0]
            zi, zmin = zc[ii], Zn[vv[ii], uu[ii]]
            ok = valid[vv[ii], uu[ii]] & np.isfinite(zmin)
            margin = p.free_space_margin * p.voxel_size + 3.0 * p.sigma_z(zmin)
            thr = ii[ok & (zmin > zi + margin)]
            lo[thr] = np.maximum(lo[thr] - p.log_odds_miss, p.log_odds_min)
            seen += len(thr)
            masks.append(lo < p.prune_log_odds)
        pruned = 0
        if self.prior is not None:
            gone = masks[0]
            if gone.any():
                self.prior = self.prior.subset(~gone)
                self._prior_ids = self._prior_ids[~gone]
                pruned += int(gone.sum())
            self.prior.invalidate()
        gone = masks[-1]
        if gone.any():
            self._remove(gone)
            pruned += int(gone.sum())
        return seen, pruned

    def _remove(self, mask: np.ndarray) -> None:
        keep = ~mask
        for k in self.s:
            self.s[k] = self.s[k][keep]
        self._resort()

    def _enforce_budget(self) -> int:
        p = self.params
        room = p.max_gaussians - (0 if self.prior is None else len(self.prior))
        extra = len(self.s['keys']) - max(room, 0)
        if extra <= 0:
            return 0
        # Weakest evidence first: accumulated weight times occupancy probability.
        score = self.s['w'] / (1.0 + np.exp(-self.s['lo']))
        drop = np.zeros(len(score), bool)
        drop[np.argpartition(score, extra - 1)[:extra]] = True
        self._remove(drop)
        return int(extra)

    def add_view_information(self, camera, cam_to_world) -> float:
        """Add the information model's H_i of one view to the map now; returns seconds spent.

        :meth:`integrate` does this (every ``info_every`` views, in a worker thread with
        ``info_async``); a node that wants the geometric update at frame rate can turn
        ``information`` off and call this from its own, slower timer with the latest pose.
        """
        t0 = time.perf_counter()
        self.finish_information()
        self._add_information(*self._view_information(
            *self._view_snapshot(camera, np.asarray(cam_to_world, dtype=np.float64))))
        return time.perf_counter() - t0

    def finish_information(self) -> float:
        """Wait for the worker's H_i (if a view is pending) and add it; returns the seconds the
        information model spent on that view (0 if none was pending)."""
        job, self._info_job = self._info_job, None
        return 0.0 if job is None else self._add_information(*job.result())

    def _submit_information(self, camera, T):
        snap = self._view_snapshot(camera, T)
        if snap[0] is None:
            return None
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix='semsafe-info')
        return self._executor.submit(self._view_information, *snap)

    def _view_snapshot(self, camera, T):
        """What the information model needs of this view, copied (the worker reads only
        this): the confirmed fused Gaussians and prior Gaussians that can be in view (prior
        first), with their voxel keys / prior ids to add the result to. Built here, not in
        the worker: the mapping thread has the spare time."""
        none = (None,) * 6
        try:
            from semsafe_ros.render.information import SensorNoise
        except ImportError:
            if not self._info_warned:
                log.warning('semsafe_ros.render.information is not available: H_i not accumulated')
                self._info_warned = True
            return none
        if len(self) == 0:
            return none
        p = self.params
        noise = self.noise if self.noise is not None else SensorNoise()
        cam = camera.scaled(p.info_width, p.info_height)
        # Only what can be in view goes to the torch model (a numpy frustum cull), and only
        # those rows are exported: exporting the whole map every frame costs more than the cull.
        conf = np.nonzero(self.s['hits'] >= p.min_observations)[0]
        rows = conf[self._in_view(self.s['mean'][conf], 3.0 * p.voxel_size, camera, T)]
        state = {k: v[rows] for k, v in self.s.items() if k != 'info'}
        view = self._build(state)  # tangent sigmas are capped at one voxel
        pids = np.zeros(0, np.int64)
        if self.prior is not None and len(self.prior):
            prow = self._in_view(self.prior.means, 3.0 * self.prior.scales.max(axis=1), camera, T)
            view, pids = self.prior.subset(prow).concatenate(view), self._prior_ids[prow]
        if len(view) == 0:
            return none
        return view, cam, T, noise, state['keys'], pids

    def _view_information(self, view, cam, T, noise, keys=None, pids=None):
        """H_i of the snapshot's Gaussians; runs in the worker thread with ``info_async``.
        Returns (H, seconds) plus the keys and ids passed through."""
        if view is None:
            return None, 0.0, keys, pids
        t0 = time.perf_counter()
        import torch
        from semsafe_ros.render.information import position_information
        n_threads = torch.get_num_threads()
        if self.params.torch_threads > 0:
            torch.set_num_threads(int(self.params.torch_threads))
        try:
            H = np.asarray(position_information(view, cam, T, noise,
                                                threads=max(int(self.params.info_threads), 1),
                                                backend=self.params.info_backend),
                           dtype=np.float64)
        finally:
            if self.params.torch_threads > 0:
                torch.set_num_threads(n_threads)
        return H, time.perf_counter() - t0, keys, pids

    def _add_information(self, H, seconds, keys, pids) -> float:
        """Add a view's H_i to the Gaussians that still exist (found by voxel key / prior id:
        rows move when Gaussians are created or pruned)."""
        if H is None:
            return 0.0
        n_prior = len(pids)
        if n_prior and len(self._prior_ids):  # (the prior may have been pruned to nothing)
            j = np.minimum(np.searchsorted(self._prior_ids, pids), len(self._prior_ids) - 1)
            ok = self._prior_ids[j] == pids
            self.prior.info[j[ok]] += H[:n_prior][ok]
        idx = self._lookup(keys)
        ok = idx >= 0
        self.s['info'][idx[ok]] += H[n_prior:][ok]
        self._map = None
        return seconds

    @staticmethod
    def _in_view(means: np.ndarray, radius, camera, T) -> np.ndarray:
        """Indices of means whose ball of ``radius`` can reach the image (in front of the camera)."""
        R, t = T[:3, :3], T[:3, 3]
        pc = (means - t) @ R
        z = pc[:, 2]
        with np.errstate(invalid='ignore', divide='ignore'):
            u = camera.fx * pc[:, 0] / z + camera.cx
            v = camera.fy * pc[:, 1] / z + camera.cy
            ru, rv = camera.fx * radius / z, camera.fy * radius / z
            ok = (z > 0.05) & (u + ru >= -0.5) & (u - ru <= camera.width - 0.5) \
                & (v + rv >= -0.5) & (v - rv <= camera.height - 0.5)
        return np.nonzero(ok)[0]

    # ---- export ------------------------------------------------------------
    def _export(self, rows: np.ndarray) -> GaussianMap:
        return self._build({k: v[rows] for k, v in self.s.items()})

    def _build(self, s: dict) -> GaussianMap:
        """Surface-aligned Gaussians from rows of the fused state (``info`` optional)."""
        p = self.params
        n = len(s['keys'])
        if n == 0:
            g = GaussianMap.empty()
            g.info = np.zeros((0, 3, 3))
            g.normals = np.zeros((0, 3))
            return g
        nrm = s['nsum'].copy()
        nl = np.linalg.norm(nrm, axis=1)
        weak = nl < 1e-9 * np.maximum(s['w'], 1e-12)
        if weak.any():  # no image normal: flattest direction of the points (eigh is costly)
            nrm[weak] = np.linalg.eigh(s['m2'][weak] / s['w'][weak, None, None])[1][:, :, 0]
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        info = s['info'].copy() if 'info' in s else np.zeros((n, 3, 3))
        tangent_info = 1.0 / p.tangent_position_std ** 2 \
            if 'info' in s and p.tangent_position_std > 0 else 0.0
        kernels = _fusion_kernels(p.fusion_backend)
        if kernels is not None:
            quats, log_scales = np.empty((n, 4)), np.empty((n, 3))
            kernels.surface_shapes(np.ascontiguousarray(s['m2'], dtype=np.float64),
                                   np.ascontiguousarray(s['w'], dtype=np.float64), nrm,
                                   np.ascontiguousarray(s['foot'], dtype=np.float64),
                                   float(p.tangent_scale), float(p.footprint_scale),
                                   float(p.voxel_size), float(p.thickness_ratio),
                                   float(p.min_thickness), tangent_info, quats, log_scales, info)
        else:
            quats, log_scales = _surface_shapes(s['m2'] / s['w'][:, None, None], nrm, s['foot'], p)
            if tangent_info > 0:
                info += tangent_info * (np.eye(3)[None] - nrm[:, :, None] * nrm[:, None, :])
        return GaussianMap(means=s['mean'].copy(), quats=quats, log_scales=log_scales,
                           opacity_logits=s['lo'].copy(),
                           f_dc=(np.clip(s['rgb'], 0, 1) - 0.5) / SH_C0,
                           normals=nrm, info=info)


def map_sequence(seq, camera, params: Optional[FusionParams] = None, stride: int = 1, skip=None,
                 prior: Optional[GaussianMap] = None, max_frames: Optional[int] = None,
                 noise=None, on_frame=None) -> Tuple[GaussianFusion, dict]:
    """Map the frames ``seq.indices(stride, skip)`` of an :class:`RGBDSequence`.

    Returns the fusion and timing stats: ``frames`` integrated, ``seconds``
    (reading included), ``fps`` = frames / seconds, ``integrate_fps`` (reading
    excluded), ``info_seconds`` the information model cost the caller's thread (all of it
    in line; with ``info_async`` the snapshot, the wait for the worker and the adding),
    ``info_compute_seconds`` the information model's own time (in the worker when async).

    ``on_frame(fusion, frame)``, when given, runs after each integrated frame (e.g. a
    photometric refinement step); the seconds it returns are summed into ``hook_seconds``
    (and are part of ``seconds``).
    """
    fusion = GaussianFusion(params, noise=noise)
    if prior is not None:
        fusion.load_prior(prior)
    idx = seq.indices(stride, skip)
    if max_frames is not None:
        idx = idx[:max_frames]
    t_int = t_info = t_compute = t_hook = 0.0
    t0 = time.perf_counter()
    for i in idx:
        fr = seq.frame(i)
        st = fusion.integrate(fr.rgb, fr.depth, camera, fr.cam_to_world)
        t_int += st.seconds
        t_info += st.info_seconds
        t_compute += st.info_compute_seconds
        if on_frame is not None:
            t_hook += float(on_frame(fusion, fr) or 0.0)
    t1 = time.perf_counter()
    t_compute += fusion.finish_information()  # the last view's H_i
    t_int += time.perf_counter() - t1
    t_info += time.perf_counter() - t1
    wall = time.perf_counter() - t0
    n = len(idx)
    return fusion, {'frames': n, 'seconds': wall, 'fps': n / wall if wall > 0 else 0.0,
                    'integrate_fps': n / t_int if t_int > 0 else 0.0, 'info_seconds': t_info,
                    'info_compute_seconds': t_compute, 'hook_seconds': t_hook, 'indices': idx}
