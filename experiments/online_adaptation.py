"""Figure 6 (top): online adaptation MAE of no adaptation and every method, per target domain.

Protocol (the original's): the panoramas of a domain stream in batches of 4; each
batch is predicted and scored against ground truth, then one calibration step is
taken. The reported MAE is the mean over the stream of those online scores.

    PYTHONPATH=. python experiments/online_adaptation.py [--quick] [--data PATH --format F]

Superseded for claims by ``paper_tables.py --mode online`` (one stream a domain, each
room's online scores paired with its own "before", bootstrap intervals over rooms). This
script scores a domain's stream as a whole and gives no interval; it is kept because
BENCHMARKS.md's earlier online table was made with it, and that table's command must
still run.
"""

from __future__ import annotations

import sys

import _common as E

from jpanocal import calibrate as C
from jpanocal import pipeline


def main(argv=None) -> int:
    args = E.parser("online_adaptation", __doc__.splitlines()[0]).parse_args(argv)
    model, variables, _ = pipeline.load_model(args.checkpoint, size=(args.height, args.width))
    methods = args.methods or (["ours", "flip"] if args.quick else ["ours", *E.BASELINES])
    need_source = any(C.get_method(m).source for m in methods)
    source = E.source_set(args) if need_source else None
    table: dict[str, dict[str, float]] = {}
    rows, timing = [], {}
    for domain in E.domains_of(args):
        pans = E.panoramas(args, domain)
        before, _ = C.evaluate(model, variables, pans)
        table[domain] = {"no adaptation": C.summarize(before)["mae"]}
        rows.append({"domain": domain, "method": "no adaptation", **C.summarize(before)})
        for m in methods:
            res, dt = E.timed(
                C.calibrate_online,
                model,
                variables,
                pans,
                E.config(args, m),
                key=E.key(args),
                progress=False,
                source=source,
            )
            s = C.summarize(res.online)
            table[domain][m] = s["mae"]
            rows.append({"domain": domain, "method": m, **s, "seconds": dt, "skipped": res.skipped})
            timing.setdefault(m, []).append(dt)
            print(f"{domain:14s} {m:20s} MAE {s['mae']:.4f}  ({dt:.1f} s)", flush=True)
    verdict = targets(table)
    payload = {
        "mae": table,
        "targets": verdict,
        "seconds": timing,
        "env": E.environment(),
        "args": vars(args) | {"out": str(args.out)},
    }
    E.write(args.out, "online_adaptation", payload, rows)
    E.bar_figure(args.out / "online_adaptation.png", table, "Online adaptation (Fig. 6 top)")
    cols = list(next(iter(table.values())))
    print(E.markdown({d: v for d, v in table.items()}, cols))
    print(verdict)
    return 0


def targets(table: dict[str, dict[str, float]]) -> dict:
    """The issue's targets, evaluated on ``table[domain][method]`` MAE."""
    doms = list(table)
    lower = [d for d in doms if table[d].get("ours", 1e9) < table[d]["no adaptation"]]
    tt = [m for m in E.TEST_TIME if any(m in table[d] for d in doms)]
    beats = [d for d in doms if all(table[d]["ours"] < table[d][m] for m in tt if m in table[d])]
    allb = [m for m in E.BASELINES if any(m in table[d] for d in doms)]
    beats_all = [
        d for d in doms if all(table[d]["ours"] < table[d][m] for m in allb if m in table[d])
    ]
    rel = {d: 1 - table[d]["ours"] / table[d]["no adaptation"] for d in doms if "ours" in table[d]}
    return {
        "ours_lowers_mae_in": f"{len(lower)}/{len(doms)}",
        "ours_beats_every_test_time_baseline_in": f"{len(beats)}/{len(doms)}",
        "ours_beats_every_baseline_incl_uda_in": f"{len(beats_all)}/{len(doms)}",
        "relative_mae_reduction": rel,
    }


if __name__ == "__main__":
    sys.exit(main())
