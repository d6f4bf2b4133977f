"""Online and offline calibration: the host-side loops (batches, splits and schedules are
in ``calibrate.batches``, re-exported here).

The library holds the pieces (the step factory, the schedules); these loops drive them
(multinerf's ``train.py`` pattern, kept here because the CLI, the experiments and the
notebooks all run the same two protocols).

Data order and keys are a pure function of ``(seed, step)``: the permutation of an
epoch is drawn from ``fold_in(key, epoch)`` and the key of a step is
``fold_in(key, step)``, so a run resumed from a mid-epoch checkpoint ends with the
same parameters as an uninterrupted one. Each saved state carries the run's history
(and, online, the metrics recorded so far), so the resumed run also returns the same
``history`` and ``online`` rows.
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

from jpanocal.calibrate.batches import (
    filter_panoramas,
    make_batch,
    offline_schedule,
    room_folder,
    split_rooms,
)
from jpanocal.calibrate.checkpoints import (
    latest_checkpoint,
    prune_checkpoints,
    read_journal,
    restore_state,
    save_state,
)
from jpanocal.calibrate.config import CalibConfig
from jpanocal.calibrate.evaluate import (
    by_verdict,
    evaluate,
    image_metrics,
    level_panoramas_of,
    unlevel,
)
from jpanocal.calibrate.methods import get_method
from jpanocal.calibrate.network import cached_predict
from jpanocal.calibrate.shallow_bn import (
    clean_verdicts,
    noise_prepass,
    resolve_impulse_threshold,
    resolve_noise_threshold,
    with_statistics,
)
from jpanocal.calibrate.step import (
    cached_step,
    collapse_warning,
    init_state,
    resync_reference,
    state_variables,
    with_batch_stats,
)
from jpanocal.data.io import room_key

log = logging.getLogger("jpanocal.calibrate")

# The batch, split and schedule pieces live in calibrate.batches; re-exported here.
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


class CalibResult(NamedTuple):
    """What a run returns.

    ``variables``: the calibrated flax variables, or None when offline mode adapted
    several rooms separately (then ``room_variables`` maps each room key,
    ``data.io.room_key``, to its own). ``online``: per-image metrics recorded while
    streaming (predict, then step), in stream order (online mode), with the prediction's
    ``scale_free_mae`` and ``log_depth`` (``evaluate.image_metrics(scale=True)``: the rows
    keep no depth maps, so this is where their scale is kept). ``after``: per-image
    metrics of the final network(s) on the evaluation images, in ``eval_indices`` order,
    and ``after_predictions`` their depth maps ``(n, h, w)``. ``history``: one dict per
    step (offline per-room runs add the ``room``), the steps before a resume included.
    ``skipped``/``reverted``: updates not applied (non-finite loss or gradient) / undone
    by the divergence guard (``calibrate.step``). ``eval_indices``/``train_indices``:
    which input panoramas were evaluated / trained on. ``prepass``: with the
    ``"noise_gate"`` pre-pass (``CalibConfig.prepasses``), one dict per adapted network (offline rooms: with their
    ``room``) of :func:`~jpanocal.calibrate.shallow_bn.noise_prepass`'s gate: the images'
    ``noise_sigma`` and ``impulse_fraction`` with their thresholds, whether it ``fired``
    (and for which ``reasons``) and the ``layers`` re-estimated. ``upright``: with the
    ``"level"`` pre-pass, one dict per input panorama (``index``) of
    :func:`jpanocal.upright.level` run by the *final* network (as its checkpoint
    predicts): the estimated ``tilt`` (degrees), whether it ``fired`` (the panorama was
    scored and written levelled, its predictions rotated back) and the ``rotation``. The
    steps trained on the panoramas as the starting network levelled them. ``clean``: where
    the noise gate fired (and ``config.noise_per_image``), how the network(s) choose
    statistics per image (``evaluate.predict_chosen``'s ``clean``: the source's shallow
    ``stats`` and the gate's thresholds), which ``after`` was predicted with and the
    calibrated checkpoint carries; None otherwise.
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
    reverted: int = 0
    prepass: tuple = ()
    upright: tuple = ()
    clean: dict | None = None


def _choice(method, config, source, prepass) -> dict | None:
    """``CalibResult.clean`` of a run whose gate records are ``prepass`` and whose network
    started from ``source``: the source's statistics of the blocks the gate re-estimated,
    with its thresholds; None where no gate fired or ``config.noise_per_image`` is off."""
    fired = [info for info in prepass if info["fired"]]
    if not (config.gates and config.noise_per_image and fired):
        return None
    layers = sorted({k for info in fired for k in info["layers"]})
    return {
        "stats": {k: source["batch_stats"][k] for k in layers},
        "threshold": float(fired[0]["threshold"]),
        "impulse_threshold": float(fired[0]["impulse_threshold"]),
    }


def _verdicts(panoramas, clean) -> np.ndarray | None:
    """Each panorama's own noise verdict under ``clean``'s thresholds (None without one)."""
    if clean is None or not panoramas:
        return None
    return clean_verdicts(np.stack([np.asarray(p.image, np.float32) for p in panoramas]), clean)


def _clean_variables(variables, clean) -> dict | None:
    return None if clean is None else with_statistics(variables, clean["stats"])


def _level(
    model, variables, method, config, panoramas, *, clean_variables=None, noisy=None
) -> tuple[list, list, tuple]:
    """The levelling pre-pass: tilted cameras levelled by the network ``variables`` (before the
    first step, the network the steps start from; at the end, the final one):
    ``(panoramas', rotations, infos)``, each panorama's image
    levelled where :func:`jpanocal.upright.level` fires (its depth, for scoring, stays in
    the camera's frame) and its rotation (None where it did not fire). Without the ``"level"`` pre-pass:
    ``(panoramas, [None, ...], ())``.
    ``clean_variables`` (with ``noisy``, each panorama's own verdict): the panoramas read
    as clean are levelled by that network instead (:func:`~jpanocal.calibrate.evaluate.
    by_verdict`)."""
    if not config.levels or not panoramas:
        return list(panoramas), [None] * len(panoramas), ()

    def run(v, idx):
        out, rotations, infos = level_panoramas_of(
            model,
            v,
            [panoramas[i] for i in idx],
            iterations=config.upright_iterations,
            threshold=config.upright_threshold,
        )
        return list(zip(out, rotations, infos, strict=True))

    parts = by_verdict(
        noisy if noisy is not None else [True] * len(panoramas), variables, clean_variables, run
    )
    out, rotations, infos = (list(t) for t in zip(*parts, strict=True))
    log.info(
        "levelling: %d of %d panoramas tilted beyond %.0f°",
        sum(R is not None for R in rotations),
        len(rotations),
        config.upright_threshold,
    )
    return out, rotations, tuple({**info, "index": i} for i, info in enumerate(infos))


def _prepass(model, variables, method, config, images, *, quiet=False) -> tuple[dict, tuple]:
    """The noise-gate pre-pass on the images the run trains on (before the first step):
    ``(variables, (info,))``; without the ``"noise_gate"`` pre-pass ``(variables, ())``.
    ``quiet``: no log line (the online gate logs its verdict once)."""
    if not config.gates:
        return variables, ()
    threshold = resolve_noise_threshold(threshold=config.noise_threshold)
    impulse = resolve_impulse_threshold(threshold=config.impulse_threshold)
    x = np.stack([np.asarray(im, np.float32) for im in images])
    new, info = noise_prepass(
        model,
        variables,
        x,
        threshold=threshold,
        impulse_threshold=impulse,
        levels=config.shallow_levels,
        blend=config.noise_blend,
    )
    if not quiet:
        _log_gate(info)
    return new, (info,)


def _log_gate(info: dict) -> None:
    where = ""
    if "batches_read" in info:  # online: the batches read as they arrived
        where = f", {info['batches_read']} batches read"
        where += f", fired on batch {info['batch']}" if info["fired"] else ""
    log.info(
        "noise gate: σ %.4f (threshold %.4f), impulses %.5f (threshold %.5f)%s%s",
        info["noise_sigma"],
        info["threshold"],
        info["impulse_fraction"],
        info["impulse_threshold"],
        where,
        f": re-estimated {len(info['layers'])} shallow BatchNorm blocks (weight {info['alpha']:.2f})"
        if info["fired"]
        else "",
    )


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


def _online_gate(
    model, variables, method, config, stream, batches
) -> tuple[int | None, dict, tuple]:
    """The noise gate on a stream, read batch by batch as the batches arrive (the
    first pass): ``(k, variables', (info,))``. ``k`` is the first batch whose images the
    gate finds noisy (None: none), ``variables'`` the network the stream starts from with
    its shallow statistics re-estimated on that batch (``variables`` when none fires), and
    ``info`` the gate's record of that batch (of the first batch when none fires), with
    its ``batch`` index and the ``batches_read``. Without the pre-pass: ``(None, variables, ())``.

    The gate reads only images (their noise σ and impulses), and the re-estimation the
    network the stream starts from, as the levelling does, so both are made up front and
    what a gate on arrival would give is known before the first step."""
    if not config.gates:
        return None, variables, ()
    first = None
    for k, indices in enumerate(batches):
        images = [stream[i].image for i in indices]
        new, (info,) = _prepass(model, variables, method, config, images, quiet=True)
        if first is None:
            first = info
        if info["fired"]:
            info = {**info, "batch": k, "batches_read": k + 1}
            _log_gate(info)
            return k, new, (info,)
    info = {**first, "batch": 0, "batches_read": len(batches)}
    _log_gate(info)
    return None, variables, (info,)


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
    checkpoint_keep=None,
    resume=False,
    stop_after=None,
    before_step=None,
    journal=None,
    swap=None,
):
    """Drive ``step`` over ``schedule`` (a list of (indices, aug flags, epoch)).

    ``before_step(i, batch_indices, state)`` runs before each step (online metrics).
    ``swap`` ``(k, fn)``: before step ``k`` (and before its ``before_step``) the state
    becomes ``fn(state)`` (the online noise gate firing on batch ``k``); a run resumed
    past ``k`` restores a state that already holds it.
    The state is saved every ``checkpoint_every`` steps and after the last one, keeping
    the ``checkpoint_keep`` latest (all if None). ``journal`` (a JSON-able dict the
    caller fills) and the history are saved with it. Resuming restores the latest
    checkpoint, its history and journal, and skips the steps it already covers.
    """
    journal = {} if journal is None else journal
    method = get_method(config.method)
    step_fn = cached_step(model, config)
    b = config.optim.batch_size
    src_rng_key = jax.random.fold_in(key, 2**20)
    start, history = 0, []
    if resume and checkpoint_dir is not None:
        ck = latest_checkpoint(checkpoint_dir)
        if ck is not None:
            state = restore_state(ck, model, state)
            start = int(state.step)
            saved = read_journal(ck)
            history = list(saved.pop("history", []))
            journal.update(saved)
            log.info("resumed from %s at step %d", ck, start)
    t_compile, t_steps, warned_collapse, warned_revert = None, [], False, False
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
        if swap is not None and s == swap[0]:
            state = swap[1](state)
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
        elif not metrics.get("accepted", 1.0) and not warned_revert:
            log.warning(_revert_reason(s, metrics))  # once per run; the count is in the result
            warned_revert = True
        if not warned_collapse and (why := collapse_warning(history)):
            log.warning(why)  # once per run
            warned_collapse = True
        due = checkpoint_every and ((s + 1) % checkpoint_every == 0 or s + 1 == len(schedule))
        if checkpoint_dir is not None and due:
            path = Path(checkpoint_dir) / f"step_{s + 1}"
            save_state(path, model, state, journal={**journal, "history": history})
            if checkpoint_keep:
                prune_checkpoints(checkpoint_dir, keep=checkpoint_keep)
        if stop_after is not None and s + 1 >= stop_after:
            break
    timings = {
        "first_step_s (compile + run)": t_compile,
        "step_s_median": float(np.median(t_steps)) if t_steps else None,
        "steps_timed": len(t_steps),
    }
    return state, history, timings


