"""Write notebooks/06_your_own_panoramas.ipynb (without outputs). Run: python experiments/make_notebook_06.py"""

from __future__ import annotations

import _notebook
from nbformat.v4 import new_code_cell, new_markdown_cell

CELLS = [
    new_markdown_cell(
        "# 06 · Your own panoramas\n\n"
        "The practical use of test-time calibration: *I have panoramas of a new place and a "
        "depth network; calibrate it there and give me better depth.* Most such panoramas "
        "come without ground-truth depth. This notebook goes that way with the command line "
        "only, called from Python through `jpanocal.cli.main`, exactly as in a shell:\n\n"
        "1. a folder `my_panoramas/rgb/` of RGB panoramas, nothing else;\n"
        "2. `jpanocal calibrate --data my_panoramas --out calibrated`;\n"
        "3. `jpanocal predict --data my_panoramas --checkpoint calibrated/checkpoint --out depth`;\n"
        "4. the point cloud of one panorama before and after, seen from above.\n\n"
        "The panoramas here are rendered by the synthetic world (`small` rooms: a WC, a "
        "pantry, a storage room), and only their RGB is written. Sizes and steps are tiny "
        "so that it runs in well under a minute on a CPU: 32×64 and at most 2 steps."
    ),
    new_code_cell(
        "import csv\n"
        "import json\n"
        "import os\n"
        "from pathlib import Path\n\n"
        "import matplotlib.pyplot as plt\n"
        "import numpy as np\n\n"
        "from jpanocal import cli\n"
        "from jpanocal.data import io\n"
        "from jpanocal.data.synthetic import make_panoramas\n"
        "from jpanocal.predict import point_cloud\n"
        "from IPython.display import Image, display\n\n"
        "OUT = Path(os.environ.get('JPANOCAL_NB_OUT', '.'))\n"
        "DATA, RUN, PRED = OUT / 'my_panoramas', OUT / 'calibrated', OUT / 'depth'\n"
        "H, W = 32, 64\n"
        "pans = make_panoramas('small', n_rooms=1, cameras_per_room=4, h=H, w=W, seed=5, samples=1)\n"
        "for i, p in enumerate(pans):\n"
        "    io.write_rgb(DATA / 'rgb' / f'pano_{i}.png', p.image)  # RGB only: no depth/ folder\n"
        "print(sorted(f.name for f in (DATA / 'rgb').iterdir()), '| depth/ exists:', (DATA / 'depth').exists())"
    ),
    new_markdown_cell(
        "## Calibrate\n\n"
        "Offline mode (the default) treats the folder as one room, since its file names "
        "carry no `<room>__<camera>` marker (`--room-pattern REGEX` groups other names). It "
        "calibrates on a few panoramas (here 2 of 4, `--split 0.5`, each with one augmented "
        "view, `--n-aug 1`) and holds out the rest. Without ground truth no depth metric "
        "can be computed; the run says so and reports what it can: the calibration's loss "
        "and coverage, and the **scale drift**, the change of mean ln D̂ from before to "
        "after. The bundled model's native size is larger than 32×64, so the run warns "
        "about the size once: leave out `--height` to run at the native size."
    ),
    new_code_cell(
        "rc = cli.main([\n"
        "    'calibrate', '--data', str(DATA), '--out', str(RUN), '--height', str(H),\n"
        "    '--split', '0.5', '--n-aug', '1', '--batch-size', '2', '--lr', '1e-4', '--steps', '2',\n"
        "])\n"
        "print('calibrate exit status', rc)"
    ),
    new_code_cell(
        "summary = json.loads((RUN / 'summary.json').read_text())\n"
        "print(summary['ground_truth']['note'])\n"
        "cal = summary['calibration']\n"
        "print(f\"steps {cal['steps']}, loss {cal['loss_first']:.5f} -> {cal['loss_last']:.5f}, \"\n"
        "      f\"coverage {cal['coverage_first']:.4f} -> {cal['coverage_last']:.4f}\")\n"
        "print(f\"scale drift {summary['scale_drift']:+.6f} (held-out panoramas)\")\n"
        "rows = list(csv.DictReader(open(RUN / 'predictions' / 'predictions.csv')))\n"
        "for r in rows:\n"
        "    print(f\"{r['camera_id']}: trained {r['trained']:5s} evaluated {r['evaluated']:5s} \"\n"
        "          f\"mean ln D {float(r['before_mean_ln']):.6f} -> {float(r['after_mean_ln']):.6f}\")\n"
        "display(Image(filename=str(RUN / 'before_after.png')))"
    ),
    new_markdown_cell(
        "`calibrated/` holds `checkpoint/` (the calibrated network), `predictions/` (the "
        "depth of **every** panorama before and after, `<camera>_before.npy` and "
        "`<camera>_after.npy` in metres, listed in `predictions.csv`), `before_after.png` "
        "(without a ground-truth column, since there is none), `metrics.csv` and "
        "`summary.json`.\n\n"
        "## Predict\n\n"
        "`jpanocal predict` writes depth for a folder with any checkpoint: `.npy` metres, a "
        "16-bit PNG (1/512 m) and, with `--ply`, a coloured point cloud. The calibrated "
        "checkpoint keeps the bundled model's native size in its meta, so `--height` "
        "asks for the size it was calibrated at."
    ),
    new_code_cell(
        "rc = cli.main([\n"
        "    'predict', '--data', str(DATA), '--checkpoint', str(RUN / 'checkpoint'),\n"
        "    '--out', str(PRED), '--height', str(H), '--ply',\n"
        "])\n"
        "print('predict exit status', rc)\n"
        "print(sorted(f.name for f in PRED.iterdir() if f.name.startswith('pano_0')))"
    ),
    new_markdown_cell(
        "## The point cloud before and after\n\n"
        "One held-out panorama, back-projected (`jpanocal.predict.point_cloud`, Z up, metres) "
        "and seen from above, with the camera at the origin: in colour the points within "
        "0.3 m of the camera's height (the walls' outline), in grey the rest (floor and "
        "ceiling). *Before* is the bundled "
        "model's depth from the calibration run; *after* is what `jpanocal predict` wrote "
        "with the calibrated checkpoint (the same as the run's own `_after.npy`)."
    ),
    new_code_cell(
        "stem = next(r['camera_id'] for r in rows if r['evaluated'] == 'True')\n"
        "image = io.read_rgb(DATA / 'rgb' / f'{stem}.png')\n"
        "before = np.load(RUN / 'predictions' / f'{stem}_before.npy')\n"
        "after = np.load(PRED / f'{stem}_depth.npy')\n"
        "same = np.abs(after - np.load(RUN / 'predictions' / f'{stem}_after.npy')).max()\n"
        "print(f'{stem}: max |predict - calibrate run| {same:.2e} m')\n"
        "fig, axes = plt.subplots(1, 2, figsize=(9, 4.2), sharex=True, sharey=True)\n"
        "for ax, (name, depth) in zip(axes, (('before', before), ('after', after))):\n"
        "    pts, cols = point_cloud(depth, image)\n"
        "    band = np.abs(pts[:, 2]) < 0.3  # within 0.3 m of the camera's height: the walls\n"
        "    ax.scatter(pts[:, 0], pts[:, 1], c='0.85', s=1)\n"
        "    ax.scatter(pts[band, 0], pts[band, 1], c=cols[band] / 255.0, s=6)\n"
        "    ax.plot(0, 0, 'k+', ms=10)\n"
        "    ax.set_aspect('equal')\n"
        "    ax.set_title(f'{name}: {len(pts)} points')\n"
        "    ax.set_xlabel('x [m]')\n"
        "    print(f'{name}: {len(pts)} points, median range {np.median(np.linalg.norm(pts, axis=1)):.5f} m')\n"
        "axes[0].set_ylabel('y [m]')\n"
        "fig.tight_layout()\n"
        "fig.savefig(OUT / 'point_cloud_top_down.png', dpi=80)\n"
        "plt.close(fig)\n"
        "# The calibrate run switched matplotlib to its file backend (Agg): show the file.\n"
        "display(Image(filename=str(OUT / 'point_cloud_top_down.png')))"
    ),
    new_markdown_cell(
        "With ground truth for some panoramas (`depth/<stem>.npy|.png|.exr` beside `rgb/`), "
        "the same command scores those, and only those, before and after. With a real "
        "network and real panoramas, calibrate at the checkpoint's native size and with "
        "the default schedule (leave out `--height`, `--steps` and `--n-aug`)."
    ),
]


if __name__ == "__main__":
    _notebook.write(CELLS, "06_your_own_panoramas.ipynb")
