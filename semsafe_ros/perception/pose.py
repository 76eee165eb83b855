"""Robot pose (x, y, z, yaw) -> camera pose (4x4 camera-to-world, optical frame).

Frames (REP 103/105): world z up; robot base x forward, y left, z up, with
pose (x, y, z, yaw) = translation and rotation about world z. The camera is
fixed to the base ("a fixed camera turns with the robot"); its optical frame is
x right, y down, z forward, the renderer's convention. The default mount looks
straight along the robot heading: optical z = base x, optical x = -base y,
optical y = -base z. ``tilt`` pitches it down (positive = looking down), and
``translation`` places it on the robot (base frame).

The torch version is differentiable w.r.t. the pose, which is how the
perception gradient reaches (x, y, z, yaw).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

# Rotation base -> optical of a forward-looking camera: columns are the optical
# axes expressed in the base frame.
FORWARD_OPTICAL = np.array([[0.0, 0.0, 1.0],
                            [-1.0, 0.0, 0.0],
                            [0.0, -1.0, 0.0]])


@dataclass
class CameraMount:
    """Camera-to-base extrinsic: where the camera sits on the robot and how it is tilted."""

    translation: Sequence[float] = (0.0, 0.0, 0.0)  # [m] optical centre in the base frame
    tilt: float = 0.0                               # [rad] pitch down about base y
    matrix: Optional[np.ndarray] = None             # full 4x4 base_T_camera; overrides the above

    def base_to_camera(self) -> np.ndarray:
        """4x4 transform taking camera (optical) coordinates to base coordinates."""
        if self.matrix is not None:
            T = np.asarray(self.matrix, dtype=np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise ValueError('CameraMount.matrix must be a finite 4x4 transform')
            R = T[:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise ValueError('CameraMount.matrix rotation is not a proper rotation')
            return T
        t = np.asarray(self.translation, dtype=np.float64).reshape(3)
        c, s = np.cos(self.tilt), np.sin(self.tilt)
        pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about base y: +tilt looks down
        T = np.eye(4)
        T[:3, :3] = pitch @ FORWARD_OPTICAL
        T[:3, 3] = t
        return T


def as_pose(pose) -> np.ndarray:
    """(x, y, z, yaw) as a finite float array of 4."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (4,) or not np.isfinite(p).all():
        raise ValueError(f'robot pose must be 4 finite numbers (x, y, z, yaw), got {pose!r}')
    return p


def world_to_base(pose) -> np.ndarray:
    """4x4 base-to-world transform of the robot pose (x, y, z, yaw)."""
    x, y, z, yaw = as_pose(pose)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = (x, y, z)
    return T


def camera_to_world(pose, mount: CameraMount = CameraMount()) -> np.ndarray:
    """4x4 camera (optical) -> world transform for a robot at ``pose``."""
    return world_to_base(pose) @ mount.base_to_camera()


def camera_to_world_torch(pose, mount: CameraMount = CameraMount()):
    """Differentiable 4x4 camera -> world transform; ``pose`` a torch (4,) tensor."""
    import torch
    T_bc = torch.as_tensor(mount.base_to_camera(), dtype=pose.dtype, device=pose.device)
    c, s = torch.cos(pose[3]), torch.sin(pose[3])
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    T_wb = torch.stack([
        torch.stack([c, -s, zero, pose[0]]),
        torch.stack([s, c, zero, pose[1]]),
        torch.stack([zero, zero, one, pose[2]]),
        torch.stack([zero, zero, zero, one]),
    ])
    return T_wb @ T_bc


def camera_pose_jacobian(pose, mount: CameraMount = CameraMount()) -> np.ndarray:
    """d(cam_to_world)/d(x, y, z, yaw) as a (4, 4, 4) array (last axis = pose component).

    Chains a gradient w.r.t. the 4x4 camera pose (what a renderer returns) to
    the robot pose: grad_pose[k] = sum(G * J[..., k]).
    """
    x, y, z, yaw = as_pose(pose)
    T_bc = mount.base_to_camera()
    J = np.zeros((4, 4, 4))
    for k in range(3):
        d = np.zeros((4, 4))
        d[k, 3] = 1.0
        J[..., k] = d @ T_bc
    c, s = np.cos(yaw), np.sin(yaw)
    dR = np.zeros((4, 4))
    dR[:2, :2] = [[-s, -c], [c, -s]]
    J[..., 3] = dR @ T_bc
    return J
