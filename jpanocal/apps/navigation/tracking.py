"""Pose tracking: noisy odometry, pose composition and correlative scan matching.

The paper's agent estimates its pose with a learned network
``p̂_t = C_Φ(L̂_{t−1}, L̂_t, o_t)`` (Active Neural SLAM). Here that network is replaced by
**scan matching, which is not learned**: :func:`match` searches small ``(x, y, θ)``
offsets around the odometry reading ``o_t`` for the rigid motion that best lays the
current local map's occupied cells onto the previous local map (a correlative search,
Olson 2009, all candidates scored at once), with a Gaussian prior that pulls the answer
towards the odometry. Two stages: a coarse grid, then a grid ``refine`` times finer
around the coarse winner. With too few occupied cells in either map the odometry is
returned unchanged.

Relative motions ``(dx, dy, dθ)`` are expressed in the frame of the earlier pose:
``compose(p, relative(p, q)) == q``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal.apps.navigation.scene import GridSpec

__all__ = [
    "OdometryNoise",
    "TrackConfig",
    "compose",
    "match",
    "odometry",
    "relative",
    "wrap_angle",
]


def wrap_angle(a: Float[ArrayLike, "*n"]) -> Float[Array, "*n"]:
    """Angles into ``[−π, π)``."""
    return jnp.mod(jnp.asarray(a) + jnp.pi, 2 * jnp.pi) - jnp.pi


def compose(pose: Float[ArrayLike, "3"], delta: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """``pose ⊕ delta``: the pose reached by the motion ``delta`` (in ``pose``'s frame)."""
    p, d = jnp.asarray(pose, jnp.float32), jnp.asarray(delta, jnp.float32)
    c, s = jnp.cos(p[2]), jnp.sin(p[2])
    return jnp.stack(
        [p[0] + c * d[0] - s * d[1], p[1] + s * d[0] + c * d[1], wrap_angle(p[2] + d[2])]
    )


def relative(pose: Float[ArrayLike, "3"], other: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """The motion from ``pose`` to ``other`` in ``pose``'s frame (inverse of :func:`compose`)."""
    p, q = jnp.asarray(pose, jnp.float32), jnp.asarray(other, jnp.float32)
    c, s = jnp.cos(p[2]), jnp.sin(p[2])
    dx, dy = q[0] - p[0], q[1] - p[1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(q[2] - p[2])])


@dataclass(frozen=True)
class OdometryNoise:
    """Gaussian noise of the odometry sensor, per action (standard deviations).

    ``forward``: metres along and across the heading, scaled by the distance actually
    moved over the nominal 0.25 m step (a blocked move reads ~0). ``rotation``: radians,
    added to every action's heading change.
    """

    forward: float = 0.02
    rotation: float = math.radians(1.0)


def odometry(
    key: jax.Array,
    motion: Float[ArrayLike, "3"],
    *,
    noise: OdometryNoise = OdometryNoise(),
    step: float = 0.25,
) -> Float[Array, "3"]:
    """The odometry reading ``o_t`` of the true ``motion`` (:func:`relative`) plus noise."""
    m = jnp.asarray(motion, jnp.float32)
    moved = jnp.sqrt(m[0] ** 2 + m[1] ** 2) / step
    eps = jax.random.normal(key, (3,), jnp.float32)
    scale = jnp.stack([noise.forward * moved, noise.forward * moved, noise.rotation])
    return m + eps * scale


@dataclass(frozen=True)
class TrackConfig:
    """The correlative search: half-widths and steps of the coarse grid, the refinement.

    ``prior`` weighs the odometry prior ``(δx² + δy²)/xy_range² + δθ²/theta_range²``
    against the match score (the mean blurred occupancy under the current cells, in
    [0, 1]). ``max_points``: occupied cells of the current map used (the most certain).
    """

    xy_range: float = 0.15
    xy_step: float = 0.05
    theta_range: float = math.radians(6.0)
    theta_step: float = math.radians(1.5)
    refine: int = 3
    prior: float = 0.05
    blur: float = 1.0  # cells, σ of the Gaussian blur of the previous map
    max_points: int = 1024
    min_points: int = 30


def _blur(m, sigma: float):
    r = max(1, int(math.ceil(3 * sigma)))
    x = jnp.arange(-r, r + 1, dtype=jnp.float32)
    k = jnp.exp(-0.5 * (x / sigma) ** 2)
    k = k / jnp.sum(k)
    m = jax.vmap(lambda row: jnp.convolve(row, k, mode="same"))(m)
    return jax.vmap(lambda col: jnp.convolve(col, k, mode="same"), in_axes=1, out_axes=1)(m)


def _offsets(half: float, step: float) -> Float[Array, " k"]:
    n = int(round(half / step))
    return jnp.arange(-n, n + 1, dtype=jnp.float32) * step


def _score(field, grid: GridSpec, pts, wts, deltas):
    """Mean of ``field`` under ``pts (K, 2)`` moved by each candidate ``deltas (C, 3)``."""
    c, s = jnp.cos(deltas[:, 2:3]), jnp.sin(deltas[:, 2:3])
    x = c * pts[None, :, 0] - s * pts[None, :, 1] + deltas[:, 0:1]
    y = s * pts[None, :, 0] + c * pts[None, :, 1] + deltas[:, 1:2]
    col = (x - grid.origin[0]) / grid.resolution - 0.5
    row = (y - grid.origin[1]) / grid.resolution - 0.5
    vals = jax.scipy.ndimage.map_coordinates(field, [row, col], order=1, mode="constant", cval=0.0)
    return jnp.sum(vals * wts[None], -1) / jnp.maximum(jnp.sum(wts), 1.0)


def _search(field, grid, pts, wts, centre, odo, config: TrackConfig, scale: float):
    dx = _offsets(config.xy_range, config.xy_step) / scale
    dt = _offsets(config.theta_range, config.theta_step) / scale
    gx, gy, gt = jnp.meshgrid(dx, dx, dt, indexing="ij")
    cand = centre[None] + jnp.stack([gx.ravel(), gy.ravel(), gt.ravel()], -1)
    off = cand - odo[None]
    prior = (off[:, 0] ** 2 + off[:, 1] ** 2) / config.xy_range**2
    prior = prior + off[:, 2] ** 2 / config.theta_range**2
    objective = _score(field, grid, pts, wts, cand) - config.prior * prior
    best = jnp.argmax(objective)
    return cand[best], objective[best]


def match(
    previous: Bool[ArrayLike, "n n"],
    current: Bool[ArrayLike, "n n"],
    odometry: Float[ArrayLike, "3"],
    *,
    grid: GridSpec,
    config: TrackConfig = TrackConfig(),
) -> tuple[Float[Array, "3"], Float[Array, ""], Bool[Array, ""]]:
    """The motion between two local maps on ``grid``: ``(estimate, score, matched)``.

    ``previous``, ``current``: occupied cells of L̂_{t−1} and L̂_t (each in its own
    agent frame); ``odometry``: the reading ``o_t``, the search's centre and prior mean.
    ``matched`` is False (and the estimate is the odometry) when either map has fewer
    than ``config.min_points`` occupied cells.
    """
    prev = jnp.asarray(previous)
    cur = jnp.asarray(current).ravel()
    odo = jnp.asarray(odometry, jnp.float32)
    k = min(config.max_points, cur.shape[0])
    _, idx = jax.lax.top_k(cur.astype(jnp.float32), k)
    wts = cur[idx].astype(jnp.float32)
    centres = grid.centres().reshape(-1, 2)
    pts = centres[idx]
    field = _blur(prev.astype(jnp.float32), config.blur)
    coarse, _ = _search(field, grid, pts, wts, odo, odo, config, 1.0)
    fine, score = _search(field, grid, pts, wts, coarse, odo, config, float(config.refine))
    enough = (jnp.sum(wts) >= config.min_points) & (jnp.sum(prev) >= config.min_points)
    est = jnp.where(enough, fine, odo)
    return est.at[2].set(wrap_angle(est[2])), score, enough
