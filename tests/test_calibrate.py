"""Calibration: one step of every method, vmap == loop, online/offline, NaN skip, resume."""

from __future__ import annotations

import _standins
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal.calibrate.network import cached_predict
from jpanocal.data import synthetic

H, W = 32, 64


# One configuration for every test on the real UNet, so the suite compiles its
# step once (make_step results are cached per (model, config)); test_cli.py uses the
# same one through the CLI flags.
# The network is the bundled model and the learning rate the paper's (1e-4); the
# reason is in _standins.pretrained_model_and_variables.
CFG = C.CalibConfig(
    method="ours", split=0.5, aug=C.AugConfig(n_aug=2), optim=C.OptimConfig(lr=1e-4, batch_size=2)
)


@pytest.fixture(scope="module")
def net():
    return _standins.pretrained_model_and_variables()


@pytest.fixture(scope="module")
def mini():
    """The cheap-to-compile BN network and a 16×32 room for the every-method test."""
    model = _standins.mini_model()
    variables = dict(model.init(jax.random.key(0), jnp.zeros((1, 16, 32, 3)), train=False))
    mk = lambda d, n, seed: synthetic.make_panoramas(
        d, n_rooms=1, cameras_per_room=n, h=16, w=32, seed=seed, samples=1
    )
    return model, variables, mk("large", 4, 0), mk("source", 2, 1)


@pytest.fixture(scope="module")
def room():
    return synthetic.make_panoramas("large", n_rooms=1, cameras_per_room=4, h=H, w=W, seed=0)


@pytest.fixture(scope="module")
def source():
    return synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=2, h=H, w=W, seed=1)


def _copy(tree):
    return jax.tree_util.tree_map(lambda x: np.array(x, copy=True), tree)


def _flat(tree):
    return {
        jax.tree_util.keystr(p): np.asarray(x)
        for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]
    }


def _is_bn_affine(path: str, variables) -> bool:
    # A parameter is BN affine iff its module also owns running statistics.
    module = path.rsplit("[", 1)[0]
    stats = _flat(variables.get("batch_stats", {}))
    return path.endswith(("['scale']", "['bias']")) and any(
        k.startswith(module + "[") for k in stats
    )


def _batch(method, room, source):
    m = C.get_method(method)
    return C.make_batch(
        room,
        [0, 1, 2],
        4,
        aug=[False, True, False] if m.augment else None,
        source=source if m.source else None,
        source_indices=[0, 1, 0],
    )


CORE = [m for m in C.METHODS if not m.endswith("-only")]


@pytest.mark.parametrize("method", CORE)
def test_one_step_changes_only_intended_parameters(method, mini):
    model, variables, room, source = mini
    config = C.CalibConfig(method=method, optim=C.OptimConfig(lr=1e-3))
    state = C.init_state(variables, config)
    before = _copy({"params": state.params, "batch_stats": state.batch_stats})
    step = C.make_step(model, config)
    state, metrics = step(state, _batch(method, room, source), jax.random.key(0))
    assert np.isfinite(float(metrics["loss"]))
    assert bool(metrics["finite"]) and int(state.skipped) == 0 and int(state.step) == 1
    p0, p1 = _flat(before["params"]), _flat(state.params)
    s0, s1 = _flat(before["batch_stats"]), _flat(state.batch_stats)
    changed = {k for k in p0 if not np.array_equal(p0[k], p1[k])}
    stats_changed = {k for k in s0 if not np.array_equal(s0[k], s1[k])}
    trains = C.get_method(method).trains
    if trains == "bn-stats":
        assert not changed and stats_changed == set(s0)
    elif trains == "none":  # no adaptation: nothing moves
        assert not changed and not stats_changed
    else:
        assert not stats_changed, "running statistics must stay frozen (BN in inference mode)"
        assert changed, "a step with a finite loss must move some parameter"
        if trains == "bn-affine":
            assert all(_is_bn_affine(k, variables) for k in changed), changed
        else:
            assert any(not _is_bn_affine(k, variables) for k in changed)


