"""Does the network predict nearer on synthesised views than on real ones? The bias of
its prediction on W(I, D̂; R, t) against its prediction on the real panorama of the
same pose (issue 40, item 3's second diagnostic; inference only).

The Chamfer and normal terms compare the network's prediction on a view re-rendered at a
random pose ``(R, t)`` from its own prediction ``D̂`` with ``D̂`` moved to that pose. If
the network predicts differently on such a synthetic view than on a real photograph
taken at the same pose (holes, blur, stretched texels), the terms train the network
towards that bias (BENCHMARKS.md, "Drift study": the parity terms pull D̂ inwards). The
synthetic world can render the real view: the camera moved to the pose
(``pose_camera``), so the two are compared directly, pixel for pixel, where the warp
covers the view.

Per camera and pose, over the pixels the warp covers (and the real view's depth is valid):

* ``synth − real``: mean of ``ln F(W) − ln F(I_real)``: the network's bias on the
  synthetic view against the real one (0: the synthetic view is as good as a real one);
* ``synth − truth``: mean of ``ln F(W) − ln D_real``; ``real − truth``: mean of
  ``ln F(I_real) − ln D_real`` (the network's own error at that pose);
* the warp's coverage.

for each warp of ``--modes`` (``soft``, the original's, and ``zbuffer``), with ``D̂`` the
network's prediction, ``zbuffer-gt`` (the z-buffer warp of the true depth: the
synthesis ``gt`` trains on), and ``soft-filled``/``zbuffer-filled``, the views with their
holes filled before the network sees them (``warp.fill_holes``, ``AugConfig.hole_fill``). Poses follow ``AugConfig``'s (yaw in [0, 2π), ``t`` within
±``--max-translation`` per axis); a pose whose camera leaves the room or enters
furniture is redrawn (at most ``--tries`` times) and counted. Bootstrap 95 % intervals
over rooms.

    PYTHONPATH=. python experiments/synth_view_bias.py --domains source dataset small large low_camera --rooms 4 --cameras 3
"""

from __future__ import annotations

import dataclasses
import json
import sys

import _common as E
import _stats as S
import jax
import jax.numpy as jnp
import numpy as np
from paper_tables import CONTROL_SEED

from jpanocal import calibrate as C
from jpanocal import poses, shifts, warp
from jpanocal.data import synthetic
from jpanocal.data.synthetic import shading

MODES = ("soft", "zbuffer", "zbuffer-gt", "soft-filled", "zbuffer-filled")


