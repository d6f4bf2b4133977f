# ruff: noqa: B023  (the timing closures are called before the loop variables change)
"""Benchmark exact kNN and the geometric losses' value_and_grad (issue 3, Performance).

    python experiments/bench_neighbors.py [--quick] [--loss-only] [--pieces]

Compares, in one process, jpanocal blockwise / kdtree (with each tree back end: pykdtree
and SciPy, forced through $JPANOCAL_KDTREE), torch blockwise (addmm + min, 2 threads),
SciPy cKDTree and pykdtree at n = m ∈ {16k, 65k, 131k}, k ∈ {1, 15}; reports medians,
G pairs/s and the ratio to this CPU's float32 matmul ceiling (pairs/s of a 5-wide
distance matmul if it ran at the measured GEMM FLOP rate: 10 flops per pair).
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform

import jax
import jax.numpy as jnp
import numpy as np
from _machine import median_seconds


def _cpu():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


class _kdtree:
    """``with _kdtree("scipy"):`` forces the kd-tree back end (None: leave it)."""

    def __init__(self, backend):
        self.backend = backend

    def __enter__(self):
        self.old = os.environ.get("JPANOCAL_KDTREE")
        if self.backend:
            os.environ["JPANOCAL_KDTREE"] = self.backend

    def __exit__(self, *exc):
        if self.old is None:
            os.environ.pop("JPANOCAL_KDTREE", None)
        else:
            os.environ["JPANOCAL_KDTREE"] = self.old


def _median(fn, reps):
    return median_seconds(fn, reps, warmup=1)  # the warm-up call compiles


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--loss-only", action="store_true", help="only the value_and_grad timing")
    ap.add_argument(
        "--pieces", action="store_true", help="only the non-search pieces of the loss (see _pieces)"
    )
    args = ap.parse_args()
    if args.pieces:
        return _pieces(quick=args.quick)
    import torch
    from scipy.spatial import cKDTree

    from jpanocal import demo, equirect, losses, neighbors, poses

    KDTree = neighbors._pykdtree()  # loaded as the library loads it (its OpenMP policy)

    torch.set_num_threads(2)
    sizes = [] if args.loss_only else [4096] if args.quick else [16384, 65536, 131072]
    ks = [1, 15]
    reps = 1 if args.quick else 3
    reps_loss = 1 if args.quick else 7
    rng = np.random.default_rng(0)

    a = jnp.asarray(rng.normal(size=(2048, 2048)), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    t = _median(lambda: mm(a).block_until_ready(), 5)
    gflops = 2 * 2048**3 / t / 1e9
    ceiling = gflops * 1e9 / 10  # pairs/s

    print(
        f"device: {jax.devices()[0].device_kind} / {_cpu()}; jax {jax.__version__}; torch {torch.__version__}"
    )
    print(
        f"float32 GEMM 2048²: {gflops:.1f} GFLOP/s → distance-matmul ceiling {ceiling / 1e9:.1f} G pairs/s\n"
    )
    print("| n = m | k | method | median s | G pairs/s | / ceiling | vs torch blockwise |")
    print("| ---: | ---: | --- | ---: | ---: | ---: | ---: |")
    for n in sizes:
        q = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
        r = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
        qj, rj = jnp.asarray(q), jnp.asarray(r)
        for k in ks:
            res = {}
            for meth, backend in (("blockwise", None), ("kdtree", "pykdtree"), ("kdtree", "scipy")):
                f = jax.jit(lambda q, r, meth=meth, k=k: neighbors.knn(q, r, k, method=meth))
                with _kdtree(backend):
                    res[f"jpanocal {meth}" + (f" ({backend})" if backend else "")] = _median(
                        lambda f=f: jax.block_until_ready(f(qj, rj)), reps
                    )
            tq, trr = torch.from_numpy(q), torch.from_numpy(r)

            def torch_bw(k=k):
                r_sq = (trr * trr).sum(1)
                out = []
                for i in range(0, n, 4096):
                    qb = tq[i : i + 4096]
                    d = torch.addmm(r_sq[None, :], qb, trr.T, alpha=-2.0)
                    out.append(d.min(1).indices if k == 1 else d.topk(k, 1, largest=False).indices)
                return torch.cat(out)

            if n <= 65536 or args.quick:
                res["torch blockwise"] = _median(torch_bw, 1 if n > 16384 else reps)
            res["scipy cKDTree"] = _median(lambda k=k: cKDTree(r).query(q, k=k, workers=-1), reps)
            r64, q64 = r.astype(np.float64), q.astype(np.float64)
            res["pykdtree (float64)"] = _median(lambda k=k: KDTree(r64).query(q64, k=k), reps)
            base = res.get("torch blockwise")
            for name, s in res.items():
                pairs = n * n / s
                ratio = f"{base / s:.1f}×" if base else "—"
                print(
                    f"| {n} | {k} | {name} | {s:.3f} | {pairs / 1e9:.2f} | {pairs / ceiling:.2f} | {ratio} |",
                    flush=True,
                )

    h, w = (64, 128) if args.quick else (256, 512)
    depth = demo.box_room_depth(h, w)
    src = equirect.backproject(depth).reshape(-1, 3)
    R = poses.rotation_from_ypr(0.3)
    t0 = jnp.asarray([0.2, -0.1, 0.05])
    tgt = src @ R.T + t0 + 0.01 * jnp.asarray(rng.normal(size=src.shape), jnp.float32)
    mask = jnp.ones(src.shape[0], bool)

    def total(s, q, m):
        return losses.chamfer_loss(s, R, t0, q, m) + losses.normal_loss(s, R, t0, q, m)

    def combined(s, q, m):
        c, nl = losses.chamfer_and_normal_loss(s, R, t0, q, m)
        return c + nl

    # The floor of any exact kdtree implementation: the two k=15 searches alone
    # (the source cloud's own neighbours for its normals, and source → target), with
    # the library's tree settings, on float64 copies, no JAX around them.
    moved = np.asarray(poses.transform(src, R, t0), np.float64)
    tgt64 = np.asarray(tgt, np.float64)

    def searches():
        for ref in (moved, tgt64):
            cKDTree(
                ref, leafsize=neighbors._LEAFSIZE, balanced_tree=False, compact_nodes=False
            ).query(moved, k=15, workers=-1)

    def searches_pyk():
        for ref in (moved, tgt64):
            KDTree(ref, leafsize=neighbors._LEAFSIZE).query(moved, k=15, sqr_dists=True)

    print(f"\nvalue_and_grad(Chamfer + normal), one {h}×{w} pair ({h * w} points), method auto:")
    print(
        "| tree | the two k=15 searches alone | 3 searches (separate losses) | 2 searches (chamfer_and_normal_loss) |"
    )
    print("| --- | ---: | ---: | ---: |")
    vgs = [jax.jit(jax.value_and_grad(fn)) for fn in (total, combined)]
    for backend, floor_fn in (("pykdtree", searches_pyk), ("scipy", searches)):
        with _kdtree(backend):
            floor = _median(floor_fn, reps_loss)
            t3, t2 = (
                _median(lambda vg=vg: jax.block_until_ready(vg(src, tgt, mask)), reps_loss)
                for vg in vgs
            )
        print(f"| {backend} | {floor:.3f} s | {t3:.3f} s | {t2:.3f} s |", flush=True)
    print(f"(medians of {reps_loss}; method auto = kdtree on this CPU)")


def _pieces(quick: bool = False):
    """The loss's XLA work without its searches: indices computed once, then fixed.

    Only calls that exist with the same signatures since commit 04a8796, so the same
    command run against an older ``jpanocal/`` gives the "before" column.
    """
    from jpanocal import demo, equirect, losses, neighbors, normals, poses

    h, w = (64, 128) if quick else (256, 512)
    reps = 3 if quick else 15
    rng = np.random.default_rng(0)
    src = equirect.backproject(demo.box_room_depth(h, w)).reshape(-1, 3)
    R, t0 = poses.rotation_from_ypr(0.3), jnp.asarray([0.2, -0.1, 0.05])
    tgt = src @ R.T + t0 + 0.01 * jnp.asarray(rng.normal(size=src.shape), jnp.float32)
    moved = poses.transform(src, R, t0)
    ok = jnp.ones(src.shape[0], bool)
    searches = jax.jit(
        lambda m, t: neighbors.knn_indices_many([(m, m, None, 15), (m, t, None, 15)])
    )
    self_idx, idx = searches(moved, tgt)
    a = jnp.asarray(rng.normal(size=(src.shape[0], 3, 3)), jnp.float32)
    cov = a @ jnp.swapaxes(a, 1, 2)
    real = neighbors.knn_indices_many
    neighbors.knn_indices_many = lambda s, **kw: (self_idx, idx)  # the searches, fixed
    try:

        def loss(s, q, m):
            c, n = losses.chamfer_and_normal_loss(s, R, t0, q, m)
            return c + n

        cases = [
            (
                "PCA normals, forward",
                lambda p: normals._normals_from_neighbors(p, self_idx, ok),
                (moved,),
            ),
            (
                "eigenvector of 3×3 covariances, value_and_grad",
                jax.value_and_grad(lambda c: normals.smallest_eigenvector(c).sum()),
                (cov,),
            ),
            ("chamfer_and_normal_loss without searches, forward", loss, (src, tgt, ok)),
            (
                "chamfer_and_normal_loss without searches, value_and_grad",
                jax.value_and_grad(loss, argnums=(0, 1)),
                (src, tgt, ok),
            ),
        ]
        print(f"jax {jax.__version__}, {_cpu()}; {h * w} points, k = 15, median of {reps}")
        print("| piece | ms |\n|---|---:|")
        for name, fn, args_ in cases:
            f = jax.jit(fn)
            s = _median(lambda f=f, a_=args_: jax.block_until_ready(f(*a_)), reps)
            print(f"| {name} | {s * 1e3:.1f} |", flush=True)
    finally:
        neighbors.knn_indices_many = real


if __name__ == "__main__":
    main()
