"""``LossConfig.level="source"`` (calibrate/level.py) and the drift guard of issue 14.

* ``scale_head`` multiplies every prediction by ``s`` exactly (the head is conv → ReLU);
* one ``relevel`` call restores the reference network's mean ``ln D̂`` on the panoramas
  where the stretch loss is silent, and leaves a batch where it fires everywhere alone;
* the drift guard: on a source-domain room, the default ``ours`` keeps mean ``ln D̂``
  where it was, while the original's objective (``ours-original``, the default before
  issue 14's fix) shrinks it.
"""

from __future__ import annotations

import dataclasses

import _standins
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import augment, stretch, warp
from jpanocal import calibrate as C
from jpanocal.calibrate import step as S
from jpanocal.calibrate.terms import SYNTH_STREAM
from jpanocal.data import synthetic

H, W = 16, 32


@pytest.fixture(scope="module")
def mini():
    return _standins.mini_with_room(H, W)


def _levels(pred):
    return np.array([np.log(d[d > 0]).mean() for d in np.asarray(pred, np.float64)])


def test_scale_head_scales_every_prediction_exactly(mini):
    model, variables, room = mini
    x = jnp.asarray(np.stack([p.image for p in room]))
    assert C.level.head_path(variables["params"]) == "Conv_2"  # the 1×1, one-channel conv
    base = model.apply(variables, x)
    scaled = model.apply({**variables, "params": C.scale_head(variables["params"], 0.7)}, x)
    # relu(0.7 z) = 0.7 relu(z); float32 rounding of one product per pixel.
    np.testing.assert_allclose(np.asarray(scaled), 0.7 * np.asarray(base), rtol=1e-6, atol=1e-7)


def test_head_path_refuses_a_network_without_one_head():
    with pytest.raises(ValueError, match="single output channel"):
        C.level.head_path({"a": {"kernel": jnp.zeros((1, 1, 4, 2))}})


def _state_and_batch(mini, thresholds):
    model, variables, room = mini
    cfg = C.CalibConfig(method="ours-pinned", loss=C.LossConfig(stretch_thresholds=thresholds))
    state = C.init_state(variables, cfg)
    # The network drifted: its head predicts 20 % nearer than the reference.
    state = state._replace(params=C.scale_head(state.params, jnp.float32(0.8)))
    batch = jax.tree_util.tree_map(jnp.asarray, C.make_batch(room, [0, 1], 4))
    return model, cfg, state, batch


def test_relevel_restores_the_reference_level_where_stretch_is_silent(mini):
    # Thresholds wide open: the stretch loss is silent on every panorama.
    model, cfg, state, batch = _state_and_batch(mini, (-50.0, 50.0))
    ref = C.predict_sharded(
        model,
        {"params": state.ref_params, "batch_stats": state.ref_batch_stats},
        batch["image"][:2],
    )
    new, shift = C.make_relevel(model, cfg)(state, batch)
    np.testing.assert_allclose(float(shift), -np.log(0.8), rtol=1e-5)  # ln 1.25
    got = C.predict_sharded(model, C.state_variables(new), batch["image"][:2])
    # Padded rows of the batch (valid False) take no part: the two real panoramas'
    # mean level matches the reference's to float32 rounding of ~512 logs.
    assert abs(_levels(got).mean() - _levels(ref).mean()) < 1e-5


