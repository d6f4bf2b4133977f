"""Bundled pretrained models: ``save_pretrained`` / ``load_pretrained``.

A pretrained model is a folder with

* ``weights.npz``: every variable under its path (``params/enc8_0/conv/kernel``…),
  stored as float16 to keep the package small (the ``small`` preset is ~3.6 MB);
  loaded back as float32. float16 keeps ~3 significant digits, which moves depth
  predictions by far less than the model's own error;
* ``meta.json``: model config (preset, features, bottleneck), native ``(h, w)``,
  and whatever the training script records (command, seed, duration, metrics).

Bundled models live in ``jpanocal/assets/<name>/`` (package data).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jpanocal.models.unet import UNet, create_model, model_config

ASSETS = Path(__file__).resolve().parent.parent / "assets"


def save_pretrained(
    directory: str | os.PathLike, model: UNet, variables: Any, meta: dict[str, Any]
) -> Path:
    """Write ``variables`` (float16) and ``meta`` (needs ``"h"`` and ``"w"``) to ``directory``."""
    if "h" not in meta or "w" not in meta:
        raise ValueError(f"expected meta to hold the native 'h' and 'w', got keys {sorted(meta)}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    flat = {
        "/".join(str(k.key) for k in path): np.asarray(leaf, np.float32)
        for path, leaf in jax.tree_util.tree_flatten_with_path(
            {"params": variables["params"], "batch_stats": variables["batch_stats"]}
        )[0]
    }
    too_big = [k for k, a in flat.items() if np.any(np.abs(a) > 6e4)]
    if too_big:
        raise ValueError(f"variables exceed the float16 range: {too_big[:5]}")
    np.savez_compressed(
        directory / "weights.npz", **{k: a.astype(np.float16) for k, a in flat.items()}
    )
    full = {**meta, "config": model_config(model), "weights_dtype": "float16"}
    (directory / "meta.json").write_text(json.dumps(full, indent=1, sort_keys=True))
    return directory


def load_pretrained(name_or_dir: str | os.PathLike):
    """``(model, variables, meta)`` of a bundled model name or a folder from ``save_pretrained``."""
    directory = Path(name_or_dir)
    if not (directory / "meta.json").is_file():
        directory = ASSETS / str(name_or_dir)
    if not (directory / "meta.json").is_file() or not (directory / "weights.npz").is_file():
        bundled = sorted(p.name for p in ASSETS.glob("*") if (p / "meta.json").is_file())
        raise FileNotFoundError(
            f"no pretrained model {str(name_or_dir)!r} (looked in {directory}); "
            f"bundled models: {bundled or 'none yet (run experiments/pretrain_source.py)'}"
        )
    meta = json.loads((directory / "meta.json").read_text())
    cfg = meta["config"]
    model = create_model(
        cfg.get("preset") or "pano3d", features=tuple(cfg["features"]), bottleneck=cfg["bottleneck"]
    )
    variables: dict[str, Any] = {"params": {}, "batch_stats": {}}
    with np.load(directory / "weights.npz") as z:
        for key in z.files:
            node = variables
            *parents, leaf = key.split("/")
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = np.asarray(z[key], np.float32)
    from jpanocal.models.checkpoint import _check_shapes

    _check_shapes(directory, model, variables["params"], variables["batch_stats"])
    return model, variables, meta


__all__ = ["ASSETS", "load_pretrained", "save_pretrained"]
