"""Panorama synthesis for augmentation, and the photometric domain shifts.

Two independent parts live here:

1. the paper's augmentation A(I, D̂) (Eq. 7), built on ``warp`` and ``stretch``;
2. the photometric domain shifts of the supplement (low light, white balance,
   gamma, speckle/Gaussian/salt-and-pepper noise), pure functions of an image and
   a key, applicable to synthetic and real panoramas alike.
"""

from __future__ import annotations

# ----------------------------------------------------------------------------
# Part 1: the paper's augmentation A(I, D̂)
# ----------------------------------------------------------------------------


# ----------------------------------------------------------------------------
# Part 2: photometric domain shifts
# ----------------------------------------------------------------------------
