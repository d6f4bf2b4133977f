"""Strict JAX settings for the whole suite.

* implicit rank promotion raises (equinox/dm_pix practice);
* float32 throughout (x64 stays off, as in the library);
* jaxtyping annotations are checked at run time in ``tests/test_annotations.py``,
  which imports the pure-function modules under the jaxtyping + beartype hook in a
  subprocess. The hook is not installed here: it would replace the library's own
  ``ValueError`` messages, which are part of the contract, by ``TypeCheckError``.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The jpanocal command stores compiled programs in ~/.cache/jpanocal/xla by default
# (jpanocal.compile_cache); tests keep the user's folder clean unless asked.
os.environ.setdefault("JPANOCAL_COMPILE_CACHE", "0")
# conv="auto" (create_model, jpanocal calibrate) picks oneDNN where it builds; the suite
# keeps XLA's convolutions so that its tolerances stay those of one implementation
# (tests/test_onednn.py compares the two; tests/test_compile_cache.py the choice).
os.environ.setdefault("JPANOCAL_CONV", "default")

import shutil  # noqa: E402
import tempfile  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

from jpanocal import compile_cache  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)

# One persistent compilation cache for the whole run, in a fresh temporary folder: many
# tests compile the same program (the same step of the same tiny network at the same
# size) in separate jit objects or in the other xdist worker, and load it from there
# instead of compiling it again. The first process to import this file (pytest's main
# process) makes the folder; the workers it starts inherit the variable. Each run starts
# empty, so no test depends on an earlier run. ``JPANOCAL_SUITE_CACHE=0`` turns it off.
SUITE_CACHE_ENV = "JPANOCAL_SUITE_CACHE"
_MADE_CACHE = SUITE_CACHE_ENV not in os.environ
if _MADE_CACHE:
    os.environ[SUITE_CACHE_ENV] = tempfile.mkdtemp(prefix="jpanocal-suite-xla-")


def suite_cache() -> str | None:
    """The run's cache folder, or None when it is turned off."""
    value = os.environ.get(SUITE_CACHE_ENV, "0")
    return None if value.lower() in ("0", "off", "false", "no") else value


def restore_suite_cache() -> None:
    """Back to the run's cache (tests/test_compile_cache.py moves and stops it)."""
    compile_cache.disable()
    if suite_cache() is not None:
        compile_cache.enable(path=suite_cache())


restore_suite_cache()
if suite_cache() is not None:
    # Subprocesses (notebook kernels, the command run as a program) read JAX's own
    # variables at import: the same folder and thresholds as compile_cache.enable.
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", suite_cache())
    os.environ.setdefault(
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(compile_cache.MIN_COMPILE_SECONDS)
    )
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


def pytest_unconfigure(config):
    if _MADE_CACHE and not hasattr(config, "workerinput") and suite_cache() is not None:
        shutil.rmtree(suite_cache(), ignore_errors=True)


@pytest.fixture(params=[False, True], ids=["eager", "jit"])
def maybe_jit(request):
    """Run a test body both with and without ``jax.jit`` (STYLE.md §7)."""

    def wrap(fn, **kwargs):
        return jax.jit(fn, **kwargs) if request.param else fn

    return wrap


@pytest.fixture(autouse=True)
def _kdtree_backend(request, monkeypatch):
    """``@pytest.mark.kdtree_backend(name)`` (tests/_params.py) sets ``$JPANOCAL_KDTREE``;
    unmarked tests run with the variable unset (pykdtree when installed)."""
    mark = request.node.get_closest_marker("kdtree_backend")
    if mark is not None:
        monkeypatch.setenv("JPANOCAL_KDTREE", mark.args[0])
    else:
        monkeypatch.delenv("JPANOCAL_KDTREE", raising=False)
