"""Losses: float64 oracles, gates, masks, empty masks (0, zero grad), jit, vmap, errors."""

from __future__ import annotations

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _clouds import moved_pair

import oracles
from jpanocal import losses, poses

RNG = np.random.default_rng(0)
SRC, R, T, TGT, TMASK = moved_pair(RNG)


def _chamfer_oracle(src, tgt, tmask, gate):
    moved = src.astype(np.float64) @ R.T.astype(np.float64) + T
    d, _ = oracles.knn_brute(moved, tgt, 1, tmask)
    d = d[:, 0]
    return d[d < gate].mean() if (d < gate).any() else 0.0


@pytest.mark.parametrize("gate", [0.5, 0.01])
def test_chamfer_matches_oracle(maybe_jit, gate):
    f = maybe_jit(lambda s, q, m: losses.chamfer_loss(s, R, T, q, m, gate=gate))
    # float32 coordinates of ~2 m at residual distances of ~0.05–0.7 m: each squared
    # distance carries ~2e-7 m² of rounding (up to 1e-6 relative and more on the
    # smallest), averaged over the kept points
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


def test_chamfer_symmetric_reverse_term_respects_both_masks(maybe_jit):
    """The reverse (target → source) term searches only the valid source points, and
    only valid target points start a reverse match.

    In the new view, source points a = (0.5, 0, 0) (valid) and b = (0.1, 0, 0)
    (masked out); target points q = (0, 0, 0) (valid) and q2 = (0.5, 0, 0.05) (masked
    out). Forward: a → q, 0.25 (q2 would give 0.0025 but is masked; b starts nothing).
    Reverse: q → a, 0.25 (b would give 0.01 but is masked; q2 starts nothing).
    Loss = 0.25 + 0.25 = 0.5; its gradient in a's source coordinates is
    d(2‖a'‖²)/ds_a = 4 Rᵀ a' with a' = R s_a + t the moved point, and 0 for b.

    Planted-bug check: the reverse term searching all source points (its reference
    mask ``src_mask`` replaced by all-True in ``chamfer_loss``) matches q with b:
    loss 0.26, and b gets a gradient. Verified to fail, then to pass once reverted.
    """
    Rm = np.asarray(poses.rotation_from_ypr(0.7, pitch=0.2, roll=-0.1), np.float64)
    t = np.asarray([0.3, -0.2, 0.1])
    moved = np.asarray([[0.5, 0.0, 0.0], [0.1, 0.0, 0.0]])
    src = ((moved - t) @ Rm).astype(np.float32)  # src @ Rmᵀ + t = moved
    tgt = np.asarray([[0.0, 0.0, 0.0], [0.5, 0.0, 0.05]], np.float32)
    smask = np.asarray([True, False])
    tmask = np.asarray([True, False])
    Rf, tf = Rm.astype(np.float32), t.astype(np.float32)

    def loss(s, direction):
        return losses.chamfer_loss(s, Rf, tf, tgt, tmask, src_mask=smask, direction=direction)

    f = maybe_jit(jax.value_and_grad(lambda s: loss(s, "symmetric")))
    val, g = f(src)
    # float32 rounding of the rotation round trip moves a' by ~1e-7 m: ~4e-7 of 0.5
    np.testing.assert_allclose(float(val), 0.5, rtol=1e-6)
    np.testing.assert_allclose(float(maybe_jit(lambda s: loss(s, "one-way"))(src)), 0.25, rtol=1e-6)
    want = np.zeros((2, 3))
    want[0] = 4 * Rm.T @ moved[0]
    np.testing.assert_allclose(np.asarray(g), want, rtol=1e-6, atol=1e-6)  # as above


def test_normal_loss_matches_oracle():
    moved = SRC.astype(np.float64) @ R.T + T
    n = oracles.pca_normals(moved, 15)
    d, idx = oracles.knn_brute(moved, TGT, 15, TMASK)
    res = np.abs(np.einsum("nd,nkd->nk", n, TGT[idx] - moved[:, None]))
    want = res[d[:, 0] < 0.5].mean()  # mean over kept (p, j); sign of n irrelevant under |.|
    got = jax.jit(lambda s: losses.normal_loss(s, R, T, TGT, TMASK))(SRC)
    # float32 PCA: a normal's error is ~eps·λ_max / (λ1 − λ0), large in the few nearly
    # degenerate neighbourhoods of a random cloud (see test_terms_match_oracle)
    np.testing.assert_allclose(float(got), want, rtol=1e-4)


