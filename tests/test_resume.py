"""Issue 18, ``--resume``: an interrupted ``jpanocal calibrate`` continues from its last
saved state and ends with the same outputs as an uninterrupted run, bit for bit.

The run is interrupted with a Ctrl-C (``KeyboardInterrupt``) raised just after the k-th
state save, which is where a real interruption leaves the run: the steps after the last
save are lost and redone. (The calibration library's own resume is tested in
``tests/test_calibrate*.py``.)
"""

from __future__ import annotations

import csv
import json

import pytest
from _cli_setup import CFG_FLAGS, common, save_small_checkpoint

from jpanocal import cli
from jpanocal.calibrate import loops
from jpanocal.models import checkpoint


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory):
    return save_small_checkpoint(tmp_path_factory.mktemp("ck") / "small")


def _argv(ckpt, out, mode, *extra):
    return [
        "calibrate",
        *common(ckpt),
        *CFG_FLAGS,
        "--mode",
        mode,
        "--save-every",
        "1",
        "--out",
        str(out),
        *extra,
    ]


def _interrupt_after_save(monkeypatch, k):
    real = loops.save_state

    def save_then_interrupt(path, *a, **kw):
        real(path, *a, **kw)
        if path.name == f"step_{k}":
            raise KeyboardInterrupt

    monkeypatch.setattr(loops, "save_state", save_then_interrupt)


@pytest.mark.parametrize("mode, steps", [("offline", 3), ("online", 2)])
def test_interrupted_calibrate_resumes_bit_for_bit(
    small_ckpt, tmp_path, capsys, monkeypatch, mode, steps
):
    full, out = tmp_path / "full", tmp_path / "run"
    assert cli.main(_argv(small_ckpt, full, mode)) == 0
    ref = json.loads((full / "summary.json").read_text())
    assert ref["steps"] == steps and ref["status"] == "ok"

    _interrupt_after_save(monkeypatch, 1)
    assert cli.main(_argv(small_ckpt, out, mode)) == 130
    monkeypatch.undo()
    assert "interrupted" in capsys.readouterr().err
    assert not out.exists()  # nothing published: no outputs of a run half done
    work = tmp_path / ".run.jpanocal"
    assert [p.name for p in (work / "resume" / "states").iterdir()] == ["step_1"]

    # The saved state is never dropped silently: a new run must choose.
    assert cli.main(_argv(small_ckpt, out, mode)) == 2
    assert "pass --resume to continue it" in capsys.readouterr().err
    # ...and a resume with other settings is refused, naming the difference.
    assert cli.main(_argv(small_ckpt, out, mode, "--seed", "3", "--resume")) == 2
    assert "seed" in capsys.readouterr().err

    assert cli.main(_argv(small_ckpt, out, mode, "--resume")) == 0
    # Bit for bit: metrics.csv is written with repr() floats, so equal bytes are equal
    # metrics (before, online (restored from the saved state), after).
    assert (out / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert rows and (mode != "online" or "online_mae" in rows[0])
    got = json.loads((out / "summary.json").read_text())
    assert got["metrics"] == ref["metrics"] and got["history"] == ref["history"]
    assert got["steps"] == steps and got["scale_drift"] == ref["scale_drift"]
    a = checkpoint.restore_checkpoint(full / "checkpoint")["params"]
    b = checkpoint.restore_checkpoint(out / "checkpoint")["params"]
    import jax
    import numpy as np

    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.array_equal, a, b)))
    assert not work.exists()  # the saved state and the lock are gone once published


def test_resume_without_a_saved_state_starts_afresh(small_ckpt, tmp_path):
    # Interrupted before its first save (or never run): --resume is a plain run.
    out = tmp_path / "run"
    assert cli.main(_argv(small_ckpt, out, "offline", "--steps", "1", "--resume")) == 0
    assert json.loads((out / "summary.json").read_text())["steps"] == 1
