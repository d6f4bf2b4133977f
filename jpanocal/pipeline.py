"""The jobs behind ``jpanocal calibrate`` and ``jpanocal evaluate``, reusable from experiments.

Loading (synthetic domains, the on-disk loaders, checkpoints), writing the outputs
(per-image CSV, summary JSON, the calibrated checkpoint, ``before_after.png``) and
printing the before → after table. Every user error is raised as ``ValueError`` or
``FileNotFoundError`` with one line of text; ``cli.main`` turns it into one line on
stderr and exit status 2.

Safety (issue 18): the arguments are checked before anything is loaded
(``jpanocal.arguments``); outputs go through ``jpanocal.outputs.OutputFolder`` (refused
over a file or someone else's folder, locked, written aside and moved into place as a
whole); ``run_calibrate`` saves its state as it goes and ``resume=True`` continues an
interrupted run bit for bit; a calibrated network that ended non-finite, collapsed or
never updated (``calibrate.guard``) is not written, and the summary's ``status`` says so.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jpanocal import arguments, outputs
from jpanocal import calibrate as C
from jpanocal import resume as resume_state
from jpanocal.calibrate.shallow_bn import CLEAN_KEY, clean_choice, ungated
from jpanocal.data import LOADERS as FORMATS
from jpanocal.data import MAX_DEPTH, MIN_DEPTH
from jpanocal.data.io import check_split

# The report's writers, part of this module's namespace as before the split.
from jpanocal.report import SHOWN, before_after_figure, table, versions, write_csv  # noqa: F401
from jpanocal.resolution import check_resolution, gates_at, job_size, levels_at, resolve_size
from jpanocal.results import calibration_line, predictions_and_report

log = logging.getLogger("jpanocal.pipeline")

#: What ``calibrate`` writes into its output folder, and what ``evaluate --out`` writes
#: into its own (``--overwrite`` replaces a folder that holds nothing else).
CALIBRATE_OUTPUTS = (
    "metrics.csv",
    "summary.json",
    "checkpoint",
    "checkpoints",
    "before_after.png",
    "predictions",
)
EVALUATE_OUTPUTS = ("evaluate.csv", "evaluate.json")
#: ``--save-every``: the state of a ``calibrate`` run is saved every this many steps (and
#: after each network's last step), for ``--resume``.
SAVE_EVERY = 10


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
    # the floor trigger's band: None (the model's own) | "H" | "LO,HI" m (resolve_height_band)
    camera_height: str | None = None
    conv: str = "auto"  # auto | default | fast | onednn (unet.resolve_conv)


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


def load_model(spec: str, *, conv: str | None = "auto", size: tuple[int, int] | None = None):
    """``(model, variables, meta)`` of a bundled model name, a pretrained folder
    (``meta.json`` + ``weights.npz``) or an orbax checkpoint folder (``save_checkpoint``).
    A checkpoint with a NaN or Inf weight is refused (``ValueError``).

    ``conv`` (``"auto"``, ``"default"`` or ``"onednn"``, see ``UNet`` and
    ``unet.resolve_conv``) sets the convolution implementation; the weights are the same
    for all, so the one a checkpoint recorded is only the default of ``conv=None``.
    ``"auto"``: oneDNN's where it runs here, else XLA's. ``size`` ``(h, w)``: the input
    size the job runs at, for :func:`at_size`.
    """
    if not isinstance(spec, (str, os.PathLike)):
        raise TypeError(
            f"expected a checkpoint: a bundled model name (e.g. 'synthetic-small') or a "
            f"folder, got {spec!r}"
        )
    model, variables, meta = _load_model(spec)
    if size is not None:
        variables, meta = at_size(spec, variables, meta, size)
    if not C.tree_finite(variables):
        bad = [
            jax.tree_util.keystr(p)
            for p, x in jax.tree_util.tree_flatten_with_path(variables)[0]
            if not np.all(np.isfinite(np.asarray(x)))
        ]
        raise ValueError(
            f"checkpoint {spec!r} holds non-finite weights: {len(bad)} arrays have NaN or "
            f"Inf (first {bad[0]}); it is not a usable network"
        )
    if conv is not None:
        from jpanocal.models.unet import CONV_CHOICES, resolve_conv

        if conv not in CONV_CHOICES:
            raise ValueError(f"expected --conv in {CONV_CHOICES}, got {conv!r}")
        model = model.clone(conv=resolve_conv(conv))
    return model, variables, meta


def at_size(spec, variables, meta: dict, size: tuple[int, int]) -> tuple[dict, dict]:
    """``(variables, meta)`` with the BatchNorm statistics that ``spec`` (a pretrained
    folder or bundled name) holds for input ``size`` ``(h, w)``, when it holds some
    (``models.pretrained``, "BatchNorm statistics per input size"); unchanged otherwise.
    ``meta["batch_stats_size"]`` names the statistics in use."""
    from jpanocal.models import pretrained

    size = (int(size[0]), int(size[1]))
    have = pretrained.batch_stats_sizes(meta) if meta.get("batch_stats_sizes") else []
    if size not in have or tuple(meta.get("batch_stats_size", ())) == size:
        return variables, meta
    stats = pretrained.load_batch_stats(spec, size)
    shapes = lambda t: jax.tree_util.tree_map(np.shape, t)  # noqa: E731
    if shapes(stats) != shapes(variables["batch_stats"]):
        raise ValueError(
            f"checkpoint {spec!r}: its BatchNorm statistics for {size[0]}×{size[1]} do not "
            "match the network's layers"
        )
    if not C.tree_finite(stats):
        raise ValueError(
            f"checkpoint {spec!r} holds non-finite BatchNorm statistics for "
            f"{size[0]}×{size[1]}; it is not a usable network at that size"
        )
    log.info("BatchNorm statistics for %d×%d from %s", *size, spec)
    return {**variables, "batch_stats": stats}, {**meta, "batch_stats_size": list(size)}


def _load_model(spec: str):
    from jpanocal import models

    path = Path(spec)
    try:
        if path.exists() and not (path / "meta.json").is_file():
            from jpanocal.models import checkpoint

            ck = checkpoint.restore_checkpoint(path)
            model = model_from_config(ck["config"])
            variables = {"params": ck["params"], "batch_stats": ck["batch_stats"]}
            meta = dict(ck.get("extra") or {})
            if ck.get("clean_batch_stats"):  # ours's second statistics (shallow_bn.CLEAN_KEY)
                meta[CLEAN_KEY] = ck["clean_batch_stats"]
            return model, variables, meta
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


def save_calibrated(
    out: Path, model, res, meta: dict, *, rejected: Sequence[str] = ()
) -> str | dict[str, str] | None:
    """Write the calibrated network: ``out/checkpoint`` when one network was calibrated;
    ``out/checkpoints/<room>`` per room when offline mode adapted rooms separately.
    Returns the path, or ``{room: path}``. Networks named in ``rejected`` (a room key,
    or ``""`` for the single network; see :func:`failures`) are not written. Where ``ours``'s
    noise gate fired (``res.clean``), each carries the source's shallow statistics and
    ``meta["noise_gate"]``, and predicts clean images with them (``shallow_bn``)."""
    clean = None
    if res.clean is not None:
        clean = res.clean["stats"]
        meta = {
            **meta,
            "noise_gate": {
                "threshold": res.clean["threshold"],
                "impulse_threshold": res.clean["impulse_threshold"],
                "layers": sorted(clean),
            },
        }
    if res.variables is not None:
        if "" in rejected:
            return None
        return str(save_model(out / "checkpoint", model, res.variables, meta, clean_stats=clean))
    paths = {}
    for room, variables in res.room_variables.items():
        if room in rejected:
            continue
        path = out / "checkpoints" / C.room_folder(room)
        paths[room] = str(save_model(path, model, variables, meta, clean_stats=clean))
    return paths


def failures(res, eval_pans, before, after) -> dict[str, str]:
    """``{network: reason}`` for each calibrated network that is not a usable result
    (``calibrate.guard.failure``): ``""`` names the single network, else a room key."""
    if res.variables is not None:
        why = C.failure(res.variables, before, after, res.history)
        return {} if why is None else {"": why}
    from jpanocal.data.io import room_key

    rooms = np.asarray([room_key(p) for p in eval_pans])
    out = {}
    for room, variables in res.room_variables.items():
        mine = rooms == room
        history = [h for h in res.history if h.get("room") == room]
        why = C.failure(variables, np.asarray(before)[mine], np.asarray(after)[mine], history)
        if why is not None:
            out[room] = why
    return out


def save_model(path: Path, model, variables, meta: dict, *, clean_stats=None) -> Path:
    """The calibrated network as an orbax checkpoint (float32; ``meta`` in its manifest).

    ``clean_stats`` (else ``meta[CLEAN_KEY]``, a loaded checkpoint's): the source's shallow
    statistics that a network calibrated by ``ours`` predicts clean images with
    (``calibrate.shallow_bn``), stored beside the network's own.

    The checkpoint holds one set of BatchNorm statistics, the one in use
    (``meta["batch_stats_size"]``): the source folder's other sizes are not carried, and
    that size becomes the checkpoint's native one (``h``, ``w``; the folder's is kept as
    ``source_native_size``), so that a later run defaults to the size its statistics fit."""
    from jpanocal.models import checkpoint

    if clean_stats is None:
        clean_stats = meta.get(CLEAN_KEY)
    meta = {k: v for k, v in meta.items() if k not in ("batch_stats_sizes", CLEAN_KEY)}
    size = meta.get("batch_stats_size")
    if size is not None and [meta.get("h"), meta.get("w")] != list(size):
        meta["source_native_size"] = [meta.get("h"), meta.get("w")]
        meta["h"], meta["w"] = int(size[0]), int(size[1])

    return checkpoint.save_checkpoint(
        Path(path).absolute(),
        model=model,
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        extra=json.loads(json.dumps(meta, default=str)),
        clean_batch_stats=clean_stats,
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


# versions, write_csv, table and before_after_figure live in jpanocal.report (imported
# above, part of this module's namespace as before).


def source_panoramas(domain: str, h: int, w: int, *, seed: int = 0) -> list:
    """Labelled panoramas of a synthetic domain for the UDA baselines (t2net, crdoco,
    feature-consistency): two rooms, four cameras each."""
    from jpanocal.data import synthetic as syn

    return syn.make_panoramas(domain, n_rooms=2, cameras_per_room=4, h=h, w=w, seed=seed + 7919)


# ----------------------------------------------------------------------------
# Jobs
# ----------------------------------------------------------------------------


def calibration_config(
    job: JobConfig,
    calib: C.CalibConfig,
    meta: dict | None,
    *,
    size: tuple[int, int] | None = None,
    doing: str = "calibrating",
) -> C.CalibConfig:
    """``calib`` with the stretch trigger's thresholds resolved from ``job`` and the
    model's ``meta`` (``--stretch-thresholds source`` reads the checkpoint), and the
    ``"floor"`` trigger's camera-height band: ``job.camera_height`` when the camera's
    height is known, else the meta's (its default without one); and ``ours``'s noise
    threshold: ``calib.noise_threshold`` when set, else from the meta's source band
    (``calibrate.shallow_bn.resolve_noise_threshold``).

    ``size`` ``(h, w)``, the size the run calibrates at: the ``"level"`` pre-pass is
    dropped where the checkpoint was not fitted at that size
    (:func:`jpanocal.resolution.levels_at`, which prints one warning line naming
    ``doing``), and so is the ``"noise_gate"`` pre-pass (:func:`jpanocal.resolution.
    gates_at`). None leaves both as they are."""
    from jpanocal.calibrate.shallow_bn import resolve_noise_threshold

    thr = C.resolve_stretch_thresholds(job.stretch_thresholds, meta=meta)
    band = C.resolve_height_band(meta=meta, camera_height=job.camera_height)
    calib = calib.replace(
        loss=dataclasses.replace(calib.loss, stretch_thresholds=thr, stretch_height_band=band),
        noise_threshold=resolve_noise_threshold(meta=meta, threshold=calib.noise_threshold),
    )
    # Each pre-pass with its size rule.
    for name, fitted in (("level", levels_at), ("noise_gate", gates_at)):
        if size is not None and name in calib.prepasses:
            if not fitted(meta, *size, doing=doing):
                calib = calib.replace(prepasses=tuple(p for p in calib.prepasses if p != name))
    return calib


def prediction_setting(meta: dict | None, h: int, w: int, *, doing: str) -> dict:
    """How a loaded checkpoint predicts at ``h``×``w``: :func:`C.predict_chosen`'s
    ``upright`` (``meta["upright"]``, None outside the sizes it levels at:
    :func:`jpanocal.resolution.levels_at`) and ``clean`` (``shallow_bn.clean_choice``)."""
    upright = (meta or {}).get("upright")
    if upright and not levels_at(meta, h, w, doing=doing):
        upright = None
    return {"upright": upright, "clean": clean_choice(meta)}


def predicted_metrics(
    model, variables, panoramas, setting: dict, *, batch_size: int = 4, progress: bool = False
) -> tuple[list[dict], np.ndarray]:
    """Per-image metrics (``{}`` where a panorama has no depth) and the depths
    ``(n, h, w)`` of ``panoramas`` predicted as a loaded checkpoint predicts them
    (``setting``: :func:`prediction_setting`, through :func:`C.predict_chosen`)."""
    if not panoramas:
        return [], np.zeros((0, 0, 0), np.float32)
    images = np.stack([np.asarray(p.image, np.float32) for p in panoramas])
    preds, _ = C.predict_chosen(
        model, variables, images, **setting, batch_size=batch_size, progress=progress
    )
    rows = [
        C.image_metrics(d, p.depth) if p.depth is not None else {}
        for d, p in zip(preds, panoramas, strict=True)
    ]
    return rows, preds


def prepass_line(asked: Sequence[str], ran: Sequence[str]) -> str:
    """One line on which pre-passes ran (``CalibConfig.prepasses``): ``asked`` those the
    run was given, ``ran`` those left after the size rules (:func:`calibration_config`)."""
    names = lambda ps: ", ".join(p.replace("_", "-") for p in ps)
    line = f"pre-passes: {names(ran) or 'none'}"
    off = [p for p in asked if p not in ran]
    if off:
        line += f" ({names(off)} off: the checkpoint was not fitted at this size)"
    return line


def upright_line(upright, threshold: float) -> str:
    """One line on the levelling of a run (``CalibResult.upright``, one entry a panorama)."""
    fired = [u for u in upright if u["fired"]]
    tilts = [u["tilt"] for u in upright]
    head = (
        f"levelling: {len(fired)} of {len(upright)} panoramas tilted beyond {threshold:.0f}° "
        f"(estimated tilt {min(tilts):.1f}–{max(tilts):.1f}°)"
    )
    if fired:
        return head + ": predicted upright and rotated back"
    return head + ": none rotated"


def noise_gate_line(prepass, *, clean_images: tuple[int, int] | None = None) -> str:
    """One line on the noise gate of a run (``CalibResult.prepass``, one entry a network).
    ``clean_images`` ``(k, n)``: where it fired, ``k`` of the ``n`` evaluated images read
    clean on their own and were predicted with the source's statistics (``shallow_bn``)."""
    fired = [g for g in prepass if g["fired"]]

    def span(key, fmt):
        v = [g[key] for g in prepass]
        return f"{min(v):{fmt}}–{max(v):{fmt}}" if len(v) > 1 else f"{v[0]:{fmt}}"

    head = (
        f"noise gate: fired on {len(fired)} of {len(prepass)} (σ {span('noise_sigma', '.4f')}, "
        f"threshold {prepass[0]['threshold']:.4f}; impulses {span('impulse_fraction', '.5f')}, "
        f"threshold {prepass[0]['impulse_threshold']:.5f})"
    )
    # Online, the gate reads the stream batch by batch (``batch``, ``batches_read``).
    where = ""
    if len(prepass) == 1 and "batches_read" in prepass[0]:
        g = prepass[0]
        where = f" from batch {g['batch']} on" if g["fired"] else ""
        head += f", {g['batches_read']} batch{'es' * (g['batches_read'] > 1)} read"
    if fired:
        why = sorted({r for g in fired for r in g["reasons"]})
        per = ""
        if clean_images is not None:
            per = (
                f"; {clean_images[0]} of {clean_images[1]} evaluated images read clean on "
                "their own: predicted with the source's"
            )
        # The weight of the re-estimated statistics (shallow_bn.blend_weight), where the
        # blend kept some of the source's.
        alphas = [g.get("alpha", 1.0) for g in fired]
        weight = ""
        if min(alphas) < 1.0:
            lo, hi = min(alphas), max(alphas)
            weight = f", blended in with weight {lo:.2f}" + (f"–{hi:.2f}" if hi > lo else "")
        return (
            head + f": the shallow BatchNorm statistics ({len(fired[0]['layers'])} blocks) "
            f"re-estimated ({' and '.join(why)}){weight}{where}{per}"
        )
    return head + ": BatchNorm statistics unchanged"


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
    """``calibrate.summarize`` plus the mean scale-free MAE of the same images, and their
    mean ``log_depth`` where the rows carry it (the online rows)."""
    means = C.summarize(rows)
    for key in ("scale_free_mae", "log_depth"):
        scored = [r[key] for r in rows if r and np.isfinite(r.get(key, np.nan))]
        if means and scored:
            means[key] = float(np.mean(scored))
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
    overwrite: bool = False,
    resume: bool = False,
    save_every: int = SAVE_EVERY,
) -> dict:
    """Calibrate, evaluate before and after, write every output; returns the summary dict.

    ``job.conv`` overrides the checkpoint's convolution implementation (:func:`load_model`);
    ``calib.skip_bad`` and ``data.skip_bad`` are one switch (``data``'s wins).

    ``out`` must be new or empty, or hold only a previous run's outputs and
    ``overwrite=True`` (``outputs.OutputFolder``). The state is saved every
    ``save_every`` steps beside ``out``; after an interruption, ``resume=True`` (with the
    same configs) continues from the last save and ends with the same outputs as an
    uninterrupted run. The summary's ``status`` is ``"failed"`` (and ``failures`` says
    why, per network) when a calibrated network is not a usable result; it is then not
    written."""
    t0 = time.perf_counter()
    C.get_method(calib.method)
    arguments.check_calibrate(job, calib, data, save_every=save_every)
    out = Path(out)
    with outputs.OutputFolder(out, produces=CALIBRATE_OUTPUTS) as folder:
        record = resume_state.run_record(job=job, calib=calib, data=data)
        resuming, overwrite = resume_state.prepare(
            folder, record, resume=resume, overwrite=overwrite
        )
        folder.check(overwrite=overwrite)
        resume_state.write_record(folder, record, overwrite=overwrite)
        try:
            return _calibrate_in(
                folder, job, calib, data, out, progress, printer, resuming, save_every, t0
            )
        finally:  # a run stopped before its first save leaves nothing to resume
            if not resume_state.saved_steps(folder.resume_dir):
                shutil.rmtree(folder.resume_dir, ignore_errors=True)


