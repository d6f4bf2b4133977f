"""The noise gate's verdicts by image size: how many renders of each domain read noisy on
their own (``calibrate.shallow_bn.image_verdicts``' two measures, at the thresholds the
bundled model's meta gives), for the renderer's anti-aliased images (``--samples 4``, its
default, what the jobs and the benchmarks load) and for aliased ones (``samples 1``, what
the tests render).

    PYTHONPATH=. python experiments/noise_by_size.py

Session 14 read the aliased column as the jobs' (BENCHMARKS.md, "The noise gate at sizes
the checkpoint was not fitted at", corrected in session 15): aliasing, not the size, is
what makes clean images read noisy. Writes JSON and CSV to ``--out``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import _common as E
import numpy as np

from jpanocal import pipeline
from jpanocal.calibrate import shallow_bn as B
from jpanocal.data import synthetic

DOMAINS = ("source", "dataset", "small", "large", "gaussian", "speckle", "salt_pepper")
SIZES = ("32x64", "64x128", "128x256", "256x512")


def parse(argv):
    p = argparse.ArgumentParser(prog="experiments/noise_by_size.py", description=__doc__)
    p.add_argument("--checkpoint", default="synthetic-small")
    p.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=synthetic.DOMAINS)
    p.add_argument("--sizes", nargs="+", default=list(SIZES), help="HxW")
    p.add_argument("--samples", nargs="+", type=int, default=[4, 1], help="ray samples a pixel")
    p.add_argument("--rooms", type=int, default=4)
    p.add_argument("--cameras", type=int, default=3)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--out", type=Path, default=E.RESULTS / "noise_by_size")
    return p.parse_args(argv)


def counts(images, threshold: float, impulse_threshold: float) -> dict:
    """How many of ``images`` are above each threshold on their own, and both together."""
    x = np.asarray(images, np.float32)
    sigma = np.asarray([B.noise_sigma(im) for im in x])
    imp = np.asarray([B.impulse_fraction(im) for im in x])
    noisy = B.image_verdicts(x, threshold=threshold, impulse_threshold=impulse_threshold)
    return {
        "images": len(x),
        "above_sigma": int((sigma > threshold).sum()),
        "above_impulse": int((imp > impulse_threshold).sum()),
        "read_noisy": int(noisy.sum()),
        "sigma_median": float(np.median(sigma)),
    }


def main(argv=None) -> int:
    args = parse(argv)
    t0 = time.perf_counter()
    _, _, meta = pipeline.load_model(args.checkpoint)
    thr = B.resolve_noise_threshold(meta=meta)
    imp = B.resolve_impulse_threshold()
    rows = []
    for size in args.sizes:
        h, w = (int(v) for v in size.lower().split("x"))
        for samples in args.samples:
            for d in args.domains:
                pans = synthetic.make_panoramas(
                    d,
                    n_rooms=args.rooms,
                    cameras_per_room=args.cameras,
                    h=h,
                    w=w,
                    seed=args.seed,
                    samples=samples,
                )
                got = counts([p.image for p in pans], thr, imp)
                rows.append({"size": size, "samples": samples, "domain": d, **got})
    print(f"σ threshold {thr:.4f}, impulse threshold {imp:g}; images read noisy on their own")
    print("\n| domain | samples | " + " | ".join(args.sizes) + " |")
    print("|---|---:|" + "---:|" * len(args.sizes))
    cell = {
        (r["size"], r["samples"], r["domain"]): f"{r['read_noisy']} of {r['images']}" for r in rows
    }
    for samples in args.samples:
        for d in args.domains:
            cells = [cell[size, samples, d] for size in args.sizes]
            print(f"| `{d}` | {samples} | " + " | ".join(cells) + " |")
    payload = {
        "args": {k: str(v) for k, v in vars(args).items()},
        "threshold": thr,
        "impulse_threshold": imp,
        "rows": rows,
        "env": E.environment(),
        "wall_s": time.perf_counter() - t0,
    }
    E.write(args.out, "noise_by_size", payload, rows)
    print(f"wall {time.perf_counter() - t0:.0f} s; outputs in {args.out}/noise_by_size.*")
    return 0


if __name__ == "__main__":
    sys.exit(main())
