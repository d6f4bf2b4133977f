"""Seconds per calibration step and per image (method ``ours``), at 128×256 and 256×512.

Warm-up (compile) is timed apart; then the median over ``--repeats`` steps. The
baseline, run in the same process, is one inference forward pass of the same batch:
the table gives step time / forward time.

    PYTHONPATH=. flock /tmp/cpu.lock python experiments/bench_calibrate.py [--quick]

``--kdtree pykdtree scipy`` times the same compiled step under each kd-tree back end
(``$JPANOCAL_KDTREE`` is read at every search), the repeats interleaved. ``--conv default
onednn`` times the step once per convolution implementation (``UNet.conv``; each its own
compiled step).

The bundled model is native at 64×128. At 128×256 it predicts valid (> 0) depth on
~65 % of the pixels, at 256×512 on ~16–33 %, so there its clouds are mostly masked and the
searches cheaper than with a model trained at that size. The ``coverage`` column gives
the fraction. ``experiments/bench_neighbors.py`` times the losses on full clouds.

``--torch`` (issue 19, part 3) times one full step of the torch twin of the original
(``tests/torch_step_reference.py``: its losses, its augmentation, its per-sample loops,
the same kd-tree as jpanocal in place of PyTorch3D; forward, losses, backward, Adam) against
jpanocal's compiled step with ``ours-original`` (the same objective) and ``ours`` (the
default, which adds 2 inference passes per step for its re-level), both as the split step
(issue 19: the k-NN search between two compiled programs) and ``ours`` as one program with
the search as a host callback inside (``make_step(split=False)``), in one process, on the
same images and weights, per ``--presets`` and ``--sizes``; ``--quick`` is a smoke test::

    PYTHONPATH=. flock /tmp/cpu.lock python experiments/bench_calibrate.py --torch

Both sides run the ``torch_unet_reference.randomize`` weights of the preset (the head's
bias raised by 1 m, so that ``mean ln D̂`` ≈ 1.1 > 0.9: the stretch loss fires on every
panorama) on uniform-noise images (what those weights' BN statistics were measured on;
valid depth on every pixel, so the clouds are full), B panoramas of which all but the first
are augmented views A(I, D̂) synthesised in the step. Both jpanocal steps also run the
divergence guard's one-image probe, which the original has not.
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import time

import _common as E
import jax

from jpanocal import calibrate as C
from jpanocal import pipeline


def bench(model, variables, h, w, method, knn, repeats, batch, shared_pose=False, trees=(None,)):
    """Rows of timings, one per kd-tree back end in ``trees`` (None: as configured)."""
    data = pipeline.DataConfig(synthetic="large", h=h, w=w, rooms=1, cameras=batch)
    pans = pipeline.load_panoramas(data, progress=False)
    cfg = C.CalibConfig(
        method=method,
        loss=C.LossConfig(knn_method=knn, shared_pose=shared_pose),
        optim=C.OptimConfig(batch_size=batch),
    )
    step = C.make_step(model, cfg)
    state = C.init_state(variables, cfg)
    b = jax.tree_util.tree_map(jax.numpy.asarray, C.make_batch(pans, list(range(batch)), batch))
    t = time.perf_counter()
    state, m = step(state, b, jax.random.key(0))
    jax.block_until_ready(m["loss"])
    compile_s = time.perf_counter() - t
    times = {tree: [] for tree in trees}
    for i in range(repeats):
        for tree in trees:  # interleaved: the machine's drift hits every tree alike
            if tree:
                os.environ["JPANOCAL_KDTREE"] = tree
            t = time.perf_counter()
            state, m = step(state, b, jax.random.key(i + 1))
            jax.block_until_ready(m["loss"])
            times[tree].append(time.perf_counter() - t)
    predict = C.make_predict(model)
    v = C.state_variables(state)
    jax.block_until_ready(predict(v, b["image"]))
    fwd = []
    for _ in range(max(3, repeats)):
        t = time.perf_counter()
        jax.block_until_ready(predict(v, b["image"]))
        fwd.append(time.perf_counter() - t)
    fwd_s = statistics.median(fwd)
    rows = []
    for tree, ts in times.items():
        step_s = statistics.median(ts)
        rows.append(
            {
                "h": h,
                "w": w,
                "batch": batch,
                "method": method,
                "knn": knn + (f" ({tree})" if tree else ""),
                "conv": model.conv,
                "pose": "shared" if shared_pose else "per term",
                "compile_s": compile_s,
                "step_s": step_s,
                "per_image_s": step_s / batch,
                "forward_s": fwd_s,
                "ratio_step_over_forward": step_s / fwd_s,
                "finite": bool(m["finite"]),
                "coverage": float(m["coverage"]),
            }
        )
    return rows


def _torch_case(preset, h, w, batch, seed=0):
    """The randomised torch UNet of ``preset``, its jpanocal variables, and a batch."""
    import numpy as np
    import torch
    import torch_unet_reference as tu

    from jpanocal.models import torch_import as ti
    from jpanocal.models.unet import PRESETS

    tm = tu.randomize(tu.TorchUNet(*PRESETS[preset]), seed=seed, h=min(h, 128), w=min(w, 256))
    with torch.no_grad():
        tm.pred.conv.bias.add_(1.0)  # depth ≈ 3 m: a large scene, the stretch loss fires
    variables = ti.state_dict_to_variables(tm.state_dict(), preset=preset)
    rng = np.random.default_rng(seed)
    images = rng.uniform(0, 1, (batch, h, w, 3)).astype("float32")
    aug = [i > 0 for i in range(batch)]
    return tm, variables, images, aug


#: jpanocal's steps timed against the twin: label -> (method, make_step's split). The
#: default split step (issue 19) for both objectives, and the one-program step (the
#: k-NN search as a host callback inside, as before the split) for the default method.
VARIANTS = {
    "ours-original": ("ours-original", None),
    "ours": ("ours", None),
    "ours (one program)": ("ours", False),
}


def bench_torch(preset, h, w, batch, repeats, conv, tree):
    """Median seconds of one step: jpanocal ours-original and ours, and the torch twin."""
    import copy

    import torch
    import torch_step_reference as twin

    from jpanocal.models.unet import create_model

    tm, variables, images, aug = _torch_case(preset, h, w, batch)
    model = create_model(preset, conv=conv)
    b = {
        "image": jax.numpy.asarray(images),
        "valid": jax.numpy.ones((batch,), bool),
        "aug": jax.numpy.asarray(aug),
    }
    runners, compile_s, last = {}, {}, {}
    for label, (method, split) in VARIANTS.items():
        cfg = C.CalibConfig(method=method, optim=C.OptimConfig(batch_size=batch))
        step = C.make_step(model, cfg, split=split)
        state = C.init_state(variables, cfg)
        t = time.perf_counter()
        state, m = step(state, b, jax.random.key(0))
        jax.block_until_ready(m["loss"])
        compile_s[label] = time.perf_counter() - t
        holder = {"state": state, "i": 0}

        def run(step=step, holder=holder, method=label):
            holder["i"] += 1
            holder["state"], m = step(holder["state"], b, jax.random.key(holder["i"]))
            jax.block_until_ready(m["loss"])
            last[method] = {k: float(m[k]) for k in ("loss", "stretch", "chamfer", "normal")}

        runners[label] = run
    ts = twin.TwinStep(copy.deepcopy(tm), tree=tree, channels_last=True)
    x = torch.from_numpy(images)
    t = time.perf_counter()
    ts.step(x, aug)  # warm-up: torch's first call allocates and picks kernels
    compile_s["torch"] = time.perf_counter() - t

    def run_torch():
        last["torch"] = ts.step(x, aug)

    runners["torch"] = run_torch
    times = {k: [] for k in runners}
    for _ in range(repeats):
        for k, fn in runners.items():  # interleaved: the machine's drift hits all alike
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    rows = []
    for method in VARIANTS:
        rows.append(
            {
                "preset": preset,
                "h": h,
                "w": w,
                "batch": batch,
                "method": method,
                "conv": conv,
                "kdtree": tree,
                "torch_threads": torch.get_num_threads(),
                "compile_s": compile_s[method],
                "torch_warmup_s": compile_s["torch"],
                "step_s": med[method],
                "torch_step_s": med["torch"],
                "ratio": med[method] / med["torch"],
                "times": times[method],
                "torch_times": times["torch"],
                "last": last[method],
                "torch_last": last["torch"],
            }
        )
    return rows


def main_torch(args) -> int:
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import torch
    import torch_step_reference as twin

    tree = (args.kdtree or [twin.kdtree_backend()])[0]
    os.environ["JPANOCAL_KDTREE"] = tree  # both sides search with the same tree
    env = _header(f"torch {torch.__version__} ({torch.get_num_threads()} threads), kd-tree {tree}")
    rows = []
    for preset in args.presets:
        for size in args.sizes:
            h, w = (int(v) for v in size.split("x"))
            for conv in args.conv or ["default"]:
                for r in bench_torch(preset, h, w, args.batch, args.repeats, conv, tree):
                    rows.append(r)
                    print(
                        {k: v for k, v in r.items() if k not in ("times", "torch_times")},
                        flush=True,
                    )
    print(
        "\n| preset | h×w | B | jpanocal method | conv | jpanocal compile [s] | jpanocal step [s] "
        "| torch step [s] | jpanocal/torch |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['preset']} | {r['h']}×{r['w']} | {r['batch']} | {r['method']} | {r['conv']} "
            f"| {r['compile_s']:.1f} | {r['step_s']:.2f} | {r['torch_step_s']:.2f} "
            f"| {r['ratio']:.2f} |"
        )
    print(
        f"\nmedians of {args.repeats} interleaved steps after one warm-up step each; kd-tree "
        f"{tree} on both sides; ours adds 2 inference passes per step (its re-level); both "
        "jpanocal steps include the guard's one-image probe."
    )
    E.write(Path(args.out), "bench_calibrate_torch", {"rows": rows, "env": env}, rows)
    return 0


def _header(what: str) -> dict:
    """Print the device line (CPU, backend, devices, jax, then ``what``); the environment."""
    env = E.environment()
    devices = f"{jax.default_backend()}, {len(jax.devices())} device(s)"
    print(f"device: {env['cpu']} ({devices}), jax {jax.__version__}, {what}")
    return env


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="synthetic-small")
    p.add_argument("--sizes", nargs="+", default=["128x256", "256x512"])
    p.add_argument("--method", default="ours")
    p.add_argument("--knn", default="auto")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch", type=int, default=4)
    # Switches (time one more variant) and lists (time each choice, interleaved).
    for flag, text in (
        (
            "--shared-pose",
            "also time LossConfig(shared_pose=True) (one pose for Chamfer and normal)",
        ),
        (
            "--torch",
            "time one full step of the torch twin of the original against jpanocal's "
            "(ours-original and ours), per --presets and --sizes",
        ),
    ):
        p.add_argument(flag, action="store_true", help=text)
    for flag, choices, text in (
        (
            "--kdtree",
            ["pykdtree", "scipy"],
            "time the step under each kd-tree back end (same compiled step, interleaved)",
        ),
        (
            "--conv",
            ["default", "onednn"],
            "time the step with each UNet convolution implementation (default: the model's)",
        ),
    ):
        p.add_argument(flag, nargs="+", default=None, choices=choices, help=text)
    p.add_argument("--presets", nargs="+", default=["pano3d", "small"], help="with --torch")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=str(E.RESULTS / "bench_calibrate"))
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats, args.batch = ["64x128"], 1, 2
        args.presets = ["small"]
    if args.torch:
        return main_torch(args)
    model, variables, meta = pipeline.load_model(args.checkpoint)
    env = _header(f"checkpoint {args.checkpoint} {meta.get('preset', '') if meta else ''}")
    rows = []
    for size in args.sizes:
        h, w = (int(x) for x in size.split("x"))
        for shared, conv in itertools.product(
            (False, True) if args.shared_pose else (False,), args.conv or (model.conv,)
        ):
            for r in bench(
                model.clone(conv=conv),
                variables,
                h,
                w,
                args.method,
                args.knn,
                args.repeats,
                args.batch,
                shared,
                trees=tuple(args.kdtree or (None,)),
            ):
                rows.append(r)
                print(r, flush=True)
    print(
        "| h×w | batch | method | knn | poses | conv | compile [s] | step [s] | per image [s] "
        "| forward [s] | step/forward | coverage |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['h']}×{r['w']} | {r['batch']} | {r['method']} | {r['knn']} | {r['pose']} "
            f"| {r['conv']} | {r['compile_s']:.1f} | "
            f"{r['step_s']:.2f} | {r['per_image_s']:.2f} | {r['forward_s']:.3f} | "
            f"{r['ratio_step_over_forward']:.1f} | {r['coverage']:.2f} |"
        )
    from pathlib import Path

    E.write(Path(args.out), "bench_calibrate", {"rows": rows, "env": env}, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