def pose_camera(spec, camera: int, R, t):
    """``spec`` with one camera: camera ``camera`` moved to the pose ``(R, t)`` of its
    panorama frame (a source-frame point ``p`` is ``p @ Rᵀ + t`` in the new view, DESIGN.md
    §3). The new centre is ``−Rᵀ t`` in the source frame, and its camera-to-world rotation
    ``R_c Rᵀ``."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    Rc = np.asarray(spec.cam_rot, np.float64)[camera]
    oc = np.asarray(spec.cam_pos, np.float64)[camera]
    centre = oc + Rc @ (-R.T @ t)
    return dataclasses.replace(
        spec,
        cam_pos=centre[None].astype(np.float32),
        cam_rot=(Rc @ R.T)[None].astype(np.float32),
    )


def inside(spec, camera: int, margin: float = 0.1) -> bool:
    """Camera ``camera`` stands in the room, ``margin`` m from its walls, and outside
    every furniture box."""
    p = np.asarray(spec.cam_pos, np.float64)[camera]
    lo, hi = np.asarray(spec.room_lo), np.asarray(spec.room_hi)
    if np.any(p < lo + margin) or np.any(p > hi - margin):
        return False
    valid = np.asarray(spec.box_valid, bool)
    blo, bhi = np.asarray(spec.box_lo)[valid], np.asarray(spec.box_hi)[valid]
    return not np.any(np.all((p >= blo) & (p <= bhi), axis=1))


def view_bias(predict, image, depth_hat, real_image, real_depth, R, t, *, mode, gt=None):
    """One pose's statistics (module docstring) for one warp ``mode`` (``"zbuffer-gt"``
    warps ``gt``, the true depth, instead of ``depth_hat``)."""
    source = gt if mode == "zbuffer-gt" else depth_hat
    kind = mode.split("-")[0]
    res = warp.warp(image, source, R, t, mode=kind)
    shown = warp.fill_holes(res.image, res.mask) if mode.endswith("-filled") else res.image
    synth = np.asarray(predict(np.asarray(shown)[None]))[0]
    real = np.asarray(predict(np.asarray(real_image)[None]))[0]
    ok = np.asarray(res.mask) & (np.asarray(real_depth) > 0) & (synth > 0) & (real > 0)
    if not ok.any():
        return None
    ln = lambda x: np.log(np.asarray(x, np.float64)[ok])
    return {
        "synth_real": float(np.mean(ln(synth) - ln(real))),
        "synth_truth": float(np.mean(ln(synth) - ln(real_depth))),
        "real_truth": float(np.mean(ln(real) - ln(real_depth))),
        "coverage": float(np.mean(np.asarray(res.mask))),
    }


def room_rows(args, predict, spec, panoramas, *, key, render) -> list[dict]:
    """Every camera of one room, ``args.poses`` poses each, every mode. ``render(spec,
    key)``: the moved camera's real view (image with the domain's shift, depth)."""
    rows = []
    m = args.max_translation
    for c, p in enumerate(panoramas):
        d_hat = np.asarray(predict(np.asarray(p.image)[None]))[0]
        for j in range(args.poses):
            k = jax.random.fold_in(jax.random.fold_in(key, c), j)
            for tries in range(args.tries):
                R, t = poses.sample_pose(jax.random.fold_in(k, tries), max_translation=(m, m, m))
                moved = pose_camera(spec, c, R, t)
                if inside(moved, 0):
                    break
            else:
                rows.append({"camera": c, "pose": j, "redrawn": args.tries, "skipped": True})
                continue
            real_image, real_depth = render(moved, jax.random.fold_in(k, 7))
            for mode in args.modes:
                got = view_bias(
                    predict, p.image, d_hat, real_image, real_depth, R, t, mode=mode, gt=p.depth
                )
                if got is not None:
                    rows.append({"camera": c, "pose": j, "mode": mode, "redrawn": tries, **got})
    return rows


def summary(rows: list[dict], *, seed: int, n_resamples: int) -> dict:
    """Per mode: the mean over rooms of each statistic, with a bootstrap CI over rooms."""
    out = {}
    for mode in dict.fromkeys(r["mode"] for r in rows if "mode" in r):
        mine = [r for r in rows if r.get("mode") == mode]
        rooms = sorted({r["room"] for r in mine})
        s = {"rooms": len(rooms), "views": len(mine)}
        for k in ("synth_real", "synth_truth", "real_truth", "coverage"):
            per_room = [np.mean([r[k] for r in mine if r["room"] == i]) for i in rooms]
            mean, lo, hi = S.bootstrap_mean(per_room, seed=seed, n_resamples=n_resamples)
            s[k] = {"mean": mean, "ci": [lo, hi]}
        out[mode] = s
    return out


def main(argv=None) -> int:
    p = E.parser("synth_view_bias", __doc__.splitlines()[0])
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--poses", type=int, default=3, help="random poses per camera")
    p.add_argument("--max-translation", type=float, default=0.5, help="m, per axis")
    p.add_argument("--tries", type=int, default=20, help="redraws of a pose outside the room")
    p.add_argument("--resamples", type=int, default=S.N_RESAMPLES)
    args = p.parse_args(argv)
    model, variables, _ = E.load_at_size(args)
    predict_fn = C.make_predict(model)
    predict = lambda x: predict_fn(variables, jnp.asarray(x, jnp.float32))
    h, w = args.height, args.width

    def render(domain):
        def one(spec, key):  # the real view, with the domain's photometric shift (if any)
            image, depth = shading.render_jit(spec, 0, h=h, w=w)
            return np.asarray(shifts.apply_shift(key, image, domain), np.float32), depth

        return one

    out = {"env": E.environment(), "args": vars(args) | {"out": str(args.out)}, "domains": {}}
    print(
        "| domain | warp | rooms | views | ln F(W) − ln F(I_real) [95 % CI] | "
        "ln F(W) − ln D | ln F(I_real) − ln D | coverage |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for domain in args.domains or ["source", "dataset", "small", "large"]:
        seed = args.seed + CONTROL_SEED if domain == "source" else E.world_seed(args, domain)
        pans = synthetic.make_panoramas(
            domain, n_rooms=args.rooms, cameras_per_room=args.cameras, h=h, w=w, seed=seed
        )
        rows = []
        root = jax.random.key(seed)
        for i in range(args.rooms):
            # make_panoramas' own key for room i: the same spec it rendered.
            spec = synthetic.sample_room(
                jax.random.split(jax.random.fold_in(root, i))[0], domain, n_cameras=args.cameras
            )
            room = [q for q in pans if q.meta["room_index"] == i]
            key = jax.random.key(10_000 * args.seed + i)
            rows += [
                {**r, "room": i}
                for r in room_rows(args, predict, spec, room, key=key, render=render(domain))
            ]
        s = summary(rows, seed=args.seed, n_resamples=args.resamples)
        skipped = sum(1 for r in rows if r.get("skipped"))
        out["domains"][domain] = {"rows": rows, "summary": s, "skipped_poses": skipped}
        for mode, v in s.items():
            f = lambda k, v=v: f"{v[k]['mean']:+.3f}"
            lo, hi = v["synth_real"]["ci"]
            print(
                f"| {domain} | {mode} | {v['rooms']} | {v['views']} | {f('synth_real')} "
                f"[{lo:+.3f}, {hi:+.3f}] | {f('synth_truth')} | {f('real_truth')} | "
                f"{v['coverage']['mean']:.2f} |",
                flush=True,
            )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "synth_view_bias.json").write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
