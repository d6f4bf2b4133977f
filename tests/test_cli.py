"""``jpanocal calibrate`` / ``jpanocal evaluate`` end to end on tiny synthetic data."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from _cli_setup import CFG_FLAGS, ROOT, H, W, common, save_small_checkpoint

from jpanocal import calibrate as C
from jpanocal import cli, pipeline
from jpanocal.models import checkpoint, onednn


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory):
    return save_small_checkpoint(tmp_path_factory.mktemp("ck") / "small")


def test_calibrate_online_writes_every_output(small_ckpt, tmp_path, capsys):
    out = tmp_path / "run"
    argv = [
        "calibrate",
        *common(small_ckpt),
        *CFG_FLAGS,
        "--synthetic",
        "large",
        "--mode",
        "online",
    ]
    argv += ["--out", str(out)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "| before |" in printed and "| after |" in printed
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 4
    assert {"before_mae", "online_mae", "after_mae", "room", "camera_id"} <= set(rows[0])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 2 and summary["skipped_steps"] == 0  # 4 panoramas, batch 2
    # The CLI's default pre-passes: both ran, and the job says so.
    assert summary["prepasses"] == ["noise_gate", "level"] and "pre-passes: noise-gate, level" in printed
    # The noise gate (tests/test_shallow_bn.py): silent on these clean renders
    assert [g["fired"] for g in summary["noise_gate"]] == [False]
    assert "noise gate: fired on 0 of 1" in printed and "statistics unchanged" in printed
    # The levelling (tests/test_upright.py): one entry per panorama, and its line
    assert [u["index"] for u in summary["upright"]] == [0, 1, 2, 3]
    assert "levelling: " in printed and "panoramas tilted beyond 12°" in printed
    assert (
        summary["config"]["method"] == "ours" and summary["config"]["optim"]["lr_preset"] == "code"
    )
    # The summary records what ran: ours is the paper's objective, nothing pinned.
    loss = summary["config"]["loss"]
    assert loss["level"] == "learned" and loss["geometry_scale"] == "learned"
    assert {"jax", "flax", "optax"} <= set(summary["versions"])
    assert summary["versions"]["kdtree"].startswith("pykdtree ")  # the test extra has it
    assert summary["timings"]["total_s"] > 0
    assert set(summary["metrics"]) == {"before", "after", "online"}
    assert (out / "before_after.png").stat().st_size > 1000
    ck = checkpoint.restore_checkpoint(out / "checkpoint")
    assert ck["extra"].get("calibrated") == "ours" and ck["config"]["preset"] == "small"
    # The calibrated network predicts as the job scored it: levelling tilted cameras.
    assert ck["extra"]["upright"] == {"iterations": 5, "threshold": 12.0}

    # Content. One row per panorama of the stream, in order, every metric a finite float.
    data = pipeline.DataConfig(synthetic="large", h=H, w=W, rooms=1, cameras=4, seed=0)
    pans = pipeline.load_panoramas(data)
    assert [int(r["index"]) for r in rows] == list(range(len(pans))) == summary["eval_indices"]
    assert [(r["room"], r["camera_id"]) for r in rows] == [(p.room, p.camera_id) for p in pans]
    keys = [k for k in rows[0] if k not in ("index", "room", "camera_id")]
    cols = {k: np.asarray([float(r[k]) for r in rows]) for k in keys}
    assert all(np.all(np.isfinite(v)) for v in cols.values())
    # summary.json's means are the metrics.csv columns' means (CSV floats round-trip
    # exactly through repr; the means are the same float64 sums).
    # (metrics.aggregate: ``count`` is the pooled pixel count, ``images`` the images with
    # valid pixels; every image here has some.)
    for when, means in summary["metrics"].items():
        columns = {k[len(when) + 1 :] for k in cols if k.startswith(when + "_")}
        assert set(means) == columns | {"images"}
        assert means["images"] == len(rows)
        assert means["count"] == float(np.sum(cols[f"{when}_count"]))
        for k in columns - {"count"}:
            m = means[k]
            assert m == pytest.approx(float(np.mean(cols[f"{when}_{k}"])), rel=1e-12), (when, k)
    # The checkpoints reproduce the rows: the input one "before", the written one "after"
    # (the same evaluation program on the same float32 weights: equal up to rounding).
    # The calibrated one predicts as its meta says: levelling where it reads a tilt (at
    # this size, outside the model's trained ones, it may level some panoramas).
    for when, spec in (("before", small_ckpt), ("after", str(out / "checkpoint"))):
        model, variables, meta = pipeline.load_model(spec)
        run, rotations = pans, None
        if meta.get("upright"):
            images = np.stack([p.image for p in pans])
            levelled, rotations, infos = C.level_panoramas(
                model, variables, images, **meta["upright"]
            )
            assert [i["fired"] for i in infos] == [u["fired"] for u in summary["upright"]]
            run = [p._replace(image=x) for p, x in zip(pans, levelled, strict=True)]
        per, _ = C.evaluate(model, variables, run, batch_size=2, rotations=rotations)
        for k in ("mae", "abs_rel", "rmse", "delta1"):
            np.testing.assert_allclose([r[k] for r in per], cols[f"{when}_{k}"], rtol=1e-6)
    # Online protocol: each batch of 2 is scored before its step, so the first batch's
    # online metrics are the input network's and the second's (after one step) are not.
    # (The online predictor and the sharded evaluator are two XLA programs: equal up to
    # float32 summation order, 1e-5 relative allows for that and is far below a step's
    # effect.)
    # ours levels the stream's panoramas with the network it starts from, so the first
    # batch's online scores are that network's levelled predictions.
    model, variables, _ = pipeline.load_model(small_ckpt)
    setting = checkpoint.restore_checkpoint(out / "checkpoint")["extra"]["upright"]
    first, _ = C.predict_levelled(
        model, variables, np.stack([p.image for p in pans[:2]]), **setting
    )
    online0 = [C.image_metrics(d, p.depth)["mae"] for d, p in zip(first, pans, strict=False)]
    np.testing.assert_allclose(cols["online_mae"][:2], online0, rtol=1e-5)
    assert np.all(np.abs(cols["online_mae"][2:] - cols["before_mae"][2:]) > 1e-6)
    assert not np.allclose(cols["after_mae"], cols["before_mae"], rtol=1e-6)


def test_calibrate_offline_and_evaluate_two_checkpoints(small_ckpt, tmp_path, capsys):
    out = tmp_path / "off"
    argv = ["calibrate", *common(small_ckpt), *CFG_FLAGS, "--mode", "offline", "--steps", "1"]
    argv += ["--prepass", "level", "--out", str(out)]
    assert cli.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    # --prepass level: the gate did not run, the job says so, and the levelling ran.
    assert summary["config"]["prepasses"] == ["level"] and not summary.get("noise_gate")
    assert summary["prepasses"] == ["level"] and len(summary["upright"]) == 4
    printed = capsys.readouterr().out
    assert "pre-passes: level" in printed and "noise gate" not in printed
    assert "levelling: " in printed
    assert len(summary["train_indices"]) == 2 and len(summary["eval_indices"]) == 2
    assert summary["steps"] == 1  # --steps 1 stops the 3-step schedule early
    assert summary["config"]["aug"]["n_aug"] == 2
    assert len(list(csv.DictReader(open(out / "metrics.csv")))) == 2
    assert "upright" in checkpoint.restore_checkpoint(out / "checkpoint")["extra"]

    # Calibrated again without the levelling (--prepass none; ours' compiled step again):
    # the written network predicts as that run scored it, unlevelled, so the input's
    # meta["upright"] is not carried over (it was, and `predict` then levelled a network
    # the job had scored unlevelled).
    again = tmp_path / "again"
    argv = ["calibrate", *common(str(out / "checkpoint")), *CFG_FLAGS, "--prepass", "none"]
    argv += ["--mode", "offline", "--steps", "1", "--out", str(again)]
    assert cli.main(argv) == 0
    extra = checkpoint.restore_checkpoint(again / "checkpoint")["extra"]
    assert extra["calibrated"] == "ours" and "upright" not in extra
    assert "pre-passes: none" in capsys.readouterr().out
    model, variables, meta = pipeline.load_model(str(again / "checkpoint"))
    assert pipeline.prediction_setting(meta, H, W, doing="test")["upright"] is None
    data = pipeline.DataConfig(h=H, w=W, rooms=1, cameras=4, seed=0)  # the job's data
    pans = pipeline.load_panoramas(data)
    rows = list(csv.DictReader(open(again / "metrics.csv")))
    per, _ = C.evaluate(model, variables, [pans[int(r["index"])] for r in rows], batch_size=2)
    np.testing.assert_allclose(
        [r["mae"] for r in per], [float(r["after_mae"]) for r in rows], rtol=1e-6
    )
    capsys.readouterr()

    ev = tmp_path / "ev"
    # --checkpoint takes several values: the tiny one and the calibrated one.
    argv = ["evaluate", *common(small_ckpt, str(out / "checkpoint")), "--out", str(ev)]
    assert cli.main(argv) == 0
    rows = list(csv.DictReader(open(ev / "evaluate.csv")))
    assert len(rows) == 8 and {r["checkpoint"] for r in rows} == {
        small_ckpt,
        str(out / "checkpoint"),
    }
    res = json.loads((ev / "evaluate.json").read_text())["results"]
    assert all(res[k]["mae"] > 0 for k in res)
    # The scale-free MAE is scored too (it was printed as nan): the mean of the per-image
    # values that evaluate.csv lists, finite and positive for every image.
    for k in res:
        mine = [float(r["scale_free_mae"]) for r in rows if r["checkpoint"] == k]
        assert len(mine) == 4 and all(np.isfinite(mine)) and min(mine) > 0
        assert res[k]["scale_free_mae"] == pytest.approx(np.mean(mine), rel=1e-9)
    assert "nan" not in capsys.readouterr().out


@pytest.mark.skipif(not onednn.available(), reason=onednn.status())
def test_calibrate_conv_onednn_trains_like_the_default(small_ckpt, tmp_path):
    """--conv onednn swaps the convolutions only: one offline step from the same start
    gives the same metrics as XLA's convolutions, up to float32 summation order.

    With ``--prepass noise-gate`` (no levelling): the levelling's decision is a threshold on an estimate that
    the summation order moves, and at this size (outside the model's trained ones) the
    estimate sits near it, so one path may level a panorama that the other does not
    (seen: MAE 0.634 against 0.656). That is not what this test measures."""
    summaries = {}
    for conv in ("default", "onednn"):
        out = tmp_path / conv
        argv = ["calibrate", *common(small_ckpt), *CFG_FLAGS, "--mode", "offline"]
        argv += ["--prepass", "noise-gate"]
        argv += ["--steps", "1", "--conv", conv, "--out", str(out)]
        assert cli.main(argv) == 0
        summaries[conv] = json.loads((out / "summary.json").read_text())
    s = summaries["onednn"]
    assert s["conv"] == "onednn" and s["versions"]["onednn"].startswith("oneDNN 3.")
    assert s["steps"] == 1 and s["train_indices"] == summaries["default"]["train_indices"]
    # "before" is one forward pass: float32 summation order only (~1e-6 relative seen),
    # 1e-4 leaves 100×.
    ref_before = summaries["default"]["metrics"]["before"]
    for k, ref in ref_before.items():
        assert s["metrics"]["before"][k] == pytest.approx(ref, rel=1e-4, abs=1e-6), k
    # "after" follows one Adam step. Adam divides each gradient by its own magnitude, so
    # parameters whose gradient is at float32 noise level take a full-lr step whose sign
    # the summation order decides: the two convolutions' runs then differ by more than
    # rounding (measured 1.1e-4 relative in MAE with the 128×256 bundled model, ~1e-6
    # with the earlier 64×128 one). The test bounds that difference by 5 % of the step's
    # own effect on each metric: a wrong convolution gradient moves it by ~100 %.
    for k, ref in summaries["default"]["metrics"]["after"].items():
        effect = abs(ref - ref_before[k])
        assert abs(s["metrics"]["after"][k] - ref) <= 0.05 * effect + 1e-6, (k, effect)
    ck = checkpoint.restore_checkpoint(tmp_path / "onednn" / "checkpoint")
    assert ck["config"]["conv"] == "onednn"


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--method", "magic"], "--method: invalid choice: 'magic'"),
        (["--synthetic", "moon"], "unknown domain 'moon'"),
        (["--data", "/nonexistent/dataset"], "no such dataset folder"),
        (["--height", "30"], "divisible by 32"),
        (["--mode", "sideways"], "expected --mode online or offline"),
        (["--stretch-thresholds", "0.9,0.1"], "expected stretch thresholds LO < HI"),
        (["--stretch-thresholds", "big"], "expected stretch thresholds 'code', 'source'"),
        # The tiny test checkpoint records no source band.
        (["--stretch-thresholds", "source"], "need the model's meta key"),
    ],
)
def test_bad_input_is_one_line(small_ckpt, tmp_path, capsys, extra, needle):
    argv = ["calibrate", *common(small_ckpt), "--out", str(tmp_path / "x"), *extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err


def test_incompatible_checkpoint_is_one_line(tmp_path, capsys):
    bogus = tmp_path / "bogus"
    bogus.mkdir()
    (bogus / "weights.txt").write_text("not a checkpoint")
    argv = ["evaluate", "--checkpoint", str(bogus), "--height", str(H), "--width", str(W)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "checkpoint" in err and len(err.splitlines()) == 1, err


def test_subprocess_exit_status_without_traceback():
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-m", "jpanocal.cli", "calibrate", "--height", "100"],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        # --width defaults to 2 × --height (it was a fixed 128 before issue 15).
        "jpanocal calibrate: error: expected height and width divisible by 32, got 100×200"
    ]
