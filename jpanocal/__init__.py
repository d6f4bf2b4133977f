"""jpanocal: test-time calibration of panoramic depth estimation in JAX/Flax.

Implements Kim, Lee and Kim, "Calibrating Panoramic Depth Estimation for Practical
Localization and Mapping" (ICCV 2023). See DESIGN.md (docs/) for the module map.

The names below load on first use (PEP 562), so that ``import jpanocal.cli`` does not
import jax: the ``jpanocal`` command installs its Ctrl-C handler before anything heavy
loads, and a Ctrl-C during start-up exits with one line too (issue 18).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# name -> (module, attribute or None for the module itself)
_LAZY: dict[str, tuple[str, str | None]] = {
    "equirect": ("jpanocal.equirect", None),
    "poses": ("jpanocal.poses", None),
    "backproject": ("jpanocal.equirect", "backproject"),
    "project": ("jpanocal.equirect", "project"),
    "ray_directions": ("jpanocal.equirect", "ray_directions"),
    "sample": ("jpanocal.equirect", "sample"),
    "rotation_from_ypr": ("jpanocal.poses", "rotation_from_ypr"),
    "sample_pose": ("jpanocal.poses", "sample_pose"),
    "transform": ("jpanocal.poses", "transform"),
}

__all__ = ["__version__", *sorted(_LAZY)]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'jpanocal' has no attribute {name!r}")
    module, attr = _LAZY[name]
    value = importlib.import_module(module)
    if attr is not None:
        value = getattr(value, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
