"""Noise-gated re-estimation of the shallow BatchNorm statistics: the ``"noise_gate"``
pre-pass (``CalibConfig.prepasses``; issue 14, composable with any method since issue 39).

Why. Sensor noise (Gaussian, speckle) is a shift of the image's low-level statistics.
The network's shallow layers see it as a change of their activations' mean and
variance, and normalise it with the source's running statistics, which no longer fit.
``ours`` keeps BatchNorm in inference mode (as the original), so its updates cannot
reach this, and ``bn-stats`` (Schneider et al. 2020) re-estimates *every* layer, which on
a room of one or two calibration images also replaces the deep layers' statistics with
those of one scene (BENCHMARKS.md: +38 % on ``small``, +23 % on the source). Here only
the shallow layers' statistics are replaced: the BatchNorm layers of the encoder's first
``levels`` stages (the three finest of five in the bundled ``small`` preset), which hold
the noise and little of the scene.

When. Only where the calibration images are noisier than the source's, by either of two
measures, each the median over the images:

- their noise level (:func:`noise_sigma`, scikit-image's wavelet estimator) above a
  threshold, :data:`NOISE_FACTOR` times the model's source band (``meta[NOISE_KEY]``, the
  99th percentile over held-out source panoramas, written by ``experiments/noise_gate.py
  --write-meta``), else the absolute :data:`NOISE_THRESHOLD`;
- their fraction of impulses (:func:`impulse_fraction`: elements at 0 or 1 that stand
  out from their 3 × 3 median) above :data:`IMPULSE_THRESHOLD`. The wavelet MAD is robust
  to sparse impulses by design, so salt-and-pepper noise reads as clean to the first.

How much. Where σ fired the gate, the re-estimated statistics are blended with the
source's, ``(1 − α) · source + α · re-estimated``, with α rising linearly from 0 at the
threshold to 1 at :data:`NOISE_FULL_FACTOR` times it (``blend="ramp"``, the default;
``"full"`` is α = 1 always, the gate before the ramp). Statistics from the one or two
images a room trains on carry those images' content as well as their noise, and where the
noise is mild the content's share dominates: at σ just above the threshold a full
replacement made MAE 14 % worse, a blend with α = 0.1 2 % better; from twice the
threshold on, α = 1 was best (``experiments/noise_strength.py``, BENCHMARKS.md). A user's
camera is often mildly noisy at the model's size once its panoramas are resized (the
``gaussian`` domain's noise at 256×512 reads σ ≈ 0.025 at 128×256). Impulses re-estimate
fully, and so do all but one of the paired benchmark's noise-domain rooms (one
``speckle`` training camera reads σ 0.041: α 0.82).

A clean image never moves the statistics, so on every other shift (with an upright camera,
which the levelling leaves alone: ``jpanocal/upright.py``) a run with the gate is the run
without it exactly.

Offline, the pre-pass runs once, before the first step, on the images the run trains on
(the room's training originals). Online it reads the stream's first pass batch by batch,
as the batches arrive, up to the first whose images are noisy; the statistics are
re-estimated on that batch and used from it on (``calibrate.loops.calibrate_online``).
Either way it re-estimates with the network the run starts from, and the re-estimated
statistics become both the calibrated network's and the frozen reference's (the stretch
targets and the source level read the same network the steps train).

Per image at prediction. A network whose gate fired holds statistics fitted to noise, and
a clean image predicted with them fails badly (session 13: a clean camera in a noisy
batch +170–200 % where the statistics were the noise's alone). So ``ours`` predicts each
image with the statistics its own verdict (:func:`image_verdicts`, the gate on that image
alone) asks for: the re-estimated ones where it is noisy, the source's
(:data:`CLEAN_KEY`, carried by the calibrated checkpoint) where it is clean. The run's
evaluation, the online predictions after the gate fired and ``jpanocal predict`` /
``evaluate`` of the checkpoint all choose so (``CalibConfig.noise_per_image``; off, every
image is predicted with the network's own statistics, as before). The steps train with
the network's statistics, whole batches at a time.

BatchNorm's train mode (one forward pass) gives each layer's batch statistics; the
shallow layers are upstream of every other layer, so their statistics do not depend on
what the deeper layers hold. The jitted pass is a cached factory, like the step's.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "CLEAN_KEY",
    "IMPULSE_JUMP",
    "IMPULSE_THRESHOLD",
    "NOISE_BLENDS",
    "NOISE_FACTOR",
    "NOISE_FULL_FACTOR",
    "NOISE_KEY",
    "NOISE_THRESHOLD",
    "SHALLOW_LEVELS",
    "batch_statistics",
    "blend_weight",
    "blended",
    "check_blend",
    "clean_choice",
    "clean_verdicts",
    "gate",
    "image_verdicts",
    "impulse_fraction",
    "noise_prepass",
    "noise_sigma",
    "reestimate",
    "resolve_impulse_threshold",
    "resolve_noise_threshold",
    "shallow_layers",
    "ungated",
    "with_statistics",
]

#: The model meta key of the source's noise band (99th percentile of :func:`noise_sigma`
#: over held-out source panoramas).
NOISE_KEY = "noise_sigma_source"
#: The gate fires above this multiple of the source band.
NOISE_FACTOR = 3.0
#: The threshold when the model's meta has no band: σ of 0.02 on a [0, 1] image is far
#: above a clean render's (about 0.004) and below visible sensor noise (0.05 and more).
NOISE_THRESHOLD = 0.02
#: The impulse gate fires above this fraction of impulse elements: one in a thousand.
#: On the synthetic world (experiments/noise_gate.py, 128×256) every clean domain's images
#: stay at or below 4·10⁻⁴ (the source's 99th percentile 8·10⁻⁵), and ``salt_pepper``'s
#: (``amount`` 0.005, half of whose hits land where they stand out) at or above 2·10⁻³.
IMPULSE_THRESHOLD = 1e-3
#: An element at 0 or 1 is an impulse when it differs from its 3 × 3 median by more.
IMPULSE_JUMP = 0.5
#: The name of the source's shallow statistics that a calibrated network carries beside its
#: own, for the images its gate reads as clean (a checkpoint item, and a ``meta`` key in
#: memory: ``pipeline.load_model``).
CLEAN_KEY = "clean_batch_stats"
#: Encoder stages whose BatchNorm statistics are re-estimated (finest first).
SHALLOW_LEVELS = 3
#: How the re-estimated statistics replace the source's where the gate fires by σ
#: (:func:`blend_weight`; why: the module docstring, "How much"): ``"ramp"``, the default,
#: blends them in; ``"full"`` replaces them outright, the gate before the ramp.
NOISE_BLENDS = ("ramp", "full")
#: The ramp's top, as a multiple of the σ threshold: from there on α = 1.
NOISE_FULL_FACTOR = 2.0
#: Flax BatchNorm momentum of the jpanocal UNet (the torch default 0.1, as Flax 0.9).
_MOMENTUM = 0.9


def noise_sigma(image) -> float:
    """The noise standard deviation of one ``(h, w, 3)`` image in [0, 1]: scikit-image's
    wavelet estimator (``restoration.estimate_sigma``, Donoho's MAD of the finest
    diagonal sub-band), averaged over the channels.

    The MAD makes it robust to edges and texture, and also to sparse impulse noise
    (salt-and-pepper reads as clean)."""
    from skimage.restoration import estimate_sigma

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected one (h, w, 3) image, got shape {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError("expected a finite image, got NaN or inf values")
    try:
        return float(estimate_sigma(img, channel_axis=-1, average_sigmas=True))
    except ImportError as e:  # scikit-image's optional PyWavelets, a core dependency here
        raise ImportError(
            "the noise gate needs PyWavelets (pip install PyWavelets; a jpanocal dependency)"
        ) from e


def impulse_fraction(image, *, jump: float = IMPULSE_JUMP) -> float:
    """The fraction of the elements of one ``(h, w, 3)`` image in [0, 1] that are impulses:
    at an extreme (within half an 8-bit level of 0 or 1) and more than ``jump`` from the
    median of their 3 × 3 neighbourhood in the same channel.

    Salt-and-pepper noise sets single elements to 0 or 1, so a hit in a mid-grey region
    counts, and a saturated region (a lamp, a window) does not: its elements sit at their
    own neighbourhood's median. The median filter is SciPy's (``ndimage.median_filter``);
    the panorama's horizontal seam wraps."""
    from scipy import ndimage

    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected one (h, w, 3) image, got shape {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError("expected a finite image, got NaN or inf values")
    if not (jump > 0 and math.isfinite(jump)):
        raise ValueError(f"expected a finite jump > 0, got {jump}")
    padded = np.pad(img, ((1, 1), (0, 0), (0, 0)), mode="edge")  # the poles: clamp
    padded = np.pad(padded, ((0, 0), (1, 1), (0, 0)), mode="wrap")  # the seam: wrap
    med = ndimage.median_filter(padded, size=(3, 3, 1), mode="nearest")[1:-1, 1:-1]
    eps = 0.5 / 255
    extreme = (img <= eps) | (img >= 1 - eps)
    return float(np.mean(extreme & (np.abs(img - med) > jump)))


def _check_threshold(value, where: str) -> float:
    value = float(value)
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"{where}: expected a finite threshold > 0, got {value}")
    return value


