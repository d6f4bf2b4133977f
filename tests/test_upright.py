"""Levelling tilted panoramas (``jpanocal/upright.py``) and ``ours``'s use of it.

The rotation against a NumPy/SciPy oracle and exact column rolls; the up direction on
analytic depth of tilted cameras (the synthetic world's ground truth); the bundled model
levelling a tilted camera and leaving an upright one alone; and the calibration's
plumbing: what it predicts on a levelled panorama comes back in the camera's frame.
"""

from __future__ import annotations

import math

import _standins
import jax
import numpy as np
import pytest
from scipy import ndimage

from jpanocal import calibrate as C
from jpanocal import pipeline
from jpanocal import upright as U
from jpanocal.data import synthetic
from jpanocal.poses import rotation_from_ypr


def _smooth(h=32, w=64):
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    base = 0.5 + 0.3 * np.sin(2 * np.pi * x) * np.cos(np.pi * y)
    return np.stack([base, base[::-1], 0.5 + 0.2 * np.cos(2 * np.pi * x)], -1).astype(np.float32)


def _oracle_rotate(image, R):
    """out(d) = image(Rᵀ d) with the frame's formulas written out and SciPy's bilinear
    interpolation (columns wrapped by padding, rows clamped)."""
    h, w = image.shape[:2]
    r, c = np.mgrid[0:h, 0:w].astype(np.float64)
    e = np.pi / 2 - np.pi * (r + 0.5) / h
    a = np.pi - 2 * np.pi * (c + 0.5) / w
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1)
    s = d @ np.asarray(R, np.float64)  # (Rᵀ d)ᵀ
    es = np.arctan2(s[..., 2], np.hypot(s[..., 0], s[..., 1]))
    az = np.arctan2(s[..., 1], s[..., 0])
    row = np.clip((np.pi / 2 - es) * h / np.pi - 0.5, 0, h - 1)
    col = np.mod((np.pi - az) * w / (2 * np.pi) - 0.5, w)
    pad = np.pad(image, ((0, 0), (0, 1), (0, 0)), mode="wrap")
    return np.stack(
        [ndimage.map_coordinates(pad[..., k], [row, col], order=1) for k in range(3)], -1
    )


def test_rotate_panorama_matches_an_oracle_and_rolls_under_yaw():
    img = _smooth()
    R = np.asarray(rotation_from_ypr(0.3, pitch=0.2, roll=-0.15), np.float64)
    np.testing.assert_allclose(U.rotate_panorama(img, R), _oracle_rotate(img, R), atol=2e-5)
    np.testing.assert_allclose(U.rotate_panorama(img, np.eye(3)), img, atol=1e-6)
    # A yaw of k columns is a roll: out(d) = image(Rᵀ d) looks k columns on (azimuth
    # falls with the column), so out[:, c] = image[:, c + k].
    h, w = img.shape[:2]
    for k in (1, 5, -7):
        a = 2 * np.pi * k / w
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        np.testing.assert_allclose(U.rotate_panorama(img, Rz), np.roll(img, -k, axis=1), atol=1e-4)
    # A depth map (h, w) rotates like one channel, and R then Rᵀ comes back (the
    # bilinear lookups twice blur a smooth image by far less than its range).
    depth = 1.0 + img[..., 0]
    back = U.rotate_panorama(U.rotate_panorama(depth, R), R.T)
    assert back.shape == depth.shape
    assert np.abs(back - depth)[4:-4].max() < 0.02


