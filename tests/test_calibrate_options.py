"""The drift options of issue 14 change the gradient as documented, and leave the
original's behaviour unchanged under its defaults.

* ``LossConfig.geometry_grad``: which of the Chamfer/normal terms' two clouds carries
  gradient. The loss is ``L(f(θ), g(θ))`` with ``f`` the prediction on the original view
  and ``g`` the prediction on the warped view, so its total derivative is the sum of the
  two paths: ``∇_both = ∇_original + ∇_warped``, each path alone non-zero.
* the ``anchor`` term (method ``ours-anchored``, weight ``LossConfig.scale_anchor``):
  ``(mean ln D̂ − mean ln D̂_ref)²`` on panoramas where the stretch loss is silent.

The cheap 2-conv BN network (tests/_standins.py) at 16×32, so each variant compiles in
about a second.
"""

from __future__ import annotations

import dataclasses

import _standins
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal import calibrate as C

H, W = 16, 32


@pytest.fixture(scope="module")
def setup():
    model, variables, room = _standins.mini_with_room(H, W)
    batch = jax.tree_util.tree_map(jnp.asarray, C.make_batch(room, [0, 1], 2))
    return model, variables, batch


def _grads(setup, method, **loss):
    model, variables, batch = setup
    cfg = C.CalibConfig(method=method, loss=C.LossConfig(**loss))
    state = C.init_state(variables, cfg)
    fn = jax.jit(
        jax.grad(lambda p: C.batch_loss(model, cfg, p, state, batch, jax.random.key(7))[0])
    )
    return np.concatenate([np.ravel(g) for g in jax.tree_util.tree_leaves(fn(state.params))])


# normal-only: its inputs are the Chamfer term's (one _geometric_inputs), so one method
# exercises both stop-gradients; chamfer-only would repeat the same two paths.
@pytest.mark.parametrize("method", ["normal-only"])
def test_geometry_grad_splits_the_gradient_into_its_two_paths(setup, method):
    both = _grads(setup, method)
    warped = _grads(setup, method, geometry_grad="warped")
    original = _grads(setup, method, geometry_grad="original")
    scale = np.abs(both).max()
    assert scale > 0 and np.abs(warped).max() > 1e-3 * scale
    assert np.abs(original).max() > 1e-3 * scale
    assert not np.allclose(warped, original)
    # Same keys, same poses, same clouds: the two stop-gradients partition the total
    # derivative. (Summation order differs between the three programs: float32 rounding
    # of a sum over 2·16·32 points, of paths that reach up to 9× the total's largest
    # entry and partly cancel in it. Measured 2.9e-7 of that entry, normal-only; was
    # rtol 1e-4, atol 1e-5 of it.)
    np.testing.assert_allclose(warped + original, both, rtol=1e-6, atol=2e-6 * scale)


def test_bad_geometry_grad_is_refused(setup):
    with pytest.raises(ValueError, match="geometry_grad"):
        _grads(setup, "chamfer-only", geometry_grad="neither")


def test_anchor_value_and_gradient_are_analytic():
    loss = C.TERMS["anchor"].loss
    cfg = C.LossConfig(scale_anchor=1.0)
    ref = jnp.asarray(np.random.default_rng(0).uniform(0.5, 4.0, (H, W)), jnp.float32)

    def anchor(c, active=True):
        return loss({"pred": c * ref, "ref": ref, "active": jnp.asarray(active)}, cfg)["anchor"]

    c = 1.3
    # mean ln(c·D) − mean ln D = ln c on every pixel: the anchor is (ln c)², its
    # derivative 2 ln c / c. Each float32 mean of 512 logs (sums ≈ 330) carries ~7e-7 of
    # summation rounding; their difference ln c = 0.26 makes that ~4e-6 relative and the
    # square doubles it. Measured 7.3e-6 (value), 6.5e-6 (gradient), 3.2e-6 (with holes);
    # 4e-5 leaves the usual ~5x margin over that rounding (this test is new with the
    # anchor: 1e-5, first written, left 1.4x).
    np.testing.assert_allclose(float(anchor(c)), np.log(c) ** 2, rtol=4e-5)
    np.testing.assert_allclose(float(jax.grad(anchor)(c)), 2 * np.log(c) / c, rtol=4e-5)
    assert float(anchor(c, active=False)) == 0.0
    assert float(jax.grad(lambda c: anchor(c, active=False))(c)) == 0.0
    assert float(anchor(1.0)) == 0.0
    # Invalid pixels of either map are left out, not blended.
    holes = ref.at[:4].set(0.0)
    v = loss({"pred": c * holes, "ref": ref, "active": jnp.asarray(True)}, cfg)["anchor"]
    np.testing.assert_allclose(float(v), np.log(c) ** 2, rtol=4e-5)  # as above


