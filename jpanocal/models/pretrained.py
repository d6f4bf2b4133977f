"""Bundled pretrained models: ``save_pretrained`` / ``load_pretrained``.

A pretrained model is a folder with

* ``weights.npz``: every variable under its path (``params/enc8_0/conv/kernel``…),
  stored as float16 to keep the package small (the ``small`` preset is ~3.6 MB);
  loaded back as float32. float16 keeps ~3 significant digits, which moves depth
  predictions by far less than the model's own error;
* ``meta.json``: model config (preset, features, bottleneck), native ``(h, w)``,
  and whatever the training script records (command, seed, duration, metrics).

BatchNorm statistics per input size. A network normalises each layer with running
statistics fitted at one input size; at another size the statistics differ (the
receptive field covers a different share of the panorama), and the bundled model's
fitted at 128×256 leave 15 % of the pixels without depth at 256×512 (BENCHMARKS.md,
"Coverage at twice the native size"). A folder may therefore hold extra statistics for
other sizes, under ``batch_stats@{h}x{w}/...`` in ``weights.npz``, listed in
``meta["batch_stats_sizes"]`` (``[[h, w], ...]``); the parameters are shared.
``load_pretrained(..., size=(h, w))`` returns the statistics for that size when the
folder has them (``meta["batch_stats_size"]`` says which are in use), and
:func:`load_batch_stats` reads one set alone.

Bundled models live in ``jpanocal/assets/<name>/`` (package data).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jpanocal.models.unet import UNet, create_model, model_config

ASSETS = Path(__file__).resolve().parent.parent / "assets"


def _stats_key(size: tuple[int, int]) -> str:
    """The ``weights.npz`` collection of the BatchNorm statistics for ``size``."""
    h, w = size
    return f"batch_stats@{int(h)}x{int(w)}"


def _size(size, what: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"expected {what} as (h, w), got {size!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"expected {what} as positive (h, w), got {size!r}")
    return h, w


def save_pretrained(
    directory: str | os.PathLike,
    model: UNet,
    variables: Any,
    meta: dict[str, Any],
    *,
    batch_stats_at: Mapping[tuple[int, int], Any] | None = None,
) -> Path:
    """Write ``variables`` (float16) and ``meta`` (needs ``"h"`` and ``"w"``) to ``directory``.

    ``batch_stats_at``: ``{(h, w): batch_stats}``, BatchNorm statistics for other input
    sizes (module docstring), each with the structure of ``variables["batch_stats"]``.
    """
    if "h" not in meta or "w" not in meta:
        raise ValueError(f"expected meta to hold the native 'h' and 'w', got keys {sorted(meta)}")
    native = _size((meta["h"], meta["w"]), "the native size")
    extra = {_size(k, "a batch_stats_at size"): v for k, v in (batch_stats_at or {}).items()}
    if native in extra:
        raise ValueError(f"batch_stats_at repeats the native size {native}: use variables")
    ref = jax.tree_util.tree_structure(variables["batch_stats"])
    for size, stats in extra.items():
        if jax.tree_util.tree_structure(stats) != ref:
            raise ValueError(f"batch_stats_at[{size}] does not have the model's BatchNorm layers")
    trees = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    trees |= {_stats_key(size): stats for size, stats in sorted(extra.items())}
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    flat = {
        "/".join(str(k.key) for k in path): np.asarray(leaf, np.float32)
        for path, leaf in jax.tree_util.tree_flatten_with_path(trees)[0]
    }
    too_big = [k for k, a in flat.items() if np.any(np.abs(a) > 6e4)]
    if too_big:
        raise ValueError(f"variables exceed the float16 range: {too_big[:5]}")
    np.savez_compressed(
        directory / "weights.npz", **{k: a.astype(np.float16) for k, a in flat.items()}
    )
    full = {**meta, "config": model_config(model), "weights_dtype": "float16"}
    full.pop("batch_stats_size", None)  # which set a load picked, not a property of the folder
    if extra:
        full["batch_stats_sizes"] = [list(s) for s in sorted(extra)]
    else:
        full.pop("batch_stats_sizes", None)
    (directory / "meta.json").write_text(json.dumps(full, indent=1, sort_keys=True))
    return directory


def _folder(name_or_dir: str | os.PathLike) -> Path:
    directory = Path(name_or_dir)
    if not (directory / "meta.json").is_file():
        directory = ASSETS / str(name_or_dir)
    if not (directory / "meta.json").is_file() or not (directory / "weights.npz").is_file():
        bundled = sorted(p.name for p in ASSETS.glob("*") if (p / "meta.json").is_file())
        raise FileNotFoundError(
            f"no pretrained model {str(name_or_dir)!r} (looked in {directory}); "
            f"bundled models: {bundled or 'none yet (run experiments/pretrain_source.py)'}"
        )
    return directory


def _read_trees(directory: Path, collections: set[str]) -> dict[str, Any]:
    """The ``weights.npz`` arrays of ``collections``, as nested dicts (float32)."""
    trees: dict[str, Any] = {c: {} for c in collections}
    with np.load(directory / "weights.npz") as z:
        for key in z.files:
            *parents, leaf = key.split("/")
            if parents[0] not in collections:
                continue
            node = trees
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = np.asarray(z[key], np.float32)
    return trees


def batch_stats_sizes(meta: Mapping[str, Any]) -> list[tuple[int, int]]:
    """The input sizes with BatchNorm statistics of their own, the native one first."""
    native = (int(meta["h"]), int(meta["w"])) if "h" in meta and "w" in meta else None
    extra = [(int(h), int(w)) for h, w in meta.get("batch_stats_sizes", [])]
    return ([native] if native else []) + extra


def load_batch_stats(name_or_dir: str | os.PathLike, size: tuple[int, int]):
    """The BatchNorm statistics a pretrained folder holds for input ``size`` ``(h, w)``
    (the native ones for the native size); ``KeyError`` naming the sizes it has otherwise."""
    directory = _folder(name_or_dir)
    meta = json.loads((directory / "meta.json").read_text())
    size = _size(size, "size")
    have = batch_stats_sizes(meta)
    if size not in have:
        raise KeyError(
            f"{str(name_or_dir)!r} has BatchNorm statistics for {', '.join(map(_fmt, have))}, "
            f"not {_fmt(size)}"
        )
    key = "batch_stats" if have and size == have[0] else _stats_key(size)
    return _read_trees(directory, {key})[key]


def _fmt(size: tuple[int, int]) -> str:
    return f"{size[0]}×{size[1]}"


def load_pretrained(name_or_dir: str | os.PathLike, *, size: tuple[int, int] | None = None):
    """``(model, variables, meta)`` of a bundled model name or a folder from ``save_pretrained``.

    ``size`` ``(h, w)``: the input size the network will run at. When the folder holds
    BatchNorm statistics for it (``meta["batch_stats_sizes"]``), ``variables`` carries
    those instead of the native ones; any other size gets the native statistics.
    ``meta["batch_stats_size"]`` records which were loaded.
    """
    directory = _folder(name_or_dir)
    meta = json.loads((directory / "meta.json").read_text())
    cfg = meta["config"]
    model = create_model(
        cfg.get("preset") or "pano3d", features=tuple(cfg["features"]), bottleneck=cfg["bottleneck"]
    )
    have = batch_stats_sizes(meta)
    want = _size(size, "size") if size is not None else None
    key = _stats_key(want) if want is not None and want in have[1:] else "batch_stats"
    trees = _read_trees(directory, {"params", key})
    variables: dict[str, Any] = {"params": trees["params"], "batch_stats": trees[key]}
    if have:
        meta["batch_stats_size"] = list(want if key != "batch_stats" else have[0])
    from jpanocal.models.checkpoint import _check_shapes

    _check_shapes(directory, model, variables["params"], variables["batch_stats"])
    return model, variables, meta


__all__ = [
    "ASSETS",
    "batch_stats_sizes",
    "load_batch_stats",
    "load_pretrained",
    "save_pretrained",
]
