"""Online and offline calibration: the host-side loops, batches, splits and schedules.

The library holds the pieces (the step factory, the schedules); these loops drive them
(multinerf's ``train.py`` pattern, kept here because the CLI, the experiments and the
notebooks all run the same two protocols).

Data order and keys are a pure function of ``(seed, step)``: the permutation of an
epoch is drawn from ``fold_in(key, epoch)`` and the key of a step is
``fold_in(key, step)``, so a run resumed from a mid-epoch checkpoint ends with the
same parameters as an uninterrupted one.
"""

from __future__ import annotations

import functools
import logging
import time
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from jpanocal.calibrate.checkpoints import latest_checkpoint, restore_state, save_state
from jpanocal.calibrate.config import CalibConfig
from jpanocal.calibrate.evaluate import evaluate, image_metrics
from jpanocal.calibrate.methods import get_method
from jpanocal.calibrate.network import cached_predict
from jpanocal.calibrate.step import (
    cached_step,
    collapse_warning,
    init_state,
    resync_reference,
    state_variables,
)
from jpanocal.data.io import room_key, split_cameras

log = logging.getLogger("jpanocal.calibrate")

__all__ = [
    "CalibResult",
    "calibrate_offline",
    "calibrate_online",
    "filter_panoramas",
    "make_batch",
    "offline_schedule",
    "room_folder",
    "split_rooms",
]


def _check_panorama(p, h: int | None = None, w: int | None = None) -> str | None:
    """Why a panorama cannot be used, or None if it can."""
    image = np.asarray(p.image)
    if image.ndim != 3 or image.shape[-1] != 3:
        return f"expected image of shape (h, w, 3), got {image.shape}"
    if h is not None and image.shape[:2] != (h, w):
        return f"expected image of shape ({h}, {w}, 3), got {image.shape}"
    if image.shape[0] % 32 or image.shape[1] % 32:
        return f"expected h and w divisible by 32, got {image.shape[:2]}"
    if not np.all(np.isfinite(image)):
        return "image holds NaN or Inf"
    return None


def filter_panoramas(panoramas: Sequence, *, skip_bad: bool) -> list:
    """Drop (and log) unusable panoramas under ``skip_bad``; otherwise raise ``ValueError``."""
    out, hw = [], None
    for i, p in enumerate(panoramas):
        why = _check_panorama(p, *(hw or (None, None)))
        if why is None:
            hw = hw or tuple(np.asarray(p.image).shape[:2])
            out.append(p)
        elif skip_bad:
            log.warning("skipping panorama %d (room %s): %s", i, getattr(p, "room", "?"), why)
        else:
            raise ValueError(f"panorama {i}: {why} (use skip_bad to skip it)")
    return out


def make_batch(
    panoramas: Sequence,
    indices: Sequence[int],
    batch_size: int,
    *,
    aug: Sequence[bool] | None = None,
    with_depth: bool = True,
    source: Sequence | None = None,
    source_indices: Sequence[int] | None = None,
) -> dict:
    """Stack ``panoramas[indices]`` into a batch dict, padded to ``batch_size``.

    Padding repeats the last panorama with ``valid=False`` so that every step has the
    same shape (one compilation) and no padded entry can produce a NaN.
    """
    idx = list(indices)
    n = len(idx)
    if n == 0 or n > batch_size:
        raise ValueError(f"expected 1..{batch_size} indices, got {n}")
    pad = idx + [idx[-1]] * (batch_size - n)
    batch = {
        "image": np.stack([np.asarray(panoramas[i].image, np.float32) for i in pad]),
        "valid": np.arange(batch_size) < n,
    }
    if with_depth:
        batch["depth"] = np.stack([_depth_or_zeros(panoramas[i]) for i in pad])
    # Always present (all False without augmentation): one batch structure, one compile.
    a = list(aug) if aug is not None else [False] * n
    batch["aug"] = np.asarray(a + [False] * (batch_size - n), bool)
    if source is not None:
        sidx = list(source_indices) + [source_indices[-1]] * (batch_size - n)
        batch["src_image"] = np.stack([np.asarray(source[i].image, np.float32) for i in sidx])
        batch["src_depth"] = np.stack([np.asarray(source[i].depth, np.float32) for i in sidx])
    return batch


def _depth_or_zeros(p):
    if p.depth is None:
        return np.zeros(np.asarray(p.image).shape[:2], np.float32)
    return np.asarray(p.depth, np.float32)


