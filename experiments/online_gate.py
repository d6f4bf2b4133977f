"""The online noise gate on arrival: a camera that turns noisy mid-stream, or clean again.

Online, ``ours``'s noise gate reads the stream batch by batch as it arrives, and
re-estimates the shallow BatchNorm statistics on the first noisy batch
(``calibrate.loops.calibrate_online``). Before session 13 it read only the first batch,
so a stream that starts clean never had its noise corrected. Since session 14 each image
is predicted with the statistics its own verdict asks for (``shallow_bn``, "Per image at
prediction"); before, every image from the firing batch on had the re-estimated ones.
Two measurements:

1. **Mixed streams.** Each of ``--rooms-per-domain`` source rooms (``paper_tables.py``'s
   control rooms) is streamed camera by camera, with one of the noise domains' shifts
   (``jpanocal.shifts``) on some cameras: ``clean-noisy``, the first ``--clean`` cameras
   as rendered and the rest noisy (lights dimmed, gain up); ``noisy-clean``, all but the
   last ``--clean`` noisy (the lights back on). The stream runs in batches of 4 at lr
   1e-5, as ``paper_tables.py --mode online`` does, under each of ``GATES`` (``first
   batch`` only on ``clean-noisy``, where the script checks that the first batch was
   silent). Both the online rows (predict, then step) and ``after`` (the final network
   on the whole stream, as its checkpoint predicts) are scored against the unadapted
   model on the same images: the statistic is the per-room relative change of the noisy
   cameras' mean MAE and of the clean ones', with a bootstrap 95 % interval over rooms,
   and the paired per-room difference per image − per batch; beside it, the same for the
   scale-free MAE, and the drift (mean Δ mean ln D̂; the online rows carry their
   prediction's scale, ``C.image_metrics(scale=True)``).
2. **The benchmark's own streams.** For every domain's ``paper_tables.py --mode online``
   stream (10 rooms of 10 cameras in turn, batches of 4), the batch on which the gate
   fires, from the images alone, and how many images are noisy on their own. Where it
   fires on batch 0 or on none, the gate on arrival gives exactly the earlier gate's
   result, and that table stands as measured.

    PYTHONPATH=. python experiments/online_gate.py --lr 1e-5 [--part mixed|streams]

Writes JSON, CSV and ``online_gate.png`` (per noise, the noisy cameras' change under each
gate, with intervals) to ``--out``.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import _common as E
import _stats as S
import jax
import numpy as np
from tqdm import tqdm

from jpanocal import calibrate as C
from jpanocal import shifts
from jpanocal.calibrate import shallow_bn as B

NOISES = ("gaussian", "speckle", "salt_pepper")
PATTERNS = ("clean-noisy", "noisy-clean")
#: The gates compared: ``per image`` (the default ``ours``: the gate on arrival, each image
#: predicted with the statistics its own verdict asks for), ``per batch`` (session 13's gate
#: on arrival, ``noise_per_image=False``: from the firing batch on, every image with the
#: re-estimated statistics) and ``first batch`` (the gate before session 13, which read only
#: the stream's first batch: thresholds out of reach on a stream whose first batch is clean).
GATES = ("per image", "per batch", "first batch")
#: Thresholds out of reach: the gate never fires (a clean first batch's verdict, kept).
NEVER = 1e9


def parse(argv):
    p = E.parser("online_gate", __doc__.splitlines()[0])
    p.add_argument("--rooms-per-domain", dest="rooms_per_domain", type=int, default=10)
    p.add_argument(
        "--clean",
        type=int,
        default=5,
        help="clean cameras: the first (clean-noisy) or the last (noisy-clean)",
    )
    p.add_argument("--noises", nargs="+", default=list(NOISES), choices=NOISES)
    p.add_argument("--patterns", nargs="+", default=list(PATTERNS), choices=PATTERNS)
    p.add_argument(
        "--gates",
        nargs="+",
        default=["per image", "per batch"],
        choices=GATES,
        help="the gates compared (first batch: the gate before session 13)",
    )
    p.add_argument("--batch-size", dest="batch_size", type=int, default=4)
    p.add_argument(
        "--part",
        choices=("both", "mixed", "streams"),
        default="both",
        help="mixed: measurement 1 only; streams: measurement 2 only",
    )
    return p.parse_args(argv)


def noisy_stream(room, noise: str, clean: int, seed: int, *, pattern: str = "clean-noisy") -> list:
    """``room``'s cameras in order, with ``noise`` on the ones after the first ``clean``
    (``pattern`` "clean-noisy": a camera that turns noisy) or on all but the last ``clean``
    ("noisy-clean": one that turns clean again, its lights back on)."""
    if pattern not in PATTERNS:
        raise ValueError(f"expected pattern in {PATTERNS}, got {pattern!r}")
    n = len(room)
    noisy = (lambda j: j >= clean) if pattern == "clean-noisy" else (lambda j: j < n - clean)
    out = []
    for j, p in enumerate(room):
        if noisy(j):
            key = jax.random.fold_in(jax.random.key(seed), j)
            img = np.asarray(shifts.apply_shift(key, p.image, noise), np.float32)
            p = p._replace(image=img, meta={**p.meta, "noise": noise})
        out.append(p)
    return out


def image_verdicts(stream, threshold: float) -> np.ndarray:
    """Per image: whether its own σ or impulse fraction is above the gate's threshold."""
    sigma = np.asarray([B.noise_sigma(p.image) for p in stream])
    imp = np.asarray([B.impulse_fraction(p.image) for p in stream])
    return (sigma > threshold) | (imp > B.IMPULSE_THRESHOLD)


