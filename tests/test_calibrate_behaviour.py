"""What calibration does, beyond one step: the direction of the MAE, the stretch term
firing inside a step, panoramas without depth, multi-room offline splits, resume
across an epoch boundary and in online mode.

Public names only (``jpanocal.calibrate.__all__`` and the losses/stretch modules).
The fixtures mirror tests/test_calibrate.py's: the same bundled model and 32×64
``large`` room, and the cheap-to-compile BN network for what needs no UNet.
"""

from __future__ import annotations

import shutil

import _standins
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal import losses, stretch
from jpanocal.data import synthetic

H, W = 32, 64


@pytest.fixture(scope="module")
def net():
    return _standins.pretrained_model_and_variables()


@pytest.fixture(scope="module")
def room():
    return synthetic.make_panoramas("large", n_rooms=1, cameras_per_room=4, h=H, w=W, seed=0)


@pytest.fixture(scope="module")
def mini():
    """The 2-conv BN network (one instance per module, so its steps compile once)."""
    model = _standins.mini_model()
    variables = dict(model.init(jax.random.key(0), jnp.zeros((1, H, W, 3)), train=False))
    return model, variables


def _flat(tree):
    return {
        jax.tree_util.keystr(p): np.asarray(x)
        for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]
    }


def _assert_same(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k, v in fa.items():
        np.testing.assert_array_equal(v, fb[k], err_msg=k)


def _changed(a, b) -> set[str]:
    fa, fb = _flat(a), _flat(b)
    return {k for k in fa if not np.array_equal(fa[k], fb[k])}


def _mae(rows) -> float:
    return float(np.mean([r["mae"] for r in rows]))


# ----------------------------------------------------------------------------- (a)


def test_supervised_calibration_lowers_mae_on_its_room(net, room):
    """The ``gt`` method regresses onto the ground truth: the MAE on the room it trains on
    must fall, and by a lot. The bundled model predicts ~0.95 m in this 32×64 ``large``
    room, whose true mean depth is ~2.9 m (MAE 1.87 m)."""
    model, variables = net
    cfg = C.CalibConfig(method="gt", optim=C.OptimConfig(lr=1e-3, batch_size=2))
    before, before_pred = C.evaluate(model, variables, room, batch_size=2)
    res = C.calibrate_online(model, variables, room * 3, cfg, key=jax.random.key(0), progress=False)
    assert res.steps == 6 and res.skipped == 0
    after = res.after[: len(room)]  # the stream is the room three times over
    # Measured: 1.87 m → 0.96 m (−49 %); every panorama improves. Asserted: −25 % at
    # least overall and −10 % each, far outside the run-to-run noise (the loss is
    # deterministic: no random pose enters the gt term).
    assert _mae(after) < 0.75 * _mae(before), (_mae(before), _mae(after))
    for b, a in zip(before, after, strict=True):
        assert a["mae"] < 0.9 * b["mae"], (b["mae"], a["mae"])
    # The first batch is scored before the first step: the unadapted network's MAE.
    # (Online predictor vs sharded evaluator: two XLA programs, float32 summation order of
    # a mean over 2048 pixels. Measured equal; was rel 1e-5.)
    for o, b in zip(res.online[:2], before[:2], strict=True):
        assert o["mae"] == pytest.approx(b["mae"], rel=1e-6)
    # The online rows keep their prediction's scale (they keep no depth map): against
    # NumPy, on the first batch's predictions (the unadapted network's, as above).
    for o, d, p in zip(res.online[:2], before_pred[:2], room[:2], strict=True):
        g = np.clip(p.depth, 0.1, 10.0)
        ok = np.isfinite(p.depth) & (p.depth > 0) & (d > 0)
        assert ok.sum() > 0.9 * ok.size
        s = np.median(g[ok]) / np.median(d[ok])
        assert o["scale_free_mae"] == pytest.approx(np.abs(g - s * d)[ok].mean(), rel=1e-4)
        assert o["log_depth"] == pytest.approx(np.log(d[ok]).mean(), rel=1e-4, abs=1e-5)
    # and the later ones, the prediction of a network that moved towards the truth: its
    # level rises (1.87 m → 0.96 m MAE above came from predicting nearer than the room).
    assert res.online[-1]["log_depth"] > res.online[0]["log_depth"] + 0.1


# ----------------------------------------------------------------------------- (b)


def _stretch_step(model, variables, batch, thresholds):
    """Two steps of ``stretch-only`` on one batch, without weight decay (so a zero
    gradient leaves the parameters exactly where they are)."""
    cfg = C.CalibConfig(
        method="stretch-only",
        loss=C.LossConfig(stretch_thresholds=thresholds),
        optim=C.OptimConfig(lr=1e-3, weight_decay=0.0),
    )
    step = C.make_step(model, cfg)
    state = C.init_state(variables, cfg)
    start = jax.tree_util.tree_map(np.array, state.params)
    state, m1 = step(state, batch, jax.random.key(0))
    moved = jax.tree_util.tree_map(np.array, state.params)
    # The reference network is still the initial one (it re-syncs per epoch, not per
    # step), so the second step's loss is the same loss at the moved parameters.
    _, m2 = step(state, batch, jax.random.key(1))
    return start, moved, float(m1["stretch"]), float(m2["stretch"])


def _stretch_loss_by_hand(model, variables, images, thresholds):
    """The stretch term of each image, from the public losses/stretch functions."""

    def one(im):
        d = model.apply(variables, im[None], train=False)[0]
        ks, active = losses.stretch_factors(d, thresholds=thresholds)
        st = jnp.stack([stretch.stretch_image(im, k) for k in ks])
        ref = model.apply(variables, st, train=False)
        return losses.stretch_loss(d, ref, ks, active=active)

    one = jax.jit(one)  # one program for both images (eagerly, 3 s of op dispatch)
    return [float(one(im)) for im in images]


def test_stretch_term_fires_and_its_gradient_trains(mini, room):
    """The mini network predicts ~2 m everywhere (mean ln D̂ ≈ 0.7), inside the code's
    (0.1, 0.9) band: the stretch term never fires in the per-method step tests. With the
    thresholds moved (``LossConfig.stretch_thresholds``) between the two panoramas'
    mean ln D̂, one fires as a small scene (k = 1.25, 1.5625), the other as a large one
    (k = 0.8, 0.64), in one batch."""
    model, variables = mini
    batch = C.make_batch(room, [0, 1], 2)
    images = jnp.asarray(batch["image"])
    pred = np.asarray(model.apply(variables, images, train=False))
    stat = [float(np.mean(np.log(d[d > 0]))) for d in pred]
    assert all(0.1 < s < 0.9 for s in stat), stat  # the code's thresholds: silent
    a, b = sorted(stat)
    assert b - a > 1e-3, stat
    between = (a + (b - a) / 4, b - (b - a) / 4)

    # Not firing: zero loss, zero gradient, not a bit of any parameter moves.
    start, moved, l1, l2 = _stretch_step(model, variables, batch, (0.1, 0.9))
    assert l1 == 0.0 and l2 == 0.0 and not _changed(start, moved)

    # Firing, one panorama on each branch.
    kinds = [losses.stretch_factors(jnp.asarray(d), thresholds=between) for d in pred]
    assert all(bool(on) for _, on in kinds)
    assert sorted(float(ks[0]) for ks, _ in kinds) == pytest.approx([0.8, 1.25])
    expect = _stretch_loss_by_hand(model, variables, images, between)
    start, moved, l1, l2 = _stretch_step(model, variables, batch, between)
    # The step's term is the mean over the batch of the per-image stretch loss (the step's
    # batched program vs the per-image by-hand one: float32 summation order over 2048
    # pixels; measured 3.6e-8 relative, was rel 1e-5).
    assert min(expect) > 1e-3
    assert l1 == pytest.approx(float(np.mean(expect)), rel=1e-6)
    # Its gradient moves the parameters, downhill: the same loss is lower after.
    assert _changed(start, moved)
    assert l2 < l1, (l1, l2)


# ----------------------------------------------------------------------------- (c)

# One self-supervised config for (c) and (d): one compiled step for both.
MINI_CFG = C.CalibConfig(
    method="ours", split=0.25, aug=C.AugConfig(n_aug=1), optim=C.OptimConfig(lr=1e-3, batch_size=2)
)


def test_calibration_without_depth(mini, room):
    """Real target data often has no depth: a stream with ``depth=None`` calibrates,
    records no metrics, and trains exactly as the same stream with depth does (the
    self-supervised loss must not read the ground truth)."""
    model, variables = mini
    bare = [p._replace(depth=None) for p in room]
    key = jax.random.key(0)
    res = C.calibrate_online(model, variables, bare, MINI_CFG, key=key, progress=False)
    assert res.steps == 2 and res.skipped == 0
    assert res.online == [{}] * 4 and res.after == [{}] * 4
    assert all(np.isfinite(h["loss"]) and h["loss"] > 0 for h in res.history)
    assert _changed(variables["params"], res.variables["params"])
    with_depth = C.calibrate_online(model, variables, room, MINI_CFG, key=key, progress=False)
    _assert_same(res.variables, with_depth.variables)
    assert all("mae" in r for r in with_depth.after)


# ----------------------------------------------------------------------------- (d)


def test_offline_splits_every_room(mini):
    """Offline over two rooms: each room gives ``round(split · n)`` training cameras and
    the rest are held out and evaluated; no camera crosses between the two sets."""
    model, variables = mini
    pans = synthetic.make_panoramas("large", n_rooms=2, cameras_per_room=4, h=H, w=W, seed=2)
    rooms = sorted({p.room for p in pans})
    assert len(rooms) == 2
    res = C.calibrate_offline(
        model, variables, pans, MINI_CFG, key=jax.random.key(0), progress=False
    )
    train, held = res.train_indices, res.eval_indices
    assert sorted(train + held) == list(range(len(pans)))
    for r in rooms:
        assert sum(pans[i].room == r for i in train) == 1  # 0.25 · 4
        assert sum(pans[i].room == r for i in held) == 3
    # 2 training panoramas × (1 + 1 augmented) = 4 entries: 2 steps of 2.
    assert res.steps == 2 and res.skipped == 0
    assert sorted(train) == sorted(C.split_rooms(pans, MINI_CFG.split, seed=0)[0])
    # ``after`` scores exactly the held-out cameras, in order, each with its room's
    # network (rooms are adapted separately, from the same start).
    assert res.variables is None and set(res.room_variables) == {f"/{r}" for r in rooms}
    assert len(res.after) == len(held) == len(res.after_predictions)
    for i, a in zip(held, res.after, strict=True):
        v = res.room_variables[f"/{pans[i].room}"]
        (row,), _ = C.evaluate(model, v, [pans[i]], batch_size=2)
        assert row["mae"] == pytest.approx(a["mae"], rel=1e-6)  # batch of 1 vs 2: XLA order


def test_offline_rooms_are_adapted_separately(mini):
    """``rooms="separate"`` (the paper's protocol): two rooms calibrated in one call end
    exactly as each calibrated alone, from the same weights and key; ``"pooled"`` trains
    one network on both rooms' training panoramas."""
    model, variables = mini
    pans = synthetic.make_panoramas("large", n_rooms=2, cameras_per_room=4, h=H, w=W, seed=2)
    kw = dict(key=jax.random.key(5), progress=False)
    both = C.calibrate_offline(model, variables, pans, MINI_CFG, **kw)
    for room in sorted({p.room for p in pans}):
        idx = [i for i, p in enumerate(pans) if p.room == room]
        alone = C.calibrate_offline(model, variables, [pans[i] for i in idx], MINI_CFG, **kw)
        _assert_same(both.room_variables[f"/{room}"], alone.variables)
        mine = [j for j, i in enumerate(both.eval_indices) if i in idx]
        assert [both.eval_indices[j] for j in mine] == [idx[i] for i in alone.eval_indices]
        assert [both.after[j] for j in mine] == alone.after
        assert _changed(alone.variables, variables)  # it trained
    pooled = C.calibrate_offline(model, variables, pans, MINI_CFG.replace(rooms="pooled"), **kw)
    assert pooled.room_variables == {} and pooled.variables is not None
    assert pooled.steps == both.steps == 2  # 2 × (1 + 1 augmented) entries, batch 2
    assert sorted(pooled.train_indices) == sorted(both.train_indices)
    assert _changed(pooled.variables, both.room_variables[f"/{pans[0].room}"])


# ----------------------------------------------------------------------------- (e)

# The stretch term reads the frozen reference network, which re-syncs at each epoch
# boundary: a resume that restored or re-synced it wrongly changes the loss from
# there on. The bundled model predicts mean ln D̂ ≈ −0.07 on this room, below the
# code's 0.1: the term fires (a "small" scene) on every panorama.
# The thresholds put every prediction above the "large" one, so that the stretch term (and
# its frozen reference network, which a resume must restore) acts on every step whatever
# the bundled model predicts at 32×64 (the 128×256 model, at a quarter of its native
# size, predicts this room inside the code's (0.1, 0.9) band, where the term is silent).
RESUME_CFG = C.CalibConfig(
    method="stretch-only",
    loss=C.LossConfig(stretch_thresholds=(-5.0, -4.0)),
    split=0.5,
    aug=C.AugConfig(n_aug=1),
    optim=C.OptimConfig(lr=1e-4, batch_size=2, epochs=2),
)


def _same_run(a, b, skip: int):
    """``b`` resumed ``a`` after ``skip`` steps: the same network and the same losses
    (the history of the first ``skip`` steps comes back from the saved state)."""
    _assert_same(a.variables, b.variables)
    assert b.steps == a.steps and [h["step"] for h in b.history] == list(range(a.steps))
    assert skip < a.steps
    for ha, hb in zip(a.history, b.history, strict=True):
        assert ha == hb


def test_offline_resume_across_the_epoch_boundary(net, room, tmp_path):
    model, variables = net
    kw = dict(key=jax.random.key(0), progress=False)
    full = C.calibrate_offline(model, variables, room, RESUME_CFG, **kw)
    # 2 of 4 panoramas train, each with 1 augmented copy: 2 steps per epoch, 2 epochs.
    assert full.steps == 4 and full.skipped == 0
    assert all(h["stretch"] > 0 for h in full.history)  # the reference is in use
    ck = tmp_path / "ck"
    kw.update(checkpoint_dir=ck, checkpoint_every=1)
    part = C.calibrate_offline(model, variables, room, RESUME_CFG, stop_after=3, **kw)
    assert part.steps == 3 and sorted(p.name for p in ck.iterdir()) == [
        "step_1",
        "step_2",
        "step_3",
    ]
    # Mid-epoch 2 (after step 3): the reference saved is the one re-synced at step 2.
    mid = C.calibrate_offline(model, variables, room, RESUME_CFG, resume=True, **kw)
    _same_run(full, mid, 3)
    # At the end of epoch 1 (after step 2): the resumed run re-syncs the reference itself.
    shutil.rmtree(ck / "step_3")
    shutil.rmtree(ck / "step_4")
    end = C.calibrate_offline(model, variables, room, RESUME_CFG, resume=True, **kw)
    _same_run(full, end, 2)
    assert full.after == mid.after == end.after


def test_online_resume(net, room, tmp_path):
    """Online, two passes over a 4-panorama stream (2 steps per pass), interrupted after
    the first step and resumed: it crosses the epoch boundary after the resume."""
    model, variables = net
    kw = dict(key=jax.random.key(0), progress=False)
    full = C.calibrate_online(model, variables, room, RESUME_CFG, **kw)
    assert full.steps == 4 and full.skipped == 0
    kw.update(checkpoint_dir=tmp_path / "ck", checkpoint_every=1)
    part = C.calibrate_online(model, variables, room, RESUME_CFG, stop_after=1, **kw)
    assert part.steps == 1
    resumed = C.calibrate_online(model, variables, room, RESUME_CFG, resume=True, **kw)
    _same_run(full, resumed, 1)
    assert resumed.after == full.after
    # The second batch is scored after the resume, by the same network as uninterrupted;
    # the first batch's scores (by the interrupted run) come back with the saved state.
    assert resumed.online == full.online and all("mae" in r for r in full.online)


def test_offline_resume_of_separate_rooms(net, tmp_path):
    """Two rooms adapted separately, interrupted after one step of each (``stop_after``
    counts per room) with the state saved per room, and resumed: each room ends as
    uninterrupted, history (with its ``room``) and held-out metrics included. Each
    room's last step is saved too, so a finished room is restored, not re-run. (The
    UNet: a saved state records the model's config.)"""
    model, variables = net
    pans = synthetic.make_panoramas("large", n_rooms=2, cameras_per_room=4, h=H, w=W, seed=2)
    kw = dict(key=jax.random.key(5), progress=False)
    full = C.calibrate_offline(model, variables, pans, RESUME_CFG, **kw)
    assert full.steps == 8 and len(full.room_variables) == 2  # 4 per room
    ck = tmp_path / "ck"
    kw.update(checkpoint_dir=ck, checkpoint_every=1, checkpoint_keep=1)
    C.calibrate_offline(model, variables, pans, RESUME_CFG, stop_after=1, **kw)
    rooms = sorted(p.name for p in ck.iterdir())
    assert len(rooms) == 2 and all(
        [s.name for s in (ck / r).iterdir()] == ["step_1"] for r in rooms
    )
    resumed = C.calibrate_offline(model, variables, pans, RESUME_CFG, resume=True, **kw)
    for room, v in full.room_variables.items():
        _assert_same(v, resumed.room_variables[room])
    assert resumed.history == full.history and resumed.after == full.after
    # checkpoint_keep=1: only each room's last state is left.
    assert all([s.name for s in (ck / r).iterdir()] == ["step_4"] for r in rooms)
