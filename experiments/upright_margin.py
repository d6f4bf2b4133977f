"""Could a margin stop the levelling's misfires on untilted cameras? A grid of stricter
rules scored on a run of ``experiments/upright.py``, with nothing recomputed.

``jpanocal.upright.level`` rotates a panorama when, after its rounds, the estimated
tilt exceeds ``UPRIGHT_THRESHOLD`` (12°), the estimate converged, and a second estimate
on the panorama turned half a turn converged too and agrees within ``UPRIGHT_AGREE``
(10°). On untilted noisy cameras it still fires now and then, and such a misfire can
double that camera's MAE (BENCHMARKS.md, "A margin for the levelling"). This script
reads the per-round records of an ``upright.py`` run (every camera's tilt, residual,
half-turn residual and agreement, and the MAE of each round's levelled prediction) and
scores, for each threshold and agreement bound, the rule's change of every domain's mean
MAE and the images it levels (:func:`upright.score`), then lists the cameras outside
``--tilted`` that the library's own rule levels, with the four numbers the rule reads.

    PYTHONPATH=. python experiments/upright.py --domains rotation gaussian speckle salt_pepper low_camera small --rooms 20 --cameras 5 --rounds 5 --thresholds 12 --out experiments/results/upright_margin
    PYTHONPATH=experiments python experiments/upright_margin.py experiments/results/upright_margin/upright.json

Writes ``upright_margin.json`` beside the run's JSON (or to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import upright as X

from jpanocal import upright as U


def grid(seqs: dict, rounds: int, thresholds, agrees) -> list[dict]:
    """One row per (threshold, agreement bound): :func:`upright.score` of every domain."""
    return [
        {
            "threshold": float(t),
            "agree": float(a),
            "domains": {d: X.score(s, rounds, t, "half-turn", a) for d, s in seqs.items()},
        }
        for t in thresholds
        for a in agrees
    ]


def misfires(seqs: dict, rounds: int, tilted) -> list[dict]:
    """The cameras of the domains not in ``tilted`` that the library's rule levels: what
    the rule read (tilt, residual, half-turn residual, agreement) and their MAE before and
    levelled."""
    out = []
    for d, s in seqs.items():
        if d in tilted:
            continue
        fire = X.fires(s, rounds, U.UPRIGHT_THRESHOLD)
        for i in np.flatnonzero(fire):
            out.append(
                {
                    "domain": d,
                    "image": int(i),
                    "tilt": float(s[i, rounds, 0]),
                    "residual": float(s[i, rounds, 1]),
                    "twin_residual": float(s[i, rounds, 6]),
                    "agree": float(s[i, rounds, 7]),
                    "mae": float(s[i, 0, 2]),
                    "mae_levelled": float(s[i, rounds, 2]),
                }
            )
    return out


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="upright.json of an experiments/upright.py run")
    p.add_argument("--rounds", type=int, default=U.UPRIGHT_ITERATIONS, help="rounds the rule reads")
    p.add_argument("--thresholds", type=float, nargs="+", default=[12.0, 14.0, 16.0, 18.0])
    p.add_argument("--agree", type=float, nargs="+", default=[10.0, 7.0, 5.0, 3.0])
    p.add_argument("--tilted", nargs="+", default=["rotation"], help="domains whose cameras tilt")
    p.add_argument("--out", type=Path, default=None)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    if not args.run.is_file():
        raise SystemExit(f"no such run: {args.run}")
    run = json.loads(args.run.read_text())
    seqs = {d: np.asarray(v, np.float64) for d, v in run["sequences"].items()}
    if not 1 <= args.rounds < min(s.shape[1] for s in seqs.values()):
        raise SystemExit(f"expected 1 <= --rounds < the run's rounds + 1, got {args.rounds}")
    rows = grid(seqs, args.rounds, args.thresholds, args.agree)
    wrong = misfires(seqs, args.rounds, set(args.tilted))
    print(f"after {args.rounds} rounds; Δ mean MAE (images levelled / images)")
    print("| tilt threshold | agreement | " + " | ".join(seqs) + " |")
    print("|---:|---:|" + "---|" * len(seqs))
    for r in rows:
        cells = [
            f"{100 * c['rel_change']:+.1f} % ({c['levelled']}/{c['images']})"
            for c in r["domains"].values()
        ]
        print(f"| {r['threshold']:.0f}° | {r['agree']:.0f}° | " + " | ".join(cells) + " |")
    print(f"\nlevelled by the library's rule outside {', '.join(args.tilted)}:")
    print("| domain | image | tilt | residual | half-turn residual | agreement | MAE → levelled |")
    print("|---|---:|---:|---:|---:|---:|---|")
    for m in wrong:
        print(
            f"| {m['domain']} | {m['image']} | {m['tilt']:.1f}° | {m['residual']:.2f}° | "
            f"{m['twin_residual']:.2f}° | {m['agree']:.1f}° | "
            f"{m['mae']:.3f} → {m['mae_levelled']:.3f} |"
        )
    tilted = [d for d in args.tilted if d in seqs]
    for d in tilted:
        s = seqs[d]
        fire = X.fires(s, args.rounds, U.UPRIGHT_THRESHOLD)
        print(
            f"\n{d}: the library's rule levels {int(fire.sum())} of {len(fire)}; their "
            f"agreement {np.min(s[fire, args.rounds, 7]):.1f}–{np.max(s[fire, args.rounds, 7]):.1f}°, "
            f"tilt {np.min(s[fire, args.rounds, 0]):.1f}–{np.max(s[fire, args.rounds, 0]):.1f}°"
            if fire.any()
            else f"\n{d}: the library's rule levels none"
        )
    out = args.out or args.run.with_name("upright_margin.json")
    payload = {"args": {k: str(v) for k, v in vars(args).items()}, "grid": rows, "misfires": wrong}
    out.write_text(json.dumps(payload, indent=1))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
