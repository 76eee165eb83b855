"""The attributed Gaussian map (ground floor: every other module builds on it)."""
from .gaussians import GaussianMap, PositionUncertainty, UNLABELLED  # noqa: F401
from .ply import PlyError, read_ply, write_ply  # noqa: F401
