"""The jobs behind ``jpanocal calibrate`` and ``jpanocal evaluate``, reusable from experiments.

Loading (synthetic domains, the on-disk loaders, checkpoints), writing the outputs
(per-image CSV, summary JSON, the calibrated checkpoint, ``before_after.png``) and
printing the before → after table. Every user error is raised as ``ValueError`` or
``FileNotFoundError`` with one line of text; ``cli.main`` turns it into one line on
stderr and exit status 2.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jpanocal import calibrate as C
from jpanocal import results
from jpanocal.data import LOADERS as FORMATS
from jpanocal.data import MAX_DEPTH, MIN_DEPTH
from jpanocal.data.io import check_split
from jpanocal.resolution import check_resolution, job_size, resolve_size
from jpanocal.results import before_after_figure

log = logging.getLogger("jpanocal.pipeline")

SHOWN = ("mae", "scale_free_mae", "abs_rel", "rmse", "sq_rel", "delta1")


# ----------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class DataConfig:
    """Where a job's panoramas come from: a built-in synthetic domain or a folder."""

    synthetic: str = "small"  # built-in synthetic target domain (used when data is None)
    data: str | None = None  # dataset folder, read in layout `fmt` (instead of synthetic)
    fmt: str = "auto"  # layout of `data`: auto (from the folder) or one of data.LAYOUTS
    min_depth: float = MIN_DEPTH  # valid ground truth: [min_depth, max_depth] m (data.validity)
    max_depth: float = MAX_DEPTH
    omniscenes_split: str = "turtlebot"  # OmniScenes' own <split>_pano (not CalibConfig.split)
    h: int | None = None  # panorama height in pixels (None: the checkpoint's native size)
    w: int | None = None  # panorama width (None: 2h, or the checkpoint's native size)
    room_pattern: str | None = None  # folder layout: regex whose first group names the room
    allow_aspect: bool = False  # resample non-2:1 panoramas (with a warning) instead of refusing
    rooms: int = 2  # synthetic rooms
    cameras: int = 4  # synthetic cameras per room
    seed: int = 0  # synthetic world seed
    skip_bad: bool = False  # log and skip unreadable or unusable panoramas

    def replace(self, **kwargs) -> DataConfig:
        return dataclasses.replace(self, **kwargs)

    def sized(self, meta: dict | None, *, doing: str = "running") -> DataConfig:
        """This config with ``h``/``w`` resolved against a checkpoint's ``meta``: the
        checkpoint's native size when unset (``resolution.job_size``, which warns in one
        line when a given size is not the native one)."""
        h, w = job_size(meta, h=self.h, w=self.w, doing=doing)
        return self.replace(h=h, w=w)

    @property
    def label(self) -> str:
        return self.data or f"synthetic:{self.synthetic}"


@dataclass(frozen=True)
class JobConfig:
    """The run-level choices of ``jpanocal calibrate`` beside its :class:`CalibConfig`."""

    checkpoint: str = "synthetic-small"  # bundled model name or checkpoint folder
    mode: str = "offline"  # online | offline
    steps: int | None = None  # stop after this many steps (None: the whole schedule)
    seed: int = 0  # training keys and the offline split
    stretch_thresholds: str = "code"  # code | source | LO,HI (resolve_stretch_thresholds)
    conv: str | None = None  # default | fast | onednn (None: the checkpoint's)


def load_panoramas(data: DataConfig, *, progress: bool = True) -> list:
    """Panoramas of a synthetic domain, or read from ``data.data`` in layout ``data.fmt``
    (through ``jpanocal.data.open_dataset``, the one dataset opener). An unset size is
    ``resolution.DEFAULT_SIZE``, the size of a checkpoint without meta: jobs resolve it
    against their checkpoint first (:meth:`DataConfig.sized`)."""
    if data.h is None or data.w is None:
        h, w = resolve_size(None, h=data.h, w=data.w)
        data = data.replace(h=h, w=w)
    check_resolution(data.h, data.w)
    if data.data is not None:
        path = Path(data.data)
        if not path.exists():
            raise FileNotFoundError(f"no such dataset folder: {path}")
        if data.fmt not in FORMATS:
            raise ValueError(f"expected --format in {FORMATS}, got {data.fmt!r}")
        from jpanocal.data import open_dataset

        ds = open_dataset(
            data.fmt,
            path,
            h=data.h,
            w=data.w,
            skip_bad=data.skip_bad,
            progress=progress,
            min_depth=data.min_depth,
            max_depth=data.max_depth,
            omniscenes_split=data.omniscenes_split,
            room_pattern=data.room_pattern,
            allow_aspect=data.allow_aspect,
        )
        pans = list(ds)
        if not pans:
            raise ValueError(f"no panoramas found in {path} (format {data.fmt})")
        return pans
    from jpanocal.data import synthetic as syn

    if data.synthetic not in syn.DOMAINS:
        raise ValueError(
            f"unknown domain {data.synthetic!r}; expected one of {', '.join(syn.DOMAINS)}"
        )
    return syn.make_panoramas(
        data.synthetic,
        n_rooms=data.rooms,
        cameras_per_room=data.cameras,
        h=data.h,
        w=data.w,
        seed=data.seed,
    )


