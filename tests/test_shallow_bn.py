"""The noise-gate pre-pass and the re-estimation of the shallow BatchNorm statistics
(``calibrate/shallow_bn.py``), against closed forms and train-mode BatchNorm itself.

The ``tiny`` UNet preset at 32×64 (five encoder stages of 4…64 channels, two BatchNorm
blocks each) for the statistics; the calibration runs use the bundled model at 32×64 with
test_calibrate.py's config with the pre-passes on (``CFG``), whose compiled step the suite's
compilation cache already holds (the pre-passes never enter the step: ``ours`` with and
without them is one compile).
"""

from __future__ import annotations

from pathlib import Path

import _standins
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal import pipeline, shifts
from jpanocal.calibrate import shallow_bn as B
from jpanocal.data import synthetic
from jpanocal.data.io import room_key
from jpanocal.models.unet import create_model, init_variables

H, W = 32, 64
CFG = C.CalibConfig(
    method="ours",
    prepasses=C.PREPASSES,
    split=0.5,
    aug=C.AugConfig(n_aug=2),
    optim=C.OptimConfig(lr=1e-4, batch_size=2),
)


@pytest.fixture(scope="module")
def net():
    model = create_model("tiny", conv="default")
    variables = init_variables(jax.random.key(0), model, h=H, w=W)
    # Running statistics away from init's (0, 1), so that a replaced one is visible.
    rng = np.random.default_rng(1)
    bs = jax.tree_util.tree_map(
        lambda x: jnp.asarray(rng.uniform(0.5, 2.0, x.shape), jnp.float32), variables["batch_stats"]
    )
    return model, {**variables, "batch_stats": bs}


@pytest.fixture(scope="module")
def small():
    return _standins.pretrained_model_and_variables()


def _rooms(domain, cameras=4, seed=0):
    return synthetic.make_panoramas(
        domain, n_rooms=1, cameras_per_room=cameras, h=H, w=W, seed=seed, samples=1
    )


def _smooth(h=64, w=128):
    """A smooth image in [0.2, 0.8]: no clipping of the noise added to it."""
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    base = 0.5 + 0.3 * np.sin(2 * np.pi * x) * np.cos(np.pi * y)
    return np.stack([base, base[::-1], 0.5 + 0.0 * base], -1)


@pytest.mark.parametrize("sigma", [0.02, 0.05, 0.1])
def test_noise_sigma_reads_added_gaussian_noise(sigma):
    clean = _smooth()
    noisy = clean + np.random.default_rng(0).normal(0.0, sigma, clean.shape)
    assert B.noise_sigma(clean) < 0.003
    # Donoho's MAD estimator on 8k wavelet coefficients per channel: a few % of σ.
    assert B.noise_sigma(noisy) == pytest.approx(sigma, rel=0.1)


def test_noise_sigma_refuses_bad_images():
    with pytest.raises(ValueError, match="finite"):
        B.noise_sigma(np.full((8, 16, 3), np.nan))
    with pytest.raises(ValueError, match=r"\(h, w, 3\)"):
        B.noise_sigma(np.zeros((8, 16)))


def _impulse_oracle(img, jump):
    """The impulse fraction by a plain loop: each element against the median of its
    3 × 3 window, rows clamped at the poles and columns wrapped at the seam."""
    h, w, _ = img.shape
    count = 0
    for i in range(h):
        rows = [min(max(i + d, 0), h - 1) for d in (-1, 0, 1)]
        for j in range(w):
            cols = [(j + d) % w for d in (-1, 0, 1)]
            for c in range(3):
                v = img[i, j, c]
                if 0.5 / 255 < v < 1 - 0.5 / 255:
                    continue
                med = np.median(img[np.ix_(rows, cols, [c])])
                count += abs(v - med) > jump
    return count / img.size


def test_impulse_fraction_matches_a_loop_and_counts_salt_and_pepper():
    rng = np.random.default_rng(0)
    clean = _smooth(32, 64)
    assert B.impulse_fraction(clean) == 0.0
    noisy = np.asarray(shifts.salt_pepper(jax.random.key(0), clean, amount=0.01))
    frac = B.impulse_fraction(noisy)
    assert frac == pytest.approx(_impulse_oracle(noisy, B.IMPULSE_JUMP), abs=1e-12)
    # On [0.2, 0.8] every hit is a salt (1) or a pepper (0), and it stands more than
    # B.IMPULSE_JUMP out where the clean value is within 0.5 of the other extreme:
    # about half the hits. Hits are rare enough that no window holds five.
    hit = np.abs(noisy - clean) > 1e-6
    stands_out = np.abs(noisy - clean) > B.IMPULSE_JUMP
    assert frac == pytest.approx(np.mean(hit & stands_out), abs=2 / noisy.size)
    assert 0.3 * 0.01 < frac < 0.7 * 0.01
    # An impulse at the seam sees its neighbours across it.
    seam = np.full((8, 16, 3), 0.3)
    seam[4, 0, 0] = seam[4, 15, 0] = 1.0  # each is the other's neighbour: median still 0.3
    assert B.impulse_fraction(seam) == pytest.approx(2 / seam.size)
    # A saturated region (a lamp) is not an impulse, except at its corners.
    lamp = np.full((16, 32, 3), 0.3)
    lamp[4:10, 8:20] = 1.0
    assert B.impulse_fraction(lamp) == pytest.approx(4 * 3 / lamp.size)
    assert B.impulse_fraction(rng.uniform(0.0, 1.0, (8, 16, 3)), jump=0.99) == 0.0
    with pytest.raises(ValueError, match="finite"):
        B.impulse_fraction(np.full((8, 16, 3), np.nan))
    with pytest.raises(ValueError, match=r"\(h, w, 3\)"):
        B.impulse_fraction(np.zeros((8, 16)))
    with pytest.raises(ValueError, match="jump"):
        B.impulse_fraction(clean, jump=0.0)


