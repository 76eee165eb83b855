"""Raycast RGB-D and class-id camera on a scene mesh (Open3D ``RaycastingScene``, CPU).

Depth is exact z-depth along the optical axis (the ray directions have unit
z in the camera frame, so Open3D's hit parameter is the depth itself); the
class image carries the hit triangle's class id. A configurable noise model
(:class:`DepthNoise`) turns exact depth into what an RGB-D camera reports.

Frames: the camera's optical frame is x right, y down, z forward (REP 103 /
``CameraInfo``); the robot base frame is x forward, y left, z up.
"""
from __future__ import annotations

from dataclasses import dataclass


import numpy as np

from .scenes import TriMesh

NO_CLASS = 255        # class image value where a ray hits nothing


@dataclass
class CameraIntrinsics:
    width: int = 320
    height: int = 240
    fx: float = 262.5
    fy: float = 262.5
    cx: float = 159.5
    cy: float = 119.5

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0 or not (self.fx > 0 and self.fy > 0):
            raise ValueError(f'invalid camera intrinsics {self}')

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def ray_directions(self) -> np.ndarray:
        """(H*W, 3) optical-frame directions with unit z, row-major pixels."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        return d.reshape(-1, 3)


# Optical axes expressed in the base frame: x_opt = -y_base, y_opt = -z_base, z_opt = x_base.
R_BASE_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class CameraMount:
    """Camera-to-base extrinsic: position in the base frame and a pitch (down positive)."""

    xyz: tuple = (0.10, 0.0, 0.30)
    pitch: float = 0.0            # [rad], positive tilts the camera down

    def T_base_camera(self) -> np.ndarray:
        c, s = np.cos(self.pitch), np.sin(self.pitch)
        Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # pitch about base y
        T = np.eye(4)
        T[:3, :3] = Ry @ R_BASE_OPTICAL
        T[:3, 3] = self.xyz
        return T


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """4x4 world-from-base transform of a planar pose at height z."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = (x, y, z)
    return T


