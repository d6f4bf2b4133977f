"""Paper tables with error bars: per-room offline adaptation, bootstrap CIs over rooms.

Protocol. For each domain (the ten targets, plus ``source`` as a control) and each of
N rooms of C cameras, the room is adapted *independently* from the source weights:
one ``calibrate_offline`` call on that room's panoramas only, with the room's own seed
(training keys and split), on the per-room split (``--split``, 10 % → one camera of
ten, N_aug = ``supplement_n_aug(split)``), and scored on the room's held-out cameras.
The unadapted model is scored on the same held-out cameras ("before"); every method
is paired per room against that one "before".

Statistics. Per room: the relative change of MAE ``after/before − 1`` (negative =
better), the scale-free MAE (after per-image median scaling, ``_stats.scale_free_mae``)
before and after, and the scale drift ``Δ mean ln D̂`` (``_stats.scale_drift``). Per
domain: the mean relative change with a 95 % percentile-bootstrap CI over rooms (2000
resamples, seeded), the sign count (rooms improved / rooms), the mean scale-free change
and the mean drift. The mean over target domains (the control left out) has a nested
bootstrap CI (domains, then rooms within each). A method helps in a domain when the CI
lies below zero; a change whose CI spans zero is not told apart from noise.

Budget (64×128, 2 cores): a room takes about 4 s per method once compiled (3 steps of
batch 4: one training camera + 10 augmented copies; 9 held-out cameras), and each
method compiles once (about 1 min). ``--table main`` (11 domains × 10 rooms × 1
method) is then about 10 min; ``ablation`` (5 methods) about 40 min and ``baselines``
(7) about an hour. The estimate is printed after the first room (compilation counted
once) and revised after the second.

    PYTHONPATH=. python experiments/paper_tables.py                     # ours vs none
    PYTHONPATH=. python experiments/paper_tables.py --table ablation    # Table 1
    PYTHONPATH=. python experiments/paper_tables.py --table baselines   # Figure 6
    PYTHONPATH=. python experiments/paper_tables.py --quick             # smoke run (~1 min)

``--quick``: ``large`` and the control, 2 rooms × 4 cameras, the table's first method
(flags given explicitly win, e.g. ``--quick --cameras 10``).

    PYTHONPATH=. python experiments/paper_tables.py --data PATH --format stanford

``--mode online`` (Figure 6, top, with the same statistics): each domain is one
*stream*, its N rooms in turn (C cameras each), from the source weights:
``calibrate_online`` in batches of ``batch_size`` (predict and score each batch, then
step; no split, no augmentation; N·C/4 steps), the original's protocol. The per-room
statistic is the mean online MAE of the room's images against the unadapted model's
on the same images, and the scale-free MAE and the drift are those of the same online
predictions (each online row carries its prediction's scale: ``C.image_metrics(scale=
True)``; before session 15 they were the stream's final network's on the room, kept now
as ``sf_change_final`` and ``drift_final``). A room's online score
depends on the rooms streamed before it, so the rooms are not independent draws as
they are offline: the intervals are indicative. A domain's stream time and steps are
on its first room's rows.

    PYTHONPATH=. python experiments/paper_tables.py --table baselines --mode online --lr 1e-5
"""

from __future__ import annotations

import argparse
import sys
import time
import zlib

import _common as E
import _stats as S
import numpy as np
from ablation import METHODS as ABLATION
from tqdm import tqdm

from jpanocal import calibrate as C
from jpanocal import pipeline