def test_reestimating_every_layer_reproduces_train_mode(net):
    """With every block's statistics replaced by a batch's own, inference on that batch
    is train-mode BatchNorm on it (Flax stores the biased variance it normalises with)."""
    model, variables = net
    x = np.stack([p.image for p in _rooms("source", 3)]).astype(np.float32)
    new = B.reestimate(model, variables, x, tuple(variables["batch_stats"]), batch=len(x))
    # Jitted: op by op, each pass of even the tiny preset takes several seconds.
    infer = jax.jit(lambda v, x: model.apply(v, x, train=False))
    train = jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"])[0])
    got = infer(new, jnp.asarray(x))
    want = train(variables, jnp.asarray(x))
    scale = float(jnp.abs(want).max())
    # Two programs that normalise with the same statistics computed in another order (the
    # re-estimate's batch pass, then inference; train mode's one pass), through ten
    # BatchNorm blocks: on the Intel Xeon of sessions 1-17 within 1e-4 × the output's
    # scale; on an AMD EPYC (no AVX-512; XLA's reductions vectorise differently) up to
    # 2.9e-4, 0.6 % of the elements above 1e-4. 1e-3 × scale keeps the check's teeth: the
    # old statistics are off by 1.0 × scale (below).
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-3 * scale)
    # ... and differs from inference with the old statistics.
    old = infer(variables, jnp.asarray(x))
    assert float(jnp.abs(old - want).max()) > 1e-2 * scale


def test_chunked_statistics_are_the_mean_of_the_chunks(net):
    """The first block's input does not depend on BatchNorm: its statistics over two
    one-image chunks are the chunks' mean of means and mean of variances, which differ
    from the pooled variance by the variance of the chunk means (a closed form)."""
    model, variables = net
    x = np.stack([p.image for p in _rooms("source", 2)]).astype(np.float32)
    first = f"enc{model.features[0]}_0"
    one = B.reestimate(model, variables, x, (first,), batch=1)["batch_stats"][first]["bn"]
    two = B.reestimate(model, variables, x, (first,), batch=2)["batch_stats"][first]["bn"]
    per = [
        B.reestimate(model, variables, x[i : i + 1], (first,))["batch_stats"][first]["bn"]
        for i in range(2)
    ]
    m = np.stack([np.asarray(p["mean"]) for p in per])
    v = np.stack([np.asarray(p["var"]) for p in per])
    np.testing.assert_allclose(one["mean"], m.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(one["var"], v.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(two["mean"], m.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(two["var"], v.mean(0) + m.var(0), rtol=1e-3, atol=1e-5)


def test_only_the_shallow_layers_change(net):
    model, variables = net
    names = B.shallow_layers(model, variables["batch_stats"], levels=2)
    assert names == ("enc4_0", "enc4_1", "enc8_0", "enc8_1")
    x = np.stack([p.image for p in _rooms("source", 2)])
    new = B.reestimate(model, variables, x, names)
    for k, v in variables["batch_stats"].items():
        same = all(
            np.array_equal(a, b)
            for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(new["batch_stats"][k]), strict=True)
        )
        assert same == (k not in names), k
    assert new["params"] is variables["params"]


def test_shallow_layers_refuses_bad_levels_and_foreign_models(net):
    model, variables = net
    assert len(B.shallow_layers(model, variables["batch_stats"])) == 2 * B.SHALLOW_LEVELS
    for bad in (0, 6):
        with pytest.raises(ValueError, match="levels"):
            B.shallow_layers(model, variables["batch_stats"], levels=bad)
    with pytest.raises(TypeError, match="UNet"):
        B.shallow_layers(_standins.mini_model(), variables["batch_stats"])
    with pytest.raises(ValueError, match="NaN"):
        B.reestimate(model, variables, np.full((1, H, W, 3), np.nan), ["enc4_0"])
    with pytest.raises(ValueError, match="no BatchNorm block"):
        B.reestimate(model, variables, np.zeros((1, H, W, 3)), ["enc999_0"])


def test_threshold_resolution():
    assert B.resolve_noise_threshold() == B.NOISE_THRESHOLD
    assert B.resolve_noise_threshold(meta={B.NOISE_KEY: 0.01}) == pytest.approx(
        B.NOISE_FACTOR * 0.01
    )
    assert B.resolve_noise_threshold(meta={B.NOISE_KEY: 0.01}, threshold=0.5) == 0.5
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="threshold"):
            B.resolve_noise_threshold(threshold=bad)
    with pytest.raises(ValueError, match=B.NOISE_KEY):
        B.resolve_noise_threshold(meta={B.NOISE_KEY: -0.01})
    # The pipeline reads the band from the model's meta, unless the config sets it.
    job = pipeline.JobConfig()
    cfg = pipeline.calibration_config(job, C.CalibConfig(), {B.NOISE_KEY: 0.004})
    assert cfg.noise_threshold == pytest.approx(B.NOISE_FACTOR * 0.004)
    cfg = pipeline.calibration_config(job, C.CalibConfig(noise_threshold=0.3), {B.NOISE_KEY: 0.004})
    assert cfg.noise_threshold == 0.3


def test_the_bundled_model_has_a_noise_band():
    from jpanocal.models import load_pretrained

    _, _, meta = load_pretrained("synthetic-small")
    assert 0 < meta[B.NOISE_KEY] < B.NOISE_THRESHOLD


def test_gate_is_silent_on_clean_images_and_fires_on_noisy_ones(net):
    model, variables = net
    clean = np.stack([p.image for p in _rooms("source", 2)])
    noisy = np.stack([p.image for p in _rooms("gaussian", 2)])
    same, info = B.noise_prepass(model, variables, clean)
    assert same is variables and not info["fired"] and info["layers"] == []
    assert info["noise_sigma"] < B.NOISE_THRESHOLD < B.noise_sigma(noisy[0])
    new, info = B.noise_prepass(model, variables, noisy)
    assert info["fired"] and info["layers"] == list(B.shallow_layers(model, new["batch_stats"]))
    assert info["reasons"] == ["sigma"]
    # A threshold above the images' noise keeps it silent.
    _, info = B.noise_prepass(model, variables, noisy, threshold=1.0)
    assert not info["fired"]


def test_impulse_gate_fires_on_salt_and_pepper_that_sigma_reads_as_clean(net):
    model, variables = net
    clean = np.stack([p.image for p in _rooms("source", 2)])
    sp = np.stack([p.image for p in _rooms("salt_pepper", 2)])
    _, info = B.noise_prepass(model, variables, clean)
    assert not info["fired"] and info["impulse_fraction"] < B.IMPULSE_THRESHOLD
    new, info = B.noise_prepass(model, variables, sp)
    assert info["noise_sigma"] < B.NOISE_THRESHOLD  # the wavelet MAD does not see it
    assert info["impulse_fraction"] > B.IMPULSE_THRESHOLD
    assert info["fired"] and info["reasons"] == ["impulse"]
    expected = B.reestimate(model, variables, sp, B.shallow_layers(model, variables["batch_stats"]))
    jax.tree.map(np.testing.assert_array_equal, new, expected)
    _, info = B.noise_prepass(model, variables, sp, impulse_threshold=0.5)
    assert not info["fired"]
    assert B.resolve_impulse_threshold() == B.IMPULSE_THRESHOLD
    assert B.resolve_impulse_threshold(threshold=0.01) == 0.01
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="impulse threshold"):
            B.resolve_impulse_threshold(threshold=bad)


