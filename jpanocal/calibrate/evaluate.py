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
from jpanocal.calibrate.network import cached_predict, sharded_apply

__all__ = [
    "by_verdict",
    "evaluate",
    "image_metrics",
    "level_panoramas",
    "level_panoramas_of",
    "predict_chosen",
    "predict_levelled",
    "predict_sharded",
    "summarize",
    "unlevel",
]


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


def unlevel(preds: np.ndarray, rotations: Sequence) -> np.ndarray:
    """Depth maps ``(n, h, w)`` predicted on levelled panoramas, back in each camera's
    frame: ``upright.rotate_panorama(pred, R.T)`` where ``R`` is not None."""
    from jpanocal.upright import rotate_panorama

    if len(rotations) != len(preds):
        raise ValueError(f"expected {len(preds)} rotations, got {len(rotations)}")
    return np.stack(
        [
            d if R is None else rotate_panorama(d, np.asarray(R).T)
            for d, R in zip(preds, rotations, strict=True)
        ]
    ).astype(np.float32)


def level_panoramas(
    model, variables, images: np.ndarray, *, iterations: int, threshold: float
) -> tuple[np.ndarray, list, list[dict]]:
    """Each image of ``images (n, h, w, 3)`` levelled where the network reads its camera
    as tilted beyond ``threshold`` degrees (:func:`jpanocal.upright.level`, ``iterations``
    predictions an image): ``(levelled images, rotations (None: unchanged), infos)``."""
    from jpanocal.upright import level, level_image

    predict = cached_predict(model)

    def depth(image):
        return np.asarray(predict(variables, jnp.asarray(image, jnp.float32)[None]))[0]

    out, rotations, infos = [], [], []
    for x in np.asarray(images, np.float32):
        R, info = level(depth, x, iterations=iterations, threshold=threshold)
        if info["fired"]:
            info["rotation"] = R.tolist()
        infos.append(info)
        rotations.append(R if info["fired"] else None)
        out.append(level_image(x, R) if info["fired"] else x)
    return np.stack(out), rotations, infos


def level_panoramas_of(
    model, variables, panoramas: Sequence, *, iterations: int, threshold: float
) -> tuple[list, list, list[dict]]:
    """:func:`level_panoramas` of ``panoramas``: ``(panoramas', rotations, infos)``, each
    levelled panorama with its image replaced (its depth, for scoring, stays in the
    camera's frame), the others as given."""
    images = np.stack([np.asarray(p.image, np.float32) for p in panoramas])
    levelled, rotations, infos = level_panoramas(
        model, variables, images, iterations=iterations, threshold=threshold
    )
    out = [
        p if R is None else p._replace(image=x)
        for p, x, R in zip(panoramas, levelled, rotations, strict=True)
    ]
    return out, rotations, infos


def predict_levelled(
    model,
    variables,
    images: np.ndarray,
    *,
    iterations: int,
    threshold: float,
    batch_size: int = 4,
    devices: Sequence | None = None,
    progress: bool = False,
) -> tuple[np.ndarray, list[dict]]:
    """:func:`predict_sharded` of the levelled images (:func:`level_panoramas`), each
    prediction rotated back to its camera's frame: ``(depths (n, h, w), infos)``. How a
    network calibrated by ``ours`` predicts (its checkpoint's ``meta["upright"]``)."""
    levelled, rotations, infos = level_panoramas(
        model, variables, images, iterations=iterations, threshold=threshold
    )
    preds = predict_sharded(
        model, variables, levelled, batch_size=batch_size, devices=devices, progress=progress
    )
    return unlevel(preds, rotations), infos


def by_verdict(noisy, variables, clean_variables, run) -> list:
    """``run(variables, indices)`` (one result per index) for the images whose verdict
    ``noisy[i]`` is True, and ``run(clean_variables, indices)`` for the rest: the results
    in input order. ``clean_variables`` None: one ``run(variables, every index)``.

    How a network calibrated by ``ours`` whose noise gate fired predicts
    (``calibrate.shallow_bn``, "Per image at prediction"): ``clean_variables`` is the
    network with the source's shallow statistics (``shallow_bn.with_statistics``)."""
    n = len(noisy)
    if clean_variables is None:
        return list(run(variables, list(range(n))))
    out: list = [None] * n
    for flag, v in ((True, variables), (False, clean_variables)):
        idx = [i for i in range(n) if bool(noisy[i]) == flag]
        if idx:
            for i, r in zip(idx, run(v, idx), strict=True):
                out[i] = r
    return out


