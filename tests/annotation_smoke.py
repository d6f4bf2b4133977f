"""Run good inputs through the pure-function modules with jaxtyping + beartype on.

Executed in a subprocess by ``test_annotations.py`` (the hook has to be installed
before the modules are first imported). Each ``smoke_<module>`` function exercises
the public functions of one module; add one when a module lands.
"""

from __future__ import annotations

import importlib.util
import sys

import jaxtyping

MODULES = [
    "jpanocal.equirect",
    "jpanocal.poses",
    "jpanocal.stretch",
    "jpanocal.warp",
    "jpanocal.neighbors",
    "jpanocal.normals",
    "jpanocal.losses",
    "jpanocal.metrics",
    "jpanocal.augment",
]
PRESENT = [m for m in MODULES if importlib.util.find_spec(m) is not None]
jaxtyping.install_import_hook(PRESENT, "beartype.beartype")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

H, W = 8, 16
DEPTH = jnp.asarray(np.random.default_rng(0).uniform(1, 3, (H, W)), jnp.float32)
IMAGE = jnp.asarray(np.random.default_rng(1).uniform(0, 1, (H, W, 3)), jnp.float32)


def smoke_equirect():
    from jpanocal import equirect as eq

    pts = eq.backproject(DEPTH)
    eq.project(pts, H, W)
    eq.project(pts.reshape(-1, 3), H, W)
    eq.sample(IMAGE, jnp.zeros(5), jnp.ones(5))
    eq.sample(DEPTH, jnp.zeros((2, 3)), jnp.ones((2, 3)))
    eq.valid_depth(DEPTH)
    jax.jit(eq.backproject)(DEPTH)
    jax.vmap(eq.backproject)(jnp.stack([DEPTH, DEPTH]))


def smoke_poses():
    from jpanocal import poses

    R, t = poses.sample_pose(jax.random.key(0))
    poses.transform(jnp.zeros((H, W, 3)), R, t)
    poses.invert(R, t)
    poses.rotation_from_ypr(0.3, 0.1, -0.2)
    jax.vmap(poses.sample_pose)(jax.random.split(jax.random.key(1), 3))


def smoke_stretch():
    from jpanocal import stretch

    stretch.stretch_image(IMAGE, 1.25)
    stretch.stretch_image(np.asarray(IMAGE), jnp.float32(0.8), parity=True)
    stretch.stretch_depth(DEPTH, 0.64)
    stretch.stretch_depth(np.asarray(DEPTH), 1.5625, parity=True)
    stretch.source_rows(H, 1.2)
    stretch.range_factor(H, 0.8)
    jax.jit(stretch.stretch_depth)(DEPTH, jnp.float32(1.3))
    jax.vmap(stretch.stretch_image)(jnp.stack([IMAGE, IMAGE]), jnp.asarray([0.8, 1.25]))


def smoke_warp():
    from jpanocal import warp

    R, t = jnp.eye(3), jnp.asarray([0.1, 0.0, 0.0])
    warp.warp(IMAGE, DEPTH, R, t)
    warp.warp(IMAGE, DEPTH, R, t, mode="soft", wrap=True)
    warp.warp(
        np.asarray(IMAGE),
        np.asarray(DEPTH),
        np.eye(3, dtype=np.float32),
        np.zeros(3, np.float32),
        mode="zbuffer",
    )
    warp.warp(IMAGE, DEPTH, R, t, mode="zbuffer", footprint=1)
    jax.jit(warp.warp, static_argnames=("mode",))(IMAGE, DEPTH, R, t, mode="zbuffer")


def smoke_metrics():
    from jpanocal import metrics

    m = metrics.depth_metrics(DEPTH, DEPTH * 1.1)
    metrics.depth_metrics(np.asarray(DEPTH), np.asarray(DEPTH), mask=np.ones((H, W), bool))
    metrics.aggregate([m, m])
    metrics.aggregate(
        jax.vmap(metrics.depth_metrics)(jnp.stack([DEPTH] * 2), jnp.stack([DEPTH] * 2))
    )


def smoke_augment():
    from jpanocal import augment

    if not hasattr(augment, "synthesize"):
        return
    key = jax.random.key(0)
    augment.scene_scale(DEPTH)
    augment.scene_scale(np.asarray(DEPTH), trigger="mean")
    augment.synthesis_params(key, DEPTH)
    for d in (DEPTH * 0.5, DEPTH, DEPTH * 4):
        augment.synthesize(key, IMAGE, d)
    augment.synthesize(key, IMAGE, DEPTH, direction="paper", mode="zbuffer")
    jax.vmap(augment.synthesize)(
        jax.random.split(key, 2), jnp.stack([IMAGE] * 2), jnp.stack([DEPTH] * 2)
    )


def main() -> int:
    for module in PRESENT:
        fn = globals().get("smoke_" + module.rsplit(".", 1)[1])
        if fn is not None:
            fn()
            print("checked", module)
    return 0


if __name__ == "__main__":
    sys.exit(main())
