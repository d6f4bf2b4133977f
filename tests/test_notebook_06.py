"""notebooks/06_your_own_panoramas.ipynb: what it prints is what it wrote, recomputed here
from its files, and "before" is the bundled model's depth of the RGB it wrote."""

from __future__ import annotations

import csv
import json
import re

import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal import metrics, models
from jpanocal.data import io
from jpanocal.predict import point_cloud
from notebook_probe import png_size
from notebook_runner import images, run_notebook

H, W = 32, 64


def _level(pred, ref):
    return float(metrics.log_depth_level(pred, ref))


@pytest.mark.slow
def test_notebook_06_prints_what_it_wrote(tmp_path):
    work = tmp_path / "notebooks"
    outputs, text = run_notebook("06_your_own_panoramas.ipynb", work)
    assert "calibrate exit status 0" in text and "predict exit status 0" in text, text
    data, run, pred = work / "my_panoramas", work / "calibrated", work / "depth"
    # The folder holds RGB only.
    stems = [f"pano_{i}" for i in range(4)]
    assert sorted(p.name for p in (data / "rgb").iterdir()) == [f"{s}.png" for s in stems]
    assert not (data / "depth").exists()

    s = json.loads((run / "summary.json").read_text())
    assert s["resolution"] == [H, W] and s["metrics"] == {"before": {}, "after": {}}
    assert s["ground_truth"]["note"] in text and s["ground_truth"]["panoramas"] == 0
    # split 0.5 of one room of 4: 2 train (× 2 views, batch 2: 2 steps), 2 held out.
    assert len(s["train_indices"]) == 2 and sorted(s["train_indices"] + s["eval_indices"]) == [
        0,
        1,
        2,
        3,
    ]
    cal, hist = s["calibration"], s["history"]
    assert cal["steps"] == len(hist) == 2
    assert (cal["loss_first"], cal["loss_last"]) == (hist[0]["loss"], hist[-1]["loss"])
    m = re.search(r"steps 2, loss ([0-9.]+) -> ([0-9.]+), coverage ([0-9.]+) -> ([0-9.]+)", text)
    assert m, text
    printed = [float(x) for x in m.groups()]
    want = [cal["loss_first"], cal["loss_last"], cal["coverage_first"], cal["coverage_last"]]
    np.testing.assert_allclose(printed, want, atol=5e-5 + 1e-9)  # printed to 5 and 4 digits

    # "before" is the bundled model on the RGB files (the same program on the same
    # weights: float32 rounding, 1e-6), "after" is the calibrated checkpoint's.
    rgb = np.stack([io.read_rgb(data / "rgb" / f"{st}.png") for st in stems])
    model, variables, _ = models.load_pretrained("synthetic-small")
    before_ref = C.predict_sharded(model, variables, rgb, batch_size=2)
    before = {st: np.load(run / "predictions" / f"{st}_before.npy") for st in stems}
    after = {st: np.load(run / "predictions" / f"{st}_after.npy") for st in stems}
    for i, st in enumerate(stems):
        np.testing.assert_allclose(before[st], before_ref[i], rtol=1e-6, atol=1e-6)

    # The per-panorama lines and the drift, recomputed from the files (no ground truth:
    # mean ln D̂ on the pixels valid before); printed to 6 decimals.
    rows = {
        r["camera_id"]: r for r in csv.DictReader(open(run / "predictions" / "predictions.csv"))
    }
    lines = dict(
        re.findall(r"^(pano_\d): (trained \w+\s+evaluated \w+\s+mean ln D .*)$", text, re.M)
    )
    assert sorted(lines) == stems, text
    drifts = []
    for i, st in enumerate(stems):
        lb, la = _level(before[st], before[st]), _level(after[st], before[st])
        trained, evaluated = i in s["train_indices"], i in s["eval_indices"]
        assert rows[st]["trained"] == str(trained) and rows[st]["evaluated"] == str(evaluated)
        nums = [float(x) for x in re.findall(r"-?\d+\.\d+", lines[st])]
        np.testing.assert_allclose(nums, [lb, la], atol=5e-7 + 1e-7)  # + float32 log mean
        assert lines[st].startswith(f"trained {trained!s:5s} evaluated {evaluated!s:5s}")
        if evaluated:
            drifts.append(la - lb)
    (drift,) = [float(x) for x in re.findall(r"scale drift ([-+0-9.]+)", text)]
    assert drift == pytest.approx(np.mean(drifts), abs=5e-7 + 1e-7)
    assert s["scale_drift"] == pytest.approx(np.mean(drifts), abs=1e-7)

    # predict with the calibrated checkpoint wrote the run's own "after" depth.
    stem = next(st for i, st in enumerate(stems) if i in s["eval_indices"])
    got = np.load(pred / f"{stem}_depth.npy")
    (gap,) = re.findall(rf"{stem}: max \|predict - calibrate run\| ([0-9.e+-]+) m", text)
    diff = float(np.abs(got - after[stem]).max())
    assert diff < 1e-5 and float(gap) == pytest.approx(diff, rel=5e-3, abs=1e-12)  # 3 digits
    assert {f"{stem}_depth.npy", f"{stem}_depth.png", f"{stem}.ply"} <= {
        p.name for p in pred.iterdir()
    }
    # The two point clouds of the figure.
    image = io.read_rgb(data / "rgb" / f"{stem}.png")
    for name, depth in (("before", before[stem]), ("after", got)):
        pts, _ = point_cloud(depth, image)
        (line,) = re.findall(rf"^{name}: (\d+) points, median range ([0-9.]+) m$", text, re.M)
        assert int(line[0]) == len(pts)
        med = float(np.median(np.linalg.norm(pts, axis=1)))
        assert float(line[1]) == pytest.approx(med, abs=5e-6)
    assert len(images(outputs)) == 2  # the run's before_after.png and the point clouds
    assert png_size(work / "point_cloud_top_down.png") == (9 * 80, round(4.2 * 80))
    assert png_size(run / "before_after.png")[0] == round((3.4 * 3 + 0.4) * 90)  # no gt column
