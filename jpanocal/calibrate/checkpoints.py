"""Saving and resuming a calibration mid-run (orbax, through ``jpanocal.models.checkpoint``)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from jpanocal.calibrate.step import CalibState

__all__ = ["latest_checkpoint", "prune_checkpoints", "read_journal", "restore_state", "save_state"]


def save_state(path: Path, model, state: CalibState, *, journal: dict | None = None) -> Path:
    """Write ``state`` mid-run through ``jpanocal.models.checkpoint`` (orbax, atomic).

    The network goes in as params/batch_stats; the optimiser state, the frozen
    reference network, the skipped and reverted counts and the guard's reference
    coverage ride in the checkpoint's ``opt_state`` tree, the step counter in its
    ``step``. ``journal`` (JSON: the history of the steps so far, online metrics) goes
    in the manifest; :func:`read_journal` gives it back.
    """
    from jpanocal.models import checkpoint

    return checkpoint.save_checkpoint(
        Path(path).absolute(),
        model=model,
        params=state.params,
        batch_stats=state.batch_stats,
        opt_state=_resumable(state),
        step=int(state.step),
        extra={"journal": journal or {}},
    )


def read_journal(path: Path) -> dict:
    """The ``journal`` a :func:`save_state` checkpoint was written with (``{}`` if none)."""
    from jpanocal.models import checkpoint

    return dict(checkpoint.read_manifest(Path(path)).get("extra", {}).get("journal") or {})


def _resumable(state: CalibState) -> dict:
    return {
        "opt": state.opt_state,
        "ref_params": state.ref_params,
        "ref_batch_stats": state.ref_batch_stats,
        "skipped": state.skipped,
        "reverted": state.reverted,
        "coverage0": state.coverage0,
    }


def restore_state(path: Path, model, like: CalibState) -> CalibState:
    """Read a :func:`save_state` checkpoint into the structure of ``like``."""
    from jpanocal.models import checkpoint

    ck = checkpoint.restore_checkpoint(
        Path(path).absolute(), model=model, opt_state_like=_resumable(like)
    )
    extra = ck["opt_state"]
    # orbax hands back numpy leaves (and possibly plain dicts): re-type into ``like``.
    to = lambda tree, ref: jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(ref),
        [
            jnp.asarray(x, jnp.asarray(r).dtype)
            for x, r in zip(
                jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(ref), strict=True
            )
        ],
    )
    return CalibState(
        params=to(ck["params"], like.params),
        batch_stats=to(ck["batch_stats"], like.batch_stats),
        ref_params=to(extra["ref_params"], like.ref_params),
        ref_batch_stats=to(extra["ref_batch_stats"], like.ref_batch_stats),
        opt_state=to(extra["opt"], like.opt_state),
        step=jnp.asarray(ck["step"], jnp.int32),
        skipped=jnp.asarray(extra["skipped"], jnp.int32),
        reverted=jnp.asarray(extra["reverted"], jnp.int32),
        coverage0=jnp.asarray(extra["coverage0"], jnp.float32),
    )


def _steps(folder: Path) -> list[tuple[int, Path]]:
    if not folder.exists():
        return []
    return sorted(
        (int(p.name.split("_")[1]), p)
        for p in folder.iterdir()
        if p.is_dir() and p.name.startswith("step_") and p.name.split("_")[1].isdigit()
    )


def latest_checkpoint(folder: Path) -> Path | None:
    """The ``step_N`` folder with the largest N under ``folder``, or None."""
    steps = _steps(Path(folder))
    return steps[-1][1] if steps else None


def prune_checkpoints(folder: Path, *, keep: int) -> None:
    """Delete all but the ``keep`` latest ``step_N`` folders under ``folder`` (only those:
    nothing else there is touched)."""
    import shutil

    if keep < 1:
        raise ValueError(f"expected keep >= 1, got {keep}")
    for _, path in _steps(Path(folder))[:-keep]:
        shutil.rmtree(path)
