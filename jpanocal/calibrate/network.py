"""Inference-mode calls of the depth network, shared by the step, the terms and evaluation.

BatchNorm stays in inference mode (running statistics frozen) in every call here, as in
the original; only the ``bn-stats`` method's step runs the network in train mode.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import numpy as np

__all__ = ["apply", "deepest_feature", "make_predict"]


def apply(model, params, batch_stats, x, *, features=False):
    """Inference-mode forward pass ``(B, h, w, 3) -> (B, h, w)``; optionally the bottleneck."""
    variables = {"params": params, "batch_stats": batch_stats}
    if not features:
        return model.apply(variables, x, train=False)
    out, inter = model.apply(
        variables, x, train=False, capture_intermediates=True, mutable=["intermediates"]
    )
    return out, deepest_feature(inter["intermediates"])


def deepest_feature(intermediates) -> jax.Array:
    """F^inter of the feature-consistency baseline: the captured activation with the
    smallest spatial size (the bottleneck of a UNet), the last one captured on ties."""
    best = None
    for leaf in jax.tree_util.tree_leaves(intermediates):
        if getattr(leaf, "ndim", 0) == 4 and leaf.shape[-1] > 1:
            size = leaf.shape[1] * leaf.shape[2]
            if best is None or size <= best.shape[1] * best.shape[2]:
                best = leaf
    if best is None:
        raise ValueError("expected the model to capture a 4-D intermediate activation")
    return best


def make_predict(model) -> Callable:
    """Jitted inference ``predict(variables, images (B, h, w, 3)) -> (B, h, w)``."""

    def predict(variables, images):
        return model.apply(variables, images, train=False)

    return jax.jit(predict)


@functools.lru_cache(maxsize=32)
def cached_predict(model) -> Callable:
    """:func:`make_predict`, compiled once per (hashable) model."""
    return make_predict(model)


@functools.lru_cache(maxsize=32)
def sharded_apply(model, devices: tuple):
    """A jitted inference call whose batch axis is sharded over ``devices``.

    Returns ``(fn, data_sharding, replicated_sharding)`` over a 1-D ``("data",)`` mesh.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(devices, dtype=object), ("data",))
    data = NamedSharding(mesh, PartitionSpec("data"))
    repl = NamedSharding(mesh, PartitionSpec())
    fn = jax.jit(lambda v, x: model.apply(v, x, train=False), out_shardings=data)
    return fn, data, repl
