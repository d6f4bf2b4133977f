"""Shared plumbing of the calibration experiments: flags, data, runs, outputs.

Each experiment script parses its flags here, gets panoramas per target domain
(synthetic by default, ``--data`` for a real dataset), runs
:func:`jpanocal.calibrate.calibrate_online` / ``calibrate_offline`` and writes JSON,
CSV and a PNG to ``experiments/results/<name>/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from _machine import cpu_model  # noqa: F401  (re-exported for the experiments)

from jpanocal import calibrate as C
from jpanocal import pipeline
from jpanocal.data import synthetic

RESULTS = Path(__file__).resolve().parent / "results"
#: The target domains (the synthetic world's, without the source): the paper's ten and `low_camera`.
TARGETS = tuple(d for d in synthetic.DOMAINS if d != synthetic.SOURCE)
# The test-time baselines of Figure 6, then the UDA ones (which also see source data).
BASELINES = (
    "tent",
    "bn-stats",
    "flip",
    "mask",
    "pseudo-label",
    "photometric",
    "t2net",
    "crdoco",
    "feature-consistency",
)
TEST_TIME = ("tent", "bn-stats", "flip", "mask", "pseudo-label", "photometric")


class _Parser(argparse.ArgumentParser):
    """Fills ``--height``/``--width`` left unset with the checkpoint's native size."""

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]
        ns = super().parse_args(args, namespace)
        if getattr(ns, "height", 0) is None or getattr(ns, "width", 0) is None:
            _, _, meta = pipeline.load_model(ns.checkpoint)
            h, w = int(meta.get("h", 128)), int(meta.get("w", 256))
            if ns.height is None and ns.width is None:
                ns.height, ns.width = h, w
            elif ns.height is None:
                ns.height = ns.width // 2
            else:
                ns.width = 2 * ns.height
        if getattr(ns, "large_height", None):
            # A diagnostic world: the `large` domain's ceilings drawn from this range, in
            # this process only (the world's own are 5-9 m).
            from jpanocal.data.synthetic import sampling

            sampling._STYLES["large"] = dataclasses.replace(
                sampling._STYLES["large"], height=tuple(ns.large_height)
            )
        return ns


def parser(name: str, doc: str) -> argparse.ArgumentParser:
    p = _Parser(prog=f"experiments/{name}.py", description=doc)
    p.add_argument("--data", default=None, help="real dataset folder (one domain: 'data')")
    p.add_argument("--format", default="auto", help="layout of --data (auto: recognised)")
    p.add_argument("--checkpoint", default="synthetic-small")
    p.add_argument("--height", type=int, default=None, help="default: the checkpoint's native")
    p.add_argument("--width", type=int, default=None, help="default: 2 × height")
    p.add_argument("--rooms", type=int, default=2)
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument(
        "--lr",
        type=float,
        default=C.LR_PRESETS["paper"],
        help="Adam lr; the experiments use the paper's preset (the library's default is the code's)",
    )
    p.add_argument("--domains", nargs="+", default=None)
    p.add_argument("--methods", nargs="+", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--stretch-thresholds",
        default="code",
        help="stretch trigger: code (0.1,0.9), source (the checkpoint's meta) or LO,HI",
    )
    p.add_argument(
        "--camera-height",
        default=None,
        metavar="H|LO,HI",
        help="the camera's known height (m) for the floor trigger (ours-floor): H "
        "(H/1.1 to 1.1H) or LO,HI; default: the model's own band (its meta)",
    )
    p.add_argument(
        "--geometry-grad",
        default=C.LossConfig().geometry_grad,
        choices=("both", "warped", "original"),
        help="which cloud of the Chamfer/normal terms carries gradient (LossConfig)",
    )
    p.add_argument(
        "--stretch-sigma",
        type=float,
        default=C.LossConfig().stretch_sigma,
        help="the stretch loss's σ: factors {σ, σ²} for large scenes, their inverses for "
        "small ones (LossConfig.stretch_sigma; the paper's 0.8)",
    )
    p.add_argument(
        "--large-height",
        type=float,
        nargs=2,
        default=None,
        metavar=("LO", "HI"),
        help="diagnostic: draw the `large` domain's ceilings from [LO, HI] m in this run "
        "(default: the world's 5-9 m), to test whether its error comes from the ceiling",
    )
    p.add_argument(
        "--restore",
        type=float,
        default=C.OptimConfig().restore,
        help="stochastic restoration: after each step reset every parameter element to "
        "the reference network's with this probability (OptimConfig.restore; 0: off)",
    )
    p.add_argument("--quick", action="store_true", help="smoke run: 2 domains, 2 methods, tiny")
    p.add_argument("--out", type=Path, default=RESULTS / name)
    return p


