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


def box_entry_depth(dirs: np.ndarray, lo, hi, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Entry distance into the box ``[lo, hi]`` (origin outside) along ``dirs``; ``inf`` if missed.

    Slab method: the ray is inside every slab for ``t`` in ``[max t_near, min t_far]``.
    """
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    o = np.asarray(origin, np.float64)
    d = np.asarray(dirs, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def zbuffer_depth(points: np.ndarray, h: int, w: int) -> np.ndarray:
    """Brute-force z-buffer of camera-frame ``points (n, 3)``: per pixel the nearest range.

    A loop over points, nearest pixel centre (e = π/2 − π(r+.5)/h, a = π − 2π(c+.5)/w),
    rows clamped, columns wrapped; 0 where no point lands.
    """
    depth = np.zeros((h, w))
    best = np.full((h, w), np.inf)
    for p in np.asarray(points, np.float64):
        rng = float(np.linalg.norm(p))
        if rng <= 0:
            continue
        e = np.arctan2(p[2], np.hypot(p[0], p[1]))
        a = np.arctan2(p[1], p[0])
        r = int(np.clip(np.rint((np.pi / 2 - e) * h / np.pi - 0.5), 0, h - 1))
        c = int(np.mod(np.rint((np.pi - a) * w / (2 * np.pi) - 0.5), w))
        if rng < best[r, c]:
            best[r, c] = rng
            depth[r, c] = rng
    return depth
