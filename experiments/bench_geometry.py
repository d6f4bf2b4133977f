"""Median time per panorama of the geometry layer under jit, against the original's NumPy/SciPy.

Baselines (run in the same process, on the same inputs):

* stretch: the original's ``pano_stretch`` algorithm, SciPy ``map_coordinates``
  (order 1, ``mode='wrap'``) per channel, float64 (as the original feeds it);
* warp: the original's forward bilinear splat vectorised with ``np.add.at``, float32,
  including back-projection and projection.

Usage::

    flock /tmp/cpu.lock python experiments/bench_geometry.py [--quick] [--h 256 --w 512]

Prints a Markdown table (and appends nothing by itself; copy it into BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from _machine import cpu_model
from scipy.ndimage import map_coordinates

from jpanocal import augment, demo, stretch, warp


def median_time(fn, reps: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# --- the original's algorithms in NumPy/SciPy ---------------------------------------


def scipy_stretch(img: np.ndarray, k: float) -> np.ndarray:
    """HorizonNet ``pano_stretch`` with kx = ky = k: map_coordinates(mode='wrap') per channel."""
    h, w = img.shape[:2]
    u = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    v = ((np.arange(h) + 0.5) / h - 0.5) * np.pi
    u, v = np.meshgrid(u, v)
    u0 = np.arctan2(np.sin(u), np.cos(u))
    v0 = np.arctan(np.tan(v) * np.sin(u0) / np.sin(u) * k)
    refx = (u0 / (2 * np.pi) + 0.5) * w - 0.5
    refy = (v0 / np.pi + 0.5) * h - 0.5
    return np.stack(
        [
            map_coordinates(img[..., i], [refy, refx], order=1, mode="wrap")
            for i in range(img.shape[-1])
        ],
        axis=-1,
    )


def numpy_splat(img: np.ndarray, depth: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The original's ``render``: bilinear forward splat with depth weights, np.add.at."""
    h, w, c = img.shape
    r = np.arange(h, dtype=np.float32) + 0.5
    cc = np.arange(w, dtype=np.float32) + 0.5
    e = (np.pi / 2 - np.pi * r / h)[:, None]
    a = (np.pi - 2 * np.pi * cc / w)[None, :]
    rays = np.stack(
        [np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.broadcast_to(np.sin(e), (h, w))], -1
    )
    q = (depth[..., None] * rays).reshape(-1, 3) @ R.T + t
    el = np.arctan2(q[:, 2], np.linalg.norm(q[:, :2], axis=-1))
    az = np.arctan2(q[:, 1], q[:, 0])
    row = (np.pi / 2 - el) * h / np.pi - 0.5
    col = (np.pi - az) * w / (2 * np.pi) - 0.5
    col = np.where(col >= w - 0.5, col - w, col)
    r0, c0 = np.floor(row), np.floor(col)
    fr, fc = row - r0, col - c0
    wd = np.exp(-2.0 * depth.reshape(-1) / 20.0)
    vals = np.concatenate([img.reshape(-1, c) * wd[:, None], wd[:, None]], 1).astype(np.float32)
    acc = np.zeros((h * w, c + 1), np.float32)
    for dr, dc, wgt in (
        (0, 0, (1 - fr) * (1 - fc)),
        (0, 1, (1 - fr) * fc),
        (1, 0, fr * (1 - fc)),
        (1, 1, fr * fc),
    ):
        rr, c2 = (r0 + dr).astype(np.int64), (c0 + dc).astype(np.int64)
        ok = (rr >= 0) & (rr < h) & (c2 >= 0) & (c2 < w) & (wgt >= 1e-3)
        np.add.at(acc, rr[ok] * w + c2[ok], wgt[ok, None] * vals[ok])
    total = acc[:, -1:]
    out = np.where(total > 1e-3, acc[:, :-1] / np.maximum(total, 1e-8), 0.0)
    return out.reshape(h, w, c)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: 64x128, 3 repetitions")
    parser.add_argument("--h", type=int, default=256)
    parser.add_argument("--w", type=int, default=512)
    parser.add_argument("--reps", type=int, default=15)
    args = parser.parse_args()
    h, w, reps = (64, 128, 3) if args.quick else (args.h, args.w, args.reps)

    depth = demo.box_room_depth(h, w)
    image = demo.box_room_image(depth)
    k = 1.5625
    R = jnp.asarray(np.array([[0.8, -0.6, 0], [0.6, 0.8, 0], [0, 0, 1]]), jnp.float32)
    t = jnp.asarray([0.3, -0.2, 0.1], jnp.float32)
    key = jax.random.key(0)
    img_np, depth_np = np.asarray(image), np.asarray(depth)
    img64, depth64 = img_np.astype(np.float64), depth_np.astype(np.float64)
    R_np, t_np = np.asarray(R), np.asarray(t)

    s_img = jax.jit(stretch.stretch_image)
    s_dep = jax.jit(stretch.stretch_depth)
    w_soft = jax.jit(lambda i, d, R, t: warp.warp(i, d, R, t, mode="soft"))
    w_zbuf = jax.jit(lambda i, d, R, t: warp.warp(i, d, R, t, mode="zbuffer"))
    w_zb1 = jax.jit(lambda i, d, R, t: warp.warp(i, d, R, t, mode="zbuffer", footprint=1))
    synth = jax.jit(augment.synthesize)
    kk = jnp.float32(k)

    base_stretch_img = median_time(lambda: scipy_stretch(img64, k), reps)
    base_stretch_dep = median_time(lambda: scipy_stretch(depth64[..., None], k), reps)
    base_splat = median_time(lambda: numpy_splat(img_np, depth_np, R_np, t_np), reps)
    rows = [
        (
            "stretch_image",
            s_img,
            (image, kk),
            "SciPy map_coordinates (wrap), 3 channels",
            base_stretch_img,
        ),
        (
            "stretch_depth",
            s_dep,
            (depth, kk),
            "SciPy map_coordinates (wrap), 1 channel",
            base_stretch_dep,
        ),
        ("warp soft", w_soft, (image, depth, R, t), "NumPy splat (np.add.at)", base_splat),
        (
            "warp zbuffer (footprint 4)",
            w_zbuf,
            (image, depth, R, t),
            "NumPy splat (np.add.at)",
            base_splat,
        ),
        (
            "warp zbuffer (footprint 1)",
            w_zb1,
            (image, depth, R, t),
            "NumPy splat (np.add.at)",
            base_splat,
        ),
        ("augment.synthesize", synth, (key, image, depth), "NumPy splat (np.add.at)", base_splat),
    ]
    print(
        f"jax {jax.__version__}, backend {jax.default_backend()}, CPU: {cpu_model()}, "
        f"{os.cpu_count()} cores visible; shape {h}x{w}; median of {reps} after warm-up\n"
    )
    print(
        "| function | jax jit [ms] | first call incl. compile [s] | baseline | baseline [ms] | speed-up |"
    )
    print("| --- | ---: | ---: | --- | ---: | ---: |")
    for name, fn, fargs, base_name, base in rows:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*fargs))
        compile_s = time.perf_counter() - t0
        ours = median_time(lambda fn=fn, fargs=fargs: fn(*fargs), reps)
        print(
            f"| {name} | {ours * 1e3:.2f} | {compile_s:.2f} | {base_name} | {base * 1e3:.2f} "
            f"| {base / ours:.1f}x |"
        )


if __name__ == "__main__":
    main()
