"""Reading recorded RGB-D sequences: images, depth and camera-to-world poses.

Depth comes in as uint16 (scaled, e.g. millimetres with ``depth_scale=1000``)
or float32 metres; every reader hands the mapper float32 metres with invalid
pixels (0, NaN, inf, outside ``[min_depth, max_depth]``) set to NaN.

Pose formats (all camera-to-world, optical frame x right, y down, z forward):

- ``open3d-log``: Open3D's ``.log`` trajectory, per frame a line ``i j k``
  then the 4x4 matrix on four lines.
- ``tum``: TUM RGB-D ``timestamp tx ty tz qx qy qz qw`` lines (``#`` comments).
  Frames are matched by timestamp when the image file names are timestamps
  (TUM layout), otherwise in order.
- ``matrix-per-frame``: one text file per frame holding a 4x4 (or 3x4)
  matrix, given as a glob (``'DIR/*.pose.txt'``), sorted by name.
"""
from __future__ import annotations

import glob
import os
from dataclasses import dataclass
from typing import Iterator, List, Optional, Sequence

import numpy as np

POSE_FORMATS = ('open3d-log', 'tum', 'matrix-per-frame')


@dataclass
class Frame:
    index: int                # position in the full sequence (before the stride)
    rgb: np.ndarray           # (H, W, 3) uint8
    depth: np.ndarray         # (H, W) float32 metres, NaN where invalid
    cam_to_world: np.ndarray  # (4, 4) float64


def expand_glob(pattern: str, what: str) -> List[str]:
    files = sorted(glob.glob(os.path.expanduser(pattern)))
    if not files:
        raise FileNotFoundError(f'no {what} files match {pattern!r}')
    return files


# ---- poses ---------------------------------------------------------------
def _check_poses(poses: np.ndarray, source: str) -> np.ndarray:
    if not np.isfinite(poses).all():
        raise ValueError(f'{source}: non-finite values in poses')
    R = poses[:, :3, :3]
    err = np.abs(np.einsum('nij,nkj->nik', R, R) - np.eye(3)).max(axis=(1, 2))
    if (err > 1e-3).any():
        k = int(np.argmax(err > 1e-3))
        raise ValueError(f'{source}: pose {k} has a rotation block that is not orthonormal '
                         f'(max |R R^T - I| = {err[k]:.3g})')
    return poses


def read_open3d_log(path: str) -> np.ndarray:
    """(N, 4, 4) camera-to-world matrices from an Open3D ``.log`` trajectory."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f'pose file {path!r} not found')
    with open(path) as f:
        lines = [ln.split() for ln in f if ln.strip()]
    if len(lines) % 5:
        raise ValueError(f'{path}: Open3D .log needs 5 lines per frame, got {len(lines)} lines')
    poses = []
    for b in range(0, len(lines), 5):
        try:
            m = np.array([[float(x) for x in row] for row in lines[b + 1:b + 5]])
        except ValueError as e:
            raise ValueError(f'{path}: frame block at line {b + 1}: {e}') from None
        if m.shape != (4, 4):
            raise ValueError(f'{path}: frame block at line {b + 1} is not a 4x4 matrix')
        poses.append(m)
    if not poses:
        raise ValueError(f'{path}: no poses')
    return _check_poses(np.array(poses), path)


def quat_xyzw_to_rotmat(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def read_tum(path: str):
    """(timestamps (N,), poses (N, 4, 4)) from a TUM trajectory file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f'pose file {path!r} not found')
    rows = []
    with open(path) as f:
        for k, ln in enumerate(f, 1):
            ln = ln.strip()
            if not ln or ln.startswith('#'):
                continue
            parts = ln.replace(',', ' ').split()
            if len(parts) != 8:
                raise ValueError(f'{path}:{k}: TUM line needs 8 numbers '
                                 '(timestamp tx ty tz qx qy qz qw), got {len(parts)}')
            rows.append([float(x) for x in parts])
    if not rows:
        raise ValueError(f'{path}: no poses')
    a = np.array(rows)
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, :3] = quat_xyzw_to_rotmat(a[:, 4:8])
    poses[:, :3, 3] = a[:, 1:4]
    return a[:, 0], _check_poses(poses, path)


def read_matrix_files(pattern: str) -> np.ndarray:
    """(N, 4, 4) from one text file per frame (4x4 or 3x4), sorted by name."""
    poses = []
    for p in expand_glob(pattern, 'pose'):
        try:
            m = np.loadtxt(p, dtype=np.float64, ndmin=2)
        except ValueError as e:
            raise ValueError(f'{p}: {e}') from None
        if m.shape == (3, 4):
            m = np.vstack([m, [0, 0, 0, 1]])
        if m.shape != (4, 4):
            raise ValueError(f'{p}: expected a 4x4 or 3x4 matrix, got shape {m.shape}')
        poses.append(m)
    return _check_poses(np.array(poses), pattern)


def _stem_timestamps(files: Sequence[str]) -> Optional[np.ndarray]:
    try:
        return np.array([float(os.path.splitext(os.path.basename(f))[0]) for f in files])
    except ValueError:
        return None


