"""Online RGB-D Gaussian mapping and semantic labelling (issue 5).

- :mod:`.frames`: recorded sequences (colour, depth, poses in three formats).
- :mod:`.fusion`: :class:`GaussianFusion`, incremental fusion with free space,
  voxel budget, prior maps and per-Gaussian information ``H_i``.
- :mod:`.semantics`: class table (kappa), box and label-image labelling.
- :mod:`.evaluation`: TSDF accuracy, naive baseline, held-out rendered depth.
"""
from .fusion import FrameStats, FusionParams, GaussianFusion  # noqa: F401