def _flat(tree):
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree.leaves_with_path(tree)}


def test_the_ramp_blends_the_statistics_by_how_far_sigma_is_above_the_threshold(net):
    """``blend="ramp"`` (the default): α rises linearly from 0 at the σ threshold to 1 at
    NOISE_FULL_FACTOR × it, and the shallow statistics are ``(1 − α) · source + α ·
    re-estimated`` (means and variances); ``"full"`` and a gate fired by impulses give the
    re-estimated statistics as they are (the gate before the ramp, bit for bit)."""
    model, variables = net
    t = 0.02
    info = {"fired": True, "reasons": ["sigma"], "threshold": t}
    assert B.NOISE_FULL_FACTOR == 2.0  # the ramp's top, which the values below assume
    got = [B.blend_weight({**info, "noise_sigma": f * t}) for f in (1.0, 1.25, 1.5, 2.0, 3.0)]
    assert got == pytest.approx([0.0, 0.25, 0.5, 1.0, 1.0])
    assert B.blend_weight({**info, "noise_sigma": 1.5 * t}, blend="full") == 1.0
    assert B.blend_weight({**info, "noise_sigma": 1.5 * t, "reasons": ["impulse", "sigma"]}) == 1.0
    assert B.blend_weight({**info, "fired": False, "noise_sigma": 0.0}) == 0.0
    with pytest.raises(ValueError, match="noise blend"):
        B.blend_weight({**info, "noise_sigma": 0.03}, blend="half")

    noisy = np.stack([p.image for p in _rooms("gaussian", 2)])
    sigma = float(np.median([B.noise_sigma(im) for im in noisy]))
    layers = B.shallow_layers(model, variables["batch_stats"])
    full = B.reestimate(model, variables, noisy, layers)
    # A threshold that puts the images' σ halfway up the ramp: α = 0.5.
    new, info = B.noise_prepass(model, variables, noisy, threshold=sigma / 1.5)
    assert info["fired"] and info["alpha"] == pytest.approx(0.5, rel=1e-9)
    for k, own in variables["batch_stats"].items():
        want = own
        if k in layers:
            want = jax.tree.map(lambda s, f: 0.5 * s + 0.5 * f, own, full["batch_stats"][k])
        for a, b in zip(jax.tree.leaves(new["batch_stats"][k]), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6)
    assert new["params"] is variables["params"]
    new, info = B.noise_prepass(model, variables, noisy, threshold=sigma / 1.5, blend="full")
    assert info["alpha"] == 1.0
    jax.tree.map(np.testing.assert_array_equal, new, full)
    with pytest.raises(ValueError, match="noise blend"):
        B.noise_prepass(model, variables, noisy, blend="half")


def test_the_gate_changes_nothing_on_a_clean_room(small):
    model, variables = small
    room = _rooms("source", 4)
    key = jax.random.key(3)
    a = C.calibrate_offline(model, variables, room, CFG, key=key, progress=False)
    b = C.calibrate_offline(
        model, variables, room, CFG.replace(prepasses=()), key=key, progress=False
    )
    assert len(a.prepass) == 1 and not a.prepass[0]["fired"] and b.prepass == ()
    fa, fb = _flat(a.variables), _flat(b.variables)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_ours_reestimates_a_noisy_room_from_its_training_images(small):
    model, variables = small
    room = _rooms("gaussian", 4)
    res = C.calibrate_offline(model, variables, room, CFG, key=jax.random.key(3), progress=False)
    (info,) = res.prepass
    assert info["fired"] and info["room"] == room_key(room[0])
    train = np.stack([room[i].image for i in res.train_indices])
    want = B.reestimate(model, variables, train, B.shallow_layers(model, variables["batch_stats"]))
    # BN runs in inference mode during the steps: the statistics stay what the pre-pass set.
    for k, v in res.variables["batch_stats"].items():
        ref = (want if k in info["layers"] else variables)["batch_stats"][k]
        for x, y in zip(jax.tree.leaves(v), jax.tree.leaves(ref), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, err_msg=k)
    assert res.steps > 0 and np.isfinite(res.history[-1]["loss"])
    assert info["alpha"] == 1.0  # σ ≈ 0.07, beyond twice the threshold (0.02): the full set

    # With a threshold that puts the room's σ halfway up the ramp, the run blends: the
    # calibrated network holds (source + re-estimated) / 2 in the shallow blocks.
    sigma = float(np.median([B.noise_sigma(x) for x in train]))
    cfg = CFG.replace(noise_threshold=sigma / 1.5, prepasses=("noise_gate",))  # (no levelling: faster)
    res = C.calibrate_offline(model, variables, room, cfg, key=jax.random.key(3), progress=False)
    (info,) = res.prepass
    assert info["fired"] and info["alpha"] == pytest.approx(0.5, rel=1e-9)
    for k, v in res.variables["batch_stats"].items():
        own = variables["batch_stats"][k]
        ref = own
        if k in info["layers"]:
            ref = jax.tree.map(lambda a, b: 0.5 * a + 0.5 * b, own, want["batch_stats"][k])
        for x, y in zip(jax.tree.leaves(v), jax.tree.leaves(ref), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, err_msg=k)


