"""What a ``jpanocal calibrate`` run writes beside its metrics, with or without ground truth.

* :func:`predict_every_panorama` and :func:`write_predictions`: the predicted depth of
  **every** panorama, before and after calibration, as ``predictions/<camera>_before.npy``
  and ``predictions/<camera>_after.npy`` (``(h, w)`` float32 metres, 0 = invalid), listed
  in ``predictions/predictions.csv`` with each panorama's room, whether it was trained on
  and evaluated, and its ``mean ln D̂`` before and after (the scale drift, which needs no
  ground truth);
* :func:`before_after_figure`: RGB, depth before and after (and the ground truth when
  there is some) of a few panoramas spread over the rooms (:func:`spread_over_rooms`);
* :func:`calibration_report`: what a run can report without ground truth: its steps,
  loss and coverage at the first and the last step.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "before_after_figure",
    "calibration_report",
    "calibration_line",
    "file_stems",
    "predict_every_panorama",
    "predictions_and_report",
    "spread_over_rooms",
    "write_predictions",
]


def spread_over_rooms(panoramas: Sequence, n: int) -> list[int]:
    """Indices of up to ``n`` panoramas taken round-robin over their rooms
    (``data.io.room_key``, in order of first appearance): the first of each room, then
    the second of each, and so on, so that ``n`` rooms or more give ``n`` rooms."""
    from jpanocal.data.io import room_key

    rooms: dict[str, list[int]] = {}
    for i, p in enumerate(panoramas):
        rooms.setdefault(room_key(p), []).append(i)
    picked: list[int] = []
    depth = 0
    while len(picked) < min(n, len(panoramas)):
        for idx in rooms.values():
            if depth < len(idx) and len(picked) < n:
                picked.append(idx[depth])
        depth += 1
    return picked


def _label(p) -> str:
    text = f"{p.room} · {p.camera_id}" if str(p.camera_id) != str(p.room) else str(p.room)
    return text if len(text) <= 44 else text[:41] + "..."


def before_after_figure(path: Path, panoramas, before, after, *, n: int = 3) -> Path:
    """RGB, depth before, depth after and ground truth for ``n`` panoramas spread over
    the rooms (:func:`spread_over_rooms`); the suptitle names them.

    The ground-truth column is drawn only when one of the shown panoramas has ground
    truth (a row without says so). The depth panels of a row share one colour scale (0
    to the largest 99th percentile of the ground truth and the two predictions) and one
    colour bar, so that before and after compare by eye; with ground truth their titles
    carry the image's MAE.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = spread_over_rooms(panoramas, n)
    rows = max(len(shown), 1)
    has_gt = [p.depth is not None and np.any(np.asarray(p.depth) > 0) for p in panoramas]
    with_gt = any(has_gt[i] for i in shown)
    cols = 4 if with_gt else 3
    fig, axes = plt.subplots(
        rows,
        cols + 1,
        figsize=(3.4 * cols + 0.4, 1.9 * rows + 0.8),
        squeeze=False,
        gridspec_kw={"width_ratios": [1] * cols + [0.05]},
    )
    for r, i in enumerate(shown):
        p = panoramas[i]
        b, a = np.asarray(before[i]), np.asarray(after[i])
        gt = np.asarray(p.depth) if has_gt[i] else None
        # One scale for the row, wide enough for over-estimates to show rather than clip.
        depths = [d for d in (gt, b, a) if d is not None]
        p99 = [
            float(np.percentile(d[np.isfinite(d) & (d > 0)], 99)) for d in depths if np.any(d > 0)
        ]
        vmax = max(p99) if p99 else 1.0

        def title(name, d, gt=gt):
            if gt is None:
                return name
            ok = gt > 0
            return f"{name}, MAE {np.mean(np.abs(d[ok] - gt[ok])):.3f} m"

        panels = [(_label(p), np.asarray(p.image)), (title("before", b), b), (title("after", a), a)]
        if with_gt:
            panels.append(("ground truth" if gt is not None else "no ground truth", gt))
        im = None
        for ax, (name, img) in zip(axes[r, :cols], panels, strict=True):
            if img is None:
                pass
            elif img.ndim == 3:
                ax.imshow(np.clip(img, 0, 1))
            else:
                im = ax.imshow(img, cmap="turbo", vmin=0.0, vmax=vmax)
            ax.set_title(name, fontsize=8)
            ax.axis("off")
        fig.colorbar(im, cax=axes[r, cols], label="depth [m]")
    n_rooms = len({_room(p) for p in panoramas})
    fig.suptitle(
        f"{len(shown)} of {len(panoramas)} evaluated panoramas, "
        f"from {len({_room(panoramas[i]) for i in shown})} of {n_rooms} room(s): "
        + ", ".join(str(panoramas[i].camera_id) for i in shown)
        + ("" if with_gt else " (no ground truth)"),
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _room(p) -> str:
    from jpanocal.data.io import room_key

    return room_key(p)


def predict_every_panorama(
    model: Any,
    variables: Mapping[str, Any],
    result: Any,
    panoramas: Sequence,
    *,
    before_eval: np.ndarray,
    batch_size: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(n, h, w)`` of every panorama before (``variables``) and after calibration.

    ``result`` is the run's ``calibrate.CalibResult``. The evaluated panoramas reuse the
    predictions their metrics came from (``before_eval``, in ``result.eval_indices``
    order, and ``result.after_predictions``); the panoramas only trained on are
    predicted here, each with its own room's network when rooms were adapted separately.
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

    def run(vs, idx):
        images = np.stack([np.asarray(panoramas[i].image, np.float32) for i in idx])
        return predict_sharded(model, vs, images, batch_size=batch_size)

    before[rest] = run(variables, rest)
    if result.variables is not None:
        after[rest] = run(result.variables, rest)
    else:
        groups: dict[str, list[int]] = {}
        for i in rest:
            groups.setdefault(room_key(panoramas[i]), []).append(i)
        for room, idx in groups.items():
            after[idx] = run(result.room_variables[room], idx)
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
    averaged over the rooms."""
    runs: dict[Any, list[Mapping[str, Any]]] = {}
    for h in history:
        runs.setdefault(h.get("room"), []).append(h)
    report: dict[str, Any] = {"steps": len(history), "rooms": len(runs)}
    for key in ("loss", "coverage"):
        for end, pick in (("first", 0), ("last", -1)):
            vals = [float(r[pick][key]) for r in runs.values() if key in r[pick]]
            vals = [v for v in vals if np.isfinite(v)]
            report[f"{key}_{end}"] = float(np.mean(vals)) if vals else None
    return report


def calibration_line(report: Mapping[str, Any]) -> str:
    """One printed line of :func:`calibration_report`."""
    text = f"calibration: {report['steps']} steps"
    if report.get("rooms", 1) > 1:
        text += f" over {report['rooms']} rooms (first and last step averaged over the rooms)"
    if report.get("loss_first") is not None:
        text += f", loss {report['loss_first']:.4g} → {report['loss_last']:.4g}"
    if report.get("coverage_first") is not None:
        text += f", coverage {report['coverage_first']:.1%} → {report['coverage_last']:.1%}"
    return text


def predictions_and_report(
    out: Path,
    model: Any,
    variables: Mapping[str, Any],
    result: Any,
    panoramas: Sequence,
    *,
    before_eval: np.ndarray,
    batch_size: int = 4,
) -> dict[str, Any]:
    """Write ``out/predictions/`` (:func:`predict_every_panorama`, :func:`write_predictions`)
    and return a calibrate summary's entries that need no ground truth: ``ground_truth``
    (how many panoramas have some, how many evaluated ones, and the note that no metric
    could be computed when none does), ``calibration`` (:func:`calibration_report`) and
    ``predictions`` (the CSV, relative to ``out``)."""
    out = Path(out)
    before, after = predict_every_panorama(
        model, variables, result, panoramas, before_eval=before_eval, batch_size=batch_size
    )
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
