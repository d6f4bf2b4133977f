"""experiments/photometric_prepass.py: its inverses, estimates and gates against closed
forms, and one tiny end-to-end run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import photometric_prepass as X  # noqa: E402

from jpanocal import shifts  # noqa: E402


def _image(seed=0, lo=0.05, hi=0.6):
    return np.random.default_rng(seed).uniform(lo, hi, (16, 32, 3))


@pytest.mark.parametrize("domain", sorted(X.ORACLE))
def test_the_oracle_undoes_each_photometric_shift(domain):
    # Values below 0.6 are not clipped by any of the three maps, so the inverse is exact.
    x = _image()
    shifted = np.asarray(
        shifts.apply_shift(jax.random.key(0), x.astype(np.float32), domain), np.float64
    )
    np.testing.assert_allclose(X.ORACLE[domain](shifted), x, rtol=1e-5, atol=1e-6)


def test_the_estimates_reach_the_source_statistics_and_the_gates_fire_outside_its_band():
    # "Source" images: channel gains within ±10 % of (1.2, 1.0, 0.8), brightness ±30 %.
    rng = np.random.default_rng(1)
    src = []
    for i in range(40):
        gains = np.array([1.2, 1.0, 0.8]) * rng.uniform(0.9, 1.1, 3)
        src.append(X.statistics(_image(i) * gains * rng.uniform(0.7, 1.3)))
    passes, target, bounds = X.pre_passes(src, 0.98)
    assert set(passes) == {
        "gray_world",
        "log_luminance",
        "gain",
        "gray_world gated",
        "log_luminance gated",
        "gain gated",
    }
    y = _image(99) * np.array([0.6, 1.0, 1.4]) * 0.5  # a blue cast, darker: outside
    # gray world: the output's channel ratios are the source's mean ratios (no clipping).
    gw, gate = passes["gray_world gated"]
    np.testing.assert_allclose(X.statistics(gw(y))["ratio"], target["ratio"], rtol=1e-9)
    # gain: the output's mean intensity is the source's mean.
    gain, _ = passes["gain"]
    np.testing.assert_allclose(X.statistics(gain(y))["mean"], target["mean"], rtol=1e-9)
    # log luminance: the power that maps the mean log luminance onto the source's; on a
    # grey image (equal channels) the map is exact.
    lum, _ = passes["log_luminance"]
    grey = np.repeat(_image(5)[..., :1], 3, axis=-1) * 0.5
    np.testing.assert_allclose(
        X.statistics(lum(grey))["log_lum"], target["log_lum"], atol=0.02
    )  # exact in ln(L), ln(L + EPS) differs by at most EPS / L = 0.04 at L = 0.025
    # the gates: silent on a source image, firing on the cast image.
    inside = _image(3) * np.array([1.2, 1.0, 0.8])
    for name in ("gray_world gated", "log_luminance gated", "gain gated"):
        _, gate = passes[name]
        assert not gate(inside), name
        assert gate(y), name
    assert passes["gain"][1] is None  # ungated: applies to every image


def test_a_tiny_run_writes_every_pre_pass_with_intervals(tmp_path):
    code = X.main(
        [
            "--rooms-per-domain",
            "2",
            "--source-rooms",
            "2",
            "--domains",
            "gamma",
            "--height",
            "32",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    out = json.loads((tmp_path / "photometric_prepass.json").read_text())
    rows = (tmp_path / "photometric_prepass.csv").read_text().splitlines()
    assert len(rows) == 1 + 7  # header, the oracle and the six pre-passes
    per_room = out["per_room"]["gamma"]
    assert set(per_room) == {"mae", "scale_free_mae", "drift"}
    names = {"oracle", *X.pre_passes([X.statistics(_image())] * 2, 0.98)[0]}
    for what, table in per_room.items():
        assert set(table) == names, what
        for name, changes in table.items():
            assert len(changes) == 2 and all(np.isfinite(changes)), (what, name)
    # The oracle undoes gamma's tone curve: it fires on every image and moves the level.
    assert all(d != 0.0 for d in per_room["drift"]["oracle"])
    assert (tmp_path / "photometric_prepass.png").stat().st_size > 0
