"""Table 3 / Table B.4: map-free localization with and without calibration (Sec. 4.2, 5.3).

Protocol, per synthetic room of a target domain:

* the room's panoramas (``--cameras`` of them, at the model's native size, with the
  domain's shift) are split per room; ``--split`` (5 %) of them calibrate each method
  offline with ``--n-aug`` (20) augmented views, as the supplement;
* every other panorama is a reference: its depth is predicted by each method's network
  (no adaptation, ``flip``, ``mask``, ``crdoco``, ``ours``; ground truth as the
  ceiling), upsampled to the localization size (``--loc-height`` × ``--loc-width``) and
  turned into a map and a view database (``--n-translations`` × ``--n-rotations``);
* ``--queries`` queries per distance band (within 1, 2 and 3 m, any yaw, the reference's
  height ± 0.15 m) are rendered at known poses with the same shift and localized against
  each method's database. The queries of a reference are the same for every method.

Writes ``localization.json`` (summary, per-query rows, timings, environment),
``localization.csv`` (summary rows), ``queries.csv`` (one row per query and method) and
``localization.png`` (a query, its best synthetic view with the inlier matches, and the
estimated against the true pose).

``--data FOLDER`` (``--format``, as every experiment) runs the same protocol on a real
dataset: one domain named ``data``, its rooms as the loader groups them (``(area,
room)``; rooms with at least 2 panoramas with depth, the first ``--rooms``, at most
``--cameras`` panoramas each). The loaders give no common pose convention, so a
reference's queries are rendered from the reference itself at known poses, with its
*ground-truth* depth (z-buffer ``warp``, the same free-space rule as in the synthetic
world: reference height ± 0.15 m, 0.3 m in front of the surface the reference sees in
that direction and from every ground-truth point); the database is rendered the same
way from each method's depth. Such queries have the reference's own photometry and
holes where the reference sees nothing, so the ground-truth-depth row is a near-trivial
ceiling there; the methods differ only through their depth. Panoramas without depth
are left out (a query needs ground truth).

    PYTHONPATH=. python experiments/localization.py [--quick] [--domains small ...]
    PYTHONPATH=. python experiments/localization.py --data FOLDER [--format F]
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time

import _common as E
import jax
import jax.numpy as jnp
import numpy as np

from jpanocal import calibrate as C
from jpanocal import equirect, pipeline, shifts
from jpanocal.apps import localization as L
from jpanocal.data import io
from jpanocal.data import synthetic as S

METHODS = ("flip", "mask", "crdoco", "ours")
NONE, GT = "no adaptation", "ground-truth depth"


def add_flags(p):
    p.add_argument("--loc-height", type=int, default=128, help="localization height")
    p.add_argument("--loc-width", type=int, default=256, help="localization width")
    p.add_argument("--split", type=float, default=0.05, help="calibration fraction per room")
    p.add_argument("--n-aug", type=int, default=20, help="augmented views per image")
    p.add_argument("--bands", type=float, nargs="+", default=[1.0, 2.0, 3.0], help="metres")
    p.add_argument("--queries", type=int, default=10, help="queries per band and reference")
    p.add_argument("--refs", type=int, default=None, help="references per room (None: all)")
    p.add_argument("--n-translations", type=int, default=L.DatabaseConfig().n_translations)
    p.add_argument("--n-rotations", type=int, default=L.DatabaseConfig().n_rotations)
    p.add_argument("--solver", default=L.LocalizeConfig().solver, choices=("dlt", "upright"))
    p.add_argument("--verify", type=int, default=L.LocalizeConfig().verify)
    p.add_argument("--no-gt", action="store_true", help="skip the ground-truth-depth ceiling")
    # CPU-sized default: 4 cameras per room (1 calibrates, 3 references), 2 rooms.
    p.set_defaults(cameras=4)
    return p


def _shift(key, image, domain):
    if domain not in S.PHOTOMETRIC_DOMAINS:
        return np.asarray(image, np.float32)
    return np.asarray(shifts.apply_shift(key, image, domain), np.float32)


def room_data(args, domain: str, i: int, h: int, w: int):
    """Room ``i`` of ``domain``: its spec, panoramas at the model size, images at the
    localization size (the same cameras, the same shift family, their own noise)."""
    offset = E.TARGETS.index(domain) + 1 if domain in E.TARGETS else 0
    root = jax.random.key(args.seed + 1000 * offset)
    k_room, k_shift = jax.random.split(jax.random.fold_in(root, i))
    spec = S.sample_room(k_room, domain, n_cameras=args.cameras)
    name = f"{spec.room_type}_{i}"
    pans, loc = [], []
    for c in range(spec.n_cameras):
        image, depth = S.render_jit(spec, c, h=h, w=w)
        image = _shift(jax.random.fold_in(k_shift, c), image, domain)
        meta = {"domain": domain, "room_index": i, "camera_index": c}
        pans.append(io.Panorama(image, np.asarray(depth, np.float32), name, f"{name}c{c}", meta))
        li, ld = S.render_jit(spec, c, h=args.loc_height, w=args.loc_width)
        loc.append((_shift(jax.random.fold_in(k_shift, 100 + c), li, domain), np.asarray(ld)))
    return spec, k_shift, pans, loc


def synthetic_rooms(args, domains):
    """``(domain, panoramas, localization-size (image, depth) pairs, queries(ref, band))``
    per synthetic room: the queries are rendered in the room (:func:`L.sample_queries`)
    with the domain's shift."""
    for domain in domains:
        for i in range(args.rooms):
            spec, k_shift, pans, loc = room_data(args, domain, i, args.height, args.width)

            def queries(ref, band, spec=spec, k_shift=k_shift, domain=domain):
                key = jax.random.fold_in(jax.random.fold_in(k_shift, 1000 + ref), int(band * 10))
                q = L.sample_queries(
                    key,
                    spec,
                    ref,
                    n=args.queries,
                    max_distance=band,
                    h=args.loc_height,
                    w=args.loc_width,
                )
                images = [
                    _shift(jax.random.fold_in(key, 7 + j), q.images[j], domain)
                    for j in range(len(q.images))
                ]
                return q._replace(images=np.stack(images) if images else q.images)

            yield domain, pans, loc, queries