def gate_batches(stream, b: int, threshold: float) -> list[bool]:
    """Per batch of ``b``: whether the gate's median σ or impulse fraction is above its
    threshold (the images alone, as ``shallow_bn.noise_prepass`` decides)."""
    return [
        B.gate(np.stack([p.image for p in stream[s : s + b]]), threshold=threshold)["fired"]
        for s in range(0, len(stream), b)
    ]


def _configs(cfg) -> dict:
    return {
        "per image": cfg,
        "per batch": cfg.replace(noise_per_image=False),
        "first batch": cfg.replace(noise_threshold=NEVER, impulse_threshold=NEVER),
    }


def _scored(rows) -> dict[str, np.ndarray]:
    """Per image: ``mae``, ``scale_free_mae`` and ``log_depth`` (mean ln D̂) of metric rows
    that carry them (``C.image_metrics(scale=True)``, the online rows)."""
    return {k: np.asarray([r[k] for r in rows]) for k in ("mae", "scale_free_mae", "log_depth")}


def _scored_predictions(preds, panoramas) -> dict[str, np.ndarray]:
    """:func:`_scored` of depth maps against their panoramas' depth."""
    return _scored(
        [C.image_metrics(d, p.depth, scale=True) for d, p in zip(preds, panoramas, strict=True)]
    )


def _changes(before, got, sel) -> dict[str, float]:
    """One room's paired changes on the cameras ``sel``: of the mean MAE and the mean
    scale-free MAE (relative), and the drift (mean over the cameras of Δ mean ln D̂)."""
    return {
        "mae": S.relative_change(float(before["mae"][sel].mean()), float(got["mae"][sel].mean())),
        "sf": S.relative_change(
            float(before["scale_free_mae"][sel].mean()), float(got["scale_free_mae"][sel].mean())
        ),
        "drift": float((got["log_depth"][sel] - before["log_depth"][sel]).mean()),
    }


