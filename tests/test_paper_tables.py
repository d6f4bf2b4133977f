"""experiments/paper_tables.py's online mode: one stream per domain, statistics per room."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import _standins  # noqa: E402
import paper_tables as P  # noqa: E402

from jpanocal import calibrate as C  # noqa: E402
from jpanocal.data import synthetic  # noqa: E402


@pytest.fixture(scope="module")
def mini():
    """The cheap-to-compile BN network and two 32×64 rooms of four cameras."""
    model = _standins.mini_model()
    variables = dict(model.init(jax.random.key(0), jnp.zeros((1, 32, 64, 3)), train=False))
    pans = synthetic.make_panoramas(
        "large", n_rooms=2, cameras_per_room=4, h=32, w=64, seed=3, samples=1
    )
    rooms: dict = {}
    for p in pans:
        rooms.setdefault(p.room, []).append(p)
    return model, variables, list(rooms.values())


def _config(lr):
    return C.CalibConfig(method="tent", optim=C.OptimConfig(lr=lr, batch_size=2))


def test_stream_rows_pair_each_room_with_its_own_before(mini):
    model, variables, rooms = mini
    assert [len(r) for r in rooms] == [4, 4]
    got = P.stream_rows(
        model,
        variables,
        rooms,
        {"frozen": _config(0.0), "moving": _config(1e-2)},
        seed=0,
        source=None,
    )
    assert [len(r) for r in got] == [2, 2]  # one row per method, per room
    for room, rows in zip(rooms, got, strict=True):
        before = C.summarize(C.evaluate(model, variables, room)[0])["mae"]
        for r in rows:
            assert r["room"] == room[0].room and r["n_test"] == 4 and r["n_train"] == 8
            assert r["mae_before"] == pytest.approx(before, rel=1e-6)
            assert r["steps"] == 4  # 8 panoramas in batches of 2, one pass
    frozen = [rows[0] for rows in got]
    moving = [rows[1] for rows in got]
    # lr 0: the stream never changes the network, so every online score is the before.
    for r in frozen:
        assert r["mae_after"] == pytest.approx(r["mae_before"], rel=1e-6)
        assert abs(r["rel_change"]) < 1e-6 and abs(r["drift"]) < 1e-6
    # lr 1e-2: the second room is scored after two steps on the first.
    assert abs(moving[1]["rel_change"]) > 1e-4
    # The stream's time is on the first room's row only (summing rows gives the domain's).
    assert moving[0]["seconds"] > 0 and moving[1]["seconds"] == 0.0
    assert np.isfinite([r["sf_change"] for r in moving]).all()
    # The scale columns are the online predictions' (the rows' own values are checked
    # against NumPy in test_calibrate_behaviour.py); the final network's are kept beside.
    for r in frozen:
        assert abs(r["sf_change"]) < 1e-5 and abs(r["sf_change_final"]) < 1e-5
        assert abs(r["drift_final"]) < 1e-6
    for r in moving:
        assert np.isfinite([r["drift"], r["drift_final"], r["sf_change_final"]]).all()
        assert r["drift"] != pytest.approx(r["drift_final"], abs=1e-6)