def read_poses(source: str, fmt: str, frame_files: Optional[Sequence[str]] = None) -> np.ndarray:
    """Camera-to-world poses, one per frame of ``frame_files`` when given."""
    if fmt not in POSE_FORMATS:
        raise ValueError(f'unknown pose format {fmt!r}; choose one of {", ".join(POSE_FORMATS)}')
    if fmt == 'open3d-log':
        return read_open3d_log(source)
    if fmt == 'matrix-per-frame':
        return read_matrix_files(source)
    stamps, poses = read_tum(source)
    ts = _stem_timestamps(frame_files) if frame_files is not None else None
    # TUM file names are timestamps (e.g. 1305031102.175304.png); small integers are frame numbers.
    if ts is not None and ts.max() > 1e5:
        order = np.argsort(stamps)
        stamps, poses = stamps[order], poses[order]
        j = np.clip(np.searchsorted(stamps, ts), 1, len(stamps) - 1)
        j = np.where(np.abs(stamps[j - 1] - ts) < np.abs(stamps[j] - ts), j - 1, j)
        gap = np.abs(stamps[j] - ts)
        if (gap > 0.05).any():
            raise ValueError(f'{source}: {int((gap > 0.05).sum())} frames have no pose within '
                             '50 ms of their timestamp')
        return poses[j]
    return poses


# ---- images ----------------------------------------------------------------
def depth_to_metres(depth: np.ndarray, depth_scale: float = 1000.0, min_depth: float = 0.1,
                    max_depth: float = 10.0) -> np.ndarray:
    """uint16 (divided by ``depth_scale``) or float metres -> float32 metres, NaN = invalid."""
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise ValueError(f'depth image must be (H, W), got shape {d.shape}')
    if d.dtype.kind in 'ui':
        if depth_scale <= 0:
            raise ValueError(f'depth_scale must be > 0, got {depth_scale}')
        m = d.astype(np.float32) / np.float32(depth_scale)
    elif d.dtype.kind == 'f':
        m = d.astype(np.float32, copy=True)
    else:
        raise ValueError(f'unsupported depth dtype {d.dtype}')
    with np.errstate(invalid='ignore'):
        bad = ~np.isfinite(m) | (m < min_depth) | (m > max_depth)
    m[bad] = np.nan
    return m


def load_image(path: str) -> np.ndarray:
    if path.endswith('.npy'):
        return np.load(path)
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im)


def load_rgb(path: str) -> np.ndarray:
    a = load_image(path)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] < 3:
        raise ValueError(f'{path}: colour image must be (H, W, 3), got shape {a.shape}')
    a = a[:, :, :3]
    if a.dtype != np.uint8:
        a = np.clip(a.astype(np.float64) * (255.0 if a.dtype.kind == 'f' and a.max() <= 1 else 1),
                    0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


class RGBDSequence:
    """A recorded RGB-D sequence: matched colour, depth and pose per frame.

    ``frames(stride, skip)`` yields :class:`Frame` objects lazily (one image
    pair in memory at a time); ``skip(index) -> bool`` leaves frames out
    (held-out evaluation).
    """

    def __init__(self, color: str, depth: str, poses: str, pose_format: str = 'open3d-log',
                 depth_scale: float = 1000.0, min_depth: float = 0.1, max_depth: float = 10.0):
        self.color_files = expand_glob(color, 'colour image')
        self.depth_files = expand_glob(depth, 'depth image')
        if len(self.color_files) != len(self.depth_files):
            raise ValueError(f'{len(self.color_files)} colour images but {len(self.depth_files)} '
                             'depth images')
        self.poses = read_poses(poses, pose_format, self.depth_files)
        if len(self.poses) < len(self.depth_files):
            raise ValueError(f'{len(self.depth_files)} frames but only {len(self.poses)} poses '
                             f'in {poses!r}')
        self.poses = self.poses[:len(self.depth_files)]
        self.depth_scale, self.min_depth, self.max_depth = depth_scale, min_depth, max_depth

    def __len__(self) -> int:
        return len(self.depth_files)

    def frame(self, i: int) -> Frame:
        rgb = load_rgb(self.color_files[i])
        depth = depth_to_metres(load_image(self.depth_files[i]), self.depth_scale,
                                self.min_depth, self.max_depth)
        if rgb.shape[:2] != depth.shape:
            raise ValueError(f'frame {i}: colour {rgb.shape[:2]} and depth {depth.shape} sizes '
                             'differ (they must be registered)')
        return Frame(i, rgb, depth, self.poses[i])

    def indices(self, stride: int = 1, skip=None) -> List[int]:
        if stride < 1:
            raise ValueError(f'stride must be >= 1, got {stride}')
        return [i for i in range(0, len(self), stride) if skip is None or not skip(i)]

    def frames(self, stride: int = 1, skip=None) -> Iterator[Frame]:
        for i in self.indices(stride, skip):
            yield self.frame(i)
