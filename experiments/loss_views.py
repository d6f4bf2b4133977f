"""Is a calibration's first → last step loss a descent measure? Each step's loss is on its
own batch (other panoramas, augmented views and poses); this scores the first and the
final network on the *same* batches and keys.

Per room (RGB-only: the ground truth is dropped, as for a user's own panoramas), `ours`
adapts offline as the main job does (5 % split, N_aug 20). Then the loss that the step
follows (``calibrate.step.batch_loss``) is evaluated for the network the steps started
from (after the noise gate, which changes the statistics before the first step) and for
the final one, on the training camera's original view and on four of its augmented views,
each with ``--keys`` fixed keys (the poses and the views' draws). The table gives, per
domain, the spread of the steps' own losses, their first → last change, and the fixed-view
change with the fraction of keys on which the final network's loss is lower.

    PYTHONPATH=. python experiments/loss_views.py --lr 1e-5 --domains gaussian source small --rooms 5 --cameras 3
"""

from __future__ import annotations

import json
import sys

import _common as E
import jax
import numpy as np
from paper_tables import CONTROL_SEED

from jpanocal.calibrate import step as S
from jpanocal.calibrate.batches import make_batch


def fixed_view_change(loss, st0, st1, batches, keys) -> dict:
    """``loss(params, state, batch, key)`` of ``st0`` and ``st1`` on every batch and key:
    per batch kind, the mean relative change ``(l1 − l0) / l0`` and the fraction of keys
    on which ``st1``'s loss is lower."""
    out = {}
    for name, batch in batches.items():
        l0 = np.array([float(loss(st0.params, st0, batch, k)) for k in keys])
        l1 = np.array([float(loss(st1.params, st1, batch, k)) for k in keys])
        out[name] = {
            "change": float(np.mean((l1 - l0) / l0)),
            "lower": float(np.mean(l1 < l0)),
            "before": float(np.mean(l0)),
            "after": float(np.mean(l1)),
        }
    return out


def room_row(model, variables, cfg, loss, room, *, seed: int, keys: int) -> dict:
    """One room adapted as the main job does, its steps' losses and the fixed-view change
    (``loss``: the jitted ``batch_loss``, :func:`main`)."""
    room = [p._replace(depth=None) for p in room]
    res, _ = E.calibrate_offline_timed(model, variables, room, cfg, seed=seed)
    hist = [float(h["loss"]) for h in res.history if np.isfinite(h["loss"])]
    # The network the steps started from: the source's weights with the statistics the
    # noise gate chose (the steps train with BatchNorm in inference mode).
    start = {"params": variables["params"], "batch_stats": res.variables["batch_stats"]}
    st0 = S.init_state(start, cfg)
    st1 = st0._replace(params=res.variables["params"])
    train = list(res.train_indices)
    batches = {
        "original": make_batch(room, train, 4, with_depth=False),
        "augmented": make_batch(room, (train * 4)[:4], 4, aug=[True] * 4, with_depth=False),
    }
    ks = [jax.random.key(10_000 + seed * 100 + i) for i in range(keys)]
    return {
        "steps": len(hist),
        "gate": [bool(g["fired"]) for g in res.prepass],
        "history": hist,
        "first_last": (hist[-1] - hist[0]) / hist[0],
        "spread": (max(hist) - min(hist)) / float(np.mean(hist)),
        **{f"fixed_{k}": v for k, v in fixed_view_change(loss, st0, st1, batches, ks).items()},
    }


def summary(rows: list[dict]) -> dict:
    """Per domain: the steps' spread and first → last change, the fixed-view changes."""
    pct = lambda xs: [100 * float(np.min(xs)), 100 * float(np.max(xs))]
    return {
        "first_last_%": pct([r["first_last"] for r in rows]),
        "spread_%": pct([r["spread"] for r in rows]),
        **{
            f"{kind}_%": pct([r[f"fixed_{kind}"]["change"] for r in rows])
            for kind in ("original", "augmented")
        },
        "lower": float(
            np.mean([r[f"fixed_{k}"]["lower"] for r in rows for k in ("original", "augmented")])
        ),
    }


def main(argv=None) -> int:
    p = E.parser("loss_views", __doc__.splitlines()[0])
    p.add_argument("--keys", type=int, default=8, help="fixed keys per batch")
    args = p.parse_args(argv)
    model, variables, _ = E.load_at_size(args)
    cfg = E.config(args, "ours-pinned+pre")  # the default ours of sessions 9-17
    loss = jax.jit(lambda prm, st, b, k: S.batch_loss(model, cfg, prm, st, b, k)[0])
    out = {"env": E.environment(), "domains": {}}
    print(
        "| domain | rooms | steps' spread | first → last | fixed original view | fixed augmented | final lower |"
    )
    print("|---|---|---|---|---|---|---|")
    for domain in args.domains or ["gaussian", "source", "small"]:
        rows = []
        # The source control on rooms the model never saw (paper_tables.py's seed).
        seed = args.seed + CONTROL_SEED if domain == "source" else None
        for r, room in enumerate(E.rooms(args, domain, seed=seed).values()):
            rows.append(
                room_row(model, variables, cfg, loss, room, seed=args.seed + r, keys=args.keys)
            )
        s = summary(rows)
        out["domains"][domain] = {"rows": rows, "summary": s}
        span = lambda v: f"{v[0]:+.1f} to {v[1]:+.1f} %"
        print(
            f"| {domain} | {len(rows)} | {s['spread_%'][0]:.0f}–{s['spread_%'][1]:.0f} % | "
            f"{span(s['first_last_%'])} | {span(s['original_%'])} | {span(s['augmented_%'])} | "
            f"{s['lower']:.0%} |",
            flush=True,
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "loss_views.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
