"""The source level: ``LossConfig.level="source"``, the exact scale anchor of issue 14.

The Chamfer and normal terms pull the prediction inwards (BENCHMARKS.md, "Drift study"),
and even with their scale gradient removed (``geometry_scale="frozen"``) Adam's
per-parameter step sizes and the coupled weight decay still move the global level
(measured: with only the geometric terms' scale frozen, at lr 1e-4, mean ln D̂ still
drifted −0.003 to −0.10 on the source control). With ``level="source"``, after every step the network's output is
rescaled so that, on that step's panoramas where the stretch loss is silent, its mean
``ln D̂`` equals the frozen reference network's (the source weights, or the network at
the start of the epoch, which was itself re-levelled). Where the stretch loss fires the
scale is the stretch loss's to set, and those panoramas are left out; a batch where it
fires everywhere is not re-levelled. :func:`jpanocal.calibrate.step.make_step` applies
:func:`relevel` inside the compiled step, after an accepted update, so every loop that
drives the step (online, offline, navigation's calibration in the loop) gets it; its
metrics report ``level_shift``. The cost is two inference passes on the batch.

The rescaling is exact: the depth head is a convolution with one output channel
followed by ReLU, which is positively homogeneous, so multiplying the head's kernel
and bias by ``s > 0`` multiplies every prediction by ``s``. :func:`head_path` finds that
convolution (the only parameter collection with a one-channel ``kernel``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax.core import unfreeze

from jpanocal import equirect, losses
from jpanocal.calibrate.config import CalibConfig
from jpanocal.calibrate.methods import resolve
from jpanocal.calibrate.network import apply
from jpanocal.calibrate.terms import batch_stretch_factors

__all__ = [
    "LEVELS",
    "check_level",
    "head_path",
    "image_levels",
    "level_shift",
    "make_relevel",
    "relevel",
    "scale_head",
]

#: ``LossConfig.level``: "learned" (parity: the losses set the level) or "source".
LEVELS = ("learned", "source")


def check_level(level: str) -> None:
    if level not in LEVELS:
        raise ValueError(f"expected level in {LEVELS}, got {level!r}")


def head_path(params) -> str:
    """The name of the depth head: the one top-level module whose kernel has one output."""
    names = [
        k
        for k, v in unfreeze(params).items()
        if isinstance(v, dict) and "kernel" in v and v["kernel"].shape[-1] == 1
    ]
    if len(names) != 1:
        raise ValueError(
            "level='source' needs a network whose depth head is one top-level convolution "
            f"with a single output channel (followed by ReLU); found {names or 'none'}"
        )
    return names[0]


def scale_head(params, s):
    """``params`` with the depth head's kernel and bias multiplied by ``s`` (> 0)."""
    params = unfreeze(params)
    name = head_path(params)
    params[name] = {k: v * jnp.asarray(s, v.dtype) for k, v in params[name].items()}
    return params


def image_levels(depth) -> tuple[jax.Array, jax.Array]:
    """Per panorama of ``depth (B, h, w)``: mean ``ln D`` over valid pixels, and whether
    it has a valid pixel."""

    def one(d):
        v, ok = equirect.valid_depth(d)
        return losses.masked_log_mean(v, ok), jnp.any(ok)

    return jax.vmap(one)(depth)


def level_shift(model, config, state, batch) -> jax.Array:
    """The change of ``ln D̂`` that brings the network's mean ``ln D̂`` on
    ``batch["image"]``'s valid panoramas where the stretch loss is silent (on the
    reference's prediction, with the trigger of ``config``, a ``LossConfig``) to the
    reference network's; 0 when no panorama qualifies."""
    images, valid = batch["image"], batch["valid"]
    ref = apply(model, state.ref_params, state.ref_batch_stats, images)
    cur = apply(model, state.params, state.batch_stats, images)
    l_ref, ok_ref = image_levels(ref)
    l_cur, ok_cur = image_levels(cur)
    _, fires = batch_stretch_factors(ref, config)
    use = valid & ok_ref & ok_cur & ~fires
    n = jnp.sum(use)
    shift = jnp.sum(jnp.where(use, l_ref - l_cur, 0.0)) / jnp.maximum(n, 1)
    return jnp.where((n > 0) & jnp.isfinite(shift), shift, 0.0)


def relevel(model, config, state, batch, *, apply_if=True):
    """``(state, shift)``: ``state`` with its depth head rescaled by ``exp(shift)``,
    ``shift = level_shift(…)`` (0 where ``apply_if`` is False: a rejected update).
    Pure: :func:`jpanocal.calibrate.step.make_step` calls it inside the compiled step."""
    shift = jnp.where(apply_if, level_shift(model, config, state, batch), 0.0)
    return state._replace(params=scale_head(state.params, jnp.exp(shift))), shift


def make_relevel(model, config: CalibConfig) -> Callable:
    """:func:`relevel` for ``config``'s method and loss settings, compiled:
    ``relevel(state, batch) -> (state, shift)`` (a factory, like ``make_step``)."""
    lc = resolve(config).loss
    return jax.jit(lambda state, batch: relevel(model, lc, state, batch), donate_argnums=0)