def test_trainable_labels_select_bn_affine():
    params = {"conv": {"kernel": 1, "bias": 2}, "bn": {"scale": 3, "bias": 4}, "up": {"kernel": 5}}
    labels = C.trainable_labels(params, "bn-affine")
    assert labels == {
        "conv": {"kernel": "freeze", "bias": "freeze"},
        "bn": {"scale": "train", "bias": "train"},
        "up": {"kernel": "freeze"},
    }
    assert set(jax.tree_util.tree_leaves(C.trainable_labels(params, "all"))) == {"train"}
    assert set(jax.tree_util.tree_leaves(C.trainable_labels(params, "bn-stats"))) == {"freeze"}
    with pytest.raises(ValueError, match="expected trains"):
        C.trainable_labels(params, "some")


def test_optimizer_is_coupled_l2_adam():
    # torch Adam(weight_decay=wd): g ← g + wd·θ, then Adam. First Adam step is −lr·sign(g).
    config = C.CalibConfig(optim=C.OptimConfig(lr=0.1, weight_decay=0.5))
    tx = C.make_optimizer(config)
    params = {"conv": {"kernel": jnp.asarray([1.0, -2.0])}}
    grads = {"conv": {"kernel": jnp.asarray([-0.4, 0.3])}}
    upd, _ = tx.update(grads, tx.init(params), params)
    g = np.asarray([-0.4 + 0.5, 0.3 - 1.0])
    # rtol: β2 = 0.999 is not exact in float32, so Adam's bias correction 1 − β2 is off by
    # 1.3e-5 relative, 6.4e-6 after the square root (measured 6.7e-6).
    np.testing.assert_allclose(np.asarray(upd["conv"]["kernel"]), -0.1 * np.sign(g), rtol=1e-5)
    assert (
        C.OptimConfig().learning_rate == 1e-5
        and C.OptimConfig(lr_preset="paper").learning_rate == 1e-4
    )


def test_weight_presets():
    assert [C.LossConfig().weight(t) for t in ("stretch", "chamfer", "normal")] == [1, 2, 2]
    assert [C.LossConfig(weights="paper").weight(t) for t in ("stretch", "chamfer", "normal")] == [
        1,
        1,
        1,
    ]
    with pytest.raises(ValueError, match="expected weights"):
        C.LossConfig(weights="x").weight("stretch")
    with pytest.raises(ValueError, match="unknown method"):
        C.get_method("nope")


@pytest.fixture(scope="module")
def terms(net, room, source):
    model, variables = net
    state = C.init_state(variables, CFG)
    batch = jax.tree_util.tree_map(jnp.asarray, C.make_batch(room, [0, 1], 2))
    fn = jax.jit(lambda p, s, b, k: C.batch_terms(model, CFG, p, s, b, k)[0])
    return fn(state.params, state, batch, jax.random.key(3))


def test_vmapped_panorama_loss_equals_python_loop(terms):
    # Jitted only: the loss runs jitted inside every step, and eagerly (op by op, under
    # vmap) it took 18 s of the suite's budget; the losses' own tests cover eager mode.
    one = jax.jit(lambda t: C.panorama_loss(t, CFG.loss))
    per, values = jax.vmap(one)(terms)
    assert set(values) == {"stretch", "chamfer", "normal"} and per.shape == (2,)
    # Tolerances: the vmapped and per-panorama programs fuse and reduce in different
    # orders (measured ≤ 2e-7 relative on this CPU; 1e-5 leaves room for others).
    for i in range(2):
        ti = jax.tree_util.tree_map(lambda x, i=i: x[i], terms)
        li, vi = one(ti)
        np.testing.assert_allclose(float(per[i]), float(li), rtol=1e-5, atol=1e-6)
        for k in values:
            np.testing.assert_allclose(float(values[k][i]), float(vi[k]), rtol=1e-5, atol=1e-6)
    # The weighted sum uses the code's (1, 2, 2).
    expect = values["stretch"] + 2 * values["chamfer"] + 2 * values["normal"]
    np.testing.assert_allclose(np.asarray(per), np.asarray(expect), rtol=1e-5)
    assert np.all(np.asarray(values["chamfer"]) > 0) and np.all(np.asarray(values["normal"]) > 0)