def mixed(args, model, variables, rooms, cfg) -> tuple[list[dict], dict]:
    """Measurement 1: per pattern, noise and gate, the per-room relative change of the
    noisy and the clean cameras' mean MAE and mean scale-free MAE, and their drift, online
    (as predicted, then stepped) and after (the final network, as its checkpoint
    predicts), against the unadapted model."""
    configs = _configs(cfg)
    rows, per_room = [], {}
    for pattern in args.patterns:
        # The first-batch gate is the earlier gate only where the first batch is clean.
        gates = [g for g in args.gates if not (g == "first batch" and pattern == "noisy-clean")]
        for noise in args.noises:
            rel = {(g, w): {"noisy": [], "clean": []} for g in gates for w in ("online", "after")}
            fired_at = []
            for i, room in enumerate(tqdm(rooms, desc=f"{pattern} {noise}")):
                stream = noisy_stream(room, noise, args.clean, seed=args.seed + i, pattern=pattern)
                own = np.asarray(["noise" in p.meta for p in stream])
                _, pred = C.evaluate(model, variables, stream)
                before = _scored_predictions(pred, stream)
                for g in gates:
                    res = C.calibrate_online(
                        model,
                        variables,
                        stream,
                        configs[g],
                        key=jax.random.key(args.seed + i),
                        progress=False,
                    )
                    if g != "first batch":
                        (info,) = res.prepass
                        if pattern == "clean-noisy" and info["fired"] and info["batch"] == 0:
                            raise AssertionError("the first batch fired: not a clean start")
                        if g == "per image":
                            fired_at.append(info["batch"] if info["fired"] else None)
                    assert res.eval_indices == list(range(len(stream)))
                    for when, got in (
                        ("online", _scored(res.online)),
                        ("after", _scored_predictions(res.after_predictions, stream)),
                    ):
                        for part, sel in (("noisy", own), ("clean", ~own)):
                            rel[g, when][part].append(_changes(before, got, sel))
            per_room[f"{pattern} {noise}"] = {
                **{f"{g}, {w}": v for (g, w), v in rel.items()},
                "fired_at": fired_at,
            }
            for (g, when), parts in rel.items():
                for part, values in parts.items():
                    rows.append(_row(args, pattern, noise, g, when, part, values))
            if "per image" in gates and "per batch" in gates:
                for when in ("online", "after"):
                    for part in ("noisy", "clean"):
                        diff = [
                            {k: a[k] - b[k] for k in a}
                            for a, b in zip(
                                rel["per image", when][part],
                                rel["per batch", when][part],
                                strict=True,
                            )
                        ]
                        rows.append(
                            _row(args, pattern, noise, "per image − per batch", when, part, diff)
                        )
    return rows, per_room


def _row(args, pattern, noise, gate, when, part, values) -> dict:
    """One cell over rooms (``values``: one :func:`_changes` dict a room): the mean of each
    change with its bootstrap 95 % interval, and the MAE's sign count."""
    row = {"pattern": pattern, "noise": noise, "gate": gate, "when": when, "cameras": part}
    for key, name in (("mae", "rel_change"), ("sf", "sf_change"), ("drift", "drift")):
        prefix = "" if key == "mae" else f"{key}_"
        mean, lo, hi = S.bootstrap_mean([v[key] for v in values], seed=args.seed)
        row |= {name: mean, f"{prefix}ci_lo": lo, f"{prefix}ci_hi": hi}
    improved, n = S.sign_count([v["mae"] for v in values])
    return row | {"improved": improved, "rooms": n}


def benchmark_streams(args, ns, threshold: float) -> list[dict]:
    """Measurement 2 on the streams of ``ns`` (``paper_tables.same_rooms``)."""
    import paper_tables as P

    out = []
    for d in tqdm([P.CONTROL, *E.TARGETS], desc="streams"):
        stream = [p for room in P.rooms_of(ns, d) for p in room]
        fires = gate_batches(stream, args.batch_size, threshold)
        first = next((k for k, f in enumerate(fires) if f), None)
        own = image_verdicts(stream, threshold)
        out.append(
            {
                "domain": d,
                "batches": len(fires),
                "first_firing_batch": first,
                "batches_firing": int(sum(fires)),
                "images": len(own),
                "images_noisy": int(own.sum()),
                # the earlier gate's verdict, so its statistics: batch 0 fires, or none
                "same_as_first_batch_gate": first in (0, None),
            }
        )
    return out


def _cell(r) -> str:
    bold = "**" if r["ci_lo"] > 0 or r["ci_hi"] < 0 else ""
    return (
        f"{bold}{100 * r['rel_change']:+.1f} %{bold} [{100 * r['ci_lo']:+.1f}, "
        f"{100 * r['ci_hi']:+.1f}] ({r['improved']}/{r['rooms']})"
    )


def _scale_cell(r) -> str:
    bold = "**" if r["sf_ci_lo"] > 0 or r["sf_ci_hi"] < 0 else ""
    return (
        f"{bold}{100 * r['sf_change']:+.1f} %{bold} [{100 * r['sf_ci_lo']:+.1f}, "
        f"{100 * r['sf_ci_hi']:+.1f}], {r['drift']:+.3f}"
    )


