"""Weight gradient of one 3×3 conv layer on XLA:CPU: XLA's own vs im2col variants vs torch.

    flock /tmp/cpu.lock python experiments/bench_conv_wgrad.py            # B=4 256×512 32→32
    python experiments/bench_conv_wgrad.py --quick                         # 1×64×128 8→8

Medians of interleaved repetitions after one warm-up; ratio vs XLA's default dW in the
same process. GF/s counts the convolution's 2·B·H·W·Ci·Co·9 flops.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--shape", default="4,256,512,32,32", help="B,H,W,Ci,Co")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import torch
    from jax import lax

    from jpanocal.models import fastconv

    b, h, w, ci, co = (1, 64, 128, 8, 8) if args.quick else map(int, args.shape.split(","))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.random((b, h, w, ci), np.float32))
    k = jnp.asarray(rng.random((3, 3, ci, co), np.float32))
    g = jnp.asarray(rng.random((b, h, w, co), np.float32))
    pads = ((1, 1), (1, 1))

    def conv(x, k):
        return lax.conv_general_dilated(
            x, k, (1, 1), pads, dimension_numbers=("NHWC", "HWIO", "NHWC")
        )

    def xla_dw(x, k, g):
        return jax.vjp(lambda k_: conv(x, k_), k)[1](g)[0]

    def xla_dx(x, k, g):
        return jax.vjp(lambda x_: conv(x_, k), x)[1](g)[0]

    def fast_dw(x, k, g):
        return fastconv.weight_grad(x, g, (3, 3), pads)

    def nine_gemms(x, k, g):  # one (Ci, BHW)@(BHW, Co) GEMM per shift
        xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        g2 = g.reshape(-1, co)
        return jnp.stack(
            [xp[:, i : i + h, j : j + w].reshape(-1, ci).T @ g2 for i in range(3) for j in range(3)]
        ).reshape(3, 3, ci, co)

    def row_im2col(x, k, g):  # 3 GEMMs, each over a 3-column im2col
        xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        g2 = g.reshape(-1, co)
        out = []
        for i in range(3):
            xr = xp[:, i : i + h]
            cols = jnp.concatenate([xr[:, :, j : j + w] for j in range(3)], -1).reshape(-1, 3 * ci)
            out.append((cols.T @ g2).reshape(3, ci, co))
        return jnp.stack(out)

    def flat_shift(x, k, g):  # 9 GEMMs on contiguous slices of the width-padded flat input
        return fastconv.weight_grad_flat(x, g, (3, 3), pads)

    fns = {
        "xla dW": xla_dw,
        "flat-shift dW (9 GEMMs, no im2col)": flat_shift,
        "flat-shift dW, chunked": lambda x, k, g: fastconv.weight_grad_flat(
            x, g, (3, 3), pads, chunked=True
        ),
        "banded dW (XLA per band of rows, default rows)": lambda x, k, g: (
            fastconv.weight_grad_banded(x, g, (3, 3), pads)
        ),
        "banded dW, 1 row per band": lambda x, k, g: fastconv.weight_grad_banded(
            x, g, (3, 3), pads, rows=1
        ),
        "banded dW, 16 rows per band": lambda x, k, g: fastconv.weight_grad_banded(
            x, g, (3, 3), pads, rows=16
        ),
        "im2col dW (chunked, reference)": fast_dw,
        "9 shifted GEMMs": nine_gemms,
        "row im2col (3 GEMMs)": row_im2col,
        "xla fwd": lambda x, k, g: conv(x, k),
        "xla dX": xla_dx,
    }
    jitted = {n: jax.jit(f) for n, f in fns.items()}
    ref = np.asarray(jitted["xla dW"](x, k, g), np.float64)
    err = {}
    for n, f in jitted.items():
        r = f(x, k, g).block_until_ready()
        if "dW" in n or "GEMM" in n:  # all weight-gradient variants
            err[n] = float(np.linalg.norm(np.asarray(r, np.float64) - ref) / np.linalg.norm(ref))
    torch.set_num_threads(2)
    xt = torch.from_numpy(np.asarray(x).transpose(0, 3, 1, 2).copy()).requires_grad_()
    kt = torch.from_numpy(np.asarray(k).transpose(3, 2, 0, 1).copy()).requires_grad_()
    gt = torch.from_numpy(np.asarray(g).transpose(0, 3, 1, 2).copy())

    def torch_all():
        torch.nn.functional.conv2d(xt, kt, padding=1).backward(gt)

    torch_all()
    times = {n: [] for n in [*jitted, "torch fwd+dX+dW (NCHW)"]}
    for _ in range(args.reps):
        for n, f in jitted.items():
            t0 = time.perf_counter()
            f(x, k, g).block_until_ready()
            times[n].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        torch_all()
        times["torch fwd+dX+dW (NCHW)"].append(time.perf_counter() - t0)
    flop = 2 * b * h * w * ci * co * 9
    base = np.median(times["xla dW"])
    print(
        f"# {Path('/proc/cpuinfo').read_text().split('model name')[1].split(chr(10))[0][3:]}, "
        f"jax {jax.__version__}, torch {torch.__version__}, shape B={b} {h}×{w} {ci}→{co}, "
        f"load {' '.join(Path('/proc/loadavg').read_text().split()[:3])}"
    )
    print("| op | ms | GF/s | time / xla dW | rel. err vs xla dW |")
    print("|---|---:|---:|---:|---:|")
    for n, v in times.items():
        m = float(np.median(v))
        e = f"{err[n]:.1e}" if n in err else "—"
        print(f"| {n} | {m * 1e3:.1f} | {flop / m / 1e9:.0f} | {m / base:.2f} | {e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