TABLES = {
    # no adaptation is every row's "before"; `none+pre` is the pre-passes alone.
    # gt+fill is the bound: ground truth itself made views with black holes a worse teacher
    # (BENCHMARKS.md, "The supervised bound needs filled views"); gt is kept beside it.
    "main": ("gt+fill", "gt", "ours", "ours+pre", "none+pre"),
    "ablation": tuple(ABLATION),
    "baselines": (
        "ours",
        *E.TEST_TIME,
        "ours+pre",
        *(m + E.WITH_PREPASSES for m in E.TEST_TIME),
        "none+pre",
    ),
}
#: The control domain: the source itself, where adaptation has nothing to fix.
CONTROL = "source"
#: World seed offset of the control's rooms: the checkpoint trained on source seed 0
#: and validated on seed + 10 000 (pretrain_source.py), so these rooms are unseen.
CONTROL_SEED = 50_000
QUICK = {"rooms": 2, "cameras": 4}
#: The offline protocols (``--protocol``; each flag given explicitly wins). ``paper``:
#: the paper's Sec. 5.1 offline protocol as a room of OmniScenes runs it, scaled to this
#: machine: 100 cameras a room, 10 % of them (10 images) train with N_aug 10, one epoch of
#: batch 4 (28 steps), Adam at the paper's lr 1e-4. ``stanford``: the paper's Stanford
#: case ("often a single image"), the benchmark of sessions 9-17: 10 cameras a room, one
#: training image, 3 steps.
PROTOCOLS = {
    "paper": {"rooms": 6, "cameras": 100, "split": 0.1},
    "stanford": {"rooms": 10, "cameras": 10, "split": 0.1},
}


def parse(argv):
    p = E.parser("paper_tables", __doc__.splitlines()[0])
    p.add_argument(
        "--rooms-per-domain", dest="rooms", type=int, help="rooms per domain (default: the protocol's; quick 2)"
    )
    p.add_argument(
        "--protocol",
        choices=sorted(PROTOCOLS),
        default="paper",
        help="the offline protocol: paper (6 rooms × 100 cameras, 10 %% train, N_aug 10, one "
        "epoch: 28 steps a room) or stanford (10 rooms × 10 cameras: one image, 3 steps); "
        "--rooms-per-domain, --cameras and --split override its settings",
    )
    p.add_argument("--split", type=float, default=None, help="training fraction of each room")
    p.add_argument(
        "--epochs",
        type=int,
        default=1,
        help="passes over each room's training entries (1, the paper's: 3 steps a room)",
    )
    p.add_argument("--table", choices=sorted(TABLES), default="main")
    p.add_argument(
        "--mode",
        choices=("offline", "online"),
        default="offline",
        help="offline: adapt each room on its split, score its held-out cameras; online: "
        "stream each domain's rooms in turn (predict, score, step), score the stream",
    )
    p.add_argument("--resamples", type=int, default=S.N_RESAMPLES, help="bootstrap resamples")
    p.add_argument(
        "--resume",
        action="store_true",
        help="offline: keep the rows of --out's table from an earlier run with the same "
        "settings and run only the rooms and methods it lacks (results are written after "
        "every room)",
    )
    p.set_defaults(rooms=None, cameras=None)
    args = p.parse_args(argv)
    for k, v in ((QUICK if args.quick else {}) | {"split": 0.1}).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    for k, v in PROTOCOLS[args.protocol].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.data is not None:
        args.domains = ["data"]
    elif not args.domains:
        args.domains = [E.TARGETS[7], CONTROL] if args.quick else [*E.TARGETS, CONTROL]
    full = TABLES[args.table]
    args.methods = args.methods or list(full[:1] if args.quick else full)
    return args


def room_seed(args, domain: str, index: int) -> int:
    """The room's own seed (training keys and split), the same for every method."""
    return zlib.crc32(f"{args.seed}/{domain}/{index}".encode()) & 0x7FFFFFFF


def same_rooms(args, rooms_per_domain: int) -> argparse.Namespace:
    """This script's arguments for another script's ``args`` (its ``--seed``,
    ``--checkpoint``, ``--height`` and ``--width``, the latter two resolved), with
    ``rooms_per_domain`` rooms: :func:`rooms_of` and :func:`room_seed` then give that
    script this table's rooms, splits and seeds."""
    ns = parse(
        ["--protocol", "stanford", "--rooms-per-domain", str(rooms_per_domain), "--seed", str(args.seed)]
    )
    ns.checkpoint, ns.height, ns.width = args.checkpoint, args.height, args.width
    return ns


