"""Independent float64 NumPy/SciPy references for the tests.

Nothing here imports jpanocal: each oracle re-derives the frame of DESIGN.md §3
from scratch, so a bug in ``jpanocal.equirect`` cannot hide in its own reference.
"""

from __future__ import annotations

import numpy as np


def rays(h: int, w: int) -> np.ndarray:
    """Unit rays ``(h, w, 3)`` float64: e = π/2 − π(r+.5)/h, a = π − 2π(c+.5)/w."""
    r = np.arange(h, dtype=np.float64) + 0.5
    c = np.arange(w, dtype=np.float64) + 0.5
    e = np.pi / 2 - np.pi * r / h
    a = np.pi - 2 * np.pi * c / w
    e, a = np.meshgrid(e, a, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)


def box_depth(dirs: np.ndarray, lo, hi, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Distance from ``origin`` (inside the box) to the walls of the box ``[lo, hi]`` along ``dirs``.

    Ray–box (slab) intersection from the inside: the exit distance is the smallest
    positive ``(bound − o) / d`` over the three axes.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    o = np.asarray(origin, np.float64)
    d = np.asarray(dirs, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(d > 0, (hi - o) / d, np.inf)
        t_lo = np.where(d < 0, (lo - o) / d, np.inf)
    return np.minimum(t_hi, t_lo).min(axis=-1)
