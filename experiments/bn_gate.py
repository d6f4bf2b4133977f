"""When to re-estimate BatchNorm statistics: a gate from the BN shift of a room's images.

``bn-stats`` (Schneider et al.) is the only test-time method with 10–30 % gains on this
world (offline: ``dataset``, ``gaussian``, ``salt_pepper``; online also ``speckle``), and
it is also the most harmful one (offline +38 % on ``small``, +23 % on the source). This
script asks whether the images themselves tell the two cases apart, before anything is
adapted, and what a method that adapts only when they do would score.

The statistic. For one panorama, the network runs once in train mode; each BatchNorm
layer's batch statistics (per channel, over the image's pixels) are compared with the
running statistics it would normalise with: the symmetric KL divergence of the two
per-channel Gaussians, its median over channels (:func:`layer_shifts`). Each layer's value
is divided by its median over source images, and the statistic is the largest ratio over
layers: how far the most shifted layer is beyond its usual. It needs no label and no
update. Source-domain images of rooms no run uses (world seed ``--seed + 70 000``) set
both: half of them the layers' medians, the other half the threshold, the
``--quantile`` of the statistic (at the default 0.95 the gate fires on about 5 % of
images where the model is in its own domain). A first version averaged the divergence
over channels and layers; dead channels (running variance near 0) decided it alone, and
it fired on 50 % of ``small`` rooms and on none of the noise domains.

The gated method, scored without rerunning anything. The runs of ``paper_tables.py``
adapt every room independently, so a method that chooses per room between two existing
methods is scored exactly by taking, per room, the row of the method it chooses: the
``--gated`` method's row where the gate fires on the room's training images (their mean
statistic above the threshold; the images that method trains on), the ``--otherwise``
method's row (or the unadapted model's, ``none``) elsewhere. The rooms are re-rendered
from the runs' own arguments and seeds, and checked against their rows (room name and
split). The statistics are paper_tables.py's: per-room relative change, bootstrap CI
over rooms, nested over domains for the mean.

    R=experiments/results
    PYTHONPATH=. python experiments/bn_gate.py $R/paper_tables_baselines_lr1e-5/baselines.json $R/paper_tables_ablation_lr1e-5/ablation.json --gated bn-stats --otherwise ours

Writes JSON, CSV and ``bn_gate.png`` (the statistic per domain, the threshold, the gain of
the gated method per room) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import _common as E
import jax
import jax.numpy as jnp
import numpy as np
import paper_tables as P
from compare_tables import load_rows
from tqdm import tqdm

from jpanocal import calibrate as C
from jpanocal import pipeline
from jpanocal.calibrate.shallow_bn import batch_statistics

#: World seed offset of the threshold's source rooms: unused by every other experiment
#: (training 0, validation 10 000, the targets' own offsets, the control 50 000).
THRESHOLD_SEED = 70_000


def layer_stats(model, variables, image):
    """Each BatchNorm layer's ``(batch mean, batch var)`` on one panorama, train mode."""
    return batch_statistics(model, variables, image[None])


def layer_shifts(model, variables, image) -> jax.Array:
    """Per BatchNorm layer, the median over channels of the symmetric KL divergence
    between the image's statistics and the running ones, shape ``(layers,)``.

    The median, not the mean: a channel that the source never activates has a running
    variance near 0, and its divergence (10³–10⁴) would decide the mean alone."""
    batch = layer_stats(model, variables, image)
    eps = 1e-5
    out = []
    for path, run in _layers(variables["batch_stats"]):
        got = _get(batch, path)
        mu_s, var_s = run["mean"], run["var"] + eps
        mu_t, var_t = got["mean"], jnp.maximum(got["var"], 0.0) + eps
        d2 = (mu_t - mu_s) ** 2
        kl = 0.5 * (var_t / var_s + var_s / var_t + d2 * (1 / var_s + 1 / var_t)) - 1.0
        out.append(jnp.median(kl))
    return jnp.stack(out)


def _layers(tree, path=()):
    """``(path, {"mean", "var"})`` for every BatchNorm layer of a ``batch_stats`` tree."""
    if "mean" in tree and "var" in tree:
        yield path, tree
        return
    for k in sorted(tree):
        yield from _layers(tree[k], (*path, k))


