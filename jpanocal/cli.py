"""The ``jpanocal`` command.

Subcommands:

* ``demo``: the geometry demo on a built-in box room; writes ``geometry_demo.png``.
* ``calibrate``: test-time calibration (online or offline) of a checkpoint on synthetic
  or real panoramas; writes metrics, a summary, the calibrated checkpoint and a figure.
* ``evaluate``: depth metrics of one or more checkpoints, data-parallel over devices.
* ``synth``: render synthetic rooms of a domain to disk in the Stanford2D3D layout.
* ``convert-weights IN.pth OUT/``: a torch Pano3D UNet checkpoint (state dict, dict with
  ``state_dict``, or pickled module) to an orbax checkpoint (needs ``jpanocal[torch]``).

Each subcommand reports bad input as one line on stderr and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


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

    job = pipeline.JobConfig(
        checkpoint=args.checkpoint,
        mode=args.mode,
        steps=args.steps,
        seed=args.seed,
        stretch_thresholds=args.stretch_thresholds,
        conv=args.conv,
    )
    n_aug = args.n_aug if args.n_aug is not None else C.supplement_n_aug(args.split)
    calib = C.CalibConfig(
        method=args.method,
        split=args.split,
        skip_bad=args.skip_bad,
        loss=C.LossConfig(shared_pose=args.shared_pose),
        optim=C.OptimConfig(lr=args.lr, batch_size=args.batch_size, epochs=args.epochs),
        aug=C.AugConfig(n_aug=n_aug),
    )
    return job, calib, _data_config(args)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from jpanocal import pipeline

    if args.command == "evaluate":
        pipeline.run_evaluate(
            args.checkpoint, data=_data_config(args), out=args.out, batch_size=args.batch_size
        )
        return 0
    job, calib, data = calibrate_configs(args)
    pipeline.run_calibrate(job=job, calib=calib, data=data, out=args.out)
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from jpanocal.data import synthetic

    paths = synthetic.make_dataset(
        Path(args.out),
        args.domain,
        n_rooms=args.rooms,
        cameras_per_room=args.cameras,
        h=args.height,
        w=args.width,
        seed=args.seed,
        area=args.area,
        samples=args.samples,
        progress=True,
    )
    print(f"wrote {len(paths)} panoramas of domain {args.domain!r} to {args.out}")
    return 0


def _cmd_convert_weights(args: argparse.Namespace) -> int:
    from jpanocal.models import checkpoint, torch_import
    from jpanocal.models.unet import create_model

    variables = torch_import.load_torch_checkpoint(
        args.input, preset=args.preset, strict=not args.non_strict
    )
    model = create_model(args.preset)
    extra = {"converted_from": str(Path(args.input).resolve())}
    out = checkpoint.save_checkpoint(args.out, model=model, **variables, extra=extra)
    print(f"wrote {out} (preset {args.preset})")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from jpanocal import predict

    predict.run_predict(
        args.data,
        checkpoint=args.checkpoint,
        out=args.out,
        h=args.height,
        w=args.width,
        batch_size=args.batch_size,
        ply=args.ply,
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
    p.set_defaults(func=_cmd_predict)


def build_parser() -> argparse.ArgumentParser:
    from jpanocal import __version__

    parser = argparse.ArgumentParser(
        prog="jpanocal", description="Test-time calibration of panoramic depth."
    )
    parser.add_argument("--version", action="version", version=f"jpanocal {__version__}")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("demo", help="geometry demo on a built-in box room")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=256)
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
        p.add_argument(
            "--min-depth",
            type=float,
            default=data.min_depth,
            help="ground-truth depth below this (m) is invalid, not scored",
        )
        p.add_argument(
            "--max-depth",
            type=float,
            default=data.max_depth,
            help="ground-truth depth above this (m) is invalid (hole codes such as 1e10); "
            "the metrics still cap valid gt at 10 m as the original does",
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
        p.add_argument(
            "--room-pattern",
            default=data.room_pattern,
            help="folder layout: a regex searched in each file stem, its first group names "
            "the room (None: <room>__<camera> stems, the rest one room)",
        )
        p.add_argument(
            "--allow-aspect",
            action="store_true",
            help="resample panoramas that are not 2:1 (with a warning) instead of refusing them",
        )
        p.add_argument(
            "--height",
            type=int,
            default=data.h,
            help="model input height (None: the checkpoint's native size; --width "
            "defaults to 2 × height)",
        )
        p.add_argument("--width", type=int, default=data.w, help="model input width")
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
        if not ev:
            p.add_argument("--method", default=calib.method, help="a name of calibrate.METHODS")
            p.add_argument("--mode", default=job.mode, help="online | offline")
            p.add_argument(
                "--split",
                type=float,
                default=calib.split,
                help="offline: training fraction per room",
            )
            p.add_argument(
                "--n-aug",
                type=int,
                default=None,
                help="offline: augmented copies (None: the supplement's, 20 at 5%%, else 10)",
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
                "--shared-pose",
                action="store_true",
                help="one pose for the Chamfer and normal terms (faster; not the original's)",
            )
            p.add_argument(
                "--conv",
                default=job.conv,
                choices=("default", "fast", "onednn"),
                help="convolution implementation (None: the checkpoint's); onednn runs "
                "them in oneDNN on CPU (pip install 'jpanocal[onednn]')",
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
    p.set_defaults(func=_cmd_synth)
    p = sub.add_parser("convert-weights", help="torch Pano3D UNet weights -> orbax checkpoint")
    p.add_argument("input", help="torch checkpoint (.pth)")
    p.add_argument("out", help="output checkpoint folder")
    p.add_argument("--preset", default="pano3d", help="pano3d, small or tiny")
    p.add_argument("--non-strict", action="store_true", help="ignore unexpected keys")
    p.set_defaults(func=_cmd_convert_weights)
    _add_predict_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, ImportError) as err:
        text = str(err).strip().splitlines() or [type(err).__name__]
        print(f"jpanocal {args.command}: error: {text[0]}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
