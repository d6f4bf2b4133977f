"""save_pretrained / load_pretrained round trip and the missing-asset error."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jpanocal.models import load_pretrained, save_pretrained
from jpanocal.models.unet import create_model, init_variables


def test_round_trip_in_float16(tmp_path):
    model = create_model("tiny")
    v = init_variables(model, jax.random.key(1))
    save_pretrained(tmp_path / "m", model, v, {"h": 64, "w": 128, "seed": 0})
    model2, v2, meta = load_pretrained(tmp_path / "m")
    assert model2 == model and (meta["h"], meta["w"]) == (64, 128)
    for a, b in zip(jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(v2), strict=True):
        assert b.dtype == np.float32
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-7)  # float16 storage
    x = np.random.default_rng(0).uniform(0, 1, (1, 64, 128, 3)).astype(np.float32)
    apply = jax.jit(model.apply)
    np.testing.assert_allclose(apply(v2, x), apply(v, x), rtol=2e-2, atol=2e-2)


def test_missing_asset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no pretrained model 'nope'"):
        load_pretrained("nope")
    with pytest.raises(ValueError, match="'h' and 'w'"):
        save_pretrained(tmp_path, create_model("tiny"), {}, {})
