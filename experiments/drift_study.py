"""Issue 14, item 1: where does the depth shrink come from, and which option stops it?

For each domain and each variant (one loss term alone, all together, and the options
``LossConfig.geometry_grad`` and ``LossConfig.scale_anchor``), every room is adapted
offline on its own from the bundled weights (the paper's protocol), and after every
step the held-out cameras of the room are scored:

* ``drift``: mean over images of the change of mean ln D̂ (valid pixels) since step 0;
  negative = the network predicts nearer (shrinks);
* ``mae`` and ``scale_free_mae`` (each prediction scaled by median(gt)/median(pred)
  first), relative to step 0.

The loop is written here from the library's public pieces (``make_step``,
``offline_schedule``, ``make_batch``), so that the held-out images can be scored at
every step.

    PYTHONPATH=. python experiments/drift_study.py                 # ~15 min on 2 cores
    PYTHONPATH=. python experiments/drift_study.py --quick         # smoke run
"""

from __future__ import annotations

import dataclasses
import sys
import time

import _common as E
import _stats as S
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jpanocal import calibrate as C
from jpanocal import metrics

#: name -> (method, LossConfig overrides)
#: (The variants of the original's objective were named "ours" before issue 14's fix made
#: the default ``ours`` leave the scale to the stretch loss; BENCHMARKS.md keeps the names.)
VARIANTS = {
    "ours": ("ours", {}),
    "ours-original": ("ours-original", {}),
    "stretch-only": ("stretch-only", {}),
    "chamfer-only": ("chamfer-only", {}),
    "normal-only": ("normal-only", {}),
    "ours-original, geometry_grad=warped": ("ours-original", {"geometry_grad": "warped"}),
    "ours-original, geometry_grad=original": ("ours-original", {"geometry_grad": "original"}),
    "ours-original, scale_anchor=10": ("ours-anchored", {"scale_anchor": 10.0}),
    "ours-original, warped + anchor=10": (
        "ours-anchored",
        {"geometry_grad": "warped", "scale_anchor": 10.0},
    ),
}
DOMAINS = ("source", "small", "large", "dataset", "rotation")


def image_stats(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """MAE (metrics.depth_metrics), median-scaled MAE and mean ln D̂ of one prediction."""
    return {
        "mae": float(metrics.depth_metrics(jnp.asarray(pred), jnp.asarray(gt))["mae"]),
        "scale_free_mae": S.scale_free_mae(pred, gt),
        "log_level": S.mean_log_depth(pred, gt),
    }


def score(predict, variables, held) -> dict[str, float]:
    images = np.stack([p.image for p in held]).astype(np.float32)
    preds = np.asarray(predict(variables, images))
    rows = [image_stats(d, p.depth) for d, p in zip(preds, held, strict=True)]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def run_room(model, variables, pans, cfg, key, predict, step_fn) -> list[dict]:
    train, test = C.split_rooms(pans, cfg.split, seed=0)
    held = [pans[i] for i in test]
    schedule = C.offline_schedule(
        train, cfg.aug.n_aug, cfg.optim.batch_size, cfg.optim.epochs, key=key
    )
    state = C.init_state(variables, cfg)
    curve = [{"step": 0, **score(predict, C.state_variables(state), held)}]
    epoch = 0
    for s, (idx, aug, ep) in enumerate(schedule):
        if ep != epoch:
            state, epoch = C.resync_reference(state), ep
        batch = jax.tree_util.tree_map(
            jnp.asarray, C.make_batch(pans, idx, cfg.optim.batch_size, aug=aug)
        )
        state, m = step_fn(state, batch, jax.random.fold_in(key, s))
        row = {"step": s + 1, **score(predict, C.state_variables(state), held)}
        row.update({f"loss_{k}": float(v) for k, v in m.items() if np.ndim(v) == 0})
        curve.append(row)
    return curve


def main(argv=None) -> int:
    p = E.parser("drift_study", __doc__.splitlines()[0])
    p.add_argument("--rooms-per-domain", type=int, default=3)
    p.add_argument("--split", type=float, default=0.2)
    p.add_argument("--n-aug", type=int, default=10)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=None)
    args = p.parse_args(argv)
    if args.quick:
        args.rooms_per_domain, args.cameras, args.epochs = 1, 4, 1
    variants = args.variants or (list(VARIANTS)[:2] if args.quick else list(VARIANTS))
    domains = args.domains or (DOMAINS[:2] if args.quick else DOMAINS)
    model, variables, _ = E.pipeline.load_model(args.checkpoint, size=(args.height, args.width))
    predict = C.make_predict(model)
    rows, t0 = [], time.perf_counter()
    for name in variants:
        method, overrides = VARIANTS[name]
        base = E.config(args, method)
        cfg = base.replace(
            split=args.split,
            aug=dataclasses.replace(base.aug, n_aug=args.n_aug),
            optim=dataclasses.replace(base.optim, epochs=args.epochs),
            loss=dataclasses.replace(base.loss, **overrides),
        )
        step_fn = C.cached_step(model, cfg)
        for domain in domains:
            args.rooms = args.rooms_per_domain
            pans = E.panoramas(args, domain)
            by_room: dict[str, list] = {}
            for pan in pans:
                by_room.setdefault(pan.room, []).append(pan)
            for r, room in enumerate(tqdm(sorted(by_room), desc=f"{name} / {domain}")):
                key = jax.random.fold_in(jax.random.key(args.seed), r)
                curve = run_room(model, variables, by_room[room], cfg, key, predict, step_fn)
                for c in curve:
                    rows.append({"variant": name, "domain": domain, "room": room, **c})
    summary = summarise(rows)
    payload = {"args": vars(args) | {"out": str(args.out)}, "environment": E.environment()}
    payload["summary"] = summary
    payload["seconds"] = time.perf_counter() - t0
    E.write(args.out, "drift_study", payload, rows)
    table = markdown(summary)
    (args.out / "drift_study.md").write_text(table + "\n")
    print(table)
    plot(args.out / "drift_study.png", rows)
    return 0


