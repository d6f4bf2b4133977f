"""Depth metrics against hand-computed values and the float64 per-pixel oracle; pooling."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import metrics

H, W = 32, 64


def maps(seed=0):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.02, 14.0, (H, W))
    gt[rng.random((H, W)) < 0.1] = 0.0  # invalid gt
    pred = gt * rng.uniform(0.6, 1.5, (H, W)) + rng.normal(0, 0.3, (H, W))
    pred[0, :5] = 12.0  # above the cap
    pred[1, :5] = -1.0  # below the floor
    return pred.astype(np.float32), gt.astype(np.float32)


def test_hand_computed_example(maybe_jit):
    """Every metric of a 2×4 example, written out by hand (DESIGN.md §4 definitions).

    Scored pixels (gt > 0), as (gt, pred) → after the floor 0.1 / cap 10 → g − p, ratio:
      A (2.5, 1.5)             → (2.5, 1.5)  g − p =  1.0  ratio 5/3 = 1.667
      B (12, 9): gt over cap   → (10, 9)     g − p =  1.0  ratio 10/9 = 1.111
      C (1, 0.05): pred floor  → (1, 0.1)    g − p =  0.9  ratio 10
      E (4, 4)                 → (4, 4)      g − p =  0.0  ratio 1
      F (1, 1.5)               → (1, 1.5)    g − p = −0.5  ratio 1.5
    The three gt = 0 pixels (preds 3, 50, −1) are not scored: count = 5.
    """
    gt = np.asarray([[2.5, 12.0, 1.0, 0.0], [4.0, 1.0, 0.0, 0.0]], np.float32)
    pred = np.asarray([[1.5, 9.0, 0.05, 3.0], [4.0, 1.5, 50.0, -1.0]], np.float32)
    want = {
        "mae": 0.68,  # (1 + 1 + 0.9 + 0 + 0.5) / 5 = 3.4 / 5
        "abs_rel": 0.38,  # (1/2.5 + 1/10 + 0.9/1 + 0 + 0.5/1) / 5 = (0.4 + 0.1 + 0.9 + 0.5) / 5
        "sq_rel": 0.312,  # (1/2.5 + 1/10 + 0.81/1 + 0 + 0.25/1) / 5 = 1.56 / 5
        "rmse": 0.7823042886243179,  # sqrt((1 + 1 + 0.81 + 0 + 0.25) / 5) = sqrt(0.612)
        # sqrt((log10(5/3)² + log10(10/9)² + log10(10)² + 0 + log10(1.5)²) / 5)
        #   = sqrt((0.0492169 + 0.0020937 + 1 + 0 + 0.0310081) / 5) = sqrt(1.0823187 / 5)
        "rmse_log10": 0.46525664899377117,
        # sqrt((ln(5/3)² + ln(10/9)² + ln(10)² + 0 + ln(1.5)²) / 5)
        #   = sqrt((0.2609428 + 0.0111008 + 5.3018981 + 0 + 0.1644020) / 5) = sqrt(5.7383437 / 5)
        "rmse_log": 1.0712930243894208,
        "delta1": 0.4,  # ratio < 1.25: B, E
        "delta2": 0.6,  # ratio < 1.5625: B, E, F
        "delta3": 0.8,  # ratio < 1.953125: A, B, E, F (not C)
    }
    out = maybe_jit(metrics.depth_metrics)(pred, gt)
    assert int(out["count"]) == 5
    for k in metrics.METRICS:
        # A handful of float32 operations on 5 pixels: float32 rounding (the 0.1 m floor
        # is float32(0.1), 1.5e-9 off, far inside it).
        np.testing.assert_allclose(float(out[k]), want[k], rtol=1e-6, err_msg=k)
    ref = oracles.depth_metrics(pred, gt)  # the oracle agrees with the hand values in float64
    assert ref["count"] == 5
    for k in metrics.METRICS:
        # the inputs are exact in float32 (0.05 is floored away): float64 rounding only
        np.testing.assert_allclose(ref[k], want[k], rtol=1e-12, err_msg=k)


def test_hand_computed_quirk():
    """gt (5, 0), pred (11, 1): only the first pixel is scored. By default gt stays 5:
    mae = |5 − 11| = 6, abs_rel = 6/5 = 1.2, rmse = 6, δ1 = 0 (ratio 2.2). With the
    original's quirk gt := 10 where pred > 10: mae = 1, abs_rel = 0.1, ratio 1.1 → δ1 = 1."""
    gt = np.asarray([[5.0, 0.0]], np.float32)
    pred = np.asarray([[11.0, 1.0]], np.float32)
    a = metrics.depth_metrics(pred, gt)
    b = metrics.depth_metrics(pred, gt, gt_cap_where_pred_exceeds=True)
    # one pixel, float32 rounding only
    for out, (mae, abs_rel, d1) in ((a, (6.0, 1.2, 0.0)), (b, (1.0, 0.1, 1.0))):
        assert int(out["count"]) == 1
        np.testing.assert_allclose(float(out["mae"]), mae, rtol=1e-6)
        np.testing.assert_allclose(float(out["rmse"]), mae, rtol=1e-6)
        np.testing.assert_allclose(float(out["abs_rel"]), abs_rel, rtol=1e-6)
        assert float(out["delta1"]) == d1
    ref = oracles.depth_metrics(pred, gt, quirk=True)
    np.testing.assert_allclose(ref["mae"], 1.0, rtol=1e-12)


