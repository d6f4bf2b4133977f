"""Write notebooks/03_synthetic_world.ipynb (without outputs). Run: python experiments/make_notebook_03.py"""

from __future__ import annotations

import _notebook
from nbformat.v4 import new_code_cell, new_markdown_cell

CELLS = [
    new_markdown_cell(
        "# 03 · The synthetic panoramic world\n\n"
        "The paper's datasets (Stanford2D3D, OmniScenes, Matterport3D) cannot be downloaded here, so "
        "`jpanocal.data.synthetic` ray casts procedural rooms in JAX: box rooms with furniture, doors, "
        "windows and open doorways, procedural textures, Lambertian shading with shadows. Every pixel "
        "has exact Euclidean ground-truth depth.\n\n"
        "This notebook shows one room per domain (the source domain, the paper's ten target "
        "domains and a robot-height camera domain) and the distribution of mean log depth per "
        "domain."
    ),
    new_code_cell(
        "import os\n"
        "from pathlib import Path\n\n"
        "import jax\n"
        "import matplotlib.pyplot as plt\n"
        "import numpy as np\n\n"
        "from jpanocal.data import synthetic as S\n\n"
        "OUT = Path(os.environ.get('JPANOCAL_NB_OUT', '.'))\n"
        "OUT.mkdir(parents=True, exist_ok=True)\n"
        "H, W = 64, 128  # small for a quick run; render() works at any size\n"
        "print(S.DOMAINS)"
    ),
    new_markdown_cell(
        "## Gallery: one room per domain\n\n"
        "Photometric domains render source-domain rooms and then apply the shift of "
        "`jpanocal.shifts` (low light ×0.75, white balance diag(0.7, 0.9, 0.8), gamma `I**1.5`, "
        "speckle/Gaussian/salt-and-pepper noise via scikit-image). Geometric domains change the room: "
        "The source rooms have Matterport-like variety (footprints 2.5–12 m, ceilings 2.3–4.5 m, "
        "cameras at 1.0–1.7 m). "
        "Geometric domains change the room: "
        "`dataset` (other textures and furniture), `large` (concourses, auditoriums, lobbies with "
        "16–40 m footprints), `small` "
        "(WC, pantry, storage, copy room), `rotation` (yaw U(−π, π), pitch and roll U(−π/8, π/8)), "
        "`low_camera` (source rooms seen from 0.4–0.7 m, a robot's camera)."
    ),
    new_code_cell(
        "fig, axes = plt.subplots(len(S.DOMAINS), 2, figsize=(9, 1.9 * len(S.DOMAINS)))\n"
        "for row, domain in zip(axes, S.DOMAINS):\n"
        "    (pano,) = S.make_panoramas(domain, n_rooms=1, cameras_per_room=1, h=H, w=W, seed=3)\n"
        "    row[0].imshow(pano.image)\n"
        "    row[0].set_title(f'{domain}: {pano.room}', fontsize=8)\n"
        "    im = row[1].imshow(pano.depth, cmap='turbo')\n"
        "    row[1].set_title(f'depth, mean {pano.depth.mean():.2f} m', fontsize=8)\n"
        "    fig.colorbar(im, ax=row[1], fraction=0.025)\n"
        "    for ax in row:\n"
        "        ax.axis('off')\n"
        "fig.tight_layout()\n"
        "fig.savefig(OUT / 'synthetic_gallery.png', dpi=80)\n"
        "plt.show()"
    ),
    new_markdown_cell(
        "## Mean log depth per domain\n\n"
        "The mean log depth of a panorama, `mean(ln D)`, is what the stretch loss's trigger looks at; "
        "the dotted lines are the original's thresholds 0.1 and 0.9. "
        "Photometric domains share the source geometry, so only the geometric domains are drawn. "
        "Each bar counts cameras of 30 sampled rooms (2 cameras each), at 16×32."
    ),
    new_code_cell(
        "GEOMETRIC = ('source', *S.GEOMETRIC_DOMAINS)\n"
        "means = {}\n"
        "for domain in GEOMETRIC:\n"
        "    vals = []\n"
        "    for i in range(30):\n"
        "        spec = S.sample_room(jax.random.key(100 + i), domain, n_cameras=2)\n"
        "        vals += [float(np.mean(np.log(S.render_depth_jit(spec, c, h=16, w=32)))) for c in range(2)]\n"
        "    means[domain] = np.asarray(vals)\n"
        "fig, ax = plt.subplots(figsize=(8, 3.5))\n"
        "bins = np.linspace(-1, 3, 81)\n"
        "for domain, vals in means.items():\n"
        "    ax.hist(vals, bins=bins, alpha=0.6, label=domain)\n"
        "ax.axvline(0.1, color='k', ls=':', lw=1)\n"
        "ax.axvline(0.9, color='k', ls=':', lw=1)\n"
        "ax.set_xlabel('mean ln D of a panorama [ln m]')\n"
        "ax.set_ylabel('cameras')\n"
        "ax.legend()\n"
        "fig.tight_layout()\n"
        "fig.savefig(OUT / 'mean_depth_hist.png', dpi=80)\n"
        "plt.show()\n"
        "for domain, vals in means.items():\n"
        "    lo, hi = S.LOG_DEPTH_RANGE[domain]\n"
        "    inside = np.mean((vals > lo) & (vals < hi))\n"
        "    print(f'{domain:10s} mean ln D {vals.min():.2f} to {vals.max():.2f}, band ({lo}, {hi}): {inside:.0%} inside')"
    ),
]


if __name__ == "__main__":
    _notebook.write(CELLS, "03_synthetic_world.ipynb")
