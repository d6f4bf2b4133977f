"""Per-op time of one jitted UNet forward+backward on XLA:CPU, from a ``jax.profiler`` trace.

    flock /tmp/cpu.lock python experiments/profile_unet.py --preset pano3d --batch 1
    python experiments/profile_unet.py --quick                  # tiny preset, 64×128

Groups the thunks of one traced execution by kind: YNNPACK convolution fusions split into
weight gradients (output is a kernel) and forward/input-gradient convolutions (output is an
activation), transposes/copies, the max-pool backward (variadic reduce-window + iota +
scatter), and the rest. Thunk times are summed per group; XLA runs independent thunks
concurrently, so the sum can exceed the wall time (printed too).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _groups(hlo: str) -> dict[str, str]:
    """fusion/thunk name -> group, from the compiled HLO text."""
    out = {}
    for m in re.finditer(
        r"\n\s*(?:ROOT )?%?([\w\.\-]+) = (\S+) fusion\([^\n]*calls=%?([\w\.\-]+)", hlo
    ):
        name, shape, comp = m.groups()
        body = re.search(r"\n%?" + re.escape(comp) + r" [^\n]*\{\n(.*?)\n\}", hlo, re.S)
        text = body.group(1) if body else ""
        if "convolution(" in text:
            dims = re.findall(r"\[(.*?)\]", shape)
            d = [int(v) for v in dims[0].split(",")] if dims and dims[0] else []
            kernel_like = len(d) == 4 and (d[1] == d[2] or d[0] == d[1]) and min(d[1:3]) <= 5
            out[name] = "conv weight-grad" if kernel_like else "conv fwd / input-grad"
        elif " dot(" in text:
            out[name] = "dot (GEMM weight-grad)"
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--preset", default="pano3d")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--size", default="256,512")
    ap.add_argument("--conv", default="default", help="default, fast or onednn")
    ap.add_argument("--top", type=int, default=0, help="also list the N slowest thunks")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from jpanocal.models.unet import create_model, init_variables

    preset, (h, w) = args.preset, map(int, args.size.split(","))
    if args.quick:
        preset, h, w = "tiny", 64, 128
    model = create_model(preset, conv=args.conv)
    v = init_variables(jax.random.key(0), model, h=64, w=128)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(0, 1, (args.batch, h, w, 3)).astype(np.float32))
    t = jnp.asarray(rng.uniform(0.5, 5, (args.batch, h, w)).astype(np.float32))

    def loss(p):
        pred = model.apply({"params": p, "batch_stats": v["batch_stats"]}, x, train=False)
        return jnp.mean(jnp.abs(pred - t))

    compiled = jax.jit(jax.grad(loss)).lower(v["params"]).compile()
    groups = _groups(compiled.as_text())
    jax.block_until_ready(compiled(v["params"]))
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(v["params"]))
        wall = time.perf_counter() - t0
        jax.profiler.stop_trace()
        trace = json.load(gzip.open(glob.glob(f"{tmp}/plugins/profile/*/*.trace.json.gz")[0]))
    agg: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    per_thunk: dict[tuple[str, str], float] = collections.defaultdict(float)
    for e in trace["traceEvents"]:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith(("ThunkExecutor", "$", "Slinky", "end:", "Pjit")):
            continue
        if name.startswith(("Common", "PjRt")):
            continue
        base = re.sub(r"\.\d+$", "", name)
        if name in groups:
            g = groups[name]
        elif base == "ffi_call":
            g = "oneDNN custom calls (conv fwd / dX / dW, max-pool)"
        elif base in ("wrapped_reduce-window", "wrapped_iota", "wrapped_scatter"):
            g = "max-pool backward (reduce-window, iota, scatter)"
        elif "transpose" in base or base.startswith(("bitcast_copy", "wrapped_copy")):
            g = "transposes / copies"
        elif "concatenate" in base or "pad_slice" in base or "slice" in base:
            g = "pad / slice / concatenate"
        else:
            g = "other elementwise / reductions"
        agg[g][0] += e["dur"] / 1e3
        agg[g][1] += 1
        per_thunk[(g, base)] += e["dur"] / 1e3
    total = sum(a[0] for a in agg.values())
    print(
        f"# {preset} B={args.batch} {h}×{w} conv={args.conv}, jax {jax.__version__}, "
        f"wall {wall * 1e3:.0f} ms, summed thunk time {total:.0f} ms, "
        f"load {' '.join(Path('/proc/loadavg').read_text().split()[:3])}"
    )
    print("| group | thunks | ms (summed) | share |")
    print("|---|---:|---:|---:|")
    for g, (ms, n) in sorted(agg.items(), key=lambda kv: -kv[1][0]):
        print(f"| {g} | {n} | {ms:.0f} | {ms / total:.0%} |")
    for (g, base), ms in sorted(per_thunk.items(), key=lambda kv: -kv[1])[: args.top]:
        print(f"#   {ms:8.1f} ms  {base}  ({g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