def resolve_impulse_threshold(*, threshold=None) -> float:
    """The impulse gate's threshold on :func:`impulse_fraction`: ``threshold`` when
    given, else :data:`IMPULSE_THRESHOLD`."""
    if threshold is None:
        return IMPULSE_THRESHOLD
    return _check_threshold(threshold, "the impulse threshold")


def resolve_noise_threshold(*, meta: dict | None = None, threshold=None) -> float:
    """The gate's threshold on :func:`noise_sigma`: ``threshold`` when given, else
    :data:`NOISE_FACTOR` × the model's source band (``meta[NOISE_KEY]``), else
    :data:`NOISE_THRESHOLD`."""
    if threshold is None:
        band = (meta or {}).get(NOISE_KEY)
        if band is None:
            return NOISE_THRESHOLD
        threshold = NOISE_FACTOR * float(band)
        where = f"{NOISE_FACTOR} × meta[{NOISE_KEY!r}]"
    else:
        where = "the noise threshold"
    return _check_threshold(threshold, where)


def shallow_layers(model, batch_stats, *, levels: int = SHALLOW_LEVELS) -> tuple[str, ...]:
    """The names of the BatchNorm blocks of the encoder's first ``levels`` stages
    (``enc{f}_{i}`` for ``f`` in ``model.features[:levels]``), in ``batch_stats``."""
    features = getattr(model, "features", None)
    if features is None:
        raise TypeError(f"expected a jpanocal UNet (with .features), got {type(model).__name__}")
    if not 1 <= int(levels) <= len(features):
        raise ValueError(f"expected 1 <= levels <= {len(features)}, got {levels}")
    prefixes = tuple(f"enc{f}_" for f in features[: int(levels)])
    names = tuple(sorted(k for k in batch_stats if k.startswith(prefixes)))
    if not names:
        raise ValueError(f"no BatchNorm block named {prefixes[0]}* in the network's statistics")
    return names


