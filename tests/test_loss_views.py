"""experiments/loss_views.py: the fixed-view comparison on a loss whose answer is known,
and the per-domain summary."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import loss_views as X  # noqa: E402


def test_fixed_views_compare_both_networks_on_the_same_batch_and_key():
    seen = []

    def loss(params, state, batch, key):  # params × the batch's scale × the key
        seen.append((params, batch["name"], key))
        return params * batch["scale"] * key

    st0, st1 = SimpleNamespace(params=2.0), SimpleNamespace(params=1.5)
    batches = {"a": {"name": "a", "scale": 1.0}, "b": {"name": "b", "scale": 3.0}}
    got = X.fixed_view_change(loss, st0, st1, batches, [1.0, 2.0])
    # Every (batch, key) pair is scored for both networks, with nothing else changed.
    pairs = [(b, k) for _, b, k in seen]
    assert sorted(pairs) == sorted([(b, k) for b in "ab" for k in (1.0, 2.0)] * 2)
    for name, scale in (("a", 1.0), ("b", 3.0)):
        assert got[name]["change"] == pytest.approx(-0.25)  # 1.5 / 2 − 1 on every key
        assert got[name]["lower"] == 1.0
        assert got[name]["before"] == pytest.approx(2.0 * scale * 1.5)
        assert got[name]["after"] == pytest.approx(1.5 * scale * 1.5)


def test_the_summary_spans_the_rooms():
    def row(first_last, spread, orig, aug, lower):
        return {
            "first_last": first_last,
            "spread": spread,
            "fixed_original": {"change": orig, "lower": lower},
            "fixed_augmented": {"change": aug, "lower": lower},
        }

    s = X.summary([row(-0.2, 0.4, -0.01, 0.02, 0.25), row(0.1, 0.2, 0.005, -0.01, 0.75)])
    np.testing.assert_allclose(s["first_last_%"], [-20.0, 10.0])
    np.testing.assert_allclose(s["spread_%"], [20.0, 40.0])
    np.testing.assert_allclose(s["original_%"], [-1.0, 0.5])
    np.testing.assert_allclose(s["augmented_%"], [-1.0, 2.0])
    assert s["lower"] == pytest.approx(0.5)
