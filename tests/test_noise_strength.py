"""experiments/noise_strength.py: the per-variance summary and its table, on rows whose
answer is known, and one room on the tiny network."""

from __future__ import annotations

import sys
from pathlib import Path

import _standins
import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import noise_strength as X  # noqa: E402

from jpanocal.calibrate import shallow_bn as B  # noqa: E402
from jpanocal.data import synthetic  # noqa: E402


def _row(var, sigma, before, after_full, after_ramp, alpha):
    return {
        "var": var,
        "sigma": sigma,
        "fires": sigma > 0.02,
        "before": before,
        "alpha_1": after_full,
        "full": after_full,
        "full_alpha": 1.0 if sigma > 0.02 else 0.0,
        "ramp": after_ramp,
        "ramp_alpha": alpha,
    }


def test_the_summary_pairs_each_room_with_its_own_before():
    rows = [
        _row(0.001, 0.03, 1.0, 1.2, 0.9, 0.5),  # full +20 %, ramp −10 %
        _row(0.001, 0.025, 2.0, 2.0, 1.9, 0.25),  # full 0 %, ramp −5 %
        _row(0.0001, 0.01, 1.0, 1.0, 1.0, 0.0),  # below the threshold: silent
    ]
    s = X.summary(rows, [1.0])
    e = s["0.001"]
    assert e["fires"] == 1.0 and e["sigma_range"] == [0.025, 0.03]
    assert e["sigma_median"] == pytest.approx(0.0275) and e["ramp_alpha"] == pytest.approx(0.375)
    assert e["full"]["change"] == pytest.approx(0.10) and e["full"]["improved"] == 0
    assert e["ramp"]["change"] == pytest.approx(-0.075) and e["ramp"]["improved"] == 2
    lo, hi = e["ramp"]["ci"]
    assert -0.10 <= lo <= -0.075 <= hi <= -0.05  # a bootstrap over the two rooms
    assert s["0.0001"]["fires"] == 0.0 and s["0.0001"]["ramp"]["change"] == 0.0
    lines = X.table(s, [1.0], 2)
    assert lines[0].startswith("| var | σ (median, range) | gate fires | MAE before | α = 1 |")
    assert lines[2].startswith("| 0.0001 |")  # the variances in increasing order
    assert "| 0.0275 (0.0250–0.0300) | 100% |" in lines[3]
    assert "-7.5 %" in lines[3] and "(α 0.38)" in lines[3]


def test_one_room_scores_every_alpha_and_both_rules_against_the_same_images():
    model, variables = _standins.pretrained_model_and_variables()
    room = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=3, h=32, w=64, seed=3)
    row = X.room_rows(
        model, variables, room, var=0.005, alphas=[0.0, 1.0], threshold=0.02, key=jax.random.key(0)
    )
    assert row["fires"] and row["sigma"] > 0.04  # σ ≈ 0.07: beyond twice the threshold
    # α = 0 is the source's statistics; α = 1, "full" and the ramp (α = 1 here) the
    # re-estimated ones: the same MAE on the same noisy images.
    assert row["alpha_0"] == pytest.approx(row["before"], rel=1e-6)
    assert row["full"] == pytest.approx(row["alpha_1"], rel=1e-6)
    assert row["ramp"] == pytest.approx(row["alpha_1"], rel=1e-6) and row["ramp_alpha"] == 1.0
    assert np.isfinite([row["before"], row["alpha_1"]]).all()
    assert B.NOISE_BLENDS == ("ramp", "full")
