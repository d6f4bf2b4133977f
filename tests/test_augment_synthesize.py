"""augment part 1: the scene-scale trigger and A(I, D̂) (Eq. 7)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import augment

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


# ----------------------------------------------------------------------------
# A(I, D̂) by its properties. The "image" of a box room holds, in its three
# channels, the source-frame point (x, y, z) that each pixel sees: whatever pixel of
# the output it lands in, the output then says which scene point it shows there, and
# that point can be checked against the analytic geometry (tests/oracles.box_depth)
# without re-running stretch_image or warp.
# ----------------------------------------------------------------------------

MEDIUM = ((-2.0, -1.6, -1.3), (2.4, 1.8, 1.5))  # mean ln D = 0.62: neither large nor small
LARGE = ((-4.5, -4.0, -1.6), (4.0, 5.0, 2.6))  # mean ln D = 1.13 > 0.9
SMALL = ((-0.7, -0.6, -0.5), (0.6, 0.8, 0.7))  # mean ln D = -0.32 < 0.1
RAYS = oracles.rays(H, W)


def box_room(box):
    """``(points as an image (H, W, 3), depth (H, W))`` float32 of the box seen from 0."""
    d = oracles.box_depth(RAYS, *box)
    return jnp.asarray(d[..., None] * RAYS, jnp.float32), jnp.asarray(d, jnp.float32)


@pytest.mark.parametrize(
    "box,mode",
    [(MEDIUM, "soft"), (MEDIUM, "zbuffer"), (LARGE, "soft"), (SMALL, "soft")],
    ids=["medium-soft", "medium-zbuffer", "large", "small"],  # mode only matters to a warp
)
def test_identity_returns_its_input(box, mode):
    """The identity pose (medium scene: a warp) and k = 1 (σ = 1, so both ends of each
    k range are 1: large and small scenes, a stretch) give the input back."""
    img = jnp.asarray(np.random.default_rng(3).random((H, W, 3)), jnp.float32)
    _, d = box_room(box)
    # the branch under test: a warp for the medium room, a stretch otherwise
    assert bool(augment.synthesis_params(jax.random.key(0), d).stretched) == (box is not MEDIUM)
    out = augment.synthesize(
        jax.random.key(0),
        img,
        d,
        sigma=1.0,
        mode=mode,
        max_translation=(0.0, 0.0, 0.0),
        yaw_range=(0.0, 0.0),
    )
    if box is MEDIUM:
        # Every pixel lands on its own centre up to float32 rounding of the projection
        # (the other corners' weights, ≤ 1e-6, are under the 1e-3 drop threshold): the
        # input back to float32 rounding of the weight normalisation.
        np.testing.assert_allclose(out, img, rtol=1e-6, atol=1e-7)
    else:
        # Output row r reads input row r ± ~2e-6 (float32 rounding of atan2 and of the
        # row ↔ angle maps at 32 rows), so up to ~2e-6 of a neighbour row blends in:
        # |Δ| ≤ 2e-6 on values in [0, 1] (measured 1.7e-6). A k off 1 by 1e-3 moves rows
        # by ~5e-3 and fails this.
        np.testing.assert_allclose(out, img, rtol=0, atol=3e-6)


def _warp_errors(out, R, t, box):
    """Per covered output pixel: relative error of the range from the new camera and
    the coverage. The new camera sits at ``c = −Rᵀt`` in the source frame, its pixel
    ray ``d`` points along ``Rᵀd`` there, so the analytic range is the box's exit
    distance from ``c`` along ``Rᵀd``; the rendered range is ``‖X Rᵀ + t‖`` of the
    source point ``X`` the pixel shows."""
    out = np.asarray(out, np.float64)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    analytic = oracles.box_depth(RAYS @ R, *box, origin=-R.T @ t)
    covered = np.abs(out).sum(-1) > 0  # holes are black; no box point is the origin
    got = np.linalg.norm(out @ R.T + t, axis=-1)
    return (np.abs(got - analytic) / analytic)[covered], covered.mean()


@pytest.mark.parametrize("mode", ["soft", "zbuffer"])
def test_medium_scene_is_the_box_seen_from_the_new_pose(mode):
    """A medium box room, warped: each output pixel shows the box point that the new
    camera sees along its ray (analytic ray–box depth from the new position)."""
    img, d = box_room(MEDIUM)
    key = jax.random.key(2)  # t ≈ (0.33, −0.32, 0.50): a clearly moved camera
    p = augment.synthesis_params(key, d)  # the pose synthesize uses with this key
    assert not bool(p.stretched) and float(p.k) == 1.0
    assert np.abs(np.asarray(p.t)).max() <= 0.5 and np.linalg.norm(p.t) > 0.5
    out = jsynth(key, img, d, mode=mode)
    rel, coverage = _warp_errors(out, p.R, p.t, MEDIUM)
    # Splatting forward leaves few holes in a convex room (no occlusion) at 32 × 64.
    assert coverage > 0.9
    # A rendered pixel is a blend of the source points splatted within one pixel of it
    # (~0.1 rad at 32 rows): on a wall that point lies on the wall but off the pixel's
    # ray, a range error growing with the incidence angle, and at the box's creases the
    # blend cuts the corner. Measured: median 0.3–0.5 %, 95th percentile 2–3.4 %, max 8 %.
    assert np.median(rel) < 0.01
    assert np.percentile(rel, 95) < 0.05
    assert rel.max() < 0.12
    # The check has teeth: the source camera's own depth (no motion) is 33 % off here,
    # and so is the original's pose convention (p − t) Rᵀ read as ours.
    stay, _ = _warp_errors(out, np.eye(3), np.zeros(3), MEDIUM)
    assert np.median(stay) > 0.1
    R = np.asarray(p.R, np.float64)
    other, _ = _warp_errors(out, R, -R @ np.asarray(p.t, np.float64), MEDIUM)
    assert np.median(other) > 0.1


def _measured_k(out):
    """The k that the output shows, from its pixels alone: a pixel at colatitude θ'
    shows a point at colatitude θ with tan θ' = k tan θ (same azimuth). Median over
    the rows off the horizon (|ray z| > 0.3, where the ratio is well conditioned) and
    off the clamped outermost rows."""
    q = np.asarray(out, np.float64)[1:-1]
    r = RAYS[1:-1]
    tan_out = np.linalg.norm(r[..., :2], axis=-1) / r[..., 2]
    tan_in = np.linalg.norm(q[..., :2], axis=-1) / q[..., 2]
    return float(np.median((tan_out / tan_in)[np.abs(r[..., 2]) > 0.3]))


@pytest.mark.parametrize(
    "box,direction,lo,hi",
    [
        (LARGE, "code", 1.953125, 2.44140625),  # 1.25³ … 1.25⁴ (DESIGN.md §4, parity)
        (SMALL, "code", 0.4096, 0.512),  # 0.8⁴ … 0.8³
        (LARGE, "paper", 0.64, 0.8),  # σ² … σ (Sec. 3.2)
        (SMALL, "paper", 1.25, 1.5625),  # 1/σ … 1/σ²
    ],
    ids=["large-code", "small-code", "large-paper", "small-paper"],
)
def test_stretch_k_ranges(box, direction, lo, hi):
    """The k of a stretched scene lies in DESIGN.md §4's range, measured on the output."""
    img, d = box_room(box)
    keys = jax.random.split(jax.random.key(11), 16)
    ks = np.asarray(jax.vmap(lambda k: augment.synthesis_params(k, d, direction=direction).k)(keys))
    assert bool(augment.synthesis_params(keys[0], d, direction=direction).stretched)
    # k = lo + u (hi − lo) in float32: rounding of lo and hi themselves (~1e-7)
    assert ks.min() >= lo * (1 - 1e-6) and ks.max() <= hi * (1 + 1e-6)
    assert ks.max() - ks.min() > 0.5 * (hi - lo)  # 16 uniform draws spread over the range
    for key, k in zip(keys[:3], ks[:3], strict=True):
        measured = _measured_k(jsynth(key, img, d, direction=direction))
        # Bilinear interpolation between two rows returns a point on the chord between
        # them, at a colatitude slightly off the exact one: a bias of about −0.3 % at 32
        # rows (measured 0.03–0.3 %), so the measured k pins synthesize's k to 0.5 %.
        assert measured == pytest.approx(k, rel=0.005)
        assert lo * 0.995 <= measured <= hi * 1.005


