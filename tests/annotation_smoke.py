"""Run good inputs through the pure-function modules with jaxtyping + beartype on.

Executed in a subprocess by ``test_annotations.py`` (the hook has to be installed
before the modules are first imported). Each ``smoke_<module>`` function exercises
the public functions of one module; add one when a module lands.
"""

from __future__ import annotations

import importlib.util
import sys

import beartype  # noqa: F401  (the hook's typechecker, named as a string below)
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
    "jpanocal.shifts",
    "jpanocal.data.synthetic",
    "jpanocal.models.unet",
    "jpanocal.predict",
    "jpanocal.apps.localization",
    "jpanocal.apps.navigation",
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
    poses.rotation_from_ypr(0.3, pitch=0.1, roll=-0.2)
    jax.vmap(poses.sample_pose)(jax.random.split(jax.random.key(1), 3))


def smoke_unet():
    from jpanocal.models import unet

    x = jnp.zeros((2, 32, 64, 5))
    unet.antialiased_max_pool(x)
    unet.upsample_bilinear2x(x)
    model = unet.create_model("tiny")
    variables = unet.init_variables(jax.random.key(0), model, h=32, w=32)
    # Under jit (the checks run at trace time): eagerly every op of the network is
    # dispatched and compiled one by one (9 s instead of 1.5 s).
    jax.jit(model.apply)(variables, jnp.zeros((1, 32, 32, 3)))


def smoke_stretch():
    from jpanocal import stretch

    stretch.stretch_image(np.asarray(IMAGE), 1.25)
    stretch.stretch_depth(DEPTH, jnp.float32(0.64), parity=True)
    jax.jit(stretch.stretch_depth)(np.asarray(DEPTH), jnp.float32(1.3))
    stretch.scene_scale(DEPTH)
    stretch.scene_scale(np.asarray(DEPTH), trigger="mean", delta=(1.0, 2.5))


def smoke_warp():
    from jpanocal import warp

    R, t = np.eye(3, dtype=np.float32), np.asarray([0.1, 0.0, 0.0], np.float32)
    warp.warp(np.asarray(IMAGE), np.asarray(DEPTH), R, t)
    jax.jit(warp.warp, static_argnames=("mode",))(IMAGE, DEPTH, jnp.asarray(R), t, mode="zbuffer")


def smoke_metrics():
    from jpanocal import metrics

    m = metrics.depth_metrics(DEPTH, np.asarray(DEPTH) * 1.1, mask=np.ones((H, W), bool))
    metrics.aggregate([m, m], pooling="pixel")


def smoke_synthetic():
    from jpanocal.data import synthetic as S

    spec = S.box_room(
        (-2.0, -1.0, 0.0),
        (2.0, 1.0, 2.5),
        [(0.0, 0.0, 1.2)],
        boxes=[((0.5, -0.3, 0.0), (1.0, 0.3, 0.7))],
    )
    # render itself is checked under jit only: eagerly it compiles ~300 ops one by one.
    S.render_depth(spec, jnp.asarray(0), H, W)
    jax.jit(S.render, static_argnames=("h", "w", "samples"))(spec, 0, h=H, w=W, samples=1)
    room = S.sample_room(jax.random.key(0), "rotation", n_cameras=2)
    S.render_jit(room, 1, h=H, w=W, samples=1)
    S.make_panoramas("speckle", n_rooms=1, cameras_per_room=1, h=H, w=W, samples=1)


def smoke_augment():
    from jpanocal import augment

    key = jax.random.key(0)
    augment.scene_scale(np.asarray(DEPTH), trigger="mean")
    augment.synthesis_params(key, DEPTH)
    jax.jit(augment.synthesize)(key, IMAGE, DEPTH)


