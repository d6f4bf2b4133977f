"""The synthetic world: exact depth, occlusion, openings, domains, determinism."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal import cli, poses
from jpanocal.data import synthetic as S
from jpanocal.data.io import split_cameras
from jpanocal.data.stanford import StanfordDataset
from jpanocal.data.synthetic import sampling
from oracles import box_depth, box_entry_depth, rays

H, W = 32, 64
LO, HI = (-2.0, -1.5, 0.0), (3.0, 2.5, 2.7)
CAMS = [(0.3, 0.2, 1.3), (-1.5, 2.0, 0.4), (2.5, -1.0, 2.2)]


def _depth(spec, c, maybe_jit, h=H, w=W):
    fn = maybe_jit(S.render_depth, static_argnames=("h", "w"))
    return np.asarray(fn(spec, c, h=h, w=w))


@pytest.mark.parametrize("c", range(3))
def test_empty_room_depth_matches_ray_box_oracle(c, maybe_jit):
    spec = S.box_room(LO, HI, CAMS)
    ref = box_depth(rays(H, W), LO, HI, CAMS[c])
    # float32 rays (≤ 5e-7 off the float64 oracle's) and float32 slab arithmetic at depths
    # ≤ 6 m: ~1e-6 relative. Measured 3.8e-6 m here; the same bound in the tests below.
    np.testing.assert_array_less(np.abs(_depth(spec, c, maybe_jit) - ref), 1e-5)


def test_render_returns_the_same_exact_depth_and_a_valid_image():
    # jit only: eagerly, the shading graph dispatches (and compiles) some 300 ops one by
    # one, about 13 s; the geometry it shares with render_depth is tested eagerly above.
    spec = S.box_room(LO, HI, CAMS)
    image, depth = S.render_jit(spec, 1, h=H, w=W, samples=4)
    assert image.shape == (H, W, 3) and image.dtype == jnp.float32
    assert depth.shape == (H, W) and depth.dtype == jnp.float32
    ref = box_depth(rays(H, W), LO, HI, CAMS[1])
    # float32 ray casting, as in the empty-room test: measured 2.7e-6 m.
    np.testing.assert_array_less(np.abs(np.asarray(depth) - ref), 1e-5)
    img = np.asarray(image)
    assert np.all(np.isfinite(img)) and img.min() >= 0 and img.max() <= 1
    assert img.std() > 0.02  # textured and shaded, not flat


def test_rotated_camera_casts_rotated_rays(maybe_jit):
    R = np.asarray(poses.rotation_from_ypr(0.7, pitch=0.3, roll=-0.25))
    spec = S.box_room(LO, HI, CAMS[:1], rotations=R[None])
    ref = box_depth(rays(H, W) @ R.T, LO, HI, CAMS[0])
    # float32 ray casting, as in the empty-room test: measured 8.6e-7 m.
    np.testing.assert_array_less(np.abs(_depth(spec, 0, maybe_jit) - ref), 1e-5)


def test_furniture_occludes_the_walls(maybe_jit):
    box = ((0.8, -0.6, 0.0), (1.6, 0.6, 0.9))
    spec = S.box_room(LO, HI, CAMS[:1], boxes=[box])
    d = rays(H, W)
    walls = box_depth(d, LO, HI, CAMS[0])
    entry = box_entry_depth(d, *box, origin=CAMS[0])
    ref = np.minimum(walls, entry)
    got = _depth(spec, 0, maybe_jit)
    # float32 ray casting, as in the empty-room test: measured 1.2e-6 m.
    np.testing.assert_array_less(np.abs(got - ref), 1e-5)
    hit = entry < walls
    assert hit.sum() > 20  # the box really covers part of the view
    assert np.all(got[hit] < walls[hit])


def test_an_open_doorway_shows_depth_beyond_the_wall(maybe_jit):
    # A doorway in the +x wall leading into a 1.5 m deep recess.
    door = ((HI[0] - 0.01, -0.5, 0.0), (HI[0] + 1.5, 0.5, 2.1))
    spec = S.box_room(LO, HI, CAMS[:1], openings=[door])
    d = rays(H, W)
    walls = box_depth(d, LO, HI, CAMS[0])
    p = np.asarray(CAMS[0]) + walls[..., None] * d
    through = (np.abs(p[..., 0] - HI[0]) < 1e-6) & (np.abs(p[..., 1]) < 0.5) & (p[..., 2] < 2.1)
    recess = box_depth(d, *door, origin=CAMS[0])  # slab exit also holds from outside
    ref = np.where(through, recess, walls)
    got = _depth(spec, 0, maybe_jit)
    assert through.sum() > 10
    # Pixels whose ray grazes the doorway's edge (within float error) may go either way.
    edge = np.abs(recess - walls) > 1e-3
    # float32 ray casting, as in the empty-room test: measured 1.2e-6 m.
    np.testing.assert_array_less(np.abs(got - ref)[edge], 1e-5)
    assert np.all(got[through] > walls[through] - 1e-5)  # the same float32 bound
    assert np.sum(got[through] > walls[through] + 1.0) >= 5  # some see the recess's far wall


def test_vmap_over_cameras_equals_a_loop():
    spec = S.box_room(LO, HI, CAMS, boxes=[((0.8, -0.6, 0.0), (1.6, 0.6, 0.9))])
    one = jax.jit(lambda c: S.render_depth(spec, c, H, W))
    batch = jax.jit(jax.vmap(lambda c: S.render_depth(spec, c, H, W)))(jnp.arange(3))
    loop = jnp.stack([one(c) for c in range(3)])
    np.testing.assert_allclose(np.asarray(batch), np.asarray(loop), rtol=0, atol=1e-6)


def test_yaw_of_whole_columns_is_a_column_roll():
    spec = S.sample_room(jax.random.key(3), "source", n_cameras=1)
    s = 5
    R = np.asarray(poses.rotation_from_ypr(2 * math.pi * s / W))
    rot = dataclasses.replace(spec, cam_rot=R[None])
    up, turned = S.render_depth_jit(spec, 0, h=H, w=W), S.render_depth_jit(rot, 0, h=H, w=W)
    # The yaw's float32 cos/sin tilt each ray by ~1e-7 rad, then float32 ray casting at
    # depths ≤ 4.5 m: measured 1.7e-6 m (tightened from 2e-4).
    np.testing.assert_allclose(np.asarray(turned), np.roll(np.asarray(up), s, axis=1), atol=1e-5)


def test_rotation_domain_depth_is_upright_depth_resampled_by_the_rotation():
    from jpanocal import equirect

    spec = S.sample_room(jax.random.key(11), "rotation", n_cameras=2)
    for c in range(2):
        R = np.asarray(spec.cam_rot[c])
        assert not np.allclose(R, np.eye(3))
        upright = dataclasses.replace(
            spec, cam_rot=np.broadcast_to(np.eye(3, dtype=np.float32), (2, 3, 3))
        )
        hi_res = np.asarray(S.render_depth_jit(upright, c, h=4 * H, w=4 * W))
        rotated = np.asarray(S.render_depth_jit(spec, c, h=H, w=W))
        row, col, _ = equirect.project(jnp.asarray(rays(H, W) @ R.T, jnp.float32), 4 * H, 4 * W)
        resampled = np.asarray(equirect.sample(jnp.asarray(hi_res), row, col))
        rel = np.abs(resampled - rotated) / rotated
        # Bilinear resampling blurs depth edges, so judge the bulk, not every pixel. On the
        # walls, linear interpolation of the depth's curvature at 4× the resolution gives
        # ~1e-4: measured medians 1.2e-4 and 1.3e-4 (was 2e-3). Off by more than 2 %: the
        # pixels at depth edges, measured 0.4 % and 0.6 % (was 5 % allowed).
        assert np.median(rel) < 1e-3
        assert np.mean(rel < 0.02) > 0.97


GEOMETRIC = ("source", *S.GEOMETRIC_DOMAINS)


def _mean_ln(spec, c, h=24, w=48):
    # A different resolution from sample_room's own 16×32 check.
    return float(np.mean(np.log(np.asarray(S.render_depth_jit(spec, c, h=h, w=w), np.float64))))


@pytest.mark.parametrize("domain", GEOMETRIC)
def test_domain_log_depth_band_over_50_rooms(domain):
    lo, hi = S.LOG_DEPTH_RANGE[domain]
    means = []
    for i in range(50):
        spec = S.sample_room(jax.random.key(1000 + i), domain, n_cameras=2)
        means += [_mean_ln(spec, c) for c in range(2)]
    means = np.asarray(means)
    # The band is enforced at 16×32; at 24×48 the statistic moves by a few hundredths
    # (measured up to 0.02 in these 100 panoramas), hence the 0.03 margin.
    assert np.all((means > lo - 0.03) & (means < hi + 0.03)), (means.min(), means.max())


def test_the_bands_leave_gaps_the_stretch_trigger_can_see():
    # Issue 14: the source spans the original's thresholds (0.1, 0.9); large lies
    # above ln D = 1.3 and small below −0.1, with no overlap with the source.
    lo_s, hi_s = S.LOG_DEPTH_RANGE["source"]
    assert lo_s <= 0.1 and hi_s >= 0.9
    assert S.LOG_DEPTH_RANGE["large"][0] >= 1.3 > hi_s
    assert S.LOG_DEPTH_RANGE["small"][1] <= -0.1 < lo_s


def test_source_rooms_have_matterport_like_variety():
    # Footprints about 2.5–12 m, ceilings 2.3–4.5 m, cameras at 1.0–1.7 m, and a mean
    # ln D spread over most of the band (not piled at one room size).
    sides, heights, cams, lns = [], [], [], []
    for i in range(40):
        spec = S.sample_room(jax.random.key(3000 + i), "source", n_cameras=2)
        size = np.asarray(spec.room_hi) - np.asarray(spec.room_lo)
        sides += list(size[:2])
        heights.append(size[2])
        cams += list(np.asarray(spec.cam_pos)[:, 2])
        lns += [_mean_ln(spec, c) for c in range(2)]
    assert 2.5 <= min(sides) and max(sides) <= 12.0 and max(sides) > 8.0
    assert 2.3 <= min(heights) and max(heights) <= 4.5 and max(heights) - min(heights) > 1.5
    assert 1.0 <= min(cams) and max(cams) <= 1.7
    # Measured over these 80 panoramas: 5th / 95th percentiles 0.25 / 0.86.
    p5, p95 = np.percentile(lns, [5, 95])
    assert p5 < 0.35 and p95 > 0.75


def test_low_camera_domain_is_the_source_seen_from_a_robot():
    for i in range(10):
        spec = S.sample_room(jax.random.key(i), "low_camera", n_cameras=4)
        z = np.asarray(spec.cam_pos)[:, 2]
        assert np.all((z >= 0.4) & (z <= 0.7))
        size = np.asarray(spec.room_hi) - np.asarray(spec.room_lo)
        assert 2.3 <= size[2] <= 4.5


@pytest.mark.parametrize("domain", GEOMETRIC)
def test_domain_geometry_hits_its_band_without_much_rejection(domain):
    # The rejection in sample_room is a safety net: most raw draws are already in band.
    lo, hi = S.LOG_DEPTH_RANGE[domain]
    rng = np.random.default_rng(7)
    ok = []
    for _ in range(20):
        m = sampling._mean_log_depths(sampling._sample_once(rng, domain, 2))
        ok.append(bool(np.all((m > lo) & (m < hi))))
    # A property of the samplers, not a rounding bound: of 40 draws (seed 7) measured
    # 0.85 (large), 0.95 (source) and 0.97 (the other domains).
    assert np.mean(ok) >= 0.75


def test_source_domain_properties():
    spec = S.sample_room(jax.random.key(5), "source", n_cameras=4)
    z = np.asarray(spec.cam_pos)[:, 2]
    assert np.all((z >= 1.0) & (z <= 1.7))
    np.testing.assert_array_equal(np.asarray(spec.cam_rot), np.broadcast_to(np.eye(3), (4, 3, 3)))
    assert spec.n_boxes <= S.MAX_BOXES


def test_cameras_are_in_free_space():
    for i in range(10):
        spec = S.sample_room(jax.random.key(i), "source", n_cameras=4)
        for p in np.asarray(spec.cam_pos):
            assert np.all(p > spec.room_lo) and np.all(p < spec.room_hi)
            for lo, hi, ok in zip(spec.box_lo, spec.box_hi, spec.box_valid, strict=True):
                assert not (ok and np.all(p >= lo) and np.all(p <= hi))


def test_rotation_domain_angles_are_in_range():
    for i in range(5):
        spec = S.sample_room(jax.random.key(i), "rotation", n_cameras=4)
        for R in np.asarray(spec.cam_rot, np.float64):
            # float32 rotation entries: orthonormal to a few ulps, measured 1.3e-7; the
            # angles read back from them move by ~1e-7 (both were 1e-5).
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
            pitch = -math.asin(np.clip(R[2, 0], -1, 1))
            roll = math.atan2(R[2, 1], R[2, 2])
            assert abs(pitch) <= math.pi / 8 + 1e-6 and abs(roll) <= math.pi / 8 + 1e-6


@pytest.mark.parametrize("domain", S.DOMAINS)
def test_every_domain_is_reproducible_from_its_seed(domain):
    a = S.make_panoramas(domain, n_rooms=1, cameras_per_room=1, h=16, w=32, seed=4, samples=1)
    b = S.make_panoramas(domain, n_rooms=1, cameras_per_room=1, h=16, w=32, seed=4, samples=1)
    c = S.make_panoramas(domain, n_rooms=1, cameras_per_room=1, h=16, w=32, seed=5, samples=1)
    np.testing.assert_array_equal(a[0].image, b[0].image)
    np.testing.assert_array_equal(a[0].depth, b[0].depth)
    assert a[0].camera_id == b[0].camera_id and a[0].room == b[0].room
    assert not np.array_equal(a[0].depth, c[0].depth)
    assert a[0].image.dtype == np.float32 and a[0].image.shape == (16, 32, 3)


def test_photometric_domains_shift_the_source_rooms():
    src = S.make_panoramas("source", n_rooms=1, cameras_per_room=1, h=16, w=32, seed=2, samples=1)[
        0
    ]
    low = S.make_panoramas(
        "low_light", n_rooms=1, cameras_per_room=1, h=16, w=32, seed=2, samples=1
    )[0]
    np.testing.assert_array_equal(low.depth, src.depth)
    np.testing.assert_allclose(low.image, 0.75 * src.image, atol=1e-6)


def test_first_rooms_do_not_depend_on_n_rooms():
    a = S.make_panoramas("source", n_rooms=1, cameras_per_room=2, h=16, w=32, seed=9, samples=1)
    b = S.make_panoramas("source", n_rooms=2, cameras_per_room=2, h=16, w=32, seed=9, samples=1)
    assert len(b) == 4 and len({p.camera_id for p in b}) == 4
    for x, y in zip(a, b[:2], strict=True):
        np.testing.assert_array_equal(x.depth, y.depth)


def test_bad_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="expected domain"):
        S.sample_room(jax.random.key(0), "underwater")
    with pytest.raises(ValueError, match="expected domain"):
        S.make_panoramas("underwater", n_rooms=1)
    with pytest.raises(ValueError, match="expected n_cameras"):
        S.sample_room(jax.random.key(0), "source", n_cameras=0)
    spec = S.box_room(LO, HI, CAMS)
    with pytest.raises(ValueError, match="expected h"):
        S.render(spec, 0, 0, W)
    with pytest.raises(ValueError, match="expected samples"):
        S.render(spec, 0, H, W, samples=3)
    with pytest.raises(ValueError, match="camera_index"):
        S.render_jit(spec, 7, h=H, w=W)


def test_make_dataset_reads_back_through_the_stanford_loader(tmp_path):
    paths = S.make_dataset(
        tmp_path, "small", n_rooms=2, cameras_per_room=2, h=16, w=32, seed=3, samples=1
    )
    mem = S.make_panoramas("small", n_rooms=2, cameras_per_room=2, h=16, w=32, seed=3, samples=1)
    assert len(paths) == 4 and all(p.is_file() for p in paths)
    ds = StanfordDataset(tmp_path, 16, 32)
    got = {p.meta["uuid"]: p for p in ds}
    assert len(got) == 4
    by_room = sorted((p.room, p.depth.sum()) for p in got.values())
    want = sorted((p.room, p.depth.sum()) for p in mem)
    assert [r for r, _ in by_room] == [r for r, _ in want]
    for p in mem:
        (match,) = [
            q
            for q in got.values()
            if np.allclose(q.meta["camera_location"], p.meta["position"], atol=1e-6)
        ]
        assert match.room == p.room
        np.testing.assert_allclose(match.depth, p.depth, atol=0.5 / 512 + 1e-6)  # 1/512 m units
        np.testing.assert_allclose(match.image, p.image, atol=0.5 / 255 + 1e-6)  # 8-bit RGB
    train, test = split_cameras(ds, 0.5, seed=0)
    assert len(train) == 2 and len(test) == 2
    assert {e.room for e in train} == {e.room for e in test}


def test_synth_cli_writes_the_layout(tmp_path, capsys):
    out = tmp_path / "large"
    rc = cli.main(
        [
            "synth",
            "--domain",
            "large",
            "--rooms",
            "1",
            "--cameras",
            "2",
            "--height",
            "16",
            "--width",
            "32",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    rgb = sorted((out / "area_1" / "pano" / "rgb").glob("*_rgb.png"))
    depth = sorted((out / "area_1" / "pano" / "depth").glob("*_depth.png"))
    assert len(rgb) == 2 and len(depth) == 2
    assert "_frame_equirectangular_domain_rgb.png" in rgb[0].name
    assert "wrote 2 panoramas" in capsys.readouterr().out
    assert cli.main(["synth", "--domain", "nowhere", "--rooms", "1", "--out", str(out)]) == 2
