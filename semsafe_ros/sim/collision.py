"""Ground-truth collision checking, independent of the controller's map and barrier.

The robot body is a union of balls in the base frame (:class:`RobotBody`:
one ball for the point-mass models, a row of balls covering the footprint of
a car). Two ground truths:

- :class:`MeshCollision`: exact distance from each ball centre to the scene
  mesh (Open3D ``RaycastingScene.compute_distance``), minus the ball radius;
  a centre inside an object counts as penetration. The floor is excluded by
  default (a ground robot rolls on it).
- :class:`SplatCollision`: exact distance from each ball centre to every
  Gaussian's ``k_sigma`` ellipsoid (semi-axes ``k_sigma * scale``), for
  Gaussians with opacity >= ``opacity_min``, at the splat's full resolution
  (the SAFER-Splat ground truth). A spatial prefilter (k-d trees over the
  means, one per extent bin) keeps this exact but cheap.

``clearance < 0`` means a collision. Distances beyond ``horizon`` are only
reported as ">= horizon" (the value returned is then a number >= horizon).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import numpy as np

from semsafe_ros.map import GaussianMap

from .scenes import Scene, TriMesh


@dataclass
class RobotBody:
    """Balls ``(K, 4)`` = x, y, z, radius in the base frame."""

    balls: np.ndarray

    def __post_init__(self):
        self.balls = np.asarray(self.balls, dtype=np.float64).reshape(-1, 4)
        if self.balls.shape[0] == 0 or (self.balls[:, 3] < 0).any():
            raise ValueError('RobotBody needs at least one ball with radius >= 0')

    @classmethod
    def ball(cls, radius: float, height: float = 0.0) -> 'RobotBody':
        return cls([[0.0, 0.0, height, radius]])

    @classmethod
    def footprint(cls, length: float, width: float, height: float, rear_overhang: float = 0.0,
                  n: Optional[int] = None) -> 'RobotBody':
        """Balls covering a ``length x width`` rectangle whose rear edge is
        ``rear_overhang`` behind the base origin (the rear axle for a car)."""
        n = n or max(1, int(math.ceil(length / width)))
        step = length / n
        r = math.hypot(0.5 * width, 0.5 * step)
        xs = -rear_overhang + step * (np.arange(n) + 0.5)
        return cls(np.column_stack([xs, np.zeros(n), np.full(n, height), np.full(n, r)]))

    def centres(self, T_world_base: np.ndarray) -> np.ndarray:
        T = np.asarray(T_world_base, dtype=np.float64)
        return self.balls[:, :3] @ T[:3, :3].T + T[:3, 3]

    @property
    def radii(self) -> np.ndarray:
        return self.balls[:, 3]


@dataclass
class Contact:
    clearance: float              # min over balls of (distance - radius); < 0 = collision
    collided: bool
    class_id: int = -1            # class of the nearest obstacle (-1 unknown)


class MeshCollision:
    """Distances from points to the scene mesh (minus excluded objects, the floor by default)."""

    def __init__(self, scene: Scene, exclude_labels: Sequence[str] = ('floor',)):
        import open3d as o3d
        self._o3c = o3d.core
        mesh: TriMesh = scene.mesh
        if mesh is None:
            raise ValueError(f'scene {scene.kind!r} has no mesh; use SplatCollision')
        # By object label, not class: the class table may file the floor under "wall".
        excl = [k for k, o in enumerate(scene.objects) if o.label in set(exclude_labels)]
        keep = ~np.isin(mesh.object_id, excl)
        self.mesh = mesh.select(keep)
        self.class_names = scene.class_names
        self.objects = [o for o in scene.objects if o.label not in set(exclude_labels)]
        self._scene = self._raycasting(self.mesh, o3d)
        self._by_class: Dict[int, object] = {}

    @staticmethod
    def _raycasting(mesh: TriMesh, o3d):
        s = o3d.t.geometry.RaycastingScene()
        if len(mesh):
            s.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                            o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        return s

    def _inside(self, pts: np.ndarray) -> np.ndarray:
        inside = np.zeros(len(pts), dtype=bool)
        for o in self.objects:
            zin = np.abs(pts[:, 2] - o.center[2]) <= 0.5 * o.size[2]
            inside |= zin & o.footprint_contains(pts[:, :2])
        return inside

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Unsigned distance to the nearest obstacle surface, 0 inside an object."""
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        if len(self.mesh) == 0:
            return np.full(len(pts), np.inf)
        d = self._scene.compute_distance(self._o3c.Tensor(pts.astype(np.float32))).numpy()
        d = d.astype(np.float64)
        d[self._inside(pts)] = 0.0
        return d

    def nearest_class(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        if len(self.mesh) == 0:
            return np.full(len(pts), -1)
        r = self._scene.compute_closest_points(self._o3c.Tensor(pts.astype(np.float32)))
        return self.mesh.class_id[r['primitive_ids'].numpy().astype(np.int64)]

    def distance_by_class(self, pts: np.ndarray) -> Dict[str, np.ndarray]:
        """``{class name: distance (K,)}`` for every class present in the mesh."""
        import open3d as o3d
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        out = {}
        for cid in np.unique(self.mesh.class_id):
            if cid not in self._by_class:
                self._by_class[cid] = self._raycasting(self.mesh.select(self.mesh.class_id == cid), o3d)
            d = self._by_class[cid].compute_distance(o3d.core.Tensor(pts.astype(np.float32)))
            out[self.class_names[cid]] = d.numpy().astype(np.float64)
        return out

    def check(self, body: RobotBody, T_world_base: np.ndarray) -> Contact:
        c = body.centres(T_world_base)
        clear = self.distance(c) - body.radii
        k = int(np.argmin(clear))
        return Contact(float(clear[k]), bool(clear[k] < 0.0), int(self.nearest_class(c[k:k + 1])[0]))


def point_ellipsoid_distance(y: np.ndarray, a: np.ndarray, iters: int = 60) -> np.ndarray:
    """Euclidean distance from points ``y`` (K, 3), in each ellipsoid's principal
    frame, to the ellipsoids with semi-axes ``a`` (K, 3); 0 inside.

    Solves ``sum_j (a_j y_j / (t + a_j^2))^2 = 1`` for t >= 0 by Newton from
    t = 0: the left side is convex and decreasing in t, so the iterates rise
    monotonically to the root and never overshoot.
    """
    y = np.abs(np.asarray(y, dtype=np.float64))
    a = np.maximum(np.asarray(a, dtype=np.float64), 1e-9)
    a2 = a * a
    inside = np.sum((y / a) ** 2, axis=1) <= 1.0
    t = np.zeros(len(y))
    ay = a * y
    for _ in range(iters):
        q = ay / (t[:, None] + a2)
        F = np.sum(q * q, axis=1) - 1.0
        dF = -2.0 * np.sum(q * q / (t[:, None] + a2), axis=1)
        step = np.where(F > 1e-14, -F / np.minimum(dF, -1e-300), 0.0)
        t = t + step
        if np.all(np.abs(step) <= 1e-12 * (1.0 + t)):
            break
    x = a2 * y / (t[:, None] + a2)
    d = np.linalg.norm(y - x, axis=1)
    d[inside] = 0.0
    return d


class SplatCollision:
    """Exact distances to the Gaussians' ``k_sigma`` ellipsoids (full resolution)."""

    def __init__(self, gmap: GaussianMap, opacity_min: float = 0.1, k_sigma: float = 1.0,
                 n_bins: int = 6):
        from scipy.spatial import cKDTree
        if not k_sigma > 0:
            raise ValueError(f'k_sigma must be > 0, got {k_sigma}')
        keep = gmap.opacity_mask(opacity_min) if len(gmap) else np.zeros(0, bool)
        self.means = gmap.means[keep]
        self.R = gmap.rotations[keep]
        self.axes = k_sigma * gmap.scales[keep]
        self.class_id = (gmap.class_id[keep] if gmap.class_id is not None
                         else np.full(int(keep.sum()), -1, np.int32))
        self.k_sigma, self.opacity_min = k_sigma, opacity_min
        ext = self.axes.max(axis=1) if len(self.means) else np.zeros(0)
        self.extent = ext
        # Extent bins (quantiles) so one huge Gaussian does not widen every query.
        self._bins = []
        if len(ext):
            edges = np.unique(np.quantile(ext, np.linspace(0, 1, n_bins + 1)))
            which = np.clip(np.searchsorted(edges, ext, side='right') - 1, 0, max(len(edges) - 2, 0))
            for b in np.unique(which):
                idx = np.flatnonzero(which == b)
                self._bins.append((cKDTree(self.means[idx]), idx, float(ext[idx].max())))

    def __len__(self):
        return len(self.means)

    def _exact(self, p: np.ndarray, idx: np.ndarray) -> np.ndarray:
        y = np.einsum('kji,kj->ki', self.R[idx], p - self.means[idx])  # R^T (p - mu)
        return point_ellipsoid_distance(y, self.axes[idx])

    def nearest(self, p: np.ndarray, horizon: float = 2.0):
        """(distance, index) of the nearest ellipsoid to point p; distance >= horizon
        (and index -1) when nothing is nearer than ``horizon``."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        if not np.isfinite(p).all():
            raise ValueError('collision query at a non-finite position')
        if not self._bins:
            return math.inf, -1
        # Upper bound from a few nearest means per bin, then every candidate within it.
        seeds = []
        for tree, idx, _ in self._bins:
            _, j = tree.query(p, k=min(4, len(idx)))
            seeds.append(idx[np.atleast_1d(j)])
        seeds = np.concatenate(seeds)
        d_seed = self._exact(p, seeds)
        best = min(float(d_seed.min()), horizon)
        cand = [seeds]
        for tree, idx, e in self._bins:
            j = tree.query_ball_point(p, best + e)
            if j:
                cand.append(idx[np.asarray(j)])
        cand = np.unique(np.concatenate(cand))
        lower = np.linalg.norm(self.means[cand] - p, axis=1) - self.extent[cand]
        cand = cand[lower <= best]
        if len(cand) == 0:
            return max(best, horizon), -1
        d = self._exact(p, cand)
        k = int(np.argmin(d))
        if d[k] >= horizon:
            return float(d[k]), -1
        return float(d[k]), int(cand[k])

    def distance(self, pts: np.ndarray, horizon: float = 2.0) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        return np.array([self.nearest(p, horizon)[0] for p in pts])

    def check(self, body: RobotBody, T_world_base: np.ndarray, horizon: float = 2.0) -> Contact:
        best = Contact(math.inf, False, -1)
        for c, r in zip(body.centres(T_world_base), body.radii):
            d, i = self.nearest(c, horizon)
            if d - r < best.clearance:
                best = Contact(float(d - r), bool(d - r < 0.0),
                               int(self.class_id[i]) if i >= 0 else -1)
        return best