def load_model(spec: str, *, conv: str | None = None):
    """``(model, variables, meta)`` of a bundled model name, a pretrained folder
    (``meta.json`` + ``weights.npz``) or an orbax checkpoint folder (``save_checkpoint``).

    ``conv`` (``"default"``, ``"fast"`` or ``"onednn"``, see ``UNet``) replaces the
    convolution implementation the checkpoint recorded; the weights are the same for all.
    """
    model, variables, meta = _load_model(spec)
    if conv is not None:
        from jpanocal.models.unet import CONVS

        if conv not in CONVS:
            raise ValueError(f"expected --conv in {CONVS}, got {conv!r}")
        model = model.clone(conv=conv)
    return model, variables, meta


def _load_model(spec: str):
    from jpanocal import models

    path = Path(spec)
    try:
        if path.exists() and not (path / "meta.json").is_file():
            from jpanocal.models import checkpoint

            ck = checkpoint.restore_checkpoint(path)
            model = model_from_config(ck["config"])
            variables = {"params": ck["params"], "batch_stats": ck["batch_stats"]}
            return model, variables, dict(ck.get("extra") or {})
        return models.load_pretrained(spec)
    except (FileNotFoundError, KeyError, ValueError) as err:
        raise ValueError(f"cannot load checkpoint {spec!r}: {_one_line(err)}") from None
    except Exception as err:  # orbax/msgpack errors on a foreign or corrupt folder
        raise ValueError(
            f"incompatible checkpoint {spec!r}: {type(err).__name__}: {_one_line(err)}"
        ) from None


def model_from_config(config: dict):
    from jpanocal.models import unet

    kw = {"features": tuple(config["features"]), "bottleneck": config["bottleneck"]}
    if config.get("conv"):
        kw["conv"] = config["conv"]
    return unet.create_model(config.get("preset") or "pano3d", **kw)


def save_calibrated(out: Path, model, res, meta: dict) -> str | dict[str, str]:
    """Write the calibrated network: ``out/checkpoint`` when one network was calibrated;
    ``out/checkpoints/<room>`` per room when offline mode adapted rooms separately.
    Returns the path, or ``{room: path}``."""
    if res.variables is not None:
        return str(save_model(out / "checkpoint", model, res.variables, meta))
    paths = {}
    for room, variables in res.room_variables.items():
        path = out / "checkpoints" / C.room_folder(room)
        paths[room] = str(save_model(path, model, variables, meta))
    return paths


def save_model(path: Path, model, variables, meta: dict) -> Path:
    """The calibrated network as an orbax checkpoint (float32; ``meta`` in its manifest)."""
    from jpanocal.models import checkpoint

    return checkpoint.save_checkpoint(
        Path(path).absolute(),
        model=model,
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        extra=json.loads(json.dumps(meta, default=str)),
    )


