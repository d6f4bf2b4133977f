"""Orbax checkpoints: round trip, wrong preset, corruption, atomic save."""

from __future__ import annotations

import jax
import numpy as np
import optax
import pytest

from jpanocal.models import checkpoint as ckpt
from jpanocal.models.unet import create_model


@pytest.fixture(scope="module")
def state():
    model = create_model("tiny")
    # Random variables of the model's shapes, without compiling the model.
    abstract = jax.eval_shape(
        lambda: model.init(jax.random.key(0), jax.numpy.zeros((1, 32, 32, 3)))
    )
    rng = np.random.default_rng(0)
    v = jax.tree_util.tree_map(lambda a: rng.normal(size=a.shape).astype(a.dtype), abstract)
    v = {"params": v["params"], "batch_stats": v["batch_stats"]}
    tx = optax.adam(1e-3)
    # A non-trivial optimiser state: moments that differ from their initial zeros.
    opt_state = jax.tree_util.tree_map(lambda a: a + np.asarray(3, a.dtype), tx.init(v["params"]))
    return model, v, tx, opt_state


def _equal(a, b):
    return all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.array_equal, a, b)))


def test_round_trip(tmp_path, state):
    model, v, tx, opt_state = state
    ckpt.save_checkpoint(tmp_path / "c", model=model, **v, opt_state=opt_state, step=7)
    r = ckpt.restore_checkpoint(tmp_path / "c", model=model, opt_state_like=tx.init(v["params"]))
    assert r["step"] == 7 and r["config"]["preset"] == "tiny"
    assert _equal(r["params"], v["params"]) and _equal(r["batch_stats"], v["batch_stats"])
    assert jax.tree_util.tree_structure(r["opt_state"]) == jax.tree_util.tree_structure(opt_state)
    assert _equal(r["opt_state"], opt_state)
    # Without a template the optimiser leaves come back by path.
    flat = ckpt.restore_checkpoint(tmp_path / "c")["opt_state"]
    assert len(flat) == len(jax.tree_util.tree_leaves(opt_state))


def test_a_second_set_of_statistics_round_trips_and_must_match_the_blocks(tmp_path, state):
    """``clean_batch_stats`` (the source's shallow statistics of a network calibrated by
    ``ours``) is stored and hashed with the state; a checkpoint without one restores None;
    a set naming a block the network lacks, or of other shapes, is refused on save."""
    model, v, _, _ = state
    names = sorted(v["batch_stats"])[:2]
    second = {k: jax.tree_util.tree_map(lambda a: a + 1.0, v["batch_stats"][k]) for k in names}
    ckpt.save_checkpoint(tmp_path / "c", model=model, **v, clean_batch_stats=second)
    r = ckpt.restore_checkpoint(tmp_path / "c", model=model)
    assert sorted(r["clean_batch_stats"]) == names and _equal(r["clean_batch_stats"], second)
    assert _equal(r["batch_stats"], v["batch_stats"])
    ckpt.save_checkpoint(tmp_path / "d", model=model, **v)
    assert ckpt.restore_checkpoint(tmp_path / "d")["clean_batch_stats"] is None
    with pytest.raises(ValueError, match="second BatchNorm statistics.*nowhere"):
        ckpt.save_checkpoint(tmp_path / "e", model=model, **v, clean_batch_stats={"nowhere": {}})
    k = names[0]
    wrong = {k: jax.tree_util.tree_map(lambda a: np.zeros(a.shape + (2,)), v["batch_stats"][k])}
    with pytest.raises(ValueError, match="second BatchNorm statistics"):
        ckpt.save_checkpoint(tmp_path / "f", model=model, **v, clean_batch_stats=wrong)
    assert not (tmp_path / "e").exists() and not (tmp_path / "f").exists()


def test_wrong_preset_is_a_clear_error(tmp_path, state):
    model, v, _, _ = state
    ckpt.save_checkpoint(tmp_path / "c", model=model, **v)
    with pytest.raises(ValueError, match="holds preset 'tiny'.*model is preset 'small'"):
        ckpt.restore_checkpoint(tmp_path / "c", model=create_model("small"))


def test_corrupt_or_partial_checkpoints_are_reported(tmp_path, state):
    model, v, _, _ = state
    path = ckpt.save_checkpoint(tmp_path / "c", model=model, **v)
    files = sorted(p for p in (path / "state").rglob("*") if p.is_file() and p.stat().st_size)
    victim = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupt: .*modified files"):
        ckpt.restore_checkpoint(path, model=model)
    victim.unlink()
    with pytest.raises(ValueError, match="missing files"):
        ckpt.restore_checkpoint(path, model=model)
    (path / "manifest.json").unlink()
    with pytest.raises(ValueError, match="not a complete jpanocal checkpoint"):
        ckpt.restore_checkpoint(path, model=model)
    with pytest.raises(FileNotFoundError):
        ckpt.restore_checkpoint(tmp_path / "nothing", model=model)


def test_interrupted_save_keeps_the_previous_checkpoint(tmp_path, state, monkeypatch):
    model, v, _, _ = state
    ckpt.save_checkpoint(tmp_path / "c", model=model, **v, step=1)
    real_write = ckpt._write_state

    def dies_midway(state_dir, tree):
        real_write(state_dir, tree)  # the arrays are on disk, the manifest is not
        raise KeyboardInterrupt("power cut")

    monkeypatch.setattr(ckpt, "_write_state", dies_midway)
    bumped = jax.tree_util.tree_map(lambda a: a + 1, v["params"])
    with pytest.raises(KeyboardInterrupt):
        ckpt.save_checkpoint(
            tmp_path / "c", model=model, params=bumped, batch_stats=v["batch_stats"], step=2
        )
    r = ckpt.restore_checkpoint(tmp_path / "c", model=model)
    assert r["step"] == 1 and _equal(r["params"], v["params"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]  # no temporary left behind
    # A save that died between its two renames: the old copy is found.
    (tmp_path / "c").rename(tmp_path / ".c.old")
    assert ckpt.restore_checkpoint(tmp_path / "c", model=model)["step"] == 1
    monkeypatch.setattr(ckpt, "_write_state", real_write)
    ckpt.save_checkpoint(tmp_path / "c", model=model, params=bumped, batch_stats=v["batch_stats"])
    assert _equal(ckpt.restore_checkpoint(tmp_path / "c", model=model)["params"], bumped)
    assert not (tmp_path / ".c.old").exists()


def test_cli_convert_weights(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    import torch_unet_reference as ref

    from jpanocal.cli import main

    tm = ref.TorchUNet((4, 8, 16, 32, 64), 64)
    torch.save({"state_dict": tm.state_dict()}, tmp_path / "w.pth")
    assert (
        main(
            ["convert-weights", str(tmp_path / "w.pth"), str(tmp_path / "out"), "--preset", "tiny"]
        )
        == 0
    )
    r = ckpt.restore_checkpoint(tmp_path / "out", model=create_model("tiny"))
    np.testing.assert_array_equal(
        r["params"]["pred"]["bias"], tm.state_dict()["pred.conv.bias"].numpy()
    )
    assert main(["convert-weights", str(tmp_path / "missing.pth"), str(tmp_path / "o2")]) == 2
    assert "no torch checkpoint" in capsys.readouterr().err