def summarise(rows: list[dict]) -> dict:
    """Per (variant, domain): the final step against step 0, averaged over rooms."""
    out: dict = {}
    keys = sorted({(r["variant"], r["domain"], r["room"]) for r in rows})
    for v, d, room in keys:
        curve = [r for r in rows if (r["variant"], r["domain"], r["room"]) == (v, d, room)]
        first, last = curve[0], curve[-1]
        cell = out.setdefault(f"{v} | {d}", {"drift": [], "mae": [], "scale_free": []})
        cell["drift"].append(last["log_level"] - first["log_level"])
        cell["mae"].append(last["mae"] / first["mae"] - 1)
        cell["scale_free"].append(last["scale_free_mae"] / first["scale_free_mae"] - 1)
    return {
        k: {m: float(np.mean(x)) for m, x in cell.items()} | {"rooms": len(cell["mae"])}
        for k, cell in out.items()
    }


def markdown(summary: dict) -> str:
    lines = [
        "| variant | domain | rooms | drift (Δ mean ln D̂) | MAE change | scale-free MAE change |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for k, s in summary.items():
        v, d = k.split(" | ")
        lines.append(
            f"| {v} | {d} | {s['rooms']} | {s['drift']:+.3f} | {s['mae']:+.1%} "
            f"| {s['scale_free']:+.1%} |"
        )
    return "\n".join(lines)


def plot(path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    domains = list(dict.fromkeys(r["domain"] for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    fig, axes = plt.subplots(2, len(domains), figsize=(3.2 * len(domains), 5.5), squeeze=False)
    for j, d in enumerate(domains):
        for v in variants:
            curves: dict[str, list] = {}
            for r in rows:
                if r["domain"] == d and r["variant"] == v:
                    curves.setdefault(r["room"], []).append(r)
            n = min(len(c) for c in curves.values())
            drift = np.mean(
                [
                    [c[i]["log_level"] - c[0]["log_level"] for i in range(n)]
                    for c in curves.values()
                ],
                axis=0,
            )
            mae = np.mean(
                [[c[i]["mae"] / c[0]["mae"] - 1 for i in range(n)] for c in curves.values()], axis=0
            )
            axes[0, j].plot(drift, label=v)
            axes[1, j].plot(100 * mae, label=v)
        axes[0, j].set_title(d)
        axes[0, j].axhline(0, color="k", lw=0.5)
        axes[1, j].axhline(0, color="k", lw=0.5)
        axes[1, j].set_xlabel("step")
    axes[0, 0].set_ylabel("Δ mean ln D̂")
    axes[1, 0].set_ylabel("MAE change [%]")
    axes[0, -1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
