"""Can an unsupervised signal choose the shallow BatchNorm statistics? Three candidates,
scored against the held-out cameras' MAE.

The noise gate re-estimates the encoder's shallow BatchNorm statistics on noisy images
only (``calibrate/shallow_bn``). On a clean room the same re-estimation helps `dataset`
(the test-time baseline `bn-stats` gains −11 % there offline) and harms the rest. The
gate from the images' BatchNorm shift could not tell the two apart (BENCHMARKS.md, "When
to re-estimate BatchNorm statistics"). This asks whether the network's own behaviour
can: for each room, the shallow statistics are re-estimated on its first camera (one
training image, as the benchmark's 10 % split gives), and each of three signals,
computed on that camera alone, picks between them and the source's:

* ``flip``: the network's equivariance error under a horizontal mirror,
  ``mean |D̂(x) − mirror(D̂(mirror x))| / mean D̂(x)``;
* ``roll``: the same under a quarter-turn yaw (a column roll, exact on a panorama);
* ``loss``: ``ours``' own loss (``ours-pinned``, then ``ours-no-bn``: Chamfer, normal and stretch terms, four
  random poses) divided by the prediction's mean depth, so that a change of scale alone
  does not lower it.

A signal picks the re-estimated statistics where they score lower. The statistic per
domain is the relative change of the room's held-out MAE (its other cameras) against the
source's statistics, with a percentile-bootstrap 95 % interval over rooms, for "always
re-estimate" and for each signal's pick. Inference only. Defaults: 10 rooms × 10
cameras a domain from world seed 20 000 (rooms no other run uses), the bundled model at
its native 128×256.

    PYTHONPATH=. python experiments/stats_select.py

Writes JSON and CSV (one row a room) to ``--out``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import _common as E
import _stats as St
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm
from upright import mae

from jpanocal import calibrate as C
from jpanocal.calibrate import step as S
from jpanocal.calibrate.network import cached_predict
from jpanocal.calibrate.shallow_bn import reestimate, shallow_layers

DOMAINS = (
    "source",
    "dataset",
    "small",
    "large",
    "low_light",
    "white_balance",
    "gamma",
    "low_camera",
    "rotation",
)
SIGNALS = ("flip", "roll", "loss")
CANDIDATES = ("source", "shallow")


def parse(argv):
    p = E.parser("stats_select", __doc__.splitlines()[0])
    p.set_defaults(rooms=10, cameras=10, seed=20_000, domains=list(DOMAINS))
    return p.parse_args(argv)


def signals(predict, loss, x) -> dict:
    """The three signals of the network ``predict`` (``(n, h, w, 3) -> (n, h, w)``) on one
    image ``x`` ``(1, h, w, 3)``; ``loss(x4)`` is ``ours``' loss on four copies."""
    w = x.shape[2]
    p0 = predict(x)[0]
    level = float(p0[p0 > 0].mean())
    mirrored = predict(x[:, :, ::-1])[0][:, ::-1]
    rolled = np.roll(predict(np.roll(x, w // 4, axis=2))[0], -(w // 4), axis=1)
    return {
        "flip": float(np.abs(p0 - mirrored).mean()) / level,
        "roll": float(np.abs(p0 - rolled).mean()) / level,
        "loss": float(loss(np.repeat(x, 4, axis=0))) / level,
    }


def picks(rows: list[dict], signal: str) -> np.ndarray:
    """Where ``signal`` picks the re-estimated statistics (it scores them lower)."""
    return np.asarray([r[f"{signal}_shallow"] < r[f"{signal}_source"] for r in rows])


def summarize(rows: list[dict]) -> dict:
    """Per domain: the change of held-out MAE for "always re-estimate" and each signal's
    pick (a room where it keeps the source's changes by 0), mean and 95 % interval over
    rooms, with the rooms picked."""
    out = {}
    for d in dict.fromkeys(r["domain"] for r in rows):
        rr = [r for r in rows if r["domain"] == d]
        gain = np.asarray([r["mae_shallow"] / r["mae_source"] - 1 for r in rr])
        cell = {"always": {"change": St.bootstrap_mean(gain), "picked": len(rr), "rooms": len(rr)}}
        for s in SIGNALS:
            pick = picks(rr, s)
            cell[s] = {
                "change": St.bootstrap_mean(np.where(pick, gain, 0.0)),
                "picked": int(pick.sum()),
                "rooms": len(rr),
            }
        out[d] = cell
    return out


def main(argv=None) -> int:
    args = parse(argv)
    t0 = time.perf_counter()
    model, variables, _ = E.load_at_size(args)
    h, w = args.height, args.width
    fn = cached_predict(model)
    cfg = C.CalibConfig(method="ours-pinned")  # ours-no-bn before issue 39

    @jax.jit
    def _loss(v, images, key):
        state = S.init_state(v, cfg)
        batch = {"image": images, "valid": jnp.ones(images.shape[0], bool)}
        return S.batch_loss(model, cfg, v["params"], state, batch, key)[0]

    layers = shallow_layers(model, variables["batch_stats"])
    rows = []
    for d in tqdm(E.domains_of(args), desc="domains"):
        for room, ps in E.rooms(args, d, seed=args.seed).items():
            train, held = ps[0], ps[1:]
            x = np.asarray(train.image, np.float32)[None]
            cands = {"source": variables, "shallow": reestimate(model, variables, x, layers)}
            row = {"domain": d, "room": room, "held_out": len(held)}
            for name, v in cands.items():

                def predict(images, v=v):
                    return np.asarray(fn(v, jnp.asarray(images, jnp.float32)))

                def loss(images, v=v):
                    return _loss(v, jnp.asarray(images), jax.random.key(1))

                pred = predict(np.stack([p.image for p in held]))
                row[f"mae_{name}"] = float(
                    np.mean([mae(a, p.depth) for a, p in zip(pred, held, strict=True)])
                )
                for s, value in signals(predict, loss, x).items():
                    row[f"{s}_{name}"] = value
            rows.append(row)
    table = summarize(rows)
    print(
        "Δ held-out MAE against the source's statistics [95 % CI over rooms] "
        "(rooms where the re-estimated statistics were chosen)"
    )
    print("| domain | always | " + " | ".join(SIGNALS) + " |")
    print("|---|---|" + "---|" * len(SIGNALS))
    for d, cell in table.items():
        cells = [
            f"{100 * c['change'][0]:+.1f} % [{100 * c['change'][1]:+.1f}, "
            f"{100 * c['change'][2]:+.1f}] ({c['picked']}/{c['rooms']})"
            for c in cell.values()
        ]
        print(f"| {d} | " + " | ".join(cells) + " |")
    wall = time.perf_counter() - t0
    print(f"wall {wall:.0f} s; outputs in {args.out}/stats_select.*")
    payload = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "size": [h, w],
        "layers": list(layers),
        "summary": table,
        "rows": rows,
        "env": E.environment(),
        "wall_s": wall,
    }
    E.write(args.out, "stats_select", payload, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
