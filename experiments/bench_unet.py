"""UNet training speed on CPU: jpanocal (XLA and oneDNN convolutions) vs the torch reference.

In ONE process, for each (preset, batch, h, w): forward, forward+backward (loss.backward /
jax.grad) and a full Adam step (Adam lr 1e-5 with coupled L2 weight decay 1e-4, as in the
original calibration; BatchNorm in inference mode, all parameters trained) for

* jpanocal ``UNet(conv="default")`` (``nn.Conv``) and ``UNet(conv="onednn")`` (oneDNN
  custom calls; ``conv="fast"``, timed in BENCHMARKS.md, was removed), each step jitted
  once, with the optimiser state donated;
* ``tests/torch_unet_reference.TorchUNet`` (same architecture) in NCHW and channels_last,
  ``torch.set_num_threads(2)``.

Repetitions are interleaved round-robin over the implementations so that the machine's
(shared, fluctuating) load hits all of them alike; times are medians after one warm-up.
Compile time (lower + compile of the jitted step) is reported separately.

    flock /tmp/cpu.lock python experiments/bench_unet.py            # the full table
    python experiments/bench_unet.py --quick                        # smoke run (~1 min)
    python experiments/bench_unet.py --impls jpanocal:onednn,torch:channels_last ...
    python experiments/bench_unet.py --impls jpanocal:default,jpanocal:default+xlapool ...
                                   # "+xlapool": XLA's max-pool derivative (ablation);
                                   # "jpanocal:onednn+concurrent": no lock around oneDNN
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from _machine import cpu_model  # noqa: E402

LR, WEIGHT_DECAY = 1e-5, 1e-4


def load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


# ----------------------------------------------------------------------------- jpanocal
def jax_impl(preset: str, variant: str, x_np: np.ndarray, t_np: np.ndarray):
    """``variant`` is the conv kind, optionally ``+xlapool``: the dense max-pool then uses
    XLA's own derivative instead of the library's custom JVP (the ablation of that JVP);
    or ``onednn+concurrent``: the oneDNN extension's lock lifted (``onednn.set_serial``)."""
    import flax.linen as nn

    from jpanocal.models import unet

    conv, _, option = variant.partition("+")
    if option not in ("", "xlapool", "concurrent"):
        raise ValueError(f"unknown jpanocal variant option {option!r}")
    if option == "concurrent" and conv != "onednn":
        raise ValueError("+concurrent applies to jpanocal:onednn only")
    custom = unet._max_pool3
    if option == "xlapool":
        unet._max_pool3 = lambda x: nn.max_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)))
    try:
        fns = _jax_impl(preset, conv, x_np, t_np)  # traced and compiled in here
    finally:
        unet._max_pool3 = custom
    if option == "concurrent":  # lift the extension's lock for this implementation's calls
        from jpanocal.models import onednn

        def unlocked(f):
            def run():
                onednn.set_serial(False)
                try:
                    return f()
                finally:
                    onednn.set_serial(True)

            return run

        fns = {k: unlocked(f) if callable(f) else f for k, f in fns.items()}
    return fns


