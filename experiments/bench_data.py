"""Data benchmarks: synthetic render time per panorama, loader throughput, z-buffer depth.

    flock /tmp/cpu.lock python experiments/bench_data.py [--quick]

Prints a Markdown table (median over repeats after a warm-up; compile time apart).
Baselines, run in the same process: the 1-ray-per-pixel render for the 4-ray one;
plain PIL decoding of the same files for the Stanford loader; the original code's
sort-then-overwrite projection for ``depth_from_pointcloud``.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import jax
import numpy as np
from _machine import cpu_model, median_seconds


def bench_render(rows, quick: bool):
    from jpanocal.data import synthetic as S

    spec = S.sample_room(jax.random.key(0), "source", n_cameras=4)
    repeats = 3 if quick else 7
    sizes = [(128, 256)] if quick else [(128, 256), (256, 512)]
    for h, w in sizes:
        base = None
        for samples in (1, 4):
            t = time.perf_counter()
            jax.block_until_ready(S.render_jit(spec, 0, h=h, w=w, samples=samples))
            compile_s = time.perf_counter() - t
            run = median_seconds(
                lambda s=samples, h=h, w=w: jax.block_until_ready(
                    S.render_jit(spec, 1, h=h, w=w, samples=s)
                ),
                repeats,
            )
            base = base or run
            rows.append(
                (
                    f"render, {samples} ray/px",
                    f"{h}×{w}",
                    f"{run * 1e3:.0f} ms",
                    f"{compile_s:.1f} s",
                    f"{run / base:.2f}",
                )
            )
        t = time.perf_counter()
        jax.block_until_ready(S.render_depth_jit(spec, 0, h=h, w=w))
        compile_s = time.perf_counter() - t
        run = median_seconds(
            lambda h=h, w=w: jax.block_until_ready(S.render_depth_jit(spec, 1, h=h, w=w)), repeats
        )
        rows.append(
            (
                "render_depth",
                f"{h}×{w}",
                f"{run * 1e3:.0f} ms",
                f"{compile_s:.1f} s",
                f"{run / base:.2f}",
            )
        )
    n_rooms = 2 if quick else 4
    t = time.perf_counter()
    S.make_panoramas("source", n_rooms=n_rooms, cameras_per_room=2, h=128, w=256, seed=1)
    per = (time.perf_counter() - t) / (2 * n_rooms)
    rows.append(
        (
            "make_panoramas source (sample+render)",
            "128×256",
            f"{per * 1e3:.0f} ms/pano",
            "(warm)",
            "",
        )
    )


def bench_loader(rows, quick: bool):
    from PIL import Image

    from jpanocal.data import synthetic as S
    from jpanocal.data.stanford import StanfordDataset

    h, w = (128, 256) if quick else (256, 512)
    n_rooms = 2 if quick else 4
    with tempfile.TemporaryDirectory() as tmp:
        paths = S.make_dataset(
            tmp, "source", n_rooms=n_rooms, cameras_per_room=4, h=h, w=w, seed=0, samples=1
        )
        n = len(paths)

        def pil_only():
            for p in paths:
                np.asarray(Image.open(p).convert("RGB"))
                np.asarray(
                    Image.open(str(p).replace("/rgb/", "/depth/").replace("_rgb.png", "_depth.png"))
                )

        def loader(oh, ow):
            for _ in StanfordDataset(tmp, oh, ow):
                pass

        pil_only()
        base = median_seconds(pil_only, 3)
        rows.append(
            ("PIL decode rgb+depth (baseline)", f"{h}×{w}", f"{n / base:.0f} pano/s", "", "1.00")
        )
        for oh, ow in [(h, w), (h // 2, w // 2)]:
            run = median_seconds(lambda a=oh, b=ow: loader(a, b), 3)
            rows.append(
                (
                    f"StanfordDataset → {oh}×{ow}",
                    f"{h}×{w}",
                    f"{n / run:.0f} pano/s",
                    "",
                    f"{run / base:.2f}",
                )
            )


def _original_style_depth(points, h, w):
    # The original's make_depth: far points first, later writes overwrite earlier ones.
    rng = np.linalg.norm(points, axis=-1)
    order = np.argsort(rng)[::-1]
    p, r = points[order], rng[order]
    theta = np.arctan2(np.linalg.norm(p[:, :2], axis=-1), p[:, 2])
    phi = np.arctan2(p[:, 1], p[:, 0]) + np.pi
    col = ((1 - phi / (2 * np.pi)) * (w - 1)).astype(np.int64)
    row = (theta / np.pi * (h - 1)).astype(np.int64)
    out = np.zeros((h, w))
    out[row, col] = r
    return out


def _lexsort_depth(points, h, w):
    # depth_from_pointcloud before 2026-12-18 (the previous version, for the ratio): the
    # same projection, the winner of each pixel chosen by a three-key lexsort.
    cam = np.asarray(points, np.float64)
    rng = np.linalg.norm(cam, axis=-1)
    keep = np.isfinite(rng) & (rng > 1e-6)
    cam, rng, order = cam[keep], rng[keep], np.nonzero(keep)[0]
    elev = np.arctan2(cam[:, 2], np.linalg.norm(cam[:, :2], axis=-1))
    azim = np.arctan2(cam[:, 1], cam[:, 0])
    r = np.clip(np.rint((np.pi / 2 - elev) * h / np.pi - 0.5), 0, h - 1).astype(np.int64)
    c = np.mod(np.rint((np.pi - azim) * w / (2 * np.pi) - 0.5), w).astype(np.int64)
    pix = r * w + c
    srt = np.lexsort((order, rng, pix))
    pix_s = pix[srt]
    first = np.ones(len(pix_s), bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    depth = np.zeros(h * w, np.float64)
    depth[pix_s[first]] = rng[srt][first]
    return depth.reshape(h, w).astype(np.float32)


def bench_pointcloud(rows, quick: bool):
    from jpanocal.data.omniscenes import depth_from_pointcloud

    n = 200_000 if quick else 1_000_000
    pts = np.random.default_rng(0).uniform(-3, 3, (n, 3))
    h, w = 256, 512
    base = median_seconds(lambda: _original_style_depth(pts, h, w), 9)
    rows.append(
        (
            f"original-style make_depth, {n:,} pts (baseline)",
            f"{h}×{w}",
            f"{base * 1e3:.0f} ms",
            "",
            "1.00",
        )
    )
    run = median_seconds(lambda: depth_from_pointcloud(pts, np.eye(3), np.zeros(3), h, w), 9)
    prev = median_seconds(lambda: _lexsort_depth(pts, h, w), 9)
    same = np.array_equal(
        depth_from_pointcloud(pts, np.eye(3), np.zeros(3), h, w), _lexsort_depth(pts, h, w)
    )
    rows.append(
        (
            f"depth_from_pointcloud, {n:,} pts",
            f"{h}×{w}",
            f"{run * 1e3:.0f} ms",
            "",
            f"{run / base:.2f}",
        )
    )
    rows.append(
        (
            f"the previous version (lexsort), {n:,} pts; the same depth: {same}",
            f"{h}×{w}",
            f"{prev * 1e3:.0f} ms",
            "",
            f"{prev / base:.2f} (new/previous {run / prev:.2f})",
        )
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parts = {"render": bench_render, "loader": bench_loader, "pointcloud": bench_pointcloud}
    parser.add_argument(
        "--parts", nargs="+", choices=list(parts), default=list(parts), help="which benchmarks"
    )
    args = parser.parse_args()
    rows: list[tuple[str, ...]] = []
    for name in args.parts:
        parts[name](rows, args.quick)
    print(
        f"device: {jax.devices()[0].platform} ({cpu_model()}), jax {jax.__version__}, {jax.device_count()} device(s)"
    )
    print()
    print("| what | size | median | compile | ratio vs baseline |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
