"""Losses: float64 oracles, gates, masks, empty masks (0, zero grad), jit, vmap, errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import losses, poses

RNG = np.random.default_rng(0)
SRC = RNG.uniform(-2, 2, (300, 3)).astype(np.float32)
R = np.asarray(poses.rotation_from_ypr(0.3, 0.1, 0.0))
T = np.asarray([0.1, 0.2, -0.1], np.float32)
TGT = (SRC @ R.T + T + RNG.normal(0, 0.05, SRC.shape)).astype(np.float32)
TMASK = RNG.uniform(size=300) > 0.2


def _chamfer_oracle(src, tgt, tmask, gate):
    moved = src.astype(np.float64) @ R.T.astype(np.float64) + T
    d, _ = oracles.knn_brute(moved, tgt, 1, tmask)
    d = d[:, 0]
    return d[d < gate].mean() if (d < gate).any() else 0.0


@pytest.mark.parametrize("gate", [0.5, 0.01])
def test_chamfer_matches_oracle(maybe_jit, gate):
    f = maybe_jit(lambda s, q, m: losses.chamfer_loss(s, R, T, q, m, gate=gate))
    np.testing.assert_allclose(
        float(f(SRC, TGT, TMASK)), _chamfer_oracle(SRC, TGT, TMASK, gate), rtol=1e-5
    )


def test_chamfer_symmetric_is_sum_of_directions():
    one = losses.chamfer_loss(SRC, R, T, TGT, TMASK)
    moved = SRC @ R.T + T
    back = losses.chamfer_loss(
        TGT,
        np.eye(3, dtype=np.float32),
        np.zeros(3, np.float32),
        moved,
        np.ones(300, bool),
        src_mask=TMASK,
    )
    sym = losses.chamfer_loss(SRC, R, T, TGT, TMASK, direction="symmetric")
    np.testing.assert_allclose(float(sym), float(one + back), rtol=1e-6)


def test_normal_loss_matches_oracle():
    moved = SRC.astype(np.float64) @ R.T + T
    n = oracles.pca_normals(moved, 15)
    d, idx = oracles.knn_brute(moved, TGT, 15, TMASK)
    res = np.abs(np.einsum("nd,nkd->nk", n, TGT[idx] - moved[:, None]))
    want = res[d[:, 0] < 0.5].mean()  # mean over kept (p, j); sign of n irrelevant under |.|
    got = jax.jit(lambda s: losses.normal_loss(s, R, T, TGT, TMASK))(SRC)
    np.testing.assert_allclose(float(got), want, rtol=1e-4)


def test_terms_and_masks():
    v, m = losses.chamfer_terms(SRC, R, T, TGT, TMASK, src_mask=np.arange(300) < 100)
    assert v.shape == (300,) and m.dtype == jnp.bool_ and not np.asarray(m)[100:].any()
    v, m = jax.jit(lambda s: losses.normal_terms(s, R, T, TGT, TMASK, k=5))(SRC)
    assert v.shape == (300, 5) and m.shape == (300, 5)


EMPTY = np.zeros(300, bool)


@pytest.mark.parametrize(
    "fn",
    [
        lambda s: losses.chamfer_loss(s, R, T, TGT, EMPTY),
        lambda s: losses.chamfer_loss(s, R, T, TGT, TMASK, src_mask=EMPTY),
        lambda s: losses.chamfer_loss(s, R, T, TGT, TMASK, gate=1e-12),
        lambda s: losses.normal_loss(s, R, T, TGT, EMPTY),
        lambda s: losses.normal_loss(s, R, T, TGT, TMASK, src_mask=EMPTY),
        lambda s: losses.chamfer_loss(s, R, T, TGT, EMPTY, direction="symmetric"),
    ],
    ids=["chamfer-tgt", "chamfer-src", "chamfer-gate", "normal-tgt", "normal-src", "chamfer-sym"],
)
def test_point_losses_empty_mask_zero_with_zero_grad(fn):
    val, g = jax.jit(jax.value_and_grad(fn))(SRC)
    assert float(val) == 0.0
    assert np.all(np.asarray(g) == 0)


def test_point_loss_gradients_finite_with_nan_points():
    src = SRC.copy()
    src[:10] = np.nan
    tgt = TGT.copy()
    tgt[::7] = np.nan
    f = lambda s, q: losses.chamfer_loss(s, R, T, q, TMASK) + losses.normal_loss(s, R, T, q, TMASK)
    val, (gs, gq) = jax.value_and_grad(f, argnums=(0, 1))(src, tgt)
    assert (
        np.isfinite(float(val))
        and np.isfinite(np.asarray(gs)).all()
        and np.isfinite(np.asarray(gq)).all()
    )
    assert (np.asarray(gs)[:10] == 0).all()


def test_vmap_equals_loop():
    srcs = np.stack([SRC, SRC[::-1], SRC * 0.9])
    f = lambda s: losses.chamfer_loss(s, R, T, TGT, TMASK) + losses.normal_loss(s, R, T, TGT, TMASK)
    f = jax.jit(f)
    batched = np.asarray(jax.jit(jax.vmap(f))(srcs))
    np.testing.assert_allclose(batched, [float(f(s)) for s in srcs], rtol=1e-5)


# ------------------------------------------------------------------ stretch


def _identity_unstretch(pred, k):
    return pred


def test_stretch_factors_triggers():
    ks, on = losses.stretch_factors(jnp.full((8, 16), 4.0))  # ln 4 = 1.39 > 0.9: large
    np.testing.assert_allclose(np.asarray(ks), [0.8, 0.64], rtol=1e-6)
    assert bool(on)
    ks, on = losses.stretch_factors(jnp.full((8, 16), 1.05))  # ln 1.05 < 0.1: small
    np.testing.assert_allclose(np.asarray(ks), [1.25, 1.5625], rtol=1e-6)
    assert bool(on)
    assert not bool(losses.stretch_factors(jnp.full((8, 16), 1.8))[1])  # medium
    assert not bool(losses.stretch_factors(jnp.zeros((8, 16)))[1])  # no valid pixel
    assert bool(losses.stretch_factors(jnp.full((8, 16), 2.6), trigger="mean")[1])
    assert not bool(losses.stretch_factors(jnp.full((8, 16), 2.4), trigger="mean")[1])


def test_stretch_loss_rmse_and_vmap_mixed_activity(maybe_jit):
    d = jnp.asarray(RNG.uniform(1, 3, (8, 16)), jnp.float32)
    preds = jnp.stack([d + 0.1, d - 0.3])
    f = maybe_jit(
        lambda d, p, a: losses.stretch_loss(
            d, p, jnp.asarray([0.8, 0.64]), active=a, unstretch=_identity_unstretch
        )
    )
    np.testing.assert_allclose(float(f(d, preds, True)), 0.2, rtol=1e-5)  # mean(0.1, 0.3)
    out = jax.vmap(f)(jnp.stack([d, d]), jnp.stack([preds, preds]), jnp.asarray([True, False]))
    np.testing.assert_allclose(np.asarray(out), [0.2, 0.0], rtol=1e-5)
    g = jax.grad(lambda d: f(d, preds, False))(d)
    assert np.all(np.asarray(g) == 0)


def test_stretch_loss_default_unstretch_is_exact_for_a_consistent_prediction():
    from jpanocal import demo, stretch

    d = demo.box_room_depth(32, 64)
    preds = jnp.stack([stretch.stretch_depth(d, k) for k in (1.25, 1.5625)])
    val = losses.stretch_loss(d, preds, jnp.asarray([1.25, 1.5625]))
    assert 0 <= float(val) < 0.1  # resampling error only, small next to depths of 1–3 m
    val_wrong = losses.stretch_loss(d, preds * 1.5, jnp.asarray([1.25, 1.5625]))
    assert float(val_wrong) > 3 * float(val)


def test_stretch_loss_empty_mask():
    d = jnp.ones((8, 16))
    val, g = jax.value_and_grad(
        lambda d: losses.stretch_loss(
            d,
            jnp.stack([d * 2]),
            jnp.asarray([0.8]),
            mask=jnp.zeros((8, 16), bool),
            unstretch=_identity_unstretch,
        )
    )(d)
    assert float(val) == 0 and np.all(np.asarray(g) == 0)


# ------------------------------------------------------------------ baselines


D = jnp.asarray(RNG.uniform(1, 3, (8, 16)), jnp.float32)


def test_flip_loss():
    assert float(losses.flip_loss(D, jnp.flip(D, axis=1))) == 0.0
    np.testing.assert_allclose(
        float(losses.flip_loss(D, jnp.flip(D, axis=1) + 0.5)), 0.5, rtol=1e-5
    )


def test_random_patch_mask():
    m = np.asarray(losses.random_patch_mask(jax.random.key(0), 32, 64))
    assert m.shape == (32, 64) and m.dtype == bool
    np.testing.assert_allclose(1 - m.mean(), 3 / 32)
    assert not np.array_equal(m, np.asarray(losses.random_patch_mask(jax.random.key(1), 32, 64)))


def test_mask_loss_ignores_dropped_patches():
    mask = losses.random_patch_mask(jax.random.key(0), 8, 16)
    other = jnp.where(mask, D + 0.2, 100.0)
    np.testing.assert_allclose(float(losses.mask_loss(D, other, mask)), 0.2, rtol=1e-5)


def test_pseudo_label_loss():
    shifts = jnp.asarray([0, 4, 8, 12])
    rolled = jnp.stack([jnp.roll(D, s, axis=1) for s in (0, 4, 8, 12)])
    assert float(losses.pseudo_label_loss(D, rolled, shifts)) < 1e-6
    g = jax.grad(lambda p: losses.pseudo_label_loss(D, p, shifts))(rolled + 1.0)
    assert np.all(np.asarray(g) == 0)  # the pseudo label is a constant
    np.testing.assert_allclose(
        float(losses.pseudo_label_loss(D, rolled + 0.3, shifts)), 0.3, rtol=1e-4
    )


def test_photometric_loss():
    img = jnp.asarray(RNG.uniform(0, 1, (8, 16, 3)), jnp.float32)
    np.testing.assert_allclose(
        float(losses.photometric_loss(img, img + 0.1, jnp.ones((8, 16), bool))), 0.1, rtol=1e-4
    )


@pytest.mark.parametrize(
    "fn",
    [
        lambda d: losses.flip_loss(d, d * 2, mask=jnp.zeros((8, 16), bool)),
        lambda d: losses.mask_loss(d, d * 2, jnp.zeros((8, 16), bool)),
        lambda d: losses.pseudo_label_loss(
            d, jnp.stack([d * 2] * 4), jnp.arange(4), mask=jnp.zeros((8, 16), bool)
        ),
        lambda d: losses.photometric_loss(
            jnp.stack([d] * 3, -1), jnp.stack([d * 2] * 3, -1), jnp.zeros((8, 16), bool)
        ),
        lambda d: losses.flip_loss(d, jnp.flip(d, axis=1)),  # exact match: sqrt(0)
    ],
    ids=["flip", "mask", "pseudo", "photo", "flip-exact"],
)
def test_baselines_empty_mask_zero_with_zero_grad(fn):
    val, g = jax.value_and_grad(fn)(D)
    assert float(val) == 0.0 and np.all(np.asarray(g) == 0)


def test_bad_input():
    with pytest.raises(ValueError, match=r"tgt_mask of shape"):
        losses.chamfer_loss(SRC, R, T, TGT, TMASK[:5])
    with pytest.raises(ValueError, match="dtype bool"):
        losses.chamfer_loss(SRC, R, T, TGT, TMASK.astype(np.float32))
    with pytest.raises(ValueError, match=r"R of shape \(3, 3\)"):
        losses.chamfer_loss(SRC, R[:2], T, TGT, TMASK)
    with pytest.raises(ValueError, match="direction"):
        losses.chamfer_loss(SRC, R, T, TGT, TMASK, direction="both")
    with pytest.raises(ValueError, match=r"stretched_predictions of shape \(K, 8, 16\)"):
        losses.stretch_loss(D, D, jnp.ones(1))
    with pytest.raises(ValueError, match="shifts"):
        losses.pseudo_label_loss(D, jnp.stack([D] * 4), jnp.arange(4.0))


def test_normal_loss_gradient_finite_on_a_collapsed_prediction():
    """A network that has collapsed to (almost) zero depth: one valid pixel, every other
    point at the origin and masked. Under jit the gradient must stay finite: the lone
    point's covariance is zero, and the eigenvector JVP used to return NaN there
    (calibration skipped such steps as non-finite)."""
    from jpanocal import equirect

    depth = np.zeros((16, 32), np.float32)
    depth[8, 5] = 0.004
    mask = jnp.asarray(depth.reshape(-1) > 0)

    def loss(d):
        pts = equirect.backproject(d).reshape(-1, 3)
        return losses.normal_loss(pts, R, T, pts + 0.01, mask, src_mask=mask)

    value, g = jax.jit(jax.value_and_grad(loss))(jnp.asarray(depth))
    assert np.isfinite(float(value)) and np.isfinite(np.asarray(g)).all()