def test_anchored_method_is_silent_where_stretch_speaks(setup, monkeypatch):
    model, variables, batch = setup
    assert C.get_method("ours-original").terms == ("stretch", "chamfer", "normal")  # parity
    assert C.get_method("ours").terms == C.get_method("ours-original").terms
    assert C.get_method("ours-anchored").terms == ("stretch", "chamfer", "normal", "anchor")
    on = C.LossConfig(scale_anchor=5.0)
    assert on.weight("anchor") == 5.0 and C.LossConfig().weight("anchor") == 10.0
    # The geometric terms play no part in the anchor's gating: a registered stretch +
    # anchor method keeps the compile small (the registry is the only name map).
    monkeypatch.setitem(
        C.METHODS, "stretch+anchor", C.Method("stretch+anchor", ("stretch", "anchor"))
    )
    # With thresholds that call every scene small, the stretch loss fires everywhere
    # and the anchor says nothing; with the trigger silent, the anchor is there.
    for thresholds, silent in (((50.0, 60.0), True), ((-50.0, 50.0), False)):
        loss = dataclasses.replace(on, stretch_thresholds=thresholds)
        cfg = C.CalibConfig(method="stretch+anchor", loss=loss, optim=C.OptimConfig(lr=1e-2))
        state = C.init_state(variables, cfg)
        terms, _ = C.batch_terms(model, cfg, state.params, state, batch, jax.random.key(1))
        assert np.asarray(terms["anchor"]["active"]).tolist() == [not silent] * 2
        if silent:
            one = jax.tree_util.tree_map(lambda x: x[0], terms["anchor"])
            assert float(C.TERMS["anchor"].loss(one, loss)["anchor"]) == 0.0
            continue
        step = C.make_step(model, cfg)
        new, m = step(state, batch, jax.random.key(1))
        # First step: the network still equals its reference, so the anchor is 0 up to
        # the two forward programs' float32 rounding of the mean log (~1e-7, squared).
        assert float(m["anchor"]) < 1e-10
        _, m2 = step(new, batch, jax.random.key(2))
        # After one step at lr 1e-2 the anchor measured 1.1e-5 where it speaks: 1e-8 is
        # far below that and far above the first step's rounding.
        assert float(m2["anchor"]) > 1e-8


# ----------------------------------------------------------------------------
# LossConfig.geometry_scale="frozen" (in the default ours; ours-original is parity)
# ----------------------------------------------------------------------------


