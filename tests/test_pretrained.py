"""save_pretrained / load_pretrained round trip and the missing-asset error."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jpanocal.models import load_pretrained, save_pretrained
from jpanocal.models.unet import create_model, init_variables


def test_round_trip_in_float16(tmp_path):
    model = create_model("tiny")
    v = init_variables(jax.random.key(1), model)
    save_pretrained(tmp_path / "m", model, v, {"h": 64, "w": 128, "seed": 0})
    model2, v2, meta = load_pretrained(tmp_path / "m")
    assert model2 == model and (meta["h"], meta["w"]) == (64, 128)
    # float16 has an 11-bit significand: round-to-nearest moves a normal number by at most
    # 2^-11 of itself, and a subnormal one (|x| < 2^-14) by at most half the subnormal
    # spacing, 2^-25. The loaded weights are exactly the float16 roundings (widened back to
    # float32 without error), so both are checked: the bound and the exact values.
    for a, b in zip(jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(v2), strict=True):
        a = np.asarray(a)
        assert b.dtype == np.float32
        np.testing.assert_array_equal(b, a.astype(np.float16).astype(np.float32))
        assert np.all(np.abs(b - a) <= 2.0**-11 * np.abs(a) + 2.0**-25)
    x = np.random.default_rng(0).uniform(0, 1, (1, 64, 128, 3)).astype(np.float32)
    apply = jax.jit(model.apply)
    ref, got = np.asarray(apply(v, x)), np.asarray(apply(v2, x))
    # The outputs are small (max ~0.15 here: a random-init network) and a ReLU head makes
    # many exactly 0, so a relative tolerance per pixel means nothing; the error is bounded
    # against the output scale instead. Each weight carries a relative error ≤ u = 2^-11;
    # through the 28 conv layers these partly cancel: measured max |Δ| / max |y| = 1.2e-3
    # (2.4 u) for this seed and input, 0.6–1.2e-3 over init seeds 1–3 and two inputs. 8 u
    # (3.9e-3 of the output scale) leaves a factor of 3 above the worst seen; the old
    # atol=2e-2 was 13% of the output range and would have passed a broken round trip.
    scale = float(np.abs(ref).max())
    assert 0.05 < scale < 1.0  # the regime the bound was measured in
    np.testing.assert_allclose(got, ref, rtol=0, atol=8 * 2.0**-11 * scale)
    # And float16 storage does change the outputs (the comparison is not vacuous).
    assert np.abs(got - ref).max() > 0


def test_missing_asset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no pretrained model 'nope'"):
        load_pretrained("nope")
    with pytest.raises(ValueError, match="'h' and 'w'"):
        save_pretrained(tmp_path, create_model("tiny"), {}, {})


# ----------------------------------------------------------------------------
# BatchNorm statistics per input size
# ----------------------------------------------------------------------------


def _scaled_stats(stats, factor):
    """Other statistics of the same layers: every mean and variance times ``factor``."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a) * factor, stats)


def _as_f16(tree):
    return jax.tree_util.tree_map(
        lambda a: np.asarray(a).astype(np.float16).astype(np.float32), tree
    )


def _equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_stats_per_size_round_trip_and_selection(tmp_path):
    from jpanocal import models, pipeline

    model = create_model("tiny")
    v = init_variables(jax.random.key(2), model)
    other = _scaled_stats(v["batch_stats"], 1.5)
    save_pretrained(tmp_path / "m", model, v, {"h": 32, "w": 64}, batch_stats_at={(64, 128): other})
    _, native, meta = load_pretrained(tmp_path / "m")
    assert meta["batch_stats_sizes"] == [[64, 128]] and meta["batch_stats_size"] == [32, 64]
    assert models.batch_stats_sizes(meta) == [(32, 64), (64, 128)]
    _equal(native["batch_stats"], _as_f16(v["batch_stats"]))
    # The size with its own statistics gets them; the parameters are the same.
    _, at2, meta2 = load_pretrained(tmp_path / "m", size=(64, 128))
    assert meta2["batch_stats_size"] == [64, 128]
    _equal(at2["batch_stats"], _as_f16(other))
    _equal(at2["params"], native["params"])
    _equal(models.load_batch_stats(tmp_path / "m", (64, 128)), _as_f16(other))
    _equal(models.load_batch_stats(tmp_path / "m", (32, 64)), native["batch_stats"])
    # A size without statistics of its own runs on the native ones.
    _, at4, meta4 = load_pretrained(tmp_path / "m", size=(128, 256))
    assert meta4["batch_stats_size"] == [32, 64]
    _equal(at4["batch_stats"], native["batch_stats"])
    with pytest.raises(KeyError, match=r"32×64, 64×128, not 128×256"):
        models.load_batch_stats(tmp_path / "m", (128, 256))
    # The pipeline's loader picks them by the job's size, and says which it picked; the
    # network's output at 64×128 is the one with the 2× statistics.
    _, pv, pmeta = pipeline.load_model(str(tmp_path / "m"), conv="default", size=(64, 128))
    assert pmeta["batch_stats_size"] == [64, 128]
    x = np.random.default_rng(0).uniform(0, 1, (1, 64, 128, 3)).astype(np.float32)
    apply = jax.jit(model.apply)
    np.testing.assert_array_equal(np.asarray(apply(pv, x)), np.asarray(apply(at2, x)))
    assert not np.array_equal(np.asarray(apply(pv, x)), np.asarray(apply(native, x)))
    same, same_meta = pipeline.at_size(str(tmp_path / "m"), native, meta, (32, 64))
    assert same is native and same_meta is meta


