"""notebooks/07_map_free_localization.ipynb: the depth errors and pose errors it prints are
those of its maps and poses, recomputed here from the query's true pose and the bundled
model's prediction."""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal import metrics, models
from jpanocal.apps import localization as L
from jpanocal.data import io, synthetic
from notebook_probe import png_size, run_with_probe

PROBE = """
PROBE = {
    "ref": REF, "train": train, "R_true": R_true, "t_true": t_true,
    "pred_before": pred_before, "pred_after": pred_after,
    "poses": {k: {"R": r.R, "t": r.t, "success": r.success, "inliers": r.inliers}
              for k, r in results.items()},
}
"""
LINE = re.compile(
    r"(ground truth|no adaptation|calibrated): depth MAE ([0-9.]+) m, localized (yes|no), "
    r"t-err ([0-9.inf]+) m, R-err ([0-9.inf]+)°, (\d+) inliers"
)
H, W = 64, 128  # the notebook's localization size


@pytest.mark.slow
def test_notebook_07_prints_the_errors_of_its_maps(tmp_path):
    work = tmp_path / "notebooks"
    _, text, got = run_with_probe("07_map_free_localization.ipynb", work, PROBE)
    printed = {m[0]: m[1:] for m in LINE.findall(text)}
    assert set(printed) == {"ground truth", "no adaptation", "calibrated"}, text

    # The room, the split and the query, recomputed (deterministic in their keys).
    model, variables, meta = models.load_pretrained("synthetic-small")
    spec = synthetic.sample_room(jax.random.key(7), "small", n_cameras=3)
    pans = []
    for c in range(spec.n_cameras):
        image, depth = (
            np.asarray(x) for x in synthetic.render_jit(spec, c, h=meta["h"], w=meta["w"])
        )
        pans.append(io.Panorama(image, depth, "room", f"c{c}", {}))
    train, held = C.split_rooms(pans, 0.34, seed=0)
    assert got["train"] == train and got["ref"] == held[0]
    ref = held[0]
    q = L.sample_queries(jax.random.key(3), spec, ref, n=1, max_distance=1.0, h=H, w=W)
    np.testing.assert_allclose(got["R_true"], q.R[0], atol=1e-6)
    np.testing.assert_allclose(got["t_true"], q.t[0], atol=1e-6)
    _, ref_depth = (np.asarray(x) for x in synthetic.render_jit(spec, ref, h=H, w=W))

    # "no adaptation" is the bundled model's prediction (same program, float32 rounding).
    _, pred = C.evaluate(model, variables, [pans[ref]])
    np.testing.assert_allclose(np.asarray(got["pred_before"]), pred, rtol=1e-6, atol=1e-6)
    preds = {
        "ground truth": ref_depth,
        "no adaptation": io.resize_depth(np.asarray(got["pred_before"][0], np.float32), H, W),
        "calibrated": io.resize_depth(np.asarray(got["pred_after"][0], np.float32), H, W),
    }
    for name, (mae, localized, te, re_, inliers) in printed.items():
        pose = got["poses"][name]
        # Printed to 3 decimals (MAE, t-err) and 2 (R-err): ±5e-4 and ±5e-3.
        expect_mae = float(metrics.depth_metrics(preds[name], ref_depth)["mae"])
        assert float(mae) == pytest.approx(expect_mae, abs=5e-4 + 1e-9), name
        assert (localized == "yes") == pose["success"] and int(inliers) == pose["inliers"]
        if pose["success"]:
            e_t, e_r = L.pose_errors(pose["R"], pose["t"], q.R[0], q.t[0])
            assert float(te) == pytest.approx(e_t, abs=5e-4 + 1e-9), name
            assert float(re_) == pytest.approx(e_r, abs=5e-3 + 1e-9), name
        else:
            assert te == "inf" and re_ == "inf"
    # Real behaviour: the ground-truth map localizes the query to (0.1 m, 5°). Not asserted:
    # that calibration helps; the measured numbers are in BENCHMARKS.md.
    gt = got["poses"]["ground truth"]
    assert gt["success"]
    e_t, e_r = L.pose_errors(gt["R"], gt["t"], q.R[0], q.t[0])
    assert e_t < 0.1 and e_r < 5.0
    assert not np.allclose(got["pred_before"], got["pred_after"], atol=1e-3)
    assert "saved map_free_localization.png" in text
    assert png_size(work / "map_free_localization.png") == (12 * 80, int(3.2 * 80))