def test_rotate_panorama_refuses_bad_input():
    with pytest.raises(ValueError, match="rotation"):
        U.rotate_panorama(_smooth(), np.ones((3, 3)))
    with pytest.raises(ValueError, match="rotation"):
        U.rotate_panorama(_smooth(), np.eye(2))
    with pytest.raises(ValueError, match="panorama"):
        U.rotate_panorama(np.zeros(5), np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        U.rotate_panorama(np.full((8, 16), np.nan), np.eye(3))


def test_level_image_keeps_pixels_and_their_noise():
    """``level_image`` samples the nearest pixel: every output pixel is an input pixel,
    a smooth image comes out as the bilinear rotation does (within half a pixel's
    change), and independent pixel noise keeps its spread, which bilinear sampling
    lowers (the reason the levelling uses it: the noise gate's BatchNorm statistics)."""
    img = _smooth(64, 128)
    R = np.asarray(rotation_from_ypr(0.4, pitch=0.25, roll=0.1), np.float64)
    near = U.level_image(img, R)
    lin = U.rotate_panorama(img, R)
    flat = {tuple(v) for v in img.reshape(-1, 3).tolist()}
    assert all(tuple(v) in flat for v in near.reshape(-1, 3).tolist())
    # The smooth image changes by at most 0.3·2π/64 per pixel, so rounding to the
    # nearest pixel moves a value by at most ~0.03 (rows and columns half a pixel each).
    assert np.abs(near - lin).max() < 0.035
    # A yaw by whole columns is the same roll under either sampling.
    a = 2 * np.pi * 3 / 128
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(U.level_image(img, Rz), np.roll(img, -3, axis=1), atol=1e-6)
    noise = np.random.default_rng(0).normal(0, 0.1, img.shape).astype(np.float32)
    spread = lambda x: float(np.std(x[16:48] - U.rotate_panorama(img, R)[16:48]))
    # The rows near the horizon, where the rotation moves pixels by fractions.
    assert spread(U.level_image(img + noise, R)) == pytest.approx(0.1, rel=0.05)
    assert spread(U.rotate_panorama(img + noise, R)) < 0.08
    with pytest.raises(ValueError, match="interpolation"):
        U.rotate_panorama(img, R, interpolation="cubic")


def _depth_image(depth):
    """A stand-in "image" carrying the depth in its channels, for predictors that read it."""
    return np.repeat(np.asarray(depth, np.float32)[..., None] / 10.0, 3, axis=-1)


def test_level_needs_the_half_turn_estimate_to_agree():
    """A predictor that returns the depth its image carries is exact under rotations and
    column rolls: on a tilted camera both estimates find the tilt and agree, and ``level``
    fires. A predictor with a bias fixed to the panorama's own grid (its depth seen by a
    camera tilted 16° about the x axis) converges on an upright camera to a 16° tilt,
    but the half-turn estimate finds the opposite one: they disagree by about 32°, and
    ``level`` leaves the camera alone."""
    tilted = synthetic.make_panoramas(
        "rotation", n_rooms=1, cameras_per_room=3, h=64, w=128, seed=0, samples=1
    )
    cam = max(tilted, key=lambda p: U.tilt_degrees(np.asarray(p.meta["rotation"])))
    true_tilt = U.tilt_degrees(np.asarray(cam.meta["rotation"]))
    assert true_tilt > 15

    def exact(x):
        return 10.0 * np.asarray(x)[..., 0]

    R, info = U.level(exact, _depth_image(cam.depth))
    assert info["fired"] and info["agreement"] < 3.0 and info["twin_residual"] < 3.0
    up = R @ np.asarray(cam.meta["rotation"], np.float64).T @ [0.0, 0.0, 1.0]
    assert math.degrees(math.acos(np.clip(up[2], -1, 1))) < 3.0
    B = np.asarray(rotation_from_ypr(0.0, pitch=0.0, roll=math.radians(16)), np.float64)

    def biased(x):
        return U.rotate_panorama(exact(x), B)

    upright = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=1, h=64, w=128)[0]
    R, info = U.level(biased, _depth_image(upright.depth))
    assert info["converged"] and info["tilt"] > U.UPRIGHT_THRESHOLD
    assert info["agreement"] > 25.0 and not info["fired"]
    np.testing.assert_array_equal(R, np.eye(3))
    # Below the threshold no second estimate is made.
    _, info = U.level(exact, _depth_image(upright.depth))
    assert not info["fired"] and info["agreement"] is None


def test_rotation_to_up_is_the_smallest_rotation():
    rng = np.random.default_rng(0)
    z = np.array([0.0, 0.0, 1.0])
    for u in [*rng.normal(size=(5, 3)), z, -z, np.array([1e-9, 0, 1.0])]:
        R = U.rotation_to_up(u)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ (u / np.linalg.norm(u)), z, atol=1e-9)
        axis = np.cross(u, z)
        if np.linalg.norm(axis) > 1e-6:  # the axis of a minimal rotation stays put
            np.testing.assert_allclose(R @ axis, axis, atol=1e-9)
            tilt = math.degrees(math.acos(u[2] / np.linalg.norm(u)))
            assert U.tilt_degrees(R) == pytest.approx(tilt, abs=1e-6)