def rooms_of(args, domain: str) -> list[list]:
    """``args.rooms`` rooms of ``args.cameras`` panoramas each, one list per room."""
    # The control domain's world is its own, the targets' are the other experiments'
    # (seed None: _common.world_seed); with --data no seed is used.
    seed = args.seed + CONTROL_SEED if domain == CONTROL else None
    pans = pipeline.load_panoramas(E.data_config(args, domain, seed=seed), progress=False)
    rooms: dict = {}
    for p in pans:
        rooms.setdefault((p.meta.get("area"), p.room), []).append(p)
    usable = [r[: args.cameras] for r in rooms.values() if len(r) >= 2]
    return usable[: args.rooms]


def compile_seconds(timings: dict) -> float:
    """What the first step took beyond a steady one: compilation (about 0 once cached).

    A one-step run has no steady step to compare with: its whole step counts.
    """
    first, steady = timings["first_step_s (compile + run)"], timings["step_s_median"]
    if first is None:
        return 0.0
    return max(0.0, first - (steady or 0.0))


def image_mean(fn, preds, gts) -> float:
    """Mean over held-out images of a per-image statistic ``fn(pred, gt)``."""
    return float(np.mean([fn(d, g) for d, g in zip(preds, gts, strict=True)]))


def _before(model, variables, panoramas, *, room, seed, n_train) -> tuple[dict, np.ndarray]:
    """The unadapted model on ``panoramas``: the row's common fields and its predictions."""
    gts = [p.depth for p in panoramas]
    rows_b, pred_b = C.evaluate(model, variables, panoramas)
    b = C.summarize(rows_b)
    common = {
        "room": room,
        "seed": seed,
        "n_train": n_train,
        "n_test": len(panoramas),
        "mae_before": b["mae"],
        "abs_rel_before": b["abs_rel"],
        "sf_mae_before": image_mean(S.scale_free_mae, pred_b, gts),
        "ln_depth_before": image_mean(S.mean_log_depth, pred_b, gts),
    }
    return common, pred_b


def _after(common, pred_b, panoramas, method, a, pred_a, res, dt) -> dict:
    """One method's row: ``a`` the summary of its scores, ``pred_a`` its final predictions."""
    gts = [p.depth for p in panoramas]
    sf_a = image_mean(S.scale_free_mae, pred_a, gts)
    return {
        **common,
        "method": method,
        "mae_after": a["mae"],
        "abs_rel_after": a["abs_rel"],
        "sf_mae_after": sf_a,
        "ln_depth_after": image_mean(S.mean_log_depth, pred_a, gts),
        "rel_change": S.relative_change(common["mae_before"], a["mae"]),
        "sf_change": S.relative_change(common["sf_mae_before"], sf_a),
        "drift": S.scale_drift(pred_b, pred_a, gts),
        "steps": res.steps,
        "skipped": res.skipped,
        "reverted": res.reverted,
        # ours's noise gate (None: the method has none)
        "noise_fired": any(i["fired"] for i in res.prepass) if res.prepass else None,
        "noise_sigma": res.prepass[0]["noise_sigma"] if res.prepass else None,
        "noise_impulses": res.prepass[0]["impulse_fraction"] if res.prepass else None,
        # ours's levelling (None: the method has none): the fraction of the room's
        # panoramas levelled, and their mean estimated tilt
        "levelled": float(np.mean([u["fired"] for u in res.upright])) if res.upright else None,
        "tilt": float(np.mean([u["tilt"] for u in res.upright])) if res.upright else None,
        "seconds": dt,
        "compile_s": compile_seconds(res.timings),
    }


