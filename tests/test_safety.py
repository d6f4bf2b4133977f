"""Issue 18, ``calibrate`` and ``evaluate``: no user file is ever deleted (cases 5–7),
bad arguments fail before any work (cases 8, 10), Ctrl-C exits cleanly (case 11), a
non-finite or collapsed network is never presented as a result (cases 9, 14), and no
command prints a traceback for a user error.

Each test names the issue's case it covers. Cases 1–4 and 12 (``convert-weights``) are
in ``tests/test_safety_checkpoints.py``, ``--resume`` in ``tests/test_resume.py``, the
divergence guard inside the step in ``tests/test_calibrate.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from _cli_setup import CFG_FLAGS, ROOT, H, W, common, save_small_checkpoint

from jpanocal import calibrate as C
from jpanocal import cli, outputs, pipeline


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory):
    return save_small_checkpoint(tmp_path_factory.mktemp("ck") / "small")


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


def _last_err_line(capsys) -> str:
    """The message of a run that got as far as its progress bars (tqdm, on stderr)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert lines[-1].startswith("jpanocal calibrate: error: "), err
    return lines[-1]


@pytest.fixture
def no_work(monkeypatch):
    """Fails a test (the CLI turns the RuntimeError into exit status 1) if the job loads
    a model or data: the refusals under test must come before any work."""
    calls = []

    def forbidden(*a, **k):
        calls.append(a)
        raise RuntimeError("work started before the arguments were checked")

    for name in ("load_model", "load_panoramas"):
        monkeypatch.setattr(pipeline, name, forbidden)
    return calls


# ----------------------------------------------------------------------------
# Cases 5, 7, 8, 10: calibrate's arguments and output are checked before any work
# ----------------------------------------------------------------------------


def _calibrate(ckpt, out, *extra):
    return cli.main(["calibrate", *common(ckpt), *CFG_FLAGS, "--out", str(out), *extra])


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--lr", "nan"], "--lr"),  # case 8
        (["--lr", "inf"], "--lr"),
        (["--lr", "-1"], "--lr"),
        (["--lr", "0"], "--lr"),
        (["--batch-size", "0"], "--batch-size"),  # case 10
        (["--batch-size", "-1"], "--batch-size"),
        (["--n-aug", "-1"], "--n-aug"),
        (["--hole-fill", "-1"], "--hole-fill"),
        (["--prepass", "denoise"], "--prepass"),
        (["--prepass", "none", "--level-threshold", "5"], "--level-threshold"),
        (["--epochs", "0"], "--epochs"),
        (["--steps", "0"], "--steps"),
        (["--steps", "-5"], "--steps"),
        (["--split", "0"], "--split"),
        (["--split", "1"], "--split"),
        (["--split", "1.5"], "--split"),
        (["--rooms", "0"], "--rooms"),
        (["--cameras", "-2"], "--cameras"),
        (["--seed", "-1"], "--seed"),
        (["--save-every", "0"], "--save-every"),
        (["--lr", "fast"], "--lr"),  # argparse's own errors are one line too
        (["--synthetic", "moon"], "unknown domain"),
    ],
)
def test_cases8_10_bad_arguments_fail_before_work(
    small_ckpt, tmp_path, capsys, no_work, flags, needle
):
    assert _calibrate(small_ckpt, tmp_path / "out", *flags) == 2
    assert needle in _err_line(capsys) and not no_work
    assert list(tmp_path.iterdir()) == []  # nothing created, not even the work folder


def test_evaluate_arguments_are_checked_too(small_ckpt, capsys, no_work):
    argv = ["evaluate", "--checkpoint", small_ckpt, "--batch-size", "0"]
    assert cli.main(argv) == 2 and "--batch-size" in _err_line(capsys) and not no_work


def test_case7_an_existing_file_as_out_fails_before_work(small_ckpt, tmp_path, capsys, no_work):
    f = tmp_path / "results"
    f.write_text("precious")
    assert _calibrate(small_ckpt, f) == 2
    assert "existing file" in _err_line(capsys) and not no_work
    assert f.read_text() == "precious" and sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_case5_a_non_empty_out_is_refused_before_work(small_ckpt, tmp_path, capsys, no_work):
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.csv").write_text("an earlier run's")
    assert _calibrate(small_ckpt, out) == 2
    err = _err_line(capsys)
    assert "not empty" in err and "--overwrite" in err
    (out / "notes.txt").write_text("mine")
    assert _calibrate(small_ckpt, out, "--overwrite") == 2
    assert "notes.txt" in _err_line(capsys) and not no_work
    assert (out / "metrics.csv").read_text() == "an earlier run's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # the work folder is gone


