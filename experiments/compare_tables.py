"""Method against method, paired per room, across ``paper_tables.py`` runs.

``paper_tables.py`` pairs every method with the unadapted model on the same rooms. Runs
made separately (another ``--table``, other ``--methods``) use the same rooms, splits and
seeds for the same ``--seed``, ``--rooms-per-domain`` and ``--cameras``, so their rows can
be paired room by room. This script reads the JSON of several runs, checks that the
pairs match (room, seed and "before" MAE), and for ``--method`` A against every other
method B gives, per domain, the mean of ``Δ_A − Δ_B`` (``Δ`` = relative MAE change) with
its 95 % percentile-bootstrap CI over rooms (negative = A better), and counts the
domains where A is significantly better than, or beats on the mean, *every* B (issue
14's "ours beats every test-time baseline in at least 8 domains"). The control domain
(``source``) is reported, not counted. ``--wide`` prints instead one column per method
(in ``--order``): each domain's mean Δ against no adaptation (bold: its CI excludes 0),
the grand mean with its CI, the rooms improved, the domains significantly better and
worse, the scale-free change and the drift, all read from the runs' own summaries.

    PYTHONPATH=. python experiments/compare_tables.py RUN.json [RUN.json ...] --method ours
    PYTHONPATH=. python experiments/compare_tables.py RUN.json [RUN.json ...] --wide
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import _stats as S
import numpy as np

CONTROL = "source"
MEAN = "mean (targets)"


def _spec(spec) -> tuple[str, dict | None]:
    """``PATH[::m1,old=new,...]`` → the path and ``{method read: name given}`` (None: all)."""
    p, _, only = str(spec).partition("::")
    if not only:
        return p, None
    pairs = [item.partition("=") for item in only.split(",") if item]
    return p, {a: (b if sep else a) for a, sep, b in pairs}


def load_rows(paths) -> dict:
    """``{method: {(domain, room_index): row}}`` over the runs; a method in two runs, or
    two runs whose rooms differ, is an error. A run given as ``PATH::m1,m2`` contributes
    only the methods ``m1`` and ``m2`` (e.g. the baselines of a run whose ``ours`` a later
    run supersedes); ``PATH::old=new`` reads its method ``old`` under the name ``new``
    (an earlier code's ``ours`` beside today's)."""
    out: dict = defaultdict(dict)
    before: dict = {}
    for spec in paths:
        p, keep = _spec(spec)
        data = json.loads(Path(p).read_text())
        for r in data["rows"]:
            if keep is not None and r["method"] not in keep:
                continue
            r = {**r, "method": keep[r["method"]] if keep else r["method"]}
            key = (r["domain"], r["room_index"])
            if key in out[r["method"]]:
                raise ValueError(f"{p}: method {r['method']!r} already read for room {key}")
            ref = before.setdefault(key, (r["seed"], r["mae_before"]))
            if ref[0] != r["seed"] or not np.isclose(ref[1], r["mae_before"], rtol=1e-6):
                raise ValueError(
                    f"{p}: room {key} is not the same room as in an earlier run (seed "
                    f"{r['seed']} vs {ref[0]}, MAE before {r['mae_before']:.4f} vs {ref[1]:.4f})"
                )
            out[r["method"]][key] = r
    return dict(out)


def compare(rows: dict, a: str, *, seed: int = 0, n_resamples: int = 2000) -> dict:
    """Per domain and other method B: ``(mean, lo, hi)`` of ``Δ_a − Δ_b`` over the rooms
    both have, and the two methods' mean Δ."""
    if a not in rows:
        raise ValueError(f"method {a!r} is in none of the runs; there are {sorted(rows)}")
    res: dict = defaultdict(dict)
    for b in sorted(m for m in rows if m != a):
        keys = sorted(set(rows[a]) & set(rows[b]))
        for dom in sorted({k[0] for k in keys}):
            ks = [k for k in keys if k[0] == dom]
            da = np.array([rows[a][k]["rel_change"] for k in ks])
            db = np.array([rows[b][k]["rel_change"] for k in ks])
            m, lo, hi = S.bootstrap_mean(da - db, seed=seed, n_resamples=n_resamples)
            res[dom][b] = {"diff": (m, lo, hi), "a": da.mean(), "b": db.mean(), "n": len(ks)}
    return dict(res)


