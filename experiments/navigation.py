"""Table 2 and Table B.2: robot navigation with the depth network calibrated in the loop.

The paper's three tasks on the navigation simulator (jpanocal.apps.navigation), for no
adaptation and each calibration method, from the same starts with the same seeds:

* exploration: explored ratio and area, collisions and collision rate, map quality;
* point goal (a goal 1.5-4 m away, geodesic): success within 0.2 m, collision rate;
* SLAM on a fixed trajectory: the no-adaptation exploration's actions replayed with every
  method; translation and rotation error of the pose track, map Chamfer, MAE and PSNR.
  (The no-adaptation replay is that exploration episode itself: episodes are
  deterministic, tests/test_navigation_episodes.py.)

Writes navigation.json (keys explored, collisions, chamfer, ... per method; per-task
tables; every episode), navigation.csv and navigation_maps.png (the true map in grey
under each method's SLAM map in blue, as Figure B.1) to --out.

    PYTHONPATH=. python experiments/navigation.py [--quick] [--out DIR]

Each table entry has ``ci`` (bootstrap 95 % interval of the mean over episodes) and, for
a calibration method, ``vs_none`` (the paired difference from no adaptation). A long run
can be split over processes with ``--first-scene K --scenes M`` and summarised with
``--merge DIR DIR ... --out DIR``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import _common as E
import _stats as S
import jax
import numpy as np

import jpanocal.apps.navigation as N
from jpanocal import models

METHODS = ("none", "flip", "mask", "pseudo-label", "ours")
# Per task: the metrics of Table 2 / B.2 that the JSON's top-level keys report.
TOP = {
    "exploration": ("explored", "explored_m2", "collisions", "collision_rate"),
    "pointgoal": ("success", "collision_rate"),
    "slam": ("t_error", "r_error", "chamfer", "map_mae", "map_psnr"),
}


def parse(argv=None):
    p = argparse.ArgumentParser(prog="experiments/navigation.py", description=__doc__)
    p.add_argument("--checkpoint", default="synthetic-small")
    p.add_argument("--height", type=int, default=None, help="panorama rows (default: the model's)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--samples", type=int, default=4, help="rays per pixel (1 or 4)")
    p.add_argument("--scenes", type=int, default=1, help="floor plans (N in 4 starts × N scenes)")
    p.add_argument(
        "--first-scene",
        type=int,
        default=0,
        help="index of the first floor plan: runs of --first-scene K --scenes M hold the "
        "episodes of scenes K..K+M-1 of one longer run (to split it over processes)",
    )
    p.add_argument("--starts", type=int, default=4, help="starting points per scene")
    p.add_argument("--rooms", type=int, default=3, help="rooms per floor plan")
    p.add_argument("--style", default="source", help="synthetic-world style of the plans")
    p.add_argument("--shift", default="low_light", help="photometric domain of every panorama")
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--tasks", nargs="+", default=list(N.TASKS))
    p.add_argument("--steps", type=int, default=500, help="actions per episode (paper: 500)")
    p.add_argument("--n-fwd", type=int, default=N.PAPER_N_FWD["exploration"])
    p.add_argument("--n-fwd-goal", type=int, default=N.PAPER_N_FWD["pointgoal"])
    p.add_argument("--n-aug", type=int, default=N.PAPER_N_AUG)
    p.add_argument("--calib-steps", type=int, default=300, help="optimizer steps at most")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--floor",
        default=N.MapConfig().floor,
        choices=["camera", "estimate"],
        help="mapping's floor level (MapConfig.floor): the known camera height, or each "
        "panorama's own floor",
    )
    p.add_argument("--quick", action="store_true", help="one short episode per task and method")
    p.add_argument("--out", type=Path, default=E.RESULTS / "navigation")
    p.add_argument(
        "--merge",
        nargs="+",
        type=Path,
        default=None,
        help="runs nothing: the episodes of these --out folders (disjoint --first-scene "
        "ranges, the same settings otherwise) summarised together into --out",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.scenes, args.starts, args.rooms = 1, 1, 2
        args.steps, args.n_fwd, args.n_fwd_goal, args.n_aug = 40, 4, 2, 1
    return args


def episodes(args, model, variables, config):
    """Every (scene, start, task, method) episode: rows of metrics, and the SLAM maps of
    the first start for the figure."""
    root = jax.random.key(args.seed)
    net = N.DepthNet(model, variables)
    rows, maps = [], {}
    for i in range(args.first_scene, args.first_scene + args.scenes):
        k_scene = jax.random.fold_in(root, i)
        plan = N.sample_floorplan(k_scene, n_rooms=args.rooms, style=args.style)
        starts = N.spawn_poses(jax.random.fold_in(k_scene, 1), plan, args.starts)
        for j, start in enumerate(starts):
            k_ep = jax.random.fold_in(jax.random.fold_in(k_scene, 2), j)
            goal = N.sample_goal(jax.random.fold_in(k_ep, 7), plan, start, distance=(1.5, 4.0))
            explored = {}
            for task in ("exploration", "pointgoal", "slam"):
                if task not in args.tasks or (task == "pointgoal" and goal is None):
                    continue
                for method in args.methods:
                    n_fwd = args.n_fwd_goal if task == "pointgoal" else args.n_fwd
                    calib = N.CalibLoop(
                        method=method,
                        n_fwd=n_fwd,
                        n_aug=args.n_aug,
                        max_steps=args.calib_steps,
                        lr=args.lr,
                    )
                    if task == "slam" and method == "none" and "none" in explored:
                        ep = explored["none"]  # the recorded trajectory's own episode
                    elif task == "slam":
                        if "none" not in explored:
                            raise ValueError("the slam task replays the none exploration")
                        actions = explored["none"].actions
                        ep = N.run_episode(
                            k_ep, plan, start, task="slam", config=config, depth=net,
                            calib=calib, actions=actions, max_steps=len(actions),
                        )  # fmt: skip
                    else:
                        ep = N.run_episode(
                            k_ep, plan, start, task=task, config=config, depth=net,
                            calib=calib, goal=goal, max_steps=args.steps,
                        )  # fmt: skip
                    if task == "exploration":
                        explored[method] = ep
                    m = N.episode_metrics(ep, plan)
                    rows.append(
                        {
                            "scene": i,
                            "start": j,
                            "task": task,
                            "method": method,
                            **m,
                            "end": ep.end,
                            "failure": ep.failure or "",
                            "calibrated_at": -1 if ep.calibrated_at is None else ep.calibrated_at,
                            "calib_steps": ep.calibration.get("steps", 0),
                            "calib_seconds": ep.calibration.get("seconds", 0.0),
                            "matched": ep.matched,
                        }
                    )
                    print(
                        f"scene {i} start {j} {task:11s} {method:12s} steps {ep.steps:3d} "
                        f"explored {m['explored']:.3f} coll {m['collisions']:.0f} "
                        f"chamfer {m['chamfer']:.3f} t_err {m['t_error']:.3f} "
                        f"success {m['success']} end {ep.end} ({ep.seconds:.1f} s)",
                        flush=True,
                    )
                    if task == "slam" and i == args.first_scene and j == 0:
                        maps[method] = (ep, plan)
    return rows, maps


def _mean(values) -> float:
    """The mean over the finite values; NaN when there are none (success outside point goals)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def _interval(values) -> list[float]:
    """``[lo, hi]``: the bootstrap 95 % interval of the mean over the finite values (NaN
    when there are none)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return list(S.bootstrap_mean(v)[1:]) if v.size else [float("nan")] * 2


def _paired(rows, task, method, name) -> list[float]:
    """``[mean, lo, hi]`` of ``method − none`` in ``name`` over the episodes that both ran
    from the same scene and start (the bootstrap 95 % interval of the paired mean)."""
    base = {
        (r["scene"], r["start"]): r[name]
        for r in rows
        if r["task"] == task and r["method"] == "none"
    }
    d = [
        r[name] - base[r["scene"], r["start"]]
        for r in rows
        if r["task"] == task and r["method"] == method and (r["scene"], r["start"]) in base
    ]
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    return list(S.bootstrap_mean(d)) if d.size else [float("nan")] * 3


def summarize(rows, methods):
    """Per task and method: the mean of each metric over episodes (collisions: the total),
    with ``ci`` (the bootstrap 95 % interval of the mean of each headline metric, TOP)
    and ``vs_none`` (the paired difference from no adaptation, its mean and interval)."""
    tables = {}
    for task in N.TASKS:
        for method in methods:
            sel = [r for r in rows if r["task"] == task and r["method"] == method]
            if not sel:
                continue
            keys = [
                k
                for k, v in sel[0].items()
                if isinstance(v, float | int) and k not in ("scene", "start")
            ]
            entry = {k: _mean([r[k] for r in sel]) for k in keys}
            entry["collisions_total"] = float(sum(r["collisions"] for r in sel))
            entry["episodes"] = len(sel)
            names = [n for n in TOP[task] if n != "collisions"]
            entry["ci"] = {n: _interval([r[n] for r in sel]) for n in names}
            if method != "none":
                entry["vs_none"] = {n: _paired(rows, task, method, n) for n in names}
            tables.setdefault(task, {})[method] = entry
    top = {}
    for task, names in TOP.items():
        for name in names:
            key = name if task != "pointgoal" or name == "success" else "pointgoal_" + name
            src = "collisions_total" if name == "collisions" else name
            top[key] = {m: v[src] for m, v in tables.get(task, {}).items()}
    return tables, top


def figure(path: Path, maps: dict) -> None:
    """The true occupancy (grey) under each method's SLAM map (blue: G > 0), as Figure B.1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not maps:
        return
    fig, axes = plt.subplots(1, len(maps), figsize=(3.2 * len(maps), 3.4), squeeze=False)
    for ax, (method, (ep, plan)) in zip(axes[0], maps.items(), strict=True):
        free, occ = N.true_occupancy(plan, ep.grid)
        rows, cols = np.nonzero(free | occ)
        r0, r1, c0, c1 = rows.min() - 5, rows.max() + 5, cols.min() - 5, cols.max() + 5
        img = np.ones(free.shape + (3,))
        img[occ] = (0.55, 0.55, 0.55)
        img[free] = (0.9, 0.9, 0.9)
        img[ep.log_odds > 0] = (0.1, 0.3, 0.9)
        ax.imshow(img[r0:r1, c0:c1], origin="lower")
        m = N.episode_metrics(ep, plan)
        ax.set_title(f"{method}\nChamfer {m['chamfer']:.3f} m, MAE {m['map_mae']:.3f}", fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(tables: dict) -> str:
    lines = []
    for task, by_method in tables.items():
        cols = [c for c in TOP[task] if c != "collisions"] + ["collisions_total", "seconds"]
        lines.append(f"\n{task}\n\n| method | " + " | ".join(cols) + " |")
        lines.append("|---|" + "---|" * len(cols))
        for method, v in by_method.items():
            cells = [
                f"{v[c]:.3f} [{v['ci'][c][0]:.3f}, {v['ci'][c][1]:.3f}]"
                if c in v["ci"]
                else f"{v[c]:.3f}"
                for c in cols
            ]
            lines.append(f"| {method} (n={v['episodes']}) | " + " | ".join(cells) + " |")
        paired = [(m, v["vs_none"]) for m, v in by_method.items() if "vs_none" in v]
        if paired:
            names = list(paired[0][1])
            lines.append(f"\n{task}, method − none (paired by start; mean [95 % CI])\n")
            lines.append("| method | " + " | ".join(names) + " |")
            lines.append("|---|" + "---|" * len(names))
            for m, d in paired:
                lines.append(
                    f"| {m} | "
                    + " | ".join(f"{d[n][0]:+.3f} [{d[n][1]:+.3f}, {d[n][2]:+.3f}]" for n in names)
                    + " |"
                )
    return "\n".join(lines)


# Settings that may differ between the runs that --merge combines. (--starts too: the
# first n of a scene's starts do not depend on how many are drawn, scene.spawn_poses.)
_SPLIT = ("first_scene", "scenes", "starts", "out", "merge")


def merge(args) -> int:
    """--merge: one summary of the episodes of several runs of one setting."""
    import json

    runs = [json.loads((d / "navigation.json").read_text()) for d in args.merge]
    same = [{k: v for k, v in r["args"].items() if k not in _SPLIT} for r in runs]
    if any(a != same[0] for a in same[1:]):
        raise SystemExit(f"--merge: the runs' settings differ: {same}")
    rows = [row for r in runs for row in r["episodes"]]
    keys = [(r["scene"], r["start"], r["task"], r["method"]) for r in rows]
    if len(set(keys)) != len(keys):
        raise SystemExit("--merge: an episode occurs twice (overlapping --first-scene ranges)")
    methods = [m for m in same[0]["methods"] if any(r["method"] == m for r in rows)]
    scenes = sorted({r["scene"] for r in rows})
    tables, top = summarize(rows, methods)
    payload = {
        **top,
        "tables": tables,
        "episodes": rows,
        "seconds_total": sum(r["seconds_total"] for r in runs),
        "seconds_per_episode": float(np.mean([r["seconds"] for r in rows])),
        "config": runs[0]["config"],
        "env": runs[0]["env"],
        "args": runs[0]["args"]
        | {
            "scenes": len({r["scene"] for r in rows}),
            "starts": {s: len({r["start"] for r in rows if r["scene"] == s}) for s in scenes},
        },
        "merged_from": [str(d) for d in args.merge],
    }
    E.write(args.out, "navigation", payload, rows)
    print(markdown(tables))
    print(f"{len(rows)} episodes of {len(runs)} runs; wrote {args.out}")
    return 0


def main(argv=None) -> int:
    args = parse(argv)
    if args.merge:
        return merge(args)
    t0 = time.perf_counter()
    model, variables, meta = models.load_pretrained(args.checkpoint)
    h, w = args.height or int(meta["h"]), args.width or int(meta["w"])
    config = N.AgentConfig(
        h=h, w=w, samples=args.samples, shift=args.shift, map=N.MapConfig(floor=args.floor)
    )
    rows, maps = episodes(args, model, variables, config)
    tables, top = summarize(rows, args.methods)
    total = time.perf_counter() - t0
    payload = {
        **top,
        "tables": tables,
        "episodes": rows,
        "seconds_total": total,
        "seconds_per_episode": float(np.mean([r["seconds"] for r in rows])) if rows else 0.0,
        "config": {"h": h, "w": w, "samples": args.samples, "shift": args.shift},
        "env": E.environment(),
        "args": vars(args) | {"out": str(args.out)},
    }
    E.write(args.out, "navigation", payload, rows)
    figure(args.out / "navigation_maps.png", maps)
    print(markdown(tables))
    print(f"{len(rows)} episodes in {total:.0f} s; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
