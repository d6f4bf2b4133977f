"""Depth networks: the Pano3D UNet (``unet``), torch weight import/export
(``torch_import``, needs the ``torch`` extra), orbax checkpoints (``checkpoint``)
and bundled pretrained models (``load_pretrained`` / ``save_pretrained``)."""

from jpanocal.models.pretrained import (
    batch_stats_sizes,
    load_batch_stats,
    load_pretrained,
    save_pretrained,
)
from jpanocal.models.unet import PRESETS, UNet, create_model, init_variables

__all__ = [
    "PRESETS",
    "UNet",
    "batch_stats_sizes",
    "create_model",
    "init_variables",
    "load_batch_stats",
    "load_pretrained",
    "save_pretrained",
]