def test_stats_per_size_bad_input(tmp_path):
    model = create_model("tiny")
    v = init_variables(jax.random.key(2), model)
    meta = {"h": 32, "w": 64}
    with pytest.raises(ValueError, match="repeats the native size"):
        save_pretrained(tmp_path / "a", model, v, meta, batch_stats_at={(32, 64): v["batch_stats"]})
    wrong = {"only_one_layer": {"mean": np.zeros(3), "var": np.ones(3)}}
    with pytest.raises(ValueError, match="does not have the model's BatchNorm layers"):
        save_pretrained(tmp_path / "b", model, v, meta, batch_stats_at={(64, 128): wrong})
    with pytest.raises(ValueError, match=r"as \(h, w\)"):
        save_pretrained(tmp_path / "c", model, v, meta, batch_stats_at={"64x128": v["batch_stats"]})
    save_pretrained(tmp_path / "d", model, v, meta)
    with pytest.raises(ValueError, match="positive"):
        load_pretrained(tmp_path / "d", size=(0, 64))


def test_calibrated_checkpoint_keeps_only_the_statistics_in_use(tmp_path):
    """``save_model`` writes one set (the one in use) and drops the folder's size list, so
    the calibrated checkpoint does not claim statistics it does not hold."""
    from jpanocal import pipeline

    model = create_model("tiny")
    v = init_variables(jax.random.key(2), model)
    save_pretrained(
        tmp_path / "m",
        model,
        v,
        {"h": 32, "w": 64},
        batch_stats_at={(64, 128): _scaled_stats(v["batch_stats"], 2.0)},
    )
    _, at2, meta = pipeline.load_model(str(tmp_path / "m"), conv="default", size=(64, 128))
    pipeline.save_model(tmp_path / "ck", model, at2, meta)
    _, back, back_meta = pipeline.load_model(str(tmp_path / "ck"), conv="default", size=(64, 128))
    assert "batch_stats_sizes" not in back_meta and back_meta["batch_stats_size"] == [64, 128]
    _equal(back["batch_stats"], at2["batch_stats"])
    # Its statistics fit 64×128, so that is its native size now: a run without --height
    # uses it (the folder's own is kept).
    assert (back_meta["h"], back_meta["w"]) == (64, 128)
    assert back_meta["source_native_size"] == [32, 64]
    assert pipeline.DataConfig().sized(back_meta).h == 64
    # At the native size nothing is renamed.
    _, nat, nat_meta = pipeline.load_model(str(tmp_path / "m"), conv="default")
    pipeline.save_model(tmp_path / "ck1", model, nat, nat_meta)
    _, _, meta1 = pipeline.load_model(str(tmp_path / "ck1"), conv="default")
    assert (meta1["h"], meta1["w"]) == (32, 64) and "source_native_size" not in meta1


def test_bundled_model_has_statistics_at_twice_its_size():
    """The bundled network at 2× its native size predicts depth almost everywhere with its
    2× statistics (issue 14: coverage ≥ 0.99 at the native size and at twice it)."""
    from jpanocal import models

    model, variables, meta = load_pretrained("synthetic-small", size=(256, 512))
    assert meta["batch_stats_size"] == [256, 512]
    assert models.batch_stats_sizes(meta) == [(128, 256), (256, 512)]
    assert meta["source_val_metrics"]["coverage_2x"] >= 0.99
    from jpanocal.data import synthetic

    pans = synthetic.make_panoramas("source", n_rooms=1, cameras_per_room=1, h=256, w=512, seed=77)
    pred = np.asarray(jax.jit(model.apply)(variables, pans[0].image[None]))[0]
    _, native, _ = load_pretrained("synthetic-small")
    pred_native = np.asarray(jax.jit(model.apply)(native, pans[0].image[None]))[0]
    # Measured on this panorama: coverage 0.99+ with the 2× statistics, about 0.85 with
    # the native ones (BENCHMARKS.md, "Coverage at twice the native size").
    assert np.mean(pred > 0) >= 0.98
    assert np.mean(pred > 0) > np.mean(pred_native > 0)