def test_up_direction_of_tilted_cameras_ground_truth():
    pans = synthetic.make_panoramas(
        "rotation", n_rooms=2, cameras_per_room=3, h=64, w=128, seed=0, samples=1
    )
    for p in pans:
        true_up = np.asarray(p.meta["rotation"]).T @ np.array([0.0, 0.0, 1.0])
        got = U.up_direction(p.depth)
        err = math.degrees(math.acos(np.clip(got @ true_up, -1, 1)))
        # Exact planes: only the pixels where floor meets wall tilt the mean normal.
        assert err < 2.0, (p.camera_id, err)
    upright = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=2, h=64, w=128)
    for p in upright:
        assert U.up_direction(p.depth) @ np.array([0.0, 0.0, 1.0]) > math.cos(math.radians(1))
    with pytest.raises(ValueError, match="depth map"):
        U.up_direction(np.zeros((4, 8, 3)))
    with pytest.raises(ValueError, match="finite"):
        U.up_direction(np.full((8, 16), np.inf))


@pytest.fixture(scope="module")
def native():
    """The bundled model at its native 128×256, where its levelling was measured."""
    model, variables, _ = pipeline.load_model("synthetic-small", size=(128, 256))
    return model, variables


def test_the_bundled_model_levels_tilted_cameras_and_leaves_an_upright_one(native):
    """Six cameras of world seed 7's ``rotation`` rooms (tilts 1–29°) and one upright
    source camera. The estimate is not right for every camera (it converges on some
    images to too small a tilt, and on others not at all: those are left alone), so the
    test asserts what held when the constants were chosen on other rooms: each levelled
    camera ends within 8° of the vertical with its MAE down by a fifth, and the six
    cameras' mean MAE falls by a fifth (measured: 3 levelled, 0.593 → 0.412 with
    bilinear sampling; 3 levelled, 0.593 → 0.423 with ``level_image``'s nearest)."""
    model, variables = native
    rot = synthetic.make_panoramas(
        "rotation", n_rooms=2, cameras_per_room=3, h=128, w=256, seed=7, samples=1
    )
    src = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=1, h=128, w=256)[0]
    images = np.stack([p.image for p in rot] + [src.image])
    levelled, rotations, infos = C.level_panoramas(
        model, variables, images, iterations=U.UPRIGHT_ITERATIONS, threshold=U.UPRIGHT_THRESHOLD
    )
    assert not infos[-1]["fired"] and rotations[-1] is None
    np.testing.assert_array_equal(levelled[-1], src.image)
    fired = [i for i, info in enumerate(infos[:-1]) if info["fired"]]
    assert len(fired) >= 2
    preds, again = C.predict_levelled(
        model,
        variables,
        images[:-1],
        iterations=U.UPRIGHT_ITERATIONS,
        threshold=U.UPRIGHT_THRESHOLD,
    )
    assert [a["tilt"] for a in again] == [b["tilt"] for b in infos[:-1]]  # deterministic
    raw = C.predict_sharded(model, variables, images[:-1])
    err = lambda d, p: float(np.abs(d - p.depth)[p.depth > 0].mean())
    for i in fired:
        up = rotations[i] @ np.asarray(rot[i].meta["rotation"], np.float64).T @ [0.0, 0.0, 1.0]
        assert math.degrees(math.acos(np.clip(up[2], -1, 1))) < 8
        assert err(preds[i], rot[i]) < 0.8 * err(raw[i], rot[i])
    for i in set(range(len(rot))) - set(fired):
        np.testing.assert_allclose(preds[i], raw[i], rtol=1e-5, atol=1e-5)
    before = np.mean([err(d, p) for d, p in zip(raw, rot, strict=True)])
    after = np.mean([err(d, p) for d, p in zip(preds, rot, strict=True)])
    assert after < 0.8 * before
    with pytest.raises(ValueError, match="iterations"):
        U.level(lambda x: x[..., 0], src.image, iterations=0)
    with pytest.raises(ValueError, match="threshold"):
        U.level(lambda x: x[..., 0], src.image, threshold=float("nan"))