def markdown(res: dict, a: str) -> str:
    others = sorted({b for d in res.values() for b in d})
    head = "| domain | `" + a + "` Δ | " + " | ".join(f"− `{b}`" for b in others) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(others)]
    beats_mean, beats_sig = [], []
    for dom in sorted(res, key=lambda d: (d == CONTROL, d)):
        cells = []
        for b in others:
            c = res[dom].get(b)
            if c is None:
                cells.append("—")
                continue
            m, lo, hi = c["diff"]
            txt = f"{100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
            cells.append(f"**{txt}**" if hi < 0 or lo > 0 else txt)
        da = next(iter(res[dom].values()))["a"]
        name = f"{dom} (control)" if dom == CONTROL else dom
        lines.append(f"| {name} | {100 * da:+.1f} % | " + " | ".join(cells) + " |")
        if dom != CONTROL and all(b in res[dom] for b in others):
            if all(res[dom][b]["diff"][0] < 0 for b in others):
                beats_mean.append(dom)
            if all(res[dom][b]["diff"][2] < 0 for b in others):
                beats_sig.append(dom)
    n = sum(1 for d in res if d != CONTROL)
    lines += [
        "",
        f"Δ_A − Δ_B in percentage points, mean over rooms [95 % CI]; negative: `{a}` better; "
        "bold: the interval excludes zero.",
        f"`{a}` beats every other method on the mean in {len(beats_mean)} of {n} target "
        f"domains ({', '.join(beats_mean) or 'none'}), significantly in {len(beats_sig)} "
        f"({', '.join(beats_sig) or 'none'}).",
    ]
    return "\n".join(lines)


def load_summaries(paths) -> dict:
    """``{method: {domain: summary}}`` of the runs (``paper_tables.py``'s ``summary``;
    ``PATH::m1,m2`` as in :func:`load_rows`)."""
    out: dict = {}
    for spec in paths:
        p, keep = _spec(spec)
        for m, per in json.loads(Path(p).read_text())["summary"].items():
            if keep is not None and m not in keep:
                continue
            m = keep[m] if keep else m
            if m in out:
                raise ValueError(f"{p}: method {m!r} already read from another run")
            out[m] = per
    return out


def wide(summaries: dict, order=None) -> str:
    """One column per method: Δ per domain against no adaptation, then the grand rows."""
    methods = list(order or summaries)
    missing = [m for m in methods if m not in summaries]
    if missing:
        raise ValueError(f"methods {missing} are in none of the runs")
    first = summaries[methods[0]]
    doms = [d for d in first if d not in (MEAN, CONTROL)]

    def cell(v):
        lo, hi = v["ci"]
        t = f"{100 * v['rel_change']:+.1f}"
        return f"**{t}**" if hi < 0 or lo > 0 else t

    def row(name, fn):
        return f"| {name} | " + " | ".join(fn(summaries[m]) for m in methods) + " |"

    lines = ["| domain | " + " | ".join(f"`{m}`" for m in methods) + " |"]
    lines.append("|---|" + "---:|" * len(methods))
    for d in doms:
        lines.append(row(d, lambda s, d=d: cell(s[d])))
    if all(CONTROL in summaries[m] for m in methods):
        lines.append(row(f"{CONTROL} (control)", lambda s: cell(s[CONTROL])))

    def ci(s):
        v = s[MEAN]
        return f"{100 * v['rel_change']:+.1f} [{100 * v['ci'][0]:+.1f}, {100 * v['ci'][1]:+.1f}]"

    lines.append(row(f"mean, {len(doms)} targets [95 % CI]", ci))
    lines.append(row("rooms improved", lambda s: f"{s[MEAN]['improved']}/{s[MEAN]['rooms']}"))
    lines.append(
        row(
            "domains better / worse",
            lambda s: (
                f"{sum(s[d]['ci'][1] < 0 for d in doms)} / {sum(s[d]['ci'][0] > 0 for d in doms)}"
            ),
        )
    )
    lines.append(row("mean Δ scale-free", lambda s: f"{100 * s[MEAN]['sf_change']:+.1f}"))
    lines.append(row("mean drift Δ ln D̂", lambda s: f"{s[MEAN]['drift']:+.3f}"))
    lines += ["", "Δ MAE in %, mean over rooms; bold: the 95 % CI over rooms excludes zero."]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="experiments/compare_tables.py", description=__doc__)
    p.add_argument(
        "runs", nargs="+", help="paper_tables.py JSON outputs (PATH::m1,m2: only those methods)"
    )
    p.add_argument("--method", default="ours", help="the method A compared with the others")
    p.add_argument("--against", nargs="+", default=None, help="only these methods B")
    p.add_argument("--out", default=None, help="also write the table to this .md file")
    p.add_argument("--wide", action="store_true", help="one column per method (see above)")
    p.add_argument("--order", nargs="+", default=None, help="--wide: these methods, in order")
    args = p.parse_args(argv)
    if args.wide:
        text = wide(load_summaries(args.runs), args.order)
        print(text)
        if args.out:
            Path(args.out).write_text(text + "\n")
        return 0
    rows = load_rows(args.runs)
    if args.against:
        missing = [m for m in args.against if m not in rows]
        if missing:
            raise SystemExit(f"compare_tables: methods {missing} are in none of the runs")
        rows = {m: r for m, r in rows.items() if m == args.method or m in args.against}
    text = markdown(compare(rows, args.method), args.method)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