def environment() -> dict:
    return {
        **pipeline.versions(),
        "cpu": cpu_model(),
        "argv": " ".join(sys.argv),
    }


def domains_of(args) -> list[str]:
    if args.data is not None:
        return ["data"]
    if args.domains:
        return list(args.domains)
    return list(TARGETS[7:9]) if args.quick else list(TARGETS)


def panoramas(args, domain: str) -> list:
    if args.quick:
        args.rooms, args.cameras = min(args.rooms, 1), min(args.cameras, 4)
    return pipeline.load_panoramas(data_config(args, domain), progress=False)


def rooms(args, domain: str, *, seed: int | None = None) -> dict[str, list]:
    """``domain``'s panoramas (:func:`data_config`) grouped by room, in the order loaded."""
    out: dict[str, list] = {}
    for p in pipeline.load_panoramas(data_config(args, domain, seed=seed), progress=False):
        out.setdefault(p.room, []).append(p)
    return out


def world_seed(args, domain: str) -> int:
    """The seed of ``domain``'s synthetic world: each target domain has its own."""
    return args.seed + 1000 * (TARGETS.index(domain) if domain in TARGETS else 0)


def data_config(args, domain: str, *, seed: int | None = None) -> pipeline.DataConfig:
    """Where ``domain``'s panoramas come from, at the flags' size and counts: ``--data``
    when given, else the synthetic world of ``seed`` (default :func:`world_seed`)."""
    seed = world_seed(args, domain) if seed is None else seed
    data = pipeline.DataConfig(synthetic=domain, data=args.data, fmt=args.format, seed=seed)
    return data.replace(h=args.height, w=args.width, rooms=args.rooms, cameras=args.cameras)


def load_at_size(args):
    """``(model, variables, meta)`` of ``--checkpoint`` at ``--height``/``--width``, loaded
    once; without ``--height`` at its native size, which then sets both flags."""
    if args.height is None:
        model, variables, meta = pipeline.load_model(args.checkpoint)
        args.height = meta["h"]
        if args.width in (None, meta["w"]):
            args.width = meta["w"]
            return model, variables, meta
    args.width = args.width or 2 * args.height
    return pipeline.load_model(args.checkpoint, size=(args.height, args.width))


#: A method spec's suffixes (the experiments' tables name each row by its spec, e.g.
#: ``ours+fill+pre``): ``+pre`` runs both pre-passes (``C.DEFAULT_PREPASSES``); ``+fill``
#: fills the warped views' holes (``AugConfig.hole_fill``, :data:`FILL_ROUNDS` rounds);
#: ``+rel`` makes the geometric residuals relative (``LossConfig.geometry_residual``).
WITH_PREPASSES = "+pre"
WITH_FILL = "+fill"
WITH_RELATIVE = "+rel"
FILL_ROUNDS = 16
_SUFFIXES = (WITH_PREPASSES, WITH_FILL, WITH_RELATIVE)


def method_spec(spec: str) -> tuple[str, tuple[str, ...]]:
    """``(method, prepasses)`` of a table row's spec (see :data:`WITH_PREPASSES`): ``NAME``
    is the method alone, ``NAME+pre`` with both pre-passes; ``none+pre`` is the pre-passes
    alone. Other suffixes (``+fill``) are :func:`spec_aug`'s."""
    name, *suffixes = spec.split("+")
    unknown = [x for x in suffixes if "+" + x not in _SUFFIXES]
    if unknown:
        raise SystemExit(f"method spec {spec!r}: unknown suffix {unknown} (known: {_SUFFIXES})")
    return name, C.DEFAULT_PREPASSES if WITH_PREPASSES[1:] in suffixes else ()


def spec_aug(spec: str) -> dict:
    """The ``AugConfig`` fields a spec's suffixes set (``+fill``: ``hole_fill``)."""
    return {"hole_fill": FILL_ROUNDS} if WITH_FILL[1:] in spec.split("+")[1:] else {}


def spec_loss(spec: str) -> dict:
    """The ``LossConfig`` fields a spec's suffixes set (``+rel``: ``geometry_residual``)."""
    return {"geometry_residual": "relative"} if WITH_RELATIVE[1:] in spec.split("+")[1:] else {}


