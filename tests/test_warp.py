"""Forward-splat warping: identity, analytic box room, NumPy splat oracle, occlusion, seam."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import poses
from jpanocal import warp as wp

# jitted once per static configuration; the eager path is covered by maybe_jit tests
jwarp = jax.jit(wp.warp, static_argnames=("mode", "wrap", "footprint"))
LO = np.array([-2.0, -1.5, -1.2])
HI = np.array([3.0, 2.5, 1.4])


def box_scene(h, w):
    d = oracles.box_depth(oracles.rays(h, w), LO, HI)
    pts = d[..., None] * oracles.rays(h, w)
    checks = (np.floor(pts * 2.0).sum(-1) % 2)[..., None]
    img = np.concatenate(
        [0.3 + 0.5 * checks, 0.2 + 0.1 * pts[..., :1] ** 2 / 9, 0.5 + 0.1 * pts[..., 2:]], -1
    )
    return jnp.asarray(img, jnp.float32), jnp.asarray(d, jnp.float32)


@pytest.mark.parametrize("mode", ["soft", "zbuffer"])
def test_identity_pose_reproduces_input(mode, maybe_jit):
    h, w = 32, 64
    img, d = box_scene(h, w)
    d = d.at[5:8, 10:20].set(0.0)  # invalid sources leave holes
    res = maybe_jit(lambda i, d: wp.warp(i, d, jnp.eye(3), jnp.zeros(3), mode=mode))(img, d)
    valid = np.asarray(d) > 0
    np.testing.assert_array_equal(np.asarray(res.mask), valid)
    np.testing.assert_allclose(np.asarray(res.image)[valid], np.asarray(img)[valid], atol=1e-4)
    np.testing.assert_allclose(np.asarray(res.depth)[valid], np.asarray(d)[valid], rtol=1e-5)
    assert np.all(np.asarray(res.image)[~valid] == 0) and np.all(np.asarray(res.depth)[~valid] == 0)


@pytest.mark.parametrize("t", [(0.4, -0.3, 0.2), (0.5, 0.5, -0.5)], ids=["t1", "t2"])
def test_zbuffer_box_room_matches_analytic_depth(t):
    # Moving the camera to o = -t (R = I) must render the box's depth seen from o.
    # Tolerance 3% relative at 64x128: a rendered pixel blends samples up to one
    # pixel (2.8°) away, on walls seen obliquely the range changes ~5% per pixel.
    h, w = 64, 128
    img, d = box_scene(h, w)
    t = np.asarray(t)
    res = jwarp(img, d, jnp.eye(3), jnp.asarray(t, jnp.float32), mode="zbuffer")
    ref = oracles.box_depth(oracles.rays(h, w), LO, HI, origin=-t)
    m = np.asarray(res.mask)
    assert m.mean() > 0.8  # the 4-pixel footprint closes most magnification pinholes
    rel = np.abs(np.asarray(res.depth) - ref) / ref
    assert (rel[m] < 0.03).mean() >= 0.95


def test_zbuffer_footprint_one_leaves_pinholes():
    h, w = 64, 128
    img, d = box_scene(h, w)
    t = jnp.asarray([0.5, 0.5, -0.5], jnp.float32)
    one = jwarp(img, d, jnp.eye(3), t, mode="zbuffer", footprint=1)
    four = jwarp(img, d, jnp.eye(3), t, mode="zbuffer")
    assert np.asarray(four.mask).mean() > np.asarray(one.mask).mean() + 0.2


@pytest.mark.parametrize("wrap", [False, True])
def test_soft_matches_numpy_splat_oracle(wrap):
    h, w = 32, 64
    img, d = box_scene(h, w)
    d = d.at[3:6, 40:50].set(0.0)
    R = poses.rotation_from_ypr(0.9, 0.1, -0.05)
    t = jnp.asarray([0.3, -0.4, 0.2], jnp.float32)
    res = jwarp(img, d, R, t, mode="soft", wrap=wrap)
    ref_img, ref_depth, ref_mask = oracles.soft_splat(img, d, R, t, wrap=wrap)
    m = np.asarray(res.mask)
    # float32 vs float64 could flip a corner weight across the 1e-3 thresholds at a
    # few pixels (changing those by < 1e-3); on this pose they agree everywhere.
    assert (m == ref_mask).mean() > 0.999
    both = m & ref_mask
    err_img = np.abs(np.asarray(res.image) - ref_img).max(-1)[both]
    err_d = (np.abs(np.asarray(res.depth) - ref_depth) / np.maximum(ref_depth, 1e-6))[both]
    assert err_img.max() < 2e-3 and err_d.max() < 2e-3
    assert (err_img < 2e-5).mean() > 0.999 and (err_d < 1e-5).mean() > 0.999


def test_soft_without_wrap_loses_the_seam():
    # A yaw of half a column moves every source between two columns; with wrap the
    # seam column still gets both halves, without it that column gets only one side.
    h, w = 32, 64
    img, d = box_scene(h, w)
    R = poses.rotation_from_ypr(2 * np.pi * 0.5 / w)
    with_wrap = jwarp(img, d, R, jnp.zeros(3), wrap=True)
    no_wrap = jwarp(img, d, R, jnp.zeros(3), wrap=False)
    assert np.asarray(with_wrap.mask).all() and np.asarray(no_wrap.mask).all()
    diff = np.abs(np.asarray(with_wrap.image) - np.asarray(no_wrap.image)).max(axis=(0, 2))
    assert diff[1:-1].max() < 1e-6 and max(diff[0], diff[-1]) > 1e-3


@pytest.mark.parametrize("mode", ["soft", "zbuffer"])
def test_yaw_by_whole_columns_is_a_roll(mode):
    h, w, s = 32, 64, 5
    img, d = box_scene(h, w)
    res = jwarp(
        img, d, poses.rotation_from_ypr(2 * np.pi * s / w), jnp.zeros(3), mode=mode, wrap=True
    )
    # Rz(yaw) adds yaw to every azimuth: content moves by -s columns (poses docstring)
    np.testing.assert_allclose(res.image, jnp.roll(img, -s, axis=1), atol=1e-4)
    np.testing.assert_allclose(res.depth, jnp.roll(d, -s, axis=1), rtol=1e-5)


def occlusion_scene():
    """Two sources: A (near, red) and B (far, blue) seen along one ray of the new view."""
    h, w = 32, 64
    rays = oracles.rays(h, w)
    depth = np.zeros((h, w))
    a, b = (16, 10), (16, 11)
    depth[a], depth[b] = 1.0, 5.0
    pa, pb = rays[a] * 1.0, rays[b] * 5.0
    origin = pa + 0.25 * (pa - pb)  # on the line through both points, A in front
    img = np.zeros((h, w, 3))
    img[a], img[b] = (1, 0, 0), (0, 0, 1)
    return jnp.asarray(img, jnp.float32), jnp.asarray(depth, jnp.float32), -origin, pa - origin


def test_zbuffer_keeps_the_near_surface_soft_blends():
    img, d, t, ray = occlusion_scene()
    h, w = d.shape
    row, col, _ = oracles.project(ray, h, w)
    target = (int(np.floor(row + 0.5)), int(np.floor(col + 0.5)))
    for fp in (1, 4):
        z = jwarp(img, d, jnp.eye(3), jnp.asarray(t, jnp.float32), mode="zbuffer", footprint=fp)
        np.testing.assert_allclose(z.image[target], [1, 0, 0], atol=1e-6)
        np.testing.assert_allclose(z.depth[target], np.linalg.norm(ray), rtol=1e-5)
    s = jwarp(img, d, jnp.eye(3), jnp.asarray(t, jnp.float32), mode="soft")
    red, blue = np.asarray(s.image[target])[[0, 2]]
    # weights exp(-2·1/20) vs exp(-2·5/20): the far surface bleeds through
    np.testing.assert_allclose(blue / red, np.exp(-0.5) / np.exp(-0.1), rtol=1e-4)


def test_zbuffer_tie_goes_to_smallest_source_index():
    h, w = 4, 8
    img = jnp.asarray([[0.1], [0.2], [0.3], [0.4]], jnp.float32)
    valid = jnp.asarray([True, True, True, True])
    rng = jnp.asarray([2.0, 1.0, 1.0, 3.0], jnp.float32)
    row = jnp.asarray([1.0, 1.1, 0.9, 1.0], jnp.float32)  # all round to pixel (1, 2)
    col = jnp.asarray([2.0, 2.2, 1.8, 2.1], jnp.float32)
    for order in ([0, 1, 2, 3], [3, 2, 1, 0]):
        o = jnp.asarray(order)
        out_img, out_depth, mask = wp._zbuffer_nearest(
            img[o], valid[o], rng[o], row[o], col[o], h, w, wrap=True
        )
        assert int(mask.sum()) == 1
        # sources 1 and 2 tie at range 1; the one with the smaller position wins
        expect = 0.2 if order[0] == 0 else 0.3
        assert float(out_img[1 * w + 2, 0]) == pytest.approx(expect)
        assert float(out_depth[1 * w + 2]) == 1.0


def test_no_gradient_through_rendering():
    img, d = box_scene(32, 64)

    def f(s):
        return wp.warp(img * s, d * s, jnp.eye(3), jnp.asarray([0.1, 0.0, 0.0])).image.sum()

    assert float(jax.jit(jax.grad(f))(1.0)) == 0.0


def test_invalid_depth_is_skipped():
    img, d = box_scene(32, 64)
    bad = np.asarray(d).copy()
    bad[3, 4], bad[7, 9], bad[10, 11] = np.nan, -2.0, np.inf
    for mode in ("soft", "zbuffer"):
        res = jwarp(img, bad, poses.rotation_from_ypr(0.3), jnp.asarray([0.2, 0.1, 0.0]), mode=mode)
        assert all(np.isfinite(np.asarray(x)).all() for x in res)


def test_vmap_equals_loop():
    img, d = box_scene(32, 64)
    keys = jax.random.split(jax.random.key(0), 3)
    R, t = jax.vmap(poses.sample_pose)(keys)
    imgs, ds = jnp.stack([img] * 3), jnp.stack([d, d * 0.8, d * 1.2])
    for mode in ("soft", "zbuffer"):
        f = jax.jit(lambda i, d, R, t, mode=mode: wp.warp(i, d, R, t, mode=mode))
        out = jax.jit(jax.vmap(f))(imgs, ds, R, t)
        for b in range(3):
            one = f(imgs[b], ds[b], R[b], t[b])
            for x, y in zip(out, one, strict=True):
                np.testing.assert_allclose(x[b], y, atol=1e-6)


@pytest.mark.parametrize(
    "args,kwargs,msg",
    [
        (
            (np.ones((8, 16)), np.ones((8, 16)), np.eye(3), np.zeros(3)),
            {},
            r"image of shape \(h, w, C\)",
        ),
        (
            (np.ones((8, 16, 3)), np.ones((8, 8)), np.eye(3), np.zeros(3)),
            {},
            r"depth of shape \(8, 16\)",
        ),
        ((np.ones((8, 16, 3)), np.ones((8, 16), np.int32), np.eye(3), np.zeros(3)), {}, "floating"),
        ((np.ones((0, 16, 3)), np.ones((0, 16)), np.eye(3), np.zeros(3)), {}, "h > 0"),
        (
            (np.ones((8, 16, 3)), np.ones((8, 16)), np.eye(2), np.zeros(3)),
            {},
            r"R of shape \(3, 3\)",
        ),
        ((np.ones((8, 16, 3)), np.ones((8, 16)), np.eye(3), np.zeros(4)), {}, r"t of shape \(3,\)"),
        (
            (np.ones((8, 16, 3)), np.ones((8, 16)), np.eye(3), np.array([0, np.nan, 0])),
            {},
            "finite",
        ),
        (
            (np.ones((8, 16, 3)), np.ones((8, 16)), np.full((3, 3), np.inf), np.zeros(3)),
            {},
            "finite",
        ),
        ((np.ones((8, 16, 3)), np.ones((8, 16)), np.eye(3), np.zeros(3)), {"mode": "x"}, "mode"),
        (
            (np.ones((8, 16, 3)), np.ones((8, 16)), np.eye(3), np.zeros(3)),
            {"footprint": 2},
            "footprint",
        ),
    ],
)
def test_bad_input_raises(args, kwargs, msg):
    args = tuple(a.astype(np.float32) if a.dtype == np.float64 else a for a in args)
    with pytest.raises(ValueError, match=msg):
        wp.warp(*args, **kwargs)
