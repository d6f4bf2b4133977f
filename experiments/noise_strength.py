"""The noise gate against the noise's strength: where does re-estimating the shallow
BatchNorm statistics start to help?

``ours``' noise gate (``calibrate.shallow_bn``) replaces the statistics of the encoder's
first three stages with the training images' own when their noise σ is above 3 × the
model's source band (0.0223 for the bundled model). It was measured on the world's
`gaussian` and `speckle` domains, whose σ at the model's size is 0.06–0.12. A user's
camera is often noisy at its own resolution and mildly noisy once resized to the model's
(a 256×512 panorama with the `gaussian` domain's noise reads σ ≈ 0.025 at 128×256).

Per room (the source control's unseen rooms, paper_tables.py's seed), the clean renders
get additive Gaussian noise of each ``--vars`` variance (scikit-image's ``random_noise``,
as the `gaussian` domain, whose variance is 0.005); the first camera is the training
camera, the others are held out. Inference only: no step. For each variance the table
gives the training camera's σ, how often the gate fires, and the held-out cameras' MAE
change against the unadapted model (paired per room, bootstrap 95 % interval over rooms)
with the shallow statistics blended ``(1 − α) · source + α · training camera's`` (mean
and variance alike) for each ``--alphas`` α; α = 1 is what the gate does when it fires.

    PYTHONPATH=. python experiments/noise_strength.py --rooms 10 --cameras 10
"""

from __future__ import annotations

import json
import sys

import _common as E
import _stats as St
import jax
import numpy as np
from paper_tables import CONTROL_SEED
from tqdm import tqdm

from jpanocal import calibrate as C
from jpanocal import shifts
from jpanocal.calibrate import shallow_bn as B

VARS = (0.0002, 0.0005, 0.001, 0.002, 0.005)
ALPHAS = (0.25, 0.5, 1.0)
NOISES = {"gaussian": shifts.gaussian, "speckle": shifts.speckle}


def room_rows(model, variables, room, *, var, alphas, threshold, key, noise="gaussian") -> dict:
    """One room at one variance: σ of its training camera and whether the gate fires (the
    gate's own verdict), the held-out MAE unadapted, with each fixed α, and with the
    library's gate (``noise_prepass``: its ramp, ``"ramp"``, and a full replacement,
    ``"full"``)."""
    keys = jax.random.split(key, len(room))
    noisy = [
        p._replace(image=np.asarray(NOISES[noise](k, p.image, var=var)))
        for k, p in zip(keys, room, strict=True)
    ]
    train, held = noisy[:1], noisy[1:]
    x = np.stack([p.image for p in train])
    layers = B.shallow_layers(model, variables["batch_stats"])
    target = B.reestimate(model, variables, x, layers)
    mae = lambda v: C.summarize(C.evaluate(model, v, held)[0])["mae"]
    row = {"var": var, "before": mae(variables)}
    for a in alphas:
        row[f"alpha_{a:g}"] = mae(B.blended(variables, target, layers, a))
    for blend in B.NOISE_BLENDS:
        v, info = B.noise_prepass(model, variables, x, threshold=threshold, blend=blend)
        row[blend] = mae(v)
        row[f"{blend}_alpha"] = info["alpha"]
    row |= {"sigma": info["noise_sigma"], "fires": bool(info["fired"])}
    return row


def summary(rows: list[dict], alphas) -> dict:
    """Per variance: σ's median and range, the gate's firing fraction, the ramp's median
    α, and the paired change of each fixed α and of the gate under each blend."""
    out = {}
    for var in sorted({r["var"] for r in rows}):
        mine = [r for r in rows if r["var"] == var]
        before = np.array([r["before"] for r in mine])
        sig = [r["sigma"] for r in mine]
        entry = {
            "sigma_median": float(np.median(sig)),
            "sigma_range": [float(min(sig)), float(max(sig))],
            "fires": float(np.mean([r["fires"] for r in mine])),
            "mae_before": float(np.mean(before)),
            "ramp_alpha": float(np.median([r["ramp_alpha"] for r in mine])),
        }
        for name in [f"alpha_{a:g}" for a in alphas] + list(B.NOISE_BLENDS):
            change = np.array([r[name] for r in mine]) / before - 1
            mean, lo, hi = St.bootstrap_mean(change)
            entry[name] = {"change": mean, "ci": [lo, hi], "improved": int(np.sum(change < 0))}
        out[f"{var:g}"] = entry
    return out


def table(s: dict, alphas, n_rooms: int) -> list[str]:
    """The printed table of :func:`summary`."""
    names = [f"alpha_{a:g}" for a in alphas] + list(B.NOISE_BLENDS)
    heads = [f"α = {a:g}" for a in alphas] + ["the gate, ramp (its α)", "the gate, full"]
    lines = [
        f"| var | σ (median, range) | gate fires | MAE before | {' | '.join(heads)} |",
        "|---|---|---|---|" + "---|" * len(names),
    ]
    for var, e in s.items():
        cells = []
        for n in names:
            c = e[n]
            text = f"{100 * c['change']:+.1f} % [{100 * c['ci'][0]:+.1f}, {100 * c['ci'][1]:+.1f}]"
            text += f" ({c['improved']}/{n_rooms})"
            cells.append(text + (f" (α {e['ramp_alpha']:.2f})" if n == "ramp" else ""))
        lo, hi = e["sigma_range"]
        lines.append(
            f"| {var} | {e['sigma_median']:.4f} ({lo:.4f}–{hi:.4f}) | {e['fires']:.0%} | "
            f"{e['mae_before']:.3f} | {' | '.join(cells)} |"
        )
    return lines


def main(argv=None) -> int:
    p = E.parser("noise_strength", __doc__.splitlines()[0])
    p.add_argument("--vars", type=float, nargs="+", default=list(VARS))
    p.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS))
    p.add_argument("--noise", default="gaussian", choices=sorted(NOISES))
    args = p.parse_args(argv)
    model, variables, meta = E.load_at_size(args)
    threshold = B.resolve_noise_threshold(meta=meta)
    rooms = list(E.rooms(args, "source", seed=args.seed + CONTROL_SEED).values())
    rows = []
    bar = tqdm(total=len(rooms) * len(args.vars), desc="noise_strength", unit="room")
    for r, room in enumerate(rooms):
        for v, var in enumerate(args.vars):
            key = jax.random.key(args.seed * 1000 + r * 10 + v)
            kw = dict(var=var, alphas=args.alphas, threshold=threshold, key=key, noise=args.noise)
            rows.append(room_rows(model, variables, room, **kw))
            bar.update()
    bar.close()
    s = summary(rows, args.alphas)
    print(
        f"{args.noise} noise; threshold {threshold:.4f}; {len(rooms)} rooms × {len(rooms[0])} cameras"
    )
    print("\n".join(table(s, args.alphas, len(rooms))))
    args.out.mkdir(parents=True, exist_ok=True)
    out = {"env": E.environment(), "noise": args.noise, "threshold": threshold, "rows": rows}
    out["summary"] = s
    (args.out / "noise_strength.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
