"""A user's own panoramas (issue 15 items 1, 5, 6 and 8): calibrate without depth,
splits that always evaluate something, the checkpoint's native size, 2:1 input, and
outputs that name the panoramas.

Every folder is written by the test: 32×64 panoramas of the synthetic ``small`` domain,
RGB only or with ``.npy`` depth for some. The checkpoint is the bundled model's weights
saved with ``h=32, w=64`` in its meta, so that a run without ``--height/--width`` runs
at 32×64 *because* the checkpoint says so. Every calibration uses test_cli's flags, so
that one compiled step serves them all.
"""

from __future__ import annotations

import csv
import json
import logging

import _standins
import numpy as np
import pytest
from PIL import Image

from jpanocal import calibrate as C
from jpanocal import cli, metrics, models, pipeline, report, resolution
from jpanocal.data import io
from jpanocal.data import synthetic as S
from jpanocal.data.folder import FolderDataset
from jpanocal.models import checkpoint
from notebook_probe import png_size

H, W = 32, 64
# test_cli.CFG_FLAGS: in one pytest process the compiled step is shared.
CFG = ["--method", "ours", "--split", "0.5", "--n-aug", "2", "--lr", "1e-4", "--batch-size", "2"]


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    """The bundled weights as a checkpoint whose meta records a native size of 32×64."""
    return _standins.native_checkpoint(tmp_path_factory.mktemp("ck") / "native32", H, W)


@pytest.fixture(scope="module")
def pans():
    return S.make_panoramas("small", n_rooms=1, cameras_per_room=4, h=H, w=W, seed=0, samples=1)


def _write(root, pans, stems, *, depth_for=()):
    """``root/rgb/<stem>.png`` for each stem; ``root/depth/<stem>.npy`` for ``depth_for``."""
    for stem, p in zip(stems, pans, strict=False):
        io.write_rgb(root / "rgb" / f"{stem}.png", p.image)
        if stem in depth_for:
            (root / "depth").mkdir(parents=True, exist_ok=True)
            np.save(root / "depth" / f"{stem}.npy", np.asarray(p.depth, np.float32))
    return root


def _read_rgb(root, stem):
    return io.read_rgb(root / "rgb" / f"{stem}.png")


def _predict(spec, images):
    model, variables, _ = pipeline.load_model(spec)
    return C.predict_sharded(model, variables, np.stack(images), batch_size=2)


# ---------------------------------------------------------------- item 1: no depth


def test_rgb_only_and_mixed_folders_load(tmp_path, pans):
    """Before: ``…/depth: missing`` for an RGB-only folder, ``depth file not found``
    for a missing file. Now such panoramas have ``depth=None``."""
    only = _write(tmp_path / "only", pans, ["a", "b"])
    ds = FolderDataset(only, H, W)
    got = list(ds)
    assert [p.depth for p in got] == [None, None] and ds.without_depth == 2
    np.testing.assert_array_equal(got[1].image, _read_rgb(only, "b"))
    mixed = _write(tmp_path / "mixed", pans, ["a", "b", "c"], depth_for={"b"})
    a, b, c = FolderDataset(mixed, H, W)
    assert a.depth is None and c.depth is None
    np.testing.assert_array_equal(b.depth, np.asarray(pans[1].depth, np.float32))