def test_terms_match_oracle():
    """Per-element Chamfer and point-to-plane residuals and their masks against the
    float64 brute-force oracle (values where kept, 0 elsewhere)."""
    smask = np.arange(300) < 100
    v, m = losses.chamfer_terms(SRC, R, T, TGT, TMASK, src_mask=smask, gate=0.005)
    moved = SRC.astype(np.float64) @ R.T.astype(np.float64) + T
    d = oracles.knn_brute(moved, TGT, 1, TMASK)[0][:, 0]
    keep = smask & (d < 0.005)
    assert 20 < keep.sum() < 80  # some source rows masked, some gated: both matter
    np.testing.assert_array_equal(np.asarray(m), keep)
    # float32 coordinates of ~2 m: each squared distance carries ~2e-7 m² of rounding
    # (measured 1.9e-7), whatever its size
    np.testing.assert_allclose(np.asarray(v), np.where(keep, d, 0.0), rtol=0, atol=1e-6)

    v, m = jax.jit(lambda s: losses.normal_terms(s, R, T, TGT, TMASK, k=5))(SRC)
    n = oracles.pca_normals(moved, 5)
    dk, idx = oracles.knn_brute(moved, TGT, 5, TMASK)
    res = np.abs(np.einsum("nd,nkd->nk", n, TGT[idx] - moved[:, None]))
    keep = (dk[:, 0] < 0.5)[:, None] & np.isfinite(dk)
    assert 0 < keep.mean() < 1
    np.testing.assert_array_equal(np.asarray(m), keep)
    err = np.abs(np.asarray(v) - np.where(keep, res, 0.0))
    # float32 PCA: a normal's direction error is ~eps·λ_max / (λ1 − λ0). Five random
    # neighbours are sometimes nearly degenerate: the worst here has a relative eigengap
    # of 0.4 % and a residual error of 5.5e-5 m (residuals average 0.18 m); typical
    # rows agree to float32 rounding (median 5e-8 m).
    assert err.max() < 1e-4
    assert np.median(err) < 1e-6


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


