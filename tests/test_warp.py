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
    # Each source lands on its own pixel centre up to float32 trig rounding (~1e-6 px),
    # so its neighbours' weights fall below 1e-3 and the colour is copied up to the
    # rounding of w·c / w (observed 6e-8); the range is ‖d·ray‖ with a float32 ray,
    # a few ulp (observed 2.3e-7 relative).
    np.testing.assert_allclose(np.asarray(res.image)[valid], np.asarray(img)[valid], atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.depth)[valid], np.asarray(d)[valid], rtol=2e-6)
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
    # 95%: the rest are pixels on the box's edges and corners, where one footprint
    # straddles two walls (observed 98.4% / 99.8% within 3%, median 0.3%)
    assert (rel[m] < 0.03).mean() >= 0.95


def test_zbuffer_footprint_one_leaves_pinholes():
    h, w = 64, 128
    img, d = box_scene(h, w)
    t = jnp.asarray([0.5, 0.5, -0.5], jnp.float32)
    one = jwarp(img, d, jnp.eye(3), t, mode="zbuffer", footprint=1)
    four = jwarp(img, d, jnp.eye(3), t, mode="zbuffer")
    # coverage 0.90 with the 4-pixel footprint against 0.60 with one pixel on this pose
    assert np.asarray(four.mask).mean() > np.asarray(one.mask).mean() + 0.2


def assert_matches_splat_oracle(res, ref):
    """``res`` (a soft :class:`WarpResult`) against ``oracles.soft_splat``'s output."""
    ref_img, ref_depth, ref_mask = ref
    m = np.asarray(res.mask)
    # float32 vs float64 could flip a corner weight (or a total) across the 1e-3
    # thresholds at a pixel; 0.999 of ~1900 rendered pixels allows one such pixel.
    # On the poses used here they agree everywhere.
    assert (m == ref_mask).mean() > 0.999
    assert not np.asarray(res.image)[~m].any() and not np.asarray(res.depth)[~m].any()
    both = m & ref_mask
    err_img = np.abs(np.asarray(res.image) - ref_img).max(-1)[both]
    err_d = (np.abs(np.asarray(res.depth) - ref_depth) / np.maximum(ref_depth, 1e-6))[both]
    # A flipped corner (weight ~1e-3) moves a well-covered pixel by ~1e-3: the bound
    # for every pixel. Elsewhere the float32 projected column (values up to 64, ulp
    # 7.6e-6 px) shifts the bilinear weights by ~1e-5, which across a colour edge of
    # the checkerboard (0.5) moves the colour by a few 1e-6 (observed max 3.9e-6);
    # the averaged range is smoother (observed max 8.4e-7 relative).
    assert err_img.max() < 2e-3 and err_d.max() < 2e-3
    assert (err_img < 2e-5).mean() > 0.999 and (err_d < 1e-5).mean() > 0.999


@pytest.mark.parametrize("wrap", [False, True])
def test_soft_matches_numpy_splat_oracle(wrap):
    h, w = 32, 64
    img, d = box_scene(h, w)
    d = d.at[3:6, 40:50].set(0.0)
    R = poses.rotation_from_ypr(0.9, pitch=0.1, roll=-0.05)
    t = jnp.asarray([0.3, -0.4, 0.2], jnp.float32)
    res = jwarp(img, d, R, t, mode="soft", wrap=wrap)
    ref = oracles.soft_splat(img, d, R, t, wrap=wrap)
    # the seam matters on this pose: the two settings render different masks
    assert ref[2].sum() != oracles.soft_splat(img, d, R, t, wrap=not wrap)[2].sum()
    assert_matches_splat_oracle(res, ref)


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
    # away from the seam the two are the same computation (1e-6: float32 level); at
    # the seam one side's half is missing, a change of the order of the checker step
    assert diff[1:-1].max() < 1e-6 and max(diff[0], diff[-1]) > 1e-3


@pytest.mark.parametrize("mode", ["soft", "zbuffer"])
def test_yaw_by_whole_columns_is_a_roll(mode):
    h, w, s = 32, 64, 5
    img, d = box_scene(h, w)
    res = jwarp(
        img, d, poses.rotation_from_ypr(2 * np.pi * s / w), jnp.zeros(3), mode=mode, wrap=True
    )
    # Rz(yaw) adds yaw to every azimuth: content moves by -s columns (poses docstring).
    # Every source lands on a pixel centre up to float32 rounding (~1e-6 px), so the
    # colour is copied up to rounding (observed 6e-8) and the range is a rotated
    # float32 vector's norm, a few ulp (observed 1.8e-7 relative).
    np.testing.assert_allclose(res.image, jnp.roll(img, -s, axis=1), atol=1e-6)
    np.testing.assert_allclose(res.depth, jnp.roll(d, -s, axis=1), rtol=2e-6)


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
        # the range of a float32 point built from a float32 ray and pose: a few ulp
        # (observed 1.3e-7)
        np.testing.assert_allclose(z.depth[target], np.linalg.norm(ray), rtol=2e-6)
    s = jwarp(img, d, jnp.eye(3), jnp.asarray(t, jnp.float32), mode="soft")
    red, blue = np.asarray(s.image[target])[[0, 2]]
    # weights exp(-2·1/20) vs exp(-2·5/20): the far surface bleeds through. A and B
    # project to the same (row, col) only up to float32 rounding of two different
    # points (~1e-5 px), and their bilinear weights (≥ 0.25 at the nearest pixel) then
    # differ by up to ~4e-5 relative (observed 2e-8).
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


