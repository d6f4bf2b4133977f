"""Depth metrics against the float64 NumPy oracle; dataset pooling."""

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
        assert float(out[k]) == pytest.approx(0.0, abs=1e-6)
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
    for k in metrics.METRICS:
        np.testing.assert_allclose(by_pixel[k], ref[k], rtol=1e-5, err_msg=k)
        np.testing.assert_allclose(
            by_image[k],
            np.mean([oracles.depth_metrics(p, g)[k] for p, g in zip(preds, gts, strict=True)]),
            rtol=1e-5,
        )
    assert by_pixel["count"] == ref["count"]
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