@pytest.mark.parametrize("box", [LARGE, SMALL], ids=["large", "small"])
def test_stretched_scene_is_the_box_scaled_by_k_in_x_and_y(box):
    """A stretched scene backprojects to the input points scaled by k in x and y: each
    output pixel shows an input point q whose stretched position (k qx, k qy, qz) lies
    on that pixel's ray, at the analytic range of the box scaled by (k, k, 1)."""
    img, d = box_room(box)
    for seed in range(3):
        key = jax.random.key(seed)
        k = float(augment.synthesis_params(key, d).k)
        q = np.asarray(jsynth(key, img, d), np.float64)
        scale = np.asarray([k, k, 1.0])
        analytic = oracles.box_depth(RAYS, np.multiply(box[0], scale), np.multiply(box[1], scale))
        err = np.linalg.norm(q * scale - analytic[..., None] * RAYS, axis=-1) / analytic
        # Rows 0 and h − 1: for k > 1 they read past the outermost input pixel centre and
        # are clamped to it (rows clamp, DESIGN.md §4), so they show the polar pixel's
        # point at its own colatitude. Left out.
        err = err[1:-1]
        # Bilinear interpolation of the points along a column: on a face it returns a
        # point on the chord, off the ray by second order in the row spacing (measured
        # median ≤ 0.15 %, 90th percentile ≤ 0.6 %); across a crease between two faces
        # the chord cuts the corner (measured max 7 %). A k 3 % off gives a median ≥ 1 %.
        assert np.median(err) < 0.003
        assert np.percentile(err, 90) < 0.015
        assert err.max() < 0.1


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


