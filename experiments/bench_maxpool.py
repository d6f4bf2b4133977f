"""The dense 3×3 max-pool's VJP: the library's custom JVP against XLA's own derivative.

    python experiments/bench_maxpool.py [--reps 5]

For the shapes of pano3d's first two pooling levels, times ``jax.vjp`` of
``unet._max_pool3`` (nine masked shifts) and of ``flax.linen.max_pool`` (XLA's
reduce-window derivative), interleaved in one process, and checks that both give the same
gradient bit for bit. Prints a Markdown table (medians).
"""

from __future__ import annotations

import argparse
import statistics
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jpanocal.models import unet


def xla_pool(x):
    return nn.max_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, medians of {args.reps}")
    print("| shape (B, h, w, C) | XLA ms | custom ms | speed-up | bitwise equal |")
    print("|---|---:|---:|---:|---|")
    for shape in [(4, 256, 512, 32), (4, 128, 256, 64), (1, 256, 512, 32)]:
        # Rounded values: ties, as after ReLU → BN.
        x = jnp.asarray(np.round(rng.normal(size=shape), 1), jnp.float32)
        g = jnp.asarray(rng.normal(size=shape), jnp.float32)
        fns = {
            name: jax.jit(lambda x, g, f=f: jax.vjp(f, x)[1](g)[0])
            for name, f in (("xla", xla_pool), ("custom", unet._max_pool3))
        }
        outs = {n: jax.block_until_ready(f(x, g)) for n, f in fns.items()}
        times = {n: [] for n in fns}
        for _ in range(args.reps):
            for n, f in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(x, g))
                times[n].append(time.perf_counter() - t0)
        a, b = (statistics.median(times[n]) * 1e3 for n in ("xla", "custom"))
        same = bool(jnp.array_equal(outs["xla"], outs["custom"]))
        print(f"| {shape} | {a:.0f} | {b:.0f} | {a / b:.1f}× | {same} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