@pytest.mark.parametrize("quirk", [False, True])
@pytest.mark.parametrize("use_mask", [False, True])
def test_matches_oracle(quirk, use_mask, maybe_jit):
    pred, gt = maps()
    mask = (np.arange(W) % 3 != 0)[None, :].repeat(H, 0) if use_mask else None
    f = maybe_jit(
        lambda p, g, m: metrics.depth_metrics(p, g, mask=m, gt_cap_where_pred_exceeds=quirk)
    )
    out = f(pred, gt, mask)
    ref = oracles.depth_metrics(pred, gt, mask=mask, quirk=quirk)
    assert int(out["count"]) == ref["count"]
    for k in metrics.METRICS:
        # float32 sums over ~1,800 pixels against float64 (fsum): accumulation error
        np.testing.assert_allclose(float(out[k]), ref[k], rtol=2e-5, err_msg=k)


def test_quirk_changes_the_result():
    pred, gt = maps()
    a = metrics.depth_metrics(pred, gt)
    b = metrics.depth_metrics(pred, gt, gt_cap_where_pred_exceeds=True)
    assert float(a["mae"]) != float(b["mae"])


def test_perfect_prediction():
    _, gt = maps()
    gt = np.where(gt > 0, np.clip(gt, 0.1, 10.0), 0.0)  # inside the floor and the cap
    out = metrics.depth_metrics(gt, gt)
    for k in ("mae", "abs_rel", "sq_rel", "rmse", "rmse_log10", "rmse_log"):
        assert float(out[k]) == 0.0  # g and p are the same float32 numbers: exact zeros
    for k in ("delta1", "delta2", "delta3"):
        assert float(out[k]) == 1.0


def test_nonfinite_prediction_is_excluded():
    pred, gt = maps()
    bad = pred.copy()
    bad[5, 5], bad[6, 6] = np.nan, np.inf
    gt2 = gt.copy()
    gt2[5, 5] = gt2[6, 6] = 1.0
    out = metrics.depth_metrics(bad, gt2)
    assert all(np.isfinite(float(out[k])) for k in metrics.METRICS)
    ref = oracles.depth_metrics(bad, gt2)
    assert (
        int(out["count"])
        == ref["count"]
        == int((gt > 0).sum()) - int((gt[[5, 6], [5, 6]] > 0).sum())
    )
    # float32 accumulation over ~1,800 pixels, as in test_matches_oracle
    np.testing.assert_allclose(float(out["rmse"]), ref["rmse"], rtol=2e-5)


def test_empty_image_is_nan_and_skipped():
    pred, gt = maps()
    empty = metrics.depth_metrics(pred, np.zeros_like(gt))
    assert int(empty["count"]) == 0 and np.isnan(float(empty["mae"]))
    full = metrics.depth_metrics(pred, gt)
    agg = metrics.aggregate([full, empty])
    assert agg["images"] == 1.0
    for k in metrics.METRICS:
        assert agg[k] == pytest.approx(float(full[k]), rel=1e-6)
    assert np.isnan(metrics.aggregate([empty])["rmse"])