def test_unlevel_and_evaluate_rotate_predictions_back():
    rng = np.random.default_rng(0)
    preds = 1.0 + rng.uniform(size=(2, 16, 32)).astype(np.float32)
    R = np.asarray(rotation_from_ypr(0.0, pitch=0.3), np.float64)
    out = C.unlevel(preds, [None, R])
    np.testing.assert_array_equal(out[0], preds[0])
    np.testing.assert_allclose(out[1], U.rotate_panorama(preds[1], R.T), atol=1e-6)
    with pytest.raises(ValueError, match="rotations"):
        C.unlevel(preds, [None])


CFG = C.CalibConfig(
    method="ours",
    prepasses=("level",),
    split=0.5,
    aug=C.AugConfig(n_aug=2),
    optim=C.OptimConfig(lr=1e-4, batch_size=2),
)


def test_ours_levels_a_tilted_room_and_scores_in_the_cameras_frame(monkeypatch):
    """At 32×64 (the suite's size, with test_calibrate.py's compiled step; outside the
    model's trained sizes, where its tilt estimate does not converge), a threshold of 0°
    and no convergence or agreement test level every panorama: the after predictions are the final
    network's on the levelled images, rotated back."""
    monkeypatch.setattr(U, "UPRIGHT_CONVERGED", 180.0)
    monkeypatch.setattr(U, "UPRIGHT_AGREE", 180.0)
    model, variables = _standins.pretrained_model_and_variables()
    room = synthetic.make_panoramas(
        "rotation", n_rooms=1, cameras_per_room=4, h=32, w=64, seed=0, samples=1
    )
    cfg = CFG.replace(upright_threshold=0.0)
    res = C.calibrate_offline(model, variables, room, cfg, key=jax.random.key(0), progress=False)
    assert [u["index"] for u in res.upright] == [0, 1, 2, 3]
    assert all(u["fired"] for u in res.upright)
    rots = {u["index"]: np.asarray(u["rotation"]) for u in res.upright}
    held = [room[i] for i in res.eval_indices]
    levelled = np.stack(
        [U.level_image(p.image, rots[i]) for i, p in zip(res.eval_indices, held, strict=True)]
    )
    expect = C.unlevel(
        C.predict_sharded(model, res.variables, levelled), [rots[i] for i in res.eval_indices]
    )
    np.testing.assert_allclose(res.after_predictions, expect, rtol=1e-5, atol=1e-5)
    rows = [C.image_metrics(d, p.depth) for d, p in zip(expect, held, strict=True)]
    assert C.summarize(res.after)["mae"] == pytest.approx(C.summarize(rows)["mae"], rel=1e-5)
    # Without the pre-pass: no levelling.
    none = C.calibrate_offline(
        model,
        variables,
        room,
        CFG.replace(prepasses=()),
        key=jax.random.key(0),
        progress=False,
    )
    assert none.upright == ()


def test_the_levelling_changes_nothing_where_nothing_is_levelled():
    """Where no panorama is levelled, the run with the pre-pass is the run without it bit
    for bit. (At
    this size the model is outside its trained sizes and its estimate reads tilts on
    upright cameras, so the threshold is set above them all; at the native size the
    bundled model leaves an upright camera alone: the test above.)"""
    model, variables = _standins.pretrained_model_and_variables()
    room = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=4, h=32, w=64, samples=1)
    key = jax.random.key(3)
    a = C.calibrate_offline(
        model, variables, room, CFG.replace(upright_threshold=90.0), key=key, progress=False
    )
    b = C.calibrate_offline(
        model, variables, room, CFG.replace(prepasses=()), key=key, progress=False
    )
    assert len(a.upright) == 4 and not any(u["fired"] for u in a.upright)
    np.testing.assert_array_equal(a.after_predictions, b.after_predictions)
    assert b.upright == ()
    # The pre-pass composes with any method: tent levels too.
    t = C.calibrate_offline(
        model,
        variables,
        room,
        CFG.replace(method="tent", upright_threshold=90.0),
        key=key,
        progress=False,
    )
    assert len(t.upright) == 4


