"""Levelling tilted cameras: how many rounds, which threshold, which sampling, and the
half-turn check (``jpanocal/upright.py``).

For each domain's panoramas (world seed ``--seed``, default 20 000: rooms that neither
paper_tables.py nor the tests use), the bundled model, after ``ours``'s noise gate on the
room's first camera (``calibrate/shallow_bn``: a no-op where the gate is silent), is run
for up to ``--rounds`` levelling rounds, and at every round ``k`` the script records the
tilt estimated so far, the last round's correction (the residual), the up direction, and
the MAE of the prediction made on the panorama levelled by round ``k``'s rotation,
rotated back. It records the same rounds for the panorama turned half a turn (its
columns rolled by ``w // 2``). Images are levelled with ``--interpolation`` (the
library's ``level_image`` samples the nearest pixel; ``bilinear`` is the sampling before
2026-12-17's change). It then scores two rules for each number of rounds and threshold:

* ``converged``: level where the estimated tilt exceeds the threshold and the residual
  is below ``UPRIGHT_CONVERGED`` (else keep the raw prediction);
* ``half-turn`` (the library's, ``jpanocal.upright.level``): in addition the half-turn
  estimate's residual is below ``UPRIGHT_CONVERGED`` and its up direction within
  ``UPRIGHT_AGREE`` of the first's,

as the relative change of the domain's mean MAE, the images levelled and the worst
image's change. ``--oracle`` adds the levelling with the true rotation (the ``rotation``
domain's cameras), the bound.

    PYTHONPATH=. python experiments/upright.py
    PYTHONPATH=. python experiments/upright.py --interpolation bilinear --out experiments/results/upright_bilinear

Inference only. Writes JSON, CSV and ``upright.png`` (MAE change against the rounds, per
domain, at the library's threshold and rule) to ``--out``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import _common as E
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jpanocal import pipeline
from jpanocal import upright as U
from jpanocal.calibrate.network import cached_predict
from jpanocal.calibrate.shallow_bn import noise_prepass

DOMAINS = (
    "rotation",
    "source",
    "dataset",
    "large",
    "small",
    "low_camera",
    "gaussian",
    "speckle",
    "salt_pepper",
)
RULES = ("converged", "half-turn")


def parse(argv):
    p = E.parser("upright", __doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=7, help="levelling rounds to record")
    p.add_argument("--thresholds", type=float, nargs="+", default=[8.0, 10.0, 12.0], help="degrees")
    p.add_argument(
        "--interpolation",
        choices=("nearest", "bilinear"),
        default="nearest",
        help="how images are levelled (the library's level_image: nearest)",
    )
    p.set_defaults(rooms=6, cameras=3, seed=20_000, domains=list(DOMAINS))
    return p.parse_args(argv)


def mae(pred, gt) -> float:
    m = gt > 0
    return float(np.abs(pred[m] - gt[m]).mean())


def record(predict, image, depth, rounds: int, interpolation: str) -> np.ndarray:
    """``(rounds + 1, 6)``: per round the tilt so far, the residual correction, the MAE
    (NaN without ``depth``) and the up direction estimated so far (camera frame)."""
    R = np.eye(3)
    out = []
    for k in range(rounds + 1):
        view = image if k == 0 else U.rotate_panorama(image, R, interpolation=interpolation)
        pred = predict(view)
        err = math.nan
        if depth is not None:
            err = mae(pred if k == 0 else U.rotate_panorama(pred, R.T), depth)
        step = U.rotation_to_up(U.up_direction(pred))
        out.append((U.tilt_degrees(R), U.tilt_degrees(step), err, *R.T[:, 2]))
        R = step @ R
    return np.asarray(out)


def record_both(predict, panorama, rounds: int, interpolation: str) -> np.ndarray:
    """``(rounds + 1, 8)``: :func:`record` of the panorama, then the half-turn's residual
    and the angle between the two up directions (degrees), per round."""
    x = np.asarray(panorama.image, np.float32)
    a = record(predict, x, panorama.depth, rounds, interpolation)
    shift = x.shape[1] // 2
    b = record(predict, np.roll(x, shift, axis=1), None, rounds, interpolation)
    a_ = 2 * math.pi * shift / x.shape[1]  # a ray d of the rolled panorama is yaw(a_) d
    yaw = np.array([[math.cos(a_), -math.sin(a_), 0], [math.sin(a_), math.cos(a_), 0], [0, 0, 1]])
    up2 = b[:, 3:6] @ yaw.T
    agree = np.degrees(np.arccos(np.clip(np.sum(a[:, 3:6] * up2, axis=1), -1.0, 1.0)))
    return np.concatenate([a, b[:, 1:2], agree[:, None]], axis=1)


def fires(
    seqs: np.ndarray,
    rounds: int,
    threshold: float,
    rule: str = "half-turn",
    agree: float = U.UPRIGHT_AGREE,
) -> np.ndarray:
    """Which images the rule levels after ``rounds`` rounds: where the tilt so far exceeds
    ``threshold`` and the correction the levelled panorama still asks for is small
    (``converged``), and (``half-turn``) the half-turn estimate converged and its up
    direction lies within ``agree`` degrees of the first's."""
    tilt = seqs[:, rounds, 0]
    residual = seqs[:, rounds, 1]
    fire = (tilt > threshold) & (residual < U.UPRIGHT_CONVERGED)
    if rule == "half-turn":
        fire &= (seqs[:, rounds, 6] < U.UPRIGHT_CONVERGED) & (seqs[:, rounds, 7] < agree)
    return fire