def test_ours_online_gates_on_the_first_batch(small):
    model, variables = small
    stream = _rooms("gaussian", 4)
    cfg = CFG.replace(optim=C.OptimConfig(lr=1e-4, batch_size=2))
    res = C.calibrate_online(model, variables, stream, cfg, key=jax.random.key(0), progress=False)
    (info,) = res.prepass
    assert info["fired"]
    want = B.reestimate(model, variables, np.stack([p.image for p in stream[:2]]), info["layers"])
    k = info["layers"][0]
    np.testing.assert_allclose(
        np.asarray(res.variables["batch_stats"][k]["bn"]["var"]),
        np.asarray(want["batch_stats"][k]["bn"]["var"]),
        rtol=1e-6,
    )


def _stats_of(variables, layer):
    return np.asarray(variables["batch_stats"][layer]["bn"]["var"])


def test_ours_online_gates_on_the_batch_where_the_stream_turns_noisy(small, tmp_path):
    """A camera that turns noisy mid-stream (two clean batches, then two noisy ones):
    the gate reads the batches as they arrive and fires on the first noisy one (batch 2).
    Until then the run is the one without the gate step for step (the same online rows); from it
    on, the shallow statistics are the ones re-estimated on that batch by the network
    the stream started from, and the rows differ. A run stopped before the swap (after
    step 1) and one stopped after it (after step 3) resume to the uninterrupted result."""
    model, variables = small
    stream = _rooms("source", 4) + _rooms("gaussian", 4, seed=1)
    cfg = CFG.replace(optim=C.OptimConfig(lr=1e-4, batch_size=2))
    key = jax.random.key(0)
    res = C.calibrate_online(model, variables, stream, cfg, key=key, progress=False)
    (info,) = res.prepass
    assert info["fired"] and info["batch"] == 2 and info["batches_read"] == 3
    plain = C.calibrate_online(
        model, variables, stream, cfg.replace(prepasses=()), key=key, progress=False
    )
    for i in range(4):  # batches 0 and 1: the same network, the same rows
        assert res.online[i] == pytest.approx(plain.online[i], rel=1e-6), i
    for i in range(4, 8):  # the gated statistics from batch 2 on: 8 × noisy-image error
        assert res.online[i]["mae"] != pytest.approx(plain.online[i]["mae"], rel=1e-3), i
    want = B.reestimate(model, variables, np.stack([p.image for p in stream[4:6]]), info["layers"])
    for k in info["layers"]:
        np.testing.assert_allclose(_stats_of(res.variables, k), _stats_of(want, k), rtol=1e-6)
    untouched = next(k for k in variables["batch_stats"] if k not in info["layers"])
    np.testing.assert_array_equal(
        _stats_of(res.variables, untouched), _stats_of(variables, untouched)
    )
    for stop in (1, 3):
        folder = tmp_path / f"stop{stop}"
        kw = {"key": key, "progress": False, "checkpoint_dir": folder, "checkpoint_every": 1}
        C.calibrate_online(model, variables, stream, cfg, stop_after=stop, **kw)
        again = C.calibrate_online(model, variables, stream, cfg, resume=True, **kw)
        got = [r["mae"] for r in again.online]
        assert got == pytest.approx([r["mae"] for r in res.online], rel=1e-6), stop
        for a, b in zip(
            jax.tree.leaves(again.variables), jax.tree.leaves(res.variables), strict=True
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_the_online_gate_reads_every_batch_of_a_clean_stream_and_changes_nothing(small):
    model, variables = small
    stream = _rooms("source", 4)
    cfg = CFG.replace(optim=C.OptimConfig(lr=1e-4, batch_size=2))
    key = jax.random.key(0)
    res = C.calibrate_online(model, variables, stream, cfg, key=key, progress=False)
    (info,) = res.prepass
    assert not info["fired"] and info["batch"] == 0 and info["batches_read"] == 2
    plain = C.calibrate_online(
        model, variables, stream, cfg.replace(prepasses=()), key=key, progress=False
    )
    fa, fb = _flat(res.variables), _flat(plain.variables)
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_the_prepasses_share_the_step_and_their_settings_need_them():
    from jpanocal import arguments
    from jpanocal.calibrate.methods import step_twin

    assert step_twin("ours") == "ours" and step_twin("ours-original") == "ours"
    assert step_twin("tent") == "tent"
    # One compiled step for every setting of the pre-passes (they act outside the step):
    # the jobs turn the gate or the levelling off by size, the flags by choice.
    model = object()  # cached_step only hashes it: nothing is traced before the first call
    one = C.cached_step(model, C.CalibConfig())
    for kw in (
        {"prepasses": C.PREPASSES},
        {"prepasses": ("level",), "noise_per_image": False},
        {"prepasses": ("noise_gate",), "upright_threshold": 20.0},
        {"method": "ours-original", "noise_threshold": 0.05},
        {"noise_blend": "full"},
    ):
        assert C.cached_step(model, C.CalibConfig(**kw)) is one, kw
    assert C.cached_step(model, C.CalibConfig(method="tent")) is not one
    data = pipeline.DataConfig()
    job = pipeline.JobConfig()
    gated = C.CalibConfig(prepasses=("noise_gate",), noise_threshold=0.05)
    with pytest.raises(ValueError, match="noise gate, which does not run.*--prepass"):
        arguments.check_calibrate(job, gated.replace(prepasses=()), data)
    arguments.check_calibrate(job, gated, data)
    arguments.check_calibrate(job, gated.replace(method="tent"), data)  # any method
    with pytest.raises(ValueError, match="threshold"):
        arguments.check_calibrate(job, gated.replace(noise_threshold=-1.0), data)
    with pytest.raises(ValueError, match="--impulse-threshold sets the noise gate"):
        arguments.check_calibrate(job, C.CalibConfig(method="tent", impulse_threshold=0.01), data)
    with pytest.raises(ValueError, match="impulse threshold"):
        arguments.check_calibrate(job, gated.replace(impulse_threshold=0.0), data)
    with pytest.raises(ValueError, match="prepasses"):
        C.CalibConfig(prepasses=("noise_gate", "noise_gate"))
    with pytest.raises(ValueError, match="prepasses"):
        C.CalibConfig(prepasses=("denoise",))
    with pytest.raises(ValueError, match="prepasses"):
        C.CalibConfig(prepasses="level")
    # One spelling per set: the order they are given in does not matter.
    assert C.CalibConfig(prepasses=("level", "noise_gate")) == C.CalibConfig(prepasses=C.PREPASSES)


def test_the_prepass_flags_reach_the_config_and_refuse_what_they_cannot_do():
    """``--prepass``, ``--noise-per-batch`` and ``--level-threshold`` become the
    CalibConfig fields the loops read (``prepasses``, ``noise_per_image``,
    ``upright_threshold``); a pre-pass's setting is refused where that pre-pass does not
    run. ``jpanocal calibrate`` runs both pre-passes by default, the API none."""
    from jpanocal import arguments, cli
    from jpanocal.upright import UPRIGHT_THRESHOLD

    def configs(*flags):
        return cli.calibrate_configs(cli.build_parser().parse_args(["calibrate", *flags]))

    job, calib, data = configs()
    assert calib.prepasses == C.DEFAULT_PREPASSES == ("noise_gate", "level")
    assert C.CalibConfig().prepasses == ()
    assert calib.noise_per_image and calib.upright_threshold == UPRIGHT_THRESHOLD
    job, calib, data = configs("--prepass", "level", "--level-threshold", "20")
    assert calib.prepasses == ("level",) and calib.upright_threshold == 20.0
    arguments.check_calibrate(job, calib, data)
    _, calib, _ = configs("--method", "tent", "--prepass", "none")
    assert calib.prepasses == () and calib.method == "tent"
    _, calib, _ = configs("--prepass", "level,noise-gate", "--noise-per-batch")
    assert calib.prepasses == C.PREPASSES and not calib.noise_per_image
    arguments.check_calibrate(job, calib, data)
    assert calib.noise_blend == "ramp"
    _, calib, _ = configs("--noise-blend", "full")
    assert calib.noise_blend == "full"
    arguments.check_calibrate(job, calib, data)
    for bad in ("denoise", "level,,x", ""):
        with pytest.raises(ValueError, match="--prepass"):
            configs("--prepass", bad)
    refused = {
        ("--prepass", "level", "--noise-per-batch"): "--noise-per-batch sets the noise gate",
        ("--prepass", "none", "--noise-threshold", "0.05"): "--noise-threshold sets the noise gate",
        ("--prepass", "level", "--noise-blend", "full"): "--noise-blend sets the noise gate",
        ("--prepass", "noise-gate", "--level-threshold", "5"): "--level-threshold sets the levelling",
        ("--level-threshold", "-1"): r"--level-threshold in \[0, 180\]",
        ("--level-threshold", "nan"): r"--level-threshold in \[0, 180\]",
    }
    for flags, message in refused.items():
        job, calib, data = configs(*flags)
        with pytest.raises(ValueError, match=message):
            arguments.check_calibrate(job, calib, data)


def test_the_jobs_line_on_the_gate():
    thr = {"threshold": 0.0223, "impulse_threshold": 0.001}
    fired = {
        **thr,
        "noise_sigma": 0.07,
        "impulse_fraction": 0.0,
        "fired": True,
        "reasons": ["sigma"],
        "layers": ["a", "b"],
    }
    salt = {**fired, "noise_sigma": 0.005, "impulse_fraction": 0.0025, "reasons": ["impulse"]}
    silent = {**thr, "noise_sigma": 0.004, "impulse_fraction": 0.0, "fired": False}
    silent |= {"reasons": [], "layers": []}
    line = pipeline.noise_gate_line([fired, silent])
    assert line.startswith(
        "noise gate: fired on 1 of 2 (σ 0.0040–0.0700, threshold 0.0223; "
        "impulses 0.00000–0.00000, threshold 0.00100)"
    )
    assert line.endswith("(2 blocks) re-estimated (sigma)")
    # The ramp's weight, where it kept some of the source's statistics.
    line = pipeline.noise_gate_line([{**fired, "alpha": 0.25}])
    assert line.endswith("re-estimated (sigma), blended in with weight 0.25")
    line = pipeline.noise_gate_line([{**fired, "alpha": 0.25}, {**fired, "alpha": 1.0}])
    assert line.endswith("re-estimated (sigma), blended in with weight 0.25–1.00")
    assert pipeline.noise_gate_line([{**fired, "alpha": 1.0}]).endswith("re-estimated (sigma)")
    line = pipeline.noise_gate_line([fired, salt, silent])
    assert "fired on 2 of 3" in line and line.endswith("re-estimated (impulse and sigma)")
    assert pipeline.noise_gate_line([silent]).endswith("BatchNorm statistics unchanged")
    # Online: the batch the gate fired on and how many it read.
    line = pipeline.noise_gate_line([{**fired, "batch": 2, "batches_read": 3}])
    assert ", 3 batches read: the shallow" in line
    assert line.endswith("re-estimated (sigma) from batch 2 on")
    line = pipeline.noise_gate_line([{**silent, "batch": 0, "batches_read": 1}])
    assert line.endswith("0.00100), 1 batch read: BatchNorm statistics unchanged")
    # Where it fired, how many evaluated images read clean (predicted with the source's).
    line = pipeline.noise_gate_line([fired], clean_images=(3, 8))
    assert line.endswith(
        "(sigma); 3 of 8 evaluated images read clean on their own: predicted with the source's"
    )
    assert pipeline.noise_gate_line([silent], clean_images=(3, 8)).endswith("unchanged")


# --- Per image at prediction: a network whose gate fired predicts clean images with the
# --- source's shallow statistics (shallow_bn, "Per image at prediction").


def test_image_verdicts_are_the_gate_on_each_image_alone_and_statistics_swap_by_block(net):
    model, variables = net
    clean = _smooth(32, 64)
    rng = np.random.default_rng(0)
    noisy = np.clip(clean + rng.normal(0, 0.08, clean.shape), 0, 1).astype(np.float32)
    x = np.stack([clean, noisy, clean, noisy])
    got = B.image_verdicts(x)
    want = [B.gate(im[None])["fired"] for im in x]
    assert got.dtype == bool and got.tolist() == want == [False, True, False, True]
    layers = B.shallow_layers(model, variables["batch_stats"])
    stats = {k: jax.tree.map(lambda a: a + 1.0, variables["batch_stats"][k]) for k in layers}
    new = B.with_statistics(variables, stats)
    for k, v in new["batch_stats"].items():
        ref = (stats if k in layers else variables["batch_stats"])[k]
        for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(ref), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=k)
    assert new["params"] is variables["params"]
    with pytest.raises(ValueError, match="no BatchNorm block"):
        B.with_statistics(variables, {"nowhere": stats[layers[0]]})
    with pytest.raises(ValueError, match="shapes"):
        B.with_statistics(variables, {layers[0]: stats[layers[-1]]})
    with pytest.raises(ValueError, match="expected images"):
        B.image_verdicts(np.zeros((0, 4, 4, 3)))