def test_calibrate_rgb_only_folder(ck, pans, tmp_path, capsys):
    """An RGB-only folder calibrates and writes the checkpoint, the depth of every
    panorama before and after, a figure without a ground-truth column and a summary
    that says no metrics could be computed and reports the losses, coverage and drift."""
    root = _write(tmp_path / "mine", pans, ["p0", "p1", "p2"])
    out = tmp_path / "out"
    argv = ["calibrate", "--data", str(root), "--checkpoint", ck, *CFG, "--steps", "1"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    # No --height/--width: the checkpoint's native size (its meta), not a fixed default.
    assert s["resolution"] == [H, W] == list(resolution.native_size({"h": H, "w": W}))
    # No room markers: one room of 3, split 0.5 → 2 train, 1 held out (before: 3 rooms
    # of 1, everything trained, nothing evaluated, a matplotlib crash after training).
    assert len(s["train_indices"]) == 2 and len(s["eval_indices"]) == 1
    assert s["metrics"] == {"before": {}, "after": {}}
    assert s["ground_truth"]["panoramas"] == 0
    assert s["ground_truth"]["note"].startswith("no ground-truth depth among the 1 evaluated")
    assert "no depth metrics could be computed" in printed and "| before |" not in printed
    first, last = s["history"][0], s["history"][-1]
    assert s["calibration"] == {
        "steps": 1,
        "rooms": 1,
        "loss_first": first["loss"],
        "loss_last": last["loss"],
        "coverage_first": first["coverage"],
        "coverage_last": last["coverage"],
        "loss_range": [first["loss"], first["loss"]],
    }
    assert f"calibration: 1 steps, loss {first['loss']:.4g}" in printed
    assert "every step" not in printed  # one step: no spread to show
    assert (
        f"scale drift (mean over images of Δ mean ln D̂, after − before): {s['scale_drift']:+.4f}"
        in printed
    )

    # The depth of every panorama, before (the input checkpoint) and after (the written
    # one), recomputed here: the same program on the same float32 weights, equal up to
    # float32 rounding (1e-6 relative).
    images = [_read_rgb(root, f"p{i}") for i in range(3)]
    want = {"before": _predict(ck, images), "after": _predict(str(out / "checkpoint"), images)}
    rows = list(csv.DictReader(open(out / "predictions" / "predictions.csv")))
    assert [r["camera_id"] for r in rows] == ["p0", "p1", "p2"]
    assert {r["room"] for r in rows} == {"mine"}
    for i, r in enumerate(rows):
        assert (r["trained"] == "True") == (i in s["train_indices"])
        assert (r["evaluated"] == "True") == (i in s["eval_indices"])
        for when in ("before", "after"):
            got = np.load(out / "predictions" / r[when])
            assert got.shape == (H, W) and r[when] == f"p{i}_{when}.npy"
            np.testing.assert_allclose(got, want[when][i], rtol=1e-6, atol=1e-6)
        # Drift without ground truth: mean ln D̂ on the pixels valid before.
        b, a = (np.load(out / "predictions" / r[k]) for k in ("before", "after"))
        ok = b > 0
        drift = np.mean(np.log(a[ok & (a > 0)])) - np.mean(np.log(b[ok]))
        assert float(r["drift"]) == pytest.approx(drift, abs=1e-5)  # float32 log means
    held = [float(rows[i]["drift"]) for i in s["eval_indices"]]
    assert s["scale_drift"] == pytest.approx(np.mean(held), rel=1e-6)
    assert checkpoint.restore_checkpoint(out / "checkpoint")["extra"]["calibrated"] == "ours"
    # RGB, before, after and the colour bar: no ground-truth column (figsize × dpi).
    assert png_size(out / "before_after.png") == (
        round((3.4 * 3 + 0.4) * 90),
        round((1.9 + 0.8) * 90),
    )


def test_mixed_folder_scores_only_the_panoramas_with_depth(ck, pans, tmp_path, capsys):
    """Online mode evaluates every panorama; only the two with depth are scored, and
    their rows are the metrics of the written predictions against that depth."""
    stems = ["m0", "m1", "m2", "m3"]
    root = _write(tmp_path / "mixed", pans, stems, depth_for={"m1", "m2"})
    out = tmp_path / "out"
    argv = ["calibrate", "--data", str(root), "--checkpoint", ck, *CFG, "--mode", "online"]
    assert cli.main([*argv, "--steps", "1", "--out", str(out)]) == 0
    assert "| before |" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["ground_truth"] == {"panoramas": 2, "evaluated": 2, "note": None}
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [r["camera_id"] for r in rows] == stems
    assert [bool(r.get("before_mae")) for r in rows] == [False, True, True, False]
    for when in ("before", "after"):
        assert s["metrics"][when]["images"] == 2
        maes = []
        for i in (1, 2):
            pred = np.load(out / "predictions" / f"{stems[i]}_{when}.npy")
            m = float(metrics.depth_metrics(pred, np.asarray(pans[i].depth, np.float32))["mae"])
            assert float(rows[i][f"{when}_mae"]) == pytest.approx(m, rel=1e-6)
            maes.append(m)
        assert s["metrics"][when]["mae"] == pytest.approx(np.mean(maes), rel=1e-6)
    # One of the shown panoramas has ground truth: the figure keeps that column.
    assert png_size(out / "before_after.png")[0] == round((3.4 * 4 + 0.4) * 90)


# ---------------------------------------------------------------- item 5: splits


def test_room_pattern_groups_a_folder(tmp_path, pans):
    root = _write(tmp_path / "f", pans, ["hall_1", "hall_2", "lab_1", "x__0"])
    pattern = r"^([a-z]+)_\d+$"
    with pytest.raises(io.BadFileError, match=r"x__0\.png: --room-pattern .* does not match"):
        FolderDataset(root, H, W, room_pattern=pattern)
    ds = FolderDataset(root, H, W, room_pattern=pattern, skip_bad=True)
    assert [e.room for e in ds.entries] == ["hall", "hall", "lab"] and ds.skipped.count == 1
    # Without a pattern: x__0 is in room x, the unmarked rest in one room named after
    # the folder (before: each unmarked stem was a room of its own).
    assert [e.room for e in FolderDataset(root, H, W).entries] == ["f", "f", "f", "x"]
    with pytest.raises(ValueError, match="with a group naming the room"):
        FolderDataset(root, H, W, room_pattern=r"\d+")
    with pytest.raises(ValueError, match="regular expression"):
        FolderDataset(root, H, W, room_pattern="(")


def test_room_pattern_from_the_cli(ck, pans, tmp_path):
    """--room-pattern reaches the loader; on a layout that names its own rooms it is refused."""
    root = _write(tmp_path / "f", pans, ["hall_1", "hall_2", "lab_1"])
    args = cli.build_parser().parse_args(
        ["calibrate", "--data", str(root), "--room-pattern", r"^([a-z]+)_\d+$"]
    )
    _, _, data = cli.calibrate_configs(args)
    got = pipeline.load_panoramas(data.replace(h=H, w=W), progress=False)
    assert [p.room for p in got] == ["hall", "hall", "lab"]
    S.make_dataset(tmp_path / "stanford", "source", n_rooms=1, cameras_per_room=1, h=H, w=W)
    with pytest.raises(ValueError, match="--room-pattern groups the panoramas of a folder"):
        pipeline.load_panoramas(
            pipeline.DataConfig(data=str(tmp_path / "stanford"), room_pattern="(x)", h=H, w=W),
            progress=False,
        )


def test_unmarked_folder_split_evaluates_something(tmp_path, pans):
    """Before: each unmarked stem was its own room, so the split held out nothing."""
    root = _write(tmp_path / "f", pans, ["a", "b", "c", "d"])
    train, test = io.split_cameras(FolderDataset(root, H, W), 0.25)
    assert len(train) == 1 and len(test) == 3


@pytest.mark.parametrize(
    "stems, counts",
    [(["only"], "1 panorama(s) in 1 room(s)"), (["a__0", "b__0"], "2 panorama(s) in 2 room(s)")],
)
def test_nothing_to_evaluate_is_refused_before_training(
    ck, pans, tmp_path, capsys, monkeypatch, stems, counts
):
    """One panorama in all, or rooms of one panorama each: one line, exit 2, and no
    training (before: minutes of training, then matplotlib's ``Number of rows must be
    a positive integer, not 0`` and an empty ``metrics.csv``)."""

    def never(*a, **k):
        raise AssertionError("trained although nothing would be evaluated")

    monkeypatch.setattr(C, "calibrate_offline", never)
    root = _write(tmp_path / "f", pans, stems)
    out = tmp_path / "out"
    argv = ["calibrate", "--data", str(root), "--checkpoint", ck, *CFG, "--out", str(out)]
    assert cli.main(argv) == 2
    # (The loader's progress bar shares stderr; the error is one line after it.)
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if "pano/s" not in ln]
    assert len(err) == 1 and "nothing would be evaluated" in err[0] and counts in err[0], err
    assert "--mode online" in err[0] and not out.exists()
    with pytest.raises(ValueError, match="nothing would be evaluated"):
        io.check_split(FolderDataset(root, H, W), 0.5)


