"""Write ``notebooks/01_panorama_geometry.ipynb`` (without outputs) with nbformat.

python experiments/make_notebook_01.py
"""

from __future__ import annotations

from pathlib import Path

import nbformat as nbf

CELLS = [
    (
        "md",
        """# 01 · Panorama geometry

The frame, stretching (the paper's Eq. 2–3) and forward-splat warping on an analytic box room.
Everything here is a pure function of one panorama; see `jpanocal/equirect.py`,
`jpanocal/stretch.py` and `jpanocal/warp.py` for the conventions
(Z up, row 0 = zenith, column w/2 looks along +X).""",
    ),
    (
        "code",
        """import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from jpanocal import demo, equirect, poses, stretch, warp

H, W = 128, 256
LO, HI = np.array([-2.0, -1.5, -1.2]), np.array([3.0, 2.5, 1.4])
depth = demo.box_room_depth(H, W, lo=tuple(LO), hi=tuple(HI))
image = demo.box_room_image(depth)
fig, axes = plt.subplots(1, 2, figsize=(12, 3))
axes[0].imshow(np.asarray(image)); axes[0].set_title("RGB")
im = axes[1].imshow(np.asarray(depth), cmap="turbo"); axes[1].set_title("depth [m]")
fig.colorbar(im, ax=axes[1])
for ax in axes: ax.axis("off")
plt.show()""",
    ),
    ("md", "## Back-projection: `B(D)` gives one 3D point per pixel"),
    (
        "code",
        """points = np.asarray(equirect.backproject(depth)).reshape(-1, 3)
colors = np.asarray(image).reshape(-1, 3)
sel = np.random.default_rng(0).choice(len(points), 6000, replace=False)
fig = plt.figure(figsize=(6, 5))
ax = fig.add_subplot(projection="3d")
ax.scatter(*points[sel].T, c=colors[sel], s=1)
ax.set_xlabel("x"); ax.set_ylabel("y"); ax.set_zlabel("z (up)")
ax.set_title("box room point cloud")
plt.show()
print("x range", points[:, 0].min().round(3), points[:, 0].max().round(3))""",
    ),
    (
        "md",
        """## Stretching by k = 0.64 and 1.5625

`stretch_depth(D, k)` is the depth of the same scene with x and y scaled by k. For the box
room that is the box `[k·lo_xy, lo_z] … [k·hi_xy, hi_z]`, which we can render exactly.""",
    ),
    (
        "code",
        """fig, axes = plt.subplots(2, 2, figsize=(12, 6))
for col, k in enumerate((0.64, 1.5625)):
    s_img = stretch.stretch_image(image, k)
    s_dep = stretch.stretch_depth(depth, k)
    exact = demo.box_room_depth(H, W, lo=tuple(LO * [k, k, 1]), hi=tuple(HI * [k, k, 1]))
    rel = np.abs(np.asarray(s_dep) - np.asarray(exact)) / np.asarray(exact)
    print(f"k={k}: median relative error vs the stretched box {np.median(rel[2:-2]):.2e}")
    axes[0, col].imshow(np.asarray(s_img)); axes[0, col].set_title(f"stretch_image, k={k}")
    axes[1, col].imshow(np.asarray(s_dep), cmap="turbo"); axes[1, col].set_title(f"stretch_depth, k={k}")
for ax in axes.ravel(): ax.axis("off")
plt.show()""",
    ),
    (
        "md",
        """## Warping to a new pose

`soft` is the original's bilinear splat (no occlusion test, holes black); `zbuffer` keeps the
nearest surface. Both render the range seen from the new viewpoint.""",
    ),
    (
        "code",
        """R = poses.rotation_from_ypr(0.6)
t = jnp.asarray([0.4, -0.3, 0.1])
fig, axes = plt.subplots(2, 2, figsize=(12, 6))
for col, mode in enumerate(("soft", "zbuffer")):
    res = warp.warp(image, depth, R, t, mode=mode)
    print(f"{mode}: coverage {float(res.mask.mean()):.3f}")
    axes[0, col].imshow(np.asarray(res.image)); axes[0, col].set_title(f"warp ({mode})")
    axes[1, col].imshow(np.asarray(res.depth), cmap="turbo"); axes[1, col].set_title(f"range from the new view ({mode})")
for ax in axes.ravel(): ax.axis("off")
plt.show()""",
    ),
]


def main() -> Path:
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = {
        "name": "python3",
        "display_name": "Python 3",
        "language": "python",
    }
    nb.cells = [
        nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src)
        for kind, src in CELLS
    ]
    path = Path(__file__).resolve().parents[1] / "notebooks" / "01_panorama_geometry.ipynb"
    nbf.write(nb, path)
    return path


if __name__ == "__main__":
    print("wrote", main())
