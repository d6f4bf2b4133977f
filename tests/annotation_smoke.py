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

    stretch.stretch_image(np.asarray(IMAGE), 1.25)
    stretch.stretch_depth(DEPTH, jnp.float32(0.64), parity=True)
    jax.jit(stretch.stretch_depth)(np.asarray(DEPTH), jnp.float32(1.3))


def smoke_warp():
    from jpanocal import warp

    R, t = np.eye(3, dtype=np.float32), np.asarray([0.1, 0.0, 0.0], np.float32)
    warp.warp(np.asarray(IMAGE), np.asarray(DEPTH), R, t)
    jax.jit(warp.warp, static_argnames=("mode",))(IMAGE, DEPTH, jnp.asarray(R), t, mode="zbuffer")


def smoke_metrics():
    from jpanocal import metrics

    m = metrics.depth_metrics(DEPTH, np.asarray(DEPTH) * 1.1, mask=np.ones((H, W), bool))
    metrics.aggregate([m, m], pooling="pixel")


def smoke_augment():
    from jpanocal import augment

    if not hasattr(augment, "synthesize"):
        return
    key = jax.random.key(0)
    augment.scene_scale(np.asarray(DEPTH), trigger="mean")
    augment.synthesis_params(key, DEPTH)
    jax.jit(augment.synthesize)(key, IMAGE, DEPTH)


def main() -> int:
    for module in PRESENT:
        fn = globals().get("smoke_" + module.rsplit(".", 1)[1])
        if fn is not None:
            fn()
            print("checked", module)
    return 0


if __name__ == "__main__":
    sys.exit(main())