def test_case5_a_second_run_on_the_same_out_fails_at_once(small_ckpt, tmp_path, capsys, no_work):
    out = tmp_path / "out"
    # Another run holds the lock (a second open file description: flock conflicts even
    # within one process, as between two).
    with outputs.OutputFolder(out, produces=pipeline.CALIBRATE_OUTPUTS):
        assert _calibrate(small_ckpt, out) == 2
        err = _err_line(capsys)
        assert f"(pid {os.getpid()}) is writing to {out}" in err and not no_work
    assert list(tmp_path.iterdir()) == []  # the first run's lock and work folder are gone


def test_the_lock_is_released_when_its_holder_is_killed(tmp_path):
    out = tmp_path / "out"
    code = (
        "import os, sys; from jpanocal import outputs; "
        f"f = outputs.OutputFolder(__import__('pathlib').Path({str(out)!r}), produces=()); "
        "f.__enter__(); print('locked', flush=True); sys.stdin.read(); os._exit(0)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
    )
    try:
        assert proc.stdout.readline().strip() == b"locked"
        with pytest.raises(ValueError, match="another jpanocal run"):
            outputs.OutputFolder(out, produces=()).__enter__()
    finally:
        proc.kill()  # SIGKILL: no cleanup runs in the holder
        proc.wait(timeout=30)
    with outputs.OutputFolder(out, produces=()) as folder:  # the kernel released the lock
        assert folder.work.is_dir()


# ----------------------------------------------------------------------------
# Case 6: outputs appear as a whole; a killed run leaves no mix and no strays
# ----------------------------------------------------------------------------


