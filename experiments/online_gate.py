"""The online noise gate on arrival: a camera that turns noisy mid-stream.

Online, ``ours``'s noise gate reads the stream batch by batch as it arrives, and
re-estimates the shallow BatchNorm statistics on the first noisy batch
(``calibrate.loops.calibrate_online``). Before session 13 it read only the first batch,
so a stream that starts clean never had its noise corrected. Two measurements:

1. **Mixed streams.** Each of ``--rooms-per-domain`` source rooms (``paper_tables.py``'s control
   rooms) is streamed camera by camera. The first ``--clean`` cameras are as rendered.
   The rest carry one of the noise domains' shifts (``jpanocal.shifts``, a camera that
   turns noisy: lights dimmed, gain up). The stream runs in batches of 4 at lr 1e-5, as
   ``paper_tables.py --mode online`` does. ``ours`` gates on arrival. Its counterpart
   ``first batch`` has the gate's thresholds out of reach, which is what a gate reading
   only the stream's clean first batch did (the script checks that the first batch was
   silent). Both are scored per image as predicted (predict, then step), against the
   unadapted model on the same images; the statistic is the per-room relative change of
   the noisy cameras' mean online MAE (and of the clean ones', the control), with a
   bootstrap 95 % interval over rooms.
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
#: Thresholds out of reach: the gate never fires (a clean first batch's verdict, kept).
NEVER = 1e9


def parse(argv):
    p = E.parser("online_gate", __doc__.splitlines()[0])
    p.add_argument("--rooms-per-domain", dest="rooms_per_domain", type=int, default=10)
    p.add_argument("--clean", type=int, default=5, help="clean cameras before the noise")
    p.add_argument("--noises", nargs="+", default=list(NOISES), choices=NOISES)
    p.add_argument("--batch-size", dest="batch_size", type=int, default=4)
    p.add_argument(
        "--part",
        choices=("both", "mixed", "streams"),
        default="both",
        help="mixed: measurement 1 only; streams: measurement 2 only",
    )
    return p.parse_args(argv)


def noisy_stream(room, noise: str, clean: int, seed: int) -> list:
    """``room``'s cameras in order, the ones after the first ``clean`` with ``noise``."""
    out = []
    for j, p in enumerate(room):
        if j >= clean:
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


def mixed(args, model, variables, rooms, cfg) -> tuple[list[dict], dict]:
    never = cfg.replace(noise_threshold=NEVER, impulse_threshold=NEVER)
    rows, per_room = [], {}
    for noise in args.noises:
        rel = {"on arrival": {"noisy": [], "clean": []}, "first batch": {"noisy": [], "clean": []}}
        fired_at = []
        for i, room in enumerate(tqdm(rooms, desc=noise)):
            stream = noisy_stream(room, noise, args.clean, seed=args.seed + i)
            before = [m["mae"] for m in C.evaluate(model, variables, stream)[0]]
            for name, c in (("on arrival", cfg), ("first batch", never)):
                res = C.calibrate_online(
                    model, variables, stream, c, key=jax.random.key(args.seed + i), progress=False
                )
                if name == "on arrival":
                    (info,) = res.prepass
                    if info["fired"] and info["batch"] == 0:
                        raise AssertionError("the stream's first batch fired: not a mixed stream")
                    fired_at.append(info["batch"] if info["fired"] else None)
                after = [m["mae"] for m in res.online]
                for part, sl in (
                    ("clean", slice(0, args.clean)),
                    ("noisy", slice(args.clean, None)),
                ):
                    rel[name][part].append(
                        S.relative_change(float(np.mean(before[sl])), float(np.mean(after[sl])))
                    )
        per_room[noise] = {**rel, "fired_at": fired_at}
        diff = np.asarray(rel["on arrival"]["noisy"]) - np.asarray(rel["first batch"]["noisy"])
        for name in rel:
            for part in ("noisy", "clean"):
                mean, lo, hi = S.bootstrap_mean(rel[name][part], seed=args.seed)
                improved, n = S.sign_count(rel[name][part])
                rows.append(
                    {
                        "noise": noise,
                        "gate": name,
                        "cameras": part,
                        "rel_change": mean,
                        "ci_lo": lo,
                        "ci_hi": hi,
                        "improved": improved,
                        "rooms": n,
                    }
                )
        mean, lo, hi = S.bootstrap_mean(diff, seed=args.seed)
        rows.append(
            {
                "noise": noise,
                "gate": "on arrival − first batch",
                "cameras": "noisy",
                "rel_change": mean,
                "ci_lo": lo,
                "ci_hi": hi,
                "improved": int(np.sum(diff < 0)),
                "rooms": len(diff),
            }
        )
    return rows, per_room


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


def main(argv=None) -> int:
    args = parse(argv)
    t0 = time.perf_counter()
    model, variables, meta = E.load_at_size(args)
    import paper_tables as P

    ns = P.same_rooms(args, args.rooms_per_domain)
    rooms = P.rooms_of(ns, P.CONTROL)
    cfg = E.config(args, "ours")
    cfg = cfg.replace(optim=dataclasses.replace(cfg.optim, batch_size=args.batch_size))
    rows, per_room = (
        mixed(args, model, variables, rooms, cfg) if args.part != "streams" else ([], {})
    )
    if rows:
        print(
            "| noise | gate | noisy cameras (Δ online MAE) | clean cameras | "
            "fired at batch |\n|---|---|---|---|---|"
        )
    for noise in args.noises if rows else []:
        for name in ("on arrival", "first batch"):
            cells = [
                _cell(
                    next(
                        r
                        for r in rows
                        if (r["noise"], r["gate"], r["cameras"]) == (noise, name, part)
                    )
                )
                for part in ("noisy", "clean")
            ]
            at = per_room[noise]["fired_at"] if name == "on arrival" else "never"
            print(f"| {noise} | {name} | {cells[0]} | {cells[1]} | {at} |")
        d = next(r for r in rows if r["noise"] == noise and r["gate"].startswith("on arrival −"))
        print(f"| {noise} | on arrival − first batch (points) | {_cell(d)} | | |")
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
    """Per noise: the noisy and the clean cameras' change under each gate, 95 % CI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6))
    bars = [
        ("on arrival", "noisy"),
        ("first batch", "noisy"),
        ("on arrival", "clean"),
        ("first batch", "clean"),
    ]
    width = 0.8 / len(bars)
    for j, (gate, part) in enumerate(bars):
        sel = [
            next(r for r in rows if (r["noise"], r["gate"], r["cameras"]) == (n, gate, part))
            for n in noises
        ]
        ys = [100 * r["rel_change"] for r in sel]
        err = [
            [100 * (r["rel_change"] - r["ci_lo"]) for r in sel],
            [100 * (r["ci_hi"] - r["rel_change"]) for r in sel],
        ]
        xs = np.arange(len(noises)) + (j - len(bars) / 2 + 0.5) * width
        ax.bar(xs, ys, width, yerr=err, capsize=2, label=f"{gate}, {part} cameras")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(range(len(noises)), noises)
    ax.set_ylabel("Δ online MAE against no adaptation [%]")
    ax.set_title("a camera that turns noisy mid-stream: the gate on arrival")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
