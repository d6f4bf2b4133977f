"""When does the stretch loss fire, and how good are its targets? (paper §3.1, Eq. 2)

The stretch loss only acts on images whose prediction says "large" or "small":
``mean(ln D̂)`` above or below a threshold (the original: 0.9 and 0.1). For each
domain this script reports, per image, that statistic for the prediction and for the
ground truth, which images each threshold choice triggers on, and the MAE of the
stretch *targets* ``T_k = S_dpt^{1/k}(F(S_img^k(I)))`` against the ground truth. The
targets bound what the loss can teach: if ``T_k`` is no better than ``D̂``, regressing
``D̂`` onto it cannot help. The *gap* ``mean ln T_k − mean ln D̂`` (averaged over the two
``k`` of a side) is the most a fully fitted stretch loss can move the level, beside the
move the truth needs, ``mean ln D − mean ln D̂``: a network that answers a contracted
panorama consistently (as a scale-aware one should) leaves a small gap whatever its bias.

Thresholds compared: ``code`` (0.1, 0.9) and ``source``, the 5th and 95th percentiles
of the model's own ``mean(ln D̂)`` on held-out source panoramas. ``--write-meta`` stores
the latter in the checkpoint's ``meta.json`` (key ``stretch_thresholds_source``), where
``jpanocal calibrate --stretch-thresholds source`` reads them.

    PYTHONPATH=. python experiments/stretch_trigger.py [--quick] [--write-meta]
    PYTHONPATH=. python experiments/stretch_trigger.py --response 0.25 0.4 0.64 1 1.56 2.5 4

``--response K ...`` adds the *stretch response*: for every ``k`` the level error of the
targets, ``mean ln T_k − mean ln D`` (``k = 1`` is ``D̂``'s own error), and their MAE. A
network whose error does not change with ``k`` answers every stretched room consistently
(stretch-equivariant), and the stretch loss can teach it nothing at any factor; one whose
error falls towards zero at some ``k`` is range-bound, and ``σ`` with ``σ^2`` near that
``k`` gives the loss its reach. Written to ``stretch_response.{json,csv,png}``.

Writes JSON, CSV and ``stretch_trigger.png`` to ``experiments/results/stretch_trigger/``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import _common as E
import jax
import numpy as np

from jpanocal import calibrate as C
from jpanocal import pipeline, stretch

LARGE_KS = (0.8, 0.64)  # σ, σ²: the factors of a "large" trigger
SMALL_KS = (1.25, 1.5625)  # 1/σ, 1/σ²


def _mean_ln(d: np.ndarray) -> float:
    ok = np.isfinite(d) & (d > 0)
    return float(np.mean(np.log(d[ok]))) if ok.any() else float("nan")


def _p99(d: np.ndarray) -> float:
    ok = np.isfinite(d) & (d > 0)
    return float(np.percentile(d[ok], 99)) if ok.any() else float("nan")


def _mae(pred: np.ndarray, gt: np.ndarray) -> float:
    ok = (gt > 0) & np.isfinite(pred) & (pred > 0)
    return float(np.mean(np.abs(pred[ok] - gt[ok]))) if ok.any() else float("nan")


def _targets(model, variables, images: np.ndarray, k: float) -> np.ndarray:
    """``T_k`` for every image: predict on the k-stretched panorama, un-stretch."""
    st = np.asarray(jax.vmap(lambda im: stretch.stretch_image(im, k))(images))
    pk = C.predict_sharded(model, variables, st, batch_size=8)
    return np.asarray(jax.vmap(lambda d: stretch.stretch_depth(d, 1.0 / k))(pk))


def _response(model, variables, images, gts, ks) -> list[dict]:
    """Per ``k``: the targets' mean level error ``mean ln T_k − mean ln D`` over the images
    (with its standard error) and their MAE."""
    out = []
    for k in ks:
        t = _targets(model, variables, images, k) if k != 1 else None
        if t is None:
            t = C.predict_sharded(model, variables, images, batch_size=8)
        err = np.asarray([_mean_ln(t[i]) - _mean_ln(gts[i]) for i in range(len(images))])
        mae = np.asarray([_mae(t[i], gts[i]) for i in range(len(images))])
        out.append(
            {
                "k": float(k),
                "level_error": float(np.mean(err)),
                "level_error_se": float(np.std(err, ddof=1) / np.sqrt(len(err)))
                if len(err) > 1
                else float("nan"),
                "mae": float(np.mean(mae)),
            }
        )
    return out


def _report_response(args, response: dict) -> None:
    ks = [r["k"] for r in next(iter(response.values()))]
    print("\nstretch response: mean ln T_k − mean ln D (MAE of T_k) per domain and k")
    print("| domain | " + " | ".join(f"k = {k:g}" for k in ks) + " |")
    print("|---|" + "---|" * len(ks))
    for d, rs in response.items():
        cells = [f"{r['level_error']:+.2f} ({r['mae']:.2f})" for r in rs]
        print(f"| {d} | " + " | ".join(cells) + " |")
    rows = [{"domain": d, **r} for d, rs in response.items() for r in rs]
    E.write(
        args.out, "stretch_response", {"environment": E.environment(), "response": response}, rows
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for d, rs in response.items():
        k = [r["k"] for r in rs]
        ax.errorbar(
            k,
            [r["level_error"] for r in rs],
            yerr=[1.96 * r["level_error_se"] for r in rs],
            marker="o",
            ms=3,
            capsize=2,
            label=d,
        )
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xscale("log")
    ax.minorticks_off()
    ax.set_xticks(ks, [f"{k:g}" for k in ks])
    ax.set_xlabel("stretch factor k (< 1 contracts the room)")
    ax.set_ylabel("mean ln T_k − mean ln D (95 % CI)")
    ax.set_title("Stretch response: the targets' level error at each factor")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(args.out / "stretch_response.png", dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}/stretch_response.{{json,csv,png}}")


def _figure(path: Path, per_domain: dict, thresholds: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(per_domain)
    fig, ax = plt.subplots(figsize=(1.0 * len(names) + 3, 3.8))
    for i, d in enumerate(names):
        rows = per_domain[d]
        jitter = np.linspace(-0.15, 0.15, len(rows)) if len(rows) > 1 else np.zeros(1)
        ax.scatter(
            i + jitter,
            [r["ln_pred"] for r in rows],
            s=12,
            c="C0",
            label="prediction" if i == 0 else None,
        )
        ax.scatter(
            i + jitter,
            [r["ln_gt"] for r in rows],
            s=12,
            c="C3",
            marker="x",
            label="ground truth" if i == 0 else None,
        )
    styles = {"code": ("k", "--"), "source": ("C2", ":")}
    for name, (lo, hi) in thresholds.items():
        color, ls = styles.get(name, ("C4", "-."))
        ax.axhline(lo, color=color, ls=ls, lw=1, label=f"{name} thresholds")
        ax.axhline(hi, color=color, ls=ls, lw=1)
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("mean ln depth per image")
    ax.set_title("Stretch trigger statistic: the network's view vs the truth")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = E.parser("stretch_trigger", __doc__.splitlines()[0])
    p.add_argument("--source-rooms", type=int, default=6, help="held-out source rooms")
    p.add_argument("--write-meta", action="store_true", help="store the source thresholds")
    p.add_argument(
        "--response",
        type=float,
        nargs="+",
        default=None,
        metavar="K",
        help="also measure the targets' level error and MAE at these stretch factors",
    )
    args = p.parse_args(argv)
    if args.quick:
        args.source_rooms = min(args.source_rooms, 1)
    model, variables, meta = pipeline.load_model(args.checkpoint, size=(args.height, args.width))
    pipeline.check_compatible(model, variables, args.height, args.width)

    # Held out from pretraining (its rooms come from seed 0) and from the UDA source set.
    held_out = E.source_set(
        args, n_rooms=args.source_rooms, cameras=args.cameras, seed=args.seed + 777
    )
    sets = {"source": held_out}
    for d in E.domains_of(args):
        sets[d] = E.panoramas(args, d)
    per_domain, rows, response, preds = {}, [], {}, {}
    for d, pans in sets.items():
        images = np.stack([p.image for p in pans]).astype(np.float32)
        gts = np.stack([p.depth for p in pans])
        pred = C.predict_sharded(model, variables, images, batch_size=8)
        t_large = [_targets(model, variables, images, k) for k in LARGE_KS]
        t_small = [_targets(model, variables, images, k) for k in SMALL_KS]
        out = []
        for i, p in enumerate(pans):
            r = {
                "domain": d,
                "room": p.room,
                "camera_id": p.camera_id,
                "ln_pred": _mean_ln(pred[i]),
                "ln_gt": _mean_ln(gts[i]),
                "mae": _mae(pred[i], gts[i]),
                "p99_pred": _p99(pred[i]),
                "cam_pred": float(stretch.camera_height(pred[i])[0]),
                "cam_gt": float(stretch.camera_height(gts[i])[0]),
                "mae_targets_large": float(np.mean([_mae(t[i], gts[i]) for t in t_large])),
                "mae_targets_small": float(np.mean([_mae(t[i], gts[i]) for t in t_small])),
                # How far the targets sit from D̂ in the log (the most a fitted stretch
                # loss can move the level): mean over the two k of mean ln T_k − ln D̂.
                "gap_large": float(np.mean([_mean_ln(t[i]) for t in t_large])) - _mean_ln(pred[i]),
                "gap_small": float(np.mean([_mean_ln(t[i]) for t in t_small])) - _mean_ln(pred[i]),
            }
            out.append(r)
        per_domain[d] = out
        preds[d] = pred
        rows.extend(out)
        if args.response:
            response[d] = _response(model, variables, images, gts, args.response)
        lv, p99 = [r["ln_pred"] for r in out], [r["p99_pred"] for r in out]
        print(
            f"{d:14s} ln D̂ {np.mean(lv):5.2f} (images {min(lv):.2f} to {max(lv):.2f}, "
            f"99th percentile of D̂ {min(p99):.2f}-{max(p99):.2f} m)  ln D "
            f"{np.mean([r['ln_gt'] for r in out]):5.2f}  MAE {np.mean([r['mae'] for r in out]):.3f}",
            flush=True,
        )

    src = np.asarray([r["ln_pred"] for r in per_domain["source"]])
    source_thr = (float(np.percentile(src, 5)), float(np.percentile(src, 95)))
    thresholds = {"code": C.CODE_THRESHOLDS, "source": source_thr}
    cams = np.asarray([r["cam_pred"] for r in per_domain["source"]])
    height_band = (float(np.percentile(cams, 5)), float(np.percentile(cams, 95)))
    # trigger="floor" (the camera height the prediction implies first, then the level),
    # with the model's own source thresholds and height band.
    floor = jax.jit(
        jax.vmap(
            lambda d: stretch.scene_scale(
                d, trigger="floor", thresholds=source_thr, height_band=height_band
            )
        )
    )
    summary = {}
    for d, out in per_domain.items():
        s = {
            "images": len(out),
            "ln_pred": float(np.mean([r["ln_pred"] for r in out])),
            "ln_gt": float(np.mean([r["ln_gt"] for r in out])),
            "mae": float(np.mean([r["mae"] for r in out])),
            "mae_targets_large": float(np.mean([r["mae_targets_large"] for r in out])),
            "mae_targets_small": float(np.mean([r["mae_targets_small"] for r in out])),
            "gap_large": float(np.mean([r["gap_large"] for r in out])),
            "gap_small": float(np.mean([r["gap_small"] for r in out])),
        }
        for name, (lo, hi) in thresholds.items():
            s[f"fires_large_{name}"] = float(np.mean([r["ln_pred"] > hi for r in out]))
            s[f"fires_small_{name}"] = float(np.mean([r["ln_pred"] < lo for r in out]))
        large, small = (np.asarray(x) for x in floor(preds[d]))
        s["fires_large_floor"], s["fires_small_floor"] = float(large.mean()), float(small.mean())
        s["cam_pred"] = float(np.median([r["cam_pred"] for r in out]))
        s["cam_gt"] = float(np.median([r["cam_gt"] for r in out]))
        summary[d] = s

    print(
        "\n| domain | mean ln D̂ | mean ln D | MAE D̂ | MAE T(large k) | MAE T(small k) "
        "| fires, code (L/S) | fires, source (L/S) | gap ln T − ln D̂ (large k / small k) "
        "| needed ln D − ln D̂ |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for d, s in summary.items():
        print(
            f"| {d} | {s['ln_pred']:.2f} | {s['ln_gt']:.2f} | {s['mae']:.3f} | "
            f"{s['mae_targets_large']:.3f} | {s['mae_targets_small']:.3f} | "
            f"{s['fires_large_code']:.0%} / {s['fires_small_code']:.0%} | "
            f"{s['fires_large_source']:.0%} / {s['fires_small_source']:.0%} | "
            f"{s['gap_large']:+.3f} / {s['gap_small']:+.3f} | {s['ln_gt'] - s['ln_pred']:+.3f} |"
        )
    print(
        f"\nsource thresholds (5th, 95th percentile of source mean ln D̂): "
        f"({source_thr[0]:.3f}, {source_thr[1]:.3f}); camera-height band (5th, 95th "
        f"percentile of the camera height source predictions imply): "
        f"({height_band[0]:.3f}, {height_band[1]:.3f}) m"
    )
    print(
        "\ntrigger='floor' (camera height first, then the level; the model's own band "
        "and thresholds):\n| domain | camera height, predicted / true (median, m) "
        "| fires, floor (L/S) | the side the truth asks |\n|---|---|---|---|"
    )
    for d, s in summary.items():
        want = "large" if s["ln_gt"] > s["ln_pred"] else "small"
        print(
            f"| {d} | {s['cam_pred']:.2f} / {s['cam_gt']:.2f} | "
            f"{s['fires_large_floor']:.0%} / {s['fires_small_floor']:.0%} | {want} "
            f"({s['ln_gt'] - s['ln_pred']:+.2f}) |"
        )
    # Issue 14's precondition for any calibration claim: with the model's own (source)
    # thresholds the trigger fires on ≥ 80 % of large and small images, and the
    # stretch targets are closer to the truth than D̂ there.
    checks = {}
    for d, side in (("large", "large"), ("small", "small")):
        if d in summary:
            s = summary[d]
            fires = s[f"fires_{side}_source"]
            better = s[f"mae_targets_{side}"] < s["mae"]
            fires_floor = s[f"fires_{side}_floor"]
            checks[d] = {
                "fires_source": fires,
                "fires_floor": fires_floor,
                "targets_better": bool(better),
            }
            verdict = "met" if fires >= 0.8 and better else "MISSED"
            print(
                f"precondition on {d}: fires {fires:.0%} (source thresholds; ≥ 80 % needed), "
                f"{fires_floor:.0%} with trigger='floor', "
                f"targets MAE {s[f'mae_targets_{side}']:.3f} vs D̂ {s['mae']:.3f}: {verdict}"
            )

    args.out.mkdir(parents=True, exist_ok=True)
    payload = {
        "environment": E.environment(),
        "args": vars(args),
        "thresholds": thresholds,
        "height_band": height_band,
        "summary": summary,
        "precondition": checks,
    }
    E.write(args.out, "stretch_trigger", payload, rows)
    if response:
        _report_response(args, response)
    _figure(args.out / "stretch_trigger.png", per_domain, thresholds)
    print(f"wrote {args.out}/stretch_trigger.{{json,csv,png}}")

    if args.write_meta:
        path = E.meta_json(args.checkpoint)
        m = json.loads(path.read_text())
        m[C.SOURCE_THRESHOLDS_KEY] = [round(source_thr[0], 4), round(source_thr[1], 4)]
        m[C.HEIGHT_BAND_KEY] = [round(height_band[0], 4), round(height_band[1], 4)]
        m["stretch_thresholds_source_command"] = (
            "python experiments/stretch_trigger.py --write-meta "
            f"--source-rooms {args.source_rooms} --cameras {args.cameras} --seed {args.seed}"
        )
        path.write_text(json.dumps(m, indent=1, sort_keys=True) + "\n")
        print(
            f"wrote {C.SOURCE_THRESHOLDS_KEY} = {m[C.SOURCE_THRESHOLDS_KEY]} and "
            f"{C.HEIGHT_BAND_KEY} = {m[C.HEIGHT_BAND_KEY]} to {path}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