def _get(tree, path):
    for k in path:
        tree = tree[k]
    return tree


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="paper_tables.py JSON files (same rooms)")
    p.add_argument("--gated", default="bn-stats", help="the method used where the gate fires")
    p.add_argument(
        "--otherwise", default="ours", help="the method used elsewhere ('none': no adaptation)"
    )
    p.add_argument("--quantile", type=float, default=0.95, help="threshold's source quantile")
    p.add_argument("--threshold-rooms", type=int, default=20, help="source rooms (2 cameras)")
    p.add_argument("--resamples", type=int, default=2000)
    p.add_argument("--out", type=Path, default=Path("experiments/results/bn_gate"))
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    t0 = time.perf_counter()
    rows = load_rows(args.runs)
    for m in (args.gated, args.otherwise):
        if m != "none" and m not in rows:
            raise SystemExit(f"method {m!r} is in none of the runs; there are {sorted(rows)}")
    run = json.loads(Path(args.runs[0]).read_text())
    if run["config"].get("mode", "offline") != "offline":
        raise SystemExit("the gate is scored on offline runs (each room adapted alone)")
    ns = argparse.Namespace(**run["args"])
    ns.out = Path(ns.out)
    model, variables, _ = pipeline.load_model(ns.checkpoint, size=(ns.height, ns.width))
    shifts = jax.jit(lambda v, x: layer_shifts(model, v, x))

    # The threshold, from source rooms no run uses.
    src = pipeline.load_panoramas(
        pipeline.DataConfig(
            synthetic="source",
            h=ns.height,
            w=ns.width,
            rooms=args.threshold_rooms,
            cameras=2,
            seed=ns.seed + THRESHOLD_SEED,
        ),
        progress=False,
    )
    src_layers = np.stack(
        [np.asarray(shifts(variables, jnp.asarray(p.image))) for p in tqdm(src, desc="source")]
    )
    # Half the source images set each layer's typical shift, the other half the threshold
    # (out of sample: the statistic of an image never used for its own normalisation).
    half = len(src) // 2
    scale = np.median(src_layers[:half], axis=0)

    def gate(layers) -> float:
        """The largest shift over layers, each in units of its typical source shift."""
        return float(np.max(np.asarray(layers) / scale))

    src_stats = [gate(x) for x in src_layers[half:]]
    threshold = float(np.quantile(src_stats, args.quantile))
    print(
        f"threshold {threshold:.3f}: the {args.quantile:.0%} quantile over {len(src) - half} "
        f"source images (layer scales from {half} others)"
    )

    out_rows, per_image = [], {}
    for domain in tqdm(run["config"]["domains"], desc="domains"):
        for i, room in enumerate(P.rooms_of(ns, domain)):
            seed = P.room_seed(ns, domain, i)
            train, test = C.split_rooms(room, run["config"]["split"], seed=seed)
            stats = [gate(shifts(variables, jnp.asarray(room[j].image))) for j in train]
            per_image.setdefault(domain, []).extend(stats)
            stat = float(np.mean(stats))
            fired = stat > threshold
            method = args.gated if fired else args.otherwise
            key = (domain, i)
            ref = rows[args.gated][key]
            if ref["room"] != room[0].room or ref["seed"] != seed or ref["n_test"] != len(test):
                raise SystemExit(
                    f"room {key} re-rendered differs from the run's row ({ref['room']})"
                )
            if method == "none":
                chosen = {
                    **ref,
                    "mae_after": ref["mae_before"],
                    "sf_mae_after": ref["sf_mae_before"],
                }
                chosen |= {"rel_change": 0.0, "sf_change": 0.0, "drift": 0.0}
            else:
                chosen = dict(rows[method][key])
            name = f"{args.gated} if BN shift > {threshold:.3f}, else {args.otherwise}"
            out_rows.append(
                {**chosen, "method": name, "chose": method, "bn_shift": stat, "fired": fired}
            )
    name = out_rows[0]["method"]
    summary = P.summaries(out_rows, [name], argparse.Namespace(seed=0, resamples=args.resamples))
    fire = {
        d: float(np.mean([r["fired"] for r in out_rows if r["domain"] == d]))
        for d in run["config"]["domains"]
    }
    args.out.mkdir(parents=True, exist_ok=True)
    payload = {
        "args": vars(args) | {"out": str(args.out), "runs": list(args.runs)},
        "threshold": threshold,
        "source_stats": src_stats,
        "fire_rate": fire,
        "per_image": per_image,
        "summary": summary,
        "rows": out_rows,
        "env": E.environment(),
        "wall_s": time.perf_counter() - t0,
    }
    E.write(args.out, "bn_gate", payload, out_rows)
    md = P.markdown(summary)
    (args.out / "bn_gate.md").write_text(md + "\n")
    figure(args.out / "bn_gate.png", per_image, src_stats, threshold, out_rows, rows, args)
    print(md)
    print("fires on: " + ", ".join(f"{d} {100 * f:.0f} %" for d, f in fire.items()))
    print(f"wall {time.perf_counter() - t0:.0f} s; outputs in {args.out}/bn_gate.*")
    return 0


def figure(path, per_image, src_stats, threshold, out_rows, rows, args) -> None:
    """Left: the statistic per domain and the threshold. Right: per room, the gated
    method's Δ MAE against the statistic (filled: the gate fires)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doms = list(per_image)
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4))
    a.boxplot([src_stats, *(per_image[d] for d in doms)], showfliers=False)
    a.set_xticks(range(1, len(doms) + 2), ["source\n(threshold)", *doms], rotation=35, fontsize=7)
    a.axhline(threshold, color="r", lw=0.8, ls="--")
    a.set_yscale("log")
    a.set_ylabel("BN shift (mean symmetric KL)")
    for r in out_rows:
        g = rows[args.gated][(r["domain"], r["room_index"])]
        b.scatter(
            r["bn_shift"],
            100 * g["rel_change"],
            s=12,
            c="C3" if r["fired"] else "C0",
            alpha=0.7,
        )
    b.axvline(threshold, color="r", lw=0.8, ls="--")
    b.axhline(0, color="k", lw=0.6)
    b.set_xscale("log")
    b.set_xlabel("BN shift of the room's training images")
    b.set_ylabel(f"{args.gated}: Δ MAE per room [%]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