@pytest.mark.parametrize(
    "mode,footprint", [("soft", 4), ("zbuffer", 4), ("zbuffer", 1)], ids=["soft", "zb4", "zb1"]
)
def test_invalid_depth_is_skipped(mode, footprint):
    """An invalid-depth source (NaN, ±Inf, ≤ 0) contributes nothing: the render equals
    the render with those pixels' depth 0, their colour (set huge) never reaches the
    output, and (soft) it equals the float64 oracle, which skips them by itself."""
    h, w = 32, 64
    img, d = box_scene(h, w)
    R, t = poses.rotation_from_ypr(0.3), jnp.asarray([0.2, 0.1, 0.0], jnp.float32)
    bad = np.asarray(d).copy()
    bad[12:15, 20:24] = np.array([np.nan, -2.0, np.inf, -np.inf])  # a block: it leaves a hole
    bad[3, 4], bad[7, 9], bad[10, 11], bad[20, 40] = np.nan, -2.0, np.inf, 0.0
    invalid = ~(np.isfinite(bad) & (bad > 0))
    bad_img = np.asarray(img).copy()
    bad_img[invalid] = 1e6
    removed = np.where(invalid, 0.0, np.asarray(d)).astype(np.float32)
    kw = dict(mode=mode, footprint=footprint)
    res = jwarp(jnp.asarray(bad_img), jnp.asarray(bad), R, t, **kw)
    ref = jwarp(img, jnp.asarray(removed), R, t, **kw)
    full = jwarp(img, d, R, t, **kw)
    # the removed pixels are in view: dropping them changes the render
    assert (np.asarray(ref.mask) != np.asarray(full.mask)).any()
    assert np.asarray(res.image).max() <= 1.0  # no colour of an invalid source leaks
    for x, y in zip(res, ref, strict=True):  # skipped sources add exact zeros: bit-equal
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    if mode == "soft":
        assert_matches_splat_oracle(res, oracles.soft_splat(bad_img, bad, R, t))


def yaw_scene(h, w):
    """Image and depth for sub-pixel yaws: channel 0 is a sawtooth in the column
    (jumps by ~1 at the seam), channel 1 a ramp in the row, channel 2 and the depth
    smooth over the sphere. The depth changes by < 1% between neighbours, far inside
    the z-buffer's front band (``4 π / h`` relative)."""
    r = oracles.rays(h, w)
    cols = np.broadcast_to((np.arange(w) + 0.5) / w, (h, w))
    rows = np.broadcast_to(((np.arange(h) + 0.5) / h)[:, None], (h, w))
    img = np.stack([cols, rows, 0.5 + 0.4 * r[..., 0] * r[..., 2]], -1)
    d = 2.0 + 0.5 * np.tanh(r @ np.array([0.6, -0.8, 0.3])) + 0.2 * r[..., 1] * r[..., 2]
    return img, d


def yaw_blend(x, s):
    """What a bilinear 4-corner splat of ``x`` under a yaw of ``s`` columns (0 < s < 1)
    gives, columns wrapped: source c lands at column c − s, so target j receives
    source j with weight 1 − s and source j + 1 with weight s."""
    return (1 - s) * x + s * np.roll(x, -1, axis=1)


@pytest.mark.parametrize("s", [0.3, 0.75])
def test_zbuffer_blend_uses_bilinear_weights(s):
    """A yaw of a fraction s of a column: every target pixel blends two sources of one
    smooth surface, with bilinear weights 1 − s and s (and no depth weight).

    Planted-bug check: in ``warp._zbuffer_blend``, ``weight = jnp.where(front, 1.0, 0.0)``
    (uniform instead of bilinear weights) makes this fail.
    """
    h, w = 32, 64
    img, d = yaw_scene(h, w)
    R = poses.rotation_from_ypr(2 * np.pi * s / w)
    img32, d32 = jnp.asarray(img, jnp.float32), jnp.asarray(d, jnp.float32)
    res = jwarp(img32, d32, R, jnp.zeros(3), mode="zbuffer", footprint=4, wrap=True)
    assert np.asarray(res.mask).all()
    # The float32 projected column (values up to 64, ulp 7.6e-6 px) moves the weights
    # by a few 1e-6; across the sawtooth's jump of ~1 at the seam that is the error
    # (observed 2e-6). Uniform weights would be off by |s − 0.5| times the column step
    # of 1/64 (3e-3 or more), and by ~0.2 at the seam.
    np.testing.assert_allclose(np.asarray(res.image), yaw_blend(img, s), atol=2e-5)
    # the blended range: a rotation keeps every range, float32 norm rounding only
    np.testing.assert_allclose(np.asarray(res.depth), yaw_blend(d, s), rtol=2e-6)


