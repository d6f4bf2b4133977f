"""ours's noise gate: the source's noise band, and where the gate fires.

``calibrate.shallow_bn`` re-estimates the shallow BatchNorm statistics only where the
calibration images are noisier than the source's: their noise σ (scikit-image's wavelet
estimator, :func:`jpanocal.calibrate.noise_sigma`) above ``NOISE_FACTOR`` × the model's
source band, or their fraction of impulses (:func:`jpanocal.calibrate.impulse_fraction`,
salt-and-pepper noise) above ``IMPULSE_THRESHOLD``. This script measures the band, the
99th percentile of σ over held-out source panoramas (world seed ``--seed + 70 000``,
rooms no other experiment uses), both measures on each domain's images, and the
fraction of them above each threshold. ``--write-meta`` stores the
band in the checkpoint's ``meta.json`` (``meta["noise_sigma_source"]``), where
``pipeline.calibration_config`` reads it. Inference-free: images only.

    PYTHONPATH=. python experiments/noise_gate.py [--write-meta]

``--levels N ...`` adds how many encoder stages to re-estimate: on paper_tables.py's
rooms (the same rooms, splits and seeds; ``--rooms-per-domain``, default 10 rooms of 10
cameras), the shallow statistics of the first N stages are replaced by the room's
training camera's, ungated and with no adaptation step, and the room's held-out cameras
are scored against the unadapted model: the per-room relative change of MAE, its mean
with a bootstrap 95 % interval, and the rooms improved. ``--seed`` draws other rooms.

    PYTHONPATH=. python experiments/noise_gate.py --levels 1 2 3 4 --domains gaussian speckle salt_pepper dataset source small low_light

Writes JSON, CSV and ``noise_gate.png`` (σ per domain, the threshold) to ``--out``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import _common as E
import _stats as S
import numpy as np
from tqdm import tqdm

from jpanocal import calibrate as C
from jpanocal import pipeline
from jpanocal.calibrate.shallow_bn import reestimate
from jpanocal.data import synthetic

#: World seed offset of the band's source rooms (bn_gate.py's threshold rooms).
BAND_SEED = 70_000


def parse(argv):
    p = E.parser("noise_gate", __doc__.splitlines()[0])
    p.add_argument("--source-rooms", type=int, default=20, help="held-out source rooms")
    p.add_argument("--quantile", type=float, default=0.99, help="the band's source quantile")
    p.add_argument("--write-meta", action="store_true", help="store the band in meta.json")
    p.add_argument(
        "--levels",
        type=int,
        nargs="+",
        default=None,
        metavar="N",
        help="also score re-estimating the first N encoder stages (ungated, no step) on "
        "paper_tables.py's rooms",
    )
    p.add_argument(
        "--rooms-per-domain", dest="rooms_per_domain", type=int, default=10, help="--levels"
    )
    p.add_argument("--split", type=float, default=0.1, help="--levels: training fraction")
    p.set_defaults(rooms=4, cameras=4)
    return p.parse_args(argv)


def level_grid(args) -> list[dict]:
    """``--levels``: per domain and N, the per-room change of MAE when the first N
    encoder stages' statistics are the room's training camera's (no gate, no step)."""
    import paper_tables as P

    ns = P.parse(
        [
            "--rooms-per-domain",
            str(args.rooms_per_domain),
            "--seed",
            str(args.seed),
            "--checkpoint",
            args.checkpoint,
            "--height",
            str(args.height),
            "--width",
            str(args.width),
        ]
    )
    model, variables, _ = pipeline.load_model(args.checkpoint, size=(args.height, args.width))
    out = []
    for d in tqdm(args.domains or list(synthetic.DOMAINS), desc="levels"):
        rel: dict[int, list[float]] = {n: [] for n in args.levels}
        for i, room in enumerate(P.rooms_of(ns, d)):
            train, test = C.split_rooms(room, args.split, seed=P.room_seed(ns, d, i))
            held = [room[j] for j in test]
            x = np.stack([room[j].image for j in train])
            before = C.summarize(C.evaluate(model, variables, held, progress=False)[0])["mae"]
            for n in args.levels:
                layers = C.shallow_layers(model, variables["batch_stats"], levels=n)
                v = reestimate(model, variables, x, layers)
                after = C.summarize(C.evaluate(model, v, held, progress=False)[0])["mae"]
                rel[n].append(S.relative_change(before, after))
        for n, r in rel.items():
            mean, lo, hi = S.bootstrap_mean(r, seed=args.seed, n_resamples=2000)
            improved, rooms = S.sign_count(r)
            out.append(
                {
                    "domain": d,
                    "levels": n,
                    "rel_change": mean,
                    "ci": [lo, hi],
                    "improved": improved,
                    "rooms": rooms,
                }
            )
    print("| domain | " + " | ".join(f"{n} stage{'s' * (n > 1)}" for n in args.levels) + " |")
    print("|---|" + "---|" * len(args.levels))
    for d in dict.fromkeys(r["domain"] for r in out):
        cells = [
            f"{100 * r['rel_change']:+.1f} % [{100 * r['ci'][0]:+.1f}, {100 * r['ci'][1]:+.1f}] "
            f"({r['improved']}/{r['rooms']})"
            for r in out
            if r["domain"] == d
        ]
        print(f"| {d} | " + " | ".join(cells) + " |")
    return out


