"""experiments/bn_gate.py's statistic against closed forms."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import _standins  # noqa: E402
import bn_gate as G  # noqa: E402


def test_layer_shifts_by_closed_form():
    model = _standins.mini_model()
    variables = dict(model.init(jax.random.key(0), jnp.zeros((1, 32, 64, 3)), train=False))
    image = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (32, 64, 3)), jnp.float32)
    # In train mode the forward pass normalises with the image's own statistics, so they do
    # not depend on the running ones: running = the image's own gives zero divergence.
    own = G.layer_stats(model, variables, image)
    same = {**variables, "batch_stats": own}
    np.testing.assert_allclose(np.asarray(G.layer_shifts(model, same, image)), 0.0, atol=1e-3)
    # Running variance twice the image's, same mean: per channel 0.5 · (1/2 + 2) − 1 = 1/4,
    # and so is each layer's median over channels (a channel the image leaves at 0 has
    # both variances at eps and a divergence near 0, but such channels are a minority).
    doubled = jax.tree_util.tree_map(lambda x: np.asarray(x), own)
    for path, _ in G._layers(doubled):
        G._get(doubled, path)["var"] = 2.0 * G._get(doubled, path)["var"]
    got = np.asarray(G.layer_shifts(model, {**variables, "batch_stats": doubled}, image))
    assert got.shape == (len(list(G._layers(own))),)
    np.testing.assert_allclose(got, 0.25, atol=2e-3)
    # Running mean one image standard deviation away, same variance: 0.5 · (1 + 1 + 2) − 1 = 1.
    moved = jax.tree_util.tree_map(lambda x: np.asarray(x), own)
    for path, _ in G._layers(moved):
        node = G._get(moved, path)
        node["mean"] = node["mean"] + np.sqrt(np.maximum(node["var"], 0.0) + 1e-5)
    got = np.asarray(G.layer_shifts(model, {**variables, "batch_stats": moved}, image))
    np.testing.assert_allclose(got, 1.0, atol=1e-2)
