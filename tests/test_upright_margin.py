"""experiments/upright_margin.py: the grid of stricter levelling rules, scored on the
per-round records of experiments/upright.py, and its list of misfires."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import upright as X  # noqa: E402
import upright_margin as M  # noqa: E402

from jpanocal import upright as U  # noqa: E402


def _record(tilt, residual, twin, agree, mae0, mae_levelled, rounds=3):
    """One camera's ``record_both`` rows: round 0 the raw prediction, rounds 1… the same
    estimate (a camera whose estimate has settled)."""
    rows = [[0.0, tilt, mae0, 0.0, 0.0, 1.0, twin, agree]]
    rows += [[tilt, residual, mae_levelled, 0.0, 0.0, 1.0, twin, agree]] * rounds
    return rows


def _seqs():
    return {
        # tilted: two levelled by every rule below 20°, one at 13° with a loose agreement
        "rotation": np.asarray(
            [
                _record(20.0, 0.5, 0.4, 1.0, 1.0, 0.5),
                _record(25.0, 1.0, 1.0, 2.0, 2.0, 0.8),
                _record(13.0, 1.0, 1.0, 8.0, 1.0, 0.6),
            ]
        ),
        # untilted: one misfire (13°, agreeing to 2°), one below the threshold, one whose
        # half-turn estimate did not converge
        "speckle": np.asarray(
            [
                _record(13.0, 1.0, 1.0, 2.0, 0.5, 1.0),
                _record(8.0, 0.5, 0.5, 1.0, 0.5, 0.9),
                _record(15.0, 1.0, U.UPRIGHT_CONVERGED + 1, 1.0, 0.5, 0.9),
            ]
        ),
    }


def test_the_grid_at_the_librarys_constants_is_the_librarys_rule():
    seqs = _seqs()
    rows = M.grid(seqs, 3, [U.UPRIGHT_THRESHOLD, 14.0], [U.UPRIGHT_AGREE, 5.0])
    assert [(r["threshold"], r["agree"]) for r in rows] == [
        (U.UPRIGHT_THRESHOLD, U.UPRIGHT_AGREE),
        (U.UPRIGHT_THRESHOLD, 5.0),
        (14.0, U.UPRIGHT_AGREE),
        (14.0, 5.0),
    ]
    lib = rows[0]["domains"]
    for d, s in seqs.items():
        assert lib[d] == X.score(s, 3, U.UPRIGHT_THRESHOLD, "half-turn")
    # rotation: all three levelled: (0.5 + 0.8 + 0.6) / (1 + 2 + 1) − 1
    assert lib["rotation"]["levelled"] == 3
    assert lib["rotation"]["rel_change"] == pytest.approx(1.9 / 4.0 - 1)
    # speckle: the one misfire, (1.0 + 0.5 + 0.5) / 1.5 − 1
    assert lib["speckle"]["levelled"] == 1
    assert lib["speckle"]["rel_change"] == pytest.approx(2.0 / 1.5 - 1)
    # agreement 5°: the 13° rotation camera (8°) is left; 14°: the misfire is left too
    assert rows[1]["domains"]["rotation"]["levelled"] == 2
    assert rows[2]["domains"]["speckle"]["levelled"] == 0
    assert rows[3]["domains"]["rotation"]["rel_change"] == pytest.approx(2.3 / 4.0 - 1)


def test_misfires_list_what_the_rule_read_outside_the_tilted_domains(tmp_path, capsys):
    seqs = _seqs()
    wrong = M.misfires(seqs, 3, {"rotation"})
    assert wrong == [
        {
            "domain": "speckle",
            "image": 0,
            "tilt": 13.0,
            "residual": 1.0,
            "twin_residual": 1.0,
            "agree": 2.0,
            "mae": 0.5,
            "mae_levelled": 1.0,
        }
    ]
    run = tmp_path / "upright.json"
    run.write_text(json.dumps({"sequences": {d: s.tolist() for d, s in seqs.items()}}))
    assert M.main([str(run), "--rounds", "3", "--thresholds", "12", "--agree", "10"]) == 0
    out = capsys.readouterr().out
    assert "| 12° | 10° | -52.5 % (3/3) | +33.3 % (1/3) |" in out
    assert "| speckle | 0 | 13.0° |" in out
    saved = json.loads((tmp_path / "upright_margin.json").read_text())
    assert saved["misfires"] == wrong and len(saved["grid"]) == 1
    with pytest.raises(SystemExit, match="--rounds"):
        M.main([str(run), "--rounds", "4"])
    with pytest.raises(SystemExit, match="no such run"):
        M.main([str(tmp_path / "missing.json")])
