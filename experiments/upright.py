"""Levelling tilted cameras: how many rounds, which threshold (``jpanocal/upright.py``).

For each domain's panoramas (world seed ``--seed``, default 20 000: rooms that neither
paper_tables.py nor the tests use), the bundled model's levelling is run for up to
``--rounds`` rounds, and at every round ``k`` the script records the tilt estimated so
far, the last round's correction (the residual) and the MAE of the prediction made on
the panorama levelled by round ``k``'s rotation, rotated back. It then scores the rule
``jpanocal.upright.level`` uses, for each number of rounds and threshold: level where
the estimated tilt exceeds the threshold and the residual is below
``UPRIGHT_CONVERGED`` (else keep the raw prediction), as the relative change of the
domain's mean MAE, the images levelled and the worst image's change. ``--oracle`` adds
the levelling with the true rotation (the ``rotation`` domain's cameras), the bound.

    PYTHONPATH=. python experiments/upright.py

Inference only. Writes JSON, CSV and ``upright.png`` (MAE change against the rounds, per
domain, at the library's threshold) to ``--out``.
"""

from __future__ import annotations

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

DOMAINS = ("rotation", "source", "dataset", "large", "small", "low_camera")


def parse(argv):
    p = E.parser("upright", __doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=7, help="levelling rounds to record")
    p.add_argument("--thresholds", type=float, nargs="+", default=[8.0, 10.0, 12.0], help="degrees")
    p.set_defaults(rooms=6, cameras=3, seed=20_000, domains=list(DOMAINS))
    return p.parse_args(argv)


def mae(pred, gt) -> float:
    m = gt > 0
    return float(np.abs(pred[m] - gt[m]).mean())


def record(predict, panorama, rounds: int) -> np.ndarray:
    """``(rounds + 1, 3)``: per round the tilt so far, the residual correction, the MAE."""
    R = np.eye(3)
    out = []
    for k in range(rounds + 1):
        view = panorama.image if k == 0 else U.rotate_panorama(panorama.image, R)
        depth = predict(view)
        back = depth if k == 0 else U.rotate_panorama(depth, R.T)
        step = U.rotation_to_up(U.up_direction(depth))
        out.append((U.tilt_degrees(R), U.tilt_degrees(step), mae(back, panorama.depth)))
        R = step @ R
    return np.asarray(out)


def score(seqs: np.ndarray, rounds: int, threshold: float) -> dict:
    """The library's rule after ``rounds`` rounds: level where the tilt so far exceeds
    ``threshold`` and the correction the levelled panorama still asks for is small."""
    tilt = seqs[:, rounds, 0]
    residual = seqs[:, rounds, 1]
    fire = (tilt > threshold) & (residual < U.UPRIGHT_CONVERGED)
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

    def predict(x):
        return np.asarray(fn(variables, jnp.asarray(x, jnp.float32)[None]))[0]

    args.height, args.width = h, w
    seqs, oracle = {}, {}
    for d in tqdm(args.domains, desc="domains"):
        pans = pipeline.load_panoramas(E.data_config(args, d, seed=args.seed), progress=False)
        seqs[d] = np.stack([record(predict, p, args.rounds) for p in pans])
        if d == "rotation":
            errs = []
            for p in pans:
                R = np.asarray(p.meta["rotation"], np.float64)  # camera → world: levels it
                back = U.rotate_panorama(predict(U.rotate_panorama(p.image, R)), R.T)
                errs.append(mae(back, p.depth))
            oracle[d] = float(np.mean(errs) / seqs[d][:, 0, 2].mean() - 1)
    rows = [
        {"domain": d, "rounds": k, "threshold": t, **score(s, k, t)}
        for d, s in seqs.items()
        for k in range(1, args.rounds + 1)
        for t in args.thresholds
    ]
    print(
        f"rule: level where the tilt > threshold and the levelled view's correction < "
        f"{U.UPRIGHT_CONVERGED}°; Δ mean MAE (levelled / images, worst image)"
    )
    print("| rounds | threshold | " + " | ".join(seqs) + " |")
    print("|---:|---:|" + "---|" * len(seqs))
    for k in range(1, args.rounds + 1):
        for t in args.thresholds:
            cells = [
                f"{100 * r['rel_change']:+.1f} % ({r['levelled']}/{r['images']}, "
                f"{100 * r['worst']:+.0f} %)"
                for r in rows
                if r["rounds"] == k and r["threshold"] == t
            ]
            print(f"| {k} | {t:.0f}° | " + " | ".join(cells) + " |")
    if oracle:
        print(f"the true rotation (rotation domain): {100 * oracle['rotation']:+.1f} %")
    payload = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "constants": {
            "iterations": U.UPRIGHT_ITERATIONS,
            "threshold": U.UPRIGHT_THRESHOLD,
            "converged": U.UPRIGHT_CONVERGED,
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
            if r["domain"] == d and r["threshold"] == threshold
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
