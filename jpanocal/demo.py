"""A self-contained geometry demo: an analytic box room, its points and its depth."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jpanocal import equirect, poses, stretch, warp


def box_room_depth(h: int, w: int, *, lo=(-2.0, -1.5, -1.2), hi=(3.0, 2.5, 1.4)) -> jnp.ndarray:
    """Exact depth ``(h, w)`` of the box ``[lo, hi]`` seen from the origin (ray–slab exit)."""
    d = equirect.ray_directions(h, w)
    lo = jnp.asarray(lo, jnp.float32).reshape(1, 1, 3)
    hi = jnp.asarray(hi, jnp.float32).reshape(1, 1, 3)
    safe = jnp.where(d == 0, 1.0, d)
    t = jnp.where(d > 0, hi / safe, jnp.where(d < 0, lo / safe, jnp.inf))
    return t.min(axis=-1)


def box_room_image(depth: jnp.ndarray) -> jnp.ndarray:
    """A shaded, checker-textured RGB ``(h, w, 3)`` for the box-room depth."""
    h, w = depth.shape
    pts = np.asarray(equirect.backproject(depth))
    checks = (np.floor(pts * 2.0).sum(-1) % 2).astype(np.float32)
    shade = 1.0 / (1.0 + 0.15 * np.asarray(depth))
    base = np.stack([0.55 + 0.3 * checks, 0.45 + 0.2 * checks, 0.35 + 0.1 * checks], -1)
    return jnp.asarray(np.clip(base * shade[..., None] * 1.3, 0, 1), jnp.float32)


def geometry_demo(out: Path, *, h: int = 128, w: int = 256) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    depth = box_room_depth(h, w)
    image = box_room_image(depth)
    panels = [("RGB", np.asarray(image)), ("depth [m]", np.asarray(depth))]
    panels.append(("stretch k=1.5625", np.asarray(stretch.stretch_image(image, 1.5625))))
    R = poses.rotation_from_ypr(0.6)
    res = warp.warp(image, depth, R, jnp.asarray([0.4, -0.3, 0.1]), mode="zbuffer")
    panels.append(("warp (zbuffer)", np.asarray(res.image)))
    fig, axes = plt.subplots(len(panels), 1, figsize=(6, 3 * len(panels)))
    for ax, (title, img) in zip(np.atleast_1d(axes), panels, strict=True):
        ax.imshow(img, cmap="turbo" if img.ndim == 2 else None)
        ax.set_title(title)
        ax.axis("off")
    fig.tight_layout()
    path = out / "geometry_demo.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