def _snapshot(folder):
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_case6_an_interrupted_rewrite_keeps_the_old_outputs(small_ckpt, tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert _calibrate(small_ckpt, out, "--mode", "offline", "--steps", "1") == 0
    before = _snapshot(out)
    assert {"metrics.csv", "summary.json", "before_after.png"} <= set(before)

    def dies(*a, **k):  # after metrics.csv and the checkpoint are written, before the rest
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "before_after_figure", dies)
    argv = ["--mode", "offline", "--steps", "1", "--overwrite", "--seed", "1"]
    assert _calibrate(small_ckpt, out, *argv) == 130
    assert _snapshot(out) == before  # every old file, byte for byte; no new file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_case6_a_killed_run_leaves_old_or_new_and_the_next_run_cleans_up(tmp_path):
    """SIGKILL runs no cleanup: what it leaves is planted here by hand (the names are
    those OutputFolder writes), and the next run on the same output sorts it out."""
    out = tmp_path / "out"
    work = tmp_path / ".out.jpanocal"
    produces = ("a.txt",)
    # Killed while writing: a partial staging folder beside the old outputs.
    out.mkdir()
    (out / "a.txt").write_text("old")
    (work / "tmp-dead").mkdir(parents=True)
    (work / "tmp-dead" / "a.txt").write_text("half")
    with outputs.OutputFolder(out, produces=produces):
        assert not (work / "tmp-dead").exists() and (out / "a.txt").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # Killed between the two renames of the swap: the old outputs moved aside, the new
    # ones complete. The next run finishes the swap: the new outputs, not a mix.
    (work / "old-1").mkdir(parents=True)
    os.rename(out, work / "old-1" / "x")
    os.rename(work / "old-1" / "x", tmp_path / "keep")
    os.rmdir(work / "old-1")
    os.rename(tmp_path / "keep", work / "old-1")
    (work / "tmp-1").mkdir()
    (work / "tmp-1" / "a.txt").write_text("new")
    with outputs.OutputFolder(out, produces=produces):
        assert (out / "a.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # ...and with no complete new outputs, the old ones come back.
    os.makedirs(work)
    os.rename(out, work / "old-2")
    with outputs.OutputFolder(out, produces=produces):
        assert (out / "a.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_publish_never_deletes_files_added_during_the_run(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old")
    with pytest.raises(ValueError, match="gained notes.txt"):
        with outputs.OutputFolder(out, produces=("a.txt",)) as folder:
            folder.check(overwrite=True)
            stage = folder.staging()
            stage.mkdir()
            (stage / "a.txt").write_text("new")
            (out / "notes.txt").write_text("written while the run was going")
            folder.publish(stage)
    assert (out / "notes.txt").exists() and (out / "a.txt").read_text() == "old"
    kept = list((tmp_path / ".out.jpanocal").glob("result-*/a.txt"))
    assert [p.read_text() for p in kept] == ["new"]


# ----------------------------------------------------------------------------
# Cases 9 and 14: a non-finite or collapsed network is not presented as the result
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("how", ["collapsed", "non-finite", "never-updated"])
def test_case9_a_failed_calibration_writes_no_checkpoint(
    small_ckpt, tmp_path, capsys, monkeypatch, how
):
    """The step's guard reverts each bad update (tests/test_calibrate.py); this is the
    pipeline's check of the finished network, fed each kind of failed result."""
    real = C.calibrate_offline

    def failed(model, variables, *a, **k):
        res = real(model, variables, *a, **k)
        v = res.variables
        if how == "collapsed":  # the guard missed it: zero depth on the evaluation images
            return res._replace(after_predictions=np.zeros_like(res.after_predictions))
        if how == "non-finite":
            bias = v["params"]["pred"]["bias"]
            v = {
                **v,
                "params": {**v["params"], "pred": {**v["params"]["pred"], "bias": bias * np.nan}},
            }
            return res._replace(variables=v)
        return res._replace(history=[{**h, "accepted": 0.0} for h in res.history])

    monkeypatch.setattr(C, "calibrate_offline", failed)
    out = tmp_path / "out"
    assert _calibrate(small_ckpt, out, "--mode", "offline", "--steps", "1") == 3
    err = _last_err_line(capsys)
    assert "not a usable result" in err and "no checkpoint" in err
    assert not (out / "checkpoint").exists() and (out / "metrics.csv").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["checkpoint_out"] is None
    word = {"collapsed": "collapsed", "non-finite": "NaN", "never-updated": "no update"}[how]
    assert word in summary["failures"][""]


def test_case14_evaluate_refuses_a_non_finite_checkpoint(tmp_path, capsys, monkeypatch):
    import jax

    def nan_head(v):  # one array NaN, as a diverged run would leave (before the guard)
        v = jax.tree_util.tree_map(np.asarray, v)
        v["params"]["pred"]["bias"] = np.full_like(v["params"]["pred"]["bias"], np.nan)
        return v

    path = save_small_checkpoint(tmp_path / "nan", transform=nan_head)
    loaded = []
    monkeypatch.setattr(pipeline, "load_panoramas", lambda *a, **k: loaded.append(a))
    argv = ["evaluate", "--checkpoint", path, "--height", str(H), "--width", str(W)]
    assert cli.main(argv) == 2
    err = _err_line(capsys)
    assert "non-finite weights" in err and "pred" in err and not loaded


# ----------------------------------------------------------------------------
# Case 11 and the traceback rule: Ctrl-C and unexpected errors
# ----------------------------------------------------------------------------


def test_case11_ctrl_c_during_compilation_exits_130_at_once(tmp_path):
    out = tmp_path / "out"
    argv = ["calibrate", "--checkpoint", "synthetic-small", *common("x")[2:], *CFG_FLAGS]
    argv += ["--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    env.pop("JPANOCAL_DEBUG", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "jpanocal.cli", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=ROOT,
    )
    err = bytearray()
    started = threading.Event()

    def read():
        while chunk := proc.stderr.read1(4096):
            err.extend(chunk)
            if b"calibrate offline" in err:  # the progress bar: the first step compiles now
                started.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert started.wait(timeout=240), bytes(err).decode(errors="replace")
        time.sleep(1.0)  # well inside the first step's compilation (tens of seconds)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60)
    finally:
        proc.kill()
    reader.join(timeout=10)
    text = bytes(err).decode(errors="replace")
    assert rc == 130, text
    assert "Traceback" not in text and "Segmentation" not in text
    assert text.strip().splitlines()[-1] == "jpanocal calibrate: interrupted", text
    assert not out.exists()


def test_unexpected_errors_are_one_line_and_debug_shows_the_traceback(
    tmp_path, capsys, monkeypatch
):
    def broken(*a, **k):
        raise TypeError("a bug")

    monkeypatch.setattr(pipeline, "run_evaluate", broken)
    argv = ["evaluate", "--height", str(H), "--width", str(W)]
    assert cli.main(argv) == 1
    err = _err_line(capsys)
    assert "unexpected TypeError: a bug" in err and "--debug" in err
    with pytest.raises(TypeError):
        cli.main(["--debug", *argv])
    with pytest.raises(TypeError):
        cli.main([*argv, "--debug"])
    monkeypatch.setenv("JPANOCAL_DEBUG", "1")
    with pytest.raises(ValueError, match="--lr"):
        cli.main(["calibrate", "--lr", "nan", "--out", str(tmp_path / "x")])
