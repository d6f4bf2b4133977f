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


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from jpanocal import pipeline

    if args.command == "evaluate":
        pipeline.run_evaluate(
            checkpoints=args.checkpoint,
            out=args.out,
            synthetic=args.synthetic,
            data=args.data,
            fmt=args.format,
            h=args.height,
            w=args.width,
            rooms=args.rooms,
            cameras=args.cameras,
            seed=args.seed,
            batch_size=args.batch_size,
            skip_bad=args.skip_bad,
        )
        return 0
    pipeline.run_calibrate(
        out=args.out,
        checkpoint=args.checkpoint,
        synthetic=args.synthetic,
        data=args.data,
        fmt=args.format,
        method=args.method,
        mode=args.mode,
        split=args.split,
        n_aug=args.n_aug,
        steps=args.steps,
        seed=args.seed,
        skip_bad=args.skip_bad,
        h=args.height,
        w=args.width,
        rooms=args.rooms,
        cameras=args.cameras,
        lr=args.lr,
        batch_size=args.batch_size,
        epochs=args.epochs,
        stretch_thresholds=args.stretch_thresholds,
        shared_pose=args.shared_pose,
        conv=args.conv,
    )
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from jpanocal.data import synthetic

    paths = synthetic.make_dataset(
        Path(args.out),
        args.domain,
        args.rooms,
        args.cameras,
        args.height,
        args.width,
        args.seed,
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
        args.input, args.preset, strict=not args.non_strict
    )
    model = create_model(args.preset)
    extra = {"converted_from": str(Path(args.input).resolve())}
    out = checkpoint.save_checkpoint(args.out, model=model, **variables, extra=extra)
    print(f"wrote {out} (preset {args.preset})")
    return 0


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
    for name in ("calibrate", "evaluate"):
        ev = name == "evaluate"
        p = sub.add_parser(
            name, help="depth metrics of checkpoints" if ev else "test-time calibration"
        )
        p.add_argument("--synthetic", default="small", help="built-in synthetic target domain")
        p.add_argument("--data", default=None, help="dataset folder (instead of --synthetic)")
        p.add_argument("--format", default="folder", help="stanford | omniscenes | folder")
        p.add_argument(
            "--checkpoint",
            default=["synthetic-small"] if ev else "synthetic-small",
            nargs="+" if ev else None,
            help="bundled model name or checkpoint folder",
        )
        p.add_argument("--out", default=None if ev else "out/calibrate", type=Path)
        p.add_argument("--height", type=int, default=64)
        p.add_argument("--width", type=int, default=128)
        p.add_argument("--rooms", type=int, default=2, help="synthetic rooms")
        p.add_argument("--cameras", type=int, default=4, help="synthetic cameras per room")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--batch-size", type=int, default=8 if ev else 4)
        p.add_argument("--skip-bad", action="store_true", help="log and skip unreadable images")
        if not ev:
            p.add_argument("--method", default="ours")
            p.add_argument("--mode", default="offline", help="online | offline")
            p.add_argument(
                "--split", type=float, default=0.05, help="offline: training fraction per room"
            )
            p.add_argument(
                "--n-aug",
                type=int,
                default=None,
                help="offline: augmented copies (20 at 5%%, else 10)",
            )
            p.add_argument("--steps", type=int, default=None, help="stop after this many steps")
            p.add_argument("--epochs", type=int, default=1)
            p.add_argument(
                "--lr",
                type=float,
                default=None,
                help="Adam learning rate (default 1e-5, the code's)",
            )
            p.add_argument(
                "--stretch-thresholds",
                default="code",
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
                default=None,
                choices=("default", "fast", "onednn"),
                help="convolution implementation (default: the checkpoint's); onednn runs "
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