def smoke_shifts():
    from jpanocal import shifts

    key = jax.random.key(0)
    shifts.low_light(IMAGE)
    shifts.white_balance(np.asarray(IMAGE))
    shifts.gamma(IMAGE)
    for fn in (shifts.speckle, shifts.gaussian, shifts.salt_pepper):
        fn(key, IMAGE)
        fn(key, IMAGE, backend="jax")
    for domain in ("source", "low_light", "salt_pepper", "rotation"):
        shifts.apply_shift(key, IMAGE, domain)


def smoke_neighbors():
    from jpanocal import neighbors

    pts = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (40, 3)), jnp.float32)
    for method in ("blockwise", "kdtree"):
        neighbors.knn(pts, pts[:30], 3, ref_mask=jnp.ones(30, bool), method=method)
    neighbors.knn(np.asarray(pts), np.asarray(pts), 1)
    ok = jnp.ones(40, bool)
    neighbors.knn_indices_many([(pts, pts, ok, 3), (pts, pts[:30], ok[:30], 2)], method="kdtree")


def smoke_normals():
    from jpanocal import equirect, normals

    pts = equirect.backproject(DEPTH)
    normals.estimate_normals(pts.reshape(-1, 3), k=5, mask=jnp.ones(H * W, bool))
    normals.grid_normals(pts)
    normals.smallest_eigenvector(jnp.eye(3))


def smoke_losses():
    from jpanocal import equirect, losses

    pts = equirect.backproject(DEPTH).reshape(-1, 3)
    R, t = jnp.eye(3), jnp.zeros(3)
    m = jnp.ones(H * W, bool)
    losses.chamfer_loss(pts, R, t, pts, m, direction="symmetric")
    losses.chamfer_terms(pts, R, t, pts, m, src_mask=m)
    losses.normal_loss(pts, R, t, pts, m, k=5)
    losses.normal_terms(pts, R, t, pts, m, k=5)
    losses.chamfer_and_normal_loss(pts, R, t, pts, m, src_mask=m, k=5)
    ks, active = losses.stretch_factors(DEPTH)
    losses.stretch_loss(DEPTH, jnp.stack([DEPTH, DEPTH]), ks, active=active)
    losses.flip_loss(DEPTH, DEPTH)
    pm = losses.random_patch_mask(jax.random.key(0), H, W)
    losses.mask_loss(DEPTH, DEPTH, pm)
    losses.pseudo_label_loss(DEPTH, jnp.stack([DEPTH] * 4), jnp.arange(4))
    losses.photometric_loss(IMAGE, IMAGE, pm)


def smoke_predict():
    import tempfile
    from pathlib import Path

    import flax.linen as nn

    from jpanocal import predict
    from jpanocal.data import io

    class Dense(nn.Module):  # predict_folder takes any network; this one compiles at once
        @nn.compact
        def __call__(self, x, train: bool = False):
            return nn.relu(nn.Dense(1)(x)[..., 0])

    pts, cols = predict.point_cloud(DEPTH, IMAGE)
    predict.point_cloud(np.asarray(DEPTH), np.asarray(IMAGE))
    predict.native_size(None)
    predict.resolve_size({"h": 64, "w": 128}, h=None, w=None)
    with tempfile.TemporaryDirectory() as tmp:
        predict.write_ply(Path(tmp) / "a.ply", pts, cols)
        predict.write_ply(str(Path(tmp) / "b.ply"), np.asarray(pts), np.asarray(cols))
        io.write_rgb(Path(tmp) / "in" / "p.png", np.zeros((H, W, 3), np.float32))
        paths = predict.list_images(Path(tmp) / "in")
        predict.check_panoramas(paths)
        model = Dense()
        variables = model.init(jax.random.key(0), jnp.zeros((1, H, W, 3)))
        predict.predict_folder(
            model, variables, paths, out=Path(tmp) / "out", h=H, w=W, ply=True, progress=False
        )


