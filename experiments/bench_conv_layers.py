"""Every convolution of the Pano3D UNet, one at a time: jpanocal's oneDNN custom calls vs torch.

For each distinct convolution of the ``pano3d`` preset at B × 256×512 (encoder, bottleneck,
decoder 1×1 and 3×3, head), times in ONE process the forward, the input gradient and the
weight gradient of

* ``jpanocal.models.onednn`` (``conv="onednn"``: the XLA FFI custom calls, each jitted), and
* torch channels_last (``F.conv2d`` and ``aten.convolution_backward`` with one output
  mask each, ``torch.set_num_threads(2)``), which also runs oneDNN (a newer version);

optionally also XLA's own convolution (``--xla``; slow: its weight gradients take seconds).
Medians of ``--reps`` after one warm-up. The totals are the convolution time of one
forward+backward pass of the whole network (torch skips the first layer's input gradient).

    OMP_WAIT_POLICY=PASSIVE PYTHONPATH=$PWD python experiments/bench_conv_layers.py --batch 4
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
from _machine import median_seconds

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def pano3d_convs(h: int = 256, w: int = 512) -> list[tuple[int, int, int, int, int]]:
    """``(h, w, ci, co, k)`` of every convolution of the pano3d UNet, in network order."""
    from jpanocal.models.unet import PRESETS

    features, bottleneck = PRESETS["pano3d"]
    levels = [(h >> i, w >> i, f) for i, f in enumerate(features)]
    out, prev = [], 3
    for lh, lw, f in levels:
        out += [(lh, lw, prev, f, 3), (lh, lw, f, f, 3)]
        prev = f
    bh, bw = h >> len(features), w >> len(features)
    out += [(bh, bw, prev, bottleneck, 3), (bh, bw, bottleneck, bottleneck, 3)]
    up = bottleneck
    for lh, lw, f in reversed(levels):
        out += [(lh, lw, up, f, 1), (lh, lw, 2 * f, f, 3), (lh, lw, f, f, 3)]
        up = f
    return out + [(h, w, features[0], 1, 1)]


def _median_ms(f, reps: int) -> float:
    return 1e3 * median_seconds(f, reps, warmup=1)


def _time_layer(B, h, w, ci, co, k, reps, xla, seed) -> list[float]:
    """[ours fwd, dX, dW, torch fwd, dX, dW(, XLA fwd, dX, dW)] in ms for one convolution."""
    import jax
    import torch
    from jax import lax

    from jpanocal.models import onednn

    p = k // 2
    pads = ((p, p), (p, p))
    kx, kw_, kg = jax.random.split(jax.random.key(seed), 3)
    x = jax.random.normal(kx, (B, h, w, ci))
    wt = jax.random.normal(kw_, (k, k, ci, co))
    g = jax.random.normal(kg, (B, h, w, co))
    fwd = jax.jit(lambda x_, w_: onednn._call("fwd", g.shape, x_, w_, pads))
    dx = jax.jit(lambda g_, w_: onednn._call("bwd_data", x.shape, g_, w_, pads))
    dw = jax.jit(lambda x_, g_: onednn._call("bwd_weights", wt.shape, x_, g_, pads))
    row = [
        _median_ms(lambda: fwd(x, wt).block_until_ready(), reps),
        _median_ms(lambda: dx(g, wt).block_until_ready(), reps),
        _median_ms(lambda: dw(x, g).block_until_ready(), reps),
    ]
    cl = torch.channels_last
    xt = torch.randn(B, ci, h, w).contiguous(memory_format=cl)
    wtt = torch.randn(co, ci, k, k).contiguous(memory_format=cl)
    gt = torch.randn(B, co, h, w).contiguous(memory_format=cl)

    def bwd(mask):
        conv_bwd = torch.ops.aten.convolution_backward
        return conv_bwd(gt, xt, wtt, None, [1, 1], [p, p], [1, 1], False, [0, 0], 1, mask)

    row += [
        _median_ms(lambda: torch.nn.functional.conv2d(xt, wtt, padding=p), reps),
        _median_ms(lambda: bwd([True, False, False]), reps),
        _median_ms(lambda: bwd([False, True, False]), reps),
    ]
    if xla:
        dims = ("NHWC", "HWIO", "NHWC")

        def conv(x_, w_):
            return lax.conv_general_dilated(x_, w_, (1, 1), pads, dimension_numbers=dims)

        xf = jax.jit(conv)
        xdx = jax.jit(lambda x_, w_, g_: jax.vjp(lambda a: conv(a, w_), x_)[1](g_)[0])
        xdw = jax.jit(lambda x_, w_, g_: jax.vjp(lambda b: conv(x_, b), w_)[1](g_)[0])
        row += [
            _median_ms(lambda: xf(x, wt).block_until_ready(), reps),
            _median_ms(lambda: xdx(x, wt, g).block_until_ready(), reps),
            _median_ms(lambda: xdw(x, wt, g).block_until_ready(), reps),
        ]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--xla", action="store_true", help="also time XLA's own convolutions")
    args = ap.parse_args(argv)

    import jax
    import torch

    from jpanocal.models import onednn

    torch.set_num_threads(2)
    if not onednn.available():
        print(f"oneDNN extension unavailable: {onednn.status()}")
        return 1
    B = args.batch
    print(
        f"# {onednn.status()}\n# jax {jax.__version__}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads, oneDNN {torch.backends.mkldnn.is_available()}), "
        f"{os.cpu_count()} cores, B={B}, medians of {args.reps}"
    )
    cols = ["ours fwd", "ours dX", "ours dW", "torch fwd", "torch dX", "torch dW"]
    if args.xla:
        cols += ["XLA fwd", "XLA dX", "XLA dW"]
    print("| h×w | ci→co | k | " + " | ".join(cols) + " |")
    print("|---|---|---:|" + "---:|" * len(cols))
    total = np.zeros(len(cols))
    for i, (h, w, ci, co, k) in enumerate(pano3d_convs()):
        row = _time_layer(B, h, w, ci, co, k, args.reps, args.xla, seed=i)
        if i == 0:  # the network never needs the input's gradient
            row = [0.0 if c.endswith("dX") else v for v, c in zip(row, cols, strict=True)]
        total += row
        print(
            f"| {h}×{w} | {ci}→{co} | {k} | " + " | ".join(f"{v:.1f}" for v in row) + " |",
            flush=True,
        )
    print("| **total** | | | " + " | ".join(f"**{v:.0f}**" for v in total) + " |")
    n = 3
    print(
        f"# sum fwd+dX+dW: ours {total[:n].sum():.0f} ms, torch {total[n : 2 * n].sum():.0f} ms"
        + (f", XLA {total[2 * n :].sum():.0f} ms" if args.xla else "")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