@functools.cache
def _warp():
    from jpanocal import warp

    return jax.jit(functools.partial(warp.warp, mode="zbuffer"))


def warped_queries(
    key,
    image,
    depth,
    *,
    n: int,
    max_distance: float,
    height_jitter: float = 0.15,
    margin: float = 0.3,
    tries: int = 2000,
) -> L.Queries:
    """``n`` upright queries within ``max_distance`` m of a real reference, rendered from
    its image and ground-truth ``depth`` (z-buffer ``warp``) at known poses.

    As :func:`L.sample_queries` in a synthetic room: centres uniform over the disc's area
    at the reference's height ± ``height_jitter``, any yaw, at most ``tries`` draws; a
    centre is free when it is ``margin`` in front of the surface the reference sees in
    its direction and ``margin`` from every ground-truth point. Poses are relative to the
    reference (the reference frame is the world)."""
    from scipy.spatial import cKDTree

    rng = L.key_generator(key)
    h, w = depth.shape
    d = np.asarray(equirect.valid_depth(jnp.asarray(depth, jnp.float32))[0])
    pts = np.asarray(equirect.backproject(jnp.asarray(d)))[d > 0]
    # All draws at once (deterministic in key), the first n free ones kept.
    rad = np.sqrt(rng.uniform(0.0, max_distance**2, tries))
    ang = rng.uniform(-math.pi, math.pi, tries)
    z = rng.uniform(-height_jitter, height_jitter, tries)
    yaw = rng.uniform(-math.pi, math.pi, tries)
    cand = np.stack([rad * np.cos(ang), rad * np.sin(ang), z], axis=-1).astype(np.float32)
    ok = np.linalg.norm(cand, axis=-1) <= max_distance
    if len(pts) >= 4:
        row, col, rg = (np.asarray(a) for a in equirect.project(jnp.asarray(cand), h, w))
        r = np.clip(np.round(row).astype(int), 0, h - 1)
        surface = d[r, np.mod(np.round(col).astype(int), w)]
        ok &= surface > rg + margin
        ok &= cKDTree(pts).query(cand, k=1)[0] > margin
    else:
        ok[:] = False
    sel = np.flatnonzero(ok)[:n]
    Cs = cand[sel]
    Qs, R, t, dist = L.query_poses(np.zeros(3), np.eye(3), Cs, yaw[sel])
    views = [_warp()(image, d, R[j], t[j]) for j in range(len(R))]
    images = np.stack([np.asarray(v.image) for v in views]) if views else np.zeros((0, h, w, 3))
    depths = np.stack([np.asarray(v.depth) for v in views]) if views else np.zeros((0, h, w))
    return L.Queries(images.astype(np.float32), depths.astype(np.float32), R, t, Cs, Qs, dist)


