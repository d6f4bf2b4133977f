"""Evaluation: sharded prediction, per-image depth metrics, and their summary.

Per-image metrics are ``metrics.depth_metrics``; a dataset summary is always
``metrics.aggregate`` (mean over the images that have valid pixels), so the CLI, the
experiments and the notebooks report one and the same number.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jpanocal import metrics
from jpanocal.calibrate.network import sharded_apply

__all__ = ["evaluate", "image_metrics", "predict_sharded", "summarize"]


def predict_sharded(
    model,
    variables,
    images: np.ndarray,
    *,
    batch_size: int = 4,
    devices: Sequence | None = None,
    progress: bool = False,
) -> np.ndarray:
    """Inference over ``images (N, h, w, 3)``, data-parallel over ``devices``.

    The batch axis is sharded with a ``NamedSharding`` over a 1-D ``("data",)`` mesh;
    the variables are replicated. Each chunk is padded to a multiple of the device
    count (and to ``batch_size``) so that one compilation serves every chunk.
    """
    devices = tuple(devices) if devices is not None else tuple(jax.devices())
    nd = len(devices)
    fn, data, repl = sharded_apply(model, devices)
    chunk = int(math.ceil(max(batch_size, nd) / nd) * nd)
    variables = jax.device_put(variables, repl)
    images = np.asarray(images, np.float32)
    outs = []
    starts = range(0, len(images), chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="evaluate", unit="batch")
    for s in starts:
        x = images[s : s + chunk]
        n = len(x)
        if n < chunk:
            x = np.concatenate([x, np.repeat(x[-1:], chunk - n, 0)], 0)
        y = fn(variables, jax.device_put(x, data))
        outs.append(np.asarray(y)[:n])
    return np.concatenate(outs, 0) if outs else np.zeros((0,) + images.shape[1:3], np.float32)


def image_metrics(pred, gt) -> dict[str, float]:
    """``metrics.depth_metrics`` of one prediction against ground truth, as floats."""
    m = metrics.depth_metrics(jnp.asarray(pred), jnp.asarray(gt))
    return {k: float(v) for k, v in m.items()}


def evaluate(
    model,
    variables,
    panoramas: Sequence,
    *,
    batch_size: int = 4,
    devices: Sequence | None = None,
    progress: bool = False,
) -> tuple[list[dict], np.ndarray]:
    """Per-image depth metrics of ``variables`` over ``panoramas`` (those with depth)."""
    if not panoramas:
        return [], np.zeros((0, 0, 0), np.float32)
    images = np.stack([np.asarray(p.image, np.float32) for p in panoramas])
    preds = predict_sharded(
        model, variables, images, batch_size=batch_size, devices=devices, progress=progress
    )
    rows = [
        image_metrics(pred, p.depth) if p.depth is not None else {}
        for pred, p in zip(preds, panoramas, strict=True)
    ]
    return rows, preds


def summarize(rows: Sequence[dict]) -> dict[str, float]:
    """Mean of each metric over the images that have metrics and valid pixels
    (``metrics.aggregate``, image pooling: the paper averages per image).

    Rows without metrics (panoramas without ground truth: ``{}``) are left out; with
    none left the summary is ``{}``. ``count`` is the number of valid pixels pooled and
    ``images`` the number of images averaged.
    """
    rows = [r for r in rows if r]
    if not rows:
        return {}
    return metrics.aggregate(rows)