def test_rmse_terms_guard_empty_mask(maybe_jit):
    # The RMSE terms (gt, t2net, crdoco, feature) share one loss: 0 with a 0 gradient
    # on an empty mask, a finite gradient at zero error.
    rmse = lambda a, b, m: C.TERMS["gt"].loss({"a": a, "b": b, "mask": m}, CFG.loss)["gt"]
    a = jnp.ones((4, 8))
    f = maybe_jit(lambda a: rmse(a, jnp.zeros((4, 8)), jnp.zeros((4, 8), bool)))
    assert float(f(a)) == 0.0
    g = jax.grad(f)(a)
    assert np.all(np.asarray(g) == 0)
    # Zero error everywhere: finite (zero) gradient instead of sqrt'(0) = inf.
    g = jax.grad(lambda a: rmse(a, a * 0 + 1.0, jnp.ones((4, 8), bool)))(a)
    assert np.all(np.isfinite(np.asarray(g)))
    # rmse of (1 - 0) over half the pixels, the other half's error of 3 masked out.
    b = jnp.zeros((4, 8)).at[:, 4:].set(-2.0)
    m = jnp.zeros((4, 8), bool).at[:, :4].set(True)
    np.testing.assert_allclose(float(rmse(a, b, m)), 1.0, rtol=1e-6)


def test_adain_matches_style_statistics(maybe_jit):
    rng = np.random.default_rng(0)
    content = jnp.asarray(rng.uniform(0.2, 0.8, (H, W, 3)), jnp.float32)
    style = jnp.asarray(0.5 + 0.05 * rng.standard_normal((H, W, 3)), jnp.float32)
    out = np.asarray(maybe_jit(C.adain)(content, style), np.float64)
    # The mean is float32 rounding over 2048 pixels (measured 2e-8); the std is shrunk by
    # the eps = 1e-5 added to the content's std (~0.17): 5.8e-5 relative, measured.
    np.testing.assert_allclose(
        out.mean((0, 1)), np.asarray(style, np.float64).mean((0, 1)), atol=1e-6
    )
    np.testing.assert_allclose(
        out.std((0, 1)), np.asarray(style, np.float64).std((0, 1)), rtol=2e-4
    )


def test_nan_batch_is_skipped(net, room):
    model, variables = net
    state = C.init_state(variables, CFG)
    before = _copy(state.params)
    batch = C.make_batch(room, [0, 1], 2)
    batch["image"][1, 3, 5, 0] = np.nan
    step = C.cached_step(model, CFG)
    state, metrics = step(state, batch, jax.random.key(0))
    assert not bool(metrics["finite"]) and int(state.skipped) == 1 and int(state.step) == 1
    for k, v in _flat(before).items():
        np.testing.assert_array_equal(v, _flat(state.params)[k])
    # The next, clean batch is applied again.
    state, metrics = step(state, C.make_batch(room, [0, 1], 2), jax.random.key(1))
    assert bool(metrics["finite"]) and int(state.skipped) == 1


def test_collapse_warning_rule():
    h = lambda *cov: [{"step": i, "coverage": c} for i, c in enumerate(cov)]
    assert C.collapse_warning([]) is None and C.collapse_warning(h(0.9)) is None
    assert C.collapse_warning(h(1.0, 0.9, 0.51)) is None  # above half the first step's
    msg = C.collapse_warning(h(1.0, 0.9, 0.4))
    assert msg.startswith("step 2:") and "40%" in msg and "100%" in msg
    assert C.collapse_warning(h(0.0, 0.0)) is None  # nothing valid to begin with
    assert C.collapse_warning([{"step": 0, "loss": 1.0}] * 3) is None  # no coverage metric