def data_rooms(args):
    """The rooms of ``--data`` as :func:`synthetic_rooms` gives them: panoramas at the
    model size and at the localization size (the same files, read twice), queries
    rendered from each reference with its ground-truth depth (:func:`warped_queries`)."""
    data = E.data_config(args, "data")
    pans = pipeline.load_panoramas(data, progress=False)
    loc_pans = pipeline.load_panoramas(
        data.replace(h=args.loc_height, w=args.loc_width), progress=False
    )
    by_id = {(p.meta.get("area"), p.room, p.camera_id): p for p in loc_pans}
    rooms: dict = {}
    dropped = 0
    for p in pans:
        if p.depth is None or not np.any(p.depth > 0):
            dropped += 1
            continue
        rooms.setdefault((p.meta.get("area"), p.room), []).append(p)
    usable = [r[: args.cameras] for r in rooms.values() if len(r) >= 2]
    print(
        f"data: {len(pans)} panoramas, {dropped} without depth left out, "
        f"{len(usable)} room(s) with at least 2 (using {min(len(usable), args.rooms)})",
        flush=True,
    )
    if not usable:
        raise SystemExit("localization: --data has no room with 2 or more panoramas with depth")
    root = jax.random.key(args.seed)
    for i, room in enumerate(usable[: args.rooms]):
        loc = []
        for p in room:
            lp = by_id[(p.meta.get("area"), p.room, p.camera_id)]
            loc.append((np.asarray(lp.image, np.float32), np.asarray(lp.depth, np.float32)))

        def queries(ref, band, loc=loc, k_room=jax.random.fold_in(root, i)):
            key = jax.random.fold_in(jax.random.fold_in(k_room, 1000 + ref), int(band * 10))
            image, depth = loc[ref]
            return warped_queries(key, image, depth, n=args.queries, max_distance=band)

        yield "data", room, loc, queries


def depths_by_method(args, model, variables, pans, methods, source):
    """``{method: (eval indices, predictions at the model size)}`` and calibration times."""
    out, times = {}, {}
    res0 = None
    for m in methods:
        cfg = E.config(args, m, split=args.split, aug=C.AugConfig(n_aug=args.n_aug))
        res, dt = E.calibrate_offline_timed(
            model, variables, pans, cfg, seed=args.seed, source=source
        )
        out[m] = (list(res.eval_indices), np.asarray(res.after_predictions))
        times[m] = dt
        res0 = res0 or res
    held = C.split_rooms(pans, args.split, seed=args.seed)[1]
    if res0 is not None:
        assert list(res0.eval_indices) == list(held)
    _, pred = C.evaluate(model, variables, [pans[i] for i in held])
    out = {NONE: (list(held), np.asarray(pred)), **out}
    return out, times


def localize_all(db, queries, cfg, labels):
    rows, results = [], []
    for j in range(len(queries.images)):
        r = L.localize_query(db, queries.images[j], config=cfg)
        te, re = L.pose_errors(r.R, r.t, queries.R[j], queries.t[j])
        if not r.success:
            te, re = float("inf"), float("inf")
        rows.append(
            {
                **labels[j],
                "success": r.success,
                "reason": r.reason,
                "t_err_m": te,
                "r_err_deg": re,
                "inliers": r.inliers,
                "matches": len(r.matches),
                "seconds": r.timings.get("total_s", 0.0),
            }
        )
        results.append(r)
    return rows, results


