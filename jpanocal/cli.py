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
        p.add_argument("--format", default=data.fmt, help="stanford | omniscenes | folder")
        p.add_argument(
            "--checkpoint",
            default=[job.checkpoint] if ev else job.checkpoint,
            nargs="+" if ev else None,
            help="bundled model name or checkpoint folder",
        )
        p.add_argument(
            "--out", default=None if ev else "out/calibrate", type=Path, help="output folder"
        )
        p.add_argument("--height", type=int, default=data.h, help="panorama height")
        p.add_argument("--width", type=int, default=data.w, help="panorama width")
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
