"""Could a photometric pre-pass do for colour and brightness what the noise gate does for noise?

``ours`` owes its gains to two pre-passes that undo a shift before any step: the noise
gate (``calibrate.shallow_bn``) and the levelling (``jpanocal/upright.py``). The three
photometric domains (``low_light`` × 0.75, ``white_balance`` diag(0.7, 0.9, 0.8),
``gamma`` I^1.5) are global colour and tone maps, so the same question arises for them:
how much would undoing the map give, and can a test-time estimate of it, from one image
and the source's image statistics, be told apart from a room that simply looks so?

Inference only, no adaptation step. On ``paper_tables.py``'s rooms (the same rooms,
splits and seeds: every room's "no pre-pass" MAE on its held-out cameras is that table's
"before"), each held-out image is scored as it is and after each pre-pass:

- ``oracle``: the domain's exact inverse (the photometric domains only): the headroom;
- ``gray_world``: each channel scaled so the image's channel ratios (channel mean over
  the mean of the three) equal the source's mean ratios;
- ``log_luminance``: a power ``I^(1/g)`` that brings the image's mean log luminance to the
  source's mean;
- ``gain``: one factor that brings the image's mean intensity to the source's;
- ``… gated``: the same, applied only to an image whose statistic lies outside the
  source's central ``--band`` (default 98 %) interval, as the noise gate fires only
  outside the source's noise band.

The source statistics come from held-out source rooms (world seed ``--seed + 70 000``,
``noise_gate.py``'s band rooms, which no table scores). The statistic per domain and
pre-pass is the per-room relative change of MAE against no pre-pass, with a bootstrap
95 % interval over rooms, the rooms improved, and for the gated ones the fraction of
images that fired.

    PYTHONPATH=. python experiments/photometric_prepass.py

Writes JSON, CSV and ``photometric_prepass.png`` (each pre-pass's change per domain, with
its interval) to ``--out``.
"""

from __future__ import annotations

import sys
import time

import _common as E
import _stats as S
import numpy as np
from tqdm import tqdm

from jpanocal import calibrate as C
from jpanocal import pipeline
from jpanocal.data import synthetic
from jpanocal.shifts import GAMMA, LOW_LIGHT_FACTOR, WHITE_BALANCE

#: World seed offset of the source statistics' rooms (noise_gate.py's BAND_SEED).
STATS_SEED = 70_000
#: Luminance floor inside the logarithm (an 8-bit step is 0.004).
EPS = 1e-3

ORACLE = {
    "low_light": lambda x: np.clip(x / LOW_LIGHT_FACTOR, 0.0, 1.0),
    "white_balance": lambda x: np.clip(x / np.asarray(WHITE_BALANCE), 0.0, 1.0),
    "gamma": lambda x: np.clip(x, 0.0, 1.0) ** (1.0 / GAMMA),
}


