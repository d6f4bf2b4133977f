"""Panorama stretching (Eq. 2–3) against an analytic box room and the original's algorithm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import equirect as eq
from jpanocal import losses, stretch

LO = np.array([-2.0, -1.5, -1.2])
HI = np.array([3.0, 2.5, 1.4])
KS = [0.45, 0.8, 1.5625, 2.2]


def box(h, w, k=1.0):
    s = np.array([k, k, 1.0])
    return oracles.box_depth(oracles.rays(h, w), LO * s, HI * s)


def smooth_field(h, w, seed=0):
    """A smooth positive field over the sphere (low-order terms of the ray components)."""
    rng = np.random.default_rng(seed)
    r = oracles.rays(h, w)
    c = rng.normal(size=(3, 3))
    return 2.0 + 0.5 * np.tanh(r @ c[0]) + 0.3 * (r @ c[1]) * (r @ c[2])


@pytest.mark.parametrize("k", KS)
def test_stretched_box_is_the_box_stretched(k, maybe_jit):
    # The key property: S_dpt^k of the box [lo, hi] is the depth of the box scaled by k
    # in x and y. Bilinear resampling of the piecewise-smooth depth limits the accuracy,
    # at 64x128 the median is ~3e-4; the issue asks for < 1e-3 off the pole rows.
    h, w = 64, 128
    out = np.asarray(maybe_jit(stretch.stretch_depth)(jnp.asarray(box(h, w), jnp.float32), k))
    ref = box(h, w, k)
    rel = np.abs(out - ref) / ref
    assert np.median(rel[2:-2]) < 1e-3
    # and it is the same scene: the points of the stretched map lie on the stretched box
    pts = np.asarray(eq.backproject(jnp.asarray(out)))[2:-2]
    lo, hi = LO * [k, k, 1], HI * [k, k, 1]
    gap = np.minimum(np.abs(pts - lo), np.abs(pts - hi)).min(axis=-1)
    # the same resampling error measured as a distance to the walls (observed ~3e-4)
    assert np.median(gap) < 2e-3 * np.median(ref)


def test_parity_mode_is_the_original_and_worse_on_the_box():
    h, w = 32, 64
    d = box(h, w)
    img = np.random.default_rng(0).random((h, w, 3))
    for k in (0.64, 1.5625):
        out = stretch.stretch_image(jnp.asarray(img, jnp.float32), k, parity=True)
        # float32 source rows (values up to 32, ulp 3.8e-6, plus float32 trig) are off
        # by a few 1e-6 px, and the random image changes by up to 1 per row
        # (observed 2.4e-6)
        np.testing.assert_allclose(out, oracles.pano_stretch_original(img, k), atol=2e-5)
        dep = stretch.stretch_depth(jnp.asarray(d, jnp.float32), k, parity=True)
        ref = (
            oracles.pano_stretch_original(d, k)
            * oracles.stretch_range_factor_original(h, k)[:, None]
        )
        # the same row error times the box depth's slope (up to ~10% per row near the
        # box's edges), plus the float32 factor (observed 4e-7)
        np.testing.assert_allclose(dep, ref, rtol=2e-5)
        # the end-point angles and the row wrap cost accuracy against the analytic box
        err_parity = np.median(np.abs(np.asarray(dep) - box(h, w, k)) / box(h, w, k))
        err_ours = np.median(
            np.abs(np.asarray(stretch.stretch_depth(d.astype(np.float32), k)) - box(h, w, k))
            / box(h, w, k)
        )
        assert err_ours < err_parity


def test_rows_clamp_without_parity():
    # For k > 1 the outermost rows read beyond the pole; they must not see the other pole.
    h, w = 16, 8
    img = np.zeros((h, w, 1), np.float32)
    img[h // 2 :] = 1.0  # lower hemisphere white
    out = np.asarray(stretch.stretch_image(img, 2.0))
    assert np.all(out[0] == 0.0)
    par = np.asarray(stretch.stretch_image(img, 2.0, parity=True))
    assert par[0].max() > 0.0  # the original's legacy wrap blends in the nadir


@pytest.mark.parametrize("k", [0.64, 0.8, 1.25, 1.5625])
def test_stretch_then_inverse_returns_input(k, maybe_jit):
    h, w = 64, 128
    d = smooth_field(h, w)
    img = np.stack([smooth_field(h, w, s) for s in (1, 2, 3)], -1) / 3.0

    def roundtrip(d, img):
        return (
            stretch.stretch_depth(stretch.stretch_depth(d, k), 1.0 / k),
            stretch.stretch_image(stretch.stretch_image(img, k), 1.0 / k),
        )

    dd, ii = maybe_jit(roundtrip)(jnp.asarray(d, jnp.float32), jnp.asarray(img, jnp.float32))
    rows = slice(h // 8, -h // 8)  # away from the poles, where k > 1 squeezes rows together
    # two bilinear resamples of a smooth field: errors ~1e-3 relative
    np.testing.assert_allclose(np.asarray(dd)[rows], d[rows], rtol=5e-3)
    np.testing.assert_allclose(np.asarray(ii)[rows], img[rows], atol=5e-3)


def test_identity_and_columns_untouched():
    h, w = 16, 32
    img = np.random.default_rng(1).random((h, w, 2)).astype(np.float32)
    # k = 1 reads rows atan2(sin θ, cos θ)·h/π − 0.5, the identity up to float32 trig
    # rounding (~1e-6 px); the random image changes by up to 1 per row (observed 9e-7)
    np.testing.assert_allclose(stretch.stretch_image(img, 1.0), img, atol=1e-5)
    cols = np.broadcast_to(np.arange(w, dtype=np.float32)[None, :, None], (h, w, 1))
    # constant down each column: only the rounding of c(1 − f) + c f, values up to 31
    # (1e-5 absolute is 3e-7 relative; observed exact)
    np.testing.assert_allclose(stretch.stretch_image(cols, 1.7), cols, atol=1e-5)


def test_row_resample_equals_equirect_sample():
    h, w, k = 16, 32, 1.3
    img = jnp.asarray(np.random.default_rng(2).random((h, w, 3)), jnp.float32)
    rows = stretch.source_rows(h, k)
    rr = jnp.broadcast_to(rows[:, None], (h, w))
    cc = jnp.broadcast_to(jnp.arange(w, dtype=jnp.float32)[None, :], (h, w))
    np.testing.assert_allclose(stretch.stretch_image(img, k), eq.sample(img, rr, cc), atol=1e-6)


def test_range_factor_matches_both_forms():
    # ρ'/ρ = 1/sqrt(sin²θ'/k² + cos²θ') = sqrt(k² sin²θ + cos²θ) with θ the input angle
    h, k = 32, 1.7
    th_out = np.pi * (np.arange(h) + 0.5) / h
    th_in = np.arctan2(np.sin(th_out) / k, np.cos(th_out))
    np.testing.assert_allclose(
        stretch.range_factor(h, k),
        np.sqrt(k**2 * np.sin(th_in) ** 2 + np.cos(th_in) ** 2),
        rtol=1e-6,
    )


def test_traced_k_inside_jit():
    h, w = 16, 32
    d = jnp.asarray(box(h, w), jnp.float32)

    @jax.jit
    def f(key, d):
        k = jax.random.uniform(key, (), minval=0.5, maxval=2.0)
        return stretch.stretch_depth(d, k), k

    out, k = f(jax.random.key(3), d)
    # the same k; jit fuses the trig and the lerp differently from the eager
    # primitives, a few ulp (observed 2.3e-7)
    np.testing.assert_allclose(out, stretch.stretch_depth(d, float(k)), rtol=2e-6)


def test_gradients_finite_at_poles():
    h, w = 8, 16
    d = jnp.asarray(box(h, w), jnp.float32)
    gd, gk = jax.jit(jax.grad(lambda d, k: stretch.stretch_depth(d, k).sum(), argnums=(0, 1)))(
        d, 1.5
    )
    assert np.isfinite(np.asarray(gd)).all() and np.isfinite(float(gk))
    assert np.abs(np.asarray(gd)[[0, -1]]).sum() > 0  # the pole rows do get gradient
    gi = jax.jit(jax.grad(lambda im: stretch.stretch_image(im, 0.7).sum()))(jnp.ones((h, w, 3)))
    assert np.isfinite(np.asarray(gi)).all()


def test_invalid_depth_never_propagates():
    h, w = 32, 16
    d = box(h, w).astype(np.float32)
    bad = d.copy()
    bad[10, 3], bad[11, 3], bad[20, 7] = np.nan, -1.0, np.inf
    out = np.asarray(stretch.stretch_depth(bad, 1.3))
    clean = np.asarray(stretch.stretch_depth(d, 1.3))
    assert np.isfinite(out).all() and (out >= 0).all()
    touched = np.zeros((h, w), bool)
    touched[6:16, 3] = touched[15:25, 7] = True  # rows that may read the bad pixels
    np.testing.assert_array_equal(out[~touched], clean[~touched])
    # an invalid pixel comes out invalid (0), not blended into a half value
    assert (out[:, 3] == 0).any()


def renormalised_stretch(depth, k):
    """Float64 expectation of ``stretch_depth`` (non-parity) from its definition, with
    SciPy: output row r (colatitude θ' = π(r + 0.5)/h) reads input colatitude
    θ = atan2(sin θ'/k, cos θ'), i.e. row θ h/π − 0.5, bilinearly with rows clamped
    (``mode='nearest'``). The valid-masked depth and the mask are resampled alike;
    where the mask's share ``den`` is > 0.5 the value is the renormalised ``num / den``
    times ``1 / sqrt(sin²θ'/k² + cos²θ')``, elsewhere 0. Returns ``(value, den)``."""
    from scipy.ndimage import map_coordinates

    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    ok = np.isfinite(depth) & (depth > 0)
    th_out = np.pi * (np.arange(h) + 0.5) / h
    src = np.arctan2(np.sin(th_out) / k, np.cos(th_out)) * h / np.pi - 0.5
    rr, cc = np.meshgrid(src, np.arange(w, dtype=np.float64), indexing="ij")
    num = map_coordinates(np.where(ok, depth, 0.0), [rr, cc], order=1, mode="nearest")
    den = map_coordinates(ok.astype(np.float64), [rr, cc], order=1, mode="nearest")
    factor = 1.0 / np.sqrt(np.sin(th_out) ** 2 / k**2 + np.cos(th_out) ** 2)
    valid = den > 0.5
    return np.where(valid, num / np.where(valid, den, 1.0) * factor[:, None], 0.0), den


@pytest.mark.parametrize("k", [0.45, 1.5625])
def test_invalid_neighbours_are_renormalised_away(k, maybe_jit):
    """With 20% invalid pixels (0, −1, NaN, Inf) scattered over a smooth field, every
    output pixel equals the float64 renormalised interpolation over its valid
    neighbours, and is valid exactly where they carry > 1/2 of the weight.

    Planted-bug check: in ``stretch.stretch_depth``, ``value = num`` instead of
    ``value = num / jnp.where(ok, den, 1.0)`` (no renormalisation) makes this fail.
    """
    h, w = 64, 128
    rng = np.random.default_rng(5)
    d = smooth_field(h, w)
    bad = rng.random((h, w)) < 0.2
    d[bad] = rng.choice([0.0, -1.0, np.nan, np.inf], size=int(bad.sum()))
    out = np.asarray(maybe_jit(stretch.stretch_depth)(jnp.asarray(d, jnp.float32), k))
    ref, den = renormalised_stretch(d, k)
    # the test exercises renormalisation: many valid outputs have an invalid neighbour
    assert ((den > 0.5) & (den < 0.99)).sum() > 500
    # float32 source rows could flip den across 1/2 where it is within a hair of it
    clear = np.abs(den - 0.5) > 1e-3
    np.testing.assert_array_equal((out > 0)[clear], (ref > 0)[clear])
    # a few ulp of the float32 source row times the field's slope, and the float32
    # factor (observed 3e-7); without renormalisation the error is 1 − den, up to 1/2
    np.testing.assert_allclose(out[clear], ref[clear], rtol=2e-6)


def test_vmap_equals_loop():
    d = jnp.asarray(np.stack([box(16, 32) * s for s in (0.5, 1.0, 2.0)]), jnp.float32)
    ks = jnp.asarray([0.64, 1.0, 1.5625], jnp.float32)
    imgs = jnp.stack([d, d, d], -1) / 10
    both = jax.jit(lambda d, im, k: (stretch.stretch_depth(d, k), stretch.stretch_image(im, k)))
    out, out_i = jax.jit(jax.vmap(both))(d, imgs, ks)
    for i in range(3):
        one_d, one_i = both(d[i], imgs[i], ks[i])
        np.testing.assert_allclose(out[i], one_d, rtol=1e-6)
        np.testing.assert_allclose(out_i[i], one_i, atol=1e-7)


@pytest.mark.parametrize(
    "depth,k,msg",
    [
        (np.ones((1, 8, 16), np.float32), 1.0, r"depth of shape \(h, w\), got \(1, 8, 16\)"),
        (np.ones((8, 16), np.int32), 1.0, "floating"),
        (np.ones((0, 16), np.float32), 1.0, "h > 0"),
        (np.ones((8, 16), np.float32), 0.0, "k > 0"),
        (np.ones((8, 16), np.float32), -2.0, "k > 0"),
        (np.ones((8, 16), np.float32), float("nan"), "finite"),
        (np.ones((8, 16), np.float32), float("inf"), "finite"),
        (np.ones((8, 16), np.float32), np.ones(2), "scalar"),
    ],
)
def test_bad_input_raises(depth, k, msg):
    with pytest.raises(ValueError, match=msg):
        stretch.stretch_depth(depth, k)


def test_bad_image_raises():
    with pytest.raises(ValueError, match=r"image of shape \(h, w, C\), got \(8, 16\)"):
        stretch.stretch_image(np.ones((8, 16), np.float32), 1.2)
    with pytest.raises(ValueError, match="floating"):
        stretch.stretch_image(np.ones((8, 16, 3), np.uint8), 1.2)


@pytest.mark.parametrize("k", [0.5, 1.0, 1.7])
def test_camera_height_of_the_box_is_its_floor_drop_and_scales_with_depth(k):
    # The box's floor lies 1.2 m below the camera, and every ray more than 50° below the
    # horizon meets it (horizontal reach ≤ 1.2 / tan 50° ≈ 1.0 m, inside the walls).
    d = jnp.asarray(box(64, 128) * k, jnp.float32)
    cam, seen = stretch.camera_height(d)
    assert bool(seen)
    np.testing.assert_allclose(float(cam), 1.2 * k, rtol=1e-5)
    # No valid pixel below 50°: no height.
    blind = d.at[50:].set(0.0)
    assert stretch.camera_height(blind) == (0.0, False)


@pytest.mark.parametrize(
    "k, band, thresholds, want",
    [
        (0.7, (1.0, 1.5), (-10.0, 10.0), (True, False)),  # camera 0.84 m: too near, large
        (1.5, (1.0, 1.5), (-10.0, 10.0), (False, True)),  # camera 1.8 m: small
        (1.5, (1.0, 1.5), (10.0, 20.0), (False, True)),  # the height wins over the level
        (1.0, (1.0, 1.5), (-10.0, 10.0), (False, False)),  # in the band, level silent
        (1.0, (1.0, 1.5), (-10.0, 0.0), (True, False)),  # in the band: the "log" rule
    ],
)
def test_floor_trigger_reads_the_camera_height_first(k, band, thresholds, want):
    d = jnp.asarray(box(64, 128) * k, jnp.float32)
    assert float(jnp.mean(jnp.log(d))) > 0.0  # the level rule's case above fires "large"
    got = stretch.scene_scale(d, trigger="floor", thresholds=thresholds, height_band=band)
    assert tuple(bool(x) for x in got) == want
    # The stretch loss's factors follow: contract a large scene, enlarge a small one.
    ks, on = losses.stretch_factors(
        d, trigger="floor", thresholds=thresholds, height_band=band, sigma=0.8
    )
    expect = [0.8, 0.64] if want[0] else [1.25, 1.5625] if want[1] else [1.0, 1.0]
    np.testing.assert_allclose(np.asarray(ks), expect, rtol=1e-6)
    assert bool(on) == any(want)
    # With no floor in view the level alone decides, as trigger="log" does.
    blind = d.at[50:].set(0.0)
    got = stretch.scene_scale(blind, trigger="floor", thresholds=thresholds, height_band=band)
    ref = stretch.scene_scale(blind, trigger="log", thresholds=thresholds)
    assert tuple(bool(x) for x in got) == tuple(bool(x) for x in ref)