def test_divergence_guard_reverts_a_collapse(mini, room, caplog):
    """A learning rate far too high drives the network to 0 depth while its loss falls
    (issue 18, case 9; before the guard, the coverage of these four steps measured
    1, 1, 0, 0). The guard reverts each collapsing update, and the run says so once."""
    model, variables, _, _ = mini  # the cheap network; the 32×64 room (calibrate's size rule)
    cfg = C.CalibConfig(method="ours-no-aug", optim=C.OptimConfig(lr=1.0, batch_size=2))
    with caplog.at_level("WARNING", logger="jpanocal.calibrate"):
        res = C.calibrate_online(
            model, variables, room * 2, cfg, key=jax.random.key(0), progress=False
        )
    accepted = [h["accepted"] for h in res.history]
    assert res.reverted == accepted.count(0.0) >= 1 and res.skipped == 0, accepted
    # The reverted updates were the collapsing ones, and the network never collapsed.
    assert all(h["coverage_after"] < 0.5 for h in res.history if not h["accepted"])
    assert all(h["coverage"] > 0.9 for h in res.history)
    images = jnp.asarray(np.stack([p.image for p in room]))
    assert np.mean(np.asarray(model.apply(res.variables, images, train=False)) > 0) > 0.9
    warned = [r for r in caplog.records if "reverted by the divergence guard" in r.getMessage()]
    assert len(warned) == 1, [r.getMessage() for r in caplog.records]


