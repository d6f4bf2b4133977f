"""experiments/_stats.py against hand-computed values, closed forms and invariances."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import _stats as S  # noqa: E402

Z = 1.959964  # the standard normal's 97.5 % quantile


# ----------------------------------------------------------------------------
# Bootstrap
# ----------------------------------------------------------------------------


def test_bootstrap_of_a_constant_is_the_constant():
    assert S.bootstrap_mean([0.3, 0.3, 0.3]) == pytest.approx((0.3, 0.3, 0.3))
    assert S.bootstrap_mean([-2.0]) == (-2.0, -2.0, -2.0)


def test_bootstrap_of_two_values_by_hand():
    # Means of two draws from {0, 1}: 0, ½, 1 with probabilities ¼, ½, ¼, so the
    # 2.5 % and 97.5 % quantiles of 2000 resamples are 0 and 1.
    mean, lo, hi = S.bootstrap_mean([0.0, 1.0])
    assert (mean, lo, hi) == (0.5, 0.0, 1.0)


def test_bootstrap_is_seeded():
    x = np.random.default_rng(1).normal(size=10)
    assert S.bootstrap_mean(x, seed=3) == S.bootstrap_mean(x, seed=3)
    assert S.bootstrap_mean(x, seed=3) != S.bootstrap_mean(x, seed=4)


def test_bootstrap_matches_the_normal_approximation():
    x = np.random.default_rng(0).normal(size=400)
    mean, lo, hi = S.bootstrap_mean(x)
    half = Z * x.std() / np.sqrt(x.size)  # ≈ 1.96 / 20
    # The sample std of 400 normals has a relative standard error of 1/sqrt(800) = 3.5 %:
    # 10 % is 2.8 of them (measured −0.5 %).
    assert half == pytest.approx(1.96 / 20, rel=0.1)
    assert mean == pytest.approx(x.mean())
    # Monte Carlo error of a 2000-resample quantile: a few % of the half-width (measured
    # 0.4 % and 0.06 %).
    assert lo == pytest.approx(mean - half, abs=0.1 * half)
    assert hi == pytest.approx(mean + half, abs=0.1 * half)


def test_bootstrap_rejects_empty_and_nan():
    with pytest.raises(ValueError, match="at least one"):
        S.bootstrap_mean([])
    with pytest.raises(ValueError, match="finite"):
        S.bootstrap_mean([1.0, np.nan])


def test_nested_bootstrap_by_hand():
    # Constant rooms: only the draw of domains varies, as with two values above.
    assert S.nested_bootstrap_mean({"a": [0.0, 0.0], "b": [1.0, 1.0, 1.0]}) == (0.5, 0.0, 1.0)
    # One domain: the plain bootstrap of its rooms (same distribution, other draws).
    assert S.nested_bootstrap_mean([[0.0, 1.0]]) == (0.5, 0.0, 1.0)
    # Each domain weighs the same, whatever its number of rooms.
    assert S.nested_bootstrap_mean([[0.0], [3.0, 3.0, 3.0, 3.0]])[0] == 1.5


def test_nested_bootstrap_matches_its_closed_form_variance():
    rng = np.random.default_rng(0)
    groups = [rng.normal(size=20) for _ in range(20)]  # no between-group variation
    mean, lo, hi = S.nested_bootstrap_mean(groups)
    m = np.array([g.mean() for g in groups])
    v = ((m - m.mean()) ** 2).mean() / len(groups)
    v += sum(g.var() / g.size for g in groups) / len(groups) ** 2
    half = Z * np.sqrt(v)
    # √2 × the one-level half-width. The between-group half of v is estimated from 20
    # group means (relative standard error sqrt(2/20) ≈ 32 % on that half, ~8 % on the
    # half-width): 15 % is ~1.9 of them (measured 1.2 %).
    assert half == pytest.approx(1.96 * np.sqrt(2) / 20, rel=0.15)
    assert mean == pytest.approx(m.mean())
    # Monte Carlo error of the 2000-resample quantiles, as above (measured 1.5 %).
    assert lo == pytest.approx(mean - half, abs=0.1 * half)
    assert hi == pytest.approx(mean + half, abs=0.1 * half)


def test_nested_bootstrap_of_one_room_per_domain_is_the_plain_one():
    x = np.random.default_rng(2).normal(size=400)
    _, lo, hi = S.nested_bootstrap_mean([[v] for v in x])
    half = Z * x.std() / 20
    # Monte Carlo error of the two 2000-resample quantiles: a few % (measured 1.7 %).
    assert hi - lo == pytest.approx(2 * half, rel=0.1)


# ----------------------------------------------------------------------------
# Paired changes
# ----------------------------------------------------------------------------


def test_relative_change_and_sign_count():
    assert S.relative_change(0.2, 0.15) == pytest.approx(-0.25)
    assert S.relative_change(0.2, 0.2) == 0.0
    with pytest.raises(ValueError, match="positive"):
        S.relative_change(0.0, 0.1)
    assert S.sign_count([-0.1, 0.0, 0.2, -1e-9]) == (2, 4)


# ----------------------------------------------------------------------------
# Scale-free MAE and drift
# ----------------------------------------------------------------------------


def test_scale_free_mae_by_hand():
    # Valid pixels: gt (1, 2, 3), pred (1, 1, 4); s = 2/1, errors |2−1|, |2−2|, |8−3|.
    gt = np.array([[1.0, 2.0, 3.0, 0.0, np.nan]])
    pred = np.array([[1.0, 1.0, 4.0, 50.0, 9.0]])
    assert S.scale_free_mae(pred, gt) == pytest.approx(2.0)
    assert S.scale_free_mae(2.5 * gt, gt) == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(S.scale_free_mae(pred, np.zeros_like(gt)))


@pytest.mark.parametrize("c", [1e-3, 0.37, 1.0, 4.0, 1e3])
def test_scale_free_mae_is_invariant_to_scaling_the_prediction(c):
    rng = np.random.default_rng(5)
    gt = rng.uniform(0.5, 12.0, (16, 32))  # beyond max_depth too: gt is capped
    gt[0, :4] = 0.0
    pred = gt * rng.lognormal(0.0, 0.2, gt.shape)
    ref = S.scale_free_mae(pred, gt)
    assert ref > 0
    assert S.scale_free_mae(c * pred, gt) == pytest.approx(ref, rel=1e-12)


def test_scale_drift_of_a_global_rescale_is_its_log():
    rng = np.random.default_rng(6)
    gts = [rng.uniform(0.5, 5.0, (8, 16)) for _ in range(3)]
    before = [g * rng.lognormal(0.0, 0.3, g.shape) for g in gts]
    after = [b * k for b, k in zip(before, (1.5, 1.5, 1.5), strict=True)]
    assert S.scale_drift(before, after, gts) == pytest.approx(np.log(1.5))
    assert S.mean_log_depth(after[0], gts[0]) - S.mean_log_depth(
        before[0], gts[0]
    ) == pytest.approx(np.log(1.5))
    # Mean over images: ln 2 and ln ½ cancel.
    assert S.scale_drift(before[:2], [before[0] * 2, before[1] / 2], gts[:2]) == pytest.approx(0)


# ----------------------------------------------------------------------------
# compare_tables.py: method against method, paired per room across runs
# ----------------------------------------------------------------------------


def _run(tmp_path, name, method, deltas, *, seeds=None, before=1.0):
    rows = [
        {
            "domain": dom,
            "room_index": i,
            "seed": (seeds or {}).get((dom, i), 100 + i),
            "mae_before": before,
            "method": method,
            "rel_change": d,
        }
        for dom, ds in deltas.items()
        for i, d in enumerate(ds)
    ]
    path = tmp_path / f"{name}.json"
    path.write_text(__import__("json").dumps({"rows": rows}))
    return path


def test_compare_tables_pairs_rooms_across_runs(tmp_path):
    import compare_tables as T

    a = {"large": [-0.10, -0.20, -0.30], "small": [0.0, 0.1, 0.2], "source": [0.0, 0.0, 0.0]}
    b = {"large": [0.00, -0.10, -0.10], "small": [0.0, 0.0, 0.0], "source": [0.1, 0.1, 0.1]}
    rows = T.load_rows([_run(tmp_path, "a", "ours", a), _run(tmp_path, "b", "tent", b)])
    res = T.compare(rows, "ours")
    m, lo, hi = res["large"]["tent"]["diff"]
    # The paired differences are −0.1, −0.1, −0.2: every resample's mean lies below 0.
    assert m == pytest.approx(np.mean([-0.1, -0.1, -0.2])) and hi < 0
    assert res["small"]["tent"]["diff"][0] == pytest.approx(0.1)
    text = T.markdown(res, "ours")
    # One target domain (large) beaten, significantly; the control is not counted.
    assert "beats every other method on the mean in 1 of 2 target domains (large)" in text
    assert "significantly in 1 (large)" in text and "source (control)" in text


def test_compare_tables_refuses_runs_of_other_rooms(tmp_path):
    import compare_tables as T

    a = _run(tmp_path, "a", "ours", {"large": [0.0, 0.1]})
    other = _run(tmp_path, "b", "tent", {"large": [0.0, 0.1]}, seeds={("large", 1): 7})
    with pytest.raises(ValueError, match="not the same room"):
        T.load_rows([a, other])
    with pytest.raises(ValueError, match="already read"):
        T.load_rows([a, a])
    # PATH::methods reads only those methods of a run: a rerun's "ours" beside an older
    # run's baselines.
    both = tmp_path / "both.json"
    rows = [*__import__("json").loads(a.read_text())["rows"]]
    rows += [{**r, "method": "tent", "rel_change": 0.5} for r in rows]
    both.write_text(__import__("json").dumps({"rows": rows}))
    newer = _run(tmp_path, "newer", "ours", {"large": [-0.3, -0.4]})
    got = T.load_rows([newer, f"{both}::tent"])
    assert set(got) == {"ours", "tent"} and got["ours"][("large", 1)]["rel_change"] == -0.4
    got = T.load_rows([newer, f"{both}::ours=ours-before,tent"])
    assert set(got) == {"ours", "ours-before", "tent"}
    assert got["ours-before"][("large", 1)]["method"] == "ours-before"
    with pytest.raises(ValueError, match="in none of the runs"):
        T.compare(T.load_rows([a]), "tent")


def test_compare_tables_wide_reads_the_summaries(tmp_path):
    import json

    import compare_tables as T

    def summ(d_large, ci_large, d_small):
        v = lambda d, ci: {"rel_change": d, "ci": ci, "improved": 1, "rooms": 2,
                           "sf_change": 0.0, "drift": 0.0}  # fmt: skip
        return {"large": v(d_large, ci_large), "small": v(d_small, [-0.1, 0.1]),
                "mean (targets)": v((d_large + d_small) / 2, [-0.1, 0.1])}  # fmt: skip

    p = tmp_path / "run.json"
    p.write_text(json.dumps({"summary": {"ours": summ(-0.05, [-0.08, -0.02], 0.01),
                                         "tent": summ(0.02, [0.01, 0.03], 0.0)}}))  # fmt: skip
    text = T.wide(T.load_summaries([p]), ["tent", "ours"])
    assert "| large | **+2.0** | **-5.0** |" in text  # both CIs exclude zero
    assert "| small | +0.0 | +1.0 |" in text
    assert "| domains better / worse | 0 / 1 | 1 / 0 |" in text
    with pytest.raises(ValueError, match="in none of the runs"):
        T.wide(T.load_summaries([p]), ["mask"])