def test_by_verdict_runs_each_group_with_its_network_and_keeps_the_order():
    calls = []

    def run(v, idx):
        calls.append((v, list(idx)))
        return [(v, i) for i in idx]

    noisy = [True, False, False, True, False]
    assert C.by_verdict(noisy, "gated", "clean", run) == [
        ("gated", 0),
        ("clean", 1),
        ("clean", 2),
        ("gated", 3),
        ("clean", 4),
    ]
    assert calls == [("gated", [0, 3]), ("clean", [1, 2, 4])]
    calls.clear()
    assert C.by_verdict(noisy, "gated", None, run) == [("gated", i) for i in range(5)]
    assert calls == [("gated", [0, 1, 2, 3, 4])]


def _mixed_room():
    """A noisy room whose held-out cameras (``split_rooms(room, 0.5)``'s) are clean renders of
    the same views: a camera cleaned (or relit) after calibration."""
    noisy, clean = _rooms("gaussian", 4), _rooms("source", 4)
    _, held = C.split_rooms(noisy, CFG.split, seed=0)
    return [p._replace(image=clean[i].image) if i in held else p for i, p in enumerate(noisy)], held


@pytest.fixture(scope="module")
def mixed_offline(small):
    """``ours`` offline on :func:`_mixed_room`: ``(room, held, result)`` (two tests read it)."""
    model, variables = small
    room, held = _mixed_room()
    res = C.calibrate_offline(model, variables, room, CFG, key=jax.random.key(3), progress=False)
    return room, held, res


