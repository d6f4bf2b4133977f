"""The one validity rule for ground-truth depth, used by every reader and loader.

A depth pixel (metres, Euclidean ray length) is **valid** when it is finite and

    0 < depth  and  min_depth <= depth <= max_depth.

Everything else is invalid and becomes 0 (DESIGN.md §3: "0 means invalid"): NaN and ±Inf
(3D60's and Pano3D's holes are ``inf``), negative values, zeros, and values beyond
``max_depth``, such as the 1e10 or 1e30 hole codes some tools write. The defaults:

* ``MIN_DEPTH = 0`` m: only ``depth > 0`` is required;
* ``MAX_DEPTH = 1000`` m: far beyond any indoor scan (Stanford2D3D's 16-bit format
  stops at 128 m, a millimetre PNG at 65.5 m) and far below every hole code seen.

This range decides which pixels are *ground truth*. It is not the metric clamp:
:func:`jpanocal.metrics.depth_metrics` still floors both maps at 0.1 m and caps gt at
10 m on the valid pixels, as the original does (a 15 m hallway pixel is scored as 10 m,
not dropped). ``--max-depth 10`` drops such pixels instead.

A panorama whose depth keeps no valid pixel has no ground truth:
:meth:`jpanocal.data.io.FileDataset.load` warns once per file and returns it with
``depth=None``, so its metrics are left out of every mean (never a NaN mean).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["MAX_DEPTH", "MIN_DEPTH", "check_depth_range", "clean_depth", "valid_depth"]

#: Default lower bound of valid depth (metres); depth must also be > 0.
MIN_DEPTH = 0.0
#: Default upper bound of valid depth (metres); larger values are hole codes.
MAX_DEPTH = 1000.0
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_depth_range(min_depth: float, max_depth: float) -> tuple[float, float]:
    """``(min_depth, max_depth)`` as floats, or a one-line ``ValueError`` naming the flag."""
    for name, val in (("--min-depth", min_depth), ("--max-depth", max_depth)):
        if isinstance(val, bool) or not isinstance(val, int | float | np.floating | np.integer):
            raise ValueError(f"expected {name} to be a number of metres, got {val!r}")
        if not math.isfinite(val) or val < 0:
            raise ValueError(f"expected {name} to be finite and >= 0 metres, got {val!r}")
    if not min_depth < max_depth:
        raise ValueError(
            f"expected --min-depth < --max-depth, got {min_depth!r} and {max_depth!r} metres"
        )
    return float(min_depth), float(max_depth)


def valid_depth(
    depth: np.ndarray, *, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH
) -> np.ndarray:
    """The validity mask (bool, depth's shape) of the rule above."""
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0) & (d >= min_depth) & (d <= max_depth)
        # Depth is float32 throughout (DESIGN.md §3): a value that float32 cannot hold
        # would become inf on the cast, so it is invalid whatever max_depth says.
        return ok & (d <= _FLOAT32_MAX)


def clean_depth(
    depth: np.ndarray, *, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH
) -> np.ndarray:
    """``depth`` as float32 metres with every invalid pixel set to 0.

    The mask is taken on the float64 values before the float32 cast, so that a finite
    float64 beyond float32's range (1e300) is dropped, not turned into ``inf``.
    """
    d = np.asarray(depth, np.float64)
    return np.where(valid_depth(d, min_depth=min_depth, max_depth=max_depth), d, 0.0).astype(
        np.float32
    )
