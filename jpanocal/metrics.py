"""Depth-estimation metrics (supplement, "Full Experimental Results").

:func:`depth_metrics` scores one prediction against its ground truth, pooling the
pixels of that one image; :func:`aggregate` pools a dataset.

Parity defaults (DESIGN.md §4, the original's ``compute_depth_metrics``):

* valid pixels: ``gt > 0`` (and finite), and inside ``mask`` when one is given;
* both maps are floored at ``min_depth = 0.1`` m, gt is capped at ``max_depth = 10`` m
  (the prediction is not capped, as in the original);
* ``gt_cap_where_pred_exceeds=True`` adds the original's quirk of setting gt to
  ``max_depth`` wherever the prediction exceeds it (off by default);
* ``rmse_log10`` is the original's ``RMSE_LOG`` (base 10); ``rmse_log`` is the natural-log
  variant; δ thresholds are 1.25, 1.25², 1.25³.

Non-finite predictions (NaN, ±Inf) are excluded from the valid set, so they cannot
turn a whole image's metrics into NaN; ``count`` then says how many pixels were scored.
An image without valid pixels gets NaN metrics and ``count = 0``; :func:`aggregate`
skips such images.

Dataset pooling (:func:`aggregate`):

* ``pooling="image"`` (default): the mean over images of the per-image metrics. This
  is what the original reports at evaluation batch size 1 (it pools the pixels of each
  batch, then averages batches weighted by their size).
* ``pooling="pixel"``: every valid pixel of the dataset counts once; the per-image
  sums are recovered exactly from the per-image means and counts (RMSEs via their
  squares).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v

__all__ = ["METRICS", "depth_metrics", "aggregate", "log_depth_level", "scale_free_mae"]

#: The metric keys of :func:`depth_metrics`, besides ``count``.
METRICS = (
    "mae",
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log10",
    "rmse_log",
    "delta1",
    "delta2",
    "delta3",
)
_SQUARED = ("rmse", "rmse_log10", "rmse_log")


def _checked(pred, gt, mask):
    """float32 ``pred``, ``gt`` and the valid set of :func:`depth_metrics` (gt finite and
    > 0, pred finite, inside ``mask``), after the shape checks."""
    shape = v.check_depth("pred", pred)
    if v.check_depth("gt", gt) != shape:
        raise ValueError(f"expected gt of shape {shape} like pred, got {jnp.shape(gt)}")
    pred = jnp.asarray(pred, jnp.float32)
    gt = jnp.asarray(gt, jnp.float32)
    valid = jnp.isfinite(gt) & (gt > 0) & jnp.isfinite(pred)
    if mask is not None:
        if jnp.shape(mask) != shape:
            raise ValueError(f"expected mask of shape {shape}, got {jnp.shape(mask)}")
        valid &= jnp.asarray(mask, bool)
    return pred, gt, valid


def depth_metrics(
    pred: Float[ArrayLike, "h w"],
    gt: Float[ArrayLike, "h w"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
    min_depth: float = 0.1,
    max_depth: float = 10.0,
    gt_cap_where_pred_exceeds: bool = False,
) -> dict[str, Array]:
    """Metrics of one depth prediction, pixels pooled over the image.

    Args:
      pred, gt: ``(h, w)`` depth in metres (Euclidean range).
      mask: optional ``(h, w)`` bool, restricts the valid set further.
      min_depth: floor applied to both maps (metres).
      max_depth: cap applied to gt (metres).
      gt_cap_where_pred_exceeds: the original's quirk, gt := max_depth where pred > max_depth.

    Returns:
      dict of float32 scalars ``mae, abs_rel, sq_rel, rmse, rmse_log10, rmse_log,
      delta1, delta2, delta3`` and int32 ``count`` (valid pixels). NaN metrics when
      ``count == 0``. Works under ``jit`` and ``vmap``.
    """
    pred, gt, valid = _checked(pred, gt, mask)
    # Substitute harmless values off the valid set so nothing there reaches a log or a sum.
    p = jnp.maximum(jnp.where(valid, pred, 1.0), min_depth)
    g = jnp.minimum(jnp.maximum(jnp.where(valid, gt, 1.0), min_depth), max_depth)
    if gt_cap_where_pred_exceeds:
        g = jnp.where(p > max_depth, max_depth, g)
    count = valid.sum(dtype=jnp.int32)
    n = count.astype(jnp.float32)

    def mean(x):
        # 0/0 → NaN on purpose: an image without valid pixels has no metrics.
        return jnp.where(valid, x, 0.0).sum() / n

    err = g - p
    ratio = jnp.maximum(g / p, p / g)
    out = {
        "mae": mean(jnp.abs(err)),
        "abs_rel": mean(jnp.abs(err) / g),
        "sq_rel": mean(err * err / g),
        "rmse": jnp.sqrt(mean(err * err)),
        "rmse_log10": jnp.sqrt(mean((jnp.log10(g) - jnp.log10(p)) ** 2)),
        "rmse_log": jnp.sqrt(mean((jnp.log(g) - jnp.log(p)) ** 2)),
        "delta1": mean((ratio < 1.25).astype(jnp.float32)),
        "delta2": mean((ratio < 1.25**2).astype(jnp.float32)),
        "delta3": mean((ratio < 1.25**3).astype(jnp.float32)),
    }
    out["count"] = count
    return out


def _scored(pred, gt, mask):
    # The scale-free metrics also need a positive prediction (a median ratio, a log).
    pred, gt, valid = _checked(pred, gt, mask)
    return pred, gt, valid & (pred > 0)


def scale_free_mae(
    pred: Float[ArrayLike, "h w"],
    gt: Float[ArrayLike, "h w"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
    min_depth: float = 0.1,
    max_depth: float = 10.0,
) -> Float[Array, ""]:
    """MAE (m) of ``s · pred`` with ``s = median(gt) / median(pred)`` over the valid pixels.

    The error left once the global scale is free: a calibration that only rescales
    depth leaves it unchanged. Valid pixels are those of :func:`depth_metrics` with a
    positive prediction; ``gt`` is clamped to ``[min_depth, max_depth]`` as there, the
    prediction is not (a floor would break the invariance under scaling). NaN when no
    pixel is valid. Works under ``jit`` and ``vmap``.
    """
    pred, gt, valid = _scored(pred, gt, mask)
    g = jnp.clip(gt, min_depth, max_depth)
    nan = jnp.float32(jnp.nan)
    scale = jnp.nanmedian(jnp.where(valid, g, nan)) / jnp.nanmedian(jnp.where(valid, pred, nan))
    err = jnp.where(valid, jnp.abs(g - scale * jnp.where(valid, pred, 1.0)), 0.0)
    return err.sum() / valid.sum()


def log_depth_level(
    pred: Float[ArrayLike, "h w"],
    gt: Float[ArrayLike, "h w"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
) -> Float[Array, ""]:
    """``mean(ln pred)`` over the pixels valid for :func:`scale_free_mae` (ln metres).

    The scale of a prediction, as the stretch trigger reads it; the difference of two
    networks' levels on the same image is their scale drift (a rescaling by ``k`` moves
    it by ``ln k``). NaN when no pixel is valid.
    """
    pred, _, valid = _scored(pred, gt, mask)
    return jnp.where(valid, jnp.log(jnp.where(valid, pred, 1.0)), 0.0).sum() / valid.sum()


def _as_columns(items) -> dict[str, np.ndarray]:
    if isinstance(items, Mapping):  # a vmapped dict: leading axis = images
        cols = {k: np.asarray(x, np.float64).reshape(-1) for k, x in items.items()}
    elif isinstance(items, Sequence) and items and all(isinstance(d, Mapping) for d in items):
        cols = {k: np.asarray([float(d[k]) for d in items], np.float64) for k in items[0]}
    else:
        raise ValueError(
            "expected a non-empty list of depth_metrics dicts or a dict of batched arrays, "
            f"got {type(items).__name__}"
        )
    missing = [k for k in (*METRICS, "count") if k not in cols]
    if missing:
        raise ValueError(f"expected metric keys {METRICS + ('count',)}, missing {missing}")
    return cols


def aggregate(items, *, pooling: str = "image") -> dict[str, float]:
    """Pool per-image :func:`depth_metrics` over a dataset (float64, outside jit).

    Args:
      items: a list of per-image dicts, or one dict of arrays with a leading image axis
        (the output of ``jax.vmap(depth_metrics)``).
      pooling: ``"image"`` (default): mean over images of each per-image metric, the
        original's reporting; ``"pixel"``: every valid pixel weighs the same.

    Returns:
      dict of floats with the metric keys, ``count`` (valid pixels used) and
      ``images`` (images with ``count > 0``). Images with ``count == 0`` are skipped;
      if none is left, metrics are NaN.
    """
    cols = _as_columns(items)
    count = cols["count"]
    keep = count > 0
    out: dict[str, float] = {"count": float(count[keep].sum()), "images": float(keep.sum())}
    if pooling not in ("image", "pixel"):
        raise ValueError(f"expected pooling 'image' or 'pixel', got {pooling!r}")
    for k in METRICS:
        x = cols[k][keep]
        if not keep.any():
            out[k] = float("nan")
        elif pooling == "image":
            out[k] = float(x.mean())
        elif k in _SQUARED:
            out[k] = float(np.sqrt((x**2 * count[keep]).sum() / count[keep].sum()))
        else:
            out[k] = float((x * count[keep]).sum() / count[keep].sum())
    return out
