"""Depth networks: the Pano3D UNet (``unet``), torch weight import/export
(``torch_import``, needs the ``torch`` extra), orbax checkpoints (``checkpoint``)
and bundled pretrained models (``load_pretrained`` / ``save_pretrained``)."""

from jpanocal.models.pretrained import load_pretrained, save_pretrained
from jpanocal.models.unet import PRESETS, UNet, create_model, init_variables

__all__ = [
    "PRESETS",
    "UNet",
    "create_model",
    "init_variables",
    "load_pretrained",
    "save_pretrained",
]