def _one_line(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def check_compatible(model, variables, h: int, w: int) -> None:
    """Fail with one line if the checkpoint cannot run on ``(h, w)`` images."""
    x = jax.ShapeDtypeStruct((1, h, w, 3), np.float32)
    try:
        jax.eval_shape(lambda v, x: model.apply(v, x, train=False), variables, x)
    except Exception as err:
        raise ValueError(f"checkpoint does not run on {h}×{w} images: {_one_line(err)}") from None


# ----------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------


def versions() -> dict[str, str]:
    import flax
    import optax

    import jpanocal

    return {
        "jpanocal": jpanocal.__version__,
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "devices": str(jax.devices()),
        # Which exact kd-tree served method="kdtree"/"auto" (same neighbours up to ties).
        "kdtree": _kdtree_version(),
        # The oneDNN that ran conv="onednn" in this process (None if nothing used it).
        "onednn": _onednn_version(),
    }


def _onednn_version() -> str | None:
    from jpanocal.models import onednn

    return onednn.version()


def _kdtree_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    from jpanocal import neighbors

    name = neighbors.kdtree_backend()
    try:
        return f"{name} {version(name)}"
    except PackageNotFoundError:
        return name


def write_csv(path: Path, rows: Sequence[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys)
        wr.writeheader()
        wr.writerows(rows)


def table(rows: dict[str, dict], *, metrics: Sequence[str] = SHOWN) -> str:
    """A Markdown table: one row per label, one column per metric."""
    head = "| | " + " | ".join(metrics) + " |"
    sep = "|---|" + "---|" * len(metrics)
    body = [
        f"| {label} | " + " | ".join(f"{m.get(k, float('nan')):.4f}" for k in metrics) + " |"
        for label, m in rows.items()
    ]
    return "\n".join([head, sep, *body])


def source_panoramas(domain: str, h: int, w: int, *, seed: int = 0) -> list:
    """Labelled panoramas of a synthetic domain for the UDA baselines (t2net, crdoco,
    feature-consistency): two rooms, four cameras each."""
    from jpanocal.data import synthetic as syn

    return syn.make_panoramas(domain, n_rooms=2, cameras_per_room=4, h=h, w=w, seed=seed + 7919)


# ----------------------------------------------------------------------------
# Jobs
# ----------------------------------------------------------------------------


def calibration_config(job: JobConfig, calib: C.CalibConfig, meta: dict | None) -> C.CalibConfig:
    """``calib`` with the stretch trigger's thresholds resolved from ``job`` and the
    model's ``meta`` (``--stretch-thresholds source`` reads the checkpoint)."""
    thr = C.resolve_stretch_thresholds(job.stretch_thresholds, meta=meta)
    return calib.replace(
        loss=dataclasses.replace(calib.loss, stretch_thresholds=thr),
        aug=dataclasses.replace(calib.aug, thresholds=thr),
    )


def with_scale_free_mae(rows: Sequence[dict], preds, panoramas) -> list[dict]:
    """``rows`` (per-image metrics) with ``scale_free_mae`` added where there is depth."""
    from jpanocal import metrics

    out = []
    for row, pred, p in zip(rows, preds, panoramas, strict=True):
        row = dict(row)
        if row and p.depth is not None:
            row["scale_free_mae"] = float(metrics.scale_free_mae(pred, p.depth))
        out.append(row)
    return out


def summarize(rows: Sequence[dict]) -> dict[str, float]:
    """``calibrate.summarize`` plus the mean scale-free MAE of the same images."""
    means = C.summarize(rows)
    scored = [
        r["scale_free_mae"] for r in rows if r and np.isfinite(r.get("scale_free_mae", np.nan))
    ]
    if means and scored:
        means["scale_free_mae"] = float(np.mean(scored))
    return means


def scale_drift(before, after, panoramas) -> float:
    """Mean over images of ``mean ln D̂_after − mean ln D̂_before`` (ln metres), on the
    pixels with ground truth where there is some, else where the first prediction is
    valid: negative means calibration made the network predict nearer. NaN if nothing."""
    from jpanocal import metrics

    diffs = []
    for b, a, p in zip(before, after, panoramas, strict=True):
        ref = p.depth if p.depth is not None else b
        d = float(metrics.log_depth_level(a, ref) - metrics.log_depth_level(b, ref))
        if np.isfinite(d):
            diffs.append(d)
    return float(np.mean(diffs)) if diffs else float("nan")


def run_calibrate(
    *,
    job: JobConfig = JobConfig(),
    calib: C.CalibConfig = C.CalibConfig(),
    data: DataConfig = DataConfig(),
    out: Path,
    progress: bool = True,
    printer=print,
) -> dict:
    """Calibrate, evaluate before and after, write every output; returns the summary dict.

    ``job.conv`` overrides the checkpoint's convolution implementation (:func:`load_model`);
    ``calib.skip_bad`` and ``data.skip_bad`` are one switch (``data``'s wins)."""
    t0 = time.perf_counter()
    method = calib.method
    C.get_method(method)
    if job.mode not in ("online", "offline"):
        raise ValueError(f"expected --mode online or offline, got {job.mode!r}")
    out = Path(out)
    model, variables, meta = load_model(job.checkpoint, conv=job.conv)
    data = data.sized(meta, doing="calibrating")
    h, w = data.h, data.w
    check_compatible(model, variables, h, w)
    config = calibration_config(job, calib, meta).replace(skip_bad=data.skip_bad)
    pans = load_panoramas(data, progress=progress)
    n_loaded = len(pans)
    pans = C.filter_panoramas(pans, skip_bad=data.skip_bad)
    if job.mode == "offline":  # a split that holds nothing out is refused before training
        check_split(pans, config.split, seed=job.seed)
    t_load = time.perf_counter() - t0
    key = jax.random.key(job.seed)
    run = C.calibrate_online if job.mode == "online" else C.calibrate_offline
    kwargs = {} if job.mode == "online" else {"split_seed": job.seed}
    if C.get_method(method).source:
        kwargs["source"] = source_panoramas(config.source_domain, h, w, seed=job.seed)
    res = run(
        model, variables, pans, config, key=key, progress=progress, stop_after=job.steps, **kwargs
    )
    eval_pans = [pans[i] for i in res.eval_indices]
    batch_size = config.optim.batch_size
    before_rows, before_pred = C.evaluate(model, variables, eval_pans, batch_size=batch_size)
    after_pred = res.after_predictions
    before_rows = with_scale_free_mae(before_rows, before_pred, eval_pans)
    after_rows = with_scale_free_mae(res.after, after_pred, eval_pans)
    drift = scale_drift(before_pred, after_pred, eval_pans)

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for j, i in enumerate(res.eval_indices):
        p = pans[i]
        row = {"index": i, "room": p.room, "camera_id": p.camera_id}
        row.update({f"before_{k}": v for k, v in before_rows[j].items()})
        if res.online:
            row.update({f"online_{k}": v for k, v in res.online[i].items()})
        row.update({f"after_{k}": v for k, v in after_rows[j].items()})
        rows.append(row)
    write_csv(out / "metrics.csv", rows)
    means = {"before": summarize(before_rows), "after": summarize(after_rows)}
    if res.online:
        means["online"] = C.summarize(res.online)
    ck = save_calibrated(out, model, res, {**dict(meta or {}), "calibrated": method})
    before_after_figure(out / "before_after.png", eval_pans, before_pred, after_pred)
    unlabelled = results.predictions_and_report(
        out, model, variables, res, pans, before_eval=before_pred, batch_size=batch_size
    )
    summary = {
        "config": dataclasses.asdict(config),
        "job": dataclasses.asdict(job),
        "data_config": dataclasses.asdict(data),
        "mode": job.mode,
        "checkpoint_in": job.checkpoint,
        "checkpoint_out": ck,
        "data": data.label,
        "resolution": [h, w],
        "conv": model.conv,
        "n_panoramas": len(pans),
        "train_indices": res.train_indices,
        "eval_indices": res.eval_indices,
        "steps": res.steps,
        "skipped_steps": res.skipped,
        "skipped_images": n_loaded - len(pans),  # (file-level skips are logged by the loader)
        "metrics": means,
        "scale_drift": drift,
        **unlabelled,
        "timings": {**res.timings, "load_s": t_load, "total_s": time.perf_counter() - t0},
        "versions": versions(),
        "history": res.history,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    n_gt = unlabelled["ground_truth"]["evaluated"]
    printer(
        f"{method} ({job.mode}) on {summary['data']}, {len(eval_pans)} evaluated panoramas "
        f"({n_gt} with ground truth), {res.steps} steps ({res.skipped} skipped)"
    )
    note = unlabelled["ground_truth"]["note"]
    printer(note if note else table({"before": means["before"], "after": means["after"]}))
    printer(results.calibration_line(unlabelled["calibration"]))
    printer(f"scale drift (mean over images of Δ mean ln D̂, after − before): {drift:+.4f}")
    ckpts = "checkpoint/" if isinstance(ck, str) else f"checkpoints/ ({len(ck)} rooms)"
    printer(f"wrote {out}/metrics.csv, summary.json, {ckpts}, before_after.png, predictions/")
    return summary


def run_evaluate(
    checkpoints: Sequence[str],
    *,
    data: DataConfig = DataConfig(),
    out: Path | None,
    batch_size: int = 8,
    progress: bool = True,
    printer=print,
) -> dict:
    """Evaluate each checkpoint over one dataset, data-parallel over ``jax.devices()``.

    An unset ``data.h``/``data.w`` is the first checkpoint's native size; a checkpoint
    whose native size differs gets a one-line warning (``DataConfig.sized``)."""
    loaded = []
    for spec in checkpoints:
        model, variables, meta = load_model(spec)
        data = data.sized(meta, doing=f"evaluating {spec}")
        check_compatible(model, variables, data.h, data.w)
        loaded.append((spec, model, variables))
    pans = load_panoramas(data, progress=progress)
    skip_bad = data.skip_bad
    pans = [p for p in C.filter_panoramas(pans, skip_bad=skip_bad) if p.depth is not None]
    if not pans:
        raise ValueError("no panoramas with ground-truth depth to evaluate")
    results, rows = {}, []
    for spec, model, variables in loaded:
        t0 = time.perf_counter()
        per, _ = C.evaluate(model, variables, pans, batch_size=batch_size, progress=progress)
        results[spec] = {**C.summarize(per), "seconds": time.perf_counter() - t0}
        rows += [
            {"checkpoint": spec, "index": i, "room": p.room, "camera_id": p.camera_id, **m}
            for i, (p, m) in enumerate(zip(pans, per, strict=True))
        ]
    printer(f"{len(pans)} panoramas, {len(jax.devices())} device(s) ({jax.default_backend()})")
    printer(table(results))
    summary: dict[str, Any] = {"results": results, "n_panoramas": len(pans), "versions": versions()}
    summary["resolution"] = [data.h, data.w]
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "evaluate.csv", rows)
        (out / "evaluate.json").write_text(json.dumps(summary, indent=2))
        printer(f"wrote {out}/evaluate.csv, evaluate.json")
    return summary
