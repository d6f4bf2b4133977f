"""The ``nn.Conv``-shaped module of the custom convolutions, and its padding spec.

``onednn.OneDNNConv`` (oneDNN custom calls) subclasses :class:`Conv2D`, which owns the
parameters (``kernel`` (kh, kw, ci, features) HWIO, ``bias`` (features,)), the
initialisers and the call convention of ``flax.linen.Conv`` (stride 1, no dilation, no
groups), so checkpoints and the torch weight bridge do not depend on the choice. (The
removed ``fastconv.FastConv`` was the other subclass.)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["Conv2D", "Pads", "normalise_padding"]

#: Explicit zero padding ``((top, bottom), (left, right))``.
Pads = tuple[tuple[int, int], tuple[int, int]]


def normalise_padding(padding: Any, kernel_size: tuple[int, int]) -> Pads:
    """``"SAME"``, ``"VALID"``, an int or two ``(low, high)`` pairs, as explicit :data:`Pads`."""
    if isinstance(padding, str):
        if padding.upper() == "VALID":
            return ((0, 0), (0, 0))
        if padding.upper() == "SAME":
            return tuple(((k - 1) // 2, k - 1 - (k - 1) // 2) for k in kernel_size)  # type: ignore[return-value]
        raise ValueError(f"expected padding 'SAME', 'VALID', an int or pairs, got {padding!r}")
    if isinstance(padding, int):
        padding = ((padding, padding), (padding, padding))
    pairs = tuple(
        tuple(int(v) for v in p) if isinstance(p, Sequence) else (int(p), int(p)) for p in padding
    )
    if len(pairs) != 2 or any(len(p) != 2 for p in pairs):
        raise ValueError(f"expected padding as two (low, high) pairs, got {padding!r}")
    if any(v < 0 for p in pairs for v in p):
        raise ValueError(f"expected non-negative padding, got {padding!r}")
    return pairs  # type: ignore[return-value]


class Conv2D(nn.Module):
    """``nn.Conv`` (stride 1, no dilation, no groups) over a pluggable convolution.

    Same parameters, default initialisers and call as ``nn.Conv``:
    ``x (..., h, w, ci) -> (..., ho, wo, features)``. Subclasses implement
    ``_conv2d(x (n, h, w, ci), kernel (kh, kw, ci, co), padding) -> (n, ho, wo, co)``.
    """

    features: int
    kernel_size: Sequence[int] = (3, 3)
    padding: Any = "SAME"
    use_bias: bool = True
    dtype: Any = None
    param_dtype: Any = jnp.float32
    kernel_init: Any = nn.initializers.lecun_normal()
    bias_init: Any = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: Float[Array, "... h w ci"]) -> Float[Array, "... ho wo co"]:
        if x.ndim < 3:
            raise ValueError(f"expected x of shape (..., h, w, ci), got {tuple(x.shape)}")
        ks = tuple(int(k) for k in self.kernel_size)
        if len(ks) != 2:
            raise ValueError(f"expected a 2-d kernel_size, got {self.kernel_size!r}")
        kernel = self.param(
            "kernel", self.kernel_init, (*ks, x.shape[-1], self.features), self.param_dtype
        )
        bias = (
            self.param("bias", self.bias_init, (self.features,), self.param_dtype)
            if self.use_bias
            else None
        )
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        lead = x.shape[:-3]
        y = self._conv2d(x.reshape((-1, *x.shape[-3:])), kernel, self.padding)
        y = y.reshape((*lead, *y.shape[1:]))
        if bias is not None:
            y = y + bias.reshape((1,) * (y.ndim - 1) + (-1,))
        return y

    def _conv2d(self, x, kernel, padding):
        raise NotImplementedError
