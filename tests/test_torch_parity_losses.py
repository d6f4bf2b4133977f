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
    # The same float32 formula Σ(p − q)² on both sides: measured bitwise equal; rtol 1e-6
    # allows another order of the 3-term sum (was rtol 1e-5, atol 1e-7, with squared
    # distances down to 4.8e-5).
    np.testing.assert_allclose(d, td, rtol=1e-6)
    differ = idx != tidx
    # Where indices differ the two candidates must be an exact tie (same float32 distance
    # to rounding): recompute both in float64.
    if differ.any():
        q = src.astype(np.float64)[np.nonzero(differ)[0]]
        a = ((tgt[idx[differ]] - q) ** 2).sum(-1)
        b = ((tgt[tidx[differ]] - q) ** 2).sum(-1)
        np.testing.assert_allclose(a, b, rtol=1e-6)
    # A backstop: ties are checked above, and the 1 mm noise makes them rare. Measured 0.
    assert differ.mean() < 1e-3


@pytest.mark.parametrize("method", METHODS)
def test_normals_match_torch(clouds, method):
    src = clouds[0]
    n = np.asarray(normals.estimate_normals(src, k=15, knn_method=method))
    tn = tr.estimate_pointcloud_normals(_t(src), 15).numpy()
    cos = np.sum(n * tn, -1)
    # torch's float32 LAPACK eigh vs the closed form, and the float32 norm of both:
    # measured 1 − |cos| = 3.0e-7 (tightened from 1e-4).
    assert np.abs(cos).min() > 1 - 2e-6
    # The sign rule is the same one, so signs agree wherever the vote is not a tie. On the
    # walls the neighbours lie within the 1 mm noise of the tangent plane: where the vote
    # is 7 to 8, one projection's sign flipping with rounding flips the normal. Measured
    # 12 of 2048 flipped (0.59 %).
    assert np.mean(cos > 0) > 0.99


def _jax_and_torch(clouds, jax_loss, torch_loss, method, *, jit=False):
    """A loss's value and its gradients in the source and target clouds, from jpanocal
    (``jax_loss`` with every target point valid, under ``jax.jit`` when ``jit``) and from
    the torch reference: ``(value, torch value, [(grad, torch grad), ...])``."""
    src, R, t, tgt = clouds
    f = lambda s, q: jax_loss(s, R, t, q, jnp.ones(len(q), bool), knn_method=method)
    value_and_grad = jax.value_and_grad(f, argnums=(0, 1))
    val, (gs, gq) = (jax.jit(value_and_grad) if jit else value_and_grad)(src, tgt)
    ts, tq = _t(src, True), _t(tgt, True)
    tval = torch_loss(ts, _t(R), _t(t), tq)
    tval.backward()
    grads = [(np.asarray(g), tg.numpy()) for g, tg in ((gs, ts.grad), (gq, tq.grad))]
    return float(val), float(tval.detach()), grads


@pytest.mark.parametrize("method", METHODS)
def test_chamfer_value_and_grad_match_torch(clouds, method):
    val, tval, grads = _jax_and_torch(clouds, losses.chamfer_loss, tr.chamfer_one_way, method)
    # A float32 mean over 2048 gated distances in two summation orders (√N·eps ≈ 3e-6 for
    # a sequential sum): measured 1.8e-7.
    np.testing.assert_allclose(val, tval, rtol=1e-5)
    for g, tg in grads:
        # 2(p − q)/N with p − q ≈ 2 cm from coordinates of ~3 m: the cancellation
        # amplifies float32 rounding ~150× per entry. Measured 1.7e-6 (was 1e-4).
        assert np.linalg.norm(g - tg) / np.linalg.norm(tg) < 1e-5


@pytest.mark.parametrize("method", METHODS)
def test_normal_loss_value_and_grad_match_torch(clouds, method):
    val, tval, grads = _jax_and_torch(clouds, losses.normal_loss, tr.normal_loss, method, jit=True)
    # A float32 mean over 2048 × 15 residuals in two summation orders (√N·eps ≈ 1e-5 for
    # a sequential sum): measured 9.6e-8.
    np.testing.assert_allclose(val, tval, rtol=1e-5)
    for g, tg in grads:
        # As for Chamfer, plus torch's eigh backward vs the custom JVP (regularised by
        # 1e-6·tr, a relative 1e-6 bias): measured 7.9e-6 (source), 3.6e-7 (target); was 1e-4.
        assert np.linalg.norm(g - tg) / np.linalg.norm(tg) < 5e-5
