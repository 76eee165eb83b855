"""Trajectory-relevant active perception (paper eq. 10-13, DESIGN.md section 4).

The mask of Gaussians near the nominal path, the information utility
I = tr(H H_prior^-1) a view from the robot camera would bring them, the
perception barrier h_p = I - I_c and its gradient w.r.t. the robot pose: the
inputs of the CBF-QP's perception row.
"""
from .mask import MaskParams, TrajectoryMask, masked_indices, resample_path, straight_path  # noqa: F401
from .pose import CameraMount, camera_pose_jacobian, camera_to_world, camera_to_world_torch  # noqa: F401
from .utility import (PerceptionParams, PerceptionUtility, PerceptionValue,  # noqa: F401
                      default_camera, prior_information)