def smoke_localization():
    from jpanocal.apps import localization as L

    rng = np.random.default_rng(3)
    b = rng.normal(size=(16, 3)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    p = 2 * b
    eye, zero = np.eye(3, dtype=np.float32), np.zeros(3, np.float32)

    def solvers(b, p):
        # Under one jit (the checks run at trace time): eagerly the SVDs and the LM loop
        # are dispatched op by op (~15 s); RANSAC kept tiny to compile fast.
        L.angular_errors(b, p, eye, zero)
        L.dlt_pose(b, p, weights=jnp.ones(16, bool))
        L.upright_pose(b[:3], p[:3])
        L.translation_given_rotation(b, p, eye)
        L.refine_pose(b, p, eye, zero, iterations=1)
        L.global_descriptor(IMAGE)
        L.global_descriptor(IMAGE, mask=jnp.ones((H, W), bool), scales=1)
        return L.ransac_pose(jax.random.key(0), b, p, hypotheses=4, iterations=1)

    jax.jit(solvers)(b, p)
    f = L.local_features(np.asarray(IMAGE))
    L.match_features(f, L.empty_features())
    L.build_map(IMAGE, DEPTH)
    config = L.DatabaseConfig(n_translations=2, n_rotations=1, margin=0.0, clearance=0.1)
    L.sample_view_poses(np.asarray(DEPTH), config=config)
    L.view_points(np.zeros((2, 2), np.float32), DEPTH, eye, zero)
    db = L.build_database(IMAGE, DEPTH, config=config)
    L.retrieve(db, np.zeros(db.descriptors.shape[1], np.float32), top_k=1)
    L.bearings(np.zeros((2, 2), np.float32), H, W)
    L.localize(np.asarray(IMAGE), np.asarray(IMAGE), np.asarray(DEPTH), database=db)
    L.pose_errors(eye, zero, eye, zero)
    L.summarize_localization([0.1], [1.0], [True])
    L.relative_pose(zero, eye, zero + 1, eye)


def smoke_navigation():
    import math

    import jpanocal.apps.navigation as N

    plan = N.floor_plan(
        [((0.0, 0.0, 0.0), (3.0, 2.5, 2.5)), ((2.9, 0.8, 0.0), (4.0, 1.8, 2.1))],
        obstacles=[((1.8, 1.8, 0.0), (2.4, 2.5, 0.8))],
    )
    pose = jnp.asarray([1.0, 1.2, 0.3], jnp.float32)
    cfg = N.MapConfig(resolution=0.1, max_range=2.0)
    image, depth = jax.jit(N.render, static_argnames=("h", "w", "samples"))(
        plan, pose, h=H, w=W, samples=1
    )
    jax.jit(N.render_depth, static_argnames=("h", "w"))(plan, pose, h=H, w=W)
    occ, free = jax.jit(N.local_map, static_argnames=("config",))(depth, config=cfg)
    grid = N.GridSpec((0.0, 0.0), (30, 40), 0.1)
    N.to_global(occ, free, pose, grid=grid, config=cfg)
    g = N.integrate(jnp.zeros((30, 40)), occ, free, pose, grid=grid, config=cfg)
    loc = N.local_grid(cfg)
    jax.jit(N.match, static_argnames=("grid",))(occ, occ, jnp.zeros(3), grid=loc)
    N.move(plan, pose, jnp.asarray(N.FORWARD), radius=0.18, turn=math.radians(10.0))
    N.collides(plan, pose[:2], radius=0.18)
    N.inside(plan, jnp.zeros((4, 2)))
    N.free_space(plan, grid)
    N.compose(pose, N.relative(pose, pose))
    N.odometry(jax.random.key(0), jnp.zeros(3))
    N.wrap_angle(jnp.asarray(4.0))
    free_t, occ_t = N.true_occupancy(plan, grid)
    N.map_metrics(np.asarray(g), free_t, occ_t, free_t | occ_t, resolution=0.1)


def main() -> int:
    import time

    for module in PRESENT:
        fn = globals().get("smoke_" + module.rsplit(".", 1)[1])
        if fn is not None:
            t = time.perf_counter()
            fn()
            print("checked", module, f"({time.perf_counter() - t:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