def figure(path, ref_image, depth, db, query_image, result, R_true, t_true, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 8.2))
    gs = fig.add_gridspec(2, 2, width_ratios=[2.2, 1])
    ax = fig.add_subplot(gs[:, 0])
    h, w = query_image.shape[:2]
    view = db.images[result.view] if result.view >= 0 else np.zeros_like(query_image)
    ax.imshow(np.concatenate([query_image, view], axis=0))
    ax.axhline(h - 0.5, color="w", lw=1)
    if len(result.matches):
        qpos = result.query_features.positions[result.matches[:, 0]]
        vf = db.features[result.view]
        vpos = vf.positions[result.matches[:, 1]]
        for (qr, qc), (vr, vc), ok in zip(qpos, vpos, result.inlier_mask, strict=True):
            # A match across the seam would cross the whole image: draw only its ends.
            if ok and abs(qc - vc) < w / 2:
                ax.plot([qc, vc], [qr, vr + h], "-", color="lime", lw=0.6)
            ax.plot([qc], [qr], ".", color="lime" if ok else "red", ms=3)
            ax.plot([vc], [vr + h], ".", color="lime" if ok else "red", ms=3)
    ax.set_title(
        f"query (top) and its best synthetic view {result.view} (bottom): "
        f"{result.inliers} inliers (green) of {len(result.matches)} matches",
        fontsize=8,
    )
    ax.axis("off")
    ax2 = fig.add_subplot(gs[0, 1])
    m = L.build_map(ref_image, depth)
    sel = np.random.default_rng(0).choice(len(m.points), min(4000, len(m.points)), replace=False)
    p = m.points[sel]
    keep = np.abs(p[:, 2]) < 0.6  # a horizontal slice around the camera height
    ax2.scatter(p[keep, 0], p[keep, 1], c=m.colors[sel][keep], s=2)
    centres = np.einsum("nji,nj->ni", db.R, -db.t)
    ax2.plot(centres[:, 0], centres[:, 1], "x", color="0.5", ms=4, label="database views")
    true_c = -R_true.T @ t_true
    ax2.plot([0], [0], "k^", ms=8, label="reference")
    ax2.plot([true_c[0]], [true_c[1]], "go", ms=8, label="query (true)")
    if result.success:
        est_c = -result.R.T @ result.t
        ax2.plot([est_c[0]], [est_c[1]], "r+", ms=12, mew=2, label="query (estimated)")
    ax2.set_aspect("equal")
    ax2.legend(fontsize=6, loc="best")
    ax2.set_title("map slice |z| < 0.6 m (reference frame), top view", fontsize=8)
    ax3 = fig.add_subplot(gs[1, 1])
    ax3.imshow(depth, cmap="turbo")
    ax3.set_title("reference depth of the map", fontsize=8)
    ax3.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _finite(x):
    """JSON has no inf: non-finite numbers become None (the CSV keeps ``inf``)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def main(argv=None) -> int:
    p = add_flags(E.parser("localization", __doc__.splitlines()[0]))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    model, variables, meta = pipeline.load_model(args.checkpoint, size=(args.height, args.width))
    # Calibration and prediction run at the model's native size, whatever --height says.
    args.height, args.width = int(meta["h"]), int(meta["w"])
    if args.quick:
        args.rooms, args.cameras, args.queries = 1, 3, 2
        args.bands, args.n_translations, args.n_aug = [1.0], 8, 2
    domains = E.domains_of(args) if args.data is not None or args.domains else ["small"]
    methods = list(args.methods) if args.methods is not None else list(METHODS)
    if args.quick and args.methods is None:
        methods = ["ours"]
    source = E.source_set(args) if any(C.get_method(m).source for m in methods) else None
    db_cfg = L.DatabaseConfig(
        n_translations=args.n_translations, n_rotations=args.n_rotations, seed=args.seed
    )
    cfg = L.LocalizeConfig(database=db_cfg, solver=args.solver, verify=args.verify)
    names = [NONE, *methods] + ([] if args.no_gt else [GT])
    rows, db_times, calib_times, fig_done = [], [], {}, False
    t_start = time.perf_counter()
    rooms = data_rooms(args) if args.data is not None else synthetic_rooms(args, domains)
    for domain, pans, loc, make_queries in rooms:
        preds, times = depths_by_method(args, model, variables, pans, methods, source)
        for m, dt in times.items():
            calib_times.setdefault(m, []).append(dt)
        held = preds[NONE][0]
        for ref in held[: args.refs]:
            ref_img, ref_gt = loc[ref]
            qs, labels = [], []
            for band in args.bands:
                q = make_queries(ref, band)
                qs.append(q)
                labels += [
                    {
                        "domain": domain,
                        "room": pans[ref].room,
                        "ref": ref,
                        "band_m": band,
                        "query": j,
                        "distance_m": float(q.distances[j]),
                    }
                    for j in range(len(q.images))
                ]
            queries = L.Queries(
                *(np.concatenate([getattr(q, f) for q in qs]) for f in L.Queries._fields)
            )
            for name in names:
                if name == GT:
                    depth = ref_gt
                else:
                    idx, pred = preds[name]
                    depth = io.resize_depth(pred[idx.index(ref)], args.loc_height, args.loc_width)
                keep = not fig_done and name == (methods[-1] if methods else NONE)
                dcfg = dataclasses.replace(db_cfg, keep_images=keep)
                db = L.build_database(ref_img, depth, config=dcfg)
                db_times.append(db.timings["total_s"])
                rr, results = localize_all(db, queries, cfg, labels)
                rows += [{**r, "method": name} for r in rr]
                ok = sum(r["success"] and r["t_err_m"] < 0.1 and r["r_err_deg"] < 5 for r in rr)
                print(
                    f"{domain} {pans[ref].room} ref {ref} {name:20s} db {db.size} views "
                    f"{db.timings['total_s']:.1f} s, {ok}/{len(rr)} at (0.1 m, 5°)",
                    flush=True,
                )
                if keep and len(results):
                    fig_done = True
                    figure(
                        args.out / "localization.png",
                        ref_img,
                        depth,
                        db,
                        queries.images[0],
                        results[0],
                        queries.R[0],
                        queries.t[0],
                        f"{domain}, {pans[ref].room}, reference {ref}, map from {name}: "
                        f"query 0 ({queries.distances[0]:.2f} m away)",
                    )
    summary, table = [], {}
    for name in names:
        for band in args.bands:
            sel = [r for r in rows if r["method"] == name and r["band_m"] == band]
            s = L.summarize_localization(
                [r["t_err_m"] for r in sel],
                [r["r_err_deg"] for r in sel],
                [r["success"] for r in sel],
            )
            summary.append({"method": name, "band_m": band, **s})
            table.setdefault(name, {}).update(
                {
                    f"{band:g} m acc(0.1,5)": s[L.accuracy_key(0.1, 5)],
                    f"{band:g} m acc(0.2,10)": s[L.accuracy_key(0.2, 10)],
                    f"{band:g} m t-err": s["median_t_m"],
                    f"{band:g} m R-err": s["median_r_deg"],
                }
            )
    q_times = [r["seconds"] for r in rows]
    timing = {
        "total_s": time.perf_counter() - t_start,
        "database_s_median": float(np.median(db_times)) if db_times else None,
        "databases": len(db_times),
        "query_s_median": float(np.median(q_times)) if q_times else None,
        "queries_localized": len(q_times),
        "calibration_s_median": {m: float(np.median(v)) for m, v in calib_times.items()},
    }
    payload = {
        "summary": summary,
        "timings": timing,
        "config": {"localize": dataclasses.asdict(cfg)},
        "env": E.environment(),
        "args": vars(args) | {"out": str(args.out)},
        "queries": rows,
    }
    E.write(args.out, "localization", _finite(payload), summary)
    pipeline.write_csv(args.out / "queries.csv", rows)
    cols = list(next(iter(table.values())))
    print(E.markdown(table, cols))
    print(
        f"median database build {timing['database_s_median']:.2f} s over {len(db_times)}, "
        f"median query {timing['query_s_median']:.3f} s over {len(q_times)}, "
        f"total {timing['total_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
