"""augment part 1: the scene-scale trigger and A(I, D̂) (Eq. 7)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal import augment, stretch, warp

H, W = 32, 64
# compiled once per static configuration and shared by the tests below
jsynth = jax.jit(augment.synthesize, static_argnames=("direction", "mode"))


def scene(depth_value, seed=0):
    rng = np.random.default_rng(seed)
    img = jnp.asarray(rng.random((H, W, 3)), jnp.float32)
    d = jnp.asarray(depth_value * rng.uniform(0.9, 1.1, (H, W)), jnp.float32)
    return img, d


@pytest.mark.parametrize(
    "value,trigger,expect",
    [
        (0.8, "log", (False, True)),  # mean ln ≈ -0.22 < 0.1
        (2.0, "log", (False, False)),  # ≈ 0.69
        (3.0, "log", (True, False)),  # ≈ 1.10 > 0.9
        (0.8, "mean", (False, True)),  # < δ1 = 1
        (2.0, "mean", (False, False)),
        (3.0, "mean", (True, False)),  # > δ2 = 2.5
    ],
)
def test_scene_scale(value, trigger, expect, maybe_jit):
    _, d = scene(value)
    large, small = maybe_jit(lambda d: augment.scene_scale(d, trigger=trigger))(d)
    assert (bool(large), bool(small)) == expect


def test_scene_scale_ignores_invalid_and_empty():
    d = np.full((H, W), 3.0, np.float32)
    d[:, : W // 2] = 0.0
    d[0, -1], d[1, -1] = np.nan, -5.0
    assert tuple(map(bool, augment.scene_scale(d))) == (True, False)
    empty = np.zeros((H, W), np.float32)
    assert tuple(map(bool, augment.scene_scale(empty))) == (False, False)


@pytest.mark.parametrize(
    "value,direction,lo,hi",
    [
        (3.0, "code", 1.953125, 2.44140625),
        (0.8, "code", 0.4096, 0.512),
        (3.0, "paper", 0.64, 0.8),
        (0.8, "paper", 1.25, 1.5625),
    ],
)
def test_stretch_branches(value, direction, lo, hi):
    img, d = scene(value)
    for seed in range(3):
        key = jax.random.key(seed)
        p = augment.synthesis_params(key, d, direction=direction)
        assert bool(p.stretched)
        assert lo - 1e-6 <= float(p.k) <= hi + 1e-6
        # jit vs eager: float32 reassociation, ~2e-6
        out = jsynth(key, img, d, direction=direction)
        np.testing.assert_allclose(out, stretch.stretch_image(img, p.k), atol=1e-5)


def test_medium_scene_is_warped(maybe_jit):
    img, d = scene(2.0)
    key = jax.random.key(7)
    p = augment.synthesis_params(key, d)
    assert not bool(p.stretched) and float(p.k) == 1.0
    assert np.abs(np.asarray(p.t)).max() <= 0.5
    for mode in ("soft", "zbuffer"):
        out = maybe_jit(lambda k, i, d, mode=mode: augment.synthesize(k, i, d, mode=mode))(
            key, img, d
        )
        ref = warp.warp(img, d, p.R, p.t, mode=mode).image
        # jit vs eager reassociate the float32 projection: ~6e-5 on a few pixels
        np.testing.assert_allclose(out, ref, atol=2e-4)


def test_vmapped_mixed_batch_equals_per_sample_calls():
    pairs = [scene(v, s) for s, v in enumerate((0.8, 2.0, 3.0))]
    imgs = jnp.stack([p[0] for p in pairs])
    ds = jnp.stack([p[1] for p in pairs])
    keys = jax.random.split(jax.random.key(1), 3)
    batched = jax.jit(jax.vmap(augment.synthesize))(keys, imgs, ds)
    branches = jax.vmap(augment.synthesis_params)(keys, ds).stretched
    assert list(map(bool, branches)) == [True, False, True]
    for b in range(3):
        np.testing.assert_allclose(batched[b], jsynth(keys[b], imgs[b], ds[b]), atol=1e-6)


def test_pose_ranges_are_forwarded():
    _, d = scene(2.0)
    p = augment.synthesis_params(
        jax.random.key(0), d, max_translation=(0.0, 0.0, 0.0), yaw_range=(0.0, 0.0)
    )
    np.testing.assert_allclose(p.R, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(p.t, 0.0)


def test_bad_input_raises():
    img, d = scene(2.0)
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="trigger"):
        augment.synthesize(key, img, d, trigger="median")
    with pytest.raises(ValueError, match="direction"):
        augment.synthesize(key, img, d, direction="up")
    with pytest.raises(ValueError, match=r"depth of shape \(32, 64\)"):
        augment.synthesize(key, img, d[:16])
    with pytest.raises(ValueError, match=r"image of shape \(h, w, C\)"):
        augment.synthesize(key, img[..., 0], d)
    with pytest.raises(ValueError, match="floating"):
        augment.scene_scale(np.ones((4, 4), np.int32))