def test_freeze_scale_keeps_the_value_and_removes_the_scale_gradient():
    rng = np.random.default_rng(1)
    d = jnp.asarray(rng.uniform(0.5, 4.0, (H, W)), jnp.float32).at[:3].set(0.0)  # holes
    mask = jnp.asarray(rng.random((H, W)) > 0.2)
    for m in (None, mask):
        # exp(sg(l) - l) is exp(0) = 1 exactly: the same numbers, bit for bit.
        np.testing.assert_array_equal(np.asarray(C.freeze_scale(d, mask=m)), np.asarray(d))
    w = jnp.asarray(rng.normal(size=(H, W)), jnp.float32)

    def loss(depth, frozen, m=None):
        x = C.freeze_scale(depth, mask=m) if frozen else depth
        return jnp.sum(w * x**2)  # any loss with a scale component

    ok = np.asarray(d > 0)
    for m, used in ((None, ok), (mask, ok & np.asarray(mask))):
        g_learned = np.asarray(jax.grad(loss)(d, False, m))
        g_frozen = np.asarray(jax.grad(loss)(d, True, m))
        dd = np.asarray(d, np.float64)
        # Along the global scale (the direction D itself: every pixel of the map is
        # scaled, the used ones set the level) the learned gradient pulls, the frozen
        # one does not: Σ D_i ∂L/∂D_i = 0. (float32 sums of ~400 terms of size ~10:
        # measured 1e-4 against a learned component of ~100 and Σ|D g| ~ 4000.)
        along_learned = float(np.sum(dd * g_learned))
        along_frozen = float(np.sum(dd * g_frozen))
        assert abs(along_learned) > 1.0
        assert abs(along_frozen) < 1e-5 * np.sum(np.abs(dd * g_learned))
        # Closed form (NumPy, float64): g' = g − (Σ_j D_j g_j) / (N D_i) on the N used pixels.
        g = 2 * np.asarray(w, np.float64) * dd
        safe = np.where(used, dd, 1.0)
        expect = g - np.where(used, np.sum(dd * g) / (used.sum() * safe), 0.0)
        np.testing.assert_allclose(g_frozen, expect, rtol=1e-4, atol=1e-4 * np.abs(g).max())


def test_ours_pinned_changes_only_the_geometric_gradient(setup):
    # The paper's method (ours, and ours-original, its parity name) is untouched by the
    # field; ours-pinned only fixes it.
    assert C.get_method("ours-original").loss == () == C.get_method("ours").loss
    assert C.LossConfig().geometry_scale is None
    cfg = C.resolve(C.CalibConfig(method="ours-pinned"))
    assert cfg.loss.geometry_scale == "frozen" and cfg.loss.gate == C.LossConfig().gate
    orig = C.resolve(C.CalibConfig(method="ours-original"))
    assert orig.loss == C.LossConfig(
        geometry_scale="learned", level="learned", stretch_trigger="log"
    )
    learned = _grads(setup, "chamfer-only")
    frozen = _grads(setup, "chamfer-only", geometry_scale="frozen")
    assert np.abs(frozen).max() > 1e-3 * np.abs(learned).max()
    assert not np.allclose(frozen, learned, rtol=1e-3, atol=1e-6 * np.abs(learned).max())
    with pytest.raises(ValueError, match="geometry_scale"):
        _grads(setup, "chamfer-only", geometry_scale="half")
    with pytest.raises(ValueError, match="LossConfig fields"):
        C.Method("bad", ("chamfer",), loss=(("no_such_field", 1),))


def test_restore_resets_each_element_to_the_reference_with_its_probability(setup):
    """``OptimConfig.restore`` (stochastic restoration): after an accepted update each
    parameter element takes the reference network's value with probability ``p``; the
    rest keep the update (0, the default, is the original's step: the restoration is
    not traced); 1 keeps the network at the reference; the draws depend on the step
    count."""
    from jpanocal.calibrate import step as S

    model, variables, batch = setup
    key = jax.random.key(3)

    def one_step(p):
        cfg = C.CalibConfig(method="ours-original", optim=C.OptimConfig(lr=1e-2, restore=p))
        state = C.init_state(variables, cfg)
        new, metrics = S.make_step(model, cfg, split=False)(state, batch, key)
        assert bool(metrics["accepted"])
        return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(new.params)])

    ref = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(variables["params"])])
    plain, half = one_step(0.0), one_step(0.5)
    moved = plain != ref
    assert moved.mean() > 0.9  # at lr 1e-2 nearly every element moves
    # p = 0.5: every element is the update's or the reference's, and about half are reset
    # (of the moved ones; n in the hundreds, so ±0.15 is over 3 standard deviations).
    assert np.all((half == plain) | (half == ref))
    frac = np.mean(half[moved] == ref[moved])
    assert abs(frac - 0.5) < 0.15, frac

    # restored() alone: the same masks for the same step, others for the next one, and
    # nothing where the update was rejected.
    tree = {"a": jnp.ones((64, 64)), "b": jnp.ones(256)}
    zeros = jax.tree_util.tree_map(jnp.zeros_like, tree)
    r0 = S.restored(tree, zeros, 0.25, jnp.int32(0))
    again = S.restored(tree, zeros, 0.25, jnp.int32(0))
    r1 = S.restored(tree, zeros, 0.25, jnp.int32(1))
    for k in tree:
        np.testing.assert_array_equal(r0[k], again[k])
        assert abs(float(jnp.mean(r0[k] == 0)) - 0.25) < 0.05
    assert not np.array_equal(r0["a"], r1["a"])
    kept = S.restored(tree, zeros, 0.25, jnp.int32(0), apply_if=False)
    np.testing.assert_array_equal(kept["a"], tree["a"])
    every = S.restored(tree, zeros, 1.0, jnp.int32(5))
    assert all(not np.any(np.asarray(v)) for v in every.values())
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="restore"):
            S.make_step(model, C.CalibConfig(optim=C.OptimConfig(restore=bad)))