def test_a_size_with_its_own_statistics_is_not_warned_about(caplog):
    import logging

    from jpanocal import resolution

    meta = {"h": 32, "w": 64, "batch_stats_sizes": [[64, 128]]}
    with caplog.at_level(logging.INFO, logger="jpanocal"):
        assert resolution.job_size(meta, h=64, w=None, doing="predicting") == (64, 128)
        assert resolution.job_size(meta, h=128, w=None, doing="predicting") == (128, 256)
    got = [(r.levelno, r.getMessage()) for r in caplog.records]
    assert got == [
        (
            logging.INFO,
            "predicting at 64×128 with the checkpoint's BatchNorm statistics for that size "
            "(native 32×64)",
        ),
        (
            logging.WARNING,
            "predicting at 128×256, but the checkpoint's native size is 32×64 or 64×128 "
            "(leave out --height/--width to run at it)",
        ),
    ]


def test_load_model_without_a_checkpoint_is_a_clear_error():
    from jpanocal import pipeline

    with pytest.raises(TypeError, match="a bundled model name .* or a folder, got None"):
        pipeline.load_model(None)


def test_calibrate_and_predict_run_with_the_statistics_of_their_size(tmp_path):
    """End to end through the command: a folder native at 64×128 with a 32×64 set, run
    at 32×64. Calibration keeps BatchNorm in inference mode, so the calibrated checkpoint
    holds the 32×64 set unchanged, and says so; predict records which set ran."""
    import json

    from _cli_setup import CFG_FLAGS
    from _standins import pretrained_model_and_variables

    from jpanocal import cli
    from jpanocal.data import io, synthetic
    from jpanocal.models import checkpoint

    model, v = pretrained_model_and_variables()
    other = _scaled_stats(v["batch_stats"], 1.05)
    folder = tmp_path / "m"
    save_pretrained(folder, model, v, {"h": 64, "w": 128}, batch_stats_at={(32, 64): other})
    out = tmp_path / "cal"
    argv = ["calibrate", "--checkpoint", str(folder), "--height", "32", "--rooms", "1"]
    argv += ["--cameras", "4", *CFG_FLAGS, "--steps", "1", "--out", str(out)]
    assert cli.main(argv) == 0
    assert json.loads((out / "summary.json").read_text())["batch_stats_size"] == [32, 64]
    ck = checkpoint.restore_checkpoint(out / "checkpoint")
    assert ck["extra"]["batch_stats_size"] == [32, 64] and "batch_stats_sizes" not in ck["extra"]
    assert (ck["extra"]["h"], ck["extra"]["w"]) == (32, 64)
    _equal(ck["batch_stats"], _as_f16(other))

    pan = synthetic.make_panoramas("small", n_rooms=1, cameras_per_room=1, h=32, w=64, seed=0)[0]
    io.write_rgb(tmp_path / "rgb" / "a.png", pan.image)
    for size, stats in ((32, [32, 64]), (64, [64, 128])):
        pred = tmp_path / f"pred{size}"
        argv = ["predict", "--data", str(tmp_path / "rgb"), "--checkpoint", str(folder)]
        assert cli.main([*argv, "--height", str(size), "--out", str(pred)]) == 0
        assert json.loads((pred / "predict.json").read_text())["batch_stats_size"] == stats


def test_a_corrupt_set_of_statistics_is_refused(tmp_path):
    from jpanocal import pipeline

    model = create_model("tiny")
    v = init_variables(jax.random.key(2), model)
    bad = _scaled_stats(v["batch_stats"], 1.0)
    first = jax.tree_util.tree_leaves(bad)[0]
    first[...] = np.nan  # one statistic of one layer
    save_pretrained(tmp_path / "m", model, v, {"h": 32, "w": 64}, batch_stats_at={(64, 128): bad})
    with pytest.raises(ValueError, match="non-finite BatchNorm statistics for 64×128"):
        pipeline.load_model(str(tmp_path / "m"), conv="default", size=(64, 128))
    # The native size does not read that set, and runs.
    pipeline.load_model(str(tmp_path / "m"), conv="default", size=(32, 64))
    # A set whose layers are not the network's (here: another preset's) is refused too.
    other = init_variables(jax.random.key(2), create_model("small"))["batch_stats"]
    save_pretrained(tmp_path / "n", model, v, {"h": 32, "w": 64})
    import json

    meta = json.loads((tmp_path / "n" / "meta.json").read_text())
    meta["batch_stats_sizes"] = [[64, 128]]
    (tmp_path / "n" / "meta.json").write_text(json.dumps(meta))
    with np.load(tmp_path / "n" / "weights.npz") as z:
        arrays = {k: z[k] for k in z.files}
    for path, leaf in jax.tree_util.tree_flatten_with_path(other)[0]:
        key = "/".join(str(k.key) for k in path)
        arrays[f"batch_stats@64x128/{key}"] = np.asarray(leaf, np.float16)
    np.savez_compressed(tmp_path / "n" / "weights.npz", **arrays)
    with pytest.raises(ValueError, match="do not match the network's layers"):
        pipeline.load_model(str(tmp_path / "n"), conv="default", size=(64, 128))