def score(
    seqs: np.ndarray,
    rounds: int,
    threshold: float,
    rule: str = "half-turn",
    agree: float = U.UPRIGHT_AGREE,
) -> dict:
    """The rule of :func:`fires` scored: the relative change of the domain's mean MAE
    (levelled images take their levelled prediction's MAE, the rest keep their own), the
    images levelled and the worst image's change."""
    fire = fires(seqs, rounds, threshold, rule, agree)
    m0 = seqs[:, 0, 2]
    m = np.where(fire, seqs[:, rounds, 2], m0)
    return {
        "rel_change": float(m.mean() / m0.mean() - 1),
        "levelled": int(fire.sum()),
        "images": len(fire),
        "worst": float(np.max(m / m0 - 1)),
        "mae_before": float(m0.mean()),
        "mae_after": float(m.mean()),
    }


def main(argv=None) -> int:
    args = parse(argv)
    t0 = time.perf_counter()
    meta = pipeline.load_model(args.checkpoint)[2]
    h = args.height or meta["h"]
    w = args.width or 2 * h
    model, variables, _ = pipeline.load_model(args.checkpoint, size=(h, w))
    fn = cached_predict(model)
    args.height, args.width = h, w
    seqs, oracle = {}, {}
    for d in tqdm(args.domains, desc="domains"):
        out = []
        for room in E.rooms(args, d, seed=args.seed).values():
            # ours's noise gate, as a run on this room would apply it (its first camera).
            v, _ = noise_prepass(model, variables, np.stack([room[0].image]))

            def predict(x, v=v):
                return np.asarray(fn(v, jnp.asarray(x, jnp.float32)[None]))[0]

            out += [record_both(predict, p, args.rounds, args.interpolation) for p in room]
            if d == "rotation":
                for p in room:
                    R = np.asarray(p.meta["rotation"], np.float64)  # camera → world: levels it
                    view = U.rotate_panorama(p.image, R, interpolation=args.interpolation)
                    oracle.setdefault(d, []).append(
                        mae(U.rotate_panorama(predict(view), R.T), p.depth)
                    )
        seqs[d] = np.stack(out)
    oracle = {d: float(np.mean(e) / seqs[d][:, 0, 2].mean() - 1) for d, e in oracle.items()}
    rows = [
        {"domain": d, "rule": rule, "rounds": k, "threshold": t, **score(s, k, t, rule)}
        for d, s in seqs.items()
        for rule in RULES
        for k in range(1, args.rounds + 1)
        for t in args.thresholds
    ]
    print(
        f"images levelled with {args.interpolation} sampling; rules: converged (tilt > "
        f"threshold, the levelled view's correction < {U.UPRIGHT_CONVERGED}°), half-turn "
        f"(and the half-turn estimate converged, within {U.UPRIGHT_AGREE}°); "
        "Δ mean MAE (levelled / images, worst image)"
    )
    print("| rule | rounds | threshold | " + " | ".join(seqs) + " |")
    print("|---|---:|---:|" + "---|" * len(seqs))
    for rule in RULES:
        for k in range(1, args.rounds + 1):
            for t in args.thresholds:
                cells = [
                    f"{100 * r['rel_change']:+.1f} % ({r['levelled']}/{r['images']}, "
                    f"{100 * r['worst']:+.0f} %)"
                    for r in rows
                    if r["rule"] == rule and r["rounds"] == k and r["threshold"] == t
                ]
                print(f"| {rule} | {k} | {t:.0f}° | " + " | ".join(cells) + " |")
    if oracle:
        print(f"the true rotation (rotation domain): {100 * oracle['rotation']:+.1f} %")
    payload = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "constants": {
            "iterations": U.UPRIGHT_ITERATIONS,
            "threshold": U.UPRIGHT_THRESHOLD,
            "converged": U.UPRIGHT_CONVERGED,
            "agree": U.UPRIGHT_AGREE,
        },
        "sequences": {d: s.tolist() for d, s in seqs.items()},
        "oracle": oracle,
        "env": E.environment(),
        "wall_s": time.perf_counter() - t0,
    }
    E.write(args.out, "upright", payload, rows)
    figure(args.out / "upright.png", rows, U.UPRIGHT_THRESHOLD)
    print(f"wall {time.perf_counter() - t0:.0f} s; outputs in {args.out}/upright.*")
    return 0


def figure(path, rows, threshold) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for d in dict.fromkeys(r["domain"] for r in rows):
        sel = [
            (r["rounds"], 100 * r["rel_change"])
            for r in rows
            if r["domain"] == d and r["threshold"] == threshold and r["rule"] == "half-turn"
        ]
        ax.plot(*zip(*sel, strict=True), marker="o", label=d)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("levelling rounds")
    ax.set_ylabel(f"Δ mean MAE [%] (threshold {threshold:.0f}°)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
