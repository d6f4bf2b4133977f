"""Could the camera height set the scale? The error left after a camera-height rescale.

The floor trigger (``ours-floor``) uses the camera height a prediction implies
(``stretch.camera_height``) only for a direction, outside a band. This script asks
whether it could set the *magnitude* too: rescale each prediction so that its camera
height equals a prior ``h₀`` (``ln s = ln h₀ − ln ĥ``), and compare the level error left
(``|needed − ln s|``, with ``needed = mean ln D − mean ln D̂``) with the level error of
the prediction as it is (``|needed|``). Two priors: a fixed ``h₀`` (``--prior``, default
1.31 m, the geometric centre of the bundled model's source band 1.08–1.58 m) and the
camera's true height read from the ground truth the same way (a camera whose height
is known exactly). Inference only, with the bundled model at its native size.

    PYTHONPATH=. python experiments/camera_height_prior.py [--rooms 4] [--cameras 4]
"""

from __future__ import annotations

import argparse

import numpy as np

DOMAINS = (
    "source", "dataset", "low_light", "speckle", "gaussian", "salt_pepper",
    "large", "small", "rotation", "low_camera",
)  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="experiments/camera_height_prior.py", description=__doc__)
    p.add_argument("--checkpoint", default="synthetic-small")
    p.add_argument("--rooms", type=int, default=4)
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--seed", type=int, default=20000)
    p.add_argument("--prior", type=float, default=1.31, help="fixed camera height h₀ (m)")
    args = p.parse_args(argv)

    import jax
    from _machine import cpu_model

    from jpanocal import calibrate as C
    from jpanocal import models, stretch
    from jpanocal.calibrate import level
    from jpanocal.data import synthetic as syn

    model, variables, meta = models.load_pretrained(args.checkpoint)
    h, w = int(meta["h"]), int(meta["w"])  # the checkpoint's native size
    print(
        f"{args.checkpoint} at {h}×{w}, {args.rooms} rooms × {args.cameras} cameras per "
        f"domain (seed {args.seed}); {cpu_model()}, jax {jax.__version__}, "
        f"{jax.default_backend()}. Medians over images; residuals are means of |·| in ln."
    )
    print(
        "| domain | ĥ (pred) | h (truth) | needed | fixed h₀: ln s | left | true h: ln s "
        "| left | as predicted: left |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for dom in DOMAINS:
        panos = syn.make_panoramas(
            dom, n_rooms=args.rooms, cameras_per_room=args.cameras, h=h, w=w, seed=args.seed
        )
        pred = C.predict_sharded(model, variables, np.stack([x.image for x in panos]))
        cam_p = np.array([float(stretch.camera_height(d)[0]) for d in pred])
        cam_t = np.array([float(stretch.camera_height(x.depth)[0]) for x in panos])
        lv_p = np.asarray(level.image_levels(pred)[0])  # mean ln D̂ over valid pixels
        lv_t = np.asarray(level.image_levels(np.stack([x.depth for x in panos]))[0])
        need = lv_t - lv_p
        fixed, true = np.log(args.prior / cam_p), np.log(cam_t / cam_p)
        print(
            f"| {dom} | {np.median(cam_p):.2f} | {np.median(cam_t):.2f} | "
            f"{np.median(need):+.2f} | {np.median(fixed):+.2f} | "
            f"{np.mean(np.abs(need - fixed)):.2f} | {np.median(true):+.2f} | "
            f"{np.mean(np.abs(need - true)):.2f} | {np.mean(np.abs(need)):.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