def test_offline_predicts_clean_held_out_images_with_the_source_statistics(small, mixed_offline):
    """The gate fires on the room's noisy training images. Its held-out cameras read clean on
    their own, so ``after`` is the calibrated network with the source's shallow statistics
    (``res.clean``) on them, exactly; the noisy statistics (what ``noise_per_image=False``
    predicts them with, as before) are worse on every one of them."""
    model, variables = small
    room, held, res = mixed_offline
    (info,) = res.prepass
    assert info["fired"] and res.eval_indices == held
    assert not B.image_verdicts(np.stack([room[i].image for i in held])).any()
    assert sorted(res.clean["stats"]) == info["layers"]
    for k in info["layers"]:  # the source's own statistics, not the re-estimated ones
        np.testing.assert_array_equal(
            _stats_of({"batch_stats": res.clean["stats"]}, k), _stats_of(variables, k)
        )
    pans = [room[i] for i in held]
    want, _ = C.evaluate(model, B.with_statistics(res.variables, res.clean["stats"]), pans)
    assert [r["mae"] for r in res.after] == pytest.approx([r["mae"] for r in want], rel=1e-6)
    # What noise_per_image=False predicts them with (its steps are these: the training
    # cameras read noisy either way; the online test below runs that option itself).
    gated, _ = C.evaluate(model, res.variables, pans)
    for a, b in zip(res.after, gated, strict=True):
        assert a["mae"] < b["mae"]


