"""save_pretrained / load_pretrained round trip and the missing-asset error."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jpanocal.models import load_pretrained, save_pretrained
from jpanocal.models.unet import create_model, init_variables


def test_round_trip_in_float16(tmp_path):
    model = create_model("tiny")
    v = init_variables(jax.random.key(1), model)
    save_pretrained(tmp_path / "m", model, v, {"h": 64, "w": 128, "seed": 0})
    model2, v2, meta = load_pretrained(tmp_path / "m")
    assert model2 == model and (meta["h"], meta["w"]) == (64, 128)
    # float16 has an 11-bit significand: round-to-nearest moves a normal number by at most
    # 2^-11 of itself, and a subnormal one (|x| < 2^-14) by at most half the subnormal
    # spacing, 2^-25. The loaded weights are exactly the float16 roundings (widened back to
    # float32 without error), so both are checked: the bound and the exact values.
    for a, b in zip(jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(v2), strict=True):
        a = np.asarray(a)
        assert b.dtype == np.float32
        np.testing.assert_array_equal(b, a.astype(np.float16).astype(np.float32))
        assert np.all(np.abs(b - a) <= 2.0**-11 * np.abs(a) + 2.0**-25)
    x = np.random.default_rng(0).uniform(0, 1, (1, 64, 128, 3)).astype(np.float32)
    apply = jax.jit(model.apply)
    ref, got = np.asarray(apply(v, x)), np.asarray(apply(v2, x))
    # The outputs are small (max ~0.15 here: a random-init network) and a ReLU head makes
    # many exactly 0, so a relative tolerance per pixel means nothing; the error is bounded
    # against the output scale instead. Each weight carries a relative error ≤ u = 2^-11;
    # through the 28 conv layers these partly cancel: measured max |Δ| / max |y| = 1.2e-3
    # (2.4 u) for this seed and input, 0.6–1.2e-3 over init seeds 1–3 and two inputs. 8 u
    # (3.9e-3 of the output scale) leaves a factor of 3 above the worst seen; the old
    # atol=2e-2 was 13% of the output range and would have passed a broken round trip.
    scale = float(np.abs(ref).max())
    assert 0.05 < scale < 1.0  # the regime the bound was measured in
    np.testing.assert_allclose(got, ref, rtol=0, atol=8 * 2.0**-11 * scale)
    # And float16 storage does change the outputs (the comparison is not vacuous).
    assert np.abs(got - ref).max() > 0


def test_missing_asset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no pretrained model 'nope'"):
        load_pretrained("nope")
    with pytest.raises(ValueError, match="'h' and 'w'"):
        save_pretrained(tmp_path, create_model("tiny"), {}, {})
