"""experiments/stats_select.py: its three signals on networks whose answer is known, and
the per-domain summary of the picks."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import stats_select as X  # noqa: E402

H, W = 8, 16


def _image(seed=0):
    return np.random.default_rng(seed).uniform(0.1, 1.0, (1, H, W, 3)).astype(np.float32)


def test_an_equivariant_network_scores_zero_and_a_fixed_ramp_its_known_error():
    x = _image()

    def pointwise(images):  # depth from each pixel alone: mirror- and roll-equivariant
        return 1.0 + images[..., 0]

    got = X.signals(pointwise, lambda x4: 2.0 * len(x4), x)
    assert got["flip"] == 0.0 and got["roll"] == 0.0
    level = float(pointwise(x)[0].mean())
    assert got["loss"] == pytest.approx(8.0 / level)

    ramp = np.tile(np.arange(W, dtype=np.float32) + 1.0, (H, 1))

    def fixed(images):  # the same depth whatever the image: no equivariance at all
        return np.repeat(ramp[None], len(images), axis=0)

    got = X.signals(fixed, lambda x4: 0.0, x)
    # mirror: |c − (W − 1 − c)| averaged over columns c, over the mean depth (W + 1) / 2
    flip = np.abs(np.arange(W) - (W - 1 - np.arange(W))).mean() / ((W + 1) / 2)
    # roll by W/4 and back: the ramp against itself rolled, |r − roll(r, −W/4)|
    roll = np.abs(ramp[0] - np.roll(ramp[0], -(W // 4))).mean() / ((W + 1) / 2)
    assert got["flip"] == pytest.approx(flip, rel=1e-6)
    assert got["roll"] == pytest.approx(roll, rel=1e-6)


def test_the_summary_counts_a_pick_as_the_re_estimated_change_and_a_keep_as_zero():
    def row(domain, mae_src, mae_sh, flip_src, flip_sh):
        out = {"domain": domain, "mae_source": mae_src, "mae_shallow": mae_sh}
        for s in X.SIGNALS:
            out[f"{s}_source"], out[f"{s}_shallow"] = 1.0, 2.0  # never picked
        out["flip_source"], out["flip_shallow"] = flip_src, flip_sh
        return out

    rows = [
        row("dataset", 1.0, 0.8, 0.2, 0.1),  # −20 %, flip picks it
        row("dataset", 1.0, 1.1, 0.1, 0.2),  # +10 %, flip keeps the source's
        row("source", 1.0, 1.5, 0.3, 0.1),  # +50 %, flip picks it (a wrong pick)
    ]
    np.testing.assert_array_equal(X.picks(rows, "flip"), [True, False, True])
    table = X.summarize(rows)
    assert list(table) == ["dataset", "source"]
    assert table["dataset"]["always"]["change"][0] == pytest.approx(-0.05)
    assert table["dataset"]["flip"]["change"][0] == pytest.approx(-0.10)
    assert table["dataset"]["flip"]["picked"] == 1 and table["dataset"]["roll"]["picked"] == 0
    assert table["dataset"]["roll"]["change"] == (0.0, 0.0, 0.0)
    assert table["source"]["flip"]["change"][0] == pytest.approx(0.5)
    # A bootstrap mean of two values lies between them (1.1 / 1.0 − 1 rounds above 0.1).
    lo, hi = table["dataset"]["always"]["change"][1:]
    assert -0.2 - 1e-12 <= lo <= -0.05 <= hi <= 0.1 + 1e-12
