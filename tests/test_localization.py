"""Map-free localization (issue 16): descriptors, the view database, the pipeline, metrics.

The rooms are fixed box rooms with textures written out here (``textured_room``), so the
tests do not depend on the synthetic world's sampled room sizes or styles. Queries are
rendered at known poses (``sample_queries``); their pose convention is checked on its own
(``test_query_poses_follow_poses_transform``) before the pipeline is trusted with it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest
from _localization_rooms import HI, LO, REF, H, W, render, textured_room
from scipy.spatial.transform import Rotation

from jpanocal import equirect, poses
from jpanocal.apps import localization as L
from jpanocal.data import synthetic as S

SMALL_DB = L.DatabaseConfig(n_translations=16, n_rotations=1)


@pytest.fixture(scope="module")
def room():
    """The textured room at 96×192: the reference, its ground-truth database, 10 queries."""
    spec = textured_room([REF])
    image, depth = render(spec, H, W)
    db = L.build_database(image, depth, config=SMALL_DB)
    queries = L.sample_queries(jax.random.key(1), spec, 0, n=10, max_distance=1.0, h=H, w=W)
    return spec, image, depth, db, queries


# --- pose convention of the queries and the metrics --------------------------------------


def test_query_poses_follow_poses_transform():
    # A plain box room (no furniture, no occlusion): every reference point is seen by
    # the query, so transform(B(D_ref), R, t) must land where the query's own depth says.
    spec = S.box_room(LO, HI, [REF])
    q = L.sample_queries(jax.random.key(3), spec, 0, n=3, max_distance=1.0, h=H, w=W)
    _, depth = render(spec, H, W)
    pts = np.asarray(equirect.backproject(depth)).reshape(-1, 3)
    for i in range(3):
        assert 0 < q.distances[i] <= 1.0 and L.free_in_room(spec, q.centres[i])
        moved = np.asarray(poses.transform(pts, q.R[i], q.t[i]))
        row, col, rng = equirect.project(moved, H, W)
        seen = np.asarray(equirect.sample(q.depths[i], row, col))
        # Bilinear lookup across a wall corner blends two walls: compare the median.
        assert np.median(np.abs(seen - np.asarray(rng))) < 0.02
        # The camera centre: -Rᵀ t is the query centre minus the reference's (R_ref = I).
        np.testing.assert_allclose(-q.R[i].T @ q.t[i], q.centres[i] - np.array(REF), atol=1e-5)


def test_pose_errors_and_summary_count_failures():
    R = np.asarray(poses.rotation_from_ypr(0.4))
    t = np.array([0.2, -0.1, 0.05], np.float32)
    # Move the camera centre by 0.15 m and turn it by 3° about a tilted axis.
    dR = Rotation.from_rotvec(np.radians(3.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    centre = -R.T @ t + np.array([0.09, 0.12, 0.0])
    R2 = dR @ R
    t2 = -R2 @ centre
    te, re = L.pose_errors(R2, t2, R, t)
    assert te == pytest.approx(0.15, abs=1e-6) and re == pytest.approx(3.0, abs=1e-4)
    assert L.pose_errors(R, t, R, t) == pytest.approx((0.0, 0.0), abs=1e-5)
    assert L.pose_errors(R * np.nan, t, R, t) == (math.inf, math.inf)
    s = L.summarize_localization([0.05, 0.15, 0.3, 1.0], [1.0, 8.0, 2.0, 1.0], [1, 1, 1, 0])
    assert s["queries"] == 4 and s["localized"] == 3 and s["failures"] == 1
    assert s[L.accuracy_key(0.1, 5)] == 0.25 and s[L.accuracy_key(0.2, 10)] == 0.5
    # The failed query counts as infinite errors: medians of (0.05, 0.15, 0.3, inf) and
    # (1, 2, 8, inf).
    assert s["median_t_m"] == pytest.approx(0.225) and s["median_r_deg"] == pytest.approx(5.0)
    assert L.summarize_localization([1.0], [1.0], [False])["median_t_m"] == math.inf


# --- descriptors ---------------------------------------------------------------------------


def test_global_descriptor_is_yaw_invariant_and_sees_position(room):
    spec, image, *_ = room
    # Jitted: eagerly its ~100 small ops are dispatched one by one.
    describe = jax.jit(lambda x, m: L.global_descriptor(x, mask=m))
    full = np.ones(image.shape[:2], bool)
    d = np.asarray(describe(image, full))
    assert d.ndim == 1 and np.linalg.norm(d) == pytest.approx(1.0, abs=1e-5)
    # A yaw rolls the columns: histograms and spectrum magnitudes do not change.
    for k in (1, 37, 96):
        rolled = np.asarray(describe(np.roll(image, k, axis=1), full))
        np.testing.assert_allclose(rolled, d, atol=1e-5)
    # Moving the camera by 1 m changes it far more than float rounding.
    moved, _ = L.render_at(spec, [(1.0, 0.3, 1.3)], [np.eye(3)], h=H, w=W)
    assert np.linalg.norm(np.asarray(describe(moved[0], full)) - d) > 0.05
    # Masked pixels are ignored: garbage there changes nothing.
    mask = np.ones(image.shape[:2], bool)
    mask[:, 40:60] = False
    junk = image.copy()
    junk[:, 40:60] = np.random.default_rng(0).uniform(size=junk[:, 40:60].shape)
    np.testing.assert_allclose(
        np.asarray(describe(junk, mask)), np.asarray(describe(image, mask)), atol=1e-6
    )


def test_local_features_see_across_the_seam(room):
    _, image, *_ = room
    h, w = image.shape[:2]
    f = L.local_features(image)
    assert len(f.positions) > 50 and f.descriptors.shape == (len(f.positions), 128)
    assert np.all((f.positions[:, 1] >= 0) & (f.positions[:, 1] < w))
    # Rolled by half a turn, the old seam is mid-image: most keypoints come back at the
    # rolled position (SIFT's pyramid sees the padded borders differently, so not all).
    g = L.local_features(np.roll(image, w // 2, axis=1))
    expect = np.stack([f.positions[:, 0], np.mod(f.positions[:, 1] + w // 2, w)], -1)
    d = np.abs(expect[:, None] - g.positions[None])
    d[..., 1] = np.minimum(d[..., 1], w - d[..., 1])
    assert np.mean(np.min(np.max(d, -1), 1) < 0.5) > 0.8


def test_flat_images_have_no_features_and_match_nothing():
    flat = np.full((32, 64, 3), 0.5, np.float32)
    for method in L.FEATURES:
        f = L.local_features(flat, method=method)
        assert len(f.positions) == 0 and f.descriptors.shape[0] == 0
        assert L.match_features(f, f).shape == (0, 2)
    assert L.local_features(flat, mask=np.zeros((32, 64), bool)).positions.shape == (0, 2)


def test_match_features_is_mutual_nearest_with_a_ratio_test():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 16)).astype(np.float32)
    b = np.concatenate([a[:25] + 0.05 * rng.normal(size=(25, 16)), rng.normal(size=(30, 16))])
    b = b.astype(np.float32)
    fa = L.Features(np.zeros((40, 2), np.float32), a, np.zeros((40, 3), np.float32))
    fb = L.Features(np.zeros((55, 2), np.float32), b, np.zeros((55, 3), np.float32))
    got = {tuple(m) for m in L.match_features(fa, fb, ratio=0.8)}
    # Brute-force oracle: i ↔ j mutual nearest, and d1 < 0.8 · d2 for i's neighbours.
    D = np.linalg.norm(a[:, None] - b[None], axis=-1)
    want = set()
    for i in range(40):
        j = int(np.argmin(D[i]))
        d1, d2 = np.sort(D[i])[:2]
        if int(np.argmin(D[:, j])) == i and d1 < 0.8 * d2:
            want.add((i, j))
    assert got == want and {(i, i) for i in range(25)} <= got


# --- the database --------------------------------------------------------------------------


def test_view_poses_lie_in_free_space_of_the_map(room):
    spec, _, depth, *_ = room
    cfg = L.DatabaseConfig(n_translations=20, n_rotations=3)
    R, t = L.sample_view_poses(depth, config=cfg)
    assert R.shape == (60, 3, 3) and t.shape == (60, 3)
    centres = np.einsum("nji,nj->ni", R, -t)
    np.testing.assert_allclose(centres[:3], 0.0, atol=1e-6)  # the reference comes first
    for k in range(3):  # N_r yaws 2πk/N_r per centre, upright
        np.testing.assert_allclose(
            R[k], np.asarray(poses.rotation_from_ypr(2 * math.pi * k / 3)), atol=1e-6
        )
    world = centres + np.array(REF)
    assert all(L.free_in_room(spec, c, margin=0.25) for c in world[3:])  # 0.3 m clearance
    assert np.all(np.abs(centres[:, 2]) <= 0.2 + 1e-6)
    # Different seeds draw different centres; no map gives no poses.
    _, t2 = L.sample_view_poses(depth, config=dataclasses.replace(cfg, seed=1))
    assert np.allclose(t2[:3], t[:3]) and not np.allclose(t2[3:], t[3:])
    assert L.sample_view_poses(np.zeros_like(depth), config=cfg)[0].shape == (0, 3, 3)


def test_view_points_lie_on_the_room_surfaces():
    # A turned and shifted view of a plain box room, its depth rendered exactly: every
    # keypoint's map point (reference frame, + the reference's centre) is on a wall.
    R = np.asarray(poses.rotation_from_ypr(0.7, pitch=0.1))
    centre = np.array([0.4, -0.3, 0.1])
    t = -R @ centre
    # The view camera's camera-to-world rotation is Rᵀ (p_view = R p_ref + t).
    view = S.box_room(LO, HI, [np.array(REF) + centre], rotations=R.T[None].astype(np.float32))
    _, vdepth = render(view, H, W)
    pos = np.random.default_rng(0).uniform([0, 0], [H - 1, W], (200, 2)).astype(np.float32)
    world = L.view_points(pos, vdepth, R, t).astype(np.float64) + np.array(REF)
    to_face = np.minimum(np.abs(world - np.array(LO)), np.abs(world - np.array(HI))).min(1)
    # Range from the nearest pixel centre along the sub-pixel ray: off the wall by at
    # most ~half a pixel's angle times the range (π/96 · 3 m / 2 ≈ 0.05 m), most far less.
    assert np.median(to_face) < 0.02 and np.max(to_face) < 0.08
    # A hole (depth 0) gives NaN.
    assert np.isnan(L.view_points(pos[:1], np.zeros_like(vdepth), R, t)).all()


def test_database_describes_every_view(room):
    _, _, _, db, _ = room
    assert db.size == 16 and db.descriptors.shape[0] == 16 and len(db.features) == 16
    for f in db.features:
        assert len(f.positions) > 10 and np.all(np.isfinite(f.points))
    assert set(db.timings) >= {"render_s", "global_s", "local_s", "total_s"}


# --- the pipeline --------------------------------------------------------------------------


def test_accuracy_with_a_perfect_map(room):
    # Ground-truth reference depth: at least 8 of 10 queries within 1 m (any yaw) to
    # (0.1 m, 5°) (issue 16). Measured: 10 of 10, median 1.7 cm and 0.3°.
    _, _, _, db, q = room
    cfg = L.LocalizeConfig(database=SMALL_DB)
    errs = []
    for i in range(len(q.images)):
        r = L.localize_query(db, q.images[i], config=cfg)
        errs.append(L.pose_errors(r.R, r.t, q.R[i], q.t[i]) if r.success else (math.inf,) * 2)
        assert np.all(np.isfinite(r.R)) and r.R.shape == (3, 3) and r.t.shape == (3,)
    s = L.summarize_localization([e[0] for e in errs], [e[1] for e in errs], [True] * 10)
    assert len(q.images) == 10 and np.all(q.distances <= 1.0)
    assert s[L.accuracy_key(0.1, 5)] >= 0.8, errs


def test_pipeline_localizes_a_query_half_a_metre_away():
    # The whole entry point on a tiny problem: 6 translations × 2 yaws, GT depth.
    spec = textured_room([REF])
    image, depth = render(spec, H, W)
    centre = np.array([0.5, 0.0, 0.0])
    rot = np.asarray(poses.rotation_from_ypr(1.1))
    q_img, _ = L.render_at(spec, [np.array(REF) + centre], [rot], h=H, w=W)
    R_true, t_true = L.relative_pose(REF, np.eye(3), np.array(REF) + centre, rot)
    cfg = L.LocalizeConfig(database=L.DatabaseConfig(n_translations=6, n_rotations=2))
    r = L.localize(q_img[0], image, depth, config=cfg)
    assert r.success and r.reason == "" and r.inliers >= cfg.min_inliers
    te, re = L.pose_errors(r.R, r.t, R_true, t_true)
    assert te < 0.1 and re < 5.0, (te, re)
    assert r.inlier_mask.shape == (len(r.matches),) and r.inlier_mask.sum() == r.inliers
    assert r.view in r.candidates and len(r.candidates) == len(r.match_counts) == cfg.top_k


def test_degenerate_inputs_are_not_localized_and_count_as_failures(room):
    _, image, depth, db, q = room
    cfg = L.LocalizeConfig(database=SMALL_DB)
    flat = np.full_like(image, 0.5)
    results = {
        # A query without a single feature.
        "no features": L.localize_query(db, flat, config=cfg),
        # A map without depth: no free pose, no view.
        "empty database": L.localize(q.images[0], image, np.zeros_like(depth), config=cfg),
        # Fewer matches than the solver is allowed to start from.
        "too few matches": L.localize_query(
            db, q.images[0], config=dataclasses.replace(cfg, min_matches=10_000)
        ),
        # Matches, but no pose with enough inliers.
        "too few inliers": L.localize_query(
            db, q.images[0], config=dataclasses.replace(cfg, min_inliers=10_000)
        ),
    }
    for what, r in results.items():
        assert not r.success, what
        assert r.reason.startswith(
            {"no features": "query has 0", "empty database": "empty database"}.get(what, what)
        ), (what, r.reason)
        assert np.array_equal(r.R, np.eye(3)) and np.array_equal(r.t, np.zeros(3)), what
    assert results["empty database"].view == -1
    errs = [L.pose_errors(r.R, r.t, q.R[0], q.t[0]) for r in results.values()]
    s = L.summarize_localization(
        [e[0] for e in errs], [e[1] for e in errs], [r.success for r in results.values()]
    )
    assert s["failures"] == 4 and s["localized"] == 0
    assert s[L.accuracy_key(0.1, 5)] == 0.0 and s["median_t_m"] == math.inf
    assert not any(math.isnan(v) for v in s.values())
    with pytest.raises(ValueError, match="shape"):
        L.localize_query(db, image[:32], config=cfg)