def _jax_impl(preset: str, conv: str, x_np: np.ndarray, t_np: np.ndarray):
    import jax
    import jax.numpy as jnp
    import optax

    from jpanocal.models.unet import create_model, init_variables

    model = create_model(preset, conv=conv)
    v = init_variables(jax.random.key(0), model, h=64, w=128)
    params, stats = v["params"], v["batch_stats"]
    x, target = jnp.asarray(x_np), jnp.asarray(t_np)
    tx = optax.chain(optax.add_decayed_weights(WEIGHT_DECAY), optax.adam(LR))

    def loss(p, x, target):
        pred = model.apply({"params": p, "batch_stats": stats}, x, train=False)
        return jnp.mean(jnp.abs(pred - target))

    def fwd(p, x):
        return model.apply({"params": p, "batch_stats": stats}, x, train=False)

    grad = jax.grad(loss)

    def step(p, opt_state, x, target):
        value, g = jax.value_and_grad(loss)(p, x, target)
        updates, opt_state = tx.update(g, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, value

    compile_s = {}

    def compiled(name, f, *args, donate=()):
        t0 = time.perf_counter()
        c = jax.jit(f, donate_argnums=donate).lower(*args).compile()
        compile_s[name] = time.perf_counter() - t0
        return c

    c_fwd = compiled("fwd", fwd, params, x)
    c_grad = compiled("fwdbwd", grad, params, x, target)
    # The step donates its state: give it its own copy of the parameters.
    state = {"p": jax.tree.map(jnp.copy, params), "o": tx.init(params)}
    c_step = compiled("step", step, state["p"], state["o"], x, target, donate=(0, 1))

    def run_step():
        state["p"], state["o"], value = c_step(state["p"], state["o"], x, target)
        value.block_until_ready()

    return {
        "fwd": lambda: c_fwd(params, x).block_until_ready(),
        "fwdbwd": lambda: jax.block_until_ready(c_grad(params, x, target)),
        "step": run_step,
        "compile": compile_s,
    }


# ----------------------------------------------------------------------------- torch
def torch_impl(preset: str, layout: str, x_np: np.ndarray, t_np: np.ndarray):
    import torch
    from torch_unet_reference import TorchUNet

    from jpanocal.models.unet import PRESETS

    features, bottleneck = PRESETS[preset]
    torch.manual_seed(0)
    model = TorchUNet(features, bottleneck).eval()  # BN inference mode, params trainable
    fmt = torch.channels_last if layout == "channels_last" else torch.contiguous_format
    model = model.to(memory_format=fmt)
    x = torch.from_numpy(np.ascontiguousarray(x_np.transpose(0, 3, 1, 2))).contiguous(
        memory_format=fmt
    )
    target = torch.from_numpy(t_np)
    opt = torch.optim.Adam(model.parameters(), lr=LR, weight_decay=WEIGHT_DECAY)

    def fwd():
        with torch.no_grad():
            model(x)

    def fwdbwd():
        model.zero_grad(set_to_none=True)
        loss = (model(x)[:, 0] - target).abs().mean()
        loss.backward()

    def step():
        opt.zero_grad(set_to_none=True)
        loss = (model(x)[:, 0] - target).abs().mean()
        loss.backward()
        opt.step()

    return {"fwd": fwd, "fwdbwd": fwdbwd, "step": step, "compile": {}}


# ----------------------------------------------------------------------------- driver
def bench_config(preset, batch, h, w, reps, impl_names):
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (batch, h, w, 3)).astype(np.float32)
    target = rng.uniform(0.5, 5, (batch, h, w)).astype(np.float32)
    impls = {}
    for name in impl_names:
        kind, variant = name.split(":")
        make = jax_impl if kind == "jpanocal" else torch_impl
        impls[name] = make(preset, variant, x, target)
    times = {n: {k: [] for k in ("fwd", "fwdbwd", "step")} for n in impls}
    for f in impls.values():  # warm-up (first call allocations, oneDNN primitive caches)
        for k in ("fwd", "fwdbwd", "step"):
            f[k]()
    for _ in range(reps):
        for k in ("fwd", "fwdbwd", "step"):
            for n, f in impls.items():
                t0 = time.perf_counter()
                f[k]()
                times[n][k].append(time.perf_counter() - t0)
    rows = []
    torch_best = (
        min(np.median(times[n]["step"]) for n in impls if n.startswith("torch"))
        if any(n.startswith("torch") for n in impls)
        else float("nan")
    )
    torch_nchw = np.median(times["torch:nchw"]["step"]) if "torch:nchw" in times else np.nan
    for n in impls:
        med = {k: float(np.median(v)) for k, v in times[n].items()}
        comp = impls[n]["compile"]
        rows.append(
            {
                "config": f"{preset} B={batch} {h}×{w}",
                "impl": n,
                **med,
                "compile": comp.get("step", float("nan")),
                "ratio_best": med["step"] / torch_best,
                "ratio_nchw": med["step"] / torch_nchw,
            }
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small preset, 64×128, 2 reps")
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions (default 5 / 3)")
    ap.add_argument("--presets", default="small,pano3d")
    ap.add_argument("--batches", default="1,4")
    ap.add_argument(
        "--impls", default="jpanocal:default,jpanocal:onednn,torch:nchw,torch:channels_last"
    )
    args = ap.parse_args(argv)

    import jax
    import torch

    torch.set_num_threads(2)
    impl_names = args.impls.split(",")
    if args.quick:
        configs = [("small", 1, 64, 128), ("small", 2, 64, 128)]
    else:
        configs = []
        batches = [int(b) for b in args.batches.split(",")]
        for preset in args.presets.split(","):
            sizes = [(256, 512), (128, 256)] if preset == "small" else [(256, 512)]
            configs += [(preset, b, h, w) for (h, w) in sizes for b in batches]

    print(
        f"# CPU: {cpu_model()} ({os.cpu_count()} cores), jax {jax.__version__}, "
        f"devices {jax.devices()}, torch {torch.__version__} ({torch.get_num_threads()} "
        f"threads), XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, load avg at start {load()}"
    )
    all_rows = []
    t_start = time.perf_counter()
    for preset, b, h, w in configs:
        reps = args.reps or (2 if args.quick else (3 if preset == "pano3d" else 5))
        t0 = time.perf_counter()
        rows = bench_config(preset, b, h, w, reps, impl_names)
        all_rows += rows
        print(
            f"# {preset} B={b} {h}×{w}: {time.perf_counter() - t0:.0f} s, reps {reps}, "
            f"load avg {load()}",
            flush=True,
        )
        for r in rows:
            print(
                f"#   {r['impl']:22s} step {r['step'] * 1e3:9.1f} ms  ratio {r['ratio_best']:.2f}",
                flush=True,
            )
    print(f"# total {time.perf_counter() - t_start:.0f} s, load avg at end {load()}\n")
    print(
        "| config | implementation | forward ms | fwd+bwd ms | Adam step ms | step compile s "
        "| step / torch best | step / torch NCHW |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in all_rows:
        comp = "—" if np.isnan(r["compile"]) else f"{r['compile']:.1f}"
        print(
            f"| {r['config']} | {r['impl']} | {r['fwd'] * 1e3:.0f} | {r['fwdbwd'] * 1e3:.0f} "
            f"| {r['step'] * 1e3:.0f} | {comp} | {r['ratio_best']:.2f} | {r['ratio_nchw']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
