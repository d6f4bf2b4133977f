"""experiments/online_gate.py: its mixed streams and its per-batch gate verdicts (images
only; the library's gate on arrival is tested in tests/test_shallow_bn.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import online_gate as X  # noqa: E402

from jpanocal.calibrate import shallow_bn as B  # noqa: E402
from jpanocal.data import synthetic  # noqa: E402


@pytest.fixture(scope="module")
def room():
    return synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=6, h=32, w=64, samples=1)


@pytest.mark.parametrize("noise", X.NOISES)
def test_a_mixed_stream_is_clean_then_noisy_and_the_gate_fires_where_it_turns(room, noise):
    stream = X.noisy_stream(room, noise, clean=2, seed=0)
    assert [p.camera_id for p in stream] == [p.camera_id for p in room]
    for p, q in zip(stream[:2], room[:2], strict=True):
        np.testing.assert_array_equal(p.image, q.image)
        assert "noise" not in p.meta
    for p, q in zip(stream[2:], room[2:], strict=True):
        assert p.meta["noise"] == noise and not np.array_equal(p.image, q.image)
        np.testing.assert_array_equal(p.depth, q.depth)  # the geometry is the room's
    # Batches of 2: [clean, clean], [noisy, noisy], [noisy, noisy].
    assert X.gate_batches(stream, 2, B.NOISE_THRESHOLD) == [False, True, True]
    assert X.gate_batches(room, 2, B.NOISE_THRESHOLD) == [False, False, False]


def test_a_stream_that_turns_clean_again_and_bad_patterns(room):
    stream = X.noisy_stream(room, "gaussian", clean=2, seed=0, pattern="noisy-clean")
    assert ["noise" in p.meta for p in stream] == [True] * 4 + [False] * 2
    for p, q in zip(stream[4:], room[4:], strict=True):
        np.testing.assert_array_equal(p.image, q.image)
    # The same noise on the same camera as the other pattern (keys by camera index).
    other = X.noisy_stream(room, "gaussian", clean=0, seed=0)
    for p, q in zip(stream[:4], other[:4], strict=True):
        np.testing.assert_array_equal(p.image, q.image)
    assert X.gate_batches(stream, 2, B.NOISE_THRESHOLD) == [True, True, False]
    with pytest.raises(ValueError, match="pattern"):
        X.noisy_stream(room, "gaussian", clean=2, seed=0, pattern="sideways")


def test_a_rescaled_prediction_changes_the_mae_only_and_drifts_by_its_log(room):
    """The script's paired statistics: a network that predicts every camera ×1.25 leaves the
    scale-free MAE exactly where it was and drifts by ln 1.25; the MAE change is the
    NumPy mean's. One room's cells, then over rooms (``_row``)."""
    from types import SimpleNamespace

    # A model that predicts 20 % too near, with an error of shape (nothing to scale away).
    bump = 1 + 0.2 * np.sin(np.linspace(0, 6, room[0].depth.shape[1]))
    preds = [0.8 * p.depth * bump for p in room]
    before = X._scored_predictions(preds, room)
    got = X._scored_predictions([1.25 * d for d in preds], room)
    sel = np.asarray([True, False] * 3)
    ch = X._changes(before, got, sel)
    assert ch["sf"] == pytest.approx(0.0, abs=1e-5)
    assert ch["drift"] == pytest.approx(np.log(1.25), rel=1e-5)
    want = got["mae"][sel].mean() / before["mae"][sel].mean() - 1
    assert (
        ch["mae"] == pytest.approx(want) and ch["mae"] < 0
    )  # 0.8 → 1.0 of the truth, before the bump
    args = SimpleNamespace(seed=0)
    r = X._row(args, "clean-noisy", "gaussian", "per image", "online", "noisy", [ch] * 3)
    assert r["rel_change"] == pytest.approx(ch["mae"]) and r["improved"] == r["rooms"] == 3
    assert r["drift"] == pytest.approx(np.log(1.25), rel=1e-5)
    assert r["sf_ci_lo"] <= r["sf_change"] <= r["sf_ci_hi"]
    assert "bold" not in X._scale_cell(r) and X._scale_cell(r).endswith("+0.223")
