"""Photometric domain shifts (jpanocal.shifts): formulas, noise statistics, determinism."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from skimage.util import random_noise

from jpanocal import shifts

H, W = 64, 128
RNG = np.random.default_rng(0)
IMAGE = RNG.uniform(0, 1, (H, W, 3)).astype(np.float32)


def test_low_light_is_three_quarters(maybe_jit):
    out = maybe_jit(shifts.low_light)(IMAGE)
    np.testing.assert_allclose(np.asarray(out), IMAGE.astype(np.float64) * 0.75, rtol=1e-6)


def test_white_balance_is_the_diagonal_matrix(maybe_jit):
    out = maybe_jit(shifts.white_balance)(IMAGE)
    ref = IMAGE.astype(np.float64) @ np.diag([0.7, 0.9, 0.8])
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-6)


def test_gamma_is_power_one_and_a_half(maybe_jit):
    from skimage.exposure import adjust_gamma

    out = np.asarray(maybe_jit(shifts.gamma)(IMAGE))
    np.testing.assert_allclose(out, IMAGE.astype(np.float64) ** 1.5, rtol=2e-6, atol=1e-7)
    np.testing.assert_allclose(
        out, adjust_gamma(IMAGE.astype(np.float64), 1.5), rtol=2e-6, atol=1e-7
    )
    assert np.all(out <= IMAGE + 1e-7)  # gamma 1.5 darkens


def test_gamma_guards_out_of_range_values():
    out = np.asarray(shifts.gamma(np.full((2, 2, 3), -0.1, np.float32)))
    assert np.all(np.isfinite(out)) and np.all(out == 0)


def _flat(value):
    return np.full((H, W, 3), value, np.float32)


@pytest.mark.parametrize("backend", ["skimage", "jax"])
def test_gaussian_noise_has_the_requested_variance(backend):
    img = _flat(0.5)  # far from the clip bounds (0.5 / 0.0707 ≈ 7 σ)
    out = np.asarray(shifts.gaussian(jax.random.key(1), img, backend=backend), np.float64)
    noise = out - 0.5
    # 24,576 samples: the relative standard error of a variance is sqrt(2/n) ≈ 0.9 %, so
    # 5 % is 5.5 standard errors (measured 0.1 % skimage, 0.5 % jax).
    assert abs(noise.var() / 0.005 - 1) < 0.05
    assert abs(noise.mean()) < 4 * np.sqrt(0.005 / noise.size)  # 4 standard errors


@pytest.mark.parametrize("backend", ["skimage", "jax"])
def test_speckle_noise_is_multiplicative_with_the_requested_variance(backend):
    img = _flat(0.3)  # clipping needs n > 2.3 (9.5 σ) or n < −1 (4 σ): negligible
    out = np.asarray(shifts.speckle(jax.random.key(2), img, backend=backend), np.float64)
    n = out / 0.3 - 1
    # As for the Gaussian noise: 5 % is 5.5 standard errors of the variance of 24,576
    # samples (measured 1.0 % skimage, 0.05 % jax).
    assert abs(n.var() / 0.06 - 1) < 0.05
    zero = np.asarray(shifts.speckle(jax.random.key(2), _flat(0.0), backend=backend))
    assert np.all(zero == 0)  # multiplicative: black stays black


@pytest.mark.parametrize("backend", ["skimage", "jax"])
def test_salt_and_pepper_flips_half_a_percent(backend):
    img = _flat(0.5)
    out = np.asarray(shifts.salt_pepper(jax.random.key(3), img, backend=backend))
    changed = out != 0.5
    n = changed.size
    # Binomial(n, 0.005): mean 123, std 11 → allow ±4 std.
    assert abs(changed.sum() - 0.005 * n) < 4 * np.sqrt(n * 0.005)
    assert set(np.unique(out[changed])) <= {0.0, 1.0}
    salt = (out[changed] == 1).mean()
    # Salt vs pepper is Binomial(~123, ½): a standard error of 0.045, so ±0.2 is 4.4 of
    # them (measured 0.47 skimage, 0.52 jax).
    assert 0.3 < salt < 0.7


def test_skimage_backend_is_random_noise_with_a_seed_from_the_key():
    key = jax.random.key(7)
    seed = int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max))
    ref = random_noise(IMAGE.astype(np.float64), mode="speckle", var=0.06, rng=seed, clip=True)
    np.testing.assert_allclose(np.asarray(shifts.speckle(key, IMAGE)), ref, atol=1e-6)


@pytest.mark.parametrize("fn", [shifts.speckle, shifts.gaussian, shifts.salt_pepper])
@pytest.mark.parametrize("backend", ["skimage", "jax"])
def test_noise_is_reproducible_from_the_key(fn, backend):
    a = np.asarray(fn(jax.random.key(5), IMAGE, backend=backend))
    b = np.asarray(fn(jax.random.key(5), IMAGE, backend=backend))
    c = np.asarray(fn(jax.random.key(6), IMAGE, backend=backend))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.dtype == np.float32 and a.min() >= 0 and a.max() <= 1


def test_jax_backend_jits_and_vmaps():
    keys = jax.random.split(jax.random.key(0), 3)
    imgs = jnp.stack([IMAGE] * 3)
    fn = lambda k, x: shifts.gaussian(k, x, backend="jax")
    batch = jax.jit(jax.vmap(fn))(keys, imgs)
    loop = jnp.stack([fn(k, x) for k, x in zip(keys, imgs, strict=True)])
    np.testing.assert_allclose(np.asarray(batch), np.asarray(loop), atol=1e-6)


def test_skimage_backend_refuses_a_traced_key():
    with pytest.raises(ValueError, match="concrete key"):
        jax.jit(lambda k: shifts.speckle(k, IMAGE))(jax.random.key(0))


@pytest.mark.parametrize(
    "domain", ["source", "dataset", "large", "small", "rotation", "low_camera"]
)
def test_apply_shift_is_identity_for_geometric_domains(domain):
    np.testing.assert_array_equal(
        np.asarray(shifts.apply_shift(jax.random.key(0), IMAGE, domain)), IMAGE
    )


def test_apply_shift_dispatches():
    key = jax.random.key(4)
    np.testing.assert_allclose(
        np.asarray(shifts.apply_shift(key, IMAGE, "low_light")),
        np.asarray(shifts.low_light(IMAGE)),
    )
    np.testing.assert_array_equal(
        np.asarray(shifts.apply_shift(key, IMAGE, "speckle")),
        np.asarray(shifts.speckle(key, IMAGE)),
    )
    np.testing.assert_array_equal(
        np.asarray(shifts.apply_shift(key, IMAGE, "gamma")), np.asarray(shifts.gamma(IMAGE))
    )


def test_bad_inputs():
    with pytest.raises(ValueError, match="expected domain"):
        shifts.apply_shift(jax.random.key(0), IMAGE, "fog")
    with pytest.raises(ValueError, match=r"expected image of shape \(h, w, C\), got \(64, 128\)"):
        shifts.low_light(IMAGE[..., 0])
    with pytest.raises(ValueError, match=r"expected image of shape \(h, w, 3\)"):
        shifts.gamma(np.zeros((4, 4, 2), np.float32))
    with pytest.raises(ValueError, match="floating dtype"):
        shifts.white_balance(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="backend"):
        shifts.gaussian(jax.random.key(0), IMAGE, backend="torch")