def batch_statistics(model, variables, images, *, momentum: float = _MOMENTUM):
    """Each BatchNorm layer's batch mean and (biased) variance on ``images`` ``(B, h, w,
    3)``, from one train-mode pass.

    Flax reports the running average ``m · old + (1 − m) · batch``. A train-mode pass
    normalises with the batch's statistics, never the running ones, so ``old`` is set to
    zero and the batch statistic is the update over ``1 − m``. (Recovering it as
    ``(update − m · old) / (1 − m)`` from the real running statistics cancels: where a
    batch variance is 10⁻⁴ of the running one, float32 keeps 1 % of it.)"""
    zeros = jax.tree.map(jnp.zeros_like, variables["batch_stats"])
    _, upd = model.apply(
        {**variables, "batch_stats": zeros}, images, train=True, mutable=["batch_stats"]
    )
    return jax.tree.map(lambda a: a / (1 - momentum), upd["batch_stats"])


@functools.lru_cache(maxsize=16)
def _cached_statistics(model):
    """:func:`batch_statistics`, jitted once per (hashable) model."""
    return jax.jit(lambda v, x: batch_statistics(model, v, x))


def reestimate(model, variables, images, layers: Sequence[str], *, batch: int = 4) -> dict:
    """``variables`` with the running statistics of the blocks ``layers`` replaced by
    ``images``' (``(n, h, w, 3)``): the mean over batches of ``batch`` images of each
    batch's statistics (the last batch may be smaller). Every other leaf is unchanged."""
    x = np.asarray(images, dtype=np.float32)
    if x.ndim != 4 or x.shape[-1] != 3 or len(x) == 0:
        raise ValueError(f"expected images (n, h, w, 3) with n >= 1, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("expected finite images, got NaN or inf values")
    bs = variables["batch_stats"]
    missing = [k for k in layers if k not in bs]
    if missing:
        raise ValueError(f"no BatchNorm block {missing} in the network's statistics")
    fn = _cached_statistics(model)
    total, weight = None, 0
    for i in range(0, len(x), batch):
        chunk = x[i : i + batch]
        stats = {k: v for k, v in fn(variables, jnp.asarray(chunk)).items() if k in layers}
        part = jax.tree.map(lambda s, n=len(chunk): s * n, stats)
        total = part if total is None else jax.tree.map(jnp.add, total, part)
        weight += len(chunk)
    new = dict(bs)
    for k in layers:
        new[k] = jax.tree.map(lambda t: t / weight, total[k])
    return {**variables, "batch_stats": new}


def gate(
    images,
    *,
    threshold: float = NOISE_THRESHOLD,
    impulse_threshold: float = IMPULSE_THRESHOLD,
) -> dict:
    """The gate's verdict on ``images`` ``(n, h, w, 3)``, from the images alone:
    ``noise_sigma`` (their median :func:`noise_sigma`) and its ``threshold``,
    ``impulse_fraction`` (the median :func:`impulse_fraction`) and its
    ``impulse_threshold``, ``fired`` and the ``reasons`` (``"sigma"``, ``"impulse"``)."""
    threshold = resolve_noise_threshold(threshold=threshold)
    impulse_threshold = resolve_impulse_threshold(threshold=impulse_threshold)
    x = np.asarray(images, dtype=np.float32)
    if x.ndim != 4 or len(x) == 0:
        raise ValueError(f"expected images (n, h, w, 3) with n >= 1, got shape {x.shape}")
    sigma = float(np.median([noise_sigma(im) for im in x]))
    impulses = float(np.median([impulse_fraction(im) for im in x]))
    reasons = [
        name
        for name, value, thr in (
            ("sigma", sigma, threshold),
            ("impulse", impulses, impulse_threshold),
        )
        if value > thr
    ]
    return {
        "noise_sigma": sigma,
        "threshold": threshold,
        "impulse_fraction": impulses,
        "impulse_threshold": impulse_threshold,
        "fired": bool(reasons),
        "reasons": reasons,
    }


def image_verdicts(
    images,
    *,
    threshold: float = NOISE_THRESHOLD,
    impulse_threshold: float = IMPULSE_THRESHOLD,
) -> np.ndarray:
    """Each image's own verdict, ``(n,)`` bool: :func:`gate` on that image alone (its noise σ
    above ``threshold`` or its fraction of impulses above ``impulse_threshold``)."""
    x = np.asarray(images, dtype=np.float32)
    if x.ndim != 4 or len(x) == 0:
        raise ValueError(f"expected images (n, h, w, 3) with n >= 1, got shape {x.shape}")
    return np.asarray(
        [
            gate(im[None], threshold=threshold, impulse_threshold=impulse_threshold)["fired"]
            for im in x
        ],
        dtype=bool,
    )


def clean_verdicts(images, clean: dict) -> np.ndarray:
    """:func:`image_verdicts` under the thresholds of ``clean`` (a calibrated network's
    choice: :func:`clean_choice`, ``CalibResult.clean``): which images are predicted with
    the network's own statistics (True) rather than ``clean["stats"]``."""
    return image_verdicts(
        images, threshold=clean["threshold"], impulse_threshold=clean["impulse_threshold"]
    )


def with_statistics(variables, stats: dict) -> dict:
    """``variables`` with the running statistics of the blocks in ``stats`` (``{block:
    {"mean", "var"}}``, e.g. the source's shallow ones, :data:`CLEAN_KEY`) in place of
    their own; every other leaf, and ``variables`` itself, unchanged."""
    bs = variables["batch_stats"]
    missing = sorted(set(stats) - set(bs))
    if missing:
        raise ValueError(f"no BatchNorm block {missing} in the network's statistics")
    for k, v in stats.items():
        have = jax.tree.map(np.shape, bs[k])
        if jax.tree.map(np.shape, v) != have:
            raise ValueError(f"BatchNorm block {k!r}: statistics of shapes {have} expected")
    return {**variables, "batch_stats": {**bs, **stats}}


def clean_choice(meta: dict | None) -> dict | None:
    """How a loaded checkpoint chooses statistics per image (``evaluate.predict_chosen``'s
    ``clean``): ``{"stats", "threshold", "impulse_threshold"}`` from ``meta["noise_gate"]``
    (the thresholds the calibration ran with) and ``meta[CLEAN_KEY]`` (the source's shallow
    statistics, read from the checkpoint by ``pipeline.load_model``); None for a network
    that carries no second set (a source model, or one calibrated by another method)."""
    meta = meta or {}
    gate_meta, stats = meta.get("noise_gate"), meta.get(CLEAN_KEY)
    if not gate_meta or not stats:
        return None
    return {
        "stats": stats,
        "threshold": float(gate_meta["threshold"]),
        "impulse_threshold": float(gate_meta["impulse_threshold"]),
    }


def ungated(variables, meta: dict | None) -> tuple[dict, dict]:
    """A loaded checkpoint as a calibration starts from it: ``(variables', meta')``. For a
    network that carries a second set (:func:`clean_choice` of ``meta``), ``variables``
    with the source's shallow statistics in place of the gated ones, and ``meta`` without
    the second set and ``"noise_gate"`` (the new run's gate writes its own); any other
    network and meta unchanged. What ran the gate keeps every trained weight; the
    statistics the gate replaced come back."""
    choice = clean_choice(meta)
    if choice is None:
        return variables, dict(meta or {})
    rest = {k: v for k, v in meta.items() if k not in (CLEAN_KEY, "noise_gate")}
    return with_statistics(variables, choice["stats"]), rest


def check_blend(blend: str) -> str:
    """``blend`` if it is one of :data:`NOISE_BLENDS`, else a ``ValueError``."""
    if blend not in NOISE_BLENDS:
        raise ValueError(f"expected a noise blend in {NOISE_BLENDS}, got {blend!r}")
    return blend


def blend_weight(info: dict, *, blend: str = "ramp") -> float:
    """The weight α of the re-estimated statistics for a gate verdict ``info``
    (:func:`gate`): 0 where it did not fire; 1 under ``blend="full"`` or where impulses
    fired it; else (``"ramp"``, :data:`NOISE_BLENDS`) ``(σ − t) / ((F − 1) t)`` clipped to
    [0, 1], ``t`` the σ threshold and ``F`` :data:`NOISE_FULL_FACTOR`."""
    check_blend(blend)
    if not info["fired"]:
        return 0.0
    if blend == "full" or "impulse" in info["reasons"]:
        return 1.0
    t, sigma = float(info["threshold"]), float(info["noise_sigma"])
    return float(np.clip((sigma - t) / ((NOISE_FULL_FACTOR - 1.0) * t), 0.0, 1.0))


def blended(variables, target, layers: Sequence[str], alpha: float) -> dict:
    """``variables`` with the statistics of the blocks ``layers`` ``(1 − α) · own + α ·
    target``'s (``target``: the same network with them re-estimated, :func:`reestimate`),
    means and variances alike; α = 1 gives ``target``'s, α = 0 ``variables``' own."""
    own, new = variables["batch_stats"], target["batch_stats"]
    mix = {
        k: jax.tree.map(lambda s, t: (1.0 - alpha) * s + alpha * t, own[k], new[k]) for k in layers
    }
    return with_statistics(variables, mix)


def noise_prepass(
    model,
    variables,
    images,
    *,
    threshold: float = NOISE_THRESHOLD,
    impulse_threshold: float = IMPULSE_THRESHOLD,
    levels: int = SHALLOW_LEVELS,
    blend: str = "ramp",
) -> tuple[dict, dict]:
    """The gate and the re-estimation: ``(variables', info)``.

    ``info``: ``noise_sigma`` (the images' median :func:`noise_sigma`) and its
    ``threshold``; ``impulse_fraction`` (the median :func:`impulse_fraction`) and its
    ``impulse_threshold``; ``fired``; ``reasons`` (which measures were above their
    thresholds: ``"sigma"``, ``"impulse"``), ``layers`` (the blocks re-estimated;
    empty when the gate is silent, and then ``variables`` is returned as given) and
    ``alpha``, the weight of the re-estimated statistics (:func:`blend_weight` under
    ``blend``, :data:`NOISE_BLENDS`)."""
    check_blend(blend)
    x = np.asarray(images, dtype=np.float32)
    info = gate(x, threshold=threshold, impulse_threshold=impulse_threshold)
    info |= {"layers": [], "alpha": 0.0}
    if not info["fired"]:
        return variables, info
    layers = shallow_layers(model, variables["batch_stats"], levels=levels)
    alpha = blend_weight(info, blend=blend)
    info |= {"fired": True, "layers": list(layers), "alpha": alpha}
    target = reestimate(model, variables, x, layers)
    return (target if alpha == 1.0 else blended(variables, target, layers, alpha)), info
