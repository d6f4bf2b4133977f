"""jpanocal: test-time calibration of panoramic depth estimation in JAX/Flax.

Implements Kim, Lee and Kim, "Calibrating Panoramic Depth Estimation for Practical
Localization and Mapping" (ICCV 2023). See DESIGN.md (docs/) for the module map.
"""

from jpanocal import equirect, poses
from jpanocal.equirect import backproject, project, ray_directions, sample
from jpanocal.poses import rotation_from_ypr, sample_pose, transform

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "backproject",
    "equirect",
    "poses",
    "project",
    "ray_directions",
    "rotation_from_ypr",
    "sample",
    "sample_pose",
    "transform",
]
