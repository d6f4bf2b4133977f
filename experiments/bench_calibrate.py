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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="synthetic-small")
    p.add_argument("--sizes", nargs="+", default=["128x256", "256x512"])
    p.add_argument("--method", default="ours")
    p.add_argument("--knn", default="auto")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument(
        "--shared-pose",
        action="store_true",
        help="also time LossConfig(shared_pose=True) (one pose for Chamfer and normal)",
    )
    p.add_argument(
        "--kdtree",
        nargs="+",
        default=None,
        choices=["pykdtree", "scipy"],
        help="time the step under each kd-tree back end (same compiled step, interleaved)",
    )
    p.add_argument(
        "--conv",
        nargs="+",
        default=None,
        choices=["default", "fast", "onednn"],
        help="time the step with each UNet convolution implementation (default: the model's)",
    )
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=str(E.RESULTS / "bench_calibrate"))
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats, args.batch = ["64x128"], 1, 2
    model, variables, meta = pipeline.load_model(args.checkpoint)
    env = E.environment()
    print(
        f"device: {env['cpu']} ({jax.default_backend()}, {len(jax.devices())} device(s)), "
        f"jax {jax.__version__}, checkpoint {args.checkpoint} {meta.get('preset', '') if meta else ''}"
    )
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