# ---------------------------------------------------------------- item 6: resolution


def test_default_size_is_the_checkpoint_native_size():
    """Before: 64×128 whatever the checkpoint. Now unset, resolved from the meta."""
    for command in ("calibrate", "evaluate"):
        args = cli.build_parser().parse_args([command])
        assert args.height is None and args.width is None
    assert pipeline.DataConfig().h is None and pipeline.DataConfig().w is None
    _, _, meta = models.load_pretrained("synthetic-small")
    native = resolution.native_size(meta)
    assert native == (meta["h"], meta["w"])
    sized = pipeline.DataConfig().sized(meta)
    assert (sized.h, sized.w) == native
    half = pipeline.DataConfig(h=native[0] // 2).sized(meta)
    assert (half.h, half.w) == (native[0] // 2, native[1] // 2)
    # No meta: the documented fallback.
    fallback = pipeline.DataConfig().sized({})
    assert (fallback.h, fallback.w) == resolution.DEFAULT_SIZE


def test_another_size_warns_once_with_the_native_size(ck, pans, tmp_path, caplog):
    root = _write(tmp_path / "d", pans, ["a", "b"], depth_for={"a", "b"})
    out = tmp_path / "ev"
    argv = ["evaluate", "--data", str(root), "--checkpoint", ck, "--out", str(out)]
    with caplog.at_level(logging.WARNING, logger="jpanocal"):
        assert cli.main([*argv, "--height", str(2 * H)]) == 0
    warned = [r.getMessage() for r in caplog.records if "native size" in r.getMessage()]
    assert warned == [
        f"evaluating {ck} at {2 * H}×{2 * W}, but the checkpoint's native size is {H}×{W} "
        "(leave out --height/--width to run at it)"
    ]
    assert json.loads((out / "evaluate.json").read_text())["resolution"] == [2 * H, 2 * W]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="jpanocal"):
        assert cli.main([*argv, "--overwrite"]) == 0  # the native size: no warning
    assert not [r for r in caplog.records if "native size" in r.getMessage()]
    # item 8: evaluate.csv names each panorama.
    rows = list(csv.DictReader(open(out / "evaluate.csv")))
    assert [r["camera_id"] for r in rows] == ["a", "b"]
    assert json.loads((out / "evaluate.json").read_text())["resolution"] == [H, W]


def test_non_2to1_input_is_refused_unless_allowed(ck, pans, tmp_path, capsys, caplog):
    root = _write(tmp_path / "d", pans, ["a"], depth_for={"a"})
    wide = (np.asarray(pans[1].image)[:, : W * 3 // 4] * 255).round().astype(np.uint8)
    Image.fromarray(wide).save(root / "rgb" / "b.png")  # 32×48
    np.save(root / "depth" / "b.npy", np.asarray(pans[1].depth)[:, : W * 3 // 4])
    with pytest.raises(
        io.BadFileError, match=r"b\.png: expected a 2:1 .* got 32×48.*--allow-aspect"
    ):
        FolderDataset(root, H, W).load(1)
    with caplog.at_level(logging.WARNING, logger="jpanocal.data"):
        got = FolderDataset(root, H, W, allow_aspect=True).load(1)
    assert got.image.shape == (H, W, 3) and got.depth.shape == (H, W)
    np.testing.assert_array_equal(got.image, io.resize_rgb(wide / np.float32(255), H, W))
    assert [r.getMessage() for r in caplog.records] == [
        f"{root / 'rgb' / 'b.png'}: not 2:1 (32×48, h×w), resampled to {H}×{W} (--allow-aspect)"
    ]
    argv = ["evaluate", "--data", str(root), "--checkpoint", ck]
    assert cli.main(argv) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if "pano/s" not in ln]
    assert len(err) == 1 and "expected a 2:1" in err[0] and "--allow-aspect" in err[0], err
    assert cli.main([*argv, "--allow-aspect"]) == 0
    assert "2 panoramas" in capsys.readouterr().out


# ---------------------------------------------------------------- item 8: figure


def test_figure_picks_panoramas_round_robin_over_rooms(pans, tmp_path, monkeypatch):
    """Before: the first three panoramas, often of one room."""
    import matplotlib.figure

    rooms = ["a", "a", "a", "b", "b", "c"]
    group = [
        io.Panorama(p.image, p.depth, r, f"{r}{i}", {})
        for i, (p, r) in enumerate(zip((pans * 2)[:6], rooms, strict=True))
    ]
    assert report.spread_over_rooms(group, 3) == [0, 3, 5]
    assert report.spread_over_rooms(group, 5) == [0, 3, 5, 1, 4]
    assert report.spread_over_rooms(group, 9) == [0, 3, 5, 1, 4, 2]
    titles = []
    real = matplotlib.figure.Figure.suptitle
    monkeypatch.setattr(
        matplotlib.figure.Figure,
        "suptitle",
        lambda self, t, **kw: (titles.append(t), real(self, t, **kw))[1],
    )
    depth = [np.asarray(p.depth) for p in group]
    report.before_after_figure(tmp_path / "f.png", group, depth, depth)
    assert titles == ["3 of 6 evaluated panoramas, from 3 of 3 room(s): a0, b3, c5"]
    assert png_size(tmp_path / "f.png") == (
        round((3.4 * 4 + 0.4) * 90),
        round((1.9 * 3 + 0.8) * 90),
    )


def test_the_calibration_line_gives_the_spread_of_the_steps_own_losses():
    """Each step's loss is on its own batch, so the line gives the range of every step's
    loss beside first → last (experiments/loss_views.py: first → last is no descent
    measure). Rooms adapted separately: first and last are each room's, averaged; the
    range is over every step; a non-finite loss is left out."""
    from jpanocal import results

    history = [
        {"room": "a", "loss": 0.5, "coverage": 0.9},
        {"room": "a", "loss": float("nan"), "coverage": 0.9},
        {"room": "a", "loss": 0.3, "coverage": 0.95},
        {"room": "b", "loss": 0.7, "coverage": 0.8},
        {"room": "b", "loss": 0.6, "coverage": 0.85},
    ]
    rep = results.calibration_report(history)
    assert rep["loss_first"] == pytest.approx(0.6) and rep["loss_last"] == pytest.approx(0.45)
    assert rep["loss_range"] == [0.3, 0.7]
    line = results.calibration_line(rep)
    assert line.startswith("calibration: 5 steps over 2 rooms")
    assert "loss 0.6 → 0.45 (each step on its own views; every step 0.3–0.7)" in line
    assert results.calibration_report([])["loss_range"] is None
