"""chamfer_and_normal_loss: equal to the separate losses (values and gradients), both methods."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _clouds import moved_pair
from _params import KNN_METHODS

from jpanocal import losses

RNG = np.random.default_rng(1)
SRC, R, T, TGT, TMASK = moved_pair(RNG)
SMASK = RNG.uniform(size=300) > 0.1


def _separate(s, q, m, method, **kw):
    c = losses.chamfer_loss(s, R, T, q, m, knn_method=method, src_mask=SMASK, **kw)
    n = losses.normal_loss(s, R, T, q, m, knn_method=method, src_mask=SMASK, **kw)
    return c, n


def _combined(s, q, m, method, **kw):
    return losses.chamfer_and_normal_loss(s, R, T, q, m, knn_method=method, src_mask=SMASK, **kw)


@pytest.mark.parametrize("method", KNN_METHODS)
@pytest.mark.parametrize("gate", [0.5, 0.005])
def test_combined_equals_separate(maybe_jit, method, gate):
    want = maybe_jit(lambda s, q, m: _separate(s, q, m, method, gate=gate))(SRC, TGT, TMASK)
    got = maybe_jit(lambda s, q, m: _combined(s, q, m, method, gate=gate))(SRC, TGT, TMASK)
    assert float(want[0]) > 0 and float(want[1]) > 0  # the comparison is not 0 == 0
    # Same neighbours and same float32 arithmetic: equal to float32 rounding.
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)


@pytest.mark.parametrize("method", KNN_METHODS)
def test_combined_gradients_equal_separate(method):
    def total(f):
        return jax.jit(jax.grad(lambda s, q: sum(f(s, q, TMASK, method)), argnums=(0, 1)))

    want = total(_separate)(SRC, TGT)
    got = total(_combined)(SRC, TGT)
    for g, w in zip(got, want, strict=True):
        assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(w)).max() > 0
        # The two programs reach the same gradient by different float32 paths (the
        # combined one differentiates d1 from the gathered offsets and shares one gather,
        # the separate ones recompute distances in knn): per-entry rounding ~1e-6
        # relative, amplified where contributions of both losses cancel (atol: 1e-6 of
        # the largest entries, ≤ 0.0096). Measured at most 9.3e-10 absolute (was rtol 1e-5,
        # atol 1e-7).
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-8)


def test_combined_k_and_empty_mask():
    c, n = losses.chamfer_and_normal_loss(SRC, R, T, TGT, TMASK, k=5)
    np.testing.assert_allclose(
        float(n), float(losses.normal_loss(SRC, R, T, TGT, TMASK, k=5)), rtol=1e-6
    )
    empty = np.zeros(300, bool)
    g = jax.grad(lambda s: sum(losses.chamfer_and_normal_loss(s, R, T, TGT, empty)))(SRC)
    assert float(sum(losses.chamfer_and_normal_loss(SRC, R, T, TGT, empty))) == 0.0
    assert np.all(np.asarray(g) == 0)


def test_combined_vmap_equals_loop():
    s3 = jnp.stack([SRC, SRC * 1.01, SRC + 0.02])
    f = lambda s: losses.chamfer_and_normal_loss(s, R, T, TGT, TMASK)  # noqa: E731
    got = jax.vmap(f)(s3)
    for i in range(3):
        np.testing.assert_allclose(
            [float(got[0][i]), float(got[1][i])], np.asarray(f(s3[i])), rtol=1e-6
        )


def test_combined_bad_input():
    with pytest.raises(ValueError, match="k"):
        losses.chamfer_and_normal_loss(SRC, R, T, TGT, TMASK, k=0)
    with pytest.raises(ValueError, match=r"tgt_mask"):
        losses.chamfer_and_normal_loss(SRC, R, T, TGT, TMASK[:10])
    with pytest.raises(ValueError, match=r"src_points"):
        losses.chamfer_and_normal_loss(SRC[None], R, T, TGT, TMASK)