@pytest.mark.parametrize("footprint", [4, 1])
def test_zbuffer_wraps_the_seam_by_default(footprint):
    """Under a yaw of 0.3 column, mode="zbuffer" with the default ``wrap`` fills the
    seam columns with both sides, as ``wrap=True`` does: footprint 4 blends column
    w − 1 with column 0, footprint 1 keeps column 0 (whose source lands at −0.3,
    i.e. beyond the seam), which without wrap would be a hole.

    Planted-bug check: in ``warp.warp``, ``wrap = mode == "zbuffer"`` changed to
    ``wrap = False`` (so zbuffer does not wrap by default) makes this fail.
    """
    h, w, s = 32, 64, 0.3
    img, d = yaw_scene(h, w)
    img32, d32 = jnp.asarray(img, jnp.float32), jnp.asarray(d, jnp.float32)
    R = poses.rotation_from_ypr(2 * np.pi * s / w)
    default = jwarp(img32, d32, R, jnp.zeros(3), mode="zbuffer", footprint=footprint)
    wrapped = jwarp(img32, d32, R, jnp.zeros(3), mode="zbuffer", footprint=footprint, wrap=True)
    np.testing.assert_array_equal(np.asarray(default.mask), True)
    # footprint 1: each source rounds to its own column, the image is copied
    expect = yaw_blend(img, s) if footprint == 4 else img
    seam = [0, 1, w - 2, w - 1]
    # float32 column, as in test_zbuffer_blend_uses_bilinear_weights
    np.testing.assert_allclose(np.asarray(default.image)[:, seam], expect[:, seam], atol=2e-5)
    for x, y in zip(default, wrapped, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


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
            # vmap batches the scatters; on CPU the sums come out the same up to a
            # few ulp of values ≤ 4 (1e-6 absolute)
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


def _fill_oracle(image, mask, iterations):
    """wp.fill_holes in plain NumPy loops: each round, each uncovered pixel with a
    covered 3 × 3 neighbour (columns wrapped, rows clamped) takes their mean."""
    x = np.where(mask[..., None], image, 0.0).astype(np.float64)
    cov = mask.copy()
    h, w = mask.shape
    for _ in range(iterations):
        nx, ncov = x.copy(), cov.copy()
        for r in range(h):
            for c in range(w):
                if cov[r, c]:
                    continue
                nb = [
                    (min(max(r + i, 0), h - 1), (c + j) % w) for i in (-1, 0, 1) for j in (-1, 0, 1)
                ]
                vals = [x[p] for p in nb if cov[p]]
                if vals:
                    nx[r, c], ncov[r, c] = np.mean(vals, axis=0), True
        x, cov = nx, ncov
    return x


@pytest.mark.parametrize("iterations", [0, 1, 3])
def test_fill_holes_matches_a_numpy_loop(iterations, maybe_jit):
    rng = np.random.default_rng(5)
    image = rng.random((8, 16, 3)).astype(np.float32)
    mask = rng.random((8, 16)) > 0.4
    mask[:, 0] = mask[:, -1] = False  # the seam: its holes fill across it
    got = maybe_jit(lambda a, m: wp.fill_holes(a, m, iterations=iterations))(image, mask)
    want = _fill_oracle(image, mask, iterations)
    # The oracle sums neighbours in another order: float32 rounding (~1e-7 on [0, 1]).
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(got)[mask], image[mask])  # covered: untouched


def test_fill_holes_closes_a_hole_in_a_constant_view_and_refuses_bad_input():
    image = np.full((16, 32, 3), 0.4, np.float32)
    mask = np.ones((16, 32), bool)
    mask[4:10, 10:20] = False  # a 6 × 10 hole: 3 rounds close it from its rim
    np.testing.assert_allclose(wp.fill_holes(image, mask, iterations=3), 0.4, atol=1e-6)
    left = np.asarray(wp.fill_holes(image, mask, iterations=2))
    assert np.all(left[6:8, 14:16] == 0)  # not reached yet: still black
    empty = wp.fill_holes(image, np.zeros((16, 32), bool), iterations=4)
    assert np.all(np.asarray(empty) == 0)  # nothing to fill from
    with pytest.raises(ValueError, match=r"mask of shape \(16, 32\)"):
        wp.fill_holes(image, mask[:8])
    with pytest.raises(ValueError, match="iterations"):
        wp.fill_holes(image, mask, iterations=-1)
