"""JAX's persistent compilation cache, on by default for the ``jpanocal`` command (issue 19).

Compilation dominates a short run: the main job's first calibration step compiles for
tens of seconds. JAX can store compiled programs on disk and load them in later
processes, but only programs without host callbacks; the calibration step is split so
that it has none (``calibrate.step.make_step``). The ``jpanocal`` command calls
:func:`enable` before it runs a subcommand; library users (notebooks, scripts) call it
themselves::

    import jpanocal.compile_cache
    jpanocal.compile_cache.enable()          # the default folder
    jpanocal.compile_cache.enable(path="/scratch/xla")

Where: ``$JPANOCAL_COMPILE_CACHE`` if it names a folder, else
``$XDG_CACHE_HOME/jpanocal/xla`` (``~/.cache/jpanocal/xla``). JAX keys every entry on
the program, the jax/jaxlib versions, the backend and its flags, so one folder serves
every version safely; delete it to reclaim the space.

Off: ``jpanocal --no-compile-cache …``, or ``JPANOCAL_COMPILE_CACHE=0`` (also ``off``,
``false``, ``no``). The test suite turns it off (tests/conftest.py) unless asked.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ENV", "MIN_COMPILE_SECONDS", "cache_dir", "disable", "enable", "enabled"]

#: Environment variable: ``0``/``off``/``false``/``no`` disables, a path sets the folder.
ENV = "JPANOCAL_COMPILE_CACHE"
#: Programs that compile faster than this are not stored (JAX's default is 1 s); the main
#: job's evaluation and prediction programs compile in 0.2–1 s each.
MIN_COMPILE_SECONDS = 0.2
_OFF = ("0", "off", "false", "no")


def cache_dir() -> Path | None:
    """The folder :func:`enable` would use, or None when the environment turns it off."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in _OFF:
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or Path.home() / ".cache"
    return Path(base) / "jpanocal" / "xla"


def enable(*, path: str | os.PathLike | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on; returns its folder (None: left off).

    ``path`` None takes :func:`cache_dir` (which honours ``$JPANOCAL_COMPILE_CACHE``,
    including its "off" values). A folder that cannot be created leaves the cache off
    with one warning: a read-only home must not stop a run.
    """
    import jax

    folder = Path(path).expanduser() if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        import warnings

        warnings.warn(
            f"jpanocal: compilation cache left off, cannot create {folder}: {err}",
            stacklevel=2,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _reset()
    return folder


def disable() -> None:
    """Turn the persistent cache off again for this process."""
    import jax

    jax.config.update("jax_compilation_cache_dir", None)
    _reset()


def enabled() -> Path | None:
    """The folder JAX stores compiled programs in now, or None."""
    import jax

    value = jax.config.jax_compilation_cache_dir
    return Path(value) if value else None


def _reset() -> None:
    # JAX initialises its cache once per process, at the first compilation; a folder
    # set (or unset) later takes effect only after a reset.
    from jax.experimental.compilation_cache import compilation_cache as cc

    cc.reset_cache()
