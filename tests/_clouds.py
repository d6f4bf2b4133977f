"""The source/target cloud pair that the loss tests share.

``moved_pair(rng)``: 300 source points in a 4 m cube, the pose ``R, T`` (yaw 0.3, pitch
0.1) and the target, the moved source with 5 cm noise, and a target mask keeping about
80 % of it. The draws come from ``rng`` in this order, so a test module that goes on
drawing from it gets the same numbers as before.
"""

from __future__ import annotations

import numpy as np

from jpanocal import poses


def moved_pair(rng: np.random.Generator, n: int = 300):
    """``(src, R, T, tgt, tmask)``, float32 clouds and a boolean mask."""
    src = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
    R = np.asarray(poses.rotation_from_ypr(0.3, pitch=0.1, roll=0.0))
    T = np.asarray([0.1, 0.2, -0.1], np.float32)
    tgt = (src @ R.T + T + rng.normal(0, 0.05, src.shape)).astype(np.float32)
    tmask = rng.uniform(size=n) > 0.2
    return src, R, T, tgt, tmask
