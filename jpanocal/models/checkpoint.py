"""Orbax checkpoints of ``{params, batch_stats, opt_state, step, config}``.

Layout of a checkpoint directory ``path/``::

    path/state/          orbax PyTree checkpoint: {"params", "batch_stats", "opt_state"}
    path/manifest.json   config (model fields + preset), step, opt_state leaf paths,
                         and the SHA-256 of every file under state/

Guarantees:

* **Atomic save.** Everything is written into a sibling temporary directory, the
  manifest last; only then is the directory renamed into place. A save replaces only
  an earlier checkpoint or an empty folder: a file, or a folder holding anything but a
  checkpoint, is refused (``ValueError``) and left as it is. An existing
  checkpoint is first renamed to ``.{name}.old`` and deleted after the swap, so a
  crash at any point leaves either the old or the new checkpoint complete (if it
  dies between the two renames, :func:`restore_checkpoint` falls back to
  ``.{name}.old``).
* **Never half-loaded.** Restore verifies that the manifest exists and that every
  file's hash matches before reading any array, then checks the restored shapes
  against the model. Any mismatch raises ``ValueError`` naming the problem.
* **Wrong preset.** Restoring into a model whose fields differ from the stored
  config raises ``ValueError`` naming both.

``opt_state`` (any optax state pytree) is stored as its flattened leaves; pass an
``opt_state_like`` (e.g. ``tx.init(params)``) to get the pytree back, otherwise
``opt_state`` is returned as ``{leaf path: array}``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jpanocal.models.unet import UNet, model_config

_FORMAT = "jpanocal-checkpoint-1"
#: The top-level names of a checkpoint folder.
CHECKPOINT_FILES = ("state", "manifest.json")


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def _hash_tree(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _to_numpy(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a), tree)


def _leaf_paths(tree) -> tuple[list[str], list[Any], Any]:
    leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [jax.tree_util.keystr(k) for k, _ in leaves], [v for _, v in leaves], treedef


def _write_state(state_dir: Path, tree: dict[str, Any]) -> None:
    _ocp().PyTreeCheckpointer().save(state_dir.resolve(), tree)


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: UNet,
    params: Any,
    batch_stats: Any,
    opt_state: Any = None,
    step: int = 0,
    extra: dict[str, Any] | None = None,
    clean_batch_stats: Any = None,
) -> Path:
    """Atomically write a checkpoint of ``model``'s variables (and optimiser state) to ``path``.

    ``extra`` is any JSON-serialisable metadata stored in the manifest (e.g. the
    training command). ``clean_batch_stats``: a second set of statistics for some of the
    BatchNorm blocks (``{block: {"mean", "var"}}``; the source's shallow ones, which a
    network calibrated by ``ours`` predicts clean images with: ``calibrate.shallow_bn``),
    stored and hashed with the state. Returns the checkpoint directory.
    """
    path = Path(path)
    _check_replaceable(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    opt_paths, opt_leaves, _ = _leaf_paths(opt_state) if opt_state is not None else ([], [], None)
    tree = {
        "params": _to_numpy(params),
        "batch_stats": _to_numpy(batch_stats),
        # Leaves under positional names: orbax keys must be plain identifiers.
        "opt_state": {f"leaf{i:05d}": np.asarray(v) for i, v in enumerate(opt_leaves)},
    }
    if not tree["opt_state"]:
        del tree["opt_state"]
    if clean_batch_stats:
        _check_subset(path, clean_batch_stats, tree["batch_stats"])
        tree["clean_batch_stats"] = _to_numpy(clean_batch_stats)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        tmp.mkdir()
        _write_state(tmp / "state", tree)
        manifest = {
            "format": _FORMAT,
            "config": model_config(model),
            "step": int(step),
            "opt_state": None if opt_state is None else opt_paths,
            "extra": extra or {},
            "files": _hash_tree(tmp / "state"),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        old = path.with_name(f".{path.name}.old")
        if old.exists():
            shutil.rmtree(old)
        if path.exists():
            os.rename(path, old)
        os.rename(tmp, path)
        if old.exists():
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def _check_replaceable(path: Path) -> None:
    """A save replaces only a checkpoint (a folder with a jpanocal manifest) or an empty
    folder: never a file or a folder of someone else's files (issue 18)."""
    if not (path.exists() or path.is_symlink()):
        return
    if not path.is_dir():
        raise ValueError(f"refusing to write a checkpoint over the file {path}")
    entries = sorted(p.name for p in path.iterdir())
    if entries and not _is_checkpoint(path):
        raise ValueError(
            f"refusing to replace {path}: it holds {', '.join(entries[:5])}"
            f"{' ...' if len(entries) > 5 else ''}, not a jpanocal checkpoint"
        )


