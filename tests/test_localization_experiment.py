"""``experiments/localization.py --data FOLDER``: the Table 3 protocol on a user's folder.

The folder is written here: one room of 4 panoramas with ``.npy`` depth and one RGB-only
panorama (left out: a query needs ground truth), 32×64, from the synthetic source
domain. The checkpoint is the bundled weights saved with a native size of 32×64, so the
experiment predicts at 32×64; everything else is tiny (one method, one reference, 2
queries per band, 4 database views).

The calibration itself is a stand-in (the held-out split and the network's predictions,
no step): compiling the calibration step takes about 2 min of wall time on the loaded
2-core machine, and calibrate_offline on a folder is tested in test_own_panoramas and
test_calibrate. What is tested here is the experiment's ``--data`` path: the loader's
rooms, the per-room split, the queries rendered from each reference, every map and the
outputs.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import _standins
import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal.data import io
from jpanocal.data import synthetic as S

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import localization as X  # noqa: E402

H, W = 32, 64


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    """The bundled weights as a checkpoint whose meta records a native size of 32×64."""
    return _standins.native_checkpoint(tmp_path_factory.mktemp("ck") / "native32", H, W)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("mine")
    pans = S.make_panoramas("source", n_rooms=1, cameras_per_room=5, h=H, w=W, seed=3, samples=1)
    (root / "depth").mkdir()
    for c, p in enumerate(pans):
        io.write_rgb(root / "rgb" / f"hall__c{c}.png", p.image)
        if c < 4:
            np.save(root / "depth" / f"hall__c{c}.npy", np.asarray(p.depth, np.float32))
    return root, pans


def test_warped_queries_are_posed_free_and_deterministic(folder):
    import jax

    _, pans = folder
    image, depth = pans[0].image, pans[0].depth
    key = jax.random.key(5)
    q = X.warped_queries(key, image, depth, n=4, max_distance=1.0)
    again = X.warped_queries(key, image, depth, n=4, max_distance=1.0)
    np.testing.assert_array_equal(q.centres, again.centres)
    assert len(q.images) == 4 and q.images.shape[1:] == (H, W, 3)
    assert np.all(q.distances <= 1.0) and np.all(np.abs(q.centres[:, 2]) <= 0.15 + 1e-6)
    for R, t, c in zip(q.R, q.t, q.centres, strict=True):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(R[2], [0, 0, 1], atol=1e-6)  # upright: gravity known
        np.testing.assert_allclose(-R.T @ t, c, atol=1e-5)  # poses.transform convention
    # No depth, no queries (never a crash).
    none = X.warped_queries(key, image, np.zeros_like(depth), n=4, max_distance=1.0)
    assert len(none.images) == 0 and none.R.shape == (0, 3, 3)


def _no_step(model, variables, pans, cfg, *, seed, source=None):
    """calibrate_offline_timed without a step: the split and the predictions it scores."""
    held = C.split_rooms(pans, cfg.split, seed=seed)[1]
    _, pred = C.evaluate(model, variables, [pans[i] for i in held])
    return SimpleNamespace(eval_indices=held, after_predictions=np.asarray(pred) * 1.05), 0.0


def test_experiment_runs_on_a_data_folder(ck, folder, tmp_path, capsys, monkeypatch):
    root, _ = folder
    seen = []
    monkeypatch.setattr(
        X.E, "calibrate_offline_timed", lambda *a, **k: (seen.append(a[2]), _no_step(*a, **k))[1]
    )
    out = tmp_path / "out"
    argv = [
        "--data", str(root), "--checkpoint", ck, "--methods", "flip",
        "--split", "0.25", "--n-aug", "1", "--refs", "1", "--queries", "2",
        "--bands", "1", "2", "--loc-height", str(H), "--loc-width", str(W),
        "--n-translations", "4", "--out", str(out),
    ]  # fmt: skip
    assert X.main(argv) == 0
    text = capsys.readouterr().out
    # One room, calibrated on the 4 panoramas with depth (the RGB-only one left out).
    assert [[p.camera_id for p in pans] for pans in seen] == [[f"hall__c{c}" for c in range(4)]]
    assert "data: 5 panoramas, 1 without depth left out, 1 room(s)" in text
    got = json.loads((out / "localization.json").read_text())
    assert set(got) >= {"summary", "timings", "config", "env", "args", "queries"}
    names = [X.NONE, "flip", X.GT]
    assert [(s["method"], s["band_m"]) for s in got["summary"]] == [
        (m, b) for m in names for b in (1.0, 2.0)
    ]
    for s in got["summary"]:
        for k in ("acc_0.1m_5deg", "acc_0.2m_10deg"):
            assert 0.0 <= s[k] <= 1.0
        for k in ("median_t_m", "median_r_deg"):  # None codes inf (a miss) in the JSON
            assert s[k] is None or np.isfinite(s[k])
    rows = got["queries"]
    assert rows and {r["method"] for r in rows} == set(names)
    assert {r["domain"] for r in rows} == {"data"} and {r["room"] for r in rows} == {"hall"}
    for r in rows:
        assert r["distance_m"] <= r["band_m"] + 1e-6
        # A miss is inf (None in the JSON), a localized query has finite errors.
        assert (r["t_err_m"] is None) == (r["r_err_deg"] is None) == (not r["success"])
    # The same queries for every method: as many per method.
    per = {m: sum(r["method"] == m for r in rows) for m in names}
    assert len(set(per.values())) == 1
    assert got["timings"]["databases"] == 3 and got["timings"]["query_s_median"] is not None
    with open(out / "localization.csv") as f:
        assert len(list(csv.DictReader(f))) == len(got["summary"])
    assert (out / "queries.csv").is_file() and (out / "localization.png").is_file()