def main(argv=None) -> int:
    args = parse(argv)
    t0 = time.perf_counter()
    model, variables, meta = E.load_at_size(args)
    import paper_tables as P

    ns = P.same_rooms(args, args.rooms_per_domain)
    rooms = P.rooms_of(ns, P.CONTROL)
    cfg = E.config(args, "ours-pinned+pre")  # the default ours of sessions 9-17
    cfg = cfg.replace(optim=dataclasses.replace(cfg.optim, batch_size=args.batch_size))
    rows, per_room = (
        mixed(args, model, variables, rooms, cfg) if args.part != "streams" else ([], {})
    )
    for title, cell in (("Δ MAE", _cell), ("Δ scale-free MAE, drift Δ ln D̂", _scale_cell)):
        if rows:
            print(
                f"\n{title}\n\n| pattern | noise | gate | noisy cameras, online | clean cameras, "
                "online | noisy cameras, after | clean cameras, after |\n|---|---|---|---|---|---|---|"
            )
        for r in rows:
            if r["when"] != "online" or r["cameras"] != "noisy":
                continue
            key = (r["pattern"], r["noise"], r["gate"])
            cells = [
                cell(
                    next(
                        q
                        for q in rows
                        if (q["pattern"], q["noise"], q["gate"], q["when"], q["cameras"])
                        == (*key, when, part)
                    )
                )
                for when in ("online", "after")
                for part in ("noisy", "clean")
            ]
            unit = " (points)" if "−" in r["gate"] else ""
            print(f"| {key[0]} | {key[1]} | {key[2]}{unit} | " + " | ".join(cells) + " |")
    threshold = C.resolve_noise_threshold(meta=meta)
    streams = [] if args.part == "mixed" else benchmark_streams(args, ns, threshold)
    if streams:
        print(
            "\n| domain | batches | first firing batch | batches firing | images noisy "
            "| unchanged |"
        )
        print("|---|---:|---:|---:|---:|---|")
        for r in streams:
            print(
                f"| {r['domain']} | {r['batches']} | {r['first_firing_batch']} | "
                f"{r['batches_firing']} | {r['images_noisy']}/{r['images']} | "
                f"{'yes' if r['same_as_first_batch_gate'] else 'no'} |"
            )
    payload = {
        "args": {k: str(v) for k, v in vars(args).items()},
        "per_room": per_room,
        "streams": streams,
        "threshold": threshold,
        "env": E.environment(),
        "wall_s": time.perf_counter() - t0,
    }
    E.write(args.out, "online_gate", payload, rows or streams)
    if rows:
        figure(args.out / "online_gate.png", rows, args.noises)
    print(f"wall {time.perf_counter() - t0:.0f} s; outputs in {args.out}/online_gate.*")
    return 0


def figure(path, rows, noises) -> None:
    """Per pattern and noise: the clean and the noisy cameras' change (online) under each
    gate, with 95 % intervals: where the per-image choice matters."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = [r for r in rows if r["when"] == "online" and "−" not in r["gate"]]
    groups = sorted(
        {(r["pattern"], r["noise"]) for r in sel}, key=lambda t: (t[0], noises.index(t[1]))
    )
    bars = sorted({(r["gate"], r["cameras"]) for r in sel})
    fig, ax = plt.subplots(figsize=(8, 3.8))
    width = 0.8 / max(len(bars), 1)
    for j, (gate, part) in enumerate(bars):
        got = [
            next(
                (
                    r
                    for r in sel
                    if (r["pattern"], r["noise"], r["gate"], r["cameras"]) == (*g, gate, part)
                ),
                None,
            )
            for g in groups
        ]
        xs = np.arange(len(groups)) + (j - len(bars) / 2 + 0.5) * width
        ys = [np.nan if r is None else 100 * r["rel_change"] for r in got]
        err = [
            [0 if r is None else 100 * (r["rel_change"] - r["ci_lo"]) for r in got],
            [0 if r is None else 100 * (r["ci_hi"] - r["rel_change"]) for r in got],
        ]
        ax.bar(xs, ys, width, yerr=err, capsize=2, label=f"{gate}, {part} cameras")
    ax.axhline(0, color="k", lw=0.6)
    # Symmetric log: a clean camera's ±1 % and a per-batch +900 % on one axis.
    ax.set_yscale("symlog", linthresh=10)
    ax.set_xticks(range(len(groups)), [f"{p}\n{n}" for p, n in groups], fontsize=7)
    ax.set_ylabel("Δ online MAE against no adaptation [%] (symlog)")
    ax.set_title("a camera that turns noisy, or clean again: the statistics per image or per batch")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
