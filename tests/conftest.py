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

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)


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
