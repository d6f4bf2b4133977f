"""The persistent compilation cache (issue 19) and the default convolution path.

* ``compile_cache.cache_dir`` honours ``$JPANOCAL_COMPILE_CACHE`` (off values, a folder)
  and ``$XDG_CACHE_HOME``; ``enable`` stores compiled programs there, ``disable`` stops it;
* the ``jpanocal`` command enables it unless ``--no-compile-cache``;
* ``unet.resolve_conv("auto")``: oneDNN where it runs, else XLA's with one log line;
  ``$JPANOCAL_CONV`` fixes the choice (the suite runs with ``default``, conftest.py).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from conftest import restore_suite_cache

from jpanocal import cli, compile_cache
from jpanocal.models import onednn, unet

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_cache_after():
    """Each test starts with the cache off, as a fresh process does, and the suite's own
    cache (conftest.py) comes back after it."""
    compile_cache.disable()
    yield
    restore_suite_cache()


@pytest.mark.parametrize("off", ["0", "off", "False", "no"])
def test_cache_dir_off_values(monkeypatch, off):
    monkeypatch.setenv(compile_cache.ENV, off)
    assert compile_cache.cache_dir() is None
    assert compile_cache.enable() is None


def test_cache_dir_folder_and_xdg_default(monkeypatch, tmp_path):
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "here"))
    assert compile_cache.cache_dir() == tmp_path / "here"
    monkeypatch.delenv(compile_cache.ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.cache_dir() == tmp_path / "xdg" / "jpanocal" / "xla"


def test_enable_stores_compiled_programs_and_disable_stops(tmp_path, no_cache_after):
    folder = compile_cache.enable(path=tmp_path / "xla")
    assert folder == tmp_path / "xla" and compile_cache.enabled() == folder
    # The default threshold skips programs that compile in under 0.2 s; this one is tiny.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

    @jax.jit
    def f(x):
        return jnp.cos(x) * 3.0 + 1.0

    f(jnp.arange(7.0)).block_until_ready()
    stored = list(folder.iterdir())
    assert any(p.name.startswith("jit_f") for p in stored), stored
    compile_cache.disable()
    assert compile_cache.enabled() is None

    @jax.jit
    def g(x):
        return jnp.sin(x) * 5.0

    g(jnp.arange(7.0)).block_until_ready()
    assert not any(p.name.startswith("jit_g") for p in folder.iterdir())


def test_unwritable_folder_leaves_the_cache_off(tmp_path, no_cache_after):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.warns(UserWarning, match="compilation cache left off"):
        assert compile_cache.enable(path=blocker / "xla") is None


def test_the_commands_warning_for_an_unwritable_folder_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    env = {**os.environ, compile_cache.ENV: str(blocker / "xla"), "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # the suite's own (conftest.py): a fresh process
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, "-m", "jpanocal.cli", "demo", "--out", str(tmp_path / "d")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if "compilation cache" in ln]
    assert lines == [lines[0]] and lines[0].startswith(
        "jpanocal demo: warning: compilation cache left off, cannot create"
    ), proc.stderr
    assert "UserWarning" not in proc.stderr and "compile_cache.enable()" not in proc.stderr


def test_the_command_enables_the_cache_unless_told_not_to(monkeypatch, tmp_path, no_cache_after):
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "xla"))
    assert cli.main(["--no-compile-cache", "demo", "--out", str(tmp_path / "a")]) == 0
    assert compile_cache.enabled() is None
    assert cli.main(["demo", "--out", str(tmp_path / "b")]) == 0
    assert compile_cache.enabled() == tmp_path / "xla"


def test_resolve_conv_auto_picks_onednn_where_it_runs(monkeypatch, caplog):
    monkeypatch.delenv(unet.CONV_ENV, raising=False)
    monkeypatch.setattr(unet, "_fallback_said", [])
    monkeypatch.setattr(onednn, "available", lambda: True)
    assert unet.resolve_conv("auto") == unet.resolve_conv(None) == "onednn"
    assert unet.create_model("tiny").conv == "onednn"
    monkeypatch.setattr(onednn, "available", lambda: False)
    monkeypatch.setattr(onednn, "status", lambda: "unavailable: no oneDNN here")
    with caplog.at_level(logging.WARNING, logger="jpanocal"):
        assert unet.resolve_conv("auto") == "default"
        assert unet.create_model("tiny").conv == "default"
    said = [r.getMessage() for r in caplog.records if "oneDNN" in r.getMessage()]
    assert len(said) == 1 and "no oneDNN here" in said[0] and "conv='default'" in said[0]


def test_resolve_conv_explicit_and_env(monkeypatch):
    monkeypatch.setattr(onednn, "available", lambda: True)
    for conv in unet.CONVS:
        assert unet.resolve_conv(conv) == conv
    assert unet.create_model("tiny", conv="default").conv == "default"
    monkeypatch.setenv(unet.CONV_ENV, "default")
    assert unet.resolve_conv("auto") == "default"
    monkeypatch.setenv(unet.CONV_ENV, "cudnn")
    with pytest.raises(ValueError, match="JPANOCAL_CONV"):
        unet.resolve_conv("auto")
    with pytest.raises(ValueError, match="auto"):
        unet.resolve_conv("winograd")
