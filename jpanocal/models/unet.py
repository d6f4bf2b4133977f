"""The Pano3D depth UNet in Flax (DESIGN.md §4 "UNet (Pano3D)").

A faithful port of the UNet that the calibration paper adapts (Pano3D, Albanis et
al. 2021; the calibration repo's ``depth_estimation/omnidepth/unet/model.py``):

* encoder: for each ``f`` in ``features``, two blocks, then an antialiased max-pool;
* a block is conv3×3 (bias, zero padding 1) → ReLU → BatchNorm. The ReLU comes
  *before* the BN, as in the original's ``ReLu_BN``;
* antialiased max-pool: max-pool 3×3 stride 1 padding 1 (−∞ padding) → reflection
  pad 1 → depthwise [1,2,1]⊗[1,2,1]/16 blur at stride 2. The blur is fixed; torch
  stores it as the buffer ``down.down{f}.filter``, we compute it;
* bottleneck: two blocks ``features[-1] → bottleneck → bottleneck``;
* decoder, for each ``f`` in reversed ``features``: bilinear ×2 upsample
  (``align_corners=False``) → 1×1 conv ``2f → f`` without bias (the deepest level
  maps ``bottleneck → f``; the original assumes ``bottleneck == 2 * features[-1]``,
  true for ``pano3d`` and ``small``, not for ``tiny``) → concatenate
  ``[upsampled, skip]`` along channels (the original's order) → two blocks
  (``2f → f → f``);
* head: 1×1 conv ``features[0] → 1`` with bias → ReLU. The output is metric depth
  (metres, Euclidean ray length), no input normalisation (RGB in [0, 1]).

Layout is NHWC. Parameter names mirror the torch state-dict keys so that
``torch_import`` is a table lookup: ``enc32_0/conv/kernel`` ↔
``enc.enc_block32.enc32_0.conv.weight``, ``enc32_0/bn/scale`` ↔
``enc.enc_block32.enc32_0.activation.bn.weight``, ``bottleneck0``, ``up512`` ↔
``up.up512.1.weight``, ``dec512_0``, ``pred`` ↔ ``pred.conv``.

BatchNorm runs in inference mode by default (running statistics frozen, scale and
bias trainable), as in the original calibration. ``train=True`` uses batch
statistics and updates ``batch_stats`` (pass ``mutable=["batch_stats"]``); note that
Flax updates the running variance with the biased batch variance where torch uses
the unbiased one (a (n−1)/n factor, irrelevant at inference).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

#: ``preset -> (features, bottleneck)``. ``pano3d`` is the released architecture
#: (29,010,433 parameters); ``small`` keeps the bundled checkpoint a few MB;
#: ``tiny`` is for tests.
PRESETS: dict[str, tuple[tuple[int, ...], int]] = {
    "pano3d": ((32, 64, 128, 256, 512), 1024),
    "small": ((8, 16, 32, 64, 128), 256),
    "tiny": ((4, 8, 16, 32, 64), 64),
}

#: Native input size ``(h, w)`` of the released Pano3D weights.
NATIVE_SIZE = (256, 512)

# Torch BatchNorm2d defaults: momentum 0.1 on the new value is Flax momentum 0.9.
_BN_MOMENTUM = 0.9
_BN_EPSILON = 1e-5


#: The convolution implementations ``UNet.conv`` accepts (see the UNet docstring).
CONVS = ("default", "onednn")
#: What :func:`create_model` and ``jpanocal calibrate --conv`` accept: ``"auto"`` resolves
#: to one of :data:`CONVS` (:func:`resolve_conv`).
CONV_CHOICES = ("auto", *CONVS)
#: ``JPANOCAL_CONV=default`` (or ``onednn``) fixes what ``"auto"`` resolves to.
CONV_ENV = "JPANOCAL_CONV"

_log = logging.getLogger("jpanocal")
_fallback_said: list[str] = []


#: Implementations that were removed, and what their name now says (issue 13).
_REMOVED = {
    # Slower than "default" at every measured size, with 2-3x the compile time
    # (BENCHMARKS.md, "fastconv's fate"; docs/decisions.md).
    "fast": 'conv="fast" was removed: it was slower than conv="default" at every measured '
    'size; use conv="auto" (oneDNN where it runs) or "default" (docs/decisions.md)',
}


def _checked(conv: str, choices: tuple[str, ...], what: str = "conv") -> str:
    """``conv`` if it is one of ``choices``; a removed name says so, any other raises."""
    if conv in _REMOVED:
        raise ValueError(_REMOVED[conv])
    if conv not in choices:
        raise ValueError(f"expected {what} to be one of {choices}, got {conv!r}")
    return conv


def resolve_conv(conv: str | None) -> str:
    """The convolution implementation ``conv`` stands for: one of :data:`CONVS`.

    ``"auto"`` (or None) is the fastest correct path here (issue 19): ``"onednn"`` on the
    CPU backend where oneDNN is installed and its extension builds
    (``jpanocal.models.onednn.available``; the wheels come with ``pip install jpanocal`` on
    x86-64 Linux), else ``"default"`` (XLA's convolutions), said once per process in one
    log line with the reason. ``$JPANOCAL_CONV`` overrides what ``"auto"`` picks.
    Measured: BENCHMARKS.md, "UNet training on CPU" (oneDNN 0.89-0.96x torch's Adam step,
    XLA's about 2x); docs/decisions.md.
    """
    if conv is None or conv == "auto":
        env = os.environ.get(CONV_ENV, "").strip()
        if env:
            return _checked(env, CONVS, f"${CONV_ENV}")
        if jax.default_backend() != "cpu":
            return "default"  # a custom call has no GPU lowering
        from jpanocal.models import onednn

        if onednn.available():
            return "onednn"
        if not _fallback_said:
            _fallback_said.append(onednn.status())
            _log.warning(
                "jpanocal: oneDNN convolutions %s; using XLA's (conv='default')",
                _fallback_said[0],
            )
        return "default"
    return _checked(conv, CONV_CHOICES)


def _conv_cls(conv: str):
    if _checked(conv, CONVS) == "default":
        return nn.Conv
    from jpanocal.models.onednn import OneDNNConv

    return OneDNNConv


class Block(nn.Module):
    """conv3×3 (bias, zero padding 1) → ReLU → BatchNorm, NHWC."""

    features: int
    conv: str = "default"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Float[Array, "b h w c"], train: bool = False) -> Float[Array, "b h w f"]:
        conv = _conv_cls(self.conv)
        x = conv(
            self.features,
            (3, 3),
            padding=((1, 1), (1, 1)),
            use_bias=True,
            dtype=self.dtype,
            name="conv",
        )(x)
        x = nn.relu(x)
        return nn.BatchNorm(
            use_running_average=not train,
            momentum=_BN_MOMENTUM,
            epsilon=_BN_EPSILON,
            dtype=self.dtype,
            name="bn",
        )(x)


def _window_views(x: Array, fill: float) -> list[Array]:
    """The nine 3×3-window offsets of ``x`` (padded by 1 with ``fill``), in row-major order."""
    h, w = x.shape[1], x.shape[2]
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=fill)
    return [xp[:, i : i + h, j : j + w] for i in range(3) for j in range(3)]


@jax.custom_jvp
def _max_pool3(x: Array) -> Array:
    """Dense 3×3 max-pool, stride 1, −∞ padding 1 (torch ``MaxPool2d(3, 1, 1)``)."""
    return nn.max_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)))


@_max_pool3.defjvp
def _max_pool3_jvp(primals, tangents):
    # The derivative routes each output to the first maximum of its window in row-major
    # order (torch's and XLA's rule on ties; ties are common here, after ReLU → BN).
    # Written as nine masked shifts, elementwise work that XLA fuses; its transpose (the
    # VJP) is nine masked pads. XLA's own VJP of the max reduce-window is a variadic
    # reduce-window + iota + scatter, ~2× slower (experiments/bench_maxpool.py). The
    # gradients are bitwise equal to it (tests/test_unet.py).
    (x,), (dx,) = primals, tangents
    y = _max_pool3(x)
    taken, dy = None, None
    for win, dwin in zip(_window_views(x, -jnp.inf), _window_views(dx, 0.0), strict=True):
        first = win == y if taken is None else (win == y) & ~taken
        taken = first if taken is None else taken | first
        part = jnp.where(first, dwin, 0.0)
        dy = part if dy is None else dy + part
    return y, dy


def antialiased_max_pool(
    x: Float[Array, "b h w c"], *, dense_max=None
) -> Float[Array, "b h//2 w//2 c"]:
    """Pano3D's ``AntialiasedMaxPool2d(kernel_size=3)``: dense max, reflect pad, blur, stride 2.

    The depthwise [1,2,1]⊗[1,2,1]/16 filter is separable, so it is applied as two
    strided 1-D passes (elementwise work only) instead of a grouped convolution;
    the result equals torch's 3×3 grouped conv up to float rounding. ``dense_max``
    replaces the dense 3×3 max (default ``_max_pool3``; ``UNet(conv="onednn")`` passes
    ``jpanocal.models.onednn.max_pool3``, same values and tie rule).
    """
    pooled = (dense_max or _max_pool3)(x)
    p = jnp.pad(pooled, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
    h, w = x.shape[1], x.shape[2]
    # Output row i covers padded rows 2i, 2i+1, 2i+2 (torch: kernel 3, stride 2).
    rows = 0.25 * p[:, 0:h:2] + 0.5 * p[:, 1 : h + 1 : 2] + 0.25 * p[:, 2 : h + 2 : 2]
    return (
        0.25 * rows[:, :, 0:w:2]
        + 0.5 * rows[:, :, 1 : w + 1 : 2]
        + 0.25 * rows[:, :, 2 : w + 2 : 2]
    )


def _upsample_axis(x: Array, axis: int) -> Array:
    # Half-pixel ×2 (torch align_corners=False): output 2i samples input i − 1/4,
    # output 2i+1 samples i + 1/4; the source index is clamped at the borders,
    # which is edge replication of the neighbour.
    n = x.shape[axis]
    prev = jnp.concatenate(
        [jax.lax.slice_in_dim(x, 0, 1, axis=axis), jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)],
        axis=axis,
    )
    nxt = jnp.concatenate(
        [jax.lax.slice_in_dim(x, 1, n, axis=axis), jax.lax.slice_in_dim(x, n - 1, n, axis=axis)],
        axis=axis,
    )
    even = 0.25 * prev + 0.75 * x
    odd = 0.75 * x + 0.25 * nxt
    out = jnp.stack([even, odd], axis=axis + 1)
    shape = list(x.shape)
    shape[axis] = 2 * n
    return out.reshape(shape)


def upsample_bilinear2x(x: Float[Array, "b h w c"]) -> Float[Array, "b 2*h 2*w c"]:
    """Bilinear ×2 upsampling with torch ``F.interpolate(..., align_corners=False)`` semantics."""
    return _upsample_axis(_upsample_axis(x, 1), 2)


def _check_input(x) -> None:
    shape = tuple(x.shape)
    if len(shape) != 4 or shape[-1] != 3:
        raise ValueError(f"expected x of shape (B, h, w, 3) (NHWC RGB), got {shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"expected x to have a floating dtype (RGB in [0, 1]), got {x.dtype}")
    _, h, w, _ = shape
    if h % 32 or w % 32 or h == 0 or w == 0:
        raise ValueError(
            f"expected x with h and w positive multiples of 32 (five 2× downsamplings), "
            f"got h={h}, w={w}"
        )


class UNet(nn.Module):
    """The Pano3D UNet. ``apply(variables, x (B,h,w,3), train=False) -> (B,h,w)`` depth in metres.

    Attributes:
      features: encoder channels per level, shallow to deep (Pano3D: 32…512).
      bottleneck: bottleneck channels (Pano3D: 1024).
      conv: which implementation runs the convolutions; both have the same parameters
        and compute the same function (gradients within float32 summation order,
        ``tests/test_onednn.py``):

        * ``"default"``: ``nn.Conv`` (XLA's convolutions; every backend);
        * ``"onednn"``: ``jpanocal.models.onednn.OneDNNConv`` for every conv (3×3 and
          1×1), forward, input and weight gradients, and ``onednn.max_pool3`` for the
          dense max-pool, as oneDNN custom calls. CPU and float32 only, reverse-mode
          autodiff only; needs Intel's oneDNN wheels (core dependencies on x86-64 Linux)
          and a C++ compiler (built on first use).

        ``create_model`` resolves ``"auto"`` to one of them (:func:`resolve_conv`). The
        former ``"fast"`` (an XLA rewrite of the 3×3 weight gradient) was removed: slower
        than ``"default"`` at every measured size. Measured on the 2-core Xeon (jax
        0.10.2, BENCHMARKS.md "UNet training on CPU"), the pano3d B=4 256×512 Adam step
        relative to torch channels_last in the same process: about 2.1 (default) and
        0.89–0.96 (onednn).
      dtype: computation dtype (float32; float64 only to prove exact parity in tests).

    ``x`` is NHWC RGB in [0, 1], float, with ``h`` and ``w`` divisible by 32
    (native 256×512). Variables are ``{"params", "batch_stats"}``.
    """

    features: Sequence[int] = PRESETS["pano3d"][0]
    bottleneck: int = PRESETS["pano3d"][1]
    conv: str = "default"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Float[Array, "b h w 3"], train: bool = False) -> Float[Array, "b h w"]:
        _check_input(x)
        # Raises for an unknown (or the removed "fast") conv; conv="onednn" runs the 1×1
        # convolutions in oneDNN too.
        conv1 = _conv_cls(self.conv)
        dense_max = None
        if self.conv == "onednn":  # its dense max-pool too (same values and tie rule)
            from jpanocal.models.onednn import max_pool3 as dense_max
        x = x.astype(self.dtype)
        skips = []
        for f in self.features:
            for i in range(2):
                x = Block(f, self.conv, self.dtype, name=f"enc{f}_{i}")(x, train)
            skips.append(x)
            x = antialiased_max_pool(x, dense_max=dense_max)
        for i in range(2):
            x = Block(self.bottleneck, self.conv, self.dtype, name=f"bottleneck{i}")(x, train)
        for f, skip in zip(reversed(self.features), reversed(skips), strict=True):
            x = upsample_bilinear2x(x)
            x = conv1(f, (1, 1), use_bias=False, dtype=self.dtype, name=f"up{f}")(x)
            x = jnp.concatenate([x, skip], axis=-1)
            for i in range(2):
                x = Block(f, self.conv, self.dtype, name=f"dec{f}_{i}")(x, train)
        x = conv1(1, (1, 1), use_bias=True, dtype=self.dtype, name="pred")(x)
        return nn.relu(x[..., 0])


def create_model(preset: str, **overrides: Any) -> UNet:
    """A ``UNet`` from a preset name (``pano3d``, ``small``, ``tiny``); fields may be overridden.

    ``conv`` defaults to ``"auto"``: oneDNN's convolutions where they run here, else
    XLA's (:func:`resolve_conv`). The weights are the same for every ``conv``.
    """
    if preset not in PRESETS:
        raise ValueError(f"expected preset to be one of {sorted(PRESETS)}, got {preset!r}")
    features, bottleneck = PRESETS[preset]
    fields = {"features": features, "bottleneck": bottleneck, **overrides}
    fields["conv"] = resolve_conv(fields.get("conv", "auto"))
    unknown = set(fields) - {f.name for f in dataclasses.fields(UNet)} - {"parent", "name"}
    if unknown:
        raise ValueError(f"unknown UNet fields {sorted(unknown)}")
    fields["features"] = tuple(int(f) for f in fields["features"])
    return UNet(**fields)


def model_config(model: UNet) -> dict[str, Any]:
    """The JSON-serialisable fields that define ``model``'s variables (and its preset name, if any)."""
    cfg = {"features": [int(f) for f in model.features], "bottleneck": int(model.bottleneck)}
    preset = next(
        (
            k
            for k, (f, b) in PRESETS.items()
            if tuple(cfg["features"]) == f and cfg["bottleneck"] == b
        ),
        None,
    )
    return {"preset": preset, **cfg, "conv": model.conv}


def init_variables(key: Array, model: UNet, *, h: int = 64, w: int = 128) -> dict[str, Any]:
    """Initial ``{"params", "batch_stats"}`` for ``model`` (shapes do not depend on ``h, w``)."""
    x = jnp.zeros((1, h, w, 3), jnp.float32)
    # Jitted (op by op, even the tiny preset takes 25 s), and compiled without XLA's
    # backend optimisations: the program is hundreds of independent threefry draws that
    # run once, so optimising them costs more than it saves (tiny/small: 10 s → 2.5 s to
    # compile; pano3d: 8 s → 5.5 s in all). The draws can differ from an optimised build
    # in the last bit of a few values.
    init = lambda k: model.init(k, x, train=False)
    if isinstance(key, jax.core.Tracer):
        # Already inside a trace (jit, eval_shape): compiler options only apply to a
        # top-level jit, and the caller's compilation covers this one.
        return dict(init(key))
    return dict(jax.jit(init, compiler_options={"xla_backend_optimization_level": 0})(key))


def count_params(params: Any) -> int:
    """Number of trainable scalars (torch's ``sum(p.numel() for p in model.parameters())``)."""
    return int(sum(math.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))


__all__ = [
    "NATIVE_SIZE",
    "PRESETS",
    "Block",
    "UNet",
    "antialiased_max_pool",
    "count_params",
    "create_model",
    "init_variables",
    "model_config",
    "upsample_bilinear2x",
]
