"""Query panoramas with known poses in the synthetic world (the evaluation's ground truth).

A synthetic room (:class:`jpanocal.data.synthetic.RoomSpec`) renders from any camera, so
queries are drawn at chosen poses near a reference camera, as the paper draws queries
"within δ of the reference" (Sec. 5.3, Table B.4) from a dataset's posed panoramas.

World and camera frames: ``cam_rot`` maps a camera's panorama rays into the world
(Z up), so a point ``p`` of camera ``c`` is at ``R_c p + c`` in the world, and the pose
of a query ``q`` relative to the reference ``r`` (``poses.transform`` convention) is
``R = R_qᵀ R_r``, ``t = R_qᵀ (c_r − c_q)`` (:func:`relative_pose`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import numpy as np
from jaxtyping import ArrayLike, Float

from jpanocal.data.synthetic import RoomSpec, render_jit

__all__ = [
    "Queries",
    "free_in_room",
    "key_generator",
    "query_poses",
    "relative_pose",
    "render_at",
    "sample_queries",
]


class Queries(NamedTuple):
    """Queries near one reference camera: ``images (n, h, w, 3)``, ``depths (n, h, w)``,
    ``R (n, 3, 3)``, ``t (n, 3)`` reference → query, ``centres (n, 3)`` and
    ``rotations (n, 3, 3)`` in the world, ``distances (n,)`` metres from the reference."""

    images: Float[np.ndarray, "n h w 3"]
    depths: Float[np.ndarray, "n h w"]
    R: Float[np.ndarray, "n 3 3"]
    t: Float[np.ndarray, "n 3"]
    centres: Float[np.ndarray, "n 3"]
    rotations: Float[np.ndarray, "n 3 3"]
    distances: Float[np.ndarray, " n"]


def relative_pose(
    ref_centre: Float[ArrayLike, "3"],
    ref_rotation: Float[ArrayLike, "3 3"],
    centre: Float[ArrayLike, "3"],
    rotation: Float[ArrayLike, "3 3"],
) -> tuple[Float[np.ndarray, "3 3"], Float[np.ndarray, "3"]]:
    """``(R, t)`` mapping the reference camera's points into the query camera's frame."""
    Rr = np.asarray(ref_rotation, np.float64)
    Rq = np.asarray(rotation, np.float64)
    cr = np.asarray(ref_centre, np.float64)
    cq = np.asarray(centre, np.float64)
    return (Rq.T @ Rr).astype(np.float32), (Rq.T @ (cr - cq)).astype(np.float32)


def key_generator(key: jax.Array) -> np.random.Generator:
    """A NumPy generator seeded by the data of a JAX ``key`` (typed, or a raw uint32 key)."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)  # a typed key; a raw uint32 key is its own data
    return np.random.default_rng(np.asarray(key, np.uint32).ravel().tolist())


def query_poses(
    ref_centre: Float[ArrayLike, "3"],
    ref_rotation: Float[ArrayLike, "3 3"],
    centres: Float[ArrayLike, "n 3"],
    yaws: Float[ArrayLike, " n"],
) -> tuple[
    Float[np.ndarray, "n 3 3"],
    Float[np.ndarray, "n 3 3"],
    Float[np.ndarray, "n 3"],
    Float[np.ndarray, " n"],
]:
    """Upright query cameras at ``centres`` with ``yaws`` (radians) near a reference:
    ``(Q, R, t, distances)``, float32: each query's rotation ``Rz(yaw)`` (camera → world),
    its pose relative to the reference (:func:`relative_pose`) and its distance to it."""
    C = np.asarray(centres, np.float32).reshape(-1, 3)
    rots = []
    for y in np.asarray(yaws, np.float64).ravel():
        cy, sy = math.cos(y), math.sin(y)
        rots.append(np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]))
    Q = np.asarray(rots, np.float32).reshape(-1, 3, 3)
    poses = [relative_pose(ref_centre, ref_rotation, c, q) for c, q in zip(C, Q, strict=True)]
    R = np.stack([p[0] for p in poses]) if poses else np.zeros((0, 3, 3), np.float32)
    t = np.stack([p[1] for p in poses]) if poses else np.zeros((0, 3), np.float32)
    c_ref = np.asarray(ref_centre, np.float64).astype(np.float32)
    dist = np.linalg.norm(C - c_ref[None], axis=-1).astype(np.float32)
    return Q, R, t, dist


