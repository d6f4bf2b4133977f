"""What a ``jpanocal calibrate`` run writes beside its metrics, with or without ground truth.

* :func:`predict_every_panorama` and :func:`write_predictions`: the predicted depth of
  **every** panorama, before and after calibration, as ``predictions/<camera>_before.npy``
  and ``predictions/<camera>_after.npy`` (``(h, w)`` float32 metres, 0 = invalid), listed
  in ``predictions/predictions.csv`` with each panorama's room, whether it was trained on
  and evaluated, and its ``mean ln D̂`` before and after (the scale drift, which needs no
  ground truth);
* :func:`calibration_report`: what a run can report without ground truth: its steps,
  loss and coverage at the first and the last step.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jpanocal._signature import bind, forwards_to

__all__ = [
    "calibration_report",
    "calibration_line",
    "file_stems",
    "predict_every_panorama",
    "predictions_and_report",
    "write_predictions",
]


def predict_every_panorama(
    model: Any,
    variables: Mapping[str, Any],
    result: Any,
    panoramas: Sequence,
    *,
    before_eval: np.ndarray,
    before_setting: Mapping[str, Any] | None = None,
    batch_size: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(n, h, w)`` of every panorama before (``variables``, predicted as the loaded
    checkpoint predicts: ``before_setting``, ``pipeline.prediction_setting``'s, through
    ``calibrate.predict_chosen``; None: plainly) and after calibration.

    ``result`` is the run's ``calibrate.CalibResult``. The evaluated panoramas reuse the
    predictions their metrics came from (``before_eval``, in ``result.eval_indices``
    order, and ``result.after_predictions``); the panoramas only trained on are
    predicted here, each with its own room's network when rooms were adapted separately,
    and, where the run levelled a panorama (``result.upright``), on its levelled image
    with the prediction rotated back; where ``ours``'s gate fired (``result.clean``), with
    the statistics each panorama's own noise verdict asks for, as the checkpoint predicts.
    """
    from jpanocal.calibrate import predict_sharded
    from jpanocal.data.io import room_key

    n = len(panoramas)
    h, w = np.asarray(panoramas[0].image).shape[:2]
    before = np.zeros((n, h, w), np.float32)
    after = np.zeros((n, h, w), np.float32)
    ev = list(result.eval_indices)
    if ev:
        before[ev] = np.asarray(before_eval, np.float32)
        after[ev] = np.asarray(result.after_predictions, np.float32)
    held = set(ev)
    rest = [i for i in range(n) if i not in held]
    if not rest:
        return before, after

    from jpanocal.calibrate import unlevel
    from jpanocal.upright import level_image

    levelled = {u["index"]: np.asarray(u["rotation"]) for u in result.upright if u["fired"]}

    def run(vs, idx, *, level=False):
        images = [np.asarray(panoramas[i].image, np.float32) for i in idx]
        if not level or not any(i in levelled for i in idx):
            return predict_sharded(model, vs, np.stack(images), batch_size=batch_size)
        rots = [levelled.get(i) for i in idx]
        images = [x if R is None else level_image(x, R) for x, R in zip(images, rots, strict=True)]
        return unlevel(predict_sharded(model, vs, np.stack(images), batch_size=batch_size), rots)

    clean = getattr(result, "clean", None)

    def run_after(vs, idx):
        """As the checkpoint predicts: with ``result.clean``, the statistics per image."""
        if clean is None:
            return run(vs, idx, level=True)
        from jpanocal.calibrate import by_verdict, clean_verdicts, with_statistics

        noisy = clean_verdicts(
            np.stack([np.asarray(panoramas[i].image, np.float32) for i in idx]), clean
        )
        return np.stack(
            by_verdict(
                noisy,
                vs,
                with_statistics(vs, clean["stats"]),
                lambda v, j: list(run(v, [idx[k] for k in j], level=True)),
            )
        )

    from jpanocal.calibrate import predict_chosen  # with neither setting: predict_sharded

    images = np.stack([np.asarray(panoramas[i].image, np.float32) for i in rest])
    before[rest] = predict_chosen(
        model, variables, images, **(before_setting or {}), batch_size=batch_size
    )[0]
    if result.variables is not None:
        after[rest] = run_after(result.variables, rest)
    else:
        groups: dict[str, list[int]] = {}
        for i in rest:
            groups.setdefault(room_key(panoramas[i]), []).append(i)
        for room, idx in groups.items():
            after[idx] = run_after(result.room_variables[room], idx)
    return before, after


def file_stems(camera_ids: Sequence[Any]) -> list[str]:
    """One file-name stem per camera id: characters other than letters, digits, ``-``,
    ``_`` and ``.`` become ``_``; a stem that two ids share gets ``_<index>`` added."""
    stems = [
        "".join(c if c.isalnum() or c in "-_." else "_" for c in str(c_id)).strip("_") or "pano"
        for c_id in camera_ids
    ]
    seen: dict[str, int] = {}
    for s in stems:
        seen[s] = seen.get(s, 0) + 1
    return [f"{s}_{i}" if seen[s] > 1 else s for i, s in enumerate(stems)]