def _is_checkpoint(path: Path) -> bool:
    try:
        return read_manifest(path).get("format") == _FORMAT
    except (ValueError, OSError):
        return False


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a complete checkpoint; raises ``ValueError`` if it is missing or corrupt."""
    path = Path(path)
    mf = path / "manifest.json"
    if not mf.is_file():
        raise ValueError(
            f"{path} is not a complete jpanocal checkpoint (no manifest.json: "
            "partial or interrupted save?)"
        )
    try:
        manifest = json.loads(mf.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: corrupt manifest.json ({err})") from err
    if manifest.get("format") != _FORMAT:
        raise ValueError(f"{path}: unknown checkpoint format {manifest.get('format')!r}")
    return manifest


def _resolve(path: Path) -> Path:
    if path.exists():
        return path
    old = path.with_name(f".{path.name}.old")
    if (old / "manifest.json").is_file():  # a save died between its two renames
        return old
    raise FileNotFoundError(f"no checkpoint at {path}")


def restore_checkpoint(
    path: str | os.PathLike, *, model: UNet | None = None, opt_state_like: Any = None
) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Returns ``{"params", "batch_stats", "opt_state", "step", "config", "extra",
    "clean_batch_stats"}`` (the last None when the checkpoint holds no second set).
    With ``model``, its fields must match the stored config and every array's shape
    must match the model's variables.
    """
    path = _resolve(Path(path))
    manifest = read_manifest(path)
    config = manifest["config"]
    if model is not None:
        mine = model_config(model)
        if (mine["features"], mine["bottleneck"]) != (config["features"], config["bottleneck"]):
            raise ValueError(
                f"checkpoint {path} holds preset {config['preset']!r} "
                f"(features={tuple(config['features'])}, bottleneck={config['bottleneck']}), "
                f"but the model is preset {mine['preset']!r} "
                f"(features={tuple(mine['features'])}, bottleneck={mine['bottleneck']})"
            )
    state_dir = path / "state"
    found = _hash_tree(state_dir) if state_dir.is_dir() else {}
    expected = manifest["files"]
    missing = sorted(set(expected) - set(found))
    changed = sorted(k for k in expected if k in found and found[k] != expected[k])
    if missing or changed:
        raise ValueError(
            f"checkpoint {path} is corrupt: missing files {missing}, modified files {changed}"
        )
    try:
        tree = _ocp().PyTreeCheckpointer().restore(state_dir.resolve())
    except Exception as err:  # orbax/tensorstore errors vary by version
        raise ValueError(f"checkpoint {path} could not be read: {err}") from err
    params, batch_stats = tree["params"], tree.get("batch_stats", {})
    if model is not None:
        _check_shapes(path, model, params, batch_stats)
    clean = tree.get("clean_batch_stats") or None
    if clean is not None:
        _check_subset(path, clean, batch_stats)
    opt_state = None
    if manifest["opt_state"] is not None:
        stored = tree.get("opt_state", {})
        leaves = [stored[f"leaf{i:05d}"] for i in range(len(manifest["opt_state"]))]
        if opt_state_like is None:
            opt_state = dict(zip(manifest["opt_state"], leaves, strict=True))
        else:
            names, like_leaves, treedef = _leaf_paths(opt_state_like)
            if names != manifest["opt_state"]:
                raise ValueError(
                    f"checkpoint {path}: opt_state structure differs from opt_state_like "
                    f"({len(manifest['opt_state'])} stored leaves, {len(names)} expected)"
                )
            for n, a, b in zip(names, leaves, like_leaves, strict=True):
                if np.shape(a) != np.shape(b):
                    raise ValueError(f"checkpoint {path}: opt_state{n} has shape {np.shape(a)}")
            opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
    return {
        "params": params,
        "batch_stats": batch_stats,
        "opt_state": opt_state,
        "step": manifest["step"],
        "config": config,
        "extra": manifest.get("extra", {}),
        "clean_batch_stats": clean,
    }


def _check_subset(path, stats, batch_stats) -> None:
    """``stats`` must name blocks of ``batch_stats`` with their leaves' shapes."""
    shapes = lambda t: jax.tree_util.tree_map(np.shape, t)  # noqa: E731
    bad = [k for k in stats if k not in batch_stats or shapes(stats[k]) != shapes(batch_stats[k])]
    if bad:
        raise ValueError(
            f"checkpoint {path}: its second BatchNorm statistics do not match the network's "
            f"blocks {sorted(bad)[:5]}"
        )


def _check_shapes(path, model, params, batch_stats) -> None:
    import jax.numpy as jnp

    x = jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32)
    abstract = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), x)
    want = {"params": abstract["params"], "batch_stats": abstract["batch_stats"]}
    got = {"params": params, "batch_stats": batch_stats}
    w_paths, w_leaves, _ = _leaf_paths(want)
    g_paths, g_leaves, _ = _leaf_paths(got)
    if w_paths != g_paths:
        raise ValueError(
            f"checkpoint {path}: variables do not match the model: missing "
            f"{sorted(set(w_paths) - set(g_paths))[:10]}, unexpected "
            f"{sorted(set(g_paths) - set(w_paths))[:10]}"
        )
    bad = [
        f"{p}: {np.shape(g)} != {tuple(w.shape)}"
        for p, g, w in zip(w_paths, g_leaves, w_leaves, strict=True)
        if np.shape(g) != tuple(w.shape)
    ]
    if bad:
        raise ValueError(f"checkpoint {path}: mis-shaped variables: " + "; ".join(bad[:10]))


__all__ = ["CHECKPOINT_FILES", "read_manifest", "restore_checkpoint", "save_checkpoint"]