@dataclass
class DepthNoise:
    """What an RGB-D camera does to exact depth.

    ``sigma = sigma_0 + sigma_2 * z^2`` additive Gaussian noise (structured-light
    like), pixels outside ``[min_range, max_range]`` invalid, a fraction
    ``dropout`` of the rest dropped at random, and rays at grazing incidence
    (``|cos| < grazing_cos``) dropped. Invalid pixels read ``invalid_value``.
    """

    sigma_0: float = 0.0
    sigma_2: float = 0.0
    dropout: float = 0.0
    min_range: float = 0.1
    max_range: float = 10.0
    grazing_cos: float = 0.0
    invalid_value: float = 0.0

    def __post_init__(self):
        if self.sigma_0 < 0 or self.sigma_2 < 0 or not 0.0 <= self.dropout <= 1.0:
            raise ValueError(f'invalid depth noise {self}')
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f'invalid depth range [{self.min_range}, {self.max_range}]')

    def apply(self, depth: np.ndarray, cos_incidence: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        z = depth.astype(np.float64, copy=True)
        valid = np.isfinite(z) & (z >= self.min_range) & (z <= self.max_range)
        if self.grazing_cos > 0:
            valid &= np.abs(cos_incidence) >= self.grazing_cos
        if self.dropout > 0:
            valid &= rng.random(z.shape) >= self.dropout
        if self.sigma_0 > 0 or self.sigma_2 > 0:
            zz = np.where(valid, z, 0.0)
            z = z + rng.standard_normal(z.shape) * (self.sigma_0 + self.sigma_2 * zz * zz)
        z[~valid] = self.invalid_value
        return z


@dataclass
class Frame:
    """One rendered view: images plus the pose and intrinsics that produced them."""

    rgb: np.ndarray               # (H, W, 3) uint8
    depth: np.ndarray             # (H, W) float32 metres (noisy; invalid = invalid_value)
    class_id: np.ndarray          # (H, W) uint8, NO_CLASS where nothing was hit
    depth_exact: np.ndarray       # (H, W) float32, inf where nothing was hit
    T_world_camera: np.ndarray    # (4, 4)
    intrinsics: CameraIntrinsics


class _SimCamera:
    """What the simulated cameras share: the pose check, the per-frame noise generator and
    rendering from a base pose."""

    @staticmethod
    def _pose(T_world_camera) -> np.ndarray:
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError('camera pose must be a finite 4x4 matrix')
        return T

    def _rng(self, frame_index: int) -> np.random.Generator:
        """The depth noise generator of one frame, seeded by ``(seed, frame_index)``."""
        return np.random.default_rng(np.random.SeedSequence([self.seed, int(frame_index), 11]))

    def render_from_base(self, T_world_base: np.ndarray, mount: CameraMount = None,
                         frame_index: int = 0) -> Frame:
        mount = mount or CameraMount()
        return self.render(np.asarray(T_world_base) @ mount.T_base_camera(), frame_index)


class RaycastCamera(_SimCamera):
    """RGB, depth and class-id images of a :class:`TriMesh` from any camera pose."""

    def __init__(self, mesh: TriMesh, intrinsics: CameraIntrinsics = None,
                 noise: DepthNoise = None, seed: int = 0, light_dir=(0.3, 0.2, 1.0)):
        import open3d as o3d
        if mesh is None or len(mesh) == 0:
            raise ValueError('RaycastCamera needs a non-empty scene mesh')
        self.mesh = mesh
        self.intrinsics = intrinsics or CameraIntrinsics()
        self.noise = noise or DepthNoise()
        self.seed = int(seed)
        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                  o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        self._dirs = self.intrinsics.ray_directions()
        self._normals = mesh.triangle_normals()
        light = np.asarray(light_dir, dtype=np.float64)
        self._light = light / np.linalg.norm(light)
        # Lookup tables indexed by primitive id; one extra row for "no hit".
        self._class = np.append(np.clip(mesh.class_id, 0, 254), NO_CLASS).astype(np.uint8)
        self._colour = np.vstack([mesh.color, [0.0, 0.0, 0.0]])

    def render(self, T_world_camera: np.ndarray, frame_index: int = 0) -> Frame:
        """Render the view from ``T_world_camera`` (4x4, optical frame).

        The depth noise draws from a generator seeded by ``(seed, frame_index)``,
        so a frame is reproducible whoever asks for it (in-process or node).
        """
        T = self._pose(T_world_camera)
        K = self.intrinsics
        dirs_w = self._dirs @ T[:3, :3].T
        rays = np.hstack([np.broadcast_to(T[:3, 3], dirs_w.shape), dirs_w]).astype(np.float32)
        hit = self._scene.cast_rays(self._o3c.Tensor(rays))
        t = hit['t_hit'].numpy().astype(np.float64)
        prim = hit['primitive_ids'].numpy().astype(np.int64)
        miss = ~np.isfinite(t)
        prim[miss] = len(self.mesh)
        n = np.vstack([self._normals, [0.0, 0.0, 1.0]])[prim]
        unit = dirs_w / np.linalg.norm(dirs_w, axis=1, keepdims=True)
        cos_inc = np.abs(np.einsum('ij,ij->i', n, unit))
        shade = 0.45 + 0.35 * cos_inc + 0.2 * np.abs(n @ self._light)
        rgb = np.clip(self._colour[prim] * shade[:, None], 0.0, 1.0)
        rgb[miss] = 0.0
        rng = self._rng(frame_index)
        shape = (K.height, K.width)
        depth = self.noise.apply(t.reshape(shape), cos_inc.reshape(shape), rng)
        return Frame(rgb=(rgb.reshape(K.height, K.width, 3) * 255).round().astype(np.uint8),
                     depth=depth.astype(np.float32), class_id=self._class[prim].reshape(shape),
                     depth_exact=t.reshape(shape).astype(np.float32), T_world_camera=T,
                     intrinsics=K)


def backproject(frame: Frame, use_exact: bool = False) -> np.ndarray:
    """World points (K, 3) of a frame's valid depth pixels (for checks and mapping tests)."""
    K = frame.intrinsics
    z = (frame.depth_exact if use_exact else frame.depth).reshape(-1).astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    d = K.ray_directions()[valid] * z[valid, None]
    return d @ frame.T_world_camera[:3, :3].T + frame.T_world_camera[:3, 3]


class SplatCamera(_SimCamera):
    """RGB, depth and class-id images of a ground-truth splat, with the project's renderer
    (:func:`semsafe_ros.render.splat.render_map`, alpha compositing; torch, CUDA when present).

    Depth (``depth_mode``): ``'median'`` (default), the depth of the pair at which a
    pixel's accumulated opacity reaches ``min_alpha``, i.e. the first surface a ray is
    mostly stopped by, as a depth sensor returns it; or ``'expected'``, the renderer's
    ``sum w z / A``. Pixels whose accumulated opacity stays below ``min_alpha`` have no
    return (invalid depth, NO_CLASS) in both: there the normalised expected depth puts a
    phantom surface at a splat's fuzzy edge against an empty background (a Gaussian's
    footprint reaches ~3 sigma past its surface), and through the gaps of a sparsely
    sampled surface it mixes the background in. The class image holds the class of the
    Gaussian with the largest compositing weight at each pixel. Same :class:`Frame` and
    noise model as :class:`RaycastCamera`.
    """

    def __init__(self, gmap, intrinsics: CameraIntrinsics = None, noise: DepthNoise = None,
                 seed: int = 0, depth_mode: str = 'median', min_alpha: float = 0.5):
        if depth_mode not in ('median', 'expected'):
            raise ValueError(f"depth_mode must be 'median' or 'expected', got {depth_mode!r}")
        if not 0.0 < min_alpha < 1.0:
            raise ValueError(f'min_alpha must be in (0, 1), got {min_alpha}')
        self.depth_mode, self.min_alpha = depth_mode, float(min_alpha)
        from semsafe_ros.render.camera import PinholeCamera
        if len(gmap) == 0:
            raise ValueError('SplatCamera needs a non-empty Gaussian map')
        self.gmap = gmap
        self.intrinsics = intrinsics or CameraIntrinsics()
        K = self.intrinsics
        self._cam = PinholeCamera(K.fx, K.fy, K.cx, K.cy, K.width, K.height)
        self.noise = noise or DepthNoise()
        self.seed = int(seed)
        cid = gmap.class_id if gmap.class_id is not None else np.full(len(gmap), NO_CLASS)
        self._class = np.where(cid < 0, NO_CLASS, np.clip(cid, 0, 254)).astype(np.uint8)

    def render(self, T_world_camera: np.ndarray, frame_index: int = 0) -> Frame:
        from semsafe_ros.render.splat import render_map
        T = self._pose(T_world_camera)
        K = self.intrinsics
        r = render_map(self.gmap, self._cam, T, return_pairs=True)
        rgb = r.color.detach().cpu().numpy()
        n_px = K.width * K.height
        alpha = r.alpha.detach().double().cpu().numpy().reshape(-1)
        depth = r.depth.detach().double().cpu().numpy().reshape(-1)
        cls = np.full(n_px, NO_CLASS, np.uint8)
        p = r.pairs
        if p is not None and len(p.weight):
            g, px, w = (p.gaussian.cpu().numpy(), p.pixel.cpu().numpy(),
                        p.weight.double().cpu().numpy())
            if len(px) > 1 and np.any(px[1:] < px[:-1]):   # the renderer gives pixel order
                order = np.lexsort((self._camera_z(g, T), px))
                g, px, w = g[order], px[order], w[order]
            heavy, median = self._per_pixel(px, w, self.depth_mode == 'median')
            cls[px[heavy]] = self._class[g[heavy]]
            if median is not None:
                depth = np.zeros(n_px)
                depth[px[median]] = self._camera_z(g[median], T)
        seen = alpha >= self.min_alpha
        cls[~seen] = NO_CLASS
        exact = np.where(seen & (depth > 0), depth, np.inf).reshape(K.height, K.width)
        rng = self._rng(frame_index)
        noisy = self.noise.apply(exact, np.ones_like(exact), rng)
        return Frame(rgb=(np.clip(rgb, 0, 1) * 255).round().astype(np.uint8),
                     depth=noisy.astype(np.float32), class_id=cls.reshape(K.height, K.width),
                     depth_exact=exact.astype(np.float32), T_world_camera=T, intrinsics=K)

    def _camera_z(self, g, T):
        return (self.gmap.means[g] - T[:3, 3]) @ T[:3, 2]

    def _per_pixel(self, px, w, median: bool):
        """Indices into the pairs (sorted by pixel, then front to back): each pixel's heaviest
        pair, and with ``median`` its first pair at which the accumulated weight reaches
        ``min_alpha`` (pixels that never reach it have none; None without ``median``)."""
        start = np.r_[0, np.flatnonzero(px[1:] != px[:-1]) + 1]
        size = np.diff(np.r_[start, len(px)])
        seg_max = np.repeat(np.maximum.reduceat(w, start), size)
        top = np.flatnonzero(w == seg_max)
        heavy = top[np.r_[True, px[top][1:] != px[top][:-1]]]
        if not median:
            return heavy, None
        cum = np.cumsum(w)
        hit = np.flatnonzero(cum - np.repeat(cum[start] - w[start], size) >= self.min_alpha)
        median = hit[np.r_[True, px[hit][1:] != px[hit][:-1]]] if len(hit) else hit
        return heavy, median
