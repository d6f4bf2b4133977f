"""notebooks/08_navigation.ipynb: the metrics it prints are those of the maps and paths its
episodes produced, and its no-adaptation episode is the library's, recomputed here."""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest

import jpanocal.apps.navigation as N
from jpanocal import models
from notebook_probe import png_size, run_with_probe

# The episodes' arrays, saved by the kernel after the notebook's own cells have run.
PROBE = """
_probe_np.savez_compressed(
    "probe_arrays.npz",
    **{f"{m}_{k}": getattr(e, k) for m, e in episodes.items()
       for k in ("log_odds", "seen", "true_poses", "est_poses")},
)
PROBE = {
    "actions": {m: e.actions for m, e in episodes.items()},
    "calibrated_at": {m: e.calibrated_at for m, e in episodes.items()},
    "calib_steps": {m: e.calibration.get("steps", 0) for m, e in episodes.items()},
    "collisions": {m: e.collisions for m, e in episodes.items()},
    "hw": [H, W],
}
"""
LINE = re.compile(
    r"(none|ours)\s+explored ([0-9.]+) \(([0-9.]+) m²\)\s+collisions (\d+)\s+chamfer ([0-9.na]+) m"
    r"\s+map MAE ([0-9.]+)\s+t_error ([0-9.]+) m\s+calibrated at step (\w+)"
)


@pytest.mark.slow
def test_notebook_08_metrics_match_its_episodes(tmp_path):
    work = tmp_path / "notebooks"
    _, text, got = run_with_probe("08_navigation.ipynb", work, PROBE)
    arrays = np.load(work / "probe_arrays.npz")
    printed = {m[0]: m[1:] for m in LINE.findall(text)}
    assert set(printed) == {"none", "ours"}, text

    # The same plan, start and agent as the notebook's first cell.
    _, variables, meta = models.load_pretrained("synthetic-small")
    # Key 0, not 3: with the 128×256 bundled model, plan 3's first map showed no reachable
    # frontier, so both episodes ended at step 0 and "ours" never calibrated. Start key 6,
    # not 4, since the mapping's floor is estimated per panorama (MapConfig.floor): at
    # 64×128 start 4 then sees no reachable frontier either, start 6 runs all 40 actions.
    plan = N.sample_floorplan(jax.random.key(0), n_rooms=2)
    start = N.spawn_poses(jax.random.key(6), plan, 1)[0]
    h, w = got["hw"]
    assert (h, w) == (min(meta["h"], 64), min(meta["w"], 128))
    grid = N.GridSpec.centred(start[:2], N.AgentConfig(h=h, w=w).map_size, 0.05)
    free, occ = N.true_occupancy(plan, grid)
    for method, row in printed.items():
        explored, area, collisions, chamfer, mae, t_err, calibrated = row
        g, seen = arrays[f"{method}_log_odds"], arrays[f"{method}_seen"]
        # Each printed value recomputed from the episode's arrays (rounded as printed).
        m = N.map_metrics(g, free, occ, seen, resolution=0.05)
        assert float(explored) == pytest.approx((free & seen).sum() / free.sum(), abs=5e-4)
        assert float(area) == pytest.approx((free & seen).sum() * 0.05**2, abs=5e-3)
        assert float(chamfer) == pytest.approx(m["chamfer"], abs=5e-4)
        assert float(mae) == pytest.approx(m["mae"], abs=5e-4)
        err = np.hypot(*(arrays[f"{method}_true_poses"] - arrays[f"{method}_est_poses"])[:, :2].T)
        assert float(t_err) == pytest.approx(err.mean(), abs=5e-4)
        assert int(collisions) == got["collisions"][method]
        assert calibrated == str(got["calibrated_at"][method])
    # No adaptation never calibrates; "ours" calibrated on its 4 cached panoramas with
    # one augmented view each: 8 entries, 2 steps of 4.
    assert got["calibrated_at"]["none"] is None
    assert got["calibrated_at"]["ours"] is not None and got["calib_steps"]["ours"] == 2

    # The no-adaptation episode is the library's (deterministic: the same program on the
    # same CPU gives the same actions, and the same map up to float32 rounding).
    model, variables, _ = models.load_pretrained("synthetic-small")
    config = N.AgentConfig(h=h, w=w, shift="low_light")
    ep = N.run_episode(
        jax.random.key(0), plan, start, task="exploration", config=config,
        depth=N.DepthNet(model, variables), max_steps=40,
    )  # fmt: skip
    assert ep.actions == got["actions"]["none"]
    np.testing.assert_allclose(ep.log_odds, arrays["none_log_odds"], atol=1e-4)
    # Not asserted: that calibration helps. One 40-step episode decides nothing; the
    # measured numbers are in BENCHMARKS.md ("Navigation").
    assert "saved navigation_maps.png" in text
    assert png_size(work / "navigation_maps.png") == (int(2.6 * 5 * 80), int(5.2 * 80))