def statistics(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per image ``(h, w, 3)``: channel ratios, mean log luminance, mean intensity."""
    m = x.reshape(-1, 3).mean(0)
    return {
        "ratio": m / max(float(m.mean()), EPS),
        "log_lum": np.asarray(np.mean(np.log(x.mean(-1) + EPS))),
        "mean": np.asarray(m.mean()),
    }


def pre_passes(src: list[dict], band: float) -> dict:
    """The ungated and gated pre-passes from the source images' statistics ``src``."""
    stack = {k: np.stack([s[k] for s in src]) for k in src[0]}
    target = {k: v.mean(0) for k, v in stack.items()}
    q = (1 - band) / 2
    bounds = {
        k: (np.quantile(v, q, axis=0), np.quantile(v, 1 - q, axis=0)) for k, v in stack.items()
    }

    def outside(x, k):
        lo, hi = bounds[k]
        s = statistics(x)[k]
        return bool(np.any(s < lo) or np.any(s > hi))

    def gray_world(x):
        return np.clip(x * (target["ratio"] / statistics(x)["ratio"]), 0.0, 1.0)

    def log_luminance(x):
        g = float(statistics(x)["log_lum"] / target["log_lum"])
        return np.clip(x, 0.0, 1.0) ** (1.0 / g)

    def gain(x):
        return np.clip(x * (float(target["mean"]) / max(float(x.mean()), EPS)), 0.0, 1.0)

    passes = {"gray_world": (gray_world, "ratio"), "log_luminance": (log_luminance, "log_lum")}
    passes["gain"] = (gain, "mean")
    out = {name: (fn, None) for name, (fn, _) in passes.items()}
    for name, (fn, k) in passes.items():
        out[f"{name} gated"] = (fn, lambda x, k=k: outside(x, k))
    return out, {k: [float(a) for a in np.ravel(v)] for k, v in target.items()}, bounds


def main(argv=None) -> int:
    p = E.parser("photometric_prepass", __doc__.splitlines()[0])
    p.add_argument("--rooms-per-domain", dest="rooms_per_domain", type=int, default=10)
    p.add_argument("--split", type=float, default=0.1, help="the tables' training fraction")
    p.add_argument("--source-rooms", type=int, default=20, help="rooms of the statistics")
    p.add_argument("--band", type=float, default=0.98, help="the gates' central source interval")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    import paper_tables as P

    model, variables, _ = E.load_at_size(args)
    h, w = args.height, args.width
    ns = P.same_rooms(args, args.rooms_per_domain)
    src = pipeline.load_panoramas(
        pipeline.DataConfig(
            synthetic=synthetic.SOURCE,
            h=h,
            w=w,
            rooms=args.source_rooms,
            cameras=4,
            seed=args.seed + STATS_SEED,
        ),
        progress=False,
    )
    passes, target, bounds = pre_passes(
        [statistics(np.asarray(q.image, np.float64)) for q in src], args.band
    )
    domains = args.domains or [P.CONTROL, *E.TARGETS]
    rows, per_room = [], {}
    for d in tqdm(domains, desc="domains"):
        names = (["oracle"] if d in ORACLE else []) + list(passes)
        rel = {n: [] for n in names}
        rel_sf = {n: [] for n in names}  # the scale-free MAE's change, per room
        drift = {n: [] for n in names}  # mean over the held-out images of Δ mean ln D̂
        fired = {n: [] for n in names}
        for i, room in enumerate(P.rooms_of(ns, d)):
            _, test = C.split_rooms(room, args.split, seed=P.room_seed(ns, d, i))
            held = [room[j] for j in test]
            depths = [q.depth for q in held]

            def score(pans, depths=depths):
                rows, preds = C.evaluate(model, variables, pans)
                sf = np.mean([S.scale_free_mae(p, g) for p, g in zip(preds, depths, strict=True)])
                return C.summarize(rows)["mae"], float(sf), preds

            before, before_sf, before_pred = score(held)
            for n in names:
                fn, gate = (ORACLE[d], None) if n == "oracle" else passes[n]
                images = [np.asarray(q.image, np.float64) for q in held]
                fires = [gate is None or gate(x) for x in images]
                fired[n].extend(fires)
                if not any(fires):
                    rel[n].append(0.0)
                    rel_sf[n].append(0.0)
                    drift[n].append(0.0)
                    continue
                new = [
                    q._replace(image=np.asarray(fn(x), np.float32)) if f else q
                    for q, x, f in zip(held, images, fires, strict=True)
                ]
                after, after_sf, after_pred = score(new)
                rel[n].append(S.relative_change(before, after))
                rel_sf[n].append(S.relative_change(before_sf, after_sf))
                drift[n].append(S.scale_drift(before_pred, after_pred, depths))
        per_room[d] = {"mae": rel, "scale_free_mae": rel_sf, "drift": drift}
        for n in names:
            mean, lo, hi = S.bootstrap_mean(rel[n], seed=args.seed)
            improved, rooms = S.sign_count(rel[n])
            rows.append(
                {
                    "domain": d,
                    "pre_pass": n,
                    "rel_change": mean,
                    "ci_lo": lo,
                    "ci_hi": hi,
                    "improved": improved,
                    "rooms": rooms,
                    "fires": float(np.mean(fired[n])),
                    "scale_free_change": float(np.mean(rel_sf[n])),
                    "drift": float(np.mean(drift[n])),
                }
            )
    cols = ["oracle", *passes]
    print_table(rows, domains, cols, _mae_cell)
    print("\nScale-free MAE change and drift (mean over rooms), the same cells:\n")
    print_table(rows, domains, cols, _scale_cell)
    payload = {
        "args": {k: str(v) for k, v in vars(args).items()},
        "source_target": target,
        "source_bounds": {k: [np.ravel(a).tolist() for a in v] for k, v in bounds.items()},
        "per_room": per_room,
        "env": E.environment(),
        "wall_s": time.perf_counter() - t0,
    }
    E.write(args.out, "photometric_prepass", payload, rows)
    figure(args.out / "photometric_prepass.png", rows, domains, cols)
    print(f"wall {time.perf_counter() - t0:.0f} s; outputs in {args.out}/photometric_prepass.*")
    return 0


def _mae_cell(r, name: str) -> str:
    bold = "**" if r["ci_lo"] > 0 or r["ci_hi"] < 0 else ""
    fire = f", fires {100 * r['fires']:.0f} %" if name.endswith("gated") else ""
    return (
        f"{bold}{100 * r['rel_change']:+.1f} %{bold} [{100 * r['ci_lo']:+.1f}, "
        f"{100 * r['ci_hi']:+.1f}] ({r['improved']}/{r['rooms']}{fire})"
    )


def _scale_cell(r, name: str) -> str:
    return f"{100 * r['scale_free_change']:+.1f} %, {r['drift']:+.3f}"


def print_table(rows, domains, cols, cell) -> None:
    """One markdown row a domain, one ``cell(row, pre_pass)`` a pre-pass ("–": not run)."""
    print(f"| domain | {' | '.join(cols)} |")
    print("|---|" + "---|" * len(cols))
    for d in domains:
        got = [
            next((r for r in rows if (r["domain"], r["pre_pass"]) == (d, n)), None) for n in cols
        ]
        cells = ["–" if r is None else cell(r, n) for r, n in zip(got, cols, strict=True)]
        print(f"| {d} | {' | '.join(cells)} |")


def figure(path, rows, domains, cols) -> None:
    """One group of bars per domain, one bar per pre-pass, with its 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(8, 1.1 * len(domains) + 2), 4))
    width = 0.8 / len(cols)
    for j, n in enumerate(cols):
        xs, ys, err = [], [], [[], []]
        for i, d in enumerate(domains):
            r = next((r for r in rows if r["domain"] == d and r["pre_pass"] == n), None)
            if r is None:
                continue
            xs.append(i + (j - len(cols) / 2 + 0.5) * width)
            ys.append(100 * r["rel_change"])
            err[0].append(100 * (r["rel_change"] - r["ci_lo"]))
            err[1].append(100 * (r["ci_hi"] - r["rel_change"]))
        ax.bar(xs, ys, width, yerr=err, capsize=2, label=n)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(range(len(domains)), domains, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("Δ MAE against no pre-pass [%]")
    ax.set_title("photometric pre-passes, no adaptation (per-room change, 95 % CI)")
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
