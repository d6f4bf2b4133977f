"""notebooks/04_calibrate_a_room.ipynb: the before/after metrics it prints are those of
its predictions, and "before" is the bundled model's on the held-out panoramas."""

from __future__ import annotations

import re

import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal import metrics, models
from jpanocal.data import synthetic
from notebook_probe import png_size, run_with_probe

# What the notebook computed, read from its kernel after its own cells have run.
PROBE = """
PROBE = {
    "steps": result.steps, "skipped": result.skipped,
    "train": result.train_indices, "eval": result.eval_indices,
    "before": before, "after": after,
    "pred_before": pred_before, "pred_after": pred_after,
}
"""
LINE = re.compile(
    r"(before|after)\s+MAE ([0-9.]+) m\s+AbsRel ([0-9.]+)\s+RMSE ([0-9.]+)\s+δ1 ([0-9.]+)"
)


@pytest.mark.slow
def test_notebook_04_metrics_match_its_predictions(tmp_path):
    work = tmp_path / "notebooks"
    _, text, got = run_with_probe("04_calibrate_a_room.ipynb", work, PROBE)
    # 2 of 8 panoramas train (split 0.25) with 3 augmented views each: 8 entries, 2 steps
    # of 4 per epoch, 2 epochs.
    assert f"{got['steps']} steps, {got['skipped']} skipped" in text
    assert got["steps"] == 4 and got["skipped"] == 0
    room = synthetic.make_panoramas("large", n_rooms=1, cameras_per_room=8, h=128, w=256, seed=3)
    assert (got["train"], got["eval"]) == C.split_rooms(room, 0.25, seed=0)
    held = [room[i] for i in got["eval"]]

    # "before" is the bundled model on the held-out panoramas, recomputed here (the same
    # program on the same CPU: equal up to float32 rounding).
    model, variables, _ = models.load_pretrained("synthetic-small")
    rows, pred = C.evaluate(model, variables, held)
    np.testing.assert_allclose(np.asarray(got["pred_before"]), pred, rtol=1e-6, atol=1e-6)
    assert [r["mae"] for r in rows] == pytest.approx([r["mae"] for r in got["before"]], rel=1e-6)

    printed = {m[0]: [float(x) for x in m[1:]] for m in LINE.findall(text)}
    assert set(printed) == {"before", "after"}, text
    for when in ("before", "after"):
        # Each printed row is the metrics of that prediction, recomputed from the arrays
        # the notebook predicted (float32 rounding), then rounded as printed (±5e-4).
        preds = np.asarray(got[f"pred_{when}"], np.float32)
        recomputed = [
            {k: float(v) for k, v in metrics.depth_metrics(p, h.depth).items()}
            for p, h in zip(preds, held, strict=True)
        ]
        for r, g in zip(recomputed, got[when], strict=True):
            for k in ("mae", "abs_rel", "rmse", "delta1"):
                assert r[k] == pytest.approx(g[k], rel=1e-6), (when, k)
        s = C.summarize(recomputed)
        expect = [s["mae"], s["abs_rel"], s["rmse"], s["delta1"]]
        np.testing.assert_allclose(printed[when], expect, atol=5e-4 + 1e-9)
    # The calibrated network predicts something else than the bundled one. Not asserted:
    # that it is better (one room, one seed). Measured 2026-12-17 at the native 128×256:
    # MAE 2.00 m before, 1.62 m after, better on each of the 6 held-out panoramas. At
    # 64×128, where the notebook ran before and the network is outside its trained sizes,
    # it was 1.18 m → 1.37 m, worse on each.
    assert not np.allclose(got["pred_before"], got["pred_after"], atol=1e-3)
    assert "saved calibrate_a_room.png" in text
    assert png_size(work / "calibrate_a_room.png") == (12 * 90, int(4.2 * 90))  # figsize × dpi