def test_relevel_leaves_the_level_to_the_stretch_loss_where_it_fires(mini):
    # Thresholds (50, 60): every panorama is "small", the stretch loss speaks everywhere.
    model, cfg, state, batch = _state_and_batch(mini, (50.0, 60.0))
    # Copied: the relevel function donates the state's buffers, as the step does.
    before = jax.tree_util.tree_map(np.array, C.state_variables(state))
    new, shift = C.make_relevel(model, cfg)(state, batch)
    assert float(shift) == 0.0
    for a, b in zip(
        jax.tree_util.tree_leaves(before),
        jax.tree_util.tree_leaves(C.state_variables(new)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_level_is_refused(mini):
    model, variables, _ = mini
    room = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=1, h=32, w=64, seed=3)
    cfg = C.CalibConfig(method="chamfer-only", loss=C.LossConfig(level="somewhere"))
    with pytest.raises(ValueError, match="level"):
        C.calibrate_online(model, variables, room, cfg, key=jax.random.key(0), progress=False)


@pytest.fixture(scope="module")
def source_room():
    # The bundled model at half its native size (64×128 keeps the two compiles short;
    # the level mechanism does not depend on the size). Seed 50 000: the benchmarks'
    # unseen source rooms.
    model, variables = _standins.pretrained_model_and_variables()
    room = synthetic.make_panoramas(
        "source", n_rooms=1, cameras_per_room=3, h=64, w=128, seed=50_003, samples=1
    )
    return model, variables, room


def _drift(source_room, method):
    model, variables, room = source_room
    cfg = C.CalibConfig(
        method=method,
        split=0.34,  # one training camera, two held out
        optim=C.OptimConfig(lr=1e-4, epochs=2),
        aug=C.AugConfig(n_aug=3),
    )
    res = C.calibrate_offline(model, variables, room, cfg, key=jax.random.key(1), progress=False)
    out = {}
    for name, idx in (("train", res.train_indices), ("held", res.eval_indices)):
        x = np.stack([room[i].image for i in idx])
        b = C.predict_sharded(model, variables, x)
        a = C.predict_sharded(model, res.variables, x)
        out[name] = float(_levels(a).mean() - _levels(b).mean())
    return out, res


def test_drift_guard_source_level_holds_on_a_source_room(source_room):
    drift, res = _drift(source_room, "ours-pinned")
    assert res.steps >= 2
    assert all(np.isfinite(h["level_shift"]) for h in res.history)
    # The training panorama: exact by construction, up to float32 rounding of the
    # head's rescaling and of ~8000 logs per panorama.
    assert abs(drift["train"]) < 1e-3, drift
    # The held-out cameras of the same room: the band (|Δ mean ln D̂| < 0.02).
    assert abs(drift["held"]) < 0.02, drift


def test_drift_guard_fails_for_the_original_objective(source_room):
    # The same run with the parity objective shrinks the prediction beyond the band:
    # the guard above tells the two apart (measured −0.05 to −0.2 at this lr,
    # BENCHMARKS.md "Drift study").
    drift, _ = _drift(source_room, "ours-original")
    assert drift["held"] < -0.02 and drift["train"] < -0.02, drift


def test_resolve_is_idempotent_and_keeps_the_user_fields():
    cfg = C.CalibConfig(method="ours-pinned", loss=C.LossConfig(gate=0.3))
    once = C.resolve(cfg)
    assert C.resolve(once) == once
    assert once.loss.gate == 0.3 and once.loss.level == "source"
    unset = dataclasses.replace(once.loss, level=None, geometry_scale=None, stretch_trigger=None)
    assert unset == cfg.loss
    # A method that fixes nothing gets the original's values.
    orig = C.resolve(dataclasses.replace(cfg, method="ours-original"))
    assert (orig.loss.level, orig.loss.geometry_scale) == ("learned", "learned")


@pytest.mark.parametrize("field,value", [("level", "learned"), ("geometry_scale", "learned")])
def test_resolve_refuses_a_setting_the_method_would_overwrite(field, value):
    cfg = C.CalibConfig(method="ours-pinned", loss=C.LossConfig(**{field: value}))
    with pytest.raises(ValueError, match=rf"'ours-pinned' fixes .*{field}={value!r}"):
        C.resolve(cfg)
    # A method that fixes nothing takes the same setting as it is.
    free = C.resolve(dataclasses.replace(cfg, method="ours-original"))
    assert getattr(free.loss, field) == value and C.resolve(free) == free


def test_ours_floor_fixes_the_floor_trigger_and_the_band_comes_from_the_meta():
    from jpanocal import pipeline

    cfg = C.resolve(C.CalibConfig(method="ours-floor"))
    assert cfg.loss.stretch_trigger == "floor" and cfg.loss.level == "learned"
    assert C.resolve(C.CalibConfig(method="ours")).loss.stretch_trigger == "log"
    with pytest.raises(ValueError, match="stretch_trigger='log'"):
        C.resolve(C.CalibConfig(method="ours-floor", loss=C.LossConfig(stretch_trigger="log")))
    meta = {C.HEIGHT_BAND_KEY: [1.1, 1.6]}
    job = pipeline.JobConfig()
    got = pipeline.calibration_config(job, C.CalibConfig(method="ours-floor"), meta)
    assert got.loss.stretch_height_band == (1.1, 1.6)
    assert pipeline.calibration_config(job, C.CalibConfig(), None).loss.stretch_height_band == (
        1.0,
        1.7,
    )
    with pytest.raises(ValueError, match="0 < LO < HI"):
        C.resolve_height_band(meta={C.HEIGHT_BAND_KEY: [1.6, 1.1]})


def test_the_augmentation_reads_the_loss_trigger(mini, monkeypatch):
    """One trigger for the stretch loss and A(I, D̂) (issue 39: ``ours-floor`` set the
    loss's to ``"floor"`` while the augmentation kept reading its own ``"log"``). D̂ is an
    analytic box seen from 0.5 m above its floor: medium by mean ln D̂ (0.48), large by
    the floor rule (the camera reads below the 1.0–1.7 m band). Under ``ours-floor`` the
    augmented view is the stretch; under ``ours`` (the log trigger) the warp."""
    model, variables, room = mini
    d = jnp.asarray(oracles.box_depth(oracles.rays(H, W), (-2.0, -1.6, -0.5), (2.4, 1.8, 2.5)))
    large_log, _ = augment.scene_scale(d)
    large_floor, _ = augment.scene_scale(d, trigger="floor")
    assert not bool(large_log) and bool(large_floor)
    monkeypatch.setattr(S, "apply", lambda m, p, bs, x: jnp.broadcast_to(d, x.shape[:3]))
    batch = jax.tree_util.tree_map(jnp.asarray, C.make_batch(room, [0], 1, aug=[True]))
    key = jax.random.key(4)
    k0 = jax.random.fold_in(jax.random.split(key, 1)[0], SYNTH_STREAM)
    image = batch["image"][0]
    for method, stretched in (("ours-floor", True), ("ours", False)):
        cfg = C.CalibConfig(method=method)
        state = C.init_state(variables, cfg)
        got = S.synthesized_batch(model, cfg, state.params, state, batch, key)["image"][0]
        p = augment.synthesis_params(k0, d, trigger="floor" if stretched else "log")
        assert bool(p.stretched) == stretched
        want = (
            stretch.stretch_image(image, p.k) if stretched else warp.warp(image, d, p.R, p.t).image
        )
        np.testing.assert_allclose(got, want, atol=1e-4)


@pytest.mark.parametrize(
    "spec, want",
    [
        (0.55, (0.5, 0.605)),  # a known height H: H / 1.1 to 1.1 H
        ("0.55", (0.5, 0.605)),
        ("0.4,0.7", (0.4, 0.7)),  # a known range
        ((0.4, 0.7), (0.4, 0.7)),
    ],
)
def test_a_known_camera_height_replaces_the_models_band(spec, want):
    from jpanocal import pipeline

    got = C.resolve_height_band(meta={C.HEIGHT_BAND_KEY: [1.1, 1.6]}, camera_height=spec)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    job = pipeline.JobConfig(camera_height=spec)
    cfg = pipeline.calibration_config(job, C.CalibConfig(method="ours-floor"), None)
    np.testing.assert_allclose(cfg.loss.stretch_height_band, want, rtol=1e-12)


@pytest.mark.parametrize("spec", ["abc", "0.7,0.4", "-1", "1,2,3", "0,1", (0.5, float("inf"))])
def test_a_bad_camera_height_raises(spec):
    with pytest.raises(ValueError, match="camera height"):
        C.resolve_height_band(camera_height=spec)


def test_camera_height_flag_needs_the_floor_trigger():
    from jpanocal import arguments, pipeline

    data = pipeline.DataConfig()
    job = pipeline.JobConfig(camera_height="0.55")
    with pytest.raises(ValueError, match="floor trigger only.*ours-floor"):
        arguments.check_calibrate(job, C.CalibConfig(method="ours"), data)
    arguments.check_calibrate(job, C.CalibConfig(method="ours-floor"), data)
    with pytest.raises(ValueError, match="camera height"):
        arguments.check_calibrate(
            pipeline.JobConfig(camera_height="tall"), C.CalibConfig(method="ours-floor"), data
        )


def test_a_known_low_camera_is_not_read_as_a_large_room():
    # A correct prediction of a room seen from a robot's 0.55 m camera: against the
    # model's source band the floor trigger calls it "large" (the prediction too near)
    # and the stretch loss would contract it; told the robot's height, it sees a
    # camera where it should be and leaves the decision to the level rule.
    import oracles
    from jpanocal import stretch

    # A 4 m × 5 m room, 2.5 m high, the camera 0.55 m above its floor (z up).
    d = oracles.box_depth(oracles.rays(64, 128), [-2.0, -2.5, -0.55], [2.0, 2.5, 1.95])
    d = jnp.asarray(d, jnp.float32)
    assert abs(float(stretch.camera_height(d)[0]) - 0.55) < 1e-4
    kw = dict(trigger="floor", thresholds=(-10.0, 10.0))
    default = stretch.scene_scale(d, height_band=C.resolve_height_band(meta=None), **kw)
    known = stretch.scene_scale(d, height_band=C.resolve_height_band(camera_height=0.55), **kw)
    assert tuple(bool(x) for x in default) == (True, False)
    assert tuple(bool(x) for x in known) == (False, False)
