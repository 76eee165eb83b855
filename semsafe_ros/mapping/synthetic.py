"""Analytic RGB-D views of box scenes with known geometry and classes (for tests and demos).

A scene is a room (the inside of an axis-aligned box) holding axis-aligned or
yawed boxes, each with a class id and a colour. :func:`render_view` ray-casts
it exactly (slab method, vectorised over pixels) and returns the z-depth in
metres, an RGB image and the per-pixel class id, as a real sensor plus a
perfect segmenter would see them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Sequence, Tuple

import numpy as np


@dataclass
class Box:
    center: Sequence[float]
    size: Sequence[float]
    class_id: int = 0
    color: Tuple[float, float, float] = (0.6, 0.6, 0.6)
    yaw: float = 0.0  # rotation about world z [rad]

    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class BoxScene:
    room: Box                      # rays hit the inside of this box
    boxes: List[Box] = field(default_factory=list)

    def contains(self, points: np.ndarray, tol: float = 1e-6) -> np.ndarray:
        """Class id of the box holding each point (room class where none), (N,); ``tol``
        grows the boxes (points measured on a face with quantised depth lie just outside)."""
        out = np.full(len(points), self.room.class_id, np.int32)
        for b in self.boxes:
            local = (points - np.asarray(b.center)) @ b.rotation()
            inside = (np.abs(local) <= 0.5 * np.asarray(b.size) + tol).all(axis=1)
            out[inside] = b.class_id
        return out


def _slab(origin, dirs, box: Box):
    """Entry and exit ray parameters of each ray with a (yawed) box; NaN-free, inf if missed."""
    R = box.rotation()
    o = (origin - np.asarray(box.center)) @ R
    d = dirs @ R
    half = 0.5 * np.asarray(box.size, dtype=np.float64)
    with np.errstate(divide='ignore', invalid='ignore'):
        inv = 1.0 / d
        t1, t2 = (-half - o) * inv, (half - o) * inv
    tmin = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf).max(axis=1)
    tmax = np.nan_to_num(np.maximum(t1, t2), nan=np.inf).min(axis=1)
    return tmin, tmax


def render_view(scene: BoxScene, camera, cam_to_world):
    """(depth (H,W) float32 m, rgb (H,W,3) uint8, class_id (H,W) int32) of a view."""
    T = np.asarray(cam_to_world, dtype=np.float64)
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    rays_c = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy,
                       np.ones_like(u, dtype=np.float64)], -1).reshape(-1, 3)
    dirs = rays_c @ T[:3, :3].T          # z-depth parameterisation: t is the camera-frame depth
    origin = T[:3, 3]
    _, t_room = _slab(origin, dirs, scene.room)
    depth = t_room.copy()
    cls = np.full(len(dirs), scene.room.class_id, np.int32)
    col = np.tile(np.asarray(scene.room.color, dtype=np.float64), (len(dirs), 1))
    for b in scene.boxes:
        tin, tout = _slab(origin, dirs, b)
        hit = (tin <= tout) & (tin > 1e-6) & (tin < depth)
        depth[hit] = tin[hit]
        cls[hit] = b.class_id
        col[hit] = b.color
    # A checker on the room's walls gives the colour channel texture.
    p = origin + dirs * depth[:, None]
    checker = (np.floor(p / 0.25).sum(axis=1) % 2 == 0) & (cls == scene.room.class_id)
    col[checker] *= 0.7
    H, W = camera.height, camera.width
    rgb = (np.clip(col, 0, 1) * 255).astype(np.uint8).reshape(H, W, 3)
    return depth.reshape(H, W).astype(np.float32), rgb, cls.reshape(H, W)


def living_room(seed: int = 0) -> BoxScene:
    """A 5 x 4 x 2.6 m room (class 'wall' = 1) with furniture, a person and a glass panel."""
    return BoxScene(room=Box((2.5, 2.0, 1.3), (5.0, 4.0, 2.6), class_id=1, color=(0.8, 0.8, 0.75)),
                    boxes=[Box((1.2, 1.0, 0.4), (0.8, 0.6, 0.8), 2, (0.6, 0.3, 0.2)),
                           Box((3.6, 2.8, 0.9), (0.4, 0.4, 1.8), 3, (0.9, 0.6, 0.5), yaw=0.4),
                           Box((2.5, 3.6, 1.0), (1.2, 0.05, 1.2), 4, (0.5, 0.7, 0.9))])
