"""jpanocal's kNN, normals, Chamfer and normal loss against the torch reference.

Same float32 inputs on both sides: a box room (32×64 panorama, 2048 points) and the
cloud seen from a moved camera, with 1 mm noise so that exact distance ties are rare.
Gradients are compared as ``‖g − g_ref‖ / ‖g_ref‖`` over the whole cloud: per-entry
relative errors are meaningless for entries that are ~0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch_reference as tr
from _params import KNN_METHODS

from jpanocal import demo, equirect, losses, neighbors, normals, poses

METHODS = KNN_METHODS


@pytest.fixture(scope="module")
def clouds():
    rng = np.random.default_rng(3)
    src = np.asarray(equirect.backproject(demo.box_room_depth(32, 64))).reshape(-1, 3)
    src = (src + rng.normal(0, 1e-3, src.shape)).astype(np.float32)
    R0 = np.asarray(poses.rotation_from_ypr(0.4, pitch=0.05, roll=-0.03))
    t0 = np.asarray([0.2, -0.1, 0.05], np.float32)
    tgt = (src @ R0.T + t0 + rng.normal(0, 0.02, src.shape)).astype(np.float32)
    R = np.asarray(poses.rotation_from_ypr(0.42, pitch=0.05, roll=-0.03))
    t = np.asarray([0.18, -0.1, 0.06], np.float32)
    return src, R.astype(np.float32), t, tgt


def _t(x, grad=False):
    return torch.tensor(np.asarray(x), dtype=torch.float32, requires_grad=grad)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("k", [1, 15])
def test_knn_matches_torch(clouds, method, k):
    src, _, _, tgt = clouds
    d, idx = neighbors.knn(src, tgt, k, method=method)
    td, tidx = tr.knn_points(_t(src), _t(tgt), k)
    d, idx, td, tidx = map(np.asarray, (d, idx, td.detach(), tidx))
    np.testing.assert_allclose(d, td, rtol=1e-5, atol=1e-7)
    differ = idx != tidx
    # Where indices differ the two candidates must be an exact tie (same float32 distance
    # to rounding): recompute both in float64.
    if differ.any():
        q = src.astype(np.float64)[np.nonzero(differ)[0]]
        a = ((tgt[idx[differ]] - q) ** 2).sum(-1)
        b = ((tgt[tidx[differ]] - q) ** 2).sum(-1)
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert differ.mean() < 1e-3


@pytest.mark.parametrize("method", METHODS)
def test_normals_match_torch(clouds, method):
    src = clouds[0]
    n = np.asarray(normals.estimate_normals(src, k=15, knn_method=method))
    tn = tr.estimate_pointcloud_normals(_t(src), 15).numpy()
    cos = np.sum(n * tn, -1)
    assert np.abs(cos).min() > 0.9999
    # The sign rule is the same one, so signs agree wherever the vote is not a tie.
    assert np.mean(cos > 0) > 0.99


@pytest.mark.parametrize("method", METHODS)
def test_chamfer_value_and_grad_match_torch(clouds, method):
    src, R, t, tgt = clouds
    f = lambda s, q: losses.chamfer_loss(s, R, t, q, jnp.ones(len(q), bool), knn_method=method)
    val, (gs, gq) = jax.value_and_grad(f, argnums=(0, 1))(src, tgt)
    ts, tq = _t(src, True), _t(tgt, True)
    tval = tr.chamfer_one_way(ts, _t(R), _t(t), tq)
    tval.backward()
    np.testing.assert_allclose(float(val), float(tval.detach()), rtol=1e-5)
    for g, tg in ((gs, ts.grad), (gq, tq.grad)):
        g, tg = np.asarray(g), tg.numpy()
        assert np.linalg.norm(g - tg) / np.linalg.norm(tg) < 1e-4


@pytest.mark.parametrize("method", METHODS)
def test_normal_loss_value_and_grad_match_torch(clouds, method):
    src, R, t, tgt = clouds
    f = lambda s, q: losses.normal_loss(s, R, t, q, jnp.ones(len(q), bool), knn_method=method)
    val, (gs, gq) = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(src, tgt)
    ts, tq = _t(src, True), _t(tgt, True)
    tval = tr.normal_loss(ts, _t(R), _t(t), tq)
    tval.backward()
    np.testing.assert_allclose(float(val), float(tval.detach()), rtol=1e-5)
    for g, tg in ((gs, ts.grad), (gq, tq.grad)):
        g, tg = np.asarray(g), tg.numpy()
        assert np.linalg.norm(g - tg) / np.linalg.norm(tg) < 1e-4