def write_predictions(
    folder: Path,
    panoramas: Sequence,
    before: np.ndarray,
    after: np.ndarray,
    *,
    trained: Sequence[int],
    evaluated: Sequence[int],
) -> Path:
    """Write ``<stem>_before.npy``/``<stem>_after.npy`` for every panorama into ``folder``
    and ``predictions.csv`` (one row per panorama; module docstring). Returns the CSV.

    ``before_mean_ln``/``after_mean_ln`` are :func:`jpanocal.metrics.log_depth_level`
    on the ground-truth pixels where there is ground truth, else where the prediction
    before is valid, as ``pipeline.scale_drift``; ``drift`` is their difference.
    """
    from jpanocal import metrics

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    trained, evaluated = set(trained), set(evaluated)
    rows = []
    for i, (p, stem) in enumerate(
        zip(panoramas, file_stems([p.camera_id for p in panoramas]), strict=True)
    ):
        b, a = np.asarray(before[i], np.float32), np.asarray(after[i], np.float32)
        np.save(folder / f"{stem}_before.npy", b)
        np.save(folder / f"{stem}_after.npy", a)
        ref = p.depth if p.depth is not None else b
        lb, la = float(metrics.log_depth_level(b, ref)), float(metrics.log_depth_level(a, ref))
        rows.append(
            {
                "index": i,
                "room": p.room,
                "camera_id": p.camera_id,
                "trained": i in trained,
                "evaluated": i in evaluated,
                "ground_truth": p.depth is not None,
                "before": f"{stem}_before.npy",
                "after": f"{stem}_after.npy",
                "before_mean_ln": lb,
                "after_mean_ln": la,
                "drift": la - lb,
            }
        )
    path = folder / "predictions.csv"
    with open(path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    return path


def calibration_report(history: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The run's ``steps`` and its ``loss`` and ``coverage`` at the first and the last
    step: what a run reports when there is no ground truth to score it. With rooms
    adapted separately (steps carrying a ``room``), first and last are each room's,
    averaged over the rooms. ``loss_range`` is ``[min, max]`` of every step's finite loss.

    Each step's loss is on that step's own batch (other panoramas, other augmented views
    and poses), so first → last is not a descent measure: on 15 rooms of three domains the
    steps' own losses spread by up to 105 % of their mean, while the loss of the same views
    and poses moved by at most 6 % from the first network to the last (lr 1e-5, six steps;
    ``experiments/loss_views.py``, BENCHMARKS.md). The range says how large that spread is."""
    runs: dict[Any, list[Mapping[str, Any]]] = {}
    for h in history:
        runs.setdefault(h.get("room"), []).append(h)
    report: dict[str, Any] = {"steps": len(history), "rooms": len(runs)}
    for key in ("loss", "coverage"):
        for end, pick in (("first", 0), ("last", -1)):
            vals = [float(r[pick][key]) for r in runs.values() if key in r[pick]]
            vals = [v for v in vals if np.isfinite(v)]
            report[f"{key}_{end}"] = float(np.mean(vals)) if vals else None
    losses = [float(h["loss"]) for h in history if "loss" in h and np.isfinite(h["loss"])]
    report["loss_range"] = [min(losses), max(losses)] if losses else None
    return report


def calibration_line(report: Mapping[str, Any]) -> str:
    """One printed line of :func:`calibration_report`."""
    text = f"calibration: {report['steps']} steps"
    if report.get("rooms", 1) > 1:
        text += f" over {report['rooms']} rooms (first and last step averaged over the rooms)"
    if report.get("loss_first") is not None:
        text += f", loss {report['loss_first']:.4g} → {report['loss_last']:.4g}"
        lo_hi = report.get("loss_range")
        if report["steps"] > 1 and lo_hi is not None:
            # Each step's loss is on its own batch: the range shows how far they spread.
            text += f" (each step on its own views; every step {lo_hi[0]:.4g}–{lo_hi[1]:.4g})"
    if report.get("coverage_first") is not None:
        text += f", coverage {report['coverage_first']:.1%} → {report['coverage_last']:.1%}"
    return text


@forwards_to(predict_every_panorama)
def predictions_and_report(out: Path, *args, **kwargs) -> dict[str, Any]:
    """Write ``out/predictions/`` (:func:`predict_every_panorama`, :func:`write_predictions`)
    and return a calibrate summary's entries that need no ground truth: ``ground_truth``
    (how many panoramas have some, how many evaluated ones, and the note that no metric
    could be computed when none does), ``calibration`` (:func:`calibration_report`) and
    ``predictions`` (the CSV, relative to ``out``). The arguments after ``out`` are
    :func:`predict_every_panorama`'s."""
    out = Path(out)
    before, after = predict_every_panorama(*args, **kwargs)
    a = bind(predict_every_panorama, args, kwargs)
    result, panoramas = a["result"], a["panoramas"]
    csv_path = write_predictions(
        out / "predictions",
        panoramas,
        before,
        after,
        trained=result.train_indices,
        evaluated=result.eval_indices,
    )
    n_eval = len(result.eval_indices)
    n_gt = sum(panoramas[i].depth is not None for i in result.eval_indices)
    note = None
    if not n_gt:
        note = (
            f"no ground-truth depth among the {n_eval} evaluated panoramas: no depth metrics "
            "could be computed (reported instead: the calibration's loss and coverage, and "
            "the scale drift)"
        )
    return {
        "ground_truth": {
            "panoramas": sum(p.depth is not None for p in panoramas),
            "evaluated": n_gt,
            "note": note,
        },
        "calibration": calibration_report(result.history),
        "predictions": str(csv_path.relative_to(out)),
    }
