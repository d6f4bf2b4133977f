"""Write notebooks/02_losses.ipynb (no outputs): python experiments/make_notebook_02.py"""

from pathlib import Path

import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# 02 · Nearest neighbours, normals and the geometric losses\n\n"
        "A box-room panorama, its view from a moved camera (`jpanocal.warp`, z-buffer), the "
        "nearest-neighbour matches between the two clouds, PCA normals, and the per-point "
        "Chamfer and point-to-plane residuals (paper §3.1, Eq. 3–4)."
    ),
    nbf.v4.new_code_cell(
        "import jax, jax.numpy as jnp, numpy as np\n"
        "import matplotlib\nmatplotlib.use('Agg')\nimport matplotlib.pyplot as plt\n"
        "from jpanocal import demo, equirect, losses, neighbors, normals, poses, warp\n"
        "h, w = 64, 128\n"
        "depth = demo.box_room_depth(h, w)\nimage = demo.box_room_image(depth)\n"
        "R = poses.rotation_from_ypr(0.3)\nt = jnp.asarray([0.3, -0.2, 0.05])\n"
        "view = warp.warp(image, depth, R, t, mode='zbuffer')\n"
        "src = equirect.backproject(depth).reshape(-1, 3)\n"
        "tgt = equirect.backproject(view.depth).reshape(-1, 3)\n"
        "tgt_mask = view.mask.reshape(-1)\n"
        "print('source points', src.shape, 'target points', int(tgt_mask.sum()))"
    ),
    nbf.v4.new_code_cell(
        "moved = poses.transform(src, R, t)\n"
        "d, idx = neighbors.knn(moved, tgt, 1, ref_mask=tgt_mask)\n"
        "nrm = normals.estimate_normals(moved, k=15)\n"
        "ch, ch_mask = losses.chamfer_terms(src, R, t, tgt, tgt_mask)\n"
        "pl, pl_mask = losses.normal_terms(src, R, t, tgt, tgt_mask)\n"
        "pl_point = jnp.sum(pl, 1) / jnp.maximum(pl_mask.sum(1), 1)\n"
        "print('Chamfer loss', float(losses.chamfer_loss(src, R, t, tgt, tgt_mask)))\n"
        "print('normal loss', float(losses.normal_loss(src, R, t, tgt, tgt_mask)))"
    ),
    nbf.v4.new_code_cell(
        "fig, ax = plt.subplots(3, 2, figsize=(11, 8))\n"
        "ax[0, 0].imshow(np.asarray(image)); ax[0, 0].set_title('source panorama')\n"
        "ax[0, 1].imshow(np.asarray(view.image)); ax[0, 1].set_title('warped view (z-buffer)')\n"
        "r, c = np.mgrid[0:h, 0:w]\n"
        "tr, tc, _ = equirect.project(tgt[jnp.maximum(idx[:, 0], 0)], h, w)\n"
        "sel = np.arange(0, h * w, 97)\n"
        "ax[1, 0].imshow(np.asarray(view.image))\n"
        "mr, mc, _ = equirect.project(moved, h, w)\n"
        "ax[1, 0].plot(np.stack([np.asarray(mc)[sel], np.asarray(tc)[sel]]), np.stack([np.asarray(mr)[sel], np.asarray(tr)[sel]]), 'c-', lw=0.8)\n"
        "ax[1, 0].set_title('NN matches (moved source → target), every 97th')\n"
        "ax[1, 1].imshow(np.asarray(nrm).reshape(h, w, 3) * 0.5 + 0.5); ax[1, 1].set_title('PCA normals (k=15)')\n"
        "im = ax[2, 0].imshow(np.where(np.asarray(ch_mask), np.asarray(ch), np.nan).reshape(h, w), cmap='magma'); fig.colorbar(im, ax=ax[2, 0])\n"
        "ax[2, 0].set_title('Chamfer residual ‖T(p) − q‖² [m²]')\n"
        "im = ax[2, 1].imshow(np.where(np.asarray(pl_mask).any(1), np.asarray(pl_point), np.nan).reshape(h, w), cmap='magma'); fig.colorbar(im, ax=ax[2, 1])\n"
        "ax[2, 1].set_title('point-to-plane residual |n·(q − p)| [m]')\n"
        "for a in ax.ravel(): a.axis('off')\n"
        "fig.tight_layout(); fig.savefig('02_losses.png', dpi=80)\n"
        "print('saved 02_losses.png')"
    ),
]
nb = nbf.v4.new_notebook(
    cells=cells,
    metadata={"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}},
)
out = Path(__file__).resolve().parents[1] / "notebooks" / "02_losses.ipynb"
nbf.write(nb, out)
print("wrote", out)