def _calibrate_in(folder, job, calib, data, out, progress, printer, resuming, save_every, t0):
    """The body of :func:`run_calibrate`, inside its locked output folder."""
    method = calib.method
    model, variables, meta = load_model(job.checkpoint, conv=job.conv)
    data = data.sized(meta, doing="calibrating")
    h, w = data.h, data.w
    variables, meta = at_size(job.checkpoint, variables, meta, (h, w))
    check_compatible(model, variables, h, w)
    config = calibration_config(job, calib, meta, size=(h, w)).replace(skip_bad=data.skip_bad)
    # "before" is the checkpoint as it predicts (levelled, statistics per image); the run
    # starts from its source statistics, so that its own gate decides (shallow_bn.ungated).
    setting = prediction_setting(meta, h, w, doing="calibrating")
    start, meta = ungated(variables, meta)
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
        model,
        start,
        pans,
        config,
        key=key,
        progress=progress,
        stop_after=job.steps,
        checkpoint_dir=folder.resume_dir / "states",
        checkpoint_every=save_every,
        checkpoint_keep=1,
        resume=resuming,
        **kwargs,
    )
    eval_pans = [pans[i] for i in res.eval_indices]
    batch_size = config.optim.batch_size
    before_rows, before_pred = predicted_metrics(
        model, variables, eval_pans, setting, batch_size=batch_size
    )
    after_pred = res.after_predictions
    before_rows = with_scale_free_mae(before_rows, before_pred, eval_pans)
    after_rows = with_scale_free_mae(res.after, after_pred, eval_pans)
    drift = scale_drift(before_pred, after_pred, eval_pans)
    failed = failures(res, eval_pans, before_pred, after_pred)

    stage = folder.staging()
    stage.mkdir()
    rows = []
    for j, i in enumerate(res.eval_indices):
        p = pans[i]
        row = {"index": i, "room": p.room, "camera_id": p.camera_id}
        row.update({f"before_{k}": v for k, v in before_rows[j].items()})
        if res.online:
            row.update({f"online_{k}": v for k, v in res.online[i].items()})
        row.update({f"after_{k}": v for k, v in after_rows[j].items()})
        rows.append(row)
    write_csv(stage / "metrics.csv", rows)
    means = {"before": summarize(before_rows), "after": summarize(after_rows)}
    if res.online:
        means["online"] = summarize(res.online)
    # How the written network predicts is how this run scored it: levelled (predict_levelled)
    # only where this run's method levelled. An input checkpoint's own "upright" (one
    # calibrated by ours, calibrated again by tent) is dropped with the levelling it
    # described; the job's "after" was scored without it.
    meta_out = {k: v for k, v in dict(meta or {}).items() if k != "upright"}
    meta_out["calibrated"] = method
    if config.levels:
        meta_out["upright"] = {
            "iterations": config.upright_iterations,
            "threshold": config.upright_threshold,
        }
    ck = save_calibrated(stage, model, res, meta_out, rejected=tuple(failed))
    before_after_figure(stage / "before_after.png", eval_pans, before_pred, after_pred)
    unlabelled = predictions_and_report(
        stage,
        model,
        variables,
        res,
        pans,
        before_eval=before_pred,
        before_setting=setting,
        batch_size=batch_size,
    )
    # Paths as they will be once the folder is in place.
    final = lambda p: str(out.absolute() / Path(p).relative_to(stage.absolute()))
    ck = final(ck) if isinstance(ck, str) else ck and {r: final(p) for r, p in ck.items()}
    summary = {
        "status": "failed" if failed else "ok",
        "failures": failed,
        "config": dataclasses.asdict(C.resolve(config)),  # what ran: the method's fixed fields
        "job": dataclasses.asdict(job),
        "data_config": dataclasses.asdict(data),
        "mode": job.mode,
        "checkpoint_in": job.checkpoint,
        "checkpoint_out": ck,
        "data": data.label,
        "resolution": [h, w],
        "batch_stats_size": (meta or {}).get("batch_stats_size"),
        "conv": model.conv,
        "n_panoramas": len(pans),
        "train_indices": res.train_indices,
        "eval_indices": res.eval_indices,
        "steps": res.steps,
        "skipped_steps": res.skipped,
        "reverted_steps": res.reverted,
        "prepasses": list(config.prepasses),  # the pre-passes that ran (after size rules)
        "noise_gate": list(res.prepass),  # the noise gate's record, one entry per network
        "upright": list(res.upright),  # the levelling's record, one entry per panorama
        "skipped_images": n_loaded - len(pans),  # (file-level skips are logged by the loader)
        "metrics": means,
        "scale_drift": drift,
        **unlabelled,
        "timings": {**res.timings, "load_s": t_load, "total_s": time.perf_counter() - t0},
        "versions": versions(),
        "history": res.history,
    }
    (stage / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    folder.publish(stage)
    shutil.rmtree(folder.resume_dir, ignore_errors=True)  # done: nothing to resume
    n_gt = unlabelled["ground_truth"]["evaluated"]
    printer(
        f"{method} ({job.mode}) on {summary['data']}, {len(eval_pans)} evaluated panoramas "
        f"({n_gt} with ground truth), {res.steps} steps ({res.skipped} skipped, "
        f"{res.reverted} reverted by the divergence guard)"
    )
    note = unlabelled["ground_truth"]["note"]
    printer(note if note else table({"before": means["before"], "after": means["after"]}))
    printer(calibration_line(unlabelled["calibration"]))
    printer(f"scale drift (mean over images of Δ mean ln D̂, after − before): {drift:+.4f}")
    printer(prepass_line(calib.prepasses, config.prepasses))
    if res.prepass:
        per = None
        if res.clean is not None and eval_pans:  # the statistics chosen per image
            noisy = C.clean_verdicts(
                np.stack([np.asarray(p.image, np.float32) for p in eval_pans]), res.clean
            )
            per = (int((~noisy).sum()), len(noisy))
        printer(noise_gate_line(res.prepass, clean_images=per))
    if res.upright:
        printer(upright_line(res.upright, config.upright_threshold))
    if isinstance(ck, str):
        ckpts = "checkpoint/"
    elif ck:
        ckpts = f"checkpoints/ ({len(ck)} rooms)"
    else:
        ckpts = "no checkpoint"
    printer(f"wrote {out}/metrics.csv, summary.json, {ckpts}, before_after.png, predictions/")
    for name, why in failed.items():
        printer(f"not written: the calibrated network{f' of room {name}' if name else ''}: {why}")
    return summary


def run_evaluate(
    checkpoints: Sequence[str],
    *,
    data: DataConfig = DataConfig(),
    out: Path | None,
    batch_size: int = 8,
    progress: bool = True,
    printer=print,
    overwrite: bool = False,
) -> dict:
    """Evaluate each checkpoint over one dataset, data-parallel over ``jax.devices()``.

    With ``out``, the outputs are written as :func:`run_calibrate` writes its own:
    ``out`` new or empty, or holding only ``evaluate``'s outputs and ``overwrite=True``.
    A checkpoint with non-finite weights is refused (``ValueError``). An unset
    ``data.h``/``data.w`` is the first checkpoint's native size; a checkpoint whose native
    size differs gets a one-line warning (``DataConfig.sized``)."""
    arguments.check_data(data)
    arguments.check_count("--batch-size", batch_size)
    if out is not None:
        with outputs.OutputFolder(Path(out), produces=EVALUATE_OUTPUTS) as folder:
            folder.check(overwrite=overwrite)
            summary, rows = _evaluate(checkpoints, data, batch_size, progress, printer)
            stage = folder.staging()
            stage.mkdir()
            write_csv(stage / "evaluate.csv", rows)
            (stage / "evaluate.json").write_text(json.dumps(summary, indent=2))
            folder.publish(stage)
        printer(f"wrote {out}/evaluate.csv, evaluate.json")
        return summary
    return _evaluate(checkpoints, data, batch_size, progress, printer)[0]


def _evaluate(checkpoints, data, batch_size, progress, printer):
    loaded = []
    for spec in checkpoints:
        model, variables, meta = load_model(spec)
        data = data.sized(meta, doing=f"evaluating {spec}")
        variables, meta = at_size(spec, variables, meta, (data.h, data.w))
        check_compatible(model, variables, data.h, data.w)
        setting = prediction_setting(meta, data.h, data.w, doing=f"evaluating {spec}")
        loaded.append((spec, model, variables, meta.get("batch_stats_size"), setting))
    pans = load_panoramas(data, progress=progress)
    skip_bad = data.skip_bad
    pans = [p for p in C.filter_panoramas(pans, skip_bad=skip_bad) if p.depth is not None]
    if not pans:
        raise ValueError("no panoramas with ground-truth depth to evaluate")
    results, rows = {}, []
    for spec, model, variables, stats_size, setting in loaded:
        t0 = time.perf_counter()
        # As the checkpoint predicts (levelled, statistics per image; neither: plain).
        per, preds = predicted_metrics(
            model, variables, pans, setting, batch_size=batch_size, progress=progress
        )
        per = with_scale_free_mae(per, preds, pans)
        results[spec] = {**summarize(per), "seconds": time.perf_counter() - t0}
        if stats_size is not None:  # which BatchNorm statistics ran (models.pretrained)
            results[spec]["batch_stats_size"] = list(stats_size)
        rows += [
            {"checkpoint": spec, "index": i, "room": p.room, "camera_id": p.camera_id, **m}
            for i, (p, m) in enumerate(zip(pans, per, strict=True))
        ]
    printer(f"{len(pans)} panoramas, {len(jax.devices())} device(s) ({jax.default_backend()})")
    printer(table(results))
    summary: dict[str, Any] = {"results": results, "n_panoramas": len(pans), "versions": versions()}
    summary["resolution"] = [data.h, data.w]
    return summary, rows