def test_the_jobs_line_and_predict_folder_level_with_the_checkpoints_setting(tmp_path, monkeypatch):
    from PIL import Image

    from jpanocal import predict

    silent = {"tilt": 3.0, "fired": False}
    tilted = {"tilt": 21.5, "fired": True}
    line = pipeline.upright_line([silent, tilted], 12.0)
    assert line == (
        "levelling: 1 of 2 panoramas tilted beyond 12° (estimated tilt 3.0–21.5°): "
        "predicted upright and rotated back"
    )
    assert pipeline.upright_line([silent], 12.0).endswith("none rotated")
    # predict_folder with a calibrated checkpoint's meta["upright"]: every image levelled
    # (no convergence or agreement test, threshold 0), its depth rotated back.
    monkeypatch.setattr(U, "UPRIGHT_CONVERGED", 180.0)
    monkeypatch.setattr(U, "UPRIGHT_AGREE", 180.0)
    model, variables = _standins.pretrained_model_and_variables()
    pans = synthetic.make_panoramas("rotation", n_rooms=1, cameras_per_room=2, h=32, w=64)
    paths = []
    for i, p in enumerate(pans):
        paths.append(tmp_path / f"pano{i}.png")
        Image.fromarray((np.asarray(p.image) * 255).round().astype(np.uint8)).save(paths[-1])
    kw = {"h": 32, "w": 64, "progress": False}
    plain = predict.predict_folder(model, variables, paths, out=tmp_path / "a", **kw)
    setting = {"iterations": 2, "threshold": 0.0}
    lev = predict.predict_folder(model, variables, paths, out=tmp_path / "b", upright=setting, **kw)
    assert all(r["levelled"] and r["tilt"] > 0 for r in lev)
    assert "levelled" not in plain[0]
    images = np.stack([predict.resize_rgb(predict.read_rgb(p), 32, 64) for p in paths])
    expect, _ = C.predict_levelled(model, variables, images, iterations=2, threshold=0.0)
    got = np.load(tmp_path / "b" / "pano0_depth.npy")
    np.testing.assert_allclose(got, expect[0], rtol=1e-5, atol=1e-5)


