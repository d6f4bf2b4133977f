"""Write notebooks/08_navigation.ipynb (without outputs). Run: python experiments/make_notebook_08.py"""

from __future__ import annotations

import _notebook
from nbformat.v4 import new_code_cell, new_markdown_cell

CELLS = [
    new_markdown_cell(
        "# 08 · Navigation with a calibrated depth network\n\n"
        "The paper's navigation agent (Section 4.1) maps its surroundings from panoramic depth, "
        "tracks its pose from noisy odometry and explores. `jpanocal.apps.navigation` rebuilds it "
        "on the synthetic world: multi-room floor plans ray cast in JAX, local occupancy maps "
        "from the predicted depth, a log-odds global map, scan matching in place of the paper's "
        "learned pose network, and a frontier planner.\n\n"
        "Calibration runs in the loop (Figure 3): the agent caches the first panoramas it sees "
        "after forward actions, calibrates the bundled `synthetic-small` model on them "
        "(augmented), and maps the rest of the episode with the calibrated network. Here the "
        "episode is short and the cache small, so that the notebook runs in about a minute on "
        "a CPU; the compile of the calibration step is most of it."
    ),
    new_code_cell(
        _notebook.HEADLESS_IMPORTS + "import jpanocal.apps.navigation as N\n"
        "from jpanocal import models\n\n"
        "OUT = Path(os.environ.get('JPANOCAL_NB_OUT', '.'))\n"
        "OUT.mkdir(parents=True, exist_ok=True)\n"
        "model, variables, meta = models.load_pretrained('synthetic-small')\n"
        "# Small panoramas for a quick run, never above the model's own size (it is fully\n"
        "# convolutional).\n"
        "H, W = min(meta['h'], 64), min(meta['w'], 128)\n"
        "plan = N.sample_floorplan(jax.random.key(0), n_rooms=2)\n"
        "start = N.spawn_poses(jax.random.key(6), plan, 1)[0]\n"
        "config = N.AgentConfig(h=H, w=W, shift='low_light')\n"
        "print(plan.names, 'start', np.round(start, 2), f'panoramas {H}x{W}')"
    ),
    new_markdown_cell(
        "## One exploration episode, before and after calibration\n\n"
        "Both episodes start from the same pose with the same odometry noise. `none` keeps the "
        "bundled network; `ours` calibrates it on the first 4 panoramas seen after forward moves, "
        "each with one augmented view (the paper uses 25 and 10). The low-light shift of "
        "`jpanocal.shifts` darkens every panorama."
    ),
    new_code_cell(
        "STEPS = 40\n"
        "SNAPS = (0, 10, 20, 30, STEPS)\n"
        "net = N.DepthNet(model, variables)\n"
        "episodes, scores = {}, {}\n"
        "for method in ('none', 'ours'):\n"
        "    calib = N.CalibLoop(method=method, n_fwd=4, n_aug=1)\n"
        "    ep = N.run_episode(jax.random.key(0), plan, start, task='exploration', config=config,\n"
        "                       depth=net, calib=calib, max_steps=STEPS, snapshots=SNAPS)\n"
        "    episodes[method], scores[method] = ep, N.episode_metrics(ep, plan)\n"
        "    m = scores[method]\n"
        "    print(f\"{method:5s} explored {m['explored']:.3f} ({m['explored_m2']:.2f} m²)  \"\n"
        "          f\"collisions {m['collisions']:.0f}  chamfer {m['chamfer']:.3f} m  \"\n"
        "          f\"map MAE {m['map_mae']:.3f}  t_error {m['t_error']:.3f} m  \"\n"
        '          f"calibrated at step {ep.calibrated_at}")'
    ),
    new_markdown_cell(
        "## The map growing\n\n"
        "Each tile is the global map G_t at one step (red: occupied, blue: free, white: unknown) "
        "with the true walls and furniture outlined in black and the true path in green. The "
        "top row maps with the bundled network throughout; the bottom row switches to the "
        "calibrated one at the step printed above."
    ),
    new_code_cell(
        "grid = episodes['none'].grid\n"
        "free, occ = N.true_occupancy(plan, grid)\n"
        "rows, cols = np.nonzero(free | occ)\n"
        "box = (cols.min() - 5, cols.max() + 5, rows.min() - 5, rows.max() + 5)\n"
        "fig, axes = plt.subplots(2, len(SNAPS), figsize=(2.6 * len(SNAPS), 5.2))\n"
        "for row, method in zip(axes, ('none', 'ours')):\n"
        "    ep = episodes[method]\n"
        "    for ax, t in zip(row, SNAPS):\n"
        "        g = ep.snapshots.get(t, ep.log_odds)\n"
        "        ax.imshow(np.clip(g, -4, 4), origin='lower', cmap='RdBu_r', vmin=-4, vmax=4)\n"
        "        ax.contour(occ, levels=[0.5], colors='k', linewidths=0.4)\n"
        "        p = ep.true_poses[: t + 1]\n"
        "        ax.plot((p[:, 0] - grid.origin[0]) / grid.resolution - 0.5,\n"
        "                (p[:, 1] - grid.origin[1]) / grid.resolution - 0.5, 'g-', lw=1)\n"
        "        ax.set_xlim(box[0], box[1]); ax.set_ylim(box[2], box[3])\n"
        "        ax.set_title(f'{method}, step {t}', fontsize=8); ax.axis('off')\n"
        "fig.tight_layout()\n"
        "fig.savefig(OUT / 'navigation_maps.png', dpi=80)\n"
        "print('saved navigation_maps.png')"
    ),
    new_markdown_cell(
        "The metrics are those of `experiments/navigation.py` (Table 2 and B.2): the explored "
        "ratio counts the true free area that exact depth at the true poses would have observed "
        "along the path, the Chamfer distance compares the map's occupied cells with the true "
        "surfaces inside that area. One short episode decides nothing; see `BENCHMARKS.md` for "
        "the experiment's numbers."
    ),
]


if __name__ == "__main__":
    _notebook.write(CELLS, "08_navigation.ipynb")