def split_rooms(
    panoramas: Sequence, fraction: float, *, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Per-room split of ``panoramas`` into (train indices, held-out indices).

    The one split rule of the project, ``jpanocal.data.io.split_cameras``: rooms keyed by
    ``(meta["area"], room)``, ``max(1, round(fraction · n))`` training cameras per room,
    always leaving a held-out camera in a room of two or more, deterministic in ``seed``
    and independent of the input order. A room with a single panorama trains on it.
    """
    if not 0 < fraction < 1:
        raise ValueError(f"expected split fraction in (0, 1), got {fraction}")
    items = [
        _Item(i, getattr(p, "room", 0), getattr(p, "camera_id", str(i)), getattr(p, "meta", {}))
        for i, p in enumerate(panoramas)
    ]
    train, test = split_cameras(items, fraction, seed=seed)
    return [it.index for it in train], [it.index for it in test]


class _Item(NamedTuple):
    # What split_cameras reads of a panorama, plus its position in the input.
    index: int
    room: Any
    camera_id: Any
    meta: dict


class CalibResult(NamedTuple):
    """What a run returns.

    ``variables``: the calibrated flax variables, or None when offline mode adapted
    several rooms separately (then ``room_variables`` maps each room key,
    ``data.io.room_key``, to its own). ``online``: per-image metrics recorded while
    streaming (predict, then step), in stream order (online mode). ``after``: per-image
    metrics of the final network(s) on the evaluation images, in ``eval_indices`` order,
    and ``after_predictions`` their depth maps ``(n, h, w)``. ``history``: one dict per
    step (offline per-room runs add the ``room``). ``eval_indices``/``train_indices``:
    which input panoramas were evaluated / trained on.
    """

    variables: dict | None
    online: list[dict]
    after: list[dict]
    history: list[dict]
    skipped: int
    steps: int
    timings: dict
    eval_indices: list[int]
    train_indices: list[int]
    room_variables: dict = {}
    after_predictions: np.ndarray | None = None


def _check_source(method, source) -> list | None:
    if not method.source:
        return None
    if not source:
        raise ValueError(
            f"method {method.name!r} needs labelled source-domain panoramas: pass source=[...] "
            "(e.g. jpanocal.data.synthetic.make_panoramas('source', ...))"
        )
    return list(source)


def _floats(metrics: dict) -> dict:
    return {k: float(v) for k, v in metrics.items()}


def _run_steps(
    model,
    state,
    config,
    schedule,
    panoramas,
    *,
    key,
    source,
    progress,
    desc,
    checkpoint_dir=None,
    checkpoint_every=0,
    resume=False,
    stop_after=None,
    before_step=None,
):
    """Drive ``step`` over ``schedule`` (a list of (indices, aug flags, epoch)).

    ``before_step(i, batch_indices, state)`` runs before each step (online metrics).
    Resuming restores the latest checkpoint and skips the steps it already covers.
    """
    method = get_method(config.method)
    step_fn = cached_step(model, config)
    b = config.optim.batch_size
    src_rng_key = jax.random.fold_in(key, 2**20)
    start = 0
    if resume and checkpoint_dir is not None:
        ck = latest_checkpoint(checkpoint_dir)
        if ck is not None:
            state = restore_state(ck, model, state)
            start = int(state.step)
            log.info("resumed from %s at step %d", ck, start)
    history, t_compile, t_steps, warned_collapse = [], None, [], False
    it = range(start, len(schedule))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, unit="step", initial=start, total=len(schedule))
    epoch = schedule[start - 1][2] if start else 0
    for s in it:
        indices, aug, ep = schedule[s]
        if ep != epoch:
            state = resync_reference(state)  # the reference follows the network per epoch
            epoch = ep
        if before_step is not None:
            before_step(s, indices, state)
        src_idx = None
        if method.source:
            r = jax.random.randint(
                jax.random.fold_in(src_rng_key, s), (len(indices),), 0, len(source)
            )
            src_idx = [int(i) for i in np.asarray(r)]
        batch = make_batch(
            panoramas,
            indices,
            b,
            aug=aug if method.augment else None,
            with_depth=True,
            source=source if method.source else None,
            source_indices=src_idx,
        )
        t0 = time.perf_counter()
        state, metrics = step_fn(state, batch, jax.random.fold_in(key, s))
        metrics = _floats(jax.device_get(metrics))
        dt = time.perf_counter() - t0
        if t_compile is None:
            t_compile = dt
        else:
            t_steps.append(dt)
        metrics["step"] = s
        history.append(metrics)
        if not metrics.get("finite", 1.0):
            log.warning("step %d: non-finite loss or gradient, update skipped", s)
        if not warned_collapse and (why := collapse_warning(history)):
            log.warning(why)  # once per run
            warned_collapse = True
        if checkpoint_dir is not None and checkpoint_every and (s + 1) % checkpoint_every == 0:
            save_state(Path(checkpoint_dir) / f"step_{s + 1}", model, state)
        if stop_after is not None and s + 1 >= stop_after:
            break
    timings = {
        "first_step_s (compile + run)": t_compile,
        "step_s_median": float(np.median(t_steps)) if t_steps else None,
        "steps_timed": len(t_steps),
    }
    return state, history, timings


def calibrate_online(
    model,
    variables,
    stream: Sequence,
    config: CalibConfig,
    *,
    key: jax.Array,
    progress: bool = True,
    source: Sequence | None = None,
    checkpoint_dir: Path | None = None,
    checkpoint_every: int = 0,
    resume: bool = False,
    stop_after: int | None = None,
) -> CalibResult:
    """Online calibration over ``stream`` (a sequence of panoramas, in order).

    For each batch of ``config.optim.batch_size`` panoramas: predict with the current
    network, record the metrics against ground truth (when present), then take one
    step — the original's protocol. No augmentation (``n_aug`` is an offline notion).
    ``after`` re-evaluates the final network on the whole stream.
    """
    t_start = time.perf_counter()
    stream = filter_panoramas(stream, skip_bad=config.skip_bad)
    if not stream:
        raise ValueError("expected at least one usable panorama in the stream")
    method = get_method(config.method)
    src = _check_source(method, source)
    b = config.optim.batch_size
    schedule = [
        (list(range(s, min(s + b, len(stream)))), None, e)
        for e in range(config.optim.epochs)
        for s in range(0, len(stream), b)
    ]
    predict = cached_predict(model)
    online: dict[int, dict] = {}

    def before_step(s, indices, state):
        if s >= len(stream) // b + (len(stream) % b > 0):
            return  # only the first pass over the stream is "online"
        x = np.stack([np.asarray(stream[i].image, np.float32) for i in indices])
        pred = np.asarray(predict(state_variables(state), x))
        for i, d in zip(indices, pred, strict=True):
            online[i] = image_metrics(d, stream[i].depth) if stream[i].depth is not None else {}

    state = init_state(variables, config)
    state, history, timings = _run_steps(
        model,
        state,
        config,
        schedule,
        stream,
        key=key,
        source=src,
        progress=progress,
        desc=f"calibrate online ({config.method})",
        checkpoint_dir=checkpoint_dir,
        checkpoint_every=checkpoint_every,
        resume=resume,
        stop_after=stop_after,
        before_step=before_step,
    )
    final = state_variables(state)
    after, after_pred = evaluate(model, final, stream, batch_size=b, progress=progress)
    timings["total_s"] = time.perf_counter() - t_start
    return CalibResult(
        variables=final,
        online=[online.get(i, {}) for i in range(len(stream))],
        after=after,
        history=history,
        skipped=int(state.skipped),
        steps=int(state.step),
        timings=timings,
        eval_indices=list(range(len(stream))),
        train_indices=list(range(len(stream))),
        after_predictions=after_pred,
    )


def offline_schedule(
    train: Sequence[int], n_aug: int, batch_size: int, epochs: int, *, key: jax.Array
) -> list[tuple[list[int], list[bool], int]]:
    """The step list of an offline run: originals plus ``n_aug`` augmented copies of each.

    Each epoch shuffles the ``len(train) · (1 + n_aug)`` entries with a permutation
    drawn from ``fold_in(key, epoch)``: a pure function of the seed.
    """
    entries = [(i, a > 0) for i in train for a in range(1 + n_aug)]
    out = []
    for e in range(epochs):
        perm = np.asarray(jax.random.permutation(jax.random.fold_in(key, e), len(entries)))
        order = [entries[j] for j in perm]
        for s in range(0, len(order), batch_size):
            chunk = order[s : s + batch_size]
            out.append(([i for i, _ in chunk], [a for _, a in chunk], e))
    return out


def calibrate_offline(
    model,
    variables,
    panoramas: Sequence,
    config: CalibConfig,
    *,
    key: jax.Array,
    progress: bool = True,
    source: Sequence | None = None,
    split_seed: int = 0,
    checkpoint_dir: Path | None = None,
    checkpoint_every: int = 0,
    resume: bool = False,
    stop_after: int | None = None,
) -> CalibResult:
    """Offline calibration (paper Sec. 5.1): train on a per-room split, evaluate on the rest.

    ``config.split`` (0.05 or 0.1) of each room's panoramas train, augmented
    ``config.aug.n_aug`` times with ``augment.synthesize`` (inside the step, with the
    current network, as the original); the held-out rest is evaluated afterwards
    (``after``). Methods with ``augment=False`` (``ours-no-aug``) train on the
    originals only.

    ``config.rooms="separate"`` (default, the paper's protocol): every room is adapted
    on its own, starting from ``variables``, with the key ``fold_in(key, crc32(room))``
    and, with several rooms, checkpoints under ``checkpoint_dir/<room>``; so a room calibrated in one call
    with others ends exactly as when calibrated alone. ``stop_after`` counts steps per
    room. ``"pooled"``: one network trained on every room's training panoramas.
    """
    t_start = time.perf_counter()
    panoramas = filter_panoramas(panoramas, skip_bad=config.skip_bad)
    if not panoramas:
        raise ValueError("expected at least one usable panorama")
    if config.rooms not in ("separate", "pooled"):
        raise ValueError(f"expected rooms 'separate' or 'pooled', got {config.rooms!r}")
    run = functools.partial(
        _offline_run,
        model,
        variables,
        config=config,
        progress=progress,
        source=_check_source(get_method(config.method), source),
        split_seed=split_seed,
        checkpoint_every=checkpoint_every,
        resume=resume,
        stop_after=stop_after,
    )
    if config.rooms == "pooled":
        res = run(panoramas, key=key, checkpoint_dir=checkpoint_dir, desc="")
        return res._replace(timings={**res.timings, "total_s": time.perf_counter() - t_start})
    groups: dict[str, list[int]] = {}
    for i, p in enumerate(panoramas):
        groups.setdefault(room_key(p), []).append(i)
    parts = []
    for room in sorted(groups):
        idx = groups[room]
        ck = checkpoint_dir
        if ck is not None and len(groups) > 1:
            ck = Path(ck) / room_folder(room)
        rkey = jax.random.fold_in(key, zlib.crc32(room.encode()) % 2**31)
        res = run([panoramas[i] for i in idx], key=rkey, checkpoint_dir=ck, desc=f" {room}")
        parts.append((room, idx, res))
    return _merge_rooms(parts, time.perf_counter() - t_start)


def room_folder(room: str) -> str:
    """A folder name for a room key (``"area_1/office_3"`` → ``"area_1_office_3"``)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in room).strip("_") or "room"


def _merge_rooms(parts, total_s: float) -> CalibResult:
    """One :class:`CalibResult` from per-room results, indices mapped back to the input."""
    glob = lambda idx, local: [idx[j] for j in local]
    history = [{**h, "room": room} for room, _, r in parts for h in r.history]
    preds = [r.after_predictions for _, _, r in parts if len(r.after)]
    steps = [r.timings.get("step_s_median") for _, _, r in parts]
    steps = [s for s in steps if s is not None]
    timings = {
        "first_step_s (compile + run)": parts[0][2].timings["first_step_s (compile + run)"],
        "step_s_median": float(np.median(steps)) if steps else None,
        "steps_timed": sum(r.timings["steps_timed"] for _, _, r in parts),
        "rooms": len(parts),
        "total_s": total_s,
    }
    return CalibResult(
        variables=parts[0][2].variables if len(parts) == 1 else None,
        online=[],
        after=[row for _, _, r in parts for row in r.after],
        history=history,
        skipped=sum(r.skipped for _, _, r in parts),
        steps=sum(r.steps for _, _, r in parts),
        timings=timings,
        eval_indices=[i for _, idx, r in parts for i in glob(idx, r.eval_indices)],
        train_indices=[i for _, idx, r in parts for i in glob(idx, r.train_indices)],
        room_variables={room: r.variables for room, _, r in parts},
        after_predictions=np.concatenate(preds) if preds else None,
    )


def _offline_run(
    model,
    variables,
    panoramas,
    *,
    config,
    key,
    progress,
    source,
    split_seed,
    checkpoint_dir,
    checkpoint_every,
    resume,
    stop_after,
    desc,
) -> CalibResult:
    """One offline run: one network, trained on the split of ``panoramas``."""
    method = get_method(config.method)
    train, test = split_rooms(panoramas, config.split, seed=split_seed)
    n_aug = config.aug.n_aug if method.augment else 0
    schedule = offline_schedule(
        train,
        n_aug,
        config.optim.batch_size,
        config.optim.epochs,
        key=jax.random.fold_in(key, 2**21),
    )
    state = init_state(variables, config)
    state, history, timings = _run_steps(
        model,
        state,
        config,
        schedule,
        panoramas,
        key=key,
        source=source,
        progress=progress,
        desc=f"calibrate offline ({config.method}){desc}",
        checkpoint_dir=checkpoint_dir,
        checkpoint_every=checkpoint_every,
        resume=resume,
        stop_after=stop_after,
    )
    final = state_variables(state)
    held = [panoramas[i] for i in test]
    after, preds = evaluate(
        model, final, held, batch_size=config.optim.batch_size, progress=progress
    )
    return CalibResult(
        variables=final,
        online=[],
        after=after,
        history=history,
        skipped=int(state.skipped),
        steps=int(state.step),
        timings=timings,
        eval_indices=test,
        train_indices=train,
        after_predictions=preds,
    )