@pytest.mark.parametrize("lr", [float("nan"), 1.0], ids=["nan", "collapse"])
def test_divergence_guard_keeps_the_state_of_a_bad_update(mini, room, lr):
    """lr NaN: finite gradients, NaN parameters. lr 1.0: finite parameters that stop
    predicting depth (the online run above, step by step). A bad update is reverted (the
    parameters and the optimiser state stay as they were) and counted; the step counter
    still advances."""
    model, variables, _, _ = mini
    cfg = C.CalibConfig(method="ours-no-aug", optim=C.OptimConfig(lr=lr, batch_size=2))
    step = C.cached_step(model, cfg)  # the online test's compiled step (same config)
    state = C.init_state(variables, cfg)
    stream, key, reverted = room * 2, jax.random.key(0), 0
    for s in range(len(stream) // 2):
        before = _flat(_copy({"params": state.params, "opt": state.opt_state}))
        batch = C.make_batch(stream, [2 * s, 2 * s + 1], 2)
        state, m = step(state, batch, jax.random.fold_in(key, s))
        assert bool(m["finite"]) and int(state.skipped) == 0 and int(state.step) == s + 1
        if bool(m["accepted"]):
            continue
        reverted += 1
        assert bool(m["params_finite"]) == (lr == 1.0) and float(m["coverage_after"]) < 0.5
        after = _flat({"params": state.params, "opt": state.opt_state})
        for k, v in before.items():
            np.testing.assert_array_equal(v, after[k], err_msg=k)
    assert reverted == int(state.reverted) >= 1
    if lr != lr:  # NaN: every update is bad
        assert reverted == len(stream) // 2


def test_split_rooms_per_room():
    from jpanocal.data.io import Panorama as P

    pans = [P(None, None, f"r{i % 3}", i, {}) for i in range(30)]
    train, test = C.split_rooms(pans, 0.2, seed=0)
    assert sorted(train + test) == list(range(30))
    assert [sum(pans[i].room == f"r{r}" for i in train) for r in range(3)] == [2, 2, 2]
    assert [sum(pans[i].room == f"r{r}" for i in test) for r in range(3)] == [8, 8, 8]
    assert C.split_rooms(pans, 0.2, seed=0) == (train, test)
    with pytest.raises(ValueError, match="split fraction"):
        C.split_rooms(pans, 1.5)


def test_offline_schedule_is_a_pure_function_of_the_seed():
    key = jax.random.key(5)
    a = C.offline_schedule([0, 3], 2, 4, 2, key=key)
    assert a == C.offline_schedule([0, 3], 2, 4, 2, key=key)
    assert a != C.offline_schedule([0, 3], 2, 4, 2, key=jax.random.key(6))
    per_epoch = [sorted(zip(i, g, strict=True)) for i, g, e in a if e == 0]
    flat = sorted(x for chunk in per_epoch for x in chunk)
    assert flat == sorted([(0, False), (0, True), (0, True), (3, False), (3, True), (3, True)])
    assert {e for _, _, e in a} == {0, 1}


def test_skip_bad_filters_and_reports(room, caplog):
    bad = room[1]._replace(image=np.full((H, W, 3), np.nan, np.float32))
    odd = room[2]._replace(image=np.zeros((H, W + 8, 3), np.float32))
    with pytest.raises(ValueError, match="panorama 1: image holds NaN"):
        C.filter_panoramas([room[0], bad], skip_bad=False)
    kept = C.filter_panoramas([room[0], bad, odd, room[3]], skip_bad=True)
    assert (
        len(kept) == 2
        and "skipping panorama 1" in caplog.text
        and "skipping panorama 2" in caplog.text
    )


def _fixed_loss(model, variables, batch, cfg=CFG):
    # The step reports the loss at the parameters it starts from: evaluate with it,
    # averaged over 6 fixed keys (each draws the Chamfer/normal poses, a noisy loss).
    step = C.cached_step(model, cfg)
    losses = [
        float(step(C.init_state(variables, cfg), batch, jax.random.key(100 + k))[1]["loss"])
        for k in range(6)
    ]
    return float(np.mean(losses))


# The loop's descent test runs the original's objective. The default ``ours`` re-levels
# the network after every step (calibrate/level.py), which is not a descent step on the
# raw loss: the Chamfer and normal values grow with the depth level that the re-level
# restores (measured with the default: 0.630 → 0.742 over these 12 steps, while the
# level stayed the reference's). Its own guarantees are in test_calibrate_level.py.
CFG_ORIGINAL = CFG.replace(method="ours-original")


def test_online_lowers_the_loss(net, room):
    model, variables = net
    # Six passes over the room: 12 steps of 2 (a 15 % drop with training key 0; 5–25 %
    # with keys 0–5).
    stream = room * 6
    res = C.calibrate_online(
        model, variables, stream, CFG_ORIGINAL, key=jax.random.key(0), progress=False
    )
    assert res.steps == 12 and res.skipped == 0 and len(res.online) == len(stream)
    assert all("mae" in r for r in res.online) and all("mae" in r for r in res.after)
    batch = C.make_batch(room, [0, 1], 2)
    before = _fixed_loss(model, variables, batch, CFG_ORIGINAL)
    after = _fixed_loss(model, res.variables, batch, CFG_ORIGINAL)
    assert after < before, (before, after)
    # Not by collapsing: a network that predicts 0 everywhere has an empty mask and a
    # zero loss (from a random initialisation at lr 3e-3, training key 2 did this).
    # The loop's own jitted predictor (compiled by the run for batches of 2); an eager
    # model.apply here cost 8 s of op-by-op compilation.
    depth = np.asarray(cached_predict(model)(res.variables, jnp.asarray(batch["image"])))
    assert np.mean(depth > 0) > 0.9
    # The step's coverage diagnostic says the same about every step's batch.
    assert all(0.9 < h["coverage"] <= 1.0 for h in res.history), [
        h["coverage"] for h in res.history
    ]


def test_offline_lowers_the_loss_and_resume_matches(net, room, tmp_path):
    model, variables = net
    key = jax.random.key(0)
    pans = room * 2  # 8 panoramas of one room
    full = C.calibrate_offline(model, variables, pans, CFG, key=key, progress=False)
    # 4 of 8 panoramas train, each with 2 augmented copies: 12 entries, 6 steps of 2.
    assert full.steps == 6 and len(full.train_indices) == 4 and len(full.eval_indices) == 4
    assert len(full.after) == 4 and full.skipped == 0
    batch = C.make_batch(room, [0, 1], 2)
    assert _fixed_loss(model, full.variables, batch) < _fixed_loss(model, variables, batch)
    # Interrupted after 3 of 6 steps, then resumed from the orbax checkpoint.
    ck = tmp_path / "ck"
    kw = dict(key=key, progress=False, checkpoint_dir=ck, checkpoint_every=1)
    part = C.calibrate_offline(model, variables, pans, CFG, stop_after=3, **kw)
    assert part.steps == 3 and (ck / "step_3").exists()
    resumed = C.calibrate_offline(model, variables, pans, CFG, resume=True, **kw)
    # The history of the 3 steps before the interruption comes back with the state.
    assert resumed.steps == 6 and resumed.history == full.history
    for k_, v in _flat(full.variables).items():
        np.testing.assert_array_equal(v, _flat(resumed.variables)[k_])


def test_sharded_prediction_equals_unsharded(net, room):
    model, variables = net
    assert len(jax.devices()) == 2, "tests/conftest.py forces two host devices"
    images = np.stack([p.image for p in room[:3]])  # 3 images: padding is exercised
    sharded = C.predict_sharded(model, variables, images, batch_size=2)
    single = C.predict_sharded(model, variables, images, batch_size=2, devices=jax.devices()[:1])
    assert sharded.shape == (3, H, W)
    # Different compiled programs (shardings, batch 2 chunks vs one batch of 3): the
    # convolutions may sum in another order (measured ≤ 7e-7 on depths ≤ 1.6 m).
    np.testing.assert_allclose(sharded, single, rtol=1e-5, atol=1e-5)
    direct = np.asarray(jax.jit(model.apply)(variables, jnp.asarray(images)))
    np.testing.assert_allclose(sharded, direct, rtol=1e-5, atol=1e-5)


def test_repeated_prediction_reuses_one_compiled_program(mini):
    """``predict_sharded`` called again on the same model (other weights, same shapes)
    reuses one jitted function: one compilation, and the answers are the new weights'."""
    from jpanocal.calibrate import network

    model, variables, room, _ = mini
    images = np.stack([p.image for p in room[:2]])
    devices = tuple(jax.devices())
    fn = network.sharded_apply(model, devices)[0]
    assert network.sharded_apply(model, devices)[0] is fn  # cached per (model, devices)
    a = C.predict_sharded(model, variables, images, batch_size=2)
    compiled = fn._cache_size()  # ≥ 1: other tests of this file may have used it too
    other = jax.tree_util.tree_map(lambda x: x * 1.01, variables)
    b = C.predict_sharded(model, other, images, batch_size=2)
    assert fn._cache_size() == compiled  # the second call traced and compiled nothing
    direct = np.asarray(jax.jit(model.apply)(other, jnp.asarray(images)))
    np.testing.assert_allclose(b, direct, rtol=1e-5, atol=1e-5)
    assert not np.allclose(a, b)


def test_shared_pose_shares_one_view_and_matches_the_separate_losses(mini):
    """``shared_pose``: one warped view for both terms, and the shared search agrees."""
    model, variables, room, _ = mini  # the cheap-to-compile network, 16×32
    cfg = C.CalibConfig(method="ours", loss=C.LossConfig(shared_pose=True))
    state = C.init_state(variables, cfg)
    batch = jax.tree_util.tree_map(jnp.asarray, C.make_batch(room, [0, 1], 2))
    t, _ = C.batch_terms(model, cfg, state.params, state, batch, jax.random.key(3))
    assert "chamfer+normal" in t and "chamfer" not in t and "normal" not in t
    one = jax.jit(lambda t_: C.panorama_loss(t_, cfg.loss))
    total, shared = jax.vmap(one)(t)  # under vmap and jit, as the step runs it
    # The same inputs under the two separate keys take the separate-loss path.
    x = t.pop("chamfer+normal")
    _, separate = jax.vmap(one)({**t, "chamfer": x, "normal": x})
    assert set(shared) == {"stretch", "chamfer", "normal"}
    # The shared search (k = normal_k) and the separate ones may order exactly tied
    # neighbours differently and sum in another order: float32 rounding plus ties.
    for k in ("chamfer", "normal"):
        np.testing.assert_allclose(
            np.asarray(shared[k]), np.asarray(separate[k]), rtol=1e-5, atol=1e-7
        )
        assert np.all(np.asarray(shared[k]) > 0)
    expect = shared["stretch"] + 2 * shared["chamfer"] + 2 * shared["normal"]
    np.testing.assert_allclose(np.asarray(total), np.asarray(expect), rtol=1e-5)
    # (The jitted step around batch_loss is the parity step's; not compiled again here.)


def test_resolve_stretch_thresholds():
    assert C.resolve_stretch_thresholds("code") == (0.1, 0.9)
    assert C.resolve_stretch_thresholds("0.2,0.7") == (0.2, 0.7)
    assert C.resolve_stretch_thresholds((0.2, 0.7)) == (0.2, 0.7)
    meta = {C.SOURCE_THRESHOLDS_KEY: [0.3, 0.6]}
    assert C.resolve_stretch_thresholds("source", meta=meta) == (0.3, 0.6)
    with pytest.raises(ValueError, match="meta key"):
        C.resolve_stretch_thresholds("source", meta={})
    for bad in ("0.9,0.1", "abc", "1,2,3", (0.5, float("nan"))):
        with pytest.raises(ValueError, match="stretch thresholds"):
            C.resolve_stretch_thresholds(bad)


def test_bundled_model_records_source_thresholds():
    """The bundled model ships the thresholds that ``--stretch-thresholds source`` reads."""
    from jpanocal.models import load_pretrained

    _, _, meta = load_pretrained("synthetic-small")
    lo, hi = C.resolve_stretch_thresholds("source", meta=meta)
    # Within the band of the source domain's mean depths (1.3–2.3 m: ln 0.26–0.83) give
    # or take the model's error, and wider than a point.
    assert -0.2 < lo < hi < 1.2 and hi - lo > 0.1


def test_split_rooms_keys_rooms_by_area_and_name():
    """Two areas with the same room name are two rooms (Stanford2D3D reuses names).

    office_1 has 3 panoramas in area_1 and 1 in area_2; fraction 0.5 gives
    max(1, round(1.5)) = 2 training panoramas of 3 in area_1 and the lone one of area_2:
    3 train, 1 held out (from area_1). Keyed by name alone they would be one room of 4:
    round(2.0) = 2 and 2.

    Planted-bug check: dropping the area from the room key in ``calibrate.split_rooms``
    (``f"/{getattr(p, 'room', 0)}"``) makes this 2 train, 2 held out. Verified to fail,
    then to pass once reverted.
    """
    from jpanocal.data.io import Panorama as P

    areas = ["area_1", "area_1", "area_1", "area_2"]
    pans = [P(None, None, "office_1", i, {"area": a}) for i, a in enumerate(areas)]
    for seed in range(3):
        train, test = C.split_rooms(pans, 0.5, seed=seed)
        assert sorted(train + test) == [0, 1, 2, 3]
        assert 3 in train and len(train) == 3
        assert len(test) == 1 and areas[test[0]] == "area_1"
