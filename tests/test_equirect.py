"""The panorama frame: equirect and poses against the float64 oracles."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import equirect as eq
from jpanocal import poses


@pytest.mark.parametrize("h,w", [(32, 64), (64, 128), (5, 7)])
def test_rays_match_oracle(h, w):
    np.testing.assert_allclose(eq.ray_directions(h, w), oracles.rays(h, w), atol=1e-6)


def test_frame_axes():
    h, w = 32, 64
    rays = np.asarray(eq.ray_directions(h, w))
    # Column w/2 looks along +X and column w/4 along +Y, half a pixel off the axis:
    # 0.049 rad in elevation and azimuth at 32×64, so the components are cos ≈ 0.9988
    # and cos² ≈ 0.9976, not 1: 0.99 sits just below both.
    assert rays[h // 2, w // 2, 0] > 0.99
    assert rays[h // 2, w // 4, 1] > 0.99
    assert rays[0, 0, 2] > 0.99  # row 0 is the zenith


def test_project_backproject_round_trip(maybe_jit):
    h, w = 32, 64
    rng = np.random.default_rng(0)
    depth = jnp.asarray(rng.uniform(0.5, 8.0, (h, w)), jnp.float32)
    row, col, rng_ = maybe_jit(lambda d: eq.project(eq.backproject(d), h, w))(depth)
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    # float32 round trip through atan2 and the pixel scaling: rows ≤ 31 and columns ≤ 63
    # have ulps of 1.9e-6 and 3.8e-6; measured 3.8e-6 (rows) and 7.6e-6 (columns), 2 ulps.
    # (Tightened from 1e-4.)
    assert np.abs(row - rr).max() < 2e-5
    dc = (np.asarray(col) - cc + w / 2) % w - w / 2
    assert np.abs(dc).max() < 4e-5
    np.testing.assert_allclose(rng_, depth, rtol=1e-6)


def test_yaw_is_column_roll():
    h, w, s = 16, 32, 5
    depth = jnp.asarray(np.random.default_rng(1).uniform(1, 3, (h, w)), jnp.float32)
    R = poses.rotation_from_ypr(2 * np.pi * s / w)
    rotated = poses.transform(eq.backproject(depth), R, jnp.zeros(3))
    rolled = eq.backproject(jnp.roll(depth, -s, axis=1))
    # float32 azimuths (error ~ulp(π) = 2.4e-7 rad) and the yaw's cos/sin, times depths
    # up to 3 m, through a 3-term product: measured 1.1e-6.
    np.testing.assert_allclose(rotated, jnp.roll(rolled, s, axis=1), atol=1e-5)


def test_invalid_depth_maps_to_origin():
    depth = jnp.asarray([[1.0, -2.0], [jnp.nan, 0.0]], jnp.float32)
    pts = np.asarray(eq.backproject(depth))
    assert np.isfinite(pts).all()
    np.testing.assert_array_equal(pts[0, 1], 0)
    np.testing.assert_array_equal(pts[1, 0], 0)


def test_sample_wraps_columns_clamps_rows(maybe_jit):
    img = jnp.asarray(np.arange(12, dtype=np.float32).reshape(3, 4))
    f = maybe_jit(eq.sample)
    # halfway between the last and the first column wraps around the seam
    assert float(f(img, jnp.float32(0.0), jnp.float32(3.5))) == pytest.approx(0.5 * (3 + 0))
    # rows clamp: far above row 0 reads row 0
    assert float(f(img, jnp.float32(-5.0), jnp.float32(1.0))) == pytest.approx(1.0)
    assert float(f(img, jnp.float32(9.0), jnp.float32(1.0))) == pytest.approx(9.0)


def test_sample_matches_scipy():
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(2)
    img = rng.random((16, 32)).astype(np.float32)
    r = rng.uniform(0, 15, 100)
    c = rng.uniform(0, 30.9, 100)
    ref = map_coordinates(img.astype(np.float64), [r, c], order=1)
    out = eq.sample(jnp.asarray(img), jnp.asarray(r, jnp.float32), jnp.asarray(c, jnp.float32))
    # The coordinates are rounded to float32 (half an ulp of c ≈ 31 is 9.5e-7 px) and the
    # image's slope is up to 1 per pixel, then a float32 lerp: measured 6.2e-7.
    # (Tightened from 1e-5.)
    np.testing.assert_allclose(out, ref, atol=4e-6)


def test_gradients_finite_at_poles_and_origin():
    h, w = 8, 16

    def f(depth):
        row, col, r = eq.project(eq.backproject(depth), h, w)
        return (row + col + r).sum()

    depth = jnp.ones((h, w)).at[0, 0].set(0.0)
    g = jax.grad(f)(depth)
    assert np.isfinite(np.asarray(g)).all()
    g0 = jax.grad(lambda p: eq.project(p, h, w)[2].sum())(jnp.zeros((4, 3)))
    assert np.isfinite(np.asarray(g0)).all()


def test_vmap_equals_loop():
    d = jnp.asarray(np.random.default_rng(3).uniform(1, 2, (3, 8, 16)), jnp.float32)
    batched = jax.vmap(eq.backproject)(d)
    for i in range(3):
        np.testing.assert_allclose(batched[i], eq.backproject(d[i]), atol=1e-7)


@pytest.mark.parametrize(
    "bad,msg",
    [(np.ones((1, 4, 8), np.float32), r"\(h, w\)"), (np.ones((4, 8), np.int32), "floating")],
)
def test_bad_depth_raises(bad, msg):
    with pytest.raises(ValueError, match=msg):
        eq.backproject(bad)


def test_bad_sizes_raise():
    with pytest.raises(ValueError, match="positive"):
        eq.ray_directions(0, 8)


def test_pose_sampling_ranges_and_inverse():
    keys = jax.random.split(jax.random.key(0), 64)
    R, t = jax.vmap(poses.sample_pose)(keys)
    assert np.abs(np.asarray(t)).max() <= 0.5
    # float32 rotation entries: orthonormal to a few ulps, measured 1.2e-7 (was 1e-5).
    np.testing.assert_allclose(
        np.einsum("bij,bkj->bik", R, R), np.broadcast_to(np.eye(3), (64, 3, 3)), atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(R)[:, 2], np.broadcast_to([0, 0, 1], (64, 3)), atol=1e-6)
    p = jnp.asarray(np.random.default_rng(4).normal(size=(10, 3)), jnp.float32)
    back = poses.transform(poses.transform(p, R[0], t[0]), *poses.invert(R[0], t[0]))
    # Two float32 rigid motions of points ≤ 2.3 m (t ≤ 0.5 m): measured 2.4e-7 (was 1e-5).
    np.testing.assert_allclose(back, p, atol=2e-6)


def test_pose_rejects_nonfinite():
    with pytest.raises(ValueError, match="finite"):
        poses.rotation_from_ypr(float("nan"))
    with pytest.raises(ValueError, match=r"\(3,\)"):
        poses.transform(jnp.zeros((4, 3)), jnp.eye(3), jnp.zeros(2))