def room_rows(model, variables, room, configs, *, split, seed, source) -> list[dict]:
    """One row per method: every method adapts ``room`` from ``variables`` on its own."""
    _, test = C.split_rooms(room, split, seed=seed)
    held = [room[i] for i in test]
    common, pred_b = _before(
        model, variables, held, room=room[0].room, seed=seed, n_train=len(room) - len(test)
    )
    out = []
    for method, cfg in configs.items():
        res, dt = E.calibrate_offline_timed(model, variables, room, cfg, seed=seed, source=source)
        if res.eval_indices != test:
            raise RuntimeError(f"calibrate_offline held out {res.eval_indices}, expected {test}")
        # The run's own predictions of the held-out cameras (levelled ones rotated back).
        pred_a = res.after_predictions
        out.append(_after(common, pred_b, held, method, C.summarize(res.after), pred_a, res, dt))
    return out


def stream_rows(model, variables, rooms, configs, *, seed, source) -> list[list[dict]]:
    """``--mode online``: one stream of the domain's rooms in turn, per method.

    Returns one list of rows per room. A room's MAE "after" is the mean of its images'
    online scores (each predicted before the step that sees it), and so are its
    scale-free MAE and drift (the online rows' ``scale_free_mae`` and ``log_depth``; each
    image's level over its own valid pixels); ``sf_change_final`` and ``drift_final``
    are the stream's final network's on the room."""
    stream = [p for room in rooms for p in room]
    edges = np.cumsum([0] + [len(r) for r in rooms])
    befores = [
        _before(
            model,
            variables,
            room,
            room=room[0].room,
            seed=seed,
            n_train=len(stream),
        )
        for room in rooms
    ]
    out: list[list[dict]] = [[] for _ in rooms]
    for method, cfg in configs.items():
        res, dt = E.calibrate_online_timed(model, variables, stream, cfg, seed=seed, source=source)
        pred_a = res.after_predictions  # the final network's, levelled ones rotated back
        for i, (room, (common, pred_b)) in enumerate(zip(rooms, befores, strict=True)):
            lo, hi = edges[i], edges[i + 1]
            a = C.summarize(res.online[lo:hi])
            # The stream's time and steps are the whole domain's: on its first room only.
            first = i == 0
            row = _after(common, pred_b, room, method, a, pred_a[lo:hi], res, dt if first else 0.0)
            row |= _online_scale(common, pred_b, room, res.online[lo:hi], row)
            if not first:
                row["compile_s"] = 0.0
            out[i].append(row)
    return out


def _online_scale(common, pred_b, panoramas, online, row) -> dict:
    """A stream row's scale columns from its online rows (``stream_rows``); the final
    network's, which ``_after`` computed, kept as ``sf_change_final`` and ``drift_final``."""
    gts = [p.depth for p in panoramas]
    sf_a = float(np.mean([r["scale_free_mae"] for r in online]))
    ln_b = [S.mean_log_depth(d, g) for d, g in zip(pred_b, gts, strict=True)]
    return {
        "sf_change_final": row["sf_change"],
        "drift_final": row["drift"],
        "sf_mae_after": sf_a,
        "sf_change": S.relative_change(common["sf_mae_before"], sf_a),
        "ln_depth_after": float(np.mean([r["log_depth"] for r in online])),
        "drift": float(np.mean([r["log_depth"] - b for r, b in zip(online, ln_b, strict=True)])),
    }


def _summary(counts: dict, avg, mean: float, lo: float, hi: float) -> dict:
    """A summary's fields in their order: ``counts``, then the averages ``avg(column)``
    around the relative change ``mean`` and its CI ``[lo, hi]``."""
    return {
        **counts,
        "mae_before": avg("mae_before"),
        "mae_after": avg("mae_after"),
        "rel_change": mean,
        "ci": [lo, hi],
        **{k: avg(k) for k in ("sf_mae_before", "sf_mae_after", "sf_change", "drift")},
    }


def domain_summary(rows: list[dict], *, seed: int, n_resamples: int) -> dict:
    """Per-domain statistics of one method's per-room rows."""
    rel = [r["rel_change"] for r in rows]
    mean, lo, hi = S.bootstrap_mean(rel, seed=seed, n_resamples=n_resamples)
    improved, n = S.sign_count(rel)
    avg = lambda k: float(np.mean([r[k] for r in rows]))
    return _summary({"rooms": n, "improved": improved}, avg, mean, lo, hi)


