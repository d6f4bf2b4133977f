"""Step time and memory of one ``ours`` calibration step against batch size and resolution.

Issue 19, part 4. For each (preset, resolution, batch) case a fresh child process
(so that each case's memory high-water mark is its own):

1. builds the model (``conv="auto"``) and the default split step (``make_step``);
2. compiles its two programs and reads XLA's own memory estimate of each
   (``compiled.memory_analysis()``: arguments + outputs + temporaries); a case whose
   estimate exceeds ``--budget-gib`` is not run, and is reported as not fitting;
3. runs one warm-up step, then ``--repeats`` steps, timing apart the step's phases:
   ``prepare`` (every forward pass of the loss under ``jax.vjp``: the network on the
   original, synthesized and stretched views, the augmentation's warp, the point
   clouds), ``search`` (the kd-tree on the host) and ``update`` (the loss with the
   searched neighbours, the backward pass through the pullback, Adam, the guard's
   probe, the re-level);
4. times apart, on the same batch, the network alone (one forward pass of the batch's
   ``B`` originals) and the warp alone (the augmentation, ``augment.synthesize`` under
   ``vmap`` on ``B`` panoramas), so the network's and the warp's share of ``prepare``
   can be read off;
5. reports the process's resident-set high-water mark (``VmHWM``).

The ``small`` preset runs the bundled weights (``synthetic-small``); ``pano3d`` has no
bundled weights and runs its initialisation with the head's bias raised so that the
predicted depth is about 3 m (a large scene: the stretch loss fires, as in
``bench_calibrate --torch``). The panoramas are the synthetic ``large`` domain rendered
at each resolution.

    python experiments/bench_scaling.py                 # the table in BENCHMARKS.md
    python experiments/bench_scaling.py --quick         # two small cases, a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import _common as E

#: (preset, "hxw", batch, run) cases of the default table; run=False: compiled for XLA's
#: memory estimate only (a step there would take minutes on 2 cores).
CASES = (
    [("small", size, b, True) for size in ("64x128", "128x256", "256x512") for b in (1, 4, 8)]
    + [("small", "512x1024", 1, True), ("small", "512x1024", 4, True)]
    + [("small", "512x1024", 8, False)]
    + [("pano3d", "256x512", 4, True), ("pano3d", "512x1024", 1, True)]
    + [("pano3d", "512x1024", 4, False), ("pano3d", "512x1024", 8, False)]
)
QUICK = [("small", "64x128", 1, True), ("small", "64x128", 2, False)]
GIB = 2**30


def _hwm_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def _xla_bytes(compiled) -> int | None:
    m = compiled.memory_analysis()
    if m is None:
        return None
    return int(
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )


def one(preset: str, size: str, batch: int, repeats: int, budget_gib: float, run: bool) -> dict:
    """Measure one case in this process; the row."""
    import jax
    import jax.numpy as jnp

    from jpanocal import augment, neighbors, pipeline
    from jpanocal import calibrate as C
    from jpanocal.models.unet import create_model

    h, w = (int(x) for x in size.split("x"))
    if preset == "small":
        model, variables, _ = pipeline.load_model("synthetic-small")
    else:
        model = create_model(preset)
        variables = model.init(jax.random.key(0), jnp.zeros((1, 64, 128, 3)), train=False)
        params = dict(variables["params"])
        head = dict(params["pred"])
        head["bias"] = head["bias"] + 3.0  # depth ≈ 3 m
        params["pred"] = head
        variables = {**variables, "params": params}
    data = pipeline.DataConfig(synthetic="large", h=h, w=w, rooms=1, cameras=batch)
    pans = pipeline.load_panoramas(data, progress=False)
    cfg = C.CalibConfig(method="ours", optim=C.OptimConfig(batch_size=batch))
    step = C.make_step(model, cfg)
    state = C.init_state(variables, cfg)
    b = jax.tree_util.tree_map(jnp.asarray, C.make_batch(pans, list(range(batch)), batch))
    key = jax.random.key(0)
    row = {"preset": preset, "h": h, "w": w, "batch": batch, "conv": model.conv}

    t = time.perf_counter()
    prep = step.prepare.lower(state, b, key).compile()
    terms, pred, searches, leaves = prep(state, b, key)
    indices = neighbors.host_search(searches, step.ks)
    upd = step.update.lower(state, b, terms, pred, leaves, indices).compile()
    row["compile_s"] = time.perf_counter() - t
    est = [_xla_bytes(prep), _xla_bytes(upd)]
    row["xla_prepare_gib"] = est[0] / GIB if est[0] is not None else None
    row["xla_update_gib"] = est[1] / GIB if est[1] is not None else None
    # prepare's outputs (the pullback's residuals) live while update runs.
    peak = None if None in est else max(est[0], est[1])
    row["xla_peak_gib"] = peak / GIB if peak is not None else None
    row["measured"] = bool(run and (peak is None or peak <= budget_gib * GIB))
    if not row["measured"]:
        row["fits"] = peak is None or peak <= budget_gib * GIB
        row["rss_hwm_gib"] = _hwm_bytes() / GIB
        return row
    del terms, pred, searches, leaves, indices

    phases = {"prepare_s": [], "search_s": [], "update_s": [], "step_s": []}
    for i in range(repeats + 1):  # the first is a warm-up
        k = jax.random.key(i + 1)
        t0 = time.perf_counter()
        terms, pred, searches, leaves = prep(state, b, k)
        jax.block_until_ready((terms, pred, searches, leaves))
        t1 = time.perf_counter()
        indices = neighbors.host_search(searches, step.ks)
        t2 = time.perf_counter()
        state, m = upd(state, b, terms, pred, leaves, indices)
        jax.block_until_ready(m["loss"])
        t3 = time.perf_counter()
        if i:
            for name, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t3 - t0), strict=True):
                phases[name].append(dt)
        del terms, pred, searches, leaves, indices
    row.update({name: statistics.median(v) for name, v in phases.items()})
    row["finite"] = bool(m["finite"])
    row["coverage"] = float(m["coverage"])

    # The network alone and the warp alone, on the same batch.
    predict = C.make_predict(model)
    v = C.state_variables(state)
    aug_cfg = C.resolve(cfg).aug

    def synth(keys, images, depths):
        return jax.vmap(
            lambda k_, i_, d_: augment.synthesize(k_, i_, d_, sigma=aug_cfg.sigma, mode="soft")
        )(keys, images, depths)

    synth = jax.jit(synth)
    depths = predict(v, b["image"])
    keys = jax.random.split(key, batch)
    jax.block_until_ready(synth(keys, b["image"], depths))
    fwd, wrp = [], []
    for _ in range(max(3, repeats)):
        t0 = time.perf_counter()
        jax.block_until_ready(predict(v, b["image"]))
        t1 = time.perf_counter()
        jax.block_until_ready(synth(keys, b["image"], depths))
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        wrp.append(t2 - t1)
    row["network_forward_s"] = statistics.median(fwd)
    row["warp_s"] = statistics.median(wrp)
    row["fits"] = True
    row["rss_hwm_gib"] = _hwm_bytes() / GIB
    return row


def _child(case, args) -> dict:
    preset, size, batch, run = case
    out = Path(args.out) / f"case_{preset}_{size}_{batch}.json"
    cmd = [
        sys.executable,
        __file__,
        "--one",
        preset,
        size,
        str(batch),
        "--repeats",
        str(args.repeats),
        "--budget-gib",
        str(args.budget_gib),
        *([] if run else ["--estimate-only"]),
        "--out",
        str(out),
    ]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.case_timeout)
    wall = time.perf_counter() - t
    if proc.returncode == 0 and out.exists():
        row = json.loads(out.read_text())
    else:  # killed (memory) or failed: said as it is
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        h, w = size.split("x")
        row = {
            "preset": preset,
            "h": int(h),
            "w": int(w),
            "batch": batch,
            "fits": False,
            "error": f"exit {proc.returncode}: " + " | ".join(tail),
        }
    row["wall_s"] = wall
    return row


def _fmt(x, spec="{:.2f}"):
    return "–" if x is None else spec.format(x)


def markdown(rows: list[dict]) -> str:
    head = (
        "| preset | h×w | B | step [s] | per image [s] | prepare | search | update "
        "| network fwd (B) | warp (B) | compile [s] | XLA peak [GiB] | RSS HWM [GiB] |\n"
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for r in rows:
        hw = f"{r['h']}×{r['w']}"
        if not r.get("measured"):
            if r.get("error"):
                why = f"failed: {r['error']}"
            elif r.get("fits"):
                why = "not run (compiled for the estimate only)"
            else:
                why = f"does not fit: XLA estimate {_fmt(r.get('xla_peak_gib'))} GiB > budget"
            lines.append(
                f"| {r['preset']} | {hw} | {r['batch']} | {why} | | | | | | "
                f"| {_fmt(r.get('compile_s'), '{:.0f}')} | {_fmt(r.get('xla_peak_gib'))} "
                f"| {_fmt(r.get('rss_hwm_gib'))} |"
            )
            continue
        s = r["step_s"]
        pct = {
            k: f"{r[k]:.2f} ({100 * r[k] / s:.0f} %)" for k in ("prepare_s", "search_s", "update_s")
        }
        lines.append(
            f"| {r['preset']} | {hw} | {r['batch']} | {s:.2f} | {s / r['batch']:.2f} "
            f"| {pct['prepare_s']} | {pct['search_s']} | {pct['update_s']} "
            f"| {r['network_forward_s']:.2f} | {r['warp_s']:.2f} | {r['compile_s']:.0f} "
            f"| {_fmt(r['xla_peak_gib'])} | {r['rss_hwm_gib']:.2f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--one", nargs=3, metavar=("PRESET", "HxW", "B"), help=argparse.SUPPRESS)
    p.add_argument("--repeats", type=int, default=3, help="timed steps after the warm-up")
    p.add_argument(
        "--budget-gib",
        type=float,
        default=20.0,
        help="run only cases whose XLA memory estimate is below this (the machine has 24)",
    )
    p.add_argument("--estimate-only", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--case-timeout", type=float, default=1500.0, help="seconds per case")
    p.add_argument("--cases", nargs="+", default=None, help="PRESET:HxW:B, instead of the table")
    p.add_argument("--quick", action="store_true", help="two 64×128 cases, one repeat")
    p.add_argument("--out", default=str(E.RESULTS / "bench_scaling"))
    args = p.parse_args(argv)
    if args.one:
        preset, size, batch = args.one
        row = one(preset, size, int(batch), args.repeats, args.budget_gib, not args.estimate_only)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(row, indent=1))
        return 0
    if args.quick:
        args.repeats = 1
    cases = QUICK if args.quick else CASES
    if args.cases:
        cases = [(c.split(":")[0], c.split(":")[1], int(c.split(":")[2]), True) for c in args.cases]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import jax

    env = E.environment()
    print(
        f"device: {env['cpu']} ({jax.default_backend()}), jax {jax.__version__}; "
        f"{len(cases)} cases, one process each; budget {args.budget_gib} GiB"
    )
    rows = []
    from tqdm import tqdm

    for case in tqdm(cases, desc="cases"):
        row = _child(case, args)
        rows.append(row)
        print(
            json.dumps(
                {
                    k: row.get(k)
                    for k in (
                        "preset",
                        "h",
                        "w",
                        "batch",
                        "step_s",
                        "xla_peak_gib",
                        "rss_hwm_gib",
                        "fits",
                    )
                }
            ),
            flush=True,
        )
        E.write(out, "bench_scaling", {"rows": rows, "env": env}, rows)
    table = markdown(rows)
    (out / "bench_scaling.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("JPANOCAL_COMPILE_CACHE", "0")  # compile times as a first run
    sys.exit(main())