def free_in_room(spec: RoomSpec, point: Float[ArrayLike, "3"], *, margin: float = 0.3) -> bool:
    """Whether ``point`` is inside the room, ``margin`` from its walls, floor and ceiling,
    and ``margin`` outside every piece of furniture."""
    p = np.asarray(point, np.float64)
    lo, hi = np.asarray(spec.room_lo), np.asarray(spec.room_hi)
    if np.any(p < lo + margin) or np.any(p > hi - margin):
        return False
    for b_lo, b_hi, ok in zip(spec.box_lo, spec.box_hi, spec.box_valid, strict=True):
        if ok and np.all(p > np.asarray(b_lo) - margin) and np.all(p < np.asarray(b_hi) + margin):
            return False
    return True


def render_at(
    spec: RoomSpec,
    centres: Float[ArrayLike, "n 3"],
    rotations: Float[ArrayLike, "n 3 3"],
    *,
    h: int,
    w: int,
    samples: int = 4,
) -> tuple[Float[np.ndarray, "n h w 3"], Float[np.ndarray, "n h w"]]:
    """Render ``spec`` from arbitrary cameras: images ``(n, h, w, 3)`` and depths."""
    c = np.asarray(centres, np.float32).reshape(-1, 3)
    r = np.asarray(rotations, np.float32).reshape(-1, 3, 3)
    posed = dataclasses.replace(spec, cam_pos=c, cam_rot=r)
    out = [render_jit(posed, i, h=h, w=w, samples=samples) for i in range(len(c))]
    if not out:
        return np.zeros((0, h, w, 3), np.float32), np.zeros((0, h, w), np.float32)
    return (
        np.stack([np.asarray(o[0]) for o in out]).astype(np.float32),
        np.stack([np.asarray(o[1]) for o in out]).astype(np.float32),
    )


def sample_queries(
    key: jax.Array,
    spec: RoomSpec,
    reference: int,
    *,
    n: int,
    max_distance: float,
    min_distance: float = 0.0,
    height_jitter: float = 0.15,
    margin: float = 0.3,
    h: int,
    w: int,
    samples: int = 4,
    tries: int = 2000,
) -> Queries:
    """``n`` upright queries within ``[min_distance, max_distance]`` m of camera ``reference``.

    Centres are uniform over the area of the annulus around the reference in the
    horizontal plane, at the reference's height ± ``height_jitter``, redrawn until
    :func:`free_in_room` (and the 3D distance is within the band); yaws are uniform in
    [−π, π) (any yaw). At most ``tries`` draws: a room too small for the band gives fewer
    queries. Deterministic in ``key`` (NumPy generator seeded by its data).
    """
    rng = key_generator(key)
    c_ref = np.asarray(spec.cam_pos, np.float64)[reference]
    R_ref = np.asarray(spec.cam_rot, np.float64)[reference]
    centres, yaws = [], []
    for _ in range(tries):
        if len(centres) == n:
            break
        rad = math.sqrt(rng.uniform(min_distance**2, max_distance**2))
        ang = rng.uniform(-math.pi, math.pi)
        c = c_ref + np.array(
            [rad * math.cos(ang), rad * math.sin(ang), rng.uniform(-height_jitter, height_jitter)]
        )
        dist = float(np.linalg.norm(c - c_ref))
        if not (min_distance <= dist <= max_distance) or not free_in_room(spec, c, margin=margin):
            continue
        centres.append(c)
        yaws.append(rng.uniform(-math.pi, math.pi))
    C = np.asarray(centres, np.float32).reshape(-1, 3)
    Q, R, t, dist = query_poses(c_ref, R_ref, C, np.asarray(yaws, np.float64))
    images, depths = render_at(spec, C, Q, h=h, w=w, samples=samples)
    return Queries(images, depths, R, t, C, Q, dist)