def grand_summary(per_domain: dict, rows: list[dict], *, seed: int, n_resamples: int) -> dict:
    """Mean over domains (each weighs the same), nested bootstrap CI."""
    groups = {d: [r["rel_change"] for r in rows if r["domain"] == d] for d in per_domain}
    mean, lo, hi = S.nested_bootstrap_mean(groups, seed=seed, n_resamples=n_resamples)
    avg = lambda k: float(np.mean([s[k] for s in per_domain.values()]))
    counts = {
        "domains": len(per_domain),
        "rooms": sum(s["rooms"] for s in per_domain.values()),
        "improved": sum(s["improved"] for s in per_domain.values()),
    }
    return _summary(counts, avg, mean, lo, hi)


def summaries(rows: list[dict], methods, args) -> dict:
    """``{method: {domain or "mean (targets)": summary}}``."""
    out = {}
    kw = {"seed": args.seed, "n_resamples": args.resamples}
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        doms = list(dict.fromkeys(r["domain"] for r in mine))
        per = {d: domain_summary([r for r in mine if r["domain"] == d], **kw) for d in doms}
        targets = {d: s for d, s in per.items() if d != CONTROL}
        if targets:
            per["mean (targets)"] = grand_summary(targets, mine, **kw)
        out[m] = per
    return out