def test_hole_fill_fills_only_the_warps_holes():
    """``hole_fill`` (``AugConfig.hole_fill``): a warped view's covered pixels are the
    plain warp's, its holes are filled from around them (no black pixel left in a convex
    room); a stretched view is unchanged."""
    img = jnp.asarray(np.random.default_rng(2).random((H, W, 3)) * 0.8 + 0.1, jnp.float32)
    _, d = box_room(MEDIUM)
    key = jax.random.key(2)
    # Both op by op (jitted and eager splats round differently, ~5e-5).
    plain = np.asarray(augment.synthesize(key, img, d, mode="zbuffer"))
    filled = np.asarray(augment.synthesize(key, img, d, mode="zbuffer", hole_fill=8))
    holes = np.all(plain == 0, axis=-1)
    assert 0 < holes.mean() < 0.2
    np.testing.assert_allclose(filled[~holes], plain[~holes], atol=1e-6)
    assert np.all(filled[holes].max(axis=-1) > 0.05)  # filled with the room's colours
    _, large = box_room(LARGE)
    np.testing.assert_array_equal(
        augment.synthesize(key, img, large, hole_fill=8), augment.synthesize(key, img, large)
    )


CLOSET = ((-0.4, -0.35, -1.2), (0.45, 0.4, 1.1))  # 0.85 × 0.75 m, a camera at 1.2 m


def test_room_translation_scales_to_the_room_and_caps_at_the_paper_range():
    """``AugConfig.translation="room"``: the range is ``fraction ×`` the median horizontal
    distance (NumPy), so in a closet every drawn camera stays well inside the walls; in an
    ordinary room the paper's 0.5 m cap holds; an empty map keeps the cap."""
    for box in (CLOSET, MEDIUM):
        _, d = box_room(box)
        e = np.pi / 2 - np.pi * (np.arange(H) + 0.5) / H
        m = np.median(np.asarray(d) * np.cos(e)[:, None])
        got = np.asarray(augment.room_translation(d, (0.5, 0.5, 0.5), 0.25))
        np.testing.assert_allclose(got, np.minimum(0.5, 0.25 * m), rtol=1e-5)
    _, d = box_room(CLOSET)
    keys = jax.random.split(jax.random.key(0), 64)
    ts = np.asarray(jax.vmap(lambda k: augment.synthesis_params(k, d, room_fraction=0.25).t)(keys))
    fixed = np.asarray(jax.vmap(lambda k: augment.synthesis_params(k, d).t)(keys))
    hi = np.asarray(CLOSET[1])
    # The new camera's centre is −Rᵀt: inside the closet for every draw with the room
    # range, outside it for some with the paper's fixed one.
    assert np.abs(ts).max() < 0.25 * 0.5 and np.all(np.abs(ts[:, :2]) < hi[:2] - 0.2)
    assert np.any(np.abs(fixed[:, 0]) > hi[0]) or np.any(np.abs(fixed[:, 1]) > hi[1])
    _, big = box_room(LARGE)
    np.testing.assert_allclose(augment.room_translation(big, (0.5, 0.5, 0.5), 0.25), 0.5)
    empty = np.zeros((H, W), np.float32)
    np.testing.assert_allclose(
        augment.room_translation(empty, (0.5, 0.4, 0.3), 0.25), [0.5, 0.4, 0.3]
    )