def config(args, method: str, **kw) -> C.CalibConfig:
    """The experiments' CalibConfig for a method spec (:func:`method_spec`): the paper's
    lr, thresholds resolved as the CLI does."""
    spec = method
    method, prepasses = method_spec(spec)
    kw.setdefault("prepasses", prepasses)
    if spec_aug(spec):
        kw["aug"] = dataclasses.replace(kw.get("aug", C.AugConfig()), **spec_aug(spec))
    job = pipeline.JobConfig(
        checkpoint=args.checkpoint,
        stretch_thresholds=getattr(args, "stretch_thresholds", "code"),
        camera_height=getattr(args, "camera_height", None),
    )
    meta = pipeline.load_model(args.checkpoint)[2]  # thresholds, the camera-height band
    grad = getattr(args, "geometry_grad", C.LossConfig().geometry_grad)
    sigma = getattr(args, "stretch_sigma", C.LossConfig().stretch_sigma)
    loss = dataclasses.replace(
        kw.pop("loss", C.LossConfig()), geometry_grad=grad, stretch_sigma=sigma, **spec_loss(spec)
    )
    optim = C.OptimConfig(
        lr=args.lr, epochs=getattr(args, "epochs", 1), restore=getattr(args, "restore", 0.0)
    )
    calib = C.CalibConfig(method=method, optim=optim, loss=loss, **kw)
    # As the jobs do: no levelling outside the checkpoint's sizes (one warning line);
    # no --height is the checkpoint's native size, where it levels.
    size = None if args.height is None else (args.height, args.width or 2 * args.height)
    return pipeline.calibration_config(job, calib, meta, size=size, doing=f"{method} (experiments)")


def source_set(args, *, n_rooms: int = 2, cameras: int = 4, seed: int = 4242) -> list:
    """Source-domain panoramas; by default the UDA baselines' labelled set (fixed)."""
    data = pipeline.DataConfig(
        synthetic="source", h=args.height, w=args.width, rooms=n_rooms, cameras=cameras, seed=seed
    )
    return pipeline.load_panoramas(data, progress=False)


def timed(fn, *a, **kw):
    t = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t


def calibrate_offline_timed(model, variables, pans, cfg, *, seed: int, source=None):
    """``calibrate_offline`` without progress bars, its key and room split from ``seed``:
    ``(result, seconds)``."""
    return timed(
        C.calibrate_offline,
        model,
        variables,
        pans,
        cfg,
        key=jax.random.key(seed),
        progress=False,
        source=source,
        split_seed=seed,
    )


def calibrate_online_timed(model, variables, stream, cfg, *, seed: int, source=None):
    """``calibrate_online`` without progress bars, its key from ``seed``:
    ``(result, seconds)``."""
    return timed(
        C.calibrate_online,
        model,
        variables,
        stream,
        cfg,
        key=jax.random.key(seed),
        progress=False,
        source=source,
    )


def meta_json(checkpoint: str) -> Path:
    """The ``meta.json`` of a pretrained folder or bundled model name, for ``--write-meta``."""
    folder = Path(checkpoint)
    if not (folder / "meta.json").is_file():
        from jpanocal.models.pretrained import ASSETS

        folder = ASSETS / checkpoint
    path = folder / "meta.json"
    if not path.is_file():
        raise SystemExit(
            f"--write-meta needs a pretrained folder with meta.json, not {checkpoint!r}"
        )
    return path


def write(out: Path, name: str, payload: dict, rows: list[dict]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(payload, indent=2, default=str))
    pipeline.write_csv(out / f"{name}.csv", rows)


def bar_figure(path: Path, table: dict[str, dict[str, float]], title: str, ylabel: str = "MAE [m]"):
    """Grouped bars: one group per domain (outer key), one bar per method (inner key)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(table)
    methods = list(dict.fromkeys(m for g in groups for m in table[g]))
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(groups) + 2), 3.6))
    x = np.arange(len(groups))
    for j, m in enumerate(methods):
        vals = [table[g].get(m, np.nan) for g in groups]
        ax.bar(x + (j - len(methods) / 2 + 0.5) * width, vals, width, label=m)
    ax.set_xticks(x, groups, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=6, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(table: dict[str, dict[str, float]], cols: list[str], fmt: str = "{:.3f}") -> str:
    head = "| | " + " | ".join(cols) + " |"
    sep = "|---|" + "---|" * len(cols)
    body = [
        f"| {r} | " + " | ".join(fmt.format(v[c]) if c in v else "–" for c in cols) + " |"
        for r, v in table.items()
    ]
    return "\n".join([head, sep, *body])


def key(args):
    return jax.random.key(args.seed)