def sigmas(panoramas) -> list[float]:
    return [C.noise_sigma(p.image) for p in panoramas]


def impulses(panoramas) -> list[float]:
    return [C.impulse_fraction(p.image) for p in panoramas]


def main(argv=None) -> int:
    args = parse(argv)
    t0 = time.perf_counter()
    meta = pipeline.load_model(args.checkpoint)[2]
    args.height = args.height or meta["h"]
    args.width = args.width or 2 * args.height
    src = pipeline.load_panoramas(
        pipeline.DataConfig(
            synthetic=synthetic.SOURCE,
            h=args.height,
            w=args.width,
            rooms=args.source_rooms,
            cameras=args.cameras,
            seed=args.seed + BAND_SEED,
        ),
        progress=False,
    )
    src_sigma = sigmas(src)
    src_imp = impulses(src)
    band = float(np.quantile(src_sigma, args.quantile))
    threshold = C.resolve_noise_threshold(meta={C.NOISE_KEY: band})
    print(
        f"source band {band:.4f} (the {args.quantile:.0%} quantile of {len(src)} held-out "
        f"source panoramas; max {max(src_sigma):.4f}); threshold {threshold:.4f} "
        f"({C.NOISE_FACTOR} × band); impulses: source 99 % quantile "
        f"{np.quantile(src_imp, args.quantile):.5f}, max {max(src_imp):.5f}, threshold "
        f"{C.IMPULSE_THRESHOLD:.5f}"
    )
    domains = args.domains or list(synthetic.DOMAINS)
    rows, per, per_imp = [], {}, {}
    for d in tqdm(domains, desc="domains"):
        pans = pipeline.load_panoramas(E.data_config(args, d), progress=False)
        s = sigmas(pans)
        per[d] = s
        f = impulses(pans)
        per_imp[d] = f
        rows.append(
            {
                "domain": d,
                "images": len(s),
                "sigma_min": min(s),
                "sigma_median": float(np.median(s)),
                "sigma_max": max(s),
                "fires_sigma": float(np.mean(np.asarray(s) > threshold)),
                "impulses_min": min(f),
                "impulses_median": float(np.median(f)),
                "impulses_max": max(f),
                "fires_impulse": float(np.mean(np.asarray(f) > C.IMPULSE_THRESHOLD)),
                "fires": float(
                    np.mean((np.asarray(s) > threshold) | (np.asarray(f) > C.IMPULSE_THRESHOLD))
                ),
            }
        )
    print(
        "| domain | images | σ min | σ median | σ max | σ fires | impulses min | median | max "
        "| impulses fire | gate fires |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['domain']} | {r['images']} | {r['sigma_min']:.4f} | {r['sigma_median']:.4f} "
            f"| {r['sigma_max']:.4f} | {100 * r['fires_sigma']:.0f} % "
            f"| {r['impulses_min']:.5f} | {r['impulses_median']:.5f} | {r['impulses_max']:.5f} "
            f"| {100 * r['fires_impulse']:.0f} % | {100 * r['fires']:.0f} % |"
        )
    payload = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "band": band,
        "threshold": threshold,
        "source_sigma": src_sigma,
        "per_domain": per,
        "impulse_threshold": C.IMPULSE_THRESHOLD,
        "source_impulses": src_imp,
        "per_domain_impulses": per_imp,
        "env": E.environment(),
        "wall_s": time.perf_counter() - t0,
    }
    if args.levels:
        payload["levels"] = level_grid(args)
    E.write(args.out, "noise_gate", payload, rows)
    figure(args.out / "noise_gate.png", (src_sigma, per, threshold), (src_imp, per_imp))
    if args.write_meta:
        write_meta(args, band)
    print(f"wall {time.perf_counter() - t0:.0f} s; outputs in {args.out}/noise_gate.*")
    return 0


def write_meta(args, band: float) -> None:
    path = E.meta_json(args.checkpoint)
    m = json.loads(path.read_text())
    m[C.NOISE_KEY] = round(band, 5)
    m[f"{C.NOISE_KEY}_command"] = (
        f"python experiments/noise_gate.py --write-meta --source-rooms {args.source_rooms} "
        f"--cameras {args.cameras} --quantile {args.quantile} --seed {args.seed}"
    )
    path.write_text(json.dumps(m, indent=1, sort_keys=True) + "\n")
    print(f"wrote {C.NOISE_KEY} = {band:.5f} to {path}")


def figure(path, sigma, impulse) -> None:
    """Two panels: the noise σ and the impulse fraction per domain, with the thresholds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    src_sigma, per, threshold = sigma
    src_imp, per_imp = impulse
    doms = list(per)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.4), sharex=True)
    panels = (
        (axes[0], src_sigma, per, threshold, "noise σ (wavelet estimate)", 1e-4),
        (axes[1], src_imp, per_imp, C.IMPULSE_THRESHOLD, "impulse fraction (+1e-6)", 1e-6),
    )
    for ax, src, by_domain, thr, label, floor in panels:
        data = [np.asarray(v) + (floor if floor < 1e-5 else 0) for v in (src, *by_domain.values())]
        ax.boxplot(data, showfliers=True)
        ax.axhline(thr, color="r", lw=0.8, ls="--", label="threshold")
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    axes[1].set_xticks(range(1, len(doms) + 2), ["source\n(band)", *doms], rotation=35, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
