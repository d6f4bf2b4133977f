"""Depth networks: the Pano3D UNet (``unet``), torch weight import/export
(``torch_import``, needs the ``torch`` extra), orbax checkpoints (``checkpoint``)
and the bundled pretrained models (``load_pretrained``)."""

from jpanocal.models.unet import PRESETS, UNet, create_model, init_variables

__all__ = ["PRESETS", "UNet", "create_model", "init_variables"]
