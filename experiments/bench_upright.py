"""Seconds per image of the levelling (``jpanocal.upright.level``), against one prediction.

For each ``--sizes`` (the bundled model's BatchNorm statistics exist at 128×256 and
256×512), ``--cameras`` panoramas of the ``rotation`` domain (tilted cameras, so that the
half-turn check runs where the estimate fires) are levelled ``--repeats`` times each,
after a warm-up that compiles the prediction. The baseline, in the same process, is one
prediction of one panorama (``calibrate.network.cached_predict``, batch 1), the unit the
levelling is made of. The table gives per image the median seconds, the predictions
made (6, or 12 where the half-turn check ran), the ratio to one prediction, and the share
of the time outside the predictions (the normals, the cone means, the resampling).

``--previous`` also times, in the same process, the levelling as it ran before its
normals and source pixels were compiled (``upright._normals`` and ``upright._pixels``
replaced by the same functions called op by op), and gives the ratio.

    PYTHONPATH=. flock /tmp/cpu.lock python experiments/bench_upright.py
"""

from __future__ import annotations

import statistics
import sys
import time

import _common as E
import jax.numpy as jnp
import numpy as np

from jpanocal import equirect, normals, pipeline
from jpanocal import upright as U
from jpanocal.calibrate.network import cached_predict


def parse(argv):
    p = E.parser("bench_upright", __doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=["128x256", "256x512"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--previous",
        action="store_true",
        help="also time the op-by-op normals and projection (the version before), same process",
    )
    p.set_defaults(rooms=1, cameras=4)
    return p.parse_args(argv)


def bench(spec: str, h: int, w: int, args) -> dict:
    model, variables, _ = pipeline.load_model(spec, size=(h, w))
    fn = cached_predict(model)
    spent = {"predict": 0.0, "calls": 0}

    def predict(x):
        t = time.perf_counter()
        out = np.asarray(fn(variables, jnp.asarray(x, jnp.float32)[None]))[0]
        spent["predict"] += time.perf_counter() - t
        spent["calls"] += 1
        return out

    data = E.data_config(args, "rotation").replace(h=h, w=w)
    pans = pipeline.load_panoramas(data, progress=False)
    predict(pans[0].image)  # compile
    one = []
    for _ in range(5 * args.repeats):
        t = time.perf_counter()
        predict(pans[0].image)
        one.append(time.perf_counter() - t)

    def timed_levels():
        per, calls, host, fired = [], [], [], 0
        for p in pans:
            U.level(predict, p.image)  # warm: compiles the kernels at this size
            for r in range(args.repeats):
                spent.update(predict=0.0, calls=0)
                t = time.perf_counter()
                _, info = U.level(predict, p.image)
                total = time.perf_counter() - t
                per.append(total)
                host.append(1 - spent["predict"] / total)
                if r == 0:
                    calls.append(spent["calls"])
                    fired += info["fired"]
        return statistics.median(per), calls, statistics.median(host), fired

    t, calls, host, fired = timed_levels()
    t1 = statistics.median(one)
    row = {
        "size": f"{h}x{w}",
        "images": len(pans),
        "levelled": fired,
        "level_s": t,
        "predictions": f"{min(calls)}–{max(calls)}",
        "predict_s": t1,
        "ratio": t / t1,
        "host_share": host,
    }
    if args.previous:
        kernels = U._normals, U._pixels
        U._normals = lambda d: normals.grid_normals(equirect.backproject(d))
        U._pixels = lambda pts: equirect.project(pts, pts.shape[0], pts.shape[1])[:2]
        try:
            t0, _, host0, fired0 = timed_levels()
        finally:
            U._normals, U._pixels = kernels
        row |= {"previous_s": t0, "previous_host_share": host0, "speedup": t0 / t}
        row["previous_levelled"] = fired0
    return row


def main(argv=None) -> int:
    args = parse(argv)
    rows = []
    for size in args.sizes:
        h, w = (int(v) for v in size.split("x"))
        rows.append(bench(args.checkpoint, h, w, args))
        r = rows[-1]
        print(
            f"{r['size']}: level {r['level_s']:.3f} s an image ({r['predictions']} predictions, "
            f"{r['levelled']}/{r['images']} levelled), one prediction {r['predict_s'] * 1e3:.1f} ms, "
            f"ratio {r['ratio']:.1f}, outside the predictions {100 * r['host_share']:.0f} %",
            flush=True,
        )
        if "previous_s" in r:
            print(
                f"  previous (op by op): {r['previous_s']:.3f} s an image, outside the "
                f"predictions {100 * r['previous_host_share']:.0f} %; speedup {r['speedup']:.2f}x",
                flush=True,
            )
    E.write(
        args.out, "bench_upright", {"args": vars(args), "rows": rows, "env": E.environment()}, rows
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
