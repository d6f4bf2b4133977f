"""The ``jpanocal`` command.

Subcommands:

* ``demo``: the geometry demo on a built-in box room; writes ``geometry_demo.png``.
* ``calibrate``: test-time calibration (online or offline) of a checkpoint on synthetic
  or real panoramas; writes metrics, a summary, the calibrated checkpoint and a figure.
* ``evaluate``: depth metrics of one or more checkpoints, data-parallel over devices.
* ``synth``: render synthetic rooms of a domain to disk in the Stanford2D3D layout.
* ``convert-weights IN.pth OUT/``: a torch Pano3D UNet checkpoint (state dict, dict with
  ``state_dict``, or pickled module) to an orbax checkpoint (needs ``jpanocal[torch]``).

Exit status and messages (issue 18):

* bad input (a flag out of range, a missing file, an output that may not be written,
  a checkpoint that cannot be read) is one line on stderr, ``jpanocal CMD: error: …``,
  and status 2; the arguments are checked before anything is loaded or compiled.
  ``convert-weights`` prints its full mismatch report (every key) on the lines after;
* ``calibrate`` whose calibrated network is not a usable result (non-finite,
  collapsed, never updated; ``calibrate.guard``) writes its report, no checkpoint,
  and exits with status 3;
* Ctrl-C at any point, compilation included, prints ``jpanocal CMD: interrupted`` and
  exits with status 130, at once, with no traceback; an interrupted ``calibrate`` can be
  continued with ``--resume``;
* anything unexpected is one line and status 1. ``--debug`` (or ``JPANOCAL_DEBUG=1``)
  shows the Python traceback instead, for every case above.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from jpanocal import _interrupt

#: Exit statuses.
EXIT_USER_ERROR, EXIT_UNEXPECTED, EXIT_FAILED_RUN, EXIT_INTERRUPTED = 2, 1, 3, 130


def _from_args(args: argparse.Namespace, *same: str, **renamed: str) -> dict:
    """Keyword arguments from flags: ``name=args.name`` for each of ``same`` and
    ``param=args.<flag>`` for each ``param="flag"`` of ``renamed``."""
    names = {**{k: k for k in same}, **renamed}
    return {param: getattr(args, flag) for param, flag in names.items()}


def _cmd_demo(args: argparse.Namespace) -> int:
    from jpanocal import demo

    path = demo.geometry_demo(Path(args.out), h=args.height, w=args.width)
    print(f"wrote {path}")
    return 0


def _data_config(args: argparse.Namespace):
    from jpanocal import pipeline

    return pipeline.DataConfig(
        synthetic=args.synthetic,
        data=args.data,
        fmt=args.format,
        min_depth=args.min_depth,
        max_depth=args.max_depth,
        omniscenes_split=args.omniscenes_split,
        room_pattern=args.room_pattern,
        allow_aspect=args.allow_aspect,
        h=args.height,
        w=args.width,
        rooms=args.rooms,
        cameras=args.cameras,
        seed=args.seed,
        skip_bad=args.skip_bad,
    )


def calibrate_configs(args: argparse.Namespace):
    """The flags of ``jpanocal calibrate`` as ``(JobConfig, CalibConfig, DataConfig)``:
    the one place where flags become configs."""
    from jpanocal import calibrate as C
    from jpanocal import pipeline
    from jpanocal.arguments import parse_prepasses

    job = pipeline.JobConfig(
        checkpoint=args.checkpoint,
        mode=args.mode,
        steps=args.steps,
        seed=args.seed,
        stretch_thresholds=args.stretch_thresholds,
        camera_height=args.camera_height,
        conv=args.conv,
    )
    n_aug = args.n_aug if args.n_aug is not None else C.supplement_n_aug(args.split)
    calib = C.CalibConfig(
        method=args.method,
        split=args.split,
        skip_bad=args.skip_bad,
        noise_threshold=args.noise_threshold,
        impulse_threshold=args.impulse_threshold,
        prepasses=parse_prepasses(args.prepass),
        noise_per_image=not args.noise_per_batch,
        noise_blend=args.noise_blend,
        upright_threshold=args.level_threshold,
        loss=C.LossConfig(
            shared_pose=args.shared_pose, geometry_residual=args.geometry_residual
        ),
        optim=C.OptimConfig(lr=args.lr, batch_size=args.batch_size, epochs=args.epochs),
        aug=C.AugConfig(n_aug=n_aug, hole_fill=args.hole_fill),
    )
    return job, calib, _data_config(args)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from jpanocal import pipeline

    if args.command == "evaluate":
        pipeline.run_evaluate(
            args.checkpoint,
            data=_data_config(args),
            out=args.out,
            batch_size=args.batch_size,
            overwrite=args.overwrite,
        )
        return 0
    job, calib, data = calibrate_configs(args)
    summary = pipeline.run_calibrate(
        job=job,
        calib=calib,
        data=data,
        out=args.out,
        overwrite=args.overwrite,
        resume=args.resume,
        save_every=args.save_every,
    )
    if summary["status"] != "ok":
        name, why = next(iter(summary["failures"].items()))
        which = f"room {name}" if name else "the calibrated network"
        print(
            f"jpanocal calibrate: error: {which} is not a usable result: {why}; no checkpoint "
            f"written for it (see {args.out}/summary.json)",
            file=sys.stderr,
        )
        return EXIT_FAILED_RUN
    return 0


def _typed_flags(p: argparse.ArgumentParser, *flags) -> None:
    """``add_argument(flag, type=kind, default=default, help=text)`` for each
    ``(flag, kind, default, text)``."""
    for flag, kind, default, text in flags:
        p.add_argument(flag, type=kind, default=default, help=text)


def _cmd_synth(args: argparse.Namespace) -> int:
    from jpanocal.data import synthetic

    sizes = _from_args(args, "seed", "area", "samples", n_rooms="rooms", h="height", w="width")
    paths = synthetic.make_dataset(
        Path(args.out), args.domain, cameras_per_room=args.cameras, progress=True, **sizes
    )
    print(f"wrote {len(paths)} panoramas of domain {args.domain!r} to {args.out}")
    return 0


def _cmd_convert_weights(args: argparse.Namespace) -> int:
    from jpanocal import outputs
    from jpanocal.models import checkpoint, torch_import
    from jpanocal.models.unet import create_model

    out = Path(args.out)
    model = create_model(args.preset)
    if not os.path.isfile(args.input):
        raise FileNotFoundError(f"no torch checkpoint at {args.input}")
    # The output is checked (and locked) before the input is read; written aside and
    # moved into place only once complete.
    with outputs.OutputFolder(out, produces=checkpoint.CHECKPOINT_FILES, flag="OUT") as folder:
        folder.check(overwrite=args.overwrite)
        variables = torch_import.load_torch_checkpoint(
            args.input, preset=model, strict=not args.non_strict
        )
        stage = folder.staging()
        extra = {"converted_from": str(Path(args.input).resolve())}
        checkpoint.save_checkpoint(stage, model=model, **variables, extra=extra)
        folder.publish(stage)
    print(f"wrote {out} (preset {args.preset})")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from jpanocal import predict

    predict.run_predict(
        args.data,
        **_from_args(
            args,
            *("checkpoint", "out", "batch_size", "ply", "allow_aspect", "overwrite"),
            h="height",
            w="width",
        ),
    )
    return 0


def _add_predict_parser(sub) -> None:
    """``jpanocal predict``: depth of every panorama of a folder (or one image), as
    ``<stem>_depth.npy`` (metres), ``<stem>_depth.png`` (uint16, 1/512 m, 65535 missing),
    optionally ``<stem>.ply``, and ``predict.json`` (jpanocal/predict.py)."""
    from jpanocal import pipeline

    p = sub.add_parser(
        "predict",
        help="depth of every panorama of a folder: .npy, 16-bit .png, optional .ply",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--data", required=True, help="a 2:1 panorama, or a folder of them (or its rgb/)"
    )
    p.add_argument(
        "--checkpoint",
        default=pipeline.JobConfig().checkpoint,
        help="bundled model name or checkpoint folder (e.g. a calibrate run's checkpoint/)",
    )
    p.add_argument("--out", default="out/predict", type=Path, help="output folder")
    p.add_argument(
        "--height",
        type=int,
        default=None,
        help="model input height; the depth is written at this size (None: the "
        "checkpoint's native size, else 128; --width defaults to 2 × height)",
    )
    p.add_argument("--width", type=int, default=None, help="model input width")
    p.add_argument("--batch-size", type=int, default=4, help="panoramas per batch")
    p.add_argument(
        "--ply", action="store_true", help="also write <stem>.ply, the coloured point cloud"
    )
    p.add_argument(
        "--allow-aspect",
        action="store_true",
        help="resample a panorama that is not 2:1 to the model's size instead of refusing it",
    )
    _safety_flags(p, overwrite="write into an --out that holds an earlier predict run")
    p.set_defaults(func=_cmd_predict)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``jpanocal calibrate: error: argument --lr: …``),
    exit status 2, no usage block."""

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message}\n")


