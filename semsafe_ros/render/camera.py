"""Pinhole camera model and camera poses shared by rendering, mapping and perception.

Conventions (as in the ICL / Open3D data): the optical frame has x right, y down,
z forward; pixel (u, v) has its centre at integer coordinates, so a 640x480
PrimeSense camera has cx = 319.5, cy = 239.5. Poses are camera-to-world 4x4
matrices.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class PinholeCamera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ValueError(f'camera intrinsics must be finite, got {vals}')
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f'camera focal lengths must be > 0, got fx={self.fx}, fy={self.fy}')
        if int(self.width) != self.width or int(self.height) != self.height \
                or self.width < 1 or self.height < 1:
            raise ValueError(f'camera size must be positive integers, got {self.width}x{self.height}')
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in vals)
        self.width, self.height = int(self.width), int(self.height)

    @classmethod
    def from_intrinsics_string(cls, s: str, width: int, height: int) -> 'PinholeCamera':
        """'fx,fy,cx,cy' (as on the command line) plus the image size."""
        parts = [p for p in str(s).replace(' ', '').split(',') if p]
        if len(parts) != 4:
            raise ValueError(f"intrinsics must be 'fx,fy,cx,cy' (4 numbers), got {s!r}")
        try:
            fx, fy, cx, cy = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"intrinsics must be 'fx,fy,cx,cy' (4 numbers), got {s!r}") from None
        return cls(fx, fy, cx, cy, width, height)

    @classmethod
    def primesense(cls, width: int = 640, height: int = 480) -> 'PinholeCamera':
        """Open3D's PrimeSenseDefault (the intrinsics of data/icl_livingroom1), at any size."""
        return cls(525.0, 525.0, 319.5, 239.5, 640, 480).scaled(width, height)

    def scaled(self, width: int, height: int) -> 'PinholeCamera':
        """The same field of view at another resolution (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                             (self.cy + 0.5) * sy - 0.5, width, height)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def num_pixels(self) -> int:
        return self.width * self.height

    def fov(self):
        """(horizontal, vertical) field of view in radians."""
        return (2 * math.atan2(self.width / 2, self.fx), 2 * math.atan2(self.height / 2, self.fy))

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth [m] -> (H, W, 3) points in the camera frame (z = depth)."""
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != (self.height, self.width):
            raise ValueError(f'depth is {depth.shape}, camera is {self.height}x{self.width}')
        v, u = np.mgrid[0:self.height, 0:self.width]
        return np.stack([(u - self.cx) / self.fx * depth, (v - self.cy) / self.fy * depth, depth],
                        axis=-1)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (optical frame) at ``eye`` looking at ``target``; ``up`` is the
    world direction that appears up in the image."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    if np.linalg.norm(z) < 1e-12:
        raise ValueError('look_at: eye and target coincide')
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # image right; image down is then z x right
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def parse_pose(s: str) -> np.ndarray:
    """A pose from the command line: a text file with a 4x4 matrix (or 12 numbers, 3x4), or
    16 / 12 comma-separated numbers (row-major), or 'x,y,z,qw,qx,qy,qz' (7 numbers)."""
    import os
    text = open(s).read() if os.path.isfile(s) else s
    try:
        vals = [float(v) for v in text.replace(',', ' ').split()]
    except ValueError:
        raise ValueError(f'pose {s!r}: expected a file with a 4x4 matrix or 16/12/7 numbers') from None
    if len(vals) in (16, 12):
        T = np.eye(4)
        T[:len(vals) // 4] = np.reshape(vals, (-1, 4))
    elif len(vals) == 7:
        from semsafe_ros.map.gaussians import quat_to_rotmat
        q = np.asarray(vals[3:])
        if np.linalg.norm(q) < 1e-12:
            raise ValueError(f'pose {s!r}: zero quaternion')
        T = np.eye(4)
        T[:3, :3] = quat_to_rotmat((q / np.linalg.norm(q))[None])[0]
        T[:3, 3] = vals[:3]
    else:
        raise ValueError(f'pose {s!r}: expected 16, 12 or 7 numbers, got {len(vals)}')
    return check_pose(T)


def check_pose(T) -> np.ndarray:
    """Validate a camera-to-world 4x4 (finite, rotation part orthonormal); returns float64."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f'pose must be 4x4, got shape {T.shape}')
    if not np.isfinite(T).all():
        raise ValueError('pose has non-finite entries')
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError('pose rotation is not a proper rotation matrix')
    return T