def _saving(checkpoint_dir, checkpoint_every, checkpoint_keep, resume, stop_after) -> dict:
    """The checkpoint and resume arguments of :func:`_run_steps`, as keywords."""
    return {
        "checkpoint_dir": checkpoint_dir,
        "checkpoint_every": checkpoint_every,
        "checkpoint_keep": checkpoint_keep,
        "resume": resume,
        "stop_after": stop_after,
    }


def _revert_reason(s: int, metrics: dict) -> str:
    if not metrics.get("params_finite", 1.0):
        why = "the updated parameters hold NaN or Inf"
    else:
        why = (
            f"the updated network predicts valid depth on {metrics.get('coverage_after', 0):.0%} "
            "of the pixels, below half the first step's (a collapse towards zero depth)"
        )
    return (
        f"step {s}: update reverted by the divergence guard: {why}; the learning rate may "
        "be too high (further reverts are counted, not logged)"
    )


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
    checkpoint_keep: int | None = None,
    resume: bool = False,
    stop_after: int | None = None,
) -> CalibResult:
    """Online calibration over ``stream`` (a sequence of panoramas, in order).

    For each batch of ``config.optim.batch_size`` panoramas: predict with the current
    network, record the metrics against ground truth (when present), then take one
    step — the original's protocol. No augmentation (``n_aug`` is an offline notion).
    ``after`` re-evaluates the final network on the whole stream.

    The noise gate (``"noise_gate"`` in ``config.prepasses``) reads the stream batch by batch as it arrives: at the first
    batch whose images are noisy (a camera that turns noisy mid-stream, say in a dark
    corridor), the shallow BatchNorm statistics are re-estimated on that batch and kept
    for the rest of the stream; the batches before it are predicted and trained on with
    the source's. ``prepass`` records that batch (``batch``) and how many were read.
    A network whose gate already fired starts from ``shallow_bn.ungated`` (see
    :func:`calibrate_offline`).

    With ``checkpoint_dir``, the state is saved there every ``checkpoint_every`` steps
    and after the last one (``step_N`` folders, the ``checkpoint_keep`` latest kept);
    ``resume=True`` continues from the latest and returns what the uninterrupted run
    would have (history and online rows included).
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
    # Saved with each state (JSON keys are strings), so a resumed run keeps them.
    journal: dict[str, Any] = {"online": {}}

    def before_step(s, indices, state):
        if s >= len(stream) // b + (len(stream) % b > 0):
            return  # only the first pass over the stream is "online"
        x = np.stack([np.asarray(stream[i].image, np.float32) for i in indices])
        v = state_variables(state)
        if clean is not None and s >= gate_at:  # the gated statistics, chosen per image
            pred = np.stack(
                by_verdict(
                    noisy[indices],
                    v,
                    _clean_variables(v, clean),
                    lambda v, idx: _predict_rows(predict, v, x, idx),
                )
            )
        else:
            pred = np.asarray(predict(v, x))
        if any(rotations[i] is not None for i in indices):
            pred = unlevel(pred, [rotations[i] for i in indices])
        for i, d in zip(indices, pred, strict=True):
            depth = stream[i].depth
            row = image_metrics(d, depth, scale=True) if depth is not None else {}
            journal["online"][str(i)] = row

    first_pass = [indices for indices, _, e in schedule if e == 0]
    gate_at, gated, prepass = _online_gate(model, variables, method, config, stream, first_pass)
    # Each panorama is levelled from itself alone by the network the stream starts from,
    # after the gate from the batch where it fires on, so doing it up front is what a
    # levelling on arrival would give.
    originals = list(stream)
    clean = _choice(method, config, variables, prepass)
    noisy = _verdicts(originals, clean)
    cut = len(stream) if gate_at is None else first_pass[gate_at][0]
    before, rot_before, _ = _level(model, variables, method, config, stream[:cut])
    after, rot_after, _ = _level(
        model,
        gated,
        method,
        config,
        stream[cut:],
        clean_variables=_clean_variables(gated, clean),
        noisy=None if noisy is None else noisy[cut:],
    )
    stream, rotations = before + after, rot_before + rot_after
    state = init_state(gated if gate_at == 0 else variables, config)
    swap = (gate_at, lambda st: with_batch_stats(st, gated["batch_stats"])) if gate_at else None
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
        before_step=before_step,
        journal=journal,
        swap=swap,
        **_saving(checkpoint_dir, checkpoint_every, checkpoint_keep, resume, stop_after),
    )
    res = _result(
        model,
        state,
        history,
        timings,
        originals,
        batch_size=b,
        progress=progress,
        online=[journal["online"].get(str(i), {}) for i in range(len(stream))],
        eval_indices=list(range(len(stream))),
        train_indices=list(range(len(stream))),
        prepass=prepass,
        level=(method, config),
        clean=clean,
    )
    timings["total_s"] = time.perf_counter() - t_start
    return res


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
    checkpoint_keep: int | None = None,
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

    ``variables`` of a network whose gate fired (a loaded checkpoint whose meta carries
    ``shallow_bn.CLEAN_KEY``): pass ``shallow_bn.ungated(variables, meta)[0]``, as the
    calibrate job does, so that this run's gate decides from the source's statistics
    (from the gated ones, a gate that fires again keeps the old noise's statistics as
    the "source" set, and a silent one trains clean images through them).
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
        checkpoint_keep=checkpoint_keep,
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
        reverted=sum(r.reverted for _, _, r in parts),
        steps=sum(r.steps for _, _, r in parts),
        timings=timings,
        eval_indices=[i for _, idx, r in parts for i in glob(idx, r.eval_indices)],
        train_indices=[i for _, idx, r in parts for i in glob(idx, r.train_indices)],
        room_variables={room: r.variables for room, _, r in parts},
        after_predictions=np.concatenate(preds) if preds else None,
        prepass=tuple({**info, "room": room} for room, _, r in parts for info in r.prepass),
        upright=tuple(
            {**info, "index": idx[info["index"]]} for _, idx, r in parts for info in r.upright
        ),
        clean=next((r.clean for _, _, r in parts if r.clean is not None), None),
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
    checkpoint_keep,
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
    if method.trains == "none":  # no adaptation: nothing to step (the pre-passes still run)
        schedule = []
    source_variables = variables
    variables, prepass = _prepass(
        model, variables, method, config, [panoramas[i].image for i in train]
    )
    originals = list(panoramas)
    clean = _choice(method, config, source_variables, prepass)
    panoramas, _, _ = _level(
        model,
        variables,
        method,
        config,
        panoramas,
        clean_variables=_clean_variables(variables, clean),
        noisy=_verdicts(originals, clean),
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
        **_saving(checkpoint_dir, checkpoint_every, checkpoint_keep, resume, stop_after),
    )
    return _result(
        model,
        state,
        history,
        timings,
        originals,
        batch_size=config.optim.batch_size,
        progress=progress,
        online=[],
        eval_indices=test,
        train_indices=train,
        prepass=prepass,
        level=(method, config),
        clean=clean,
    )


def _predict_rows(predict, variables, x, idx) -> list:
    """``predict(variables, x[idx])`` as rows, padded to ``x``'s batch (one compilation)."""
    xi = x[idx]
    if len(idx) < len(x):
        xi = np.concatenate([xi, np.repeat(xi[-1:], len(x) - len(idx), 0)], 0)
    return list(np.asarray(predict(variables, xi))[: len(idx)])


