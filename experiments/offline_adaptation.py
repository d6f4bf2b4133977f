"""Figure 6 (bottom): offline adaptation on the 5% and 10% per-room splits, per target domain.

Each room's split trains (augmented N_aug = 20 at 5%, 10 at 10%, as the
supplement), for one epoch; the held-out rest of the room is evaluated. The
no-adaptation MAE is measured on the same held-out panoramas.

    PYTHONPATH=. python experiments/offline_adaptation.py [--quick] [--data PATH --format F]
"""

from __future__ import annotations

import sys

import _common as E

from jpanocal import calibrate as C
from jpanocal import pipeline

SPLITS = {0.05: 20, 0.1: 10}


def run(args, methods, splits, name, title):
    model, variables, _ = pipeline.load_model(args.checkpoint, size=(args.height, args.width))
    names = [E.method_spec(m)[0] for m in methods]
    source = E.source_set(args) if any(C.get_method(m).source for m in names) else None
    table: dict[str, dict[str, float]] = {}
    rows, full = [], {}
    for domain in E.domains_of(args):
        pans = E.panoramas(args, domain)
        for split, n_aug in splits.items():
            label = f"{domain} {int(round(split * 100))}%"
            _, test = C.split_rooms(pans, split, seed=args.seed)
            before, _ = C.evaluate(model, variables, [pans[i] for i in test])
            table[label] = {"no adaptation": C.summarize(before)["mae"]}
            full[label] = {"no adaptation": C.summarize(before)}
            rows.append(
                {"domain": domain, "split": split, "method": "no adaptation", **C.summarize(before)}
            )
            for m in methods:
                cfg = E.config(args, m, split=split, aug=C.AugConfig(n_aug=n_aug))
                res, dt = E.calibrate_offline_timed(
                    model, variables, pans, cfg, seed=args.seed, source=source
                )
                s = C.summarize(res.after)
                table[label][m] = s["mae"]
                full[label][m] = s
                rows.append(
                    {
                        "domain": domain,
                        "split": split,
                        "method": m,
                        **s,
                        "seconds": dt,
                        "steps": res.steps,
                        "skipped": res.skipped,
                    }
                )
                print(
                    f"{label:18s} {m:20s} MAE {s['mae']:.4f} ({res.steps} steps, {dt:.1f} s)",
                    flush=True,
                )
    payload = {
        "mae": table,
        "metrics": full,
        "env": E.environment(),
        "args": vars(args) | {"out": str(args.out)},
    }
    E.write(args.out, name, payload, rows)
    E.bar_figure(args.out / f"{name}.png", table, title)
    print(E.markdown(table, list(next(iter(table.values())))))
    return table, full


def main(argv=None) -> int:
    args = E.parser("offline_adaptation", __doc__.splitlines()[0]).parse_args(argv)
    methods = args.methods or (["ours", "flip"] if args.quick else ["ours", *E.BASELINES])
    splits = {0.1: 1} if args.quick else SPLITS
    run(args, methods, splits, "offline_adaptation", "Offline adaptation (Fig. 6 bottom)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
