"""Differentiable RGB-D splat rendering, visibility and Fisher information (DESIGN.md section 4).

The single implementation used by mapping (H_i accumulation), labelling (depth-tested
visibility) and active perception (information utility and its pose gradient).
"""
from .camera import PinholeCamera, check_pose, look_at, parse_pose  # noqa: F401
from .splat import (PixelContributions, RenderResult, default_device, map_tensors,  # noqa: F401
                    pixel_contributions, render, render_map)