def _result(
    model,
    state,
    history,
    timings,
    panoramas,
    *,
    batch_size,
    progress,
    online,
    eval_indices,
    train_indices,
    prepass=(),
    level=None,
    clean=None,
) -> CalibResult:
    """The :class:`CalibResult` of one run: the final network evaluated on
    ``panoramas[eval_indices]``. With ``level=(method, config)`` of a config with the
    ``"level"`` pre-pass, the final network levels every panorama of the run (as its checkpoint
    predicts: ``meta["upright"]``), and the held-out ones are scored on their levelled
    images, the predictions rotated back. With ``clean`` (:func:`_choice`), both are done
    per image with the statistics its own verdict asks for, as the checkpoint predicts."""
    final = state_variables(state)
    clean_final, noisy = _clean_variables(final, clean), _verdicts(panoramas, clean)
    levelled, rotations, upright = (
        _level(model, final, *level, panoramas, clean_variables=clean_final, noisy=noisy)
        if level
        else (
            panoramas,
            [None] * len(panoramas),
            (),
        )
    )
    held = [levelled[i] for i in eval_indices]
    rotations = [rotations[i] for i in eval_indices]

    def run(v, idx):
        rot = [rotations[i] for i in idx]
        rows, preds = evaluate(
            model,
            v,
            [held[i] for i in idx],
            batch_size=batch_size,
            progress=progress,
            rotations=None if all(R is None for R in rot) else rot,
        )
        return list(zip(rows, preds, strict=True))

    pairs = by_verdict(
        [True] * len(held) if noisy is None else noisy[eval_indices], final, clean_final, run
    )
    after = [row for row, _ in pairs]
    preds = np.stack([p for _, p in pairs]) if pairs else np.zeros((0, 0, 0), np.float32)
    return CalibResult(
        variables=final,
        online=online,
        after=after,
        history=history,
        skipped=int(state.skipped),
        reverted=int(state.reverted),
        steps=int(state.step),
        timings=timings,
        eval_indices=eval_indices,
        train_indices=train_indices,
        after_predictions=preds,
        prepass=tuple(prepass),
        upright=tuple(upright),
        clean=clean,
    )