def _safety_flags(p: argparse.ArgumentParser, *, overwrite: str | None) -> None:
    if overwrite is not None:
        p.add_argument("--overwrite", action="store_true", help=overwrite)
    p.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show Python tracebacks (also JPANOCAL_DEBUG=1)",
    )


def build_parser() -> argparse.ArgumentParser:
    from jpanocal import __version__

    parser = _Parser(prog="jpanocal", description="Test-time calibration of panoramic depth.")
    parser.add_argument("--version", action="version", version=f"jpanocal {__version__}")
    parser.add_argument(
        "--debug", action="store_true", help="show Python tracebacks (also JPANOCAL_DEBUG=1)"
    )
    parser.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not store or reuse compiled programs on disk (default folder "
        "~/.cache/jpanocal/xla; JPANOCAL_COMPILE_CACHE=0 or a folder)",
    )
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("demo", help="geometry demo on a built-in box room")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=256)
    _safety_flags(p, overwrite=None)
    p.set_defaults(func=_cmd_demo)
    from jpanocal import calibrate as C
    from jpanocal import pipeline

    data, job, calib = pipeline.DataConfig(), pipeline.JobConfig(), C.CalibConfig()
    for name in ("calibrate", "evaluate"):
        ev = name == "evaluate"
        p = sub.add_parser(
            name,
            help="depth metrics of checkpoints" if ev else "test-time calibration",
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        p.add_argument("--synthetic", default=data.synthetic, help="built-in synthetic domain")
        p.add_argument("--data", default=data.data, help="dataset folder (instead of --synthetic)")
        p.add_argument(
            "--format",
            default=data.fmt,
            help="layout of --data: auto (recognised from the folder), stanford, omniscenes, "
            "pano3d (Matterport3D), 3d60, structured3d or folder",
        )
        _typed_flags(
            p,
            (
                "--min-depth",
                float,
                data.min_depth,
                "ground-truth depth below this (m) is invalid, not scored",
            ),
            (
                "--max-depth",
                float,
                data.max_depth,
                "ground-truth depth above this (m) is invalid (hole codes such as 1e10); "
                "the metrics still cap valid gt at 10 m as the original does",
            ),
        )
        p.add_argument(
            "--omniscenes-split",
            default=data.omniscenes_split,
            help="OmniScenes' own split (its <split>_pano folder); not --split",
        )
        p.add_argument(
            "--checkpoint",
            default=[job.checkpoint] if ev else job.checkpoint,
            nargs="+" if ev else None,
            help="bundled model name or checkpoint folder",
        )
        p.add_argument(
            "--out", default=None if ev else "out/calibrate", type=Path, help="output folder"
        )
        room = "folder layout: regex on file names, group 1 = room (None: <room>__<cam>)"
        p.add_argument("--room-pattern", default=data.room_pattern, help=room)
        p.add_argument("--allow-aspect", action="store_true", help="resample non-2:1 input")
        native = "model input height (None: the checkpoint's native size)"
        p.add_argument("--height", type=int, default=data.h, help=native)
        p.add_argument("--width", type=int, default=data.w, help="model input width (None: 2h)")
        p.add_argument("--rooms", type=int, default=data.rooms, help="synthetic rooms")
        p.add_argument(
            "--cameras", type=int, default=data.cameras, help="synthetic cameras per room"
        )
        p.add_argument("--seed", type=int, default=data.seed, help="world, keys and split seed")
        p.add_argument(
            "--batch-size",
            type=int,
            default=8 if ev else calib.optim.batch_size,
            help="panoramas per step" + (" (evaluation)" if ev else ""),
        )
        p.add_argument("--skip-bad", action="store_true", help="log and skip unreadable images")
        _safety_flags(
            p,
            overwrite="replace the outputs of an earlier run in --out (a folder holding "
            "anything else is refused)" + ("" if ev else "; discards an interrupted run's state"),
        )
        if not ev:
            p.add_argument(
                "--method",
                default=calib.method,
                choices=list(C.METHODS),
                metavar="NAME",
                help="the calibration method (calibrate.METHODS): ours (the paper's), "
                "ours-pinned, gt (supervised bound), none, the baselines (tent, bn-stats, "
                "flip, mask, pseudo-label, photometric, t2net, crdoco, feature-consistency), "
                "the ablations ours-no-*",
            )
            p.add_argument("--mode", default=job.mode, help="online | offline")
            _typed_flags(
                p,
                ("--split", float, calib.split, "offline: training fraction per room"),
                (
                    "--n-aug",
                    int,
                    None,
                    "offline: augmented copies (None: the supplement's, 20 at 5%%, else 10)",
                ),
            )
            p.add_argument(
                "--steps", type=int, default=job.steps, help="stop after this many steps"
            )
            p.add_argument(
                "--epochs", type=int, default=calib.optim.epochs, help="passes over the data"
            )
            p.add_argument(
                "--lr",
                type=float,
                default=calib.optim.lr,
                help=f"Adam learning rate (None: the {calib.optim.lr_preset!r} preset, "
                f"{calib.optim.learning_rate:g})",
            )
            p.add_argument(
                "--stretch-thresholds",
                default=job.stretch_thresholds,
                help="stretch trigger on mean(ln D): code (0.1,0.9), source (the model's "
                "own source-domain 5-95%% range, from its meta.json) or LO,HI",
            )
            p.add_argument(
                "--camera-height",
                default=job.camera_height,
                metavar="H|LO,HI",
                help="the camera's known height above the floor in metres (a robot's "
                "mount: H, read as H/1.1 to 1.1H; or a range LO,HI), for the floor trigger "
                "of --method ours-floor (default: the model's own band, from its meta.json)",
            )
            p.add_argument(
                "--noise-threshold",
                type=float,
                default=calib.noise_threshold,
                help="the noise-gate pre-pass: re-estimate the shallow BatchNorm "
                "statistics where the images' noise sigma exceeds this (default: 3x the "
                "model's source band, from its meta.json)",
            )
            p.add_argument(
                "--impulse-threshold",
                type=float,
                default=calib.impulse_threshold,
                help="the noise gate's second measure (salt-and-pepper noise): re-estimate "
                "where the images' fraction of impulse elements exceeds this (default 0.001)",
            )
            p.add_argument(
                "--prepass",
                default=",".join(x.replace("_", "-") for x in C.DEFAULT_PREPASSES),
                metavar="NAMES",
                help="the pre-passes run around the method, before its first step and on what "
                "it predicts (they compose with every method): 'none', or comma-separated "
                "names of noise-gate (re-estimate the shallow BatchNorm statistics where the "
                "images are noisier than the source's) and level (rotate tilted cameras "
                "upright); default: both. Not the paper's: jpanocal's (docs/decisions.md)",
            )
            p.add_argument(
                "--noise-per-batch",
                action="store_true",
                help="where the noise gate fired, predict every image with the re-estimated "
                "statistics, not each image with the set its own noise verdict asks for "
                "(the behaviour before 2026-12-17; the checkpoint then carries one set)",
            )
            p.add_argument(
                "--noise-blend",
                default=calib.noise_blend,
                choices=C.NOISE_BLENDS,
                help="where the noise gate fired by sigma: ramp (the default) blends the "
                "re-estimated statistics in, by how far sigma is above the threshold (fully "
                "from twice it); full replaces the source's outright (before 2026-12-18)",
            )
            p.add_argument(
                "--level-threshold",
                type=float,
                default=calib.upright_threshold,
                metavar="DEG",
                help="the level pre-pass: rotate a panorama "
                "upright where its estimated tilt exceeds this many degrees",
            )
            p.add_argument(
                "--hole-fill",
                type=int,
                default=C.AugConfig().hole_fill,
                metavar="N",
                help="fill the holes of every warped view with N rounds of a masked 3x3 mean "
                "before the network sees it (0, the original's: black holes, which make the "
                "network predict nearer; AugConfig.hole_fill)",
            )
            p.add_argument(
                "--geometry-residual",
                default=C.LossConfig().geometry_residual,
                choices=C.GEOMETRY_RESIDUALS,
                help="the Chamfer and point-to-plane residuals: metric (the original's, in "
                "metres, which the terms can lower by shrinking the depth) or relative (divided "
                "by the moved point's range: unchanged when the depth and the pose scale "
                "together; LossConfig.geometry_residual)",
            )
            p.add_argument(
                "--shared-pose",
                action="store_true",
                help="one pose for the Chamfer and normal terms (faster; not the original's)",
            )
            p.add_argument(
                "--conv",
                default=job.conv,
                choices=("auto", "default", "onednn"),
                help="convolution implementation; auto (the default): oneDNN's on CPU where "
                "it is installed and builds (x86-64 Linux), else XLA's (default)",
            )
            p.add_argument(
                "--resume",
                action="store_true",
                help="continue the interrupted run on --out from its last saved state "
                "(same flags; ends as an uninterrupted run would)",
            )
            p.add_argument(
                "--save-every",
                type=int,
                default=pipeline.SAVE_EVERY,
                help="save the run's state every N steps (and after each network's last) "
                "for --resume",
            )
        p.set_defaults(func=_cmd_calibrate)
    p = sub.add_parser("synth", help="render synthetic rooms to disk (Stanford2D3D layout)")
    p.add_argument("--domain", default="source", help="source or one of the ten target domains")
    p.add_argument("--rooms", type=int, default=10)
    p.add_argument("--cameras", type=int, default=4, help="cameras per room")
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--area", default="area_1", help="area folder name")
    p.add_argument(
        "--samples", type=int, default=4, choices=(1, 4), help="rays per pixel (anti-aliasing)"
    )
    p.add_argument("--out", required=True, help="output folder")
    _safety_flags(p, overwrite=None)
    p.set_defaults(func=_cmd_synth)
    p = sub.add_parser("convert-weights", help="torch Pano3D UNet weights -> orbax checkpoint")
    p.add_argument("input", help="torch checkpoint (.pth)")
    p.add_argument("out", help="output checkpoint folder")
    p.add_argument("--preset", default="pano3d", help="pano3d, small or tiny")
    p.add_argument("--non-strict", action="store_true", help="ignore unexpected keys")
    _safety_flags(p, overwrite="replace a checkpoint written earlier at OUT")
    p.set_defaults(func=_cmd_convert_weights)
    _add_predict_parser(sub)
    # --- localize (issue 16): this parser, and _cmd_localize below `return parser`. ---
    from jpanocal.apps.localization import DatabaseConfig, LocalizeConfig

    loc, dbc = LocalizeConfig(), DatabaseConfig()
    p = sub.add_parser(
        "localize",
        help="map-free localization of a query panorama against one reference and its depth",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("query", help="query panorama (PNG or JPEG)")
    p.add_argument("ref", help="reference panorama (PNG or JPEG)")
    p.add_argument(
        "ref_depth", help="reference depth: .npy in metres, or a 16-bit PNG (see --depth-scale)"
    )
    p.add_argument(
        "--depth-scale",
        type=float,
        default=None,
        help="depth units per metre (None: 512 for a PNG, as Stanford2D3D; 1 for .npy)",
    )
    p.add_argument("--height", type=int, default=None, help="working height (None: the ref's)")
    p.add_argument("--width", type=int, default=None, help="working width (None: 2 × height)")
    p.add_argument("--n-translations", type=int, default=dbc.n_translations, help="N_t")
    p.add_argument("--n-rotations", type=int, default=dbc.n_rotations, help="N_r")
    p.add_argument("--features", default=dbc.features, choices=("sift", "orb"))
    p.add_argument("--top-k", type=int, default=loc.top_k, help="views retrieved")
    p.add_argument("--solver", default=loc.solver, choices=("dlt", "upright"))
    p.add_argument("--seed", type=int, default=loc.seed, help="database and RANSAC seed")
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")
    p.set_defaults(func=_cmd_localize)
    return parser


def _cmd_localize(args: argparse.Namespace) -> int:
    """Print the query's pose in the reference frame; exit 1 when it is not localized."""
    import dataclasses
    import json

    import numpy as np

    from jpanocal.apps import localization as L
    from jpanocal.data import io

    query, ref = io.read_rgb(args.query), io.read_rgb(args.ref)
    if str(args.ref_depth).lower().endswith(".npy"):
        depth = io.read_depth_npy(args.ref_depth, scale=args.depth_scale or 1.0)
    else:
        scale = args.depth_scale or io.DEPTH_UNITS_PER_METRE
        depth = io.read_depth_png(args.ref_depth, scale=scale)
    h = args.height or ref.shape[0]
    w = args.width or (2 * args.height if args.height else ref.shape[1])
    if h < 16 or w < 32:
        raise ValueError(f"expected a working size of at least 16×32, got {h}×{w}")
    query, ref = io.resize_rgb(query, h, w), io.resize_rgb(ref, h, w)
    depth = io.resize_depth(depth, h, w)
    if not np.any(depth > 0):
        raise ValueError(f"{args.ref_depth}: no valid depth (every pixel is 0 or missing)")
    db_cfg = dataclasses.replace(
        L.DatabaseConfig(),
        n_translations=args.n_translations,
        n_rotations=args.n_rotations,
        features=args.features,
        seed=args.seed,
    )
    cfg = L.LocalizeConfig(database=db_cfg, top_k=args.top_k, solver=args.solver, seed=args.seed)
    r = L.localize(query, ref, depth, config=cfg)
    centre = -r.R.T @ r.t
    print(f"localized: {'yes' if r.success else 'no (' + r.reason + ')'}")
    print(f"inliers: {r.inliers} of {len(r.matches)} matches (view {r.view})")
    print("R (reference -> query):")
    for row in r.R:
        print("  " + " ".join(f"{x: .6f}" for x in row))
    print("t (m): " + " ".join(f"{x: .6f}" for x in r.t))
    print("query centre in the reference frame (m): " + " ".join(f"{x: .4f}" for x in centre))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "success": r.success,
            "reason": r.reason,
            "R": r.R.tolist(),
            "t": r.t.tolist(),
            "centre": centre.tolist(),
            "inliers": r.inliers,
            "matches": len(r.matches),
            "view": r.view,
            "size": [h, w],
            "timings": r.timings,
        }
        args.out.write_text(json.dumps(payload, indent=2))
        print(f"wrote {args.out}")
    return 0 if r.success else 1


def main(argv: list[str] | None = None) -> int:
    """The ``jpanocal`` command; returns the exit status (module docstring).

    Called with ``argv=None`` (the console script, ``python -m jpanocal.cli``) it owns
    the process: Ctrl-C then ends it at once, with status 130, even inside a compilation
    (:func:`jpanocal._interrupt.exit_on_interrupt`). Called with a list (tests, other programs), Ctrl-C is
    a ``KeyboardInterrupt`` caught here, and the status is returned.
    """
    args_list = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args_list or os.environ.get("JPANOCAL_DEBUG", "") not in ("", "0")
    _current["command"] = next((a for a in args_list if not a.startswith("-")), None)
    if argv is None and not debug:
        _interrupt.exit_on_interrupt(lambda: f"{_prog()}: interrupted", EXIT_INTERRUPTED)
    import warnings

    shown = warnings.showwarning
    if not debug:
        warnings.showwarning = _one_line_warning
    try:
        return _main(args_list, debug)
    except KeyboardInterrupt:
        if debug:
            raise
        _say(f"{_prog()}: interrupted")
        return EXIT_INTERRUPTED
    finally:
        warnings.showwarning = shown


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one line, ``jpanocal <command>: warning: …`` (``--debug``: Python's
    own form, with the file and the source line)."""
    text = str(message).removeprefix("jpanocal: ")
    print(f"{_prog()}: warning: {text}", file=file or sys.stderr, flush=True)


_current: dict[str, str | None] = {"command": None}


def _prog() -> str:
    return "jpanocal" + (f" {_current['command']}" if _current["command"] else "")


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _main(args_list: list[str], debug: bool) -> int:
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(args_list)
        except SystemExit as err:  # argparse: --help, --version, or a one-line error
            return err.code if isinstance(err.code, int) else EXIT_USER_ERROR
        if args.command is None:
            parser.print_help()
            return 0
        _current["command"] = args.command
        if not args.no_compile_cache:
            from jpanocal import compile_cache

            compile_cache.enable()
        return args.func(args)
    except Exception as err:  # noqa: BLE001 - the one place where errors become messages
        if debug:
            raise
        return _report(err)


def _report(err: Exception) -> int:
    from jpanocal.models.torch_import import StateDictMismatchError

    lines = str(err).strip().splitlines() or [type(err).__name__]
    if isinstance(err, StateDictMismatchError):  # the whole report: every key concerned
        _say(f"{_prog()}: error: " + "\n".join(lines))
        return EXIT_USER_ERROR
    if isinstance(err, ValueError | OSError | ImportError):
        _say(f"{_prog()}: error: {lines[0]}")
        return EXIT_USER_ERROR
    _say(
        f"{_prog()}: error: unexpected {type(err).__name__}: {lines[0]} (pass --debug or set "
        "JPANOCAL_DEBUG=1 for the traceback)"
    )
    return EXIT_UNEXPECTED


if __name__ == "__main__":
    sys.exit(main())