def test_the_experiments_rules_and_half_turn_agree_with_the_library():
    """experiments/upright.py scores the library's rule from recorded rounds: its
    half-turn agreement on the exact and the biased predictors of the test above is the
    one ``level`` computes, and ``score`` fires where both rules say so."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import upright as X

    upright = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=1, h=64, w=128)[0]
    B = np.asarray(rotation_from_ypr(0.0, pitch=0.0, roll=math.radians(16)), np.float64)

    def biased(x):
        return U.rotate_panorama(10.0 * np.asarray(x)[..., 0], B)

    image = _depth_image(upright.depth)
    seq = X.record_both(biased, upright._replace(image=image), 5, "nearest")
    _, info = U.level(biased, image)
    assert seq[5, 0] == pytest.approx(info["tilt"], abs=1e-6)
    assert seq[5, 1] == pytest.approx(info["residual"], abs=1e-6)
    assert seq[5, 6] == pytest.approx(info["twin_residual"], abs=1e-6)
    assert seq[5, 7] == pytest.approx(info["agreement"], abs=1e-4)
    # score: one image levelled by the converged rule alone, its MAE doubled.
    seqs = np.zeros((2, 2, 8))
    seqs[:, 0, 2] = 1.0
    seqs[:, 1] = [[20.0, 1.0, 2.0, 0, 0, 1, 1.0, 30.0], [5.0, 1.0, 0.5, 0, 0, 1, 1.0, 1.0]]
    loose = X.score(seqs, 1, 12.0, "converged")
    assert loose["levelled"] == 1 and loose["rel_change"] == pytest.approx(0.5)
    strict = X.score(seqs, 1, 12.0, "half-turn")
    assert strict["levelled"] == 0 and strict["rel_change"] == 0.0


def test_levelling_runs_only_at_the_checkpoints_sizes(tmp_path, caplog):
    """``resolution.levels_at``: on at the native size and the sizes with their own
    BatchNorm statistics, and for a checkpoint that records no size; off elsewhere, with
    one warning. ``run_predict`` with a calibrated checkpoint's ``meta["upright"]`` then
    levels at its native size and not at twice it. (``CalibConfig.prepasses``, the
    calibration's switch: the test above.)"""
    import logging

    from PIL import Image

    from jpanocal import predict, resolution
    from jpanocal.models import checkpoint

    meta = {"h": 128, "w": 256, "batch_stats_sizes": [[256, 512]]}
    assert resolution.trained_sizes(meta) == [(128, 256), (256, 512)]
    assert resolution.trained_sizes({}) == []
    with caplog.at_level(logging.WARNING, logger="jpanocal"):
        assert resolution.levels_at(meta, 128, 256) and resolution.levels_at(meta, 256, 512)
        assert resolution.levels_at({}, 64, 128)
        assert not caplog.records
        assert not resolution.levels_at(meta, 64, 128, doing="predicting")
    assert [r.getMessage() for r in caplog.records] == [
        "predicting at 64×128: the levelling of tilted cameras is off (the tilt estimate is "
        "unreliable outside the checkpoint's sizes 128×256, 256×512)"
    ]
    # run_predict reads the checkpoint's meta: a threshold of 0° and no convergence or
    # agreement test would level every image where the levelling runs.
    model, variables = _standins.pretrained_model_and_variables()
    ck = tmp_path / "ck"
    setting = {"iterations": 1, "threshold": 0.0}
    checkpoint.save_checkpoint(
        ck,
        model=model,
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        # As a checkpoint calibrated before issue 39 records it, by a method name that no
        # longer exists. It predicts as before: how a checkpoint predicts is its meta's
        # "upright" (and second set of statistics), never a method name.
        extra={"h": 32, "w": 64, "upright": setting, "calibrated": "ours-no-upright"},
    )
    pans = synthetic.make_panoramas("rotation", n_rooms=1, cameras_per_room=1, h=32, w=64)
    folder = tmp_path / "in"
    folder.mkdir()
    Image.fromarray((np.asarray(pans[0].image) * 255).round().astype(np.uint8)).save(
        folder / "a.png"
    )
    kw = {"checkpoint": str(ck), "progress": False, "printer": lambda *a: None}
    mp = pytest.MonkeyPatch()
    mp.setattr(U, "UPRIGHT_CONVERGED", 180.0)
    mp.setattr(U, "UPRIGHT_AGREE", 180.0)
    try:
        native = predict.run_predict(folder, out=tmp_path / "a", **kw)
        double = predict.run_predict(folder, out=tmp_path / "b", h=64, **kw)
    finally:
        mp.undo()
    assert native["upright"] == setting and double["upright"] is None
    assert native["files"][0]["levelled"] and "levelled" not in double["files"][0]


def test_calibration_config_levels_only_at_the_checkpoints_sizes(caplog):
    """``pipeline.calibration_config(…, size=)``, which the calibrate job and
    experiments/_common.config both call: the levelling stays on at the checkpoint's
    native size and at a size with its own statistics, and at any size without ``size``;
    it is taken out of ``prepasses`` at 64×128 with one warning naming ``doing``; a
    config without it is left alone and warns nothing. The experiments pass their
    ``--height``/``--width`` (none: the native size) and turn both pre-passes on with a
    ``+pre`` method spec."""
    import argparse
    import logging
    import sys
    from pathlib import Path

    from jpanocal import pipeline

    meta = {"h": 128, "w": 256, "batch_stats_sizes": [[256, 512]]}
    job = pipeline.JobConfig()

    def upright(method, size, prepasses=("level",)):  # the gate's: in test_shallow_bn
        cfg = C.CalibConfig(method=method, prepasses=prepasses)
        return pipeline.calibration_config(job, cfg, meta, size=size, doing="here").levels

    with caplog.at_level(logging.WARNING, logger="jpanocal"):
        assert upright("ours", (128, 256)) and upright("ours", (256, 512))
        assert upright("ours", None)
        assert upright("tent", (128, 256))  # any method levels with the pre-pass
        assert not upright("ours", (64, 128), prepasses=())  # already off
        assert not caplog.records
        assert not upright("ours", (64, 128))
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 1 and messages[0].startswith("here at 64×128: the levelling")

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import _common as E

    def args(h, w):
        return argparse.Namespace(checkpoint="synthetic-small", lr=1e-5, height=h, width=w)

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="jpanocal"):
        native = E.config(args(None, None), "ours+pre")  # the bundled model's native size
        assert native.levels and native.gates and native.method == "ours"
        assert E.config(args(None, None), "ours").prepasses == ()
        half = E.config(args(64, None), "ours+pre")  # 64×128: the levelling and the gate off
        assert not half.levels and not half.gates
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2 and all(
        m.startswith("ours (experiments) at 64×128") for m in messages
    )
    assert "the levelling" in messages[0] and "the noise gate" in messages[1]