def test_online_predicts_the_clean_cameras_after_the_gate_with_the_source_statistics(small):
    """A stream that starts noisy and turns clean (two noisy batches, then two clean): the
    gate fires on batch 0. Before, the swap was one-way and the clean cameras were predicted
    with the noisy statistics. Now each camera's own verdict chooses: the noisy cameras'
    rows are those of ``noise_per_image=False`` (the same network), the clean ones come out
    nearer the unadapted model's, and ``after`` is the final network with each camera's
    statistics, exactly."""
    model, variables = small
    stream = _rooms("gaussian", 4) + _rooms("source", 4, seed=1)
    cfg = CFG.replace(optim=C.OptimConfig(lr=1e-4, batch_size=2), prepasses=("noise_gate",))
    key = jax.random.key(0)
    res = C.calibrate_online(model, variables, stream, cfg, key=key, progress=False)
    (info,) = res.prepass
    assert info["fired"] and info["batch"] == 0
    verdicts = B.image_verdicts(np.stack([p.image for p in stream]))
    # At 32×64 an aliased clean render (samples=1, as these are) can read noisy on its own
    # (experiments/noise_by_size.py); the test follows the verdicts, and needs clean ones
    # after the turn.
    assert verdicts[:4].all() and (~verdicts[4:]).sum() >= 2
    off = C.calibrate_online(
        model, variables, stream, cfg.replace(noise_per_image=False), key=key, progress=False
    )
    source, _ = C.evaluate(model, variables, stream)
    for i in range(8):  # the steps are the same (no levelling): only the choice differs
        if verdicts[i]:
            assert res.online[i] == pytest.approx(off.online[i], rel=1e-6), i
        else:
            near = abs(res.online[i]["mae"] - source[i]["mae"])
            assert near < abs(off.online[i]["mae"] - source[i]["mae"]), i
    mine = B.with_statistics(res.variables, res.clean["stats"])
    want = [
        C.evaluate(model, res.variables if verdicts[i] else mine, [p])[0][0]["mae"]
        for i, p in enumerate(stream)
    ]
    assert [r["mae"] for r in res.after] == pytest.approx(want, rel=1e-6)


def test_a_calibrated_checkpoint_carries_both_statistics_and_predicts_per_image(
    small, mixed_offline, tmp_path
):
    """``save_calibrated`` writes the source's shallow statistics and ``meta["noise_gate"]``
    beside the network; ``load_model`` reads them back (``meta[CLEAN_KEY]``), and
    ``predict_chosen``, ``jpanocal predict``'s and ``evaluate``'s path, predicts the clean
    image with them and the noisy one with the network's own."""
    model, variables = small
    room, held, res = mixed_offline
    path = pipeline.save_calibrated(tmp_path, model, res, {"h": H, "w": W})
    model2, v2, meta = pipeline.load_model(path, conv=None)
    assert meta["noise_gate"]["layers"] == sorted(res.clean["stats"])
    assert meta["noise_gate"]["threshold"] == res.clean["threshold"]
    choice = B.clean_choice(meta)
    for k in res.clean["stats"]:
        np.testing.assert_array_equal(
            _stats_of({"batch_stats": choice["stats"]}, k), _stats_of(variables, k)
        )
    images = np.stack([room[held[0]].image, room[res.train_indices[0]].image])
    depths, infos = C.predict_chosen(model2, v2, images, clean=choice)
    assert [i["noisy"] for i in infos] == [False, True]
    predict = C.make_predict(model)
    clean_v = B.with_statistics(res.variables, res.clean["stats"])
    np.testing.assert_allclose(depths[0], np.asarray(predict(clean_v, images[:1]))[0], rtol=1e-5)
    np.testing.assert_allclose(
        depths[1], np.asarray(predict(res.variables, images[1:]))[0], rtol=1e-5
    )
    assert B.clean_choice({"noise_gate": meta["noise_gate"]}) is None  # no second set
    assert B.clean_choice({}) is None
    # The job's predictions of the panoramas it only trained on choose the same way: here
    # the training cameras are given clean, so both come out with the source's statistics.
    from jpanocal import results

    cleaned = [p._replace(image=q.image) for p, q in zip(room, _rooms("source", 4), strict=True)]
    before = np.zeros((len(held), H, W), np.float32)
    _, after = results.predict_every_panorama(model, variables, res, cleaned, before_eval=before)
    for i in res.train_indices:
        x = np.asarray(cleaned[i].image, np.float32)[None]
        np.testing.assert_allclose(after[i], np.asarray(predict(clean_v, x))[0], rtol=1e-5)