def test_room_translation_reaches_the_geometric_terms_poses():
    """``AugConfig(translation="room")``: the Chamfer and normal terms draw their poses
    within ``augment.room_translation`` of each panorama's own prediction; "fixed" keeps
    the paper's range; a bad setting is refused."""
    import _standins

    from jpanocal import augment

    model, variables, room = _standins.mini_with_room(32, 64, cameras=2)
    batch = jax.tree_util.tree_map(jnp.asarray, C.make_batch(room, [0, 1], 2))
    for translation in ("room", "fixed"):
        cfg = C.CalibConfig(
            method="chamfer-only", aug=C.AugConfig(translation=translation, room_fraction=0.05)
        )
        state = C.init_state(variables, cfg)
        terms, pred = C.batch_terms(model, cfg, state.params, state, batch, jax.random.key(1))
        t = np.asarray(terms["chamfer"]["t"])
        if translation == "room":
            cap = np.stack([augment.room_translation(p, (0.5, 0.5, 0.5), 0.05) for p in pred])
            assert np.all(np.abs(t) <= cap + 1e-6) and cap.max() < 0.5
        else:
            assert np.abs(t).max() > 0.1  # the paper's ±0.5 m
    assert C.AugConfig(translation="room", room_fraction=0.05).translation_fraction == 0.05
    assert C.AugConfig(room_fraction=0.05).translation_fraction is None  # "fixed"
    with pytest.raises(ValueError, match="translation"):
        C.AugConfig(translation="far")
    with pytest.raises(ValueError, match="room_fraction"):
        C.AugConfig(room_fraction=0.0)


def test_the_cli_reaches_the_residual_and_hole_fill_options(setup):
    """``--geometry-residual`` and ``--hole-fill`` become ``LossConfig.geometry_residual``
    and ``AugConfig.hole_fill`` (defaults: the original's metric residual and black holes);
    the relative residual changes the geometric gradient (so the flag is not a no-op); a
    residual outside ``GEOMETRY_RESIDUALS`` is refused at parse time."""
    from jpanocal import cli

    def calib(*flags):
        return cli.calibrate_configs(cli.build_parser().parse_args(["calibrate", *flags]))[1]

    default = calib()
    assert default.loss.geometry_residual == "metric" and default.aug.hole_fill == 0
    chosen = calib("--geometry-residual", "relative", "--hole-fill", "16")
    assert chosen.loss.geometry_residual == "relative" and chosen.aug.hole_fill == 16
    assert C.GEOMETRY_RESIDUALS == ("metric", "relative")
    metric = _grads(setup, "chamfer-only")
    relative = _grads(setup, "chamfer-only", geometry_residual="relative")
    assert np.all(np.isfinite(relative)) and np.linalg.norm(relative) > 0
    cos = metric @ relative / (np.linalg.norm(metric) * np.linalg.norm(relative))
    assert cos < 0.999  # a different objective, not the metric one rescaled
    with pytest.raises(SystemExit):
        calib("--geometry-residual", "percent")
