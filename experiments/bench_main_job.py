"""The main job's wall time, cold and warm (issue 19): what a user waits for.

Runs README command 1's job, ``jpanocal calibrate --out DIR`` on its defaults, in fresh
processes, one after the other:

* ``before``: the step as one program with the kd-tree callback inside
  (``JPANOCAL_SPLIT_STEP=0``), no persistent cache, ``--conv default`` (the state before
  issue 19, the baseline);
* ``cold``: today's defaults (split step, ``conv="auto"``) with an empty compilation
  cache folder;
* ``warm``: the same again, the folder now filled by ``cold``;
* ``conv default``: the same with XLA's convolutions, twice (the cache holds programs
  per implementation, so the first of the two is cold for them), to separate the changes.

For each: the process's wall time, the first step (compile + run), the median of the
later steps (``summary.json``'s ``timings``) and their ratio, which issue 19's targets
bound (≤ 10 cold, ≤ 2 warm), and the MAE before/after (the split and fused steps agree
to float32 rounding, which Adam's first, sign-like step can amplify). The oneDNN
extension is built once per machine (``~/.cache/jpanocal/onednn``), before the runs.

    python experiments/bench_main_job.py [--quick] [--out DIR]

``--quick`` runs one room for 2 steps (a smoke test, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import cpu_model

RUNS = (
    ("before (one program, no cache, conv default)", {"JPANOCAL_SPLIT_STEP": "0"}, "nocache"),
    ("cold (split, empty cache, conv auto)", {}, "cache"),
    ("warm (split, cache, conv auto)", {}, "cache"),
    # The cache holds programs per convolution implementation: the first --conv default
    # run is cold for XLA's convolutions, the second warm.
    ("cold for conv default (split, cache of oneDNN programs)", {}, "cache-default"),
    ("warm (split, cache, conv default)", {}, "cache-default"),
)


def _run(label, env_extra, mode, cache, out, quick):
    env = {**os.environ, **env_extra, "JPANOCAL_COMPILE_CACHE": str(cache)}
    cmd = [sys.executable, "-m", "jpanocal.cli"]
    if mode == "nocache":
        cmd.append("--no-compile-cache")
    cmd += ["calibrate", "--out", str(out)]
    if mode in ("nocache", "cache-default"):
        cmd += ["--conv", "default"]
    if quick:
        cmd += ["--rooms", "1", "--steps", "2"]
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{label}: exit {proc.returncode}\n{proc.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    tm = s["timings"]
    first = tm["first_step_s (compile + run)"]
    steady = tm["step_s_median"]
    return {
        "run": label,
        "wall_s": wall,
        "first_step_s": first,
        "step_s": steady,
        "first_over_step": first / steady if steady else float("nan"),
        "conv": s["conv"],
        "mae_before": s["metrics"]["before"]["mae"],
        "mae_after": s["metrics"]["after"]["mae"],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="experiments/bench_main_job.py", description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "main_job")
    args = p.parse_args(argv)
    # Build the oneDNN extension first (once per machine), so no run pays it.
    subprocess.run(
        [sys.executable, "-c", "from jpanocal.models import onednn; print(onednn.status())"],
        check=False,
    )
    rows = []
    with tempfile.TemporaryDirectory(prefix="jpanocal-xla-") as tmp:
        cache = Path(tmp) / "xla"
        for i, (label, env_extra, mode) in enumerate(RUNS):
            r = _run(label, env_extra, mode, cache, Path(tmp) / f"run{i}", args.quick)
            rows.append(r)
            print(json.dumps(r), flush=True)
    import jax

    env = {"jax": jax.__version__, "cpu": cpu_model(), "cores": os.cpu_count()}
    print(f"\n{env}")
    print("\n| run | conv | wall [s] | first step [s] | later steps, median [s] | ratio | MAE |")
    print("|---|---|---:|---:|---:|---:|---|")
    for r in rows:
        print(
            f"| {r['run']} | {r['conv']} | {r['wall_s']:.1f} | {r['first_step_s']:.1f} | "
            f"{r['step_s']:.2f} | {r['first_over_step']:.1f} | "
            f"{r['mae_before']:.4f} → {r['mae_after']:.4f} |"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_main_job.json").write_text(
        json.dumps({"environment": env, "rows": rows}, indent=1)
    )
    print(f"wrote {args.out}/bench_main_job.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
