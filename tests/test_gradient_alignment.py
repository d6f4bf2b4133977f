"""experiments/gradient_alignment.py: the cosine of an objective's gradient with gt's."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import _standins  # noqa: E402
import gradient_alignment as G  # noqa: E402

from jpanocal import calibrate as C  # noqa: E402
from jpanocal.calibrate import step as S  # noqa: E402


def test_tree_cosine_against_numpy():
    rng = np.random.default_rng(0)
    a = {"x": jnp.asarray(rng.normal(size=(3, 4))), "y": [jnp.asarray(rng.normal(size=5))]}
    b = {"x": jnp.asarray(rng.normal(size=(3, 4))), "y": [jnp.asarray(rng.normal(size=5))]}
    fa = np.concatenate([np.ravel(a["x"]), np.ravel(a["y"][0])])
    fb = np.concatenate([np.ravel(b["x"]), np.ravel(b["y"][0])])
    want = fa @ fb / np.linalg.norm(fa) / np.linalg.norm(fb)
    assert G.tree_cosine(a, b) == pytest.approx(want, rel=1e-5)
    assert G.tree_cosine(a, a) == pytest.approx(1.0, rel=1e-6)
    assert G.tree_cosine(a, jax.tree.map(lambda x: -2.0 * x, a)) == pytest.approx(-1.0, rel=1e-6)
    assert np.isnan(G.tree_cosine(a, jax.tree.map(jnp.zeros_like, a)))


def test_a_loss_whose_gradient_is_gts_gives_cosine_one():
    """On a real batch: gt against a second gt config (a loss with gt's gradient) is 1,
    the paper's sum lies strictly inside (−1, 1), and the stretch term, silent on a room
    its trigger does not call large or small, has no direction (NaN)."""
    model, variables, room = _standins.mini_with_room(32, 64, cameras=2)
    gt = C.CalibConfig(method="gt")
    configs = {
        "gt": gt,
        "gt again": gt.replace(loss=C.LossConfig(gate=0.4)),  # the same gradient, another key
        "ours": C.CalibConfig(method="ours"),
        "stretch-only": C.CalibConfig(
            method="stretch-only", loss=C.LossConfig(stretch_thresholds=(-10.0, 10.0))
        ),
    }
    batch = jax.tree.map(jnp.asarray, C.make_batch(room, [0, 1], 4))
    batch.pop("aug")
    state = S.init_state(variables, gt)
    cos = G.alignment(model, configs, state, batch, jax.random.key(0))
    assert set(cos) == {"gt again", "ours", "stretch-only"}
    assert cos["gt again"] == pytest.approx(1.0, abs=1e-6)
    assert -1.0 < cos["ours"] < 1.0 and abs(cos["ours"]) < 0.999
    assert np.isnan(cos["stretch-only"])
    s = G.summary([{"step": 0, **cos}, {"step": 0, **cos}], ["ours", "stretch-only"])
    assert s["ours@0"]["rooms"] == 2 and s["ours@0"]["mean"] == pytest.approx(cos["ours"])
    assert s["stretch-only@0"]["silent"] == 2 and np.isnan(s["stretch-only@0"]["mean"])