def markdown(summary: dict) -> str:
    head = (
        "| domain | method | MAE before | MAE after | Δ MAE [95 % CI] | improved "
        "| Δ scale-free MAE | drift Δ ln D̂ |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    doms = list(dict.fromkeys(d for per in summary.values() for d in per))
    for d in doms:
        for m, per in summary.items():
            if d not in per:
                continue
            s = per[d]
            lo, hi = s["ci"]
            name = f"{d} (control)" if d == CONTROL else d
            lines.append(
                f"| {name} | {m} | {s['mae_before']:.4f} | {s['mae_after']:.4f} "
                f"| {pct(s['rel_change'])} [{pct(lo)}, {pct(hi)}] | {s['improved']}/{s['rooms']} "
                f"| {pct(s['sf_change'])} | {s['drift']:+.3f} |"
            )
    return "\n".join(lines)


def pct(x: float) -> str:
    return f"{100 * x:+.1f} %"


def figure(path, summary: dict, title: str) -> None:
    """Per-domain mean relative change, 95 % CI error bars, one marker per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doms = list(dict.fromkeys(d for per in summary.values() for d in per))
    methods = list(summary)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(doms) + 2), 3.8))
    x = np.arange(len(doms))
    width = 0.7 / max(len(methods), 1)
    markers = "osD^vP*Xh<>"
    for j, m in enumerate(methods):
        at = [i for i, d in enumerate(doms) if d in summary[m]]
        s = [summary[m][doms[i]] for i in at]
        mean = np.array([v["rel_change"] for v in s]) * 100
        lo = np.array([v["ci"][0] for v in s]) * 100
        hi = np.array([v["ci"][1] for v in s]) * 100
        ax.errorbar(
            x[at] + (j - (len(methods) - 1) / 2) * width,
            mean,
            yerr=[mean - lo, hi - mean],
            fmt=markers[j % len(markers)],
            capsize=3,
            label=m,
        )
    ax.axhline(0.0, color="k", lw=0.8)
    if "mean (targets)" in doms:
        ax.axvline(doms.index("mean (targets)") - 0.5, color="0.6", lw=0.8, ls="--")
    ax.set_xticks(
        x,
        [f"{d}\n(control)" if d == CONTROL else d for d in doms],
        rotation=30,
        ha="right",
        fontsize=8,
    )
    ax.set_ylabel("MAE change after/before − 1 [%]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=min(4, len(methods)))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(args, name: str, rows: list[dict], timing: dict, wall: float) -> dict:
    summary = summaries(rows, args.methods, args)
    n_aug = C.supplement_n_aug(args.split)
    config = {
        "table": args.table,
        "protocol": args.protocol,
        "mode": args.mode,
        "methods": args.methods,
        "domains": args.domains,
        "rooms_per_domain": args.rooms,
        "cameras": args.cameras,
        "split": args.split,
        "n_aug": n_aug,
        "lr": args.lr,
        "epochs": args.epochs,
        "prepasses": {m: list(E.method_spec(m)[1]) for m in args.methods},
        "resamples": args.resamples,
        "control": CONTROL,
        "control_seed": args.seed + CONTROL_SEED,
    }
    payload = {
        "config": config,
        "args": vars(args) | {"out": str(args.out)},
        "env": E.environment(),
        "wall_s": wall,
        "timing": timing,
        "summary": summary,
        "rows": rows,
    }
    E.write(args.out, name, payload, rows)
    md = markdown(summary)
    how = (
        "online: each room streamed, scored before each step"
        if args.mode == "online"
        else f"{args.split:.0%} split, N_aug {n_aug}"
    )
    what = (
        f"{args.rooms} rooms × {args.cameras} cameras per domain, {how}, {args.height}×{args.width}"
    )
    head = (
        f"`{E.environment()['argv']}` ({what}; {wall / 60:.1f} min on {E.cpu_model()}). "
        f"Δ = after/before − 1 per room, mean over rooms; CI: percentile bootstrap over rooms "
        f"({args.resamples} resamples), nested over domains for the mean.\n\n"
    )
    (args.out / f"{name}.md").write_text(head + md + "\n")
    title = f"{args.table} ({args.mode}): MAE change per room, mean and 95 % bootstrap CI over rooms\n{what}"
    figure(args.out / f"{name}.png", summary, title)
    return summary


#: The settings that must match for ``--resume`` to keep an earlier run's rows.
RESUME_KEYS = ("protocol", "mode", "cameras", "split", "n_aug", "lr", "epochs")


def resumed(args, name: str) -> list[dict]:
    """The rows of an earlier run of this table in ``args.out`` (``--resume``), if its
    settings (:data:`RESUME_KEYS`, the checkpoint, size and seed) are this run's; else a
    ``SystemExit`` saying which differ. No earlier run: no rows."""
    import json

    path = args.out / f"{name}.json"
    if not path.is_file():
        return []
    old = json.loads(path.read_text())
    mine = {
        "protocol": args.protocol,
        "mode": args.mode,
        "cameras": args.cameras,
        "split": args.split,
        "n_aug": C.supplement_n_aug(args.split),
        "lr": args.lr,
        "epochs": args.epochs,
    }
    theirs = {k: old["config"].get(k) for k in RESUME_KEYS}
    for k in ("checkpoint", "height", "width", "seed"):
        mine[k], theirs[k] = getattr(args, k), old["args"].get(k)
    differ = [k for k in mine if mine[k] != theirs[k]]
    if differ:
        raise SystemExit(f"--resume: {path} was run with other settings ({', '.join(differ)})")
    rows = [r for r in old["rows"] if r["domain"] in args.domains and r["method"] in args.methods]
    print(f"resumed {len(rows)} rows from {path}", flush=True)
    return rows


def estimate(first_s: float, rows: list[dict], n_rooms: int, render_s: float, n_domains: int):
    """The run's length from its first room: compilation once, then every room like it."""
    compile_s = sum(r["compile_s"] for r in rows)
    room_s = first_s - compile_s
    total = compile_s + n_rooms * room_s + n_domains * render_s
    return (
        f"estimate: {n_rooms} rooms × {len(rows)} methods × {room_s / len(rows):.1f} s "
        f"(the first room's {first_s:.1f} s less {compile_s:.1f} s compilation) + compilation "
        f"+ rendering {render_s:.1f} s × {n_domains} domains ≈ {total / 60:.1f} min"
    )


def main(argv=None) -> int:
    args = parse(argv)
    t_start = time.perf_counter()
    mode = "_online" if args.mode == "online" else f"_{args.protocol}"
    name = args.table + mode + ("_quick" if args.quick else "")
    model, variables, _ = pipeline.load_model(args.checkpoint, size=(args.height, args.width))
    n_aug = C.supplement_n_aug(args.split)
    configs = {
        m: E.config(args, m, split=args.split, aug=C.AugConfig(n_aug=n_aug)) for m in args.methods
    }
    methods = [E.method_spec(m)[0] for m in args.methods]
    source = E.source_set(args) if any(C.get_method(m).source for m in methods) else None
    n_rooms = len(args.domains) * args.rooms
    print(
        f"{args.table}: {len(args.domains)} domains × {args.rooms} rooms × {args.cameras} cameras, "
        f"methods {', '.join(args.methods)}, "
        + ("online (each room streamed), " if args.mode == "online" else "")
        + f"split {args.split:.0%} (N_aug {n_aug}), "
        f"{args.height}×{args.width}",
        flush=True,
    )
    rows: list[dict] = resumed(args, name) if args.resume and args.mode == "offline" else []
    done = {(r["domain"], r["room_index"], r["method"]) for r in rows}
    timing: dict = {"render_s": {}, "room_s": []}
    bar = tqdm(total=n_rooms, desc="rooms", unit="room")
    for domain in args.domains:
        bar.set_postfix_str(domain)
        todo = lambda i, d=domain: {m: c for m, c in configs.items() if (d, i, m) not in done}
        if all(not todo(i) for i in range(args.rooms)):
            bar.update(args.rooms)
            continue
        rooms, dt = E.timed(rooms_of, args, domain)
        timing["render_s"][domain] = dt
        if len(rooms) < args.rooms:
            tqdm.write(f"{domain}: only {len(rooms)} rooms of ≥ 2 cameras")
            bar.total -= args.rooms - len(rooms)
        for i, room in enumerate(rooms):
            t0 = time.perf_counter()
            if args.mode == "online":
                if i == 0:  # the whole domain's stream, once
                    streamed = stream_rows(
                        model,
                        variables,
                        rooms,
                        configs,
                        seed=room_seed(args, domain, 0),
                        source=source,
                    )
                got = streamed[i]
            else:
                if not todo(i):
                    bar.update()
                    continue
                got = room_rows(
                    model,
                    variables,
                    room,
                    todo(i),
                    split=args.split,
                    seed=room_seed(args, domain, i),
                    source=source,
                )
            timing["room_s"].append(time.perf_counter() - t0)
            for r in got:
                r.update(domain=domain, room_index=i)
                tqdm.write(
                    f"{domain:13s} {i:2d} {r['method']:16s} MAE {r['mae_before']:.4f} → "
                    f"{r['mae_after']:.4f} ({r['rel_change']:+.1%}), scale-free "
                    f"{r['sf_change']:+.1%}, drift {r['drift']:+.3f}, {r['seconds']:.1f} s"
                )
            rows += got
            if args.mode == "online":
                pass  # a domain is one stream: no per-room estimate
            elif len(timing["room_s"]) == 1:
                tqdm.write(estimate(timing["room_s"][0], got, bar.total, dt, len(args.domains)))
            elif len(timing["room_s"]) == 2:
                left = (bar.total - 2) * timing["room_s"][1]
                tqdm.write(
                    f"revised: {timing['room_s'][1]:.1f} s a room once compiled ≈ "
                    f"{(time.perf_counter() - t_start + left) / 60:.1f} min in all"
                )
            bar.update()
            if args.mode == "offline":  # partial results, after every room
                write(args, name, rows, timing, time.perf_counter() - t_start)
        write(args, name, rows, timing, time.perf_counter() - t_start)  # partial results
    bar.close()
    wall = time.perf_counter() - t_start
    steady = timing["room_s"][1:] or timing["room_s"]
    timing["room_s_median_after_first"] = float(np.median(steady))
    summary = write(args, name, rows, timing, wall)
    print(markdown(summary))
    print(
        f"wall {wall:.0f} s; {timing['room_s'][0]:.1f} s first room, "
        f"{timing['room_s_median_after_first']:.1f} s per room after it (median); "
        f"outputs in {args.out}/{name}.*"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