def test_aggregate_pooling():
    items, preds, gts = [], [], []
    for s in range(3):
        p, g = maps(s)
        g[: 8 * s] = 0.0  # images of different valid counts, so the poolings differ
        items.append(metrics.depth_metrics(p, g))
        preds.append(p)
        gts.append(g)
    by_image = metrics.aggregate(items)
    by_pixel = metrics.aggregate(items, pooling="pixel")
    # pixel pooling == the metric of all valid pixels of the dataset at once
    ref = oracles.depth_metrics(np.concatenate(preds), np.concatenate(gts))
    # The per-image metrics are float32 sums over ~1,800 pixels (accumulation error);
    # the pooling itself is float64.
    for k in metrics.METRICS:
        np.testing.assert_allclose(by_pixel[k], ref[k], rtol=1e-5, err_msg=k)
        np.testing.assert_allclose(
            by_image[k],
            np.mean([oracles.depth_metrics(p, g)[k] for p, g in zip(preds, gts, strict=True)]),
            rtol=1e-5,
        )
    assert by_pixel["count"] == ref["count"]
    # not a tolerance: the two poolings differ by far more than rounding
    assert by_image["rmse"] != pytest.approx(by_pixel["rmse"], rel=1e-4)


def test_vmap_equals_loop_and_aggregates_batched_dicts():
    pairs = [maps(s) for s in range(3)]
    preds = jnp.stack([p for p, _ in pairs])
    gts = jnp.stack([g for _, g in pairs])
    batched = jax.jit(jax.vmap(metrics.depth_metrics))(preds, gts)
    loop = [metrics.depth_metrics(p, g) for p, g in pairs]
    for b in range(3):
        for k in (*metrics.METRICS, "count"):
            np.testing.assert_allclose(batched[k][b], loop[b][k], rtol=1e-6)
    a, b = metrics.aggregate(batched), metrics.aggregate(loop)
    for k in a:
        assert a[k] == pytest.approx(b[k], rel=1e-6)


def test_bad_input_raises():
    pred, gt = maps()
    with pytest.raises(ValueError, match=r"gt of shape \(32, 64\)"):
        metrics.depth_metrics(pred, gt[:4])
    with pytest.raises(ValueError, match=r"pred of shape \(h, w\)"):
        metrics.depth_metrics(pred[None], gt)
    with pytest.raises(ValueError, match="floating"):
        metrics.depth_metrics(pred.astype(np.int32), gt)
    with pytest.raises(ValueError, match="mask"):
        metrics.depth_metrics(pred, gt, mask=np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="pooling"):
        metrics.aggregate([metrics.depth_metrics(pred, gt)], pooling="median")
    with pytest.raises(ValueError, match="list"):
        metrics.aggregate([])


def test_scale_free_mae_by_hand_and_invariant_to_scale(maybe_jit):
    # 1×4: gt 1, 2, 4 and one invalid pixel (0); pred 2, 2, 2 (its median 2, gt's 2):
    # s = 1, errors |1−2|, |2−2|, |4−2| → (1 + 0 + 2) / 3 = 1.
    gt = jnp.asarray([[1.0, 2.0, 4.0, 0.0]])
    pred = jnp.asarray([[2.0, 2.0, 2.0, 5.0]])
    f = maybe_jit(lambda p, g: metrics.scale_free_mae(p, g))
    assert float(f(pred, gt)) == 1.0
    # Any positive rescaling of the prediction leaves it unchanged; MAE moves.
    for k in (0.25, 3.0):
        assert float(f(k * pred, gt)) == pytest.approx(1.0, rel=1e-6)  # float32 products
    # ln-level: mean ln 2 over the three valid pixels; a rescaling by k adds ln k.
    lvl = maybe_jit(lambda p, g: metrics.log_depth_level(p, g))
    assert float(lvl(pred, gt)) == pytest.approx(np.log(2.0), rel=1e-6)
    assert float(lvl(3.0 * pred, gt)) - float(lvl(pred, gt)) == pytest.approx(np.log(3.0), 1e-6)
    # Nothing valid: NaN, never an error.
    assert np.isnan(float(f(pred, jnp.zeros_like(gt))))
    assert np.isnan(float(lvl(-pred, gt)))


def test_scale_free_mae_matches_a_numpy_oracle():
    rng = np.random.default_rng(4)
    gt = rng.uniform(0.05, 12.0, (16, 32))
    gt[rng.random(gt.shape) < 0.2] = 0.0
    pred = gt * rng.uniform(0.6, 1.4, gt.shape) + 0.3
    pred[0, :3] = np.nan
    ok = (gt > 0) & np.isfinite(pred) & (pred > 0)
    g = np.clip(gt[ok], 0.1, 10.0)
    s = np.median(g) / np.median(pred[ok])
    want = np.mean(np.abs(g - s * pred[ok]))
    got = float(
        metrics.scale_free_mae(jnp.asarray(pred, jnp.float32), jnp.asarray(gt, jnp.float32))
    )
    # float32 inputs and medians over ~400 pixels: 1e-5 relative (measured 2e-7).
    assert got == pytest.approx(want, rel=1e-5)
