"""Write notebooks/07_map_free_localization.ipynb (without outputs). Run: python experiments/make_notebook_07.py"""

from __future__ import annotations

import _notebook
from nbformat.v4 import new_code_cell, new_markdown_cell

CELLS = [
    new_markdown_cell(
        "# 07 · Map-free localization from one reference panorama\n\n"
        "Paper Sec. 4.2: a user localizes a query panorama against a 3D map made from a single "
        "reference panorama and its *predicted* depth, with no Structure-from-Motion. The map "
        "is the point cloud `B(D̂_ref)`; synthetic views rendered from it at many poses form a "
        "database; the query is matched to the nearest views and its pose is solved from "
        "bearing–point pairs with RANSAC. A wrong depth scale puts the map, and so the pose, in "
        "the wrong place: this is where calibration pays off downstream.\n\n"
        "We follow one query through the pipeline in a room of the synthetic `small` domain "
        "(mean depth below 1 m), where the bundled model over-estimates depth, and localize it "
        "with the ground-truth map, the uncalibrated network's map and the calibrated one. "
        "Small sizes keep it quick on a CPU; the global descriptor and SIFT stand in for "
        "NetVLAD and SuperPoint (see `jpanocal.apps.localization.features`)."
    ),
    new_code_cell(
        "import dataclasses\n"
        + _notebook.HEADLESS_IMPORTS
        + "from jpanocal import calibrate as C\n"
        "from jpanocal import metrics, models\n"
        "from jpanocal.apps import localization as L\n"
        "from jpanocal.data import io, synthetic\n\n"
        "OUT = Path(os.environ.get('JPANOCAL_NB_OUT', '.'))\n"
        "OUT.mkdir(parents=True, exist_ok=True)\n"
        "H, W = 64, 128  # localization size, small for a quick run (localize works up to 256×512)\n"
        "model, variables, meta = models.load_pretrained('synthetic-small')\n"
        "MH, MW = meta['h'], meta['w']  # the network runs at its native size\n"
        "spec = synthetic.sample_room(jax.random.key(7), 'small', n_cameras=3)\n"
        "pans = []\n"
        "for c in range(spec.n_cameras):\n"
        "    image, depth = (np.asarray(x) for x in synthetic.render_jit(spec, c, h=MH, w=MW))\n"
        "    pans.append(io.Panorama(image, depth, 'room', f'c{c}', {}))\n"
        "train, held = C.split_rooms(pans, 0.34, seed=0)  # the split calibration will use\n"
        "REF = held[0]  # a held-out panorama is the reference\n"
        "ref_image, ref_depth = (np.asarray(x) for x in synthetic.render_jit(spec, REF, h=H, w=W))\n"
        "size = np.asarray(spec.room_hi) - np.asarray(spec.room_lo)\n"
        "print(f'room {size[0]:.2f} × {size[1]:.2f} × {size[2]:.2f} m, reference camera {REF}, calibration on {train}')"
    ),
    new_markdown_cell(
        "## The map and its view database\n\n"
        "With ground-truth depth first. `build_database` renders the map with `jpanocal.warp` "
        "(z-buffer) at `N_t` camera centres drawn uniformly in the map's bounding box, kept in "
        "free space, times `N_r` yaws (the supplement: 100 × 8; here 12 × 1, because a yaw only "
        "rolls the columns, and both our descriptor and our keypoints ignore that)."
    ),
    new_code_cell(
        "db_config = L.DatabaseConfig(n_translations=12, keep_images=True)\n"
        "config = L.LocalizeConfig(database=db_config)\n"
        "cloud = L.build_map(ref_image, ref_depth)\n"
        "db = L.build_database(ref_image, ref_depth, config=db_config)\n"
        "centres = np.einsum('nji,nj->ni', db.R, -db.t)\n"
        "print(f'map: {len(cloud.points)} points; database: {db.size} views, '\n"
        "      f'{sum(len(f.positions) for f in db.features)} keypoints with map points')\n"
        "fig, axes = plt.subplots(1, 3, figsize=(12, 2.6))\n"
        "keep = np.abs(cloud.points[:, 2]) < 0.4\n"
        "axes[0].scatter(cloud.points[keep, 0], cloud.points[keep, 1], c=cloud.colors[keep], s=2)\n"
        "axes[0].plot(centres[:, 0], centres[:, 1], 'kx', ms=4)\n"
        "axes[0].set_aspect('equal')\n"
        "axes[0].set_title('map slice |z| < 0.4 m and view centres', fontsize=8)\n"
        "for ax, k in zip(axes[1:], (0, db.size - 1)):\n"
        "    ax.imshow(db.images[k])\n"
        "    ax.set_title(f'view {k}, centre {np.round(centres[k], 2)} m', fontsize=8)\n"
        "    ax.axis('off')\n"
        "fig.tight_layout()\n"
        "plt.show()"
    ),
    new_markdown_cell(
        "## One query: retrieval, matching, pose\n\n"
        "The query is rendered at a known pose within 1 m of the reference, at any yaw "
        "(`sample_queries`). Retrieval ranks the views by the distance of their global "
        "descriptors; local matching (SIFT, mutual nearest neighbours, ratio 0.8) ranks the top "
        "K by match count; RANSAC on bearing–point pairs (6-point linear solver, vmapped over "
        "512 hypotheses, LM refinement on SE(3)) gives the pose."
    ),
    new_code_cell(
        "q = L.sample_queries(jax.random.key(3), spec, REF, n=1, max_distance=1.0, h=H, w=W)\n"
        "query, R_true, t_true = q.images[0], q.R[0], q.t[0]\n"
        "result = L.localize_query(db, query, config=config)\n"
        "print(f'query {q.distances[0]:.2f} m from the reference')\n"
        "print('retrieved views', result.candidates.tolist(), 'matches', result.match_counts.tolist())\n"
        "fig, ax = plt.subplots(figsize=(8, 4.2))\n"
        "ax.imshow(np.concatenate([query, db.images[result.view]], axis=0))\n"
        "qp = result.query_features.positions[result.matches[:, 0]]\n"
        "vp = db.features[result.view].positions[result.matches[:, 1]]\n"
        "for (qr, qc), (vr, vc), ok in zip(qp, vp, result.inlier_mask):\n"
        "    if abs(qc - vc) < W / 2:\n"
        "        ax.plot([qc, vc], [qr, vr + H], '-', color='lime' if ok else 'red', lw=0.7)\n"
        "ax.set_title(f'query (top), best view {result.view} (bottom): '\n"
        "             f'{result.inliers} inliers (green) of {len(result.matches)} matches', fontsize=8)\n"
        "ax.axis('off')\n"
        "fig.tight_layout()\n"
        "plt.show()"
    ),
    new_markdown_cell(
        "## Before and after calibration\n\n"
        "Now the map comes from predicted depth. The bundled model, trained on medium rooms, "
        "over-estimates this small room. We calibrate it **offline** with our loss (stretch + "
        "Chamfer + normal) on another of the room's panoramas (the per-room split), augmented "
        "3 times, and predict the reference's depth again. The same query is "
        "localized against each map."
    ),
    new_code_cell(
        "calib = C.CalibConfig(method='ours', split=0.34, aug=C.AugConfig(n_aug=3),\n"
        "                      optim=C.OptimConfig(lr=1e-4))\n"
        "res = C.calibrate_offline(model, variables, pans, calib, key=jax.random.key(0), progress=False)\n"
        "assert res.train_indices == train and REF in res.eval_indices\n"
        "calibrated = res.variables\n"
        "_, pred_before = C.evaluate(model, variables, [pans[REF]])\n"
        "_, pred_after = C.evaluate(model, calibrated, [pans[REF]])\n"
        "maps = {\n"
        "    'ground truth': ref_depth,\n"
        "    'no adaptation': io.resize_depth(pred_before[0], H, W),\n"
        "    'calibrated': io.resize_depth(pred_after[0], H, W),\n"
        "}\n"
        "results = {}\n"
        "for name, depth in maps.items():\n"
        "    r = L.localize(query, ref_image, depth, config=config)\n"
        "    te, re = L.pose_errors(r.R, r.t, R_true, t_true) if r.success else (np.inf, np.inf)\n"
        "    mae = float(metrics.depth_metrics(depth, ref_depth)['mae'])\n"
        "    results[name] = r\n"
        '    print(f\'{name:>13s}: depth MAE {mae:.3f} m, localized {"yes" if r.success else "no"}, \'\n'
        "          f't-err {te:.3f} m, R-err {re:.2f}°, {r.inliers} inliers')"
    ),
    new_code_cell(
        "fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))\n"
        "true_c = -R_true.T @ t_true\n"
        "for ax, (name, depth) in zip(axes, maps.items()):\n"
        "    m = L.build_map(ref_image, depth)\n"
        "    keep = np.abs(m.points[:, 2]) < 0.4\n"
        "    ax.scatter(m.points[keep, 0], m.points[keep, 1], c=m.colors[keep], s=2)\n"
        "    ax.plot([0], [0], 'k^', label='reference')\n"
        "    ax.plot([true_c[0]], [true_c[1]], 'go', label='query, true')\n"
        "    r = results[name]\n"
        "    if r.success:\n"
        "        c = -r.R.T @ r.t\n"
        "        ax.plot([c[0]], [c[1]], 'r+', ms=12, mew=2, label='query, estimated')\n"
        "    ax.set_aspect('equal')\n"
        "    ax.set_title(f'map from {name}', fontsize=8)\n"
        "axes[0].legend(fontsize=6)\n"
        "fig.tight_layout()\n"
        "fig.savefig(OUT / 'map_free_localization.png', dpi=80)\n"
        "plt.show()\n"
        "print('saved map_free_localization.png')"
    ),
    new_markdown_cell(
        "A map at the wrong scale moves the estimated query position by the same factor, "
        "towards or away from the reference, while the rotation stays close: a panorama sees "
        "every direction, so its rotation is well determined by any roughly right map. "
        "`experiments/localization.py` runs the paper's protocol (Table 3, Table B.4) over "
        "rooms, references and distance bands; `jpanocal localize QUERY REF REF_DEPTH` does one "
        "query from files."
    ),
]


if __name__ == "__main__":
    _notebook.write(CELLS, "07_map_free_localization.ipynb")