def test_the_gate_runs_only_at_the_checkpoints_sizes(small, caplog):
    """``pipeline.calibration_config(…, size=)`` (the calibrate job's and the experiments'):
    the noise gate stays on at the checkpoint's native size, at a size with its own
    statistics and without ``size``; at 64×128 it is taken out of ``prepasses`` with one
    warning (``resolution.gates_at``: it did not help there). Off, a run on a noisy room
    records no gate and is the run without it bit for bit."""
    import logging

    meta = {"h": 128, "w": 256, "batch_stats_sizes": [[256, 512]]}
    job = pipeline.JobConfig()

    def gates(method, size, prepasses=("noise_gate",)):
        cfg = C.CalibConfig(method=method, prepasses=prepasses)
        return pipeline.calibration_config(job, cfg, meta, size=size, doing="here").gates

    with caplog.at_level(logging.WARNING, logger="jpanocal"):
        assert gates("ours", (128, 256)) and gates("ours", (256, 512)) and gates("ours", None)
        assert gates("tent", (128, 256))  # the gate composes with any method
        assert not gates("ours", (64, 128), prepasses=())  # already off
        assert not caplog.records
        assert not gates("ours", (64, 128))
    assert [r.getMessage() for r in caplog.records] == [
        "here at 64×128: the noise gate is off (it did not help outside "
        "the checkpoint's sizes 128×256, 256×512)"
    ]
    model, variables = small
    room = _rooms("gaussian", 4)
    key = jax.random.key(3)
    off = CFG.replace(prepasses=())
    a = C.calibrate_offline(model, variables, room, off, key=key, progress=False)
    b = C.calibrate_offline(
        model, variables, room, off.replace(prepasses=()), key=key, progress=False
    )
    assert a.prepass == () and a.clean is None
    fa, fb = _flat(a.variables), _flat(b.variables)
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_jpanocal_predict_and_evaluate_choose_per_image_from_the_checkpoint(
    small, mixed_offline, tmp_path
):
    """The two user paths of a calibrated checkpoint: ``run_evaluate`` scores clean source
    panoramas with the source's shallow statistics (its MAE is that of
    ``with_statistics``, not of the noisy ones), and ``run_predict`` records each image's
    verdict in its files and the gate's thresholds in ``predict.json``."""
    from PIL import Image

    from jpanocal import predict

    model, variables = small
    room, held, res = mixed_offline
    path = pipeline.save_calibrated(tmp_path / "run", model, res, {"h": H, "w": W})
    data = pipeline.DataConfig(synthetic="source", h=H, w=W, rooms=1, cameras=2)
    got = pipeline.run_evaluate(
        [path], data=data, out=None, progress=False, printer=lambda *a: None
    )
    pans = pipeline.load_panoramas(data, progress=False)
    assert not B.image_verdicts(np.stack([p.image for p in pans])).any()
    mine = B.with_statistics(res.variables, res.clean["stats"])
    want = C.summarize(C.evaluate(model, mine, pans)[0])["mae"]
    gated = C.summarize(C.evaluate(model, res.variables, pans)[0])["mae"]
    assert got["results"][path]["mae"] == pytest.approx(want, rel=1e-5)
    assert want < gated
    folder = tmp_path / "in"
    folder.mkdir()
    for name, p in (("clean", room[held[0]]), ("noisy", room[res.train_indices[0]])):
        im = (np.asarray(p.image) * 255).round().astype(np.uint8)
        Image.fromarray(im).save(folder / f"{name}.png")
    summary = predict.run_predict(
        folder, checkpoint=path, out=tmp_path / "out", progress=False, printer=lambda *a: None
    )
    assert {Path(r["input"]).stem: r["noisy"] for r in summary["files"]} == {
        "clean": False,
        "noisy": True,
    }
    assert summary["noise_gate"] == {
        "threshold": res.clean["threshold"],
        "impulse_threshold": res.clean["impulse_threshold"],
    }


def test_a_calibrated_checkpoint_calibrated_again_starts_from_its_source_statistics(
    small, mixed_offline, tmp_path
):
    """``jpanocal calibrate`` of a checkpoint whose gate fired (``shallow_bn.ungated``).

    Its "before" is the checkpoint as it predicts (each image's own statistics), and the
    run starts from the source's shallow statistics. So on noisy images the new gate fires
    again and the second set the new checkpoint carries is the *source's* (before, it was
    the first run's noise statistics); on clean images the gate is silent and the network
    trains and predicts with the source's (before, the old noise's), carrying no second
    set."""
    model, variables = small
    _, _, res = mixed_offline
    path = pipeline.save_calibrated(tmp_path / "first", model, res, {"h": H, "w": W})
    layers = sorted(res.clean["stats"])
    mine = B.with_statistics(res.variables, res.clean["stats"])
    got, meta = B.ungated(res.variables, {"noise_gate": {"threshold": 0.02}, "h": H})
    assert got is res.variables and meta == {"noise_gate": {"threshold": 0.02}, "h": H}
    job = pipeline.JobConfig(checkpoint=path, steps=1)
    quiet = lambda *a: None  # noqa: E731

    def again(domain):
        data = pipeline.DataConfig(synthetic=domain, h=H, w=W, rooms=1, cameras=4)
        out = tmp_path / domain
        s = pipeline.run_calibrate(
            job=job, calib=CFG, data=data, out=out, progress=False, printer=quiet
        )
        _, v, m = pipeline.load_model(s["checkpoint_out"], conv=None)
        return s, v, m, pipeline.load_panoramas(data, progress=False), out

    s, v, m, pans, _ = again("gaussian")
    assert s["noise_gate"][0]["fired"]
    choice = B.clean_choice(m)
    assert sorted(choice["stats"]) == layers
    for k in layers:  # the source's, not the first run's re-estimated ones
        np.testing.assert_array_equal(
            _stats_of({"batch_stats": choice["stats"]}, k), _stats_of(variables, k)
        )
        assert not np.array_equal(_stats_of(res.variables, k), _stats_of(variables, k))

    s, v, m, pans, out = again("source")
    assert not s["noise_gate"][0]["fired"] and B.clean_choice(m) is None
    assert "noise_gate" not in m
    for k in layers:  # BatchNorm is frozen in the steps: still the source's
        np.testing.assert_array_equal(_stats_of(v, k), _stats_of(variables, k))
    import csv

    with open(out / "metrics.csv") as f:
        before = [float(r["before_mae"]) for r in csv.DictReader(f)]
    eval_pans = [pans[i] for i in s["eval_indices"]]
    assert not B.image_verdicts(np.stack([p.image for p in eval_pans])).any()
    want = [r["mae"] for r in C.evaluate(model, mine, eval_pans)[0]]
    gated = [r["mae"] for r in C.evaluate(model, res.variables, eval_pans)[0]]
    assert before == pytest.approx(want, rel=1e-5)
    assert all(a < b for a, b in zip(want, gated, strict=True))
    # So are the panoramas it only trained on, in predictions/ (predict_every_panorama).
    predict = C.make_predict(model)
    with open(out / "predictions" / "predictions.csv") as f:
        trained = [r for r in csv.DictReader(f) if r["trained"] == "True"]
    assert trained
    for r in trained:
        got = np.load(out / "predictions" / r["before"])
        x = np.asarray(pans[int(r["index"])].image, np.float32)[None]
        np.testing.assert_allclose(got, np.asarray(predict(mine, x))[0], rtol=1e-5)