def test_point_losses_with_nan_points_equal_the_masked_losses():
    """NaN points count as invalid: the value is the float64 oracle's over the finite
    points, the gradients equal those of the same clouds with the NaN rows zeroed and
    masked out (0 on the NaN rows, finite everywhere), and the Chamfer gradient is the
    analytic ``2 Rᵀ (T(p_i) − q_nn(i)) / n_kept`` (``−2 (T(p_i) − q_j) / n_kept``
    summed into each matched target ``q_j``)."""
    src = SRC.copy()
    src[:10] = np.nan
    tgt = TGT.copy()
    tgt[::7] = np.nan
    s_ok = np.isfinite(src).all(1)
    t_ok = np.isfinite(tgt).all(1)

    def both(s, q, sm, tm):
        c = losses.chamfer_loss(s, R, T, q, tm, src_mask=sm)
        return c + losses.normal_loss(s, R, T, q, tm, src_mask=sm), c

    f = jax.jit(jax.value_and_grad(both, argnums=(0, 1), has_aux=True))
    (val, cham), (gs, gq) = f(src, tgt, np.ones(300, bool), TMASK)
    (val2, _), (gs2, gq2) = f(
        np.where(s_ok[:, None], src, 0.0), np.where(t_ok[:, None], tgt, 0.0), s_ok, TMASK & t_ok
    )
    gs, gq = np.asarray(gs), np.asarray(gq)
    assert np.isfinite(gs).all() and np.isfinite(gq).all()
    assert (gs[~s_ok] == 0).all() and (gq[~t_ok] == 0).all()
    # Same float32 programs on the same valid numbers: equal to rounding (the kd-tree
    # and the sums see the valid rows in the same order).
    np.testing.assert_allclose(float(val), float(val2), rtol=1e-6)
    np.testing.assert_allclose(gs, np.asarray(gs2), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(gq, np.asarray(gq2), rtol=1e-6, atol=1e-9)

    moved = src[s_ok].astype(np.float64) @ R.T.astype(np.float64) + T
    ref_mask = TMASK & t_ok
    d, idx = oracles.knn_brute(moved, tgt, 1, ref_mask)
    kept = d[:, 0] < 0.5
    want_c = d[kept, 0].mean()
    n = oracles.pca_normals(moved, 15)
    dk, ik = oracles.knn_brute(moved, tgt, 15, ref_mask)
    res = np.abs(np.einsum("nd,nkd->nk", n, tgt[ik] - moved[:, None]))
    want_n = res[dk[:, 0] < 0.5].mean()
    # float32 distances (as in test_chamfer_matches_oracle) and float32 PCA (as in
    # test_normal_loss_matches_oracle)
    np.testing.assert_allclose(float(cham), want_c, rtol=1e-5)
    np.testing.assert_allclose(float(val), want_c + want_n, rtol=1e-4)

    gc_s, gc_q = jax.jit(
        jax.grad(lambda s, q: losses.chamfer_loss(s, R, T, q, TMASK), argnums=(0, 1))
    )(src, tgt)
    diff = moved - tgt[idx[:, 0]]  # T(p_i) − q_nn(i)
    want_s = np.zeros((300, 3))
    want_s[np.nonzero(s_ok)[0][kept]] = 2 * diff[kept] @ R.astype(np.float64) / kept.sum()
    want_q = np.zeros((300, 3))
    np.add.at(want_q, idx[kept, 0], -2 * diff[kept] / kept.sum())
    # Each difference T(p) − q of ~2 m coordinates carries up to ~2.4e-7 m of float32
    # rounding: ~2e-9 after the factor 2 / n_kept (n_kept ≈ 240), which is the atol;
    # entries are ~4e-4, where that is ~5e-6 relative.
    np.testing.assert_allclose(np.asarray(gc_s), want_s, rtol=1e-5, atol=4e-9)
    np.testing.assert_allclose(np.asarray(gc_q), want_q, rtol=1e-5, atol=4e-9)


def test_vmap_equals_loop():
    srcs = np.stack([SRC, SRC[::-1], SRC * 0.9])
    f = lambda s: losses.chamfer_loss(s, R, T, TGT, TMASK) + losses.normal_loss(s, R, T, TGT, TMASK)
    f = jax.jit(f)
    batched = np.asarray(jax.jit(jax.vmap(f))(srcs))
    # the batched program reorders float32 reductions (PCA sums, means over ~300 points)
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
    # mean(0.1, 0.3); d + 0.1 − d in float32 at d ≤ 3 m is off by up to an ulp of 3
    # (2.4e-7), ~2.4e-6 relative to 0.1
    np.testing.assert_allclose(float(f(d, preds, True)), 0.2, rtol=1e-5)
    out = jax.vmap(f)(jnp.stack([d, d]), jnp.stack([preds, preds]), jnp.asarray([True, False]))
    np.testing.assert_allclose(np.asarray(out), [0.2, 0.0], rtol=1e-5)  # as above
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


def test_stretch_targets_carry_no_gradient(maybe_jit):
    """Only ``depth`` carries gradient; the targets (the frozen reference network's
    predictions, un-stretched) are constants.

    The predictions are made a differentiable function of a parameter θ,
    ``pred_k = θ · b_k``. With the identity un-stretch, ``T_k = θ b_k`` and
    ``L = (1/K) Σ_k sqrt(mean((D − T_k)²))``, so ``∂L/∂D = (1/K) Σ_k (D − T_k) / (N rmse_k)``
    (N pixels) and ``∂L/∂θ`` must be exactly 0; with the default un-stretch
    (``stretch_depth``) too. Per term, ``∂ Σ (D − T_k)² / ∂D = 2 Σ_k (D − T_k)``.

    Planted-bug check: removing ``lax.stop_gradient`` from the targets in
    ``losses.stretch_terms`` gives ∂L/∂θ ≠ 0 (about 2.6 here). Verified to fail, then
    to pass once reverted.
    """
    rng = np.random.default_rng(4)
    d = rng.uniform(1, 3, (8, 16)).astype(np.float32)
    # both targets above D, so the two terms of ∂L/∂D add up rather than cancel
    b = np.stack([d + rng.uniform(0.2, 0.5, d.shape), d + rng.uniform(0.6, 0.9, d.shape)])
    b = b.astype(np.float32)
    ks = jnp.asarray([1.25, 1.5625])

    def loss(d, theta, unstretch):
        return losses.stretch_loss(d, theta * b, ks, unstretch=unstretch)

    grad = maybe_jit(jax.grad(lambda d, th: loss(d, th, _identity_unstretch), argnums=(0, 1)))
    gd, gth = grad(jnp.asarray(d), jnp.float32(1.0))
    assert float(gth) == 0.0
    err = d.astype(np.float64)[None] - b  # D − T_k at θ = 1
    rmse = np.sqrt((err**2).mean(axis=(1, 2)))
    want = (err / (d.size * rmse[:, None, None])).mean(axis=0)
    np.testing.assert_allclose(np.asarray(gd), want, rtol=1e-6)  # measured 1.4e-7

    g_default = maybe_jit(jax.grad(lambda th: loss(jnp.asarray(d), th, None)))(jnp.float32(1.0))
    assert float(g_default) == 0.0

    def terms_sum(d, theta):
        sq, keep = losses.stretch_terms(d, theta * b, ks, unstretch=_identity_unstretch)
        return jnp.sum(jnp.where(keep, sq, 0.0))

    gd, gth = maybe_jit(jax.grad(terms_sum, argnums=(0, 1)))(jnp.asarray(d), jnp.float32(1.0))
    assert float(gth) == 0.0
    np.testing.assert_allclose(np.asarray(gd), 2 * err.sum(axis=0), rtol=1e-6)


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
    # D + 0.5 − D in float32 at D ≤ 3 m: off by up to an ulp of 3.5 (2.4e-7) per pixel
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
    # D + 0.2 − D in float32 at D ≤ 3 m: up to an ulp of 3.2 (2.4e-7), ~1.2e-6 of 0.2
    np.testing.assert_allclose(float(losses.mask_loss(D, other, mask)), 0.2, rtol=1e-5)


def test_pseudo_label_loss():
    shifts = jnp.asarray([0, 4, 8, 12])
    rolled = jnp.stack([jnp.roll(D, s, axis=1) for s in (0, 4, 8, 12)])
    # the label is a float32 mean of 4 copies of D ≤ 3 m: within an ulp or two (≤ 5e-7 m)
    assert float(losses.pseudo_label_loss(D, rolled, shifts)) < 1e-6
    g = jax.grad(lambda p: losses.pseudo_label_loss(D, p, shifts))(rolled + 1.0)
    assert np.all(np.asarray(g) == 0)  # the pseudo label is a constant
    # the label sums 4 copies of D + 0.3 (≤ 13.2 m, ulp 9.5e-7) before dividing by 4:
    # up to ~1e-6 m per pixel, ~4e-6 of 0.3
    np.testing.assert_allclose(
        float(losses.pseudo_label_loss(D, rolled + 0.3, shifts)), 0.3, rtol=1e-4
    )


def test_photometric_loss():
    img = jnp.asarray(RNG.uniform(0, 1, (8, 16, 3)), jnp.float32)
    # img + 0.1 − img in float32 at img < 1.1: up to an ulp of 1.1 (1.2e-7), ~1.2e-6 of 0.1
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


#: The public losses that take the neighbour count ``k``.
K_LOSSES = sorted(
    name for name in losses.__all__ if "k" in inspect.signature(getattr(losses, name)).parameters
)


def test_k_losses_are_the_three_point_to_plane_ones():
    assert K_LOSSES == ["chamfer_and_normal_loss", "normal_loss", "normal_terms"]


@pytest.mark.parametrize("name", K_LOSSES)
@pytest.mark.parametrize("k", [True, False, 0, 2.0])
def test_k_rejects_bools_and_non_ints(name, k):
    # True is an int in Python; as a neighbour count it is a mistake, so every loss
    # that takes k rejects it, as the k-NN search does.
    with pytest.raises(ValueError, match="expected k to be an int"):
        getattr(losses, name)(SRC, R, T, TGT, TMASK, k=k)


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
    # And the values are the analytic ones. The lone point's covariance is zero, so its
    # normal is +z with a zero derivative (normals.py: no normal to differentiate); its
    # one valid neighbour is its own copy q = P + 0.01 (untransformed), P = D·ray, so
    # the loss is |(q − (R P + T))_z| = |P_z + 0.01 − (R P)_z − T_z| and its gradient,
    # at that pixel only, is sign(·) · (ray_z − (R ray)_z).
    ray = oracles.rays(16, 32)[8, 5]
    Rd = np.asarray(R, np.float64)
    s = 0.004 * ray[2] + 0.01 - 0.004 * (Rd @ ray)[2] - float(T[2])
    want = np.zeros((16, 32))
    want[8, 5] = np.sign(s) * (ray[2] - (Rd @ ray)[2])
    # float32 rounding of a handful of operations on numbers ≤ 1
    np.testing.assert_allclose(float(value), abs(s), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g), want, rtol=1e-6, atol=1e-7)