def predict_chosen(
    model,
    variables,
    images: np.ndarray,
    *,
    upright=None,
    clean=None,
    batch_size: int = 4,
    devices: Sequence | None = None,
    progress: bool = False,
) -> tuple[np.ndarray, list[dict]]:
    """How a checkpoint predicts ``images (n, h, w, 3)``: ``(depths (n, h, w), infos)``.
    ``progress``: a bar over each group's prediction batches (:func:`predict_sharded`).

    ``upright`` (``meta["upright"]``, ``{"iterations", "threshold"}``): levelled
    (:func:`predict_levelled`); each info has the ``tilt`` and whether it was
    ``levelled``. ``clean`` (``shallow_bn.clean_choice`` of the meta: ``{"stats",
    "threshold", "impulse_threshold"}``): each image is predicted with the network's own
    statistics where its own noise verdict is noisy and with the source's shallow ones
    (``stats``) where it is clean (:func:`by_verdict`); each info has ``noisy``. Neither:
    :func:`predict_sharded` and empty infos."""
    from jpanocal.calibrate.shallow_bn import clean_verdicts, with_statistics

    images = np.asarray(images, np.float32)
    noisy, clean_variables = np.ones(len(images), bool), None
    if clean is not None and len(images):
        noisy = clean_verdicts(images, clean)
        clean_variables = with_statistics(variables, clean["stats"])

    def run(v, idx):
        x = images[idx]
        if upright:
            depths, infos = predict_levelled(
                model,
                v,
                x,
                iterations=int(upright["iterations"]),
                threshold=float(upright["threshold"]),
                batch_size=batch_size,
                devices=devices,
                progress=progress,
            )
            infos = [{"tilt": i["tilt"], "levelled": i["fired"]} for i in infos]
        else:
            depths = predict_sharded(
                model, v, x, batch_size=batch_size, devices=devices, progress=progress
            )
            infos = [{} for _ in x]
        return list(zip(depths, infos, strict=True))

    out = by_verdict(noisy, variables, clean_variables, run)
    if not out:
        return np.zeros((0,) + images.shape[1:3], np.float32), []
    infos = [
        info | ({"noisy": bool(f)} if clean is not None else {})
        for (_, info), f in zip(out, noisy, strict=True)
    ]
    return np.stack([d for d, _ in out]).astype(np.float32), infos


def image_metrics(pred, gt, *, scale: bool = False) -> dict[str, float]:
    """``metrics.depth_metrics`` of one prediction against ground truth, as floats.
    ``scale``: with its ``scale_free_mae`` (``metrics.scale_free_mae``) and ``log_depth``
    (``metrics.log_depth_level``: two predictions' difference is their scale drift)."""
    pred, gt = jnp.asarray(pred), jnp.asarray(gt)
    m = metrics.depth_metrics(pred, gt)
    if scale:
        m |= {
            "scale_free_mae": metrics.scale_free_mae(pred, gt),
            "log_depth": metrics.log_depth_level(pred, gt),
        }
    return {k: float(v) for k, v in m.items()}


def evaluate(
    model,
    variables,
    panoramas: Sequence,
    *,
    batch_size: int = 4,
    devices: Sequence | None = None,
    progress: bool = False,
    rotations: Sequence | None = None,
) -> tuple[list[dict], np.ndarray]:
    """Per-image depth metrics of ``variables`` over ``panoramas`` (those with depth).

    ``rotations`` (one per panorama, a 3 × 3 levelling rotation ``R`` or None): the
    panoramas' images are already levelled by ``R`` (:func:`level_panoramas_of`; this
    function does not rotate them) while their depth stays in the camera's own frame;
    each prediction is rotated back by ``Rᵀ`` before it is scored and returned."""
    if not panoramas:
        return [], np.zeros((0, 0, 0), np.float32)
    images = np.stack([np.asarray(p.image, np.float32) for p in panoramas])
    preds = predict_sharded(
        model, variables, images, batch_size=batch_size, devices=devices, progress=progress
    )
    if rotations is not None:
        preds = unlevel(preds, rotations)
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
