"""Data: the synthetic world and loaders for the real datasets' own layouts.

All loaders return :class:`jpanocal.data.io.Panorama` records.
"""

from jpanocal.data.io import Panorama, batched

__all__ = ["Panorama", "batched"]