def test_masked_log_mean_matches_numpy_and_ignores_masked_zeros():
    rng = np.random.default_rng(3)
    d = rng.uniform(0.5, 6.0, (8, 16)).astype(np.float32)
    mask = rng.random((8, 16)) > 0.3
    d[~mask] = 0.0  # invalid pixels: no log(0) may reach the value or the gradient
    got = losses.masked_log_mean(d, mask)
    np.testing.assert_allclose(got, np.log(d[mask]).mean(), rtol=1e-6)
    g = jax.grad(lambda x: losses.masked_log_mean(x, mask))(jnp.asarray(d))
    assert np.all(np.isfinite(g)) and np.all(np.asarray(g)[~mask] == 0)
    np.testing.assert_allclose(np.asarray(g)[mask], 1.0 / (mask.sum() * d[mask]), rtol=1e-5)
    assert float(losses.masked_log_mean(d, np.zeros_like(mask))) == 0.0


def test_relative_residuals_match_oracle_and_ignore_a_common_scale():
    """``relative=True`` (``LossConfig.geometry_residual="relative"``): each Chamfer residual
    is divided by the moved point's squared range, each point-to-plane one by its range,
    and the gate bounds the ratio (NumPy oracle). Scaling both clouds and t by s leaves
    both losses unchanged, where the metric ones scale by s² and s: a common shrink
    buys the relative loss nothing."""
    moved = SRC.astype(np.float64) @ R.T + T
    r2 = np.sum(moved**2, axis=1)
    d, idx = oracles.knn_brute(moved, TGT, 15, TMASK)
    rel = d[:, 0] / r2
    keep = rel < 0.05
    got = jax.jit(lambda s: losses.chamfer_loss(s, R, T, TGT, TMASK, gate=0.05, relative=True))(SRC)
    np.testing.assert_allclose(float(got), rel[keep].mean(), rtol=1e-4)
    n = oracles.pca_normals(moved, 15)
    plane = np.abs(np.einsum("nd,nkd->nk", n, TGT[idx] - moved[:, None])) / np.sqrt(r2)[:, None]
    got_n = losses.normal_loss(SRC, R, T, TGT, TMASK, gate=0.05, relative=True)
    np.testing.assert_allclose(float(got_n), plane[keep].mean(), rtol=1e-4)  # as above
    both = losses.chamfer_and_normal_loss(SRC, R, T, TGT, TMASK, gate=0.05, relative=True)
    np.testing.assert_allclose([float(x) for x in both], [float(got), float(got_n)], rtol=1e-5)
    for s in (0.5, 2.0):
        args = (SRC * s, R, T * s, TGT * s, TMASK)
        scaled = losses.chamfer_and_normal_loss(*args, gate=0.05, relative=True)
        np.testing.assert_allclose([float(x) for x in scaled], [float(x) for x in both], rtol=1e-4)
        metric = losses.chamfer_loss(*args, gate=0.5 * s * s)
        assert float(metric) == pytest.approx(
            s * s * float(losses.chamfer_loss(SRC, R, T, TGT, TMASK)), rel=1e-4
        )
