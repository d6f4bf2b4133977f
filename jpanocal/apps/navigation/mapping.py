"""Occupancy grid maps from panoramic depth: the local map L̂_t, the global map G_t, metrics.

* :func:`local_map`: the egocentric top-down grid of one panorama (paper §4.1). Points of
  ``B(D̂)`` between ``floor_margin`` and ``agent_height`` above the floor are obstacles
  (walls, furniture) when at least ``min_stack`` points of their panorama column share
  their horizontal range: vertical surfaces stack up in a column, while a floor whose
  depth is slightly wrong scatters across ranges and would otherwise wall the agent in
  (with predicted depth this made every start look enclosed). Lower points are floor. Per panorama column (azimuth) the free range
  is the nearest obstacle's horizontal distance, or, where the column sees no obstacle
  within ``max_range``, the farthest floor point. A cell is **free** when it lies nearer
  than the free range of its azimuth (linearly interpolated between the two nearest
  columns when they agree within ``jump``), **occupied** when an obstacle point falls in
  it or it lies on the interpolated obstacle range (which closes the gaps that columns
  leave at range), and **unknown** otherwise. Vectorised over cells and pixels.
* :func:`to_global` / :func:`integrate`: the local map placed at a pose in a world grid;
  G_t accumulates log-odds (``l_occ`` per hit, ``l_free`` per free observation, clamped).
* :func:`map_metrics` (NumPy, SciPy): the 2D Chamfer distance between occupied cells, map
  MAE and PSNR against a ground-truth grid, over the cells either map observed.

The local grid is the agent's frame: x forward (the heading, panorama column ``w/2``),
y to the left, the agent at the centre (:func:`local_grid`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v
from jpanocal import equirect
from jpanocal.apps.navigation.scene import GridSpec

__all__ = [
    "MapConfig",
    "integrate",
    "local_grid",
    "local_map",
    "map_images",
    "map_metrics",
    "to_global",
]


@dataclass(frozen=True)
class MapConfig:
    """The sensor geometry and the map's resolution and log-odds. Lengths in metres.

    ``cam_height``: the camera above the floor. ``floor_margin``: points lower than this
    are floor. ``agent_height``: points higher than this are above the agent (ceilings,
    door lintels) and ignored. ``max_range``: horizontal range of the local map.

    ``floor``: where heights are measured from. ``"camera"``: ``cam_height`` below the
    camera, in the predicted depth's own scale. ``"estimate"`` (the default): the
    panorama's own floor, the median height of its valid points seen more than
    ``floor_elevation`` below the horizon (straight down a room's floor fills those
    rows), and heights in units of ``cam_height`` (a point's height is
    ``(z − z_floor) · cam_height / |z_floor|``). A depth network that is wrong in scale
    by a factor ``s`` puts the floor ``s · cam_height`` below the camera: with
    ``"camera"`` a shrunk prediction (s ≈ 0.6) lifts the floor into the obstacle band
    and walls the agent in; with ``"estimate"`` the obstacle band stays at the floor's
    true heights. Only heights use the estimate: horizontal ranges stay the
    prediction's, so a scale error still shows in the map (what calibration is
    measured on). Without a valid point below ``floor_elevation``, ``"camera"``'s level.
    """

    resolution: float = 0.05
    max_range: float = 4.0
    cam_height: float = 1.25
    floor_margin: float = 0.2
    agent_height: float = 1.5
    jump: float = 0.25  # columns farther apart in range than this are not interpolated
    min_stack: int = 3  # points of a column at one range that make a vertical surface
    stack_tol: float = 0.04  # their range tolerance, relative (plus half a cell)
    l_occ: float = 0.85  # log-odds of one hit (p = 0.70)
    l_free: float = -0.4  # log-odds of one free observation (p = 0.40)
    l_clamp: float = 6.0
    floor: str = "estimate"  # or "camera": heights from cam_height in the depth's scale
    floor_elevation: float = 50.0  # degrees below the horizon that see the floor

    def __post_init__(self):
        if self.floor not in ("estimate", "camera"):
            raise ValueError(f"expected floor in ('estimate', 'camera'), got {self.floor!r}")

    @property
    def local_cells(self) -> int:
        return 2 * int(math.ceil(self.max_range / self.resolution)) + 2


def local_grid(config: MapConfig) -> GridSpec:
    """The egocentric grid of :func:`local_map`: the agent at the centre."""
    n = config.local_cells
    half = n * config.resolution / 2
    return GridSpec((-half, -half), (n, n), config.resolution)


def _stacked(rho, candidate, config: MapConfig):
    """Candidates with at least ``min_stack`` candidates of their column (themselves
    included) at the same horizontal range (within ``stack_tol``·ρ + half a cell): points
    on vertical surfaces, which stack up in a column, unlike a horizontal surface (the
    floor, a table top) or the scatter of a wrong depth on the floor."""
    tol = config.stack_tol * rho + 0.5 * config.resolution
    near = jnp.abs(rho[:, None, :] - rho[None, :, :]) <= tol[:, None, :]  # (h, h, w)
    support = jnp.sum(near & candidate[None, :, :], axis=1)
    return candidate & (support >= config.min_stack)


def _heights(z_cam, d, valid, config: MapConfig):
    """Heights above the floor of points ``z_cam`` (m, camera frame, up) (``MapConfig.floor``)."""
    if config.floor == "camera":
        return z_cam + config.cam_height
    below = valid & (z_cam < -math.sin(math.radians(config.floor_elevation)) * d)
    z_floor = jnp.nanmedian(jnp.where(below, z_cam, jnp.nan))
    z_floor = jnp.where(jnp.any(below) & (z_floor < 0), z_floor, -config.cam_height)
    return (z_cam - z_floor) * (config.cam_height / -z_floor)


def _column_ranges(depth, config: MapConfig):
    """Per column: nearest obstacle range (inf if none), farthest floor range (0 if none);
    the points ``(h, w, 2)`` on the floor plane, their obstacle and floor masks."""
    d, valid = equirect.valid_depth(depth)
    p = equirect.backproject(d)
    z = _heights(p[..., 2], d, valid, config)
    rho = jnp.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
    seen = valid & (rho < config.max_range)
    band = seen & (z > config.floor_margin) & (z < config.agent_height)
    obstacle = _stacked(rho, band, config)
    floor = seen & (z <= config.floor_margin)
    d_obs = jnp.min(jnp.where(obstacle, rho, jnp.inf), axis=0)
    d_floor = jnp.max(jnp.where(floor, rho, 0.0), axis=0)
    return d_obs, d_floor, p[..., :2], obstacle, floor


def _at_columns(values, col, jump: float):
    """``values (w,)`` at continuous columns ``col`` (wrapping): linear between the two
    nearest columns where both are finite and closer than ``jump``, else the nearest."""
    w = values.shape[0]
    c0 = jnp.floor(col)
    f = col - c0
    i0 = jnp.mod(c0.astype(jnp.int32), w)
    a, b = values[i0], values[jnp.mod(i0 + 1, w)]
    smooth = jnp.isfinite(a) & jnp.isfinite(b) & (jnp.abs(a - b) < jump)
    lerp = (1 - f) * jnp.where(smooth, a, 0.0) + f * jnp.where(smooth, b, 0.0)
    return jnp.where(smooth, lerp, jnp.where(f < 0.5, a, b))


def _scatter(mask, ix, iy, n: int):
    """How many of the points ``mask`` selects fall in each cell of an ``(n, n)`` grid."""
    ok = mask & (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
    flat = jnp.where(ok, iy * n + ix, n * n)  # n·n: a dump slot, dropped below
    counts = jnp.zeros(n * n + 1, jnp.int32).at[flat.ravel()].add(1)
    return counts[:-1].reshape(n, n)


def local_map(
    depth: Float[ArrayLike, "h w"], *, config: MapConfig = MapConfig()
) -> tuple[Bool[Array, "n n"], Bool[Array, "n n"]]:
    """L̂_t of one upright panorama's depth: ``(occupied, free)`` on :func:`local_grid`.

    ``depth``: ``(h, w)`` metres, Euclidean ray length, 0 = invalid (ignored). A cell is
    occupied or free or neither (unknown), never both. All-invalid depth gives an empty
    map (everything unknown).
    """
    h, w = v.check_depth("depth", depth)
    grid = local_grid(config)
    d_obs, d_floor, pts, obstacle, floor = _column_ranges(jnp.asarray(depth, jnp.float32), config)
    has_obs = jnp.isfinite(d_obs)
    free_range = jnp.minimum(jnp.where(has_obs, d_obs, d_floor), config.max_range)
    xy = grid.centres()
    r = jnp.sqrt(jnp.sum(xy * xy, -1))
    az = jnp.arctan2(xy[..., 1], xy[..., 0])
    col = jnp.mod((jnp.pi - az) * w / (2 * jnp.pi) - 0.5, w)
    reach = _at_columns(free_range, col, config.jump)
    o_reach = _at_columns(d_obs, col, config.jump)
    res = config.resolution
    on_arc = jnp.isfinite(o_reach) & (jnp.abs(r - o_reach) <= 0.75 * res)
    # Every obstacle point marks its cell occupied; every floor point its cell free.
    ix = jnp.floor((pts[..., 0] - grid.origin[0]) / res).astype(jnp.int32)
    iy = jnp.floor((pts[..., 1] - grid.origin[1]) / res).astype(jnp.int32)
    occupied = (_scatter(obstacle, ix, iy, grid.shape[0]) > 0) | on_arc
    floor_seen = _scatter(floor, ix, iy, grid.shape[0]) > 0
    free = ((r < reach - 0.5 * res) | floor_seen) & ~occupied
    return occupied, free


def to_global(
    occupied: Bool[ArrayLike, "n n"],
    free: Bool[ArrayLike, "n n"],
    pose: Float[ArrayLike, "3"],
    *,
    grid: GridSpec,
    config: MapConfig = MapConfig(),
) -> tuple[Bool[Array, "ny nx"], Bool[Array, "ny nx"]]:
    """A local map placed at ``pose`` ``(x, y, θ)`` on the world ``grid`` (nearest cell)."""
    pose = jnp.asarray(pose, jnp.float32)
    loc = local_grid(config)
    xy = grid.centres() - pose[None, None, :2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    lx = c * xy[..., 0] + s * xy[..., 1]
    ly = -s * xy[..., 0] + c * xy[..., 1]
    n = loc.shape[0]
    ix = jnp.floor((lx - loc.origin[0]) / loc.resolution).astype(jnp.int32)
    iy = jnp.floor((ly - loc.origin[1]) / loc.resolution).astype(jnp.int32)
    ok = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
    ix, iy = jnp.clip(ix, 0, n - 1), jnp.clip(iy, 0, n - 1)
    return ok & jnp.asarray(occupied)[iy, ix], ok & jnp.asarray(free)[iy, ix]


def integrate(
    log_odds: Float[ArrayLike, "ny nx"],
    occupied: Bool[ArrayLike, "n n"],
    free: Bool[ArrayLike, "n n"],
    pose: Float[ArrayLike, "3"],
    *,
    grid: GridSpec,
    config: MapConfig = MapConfig(),
) -> Float[Array, "ny nx"]:
    """G_t = clip(G_{t−1} + log-odds of L̂_t placed at ``pose``)."""
    occ, fr = to_global(occupied, free, pose, grid=grid, config=config)
    update = jnp.where(occ, config.l_occ, jnp.where(fr, config.l_free, 0.0))
    return jnp.clip(jnp.asarray(log_odds) + update, -config.l_clamp, config.l_clamp)


# ----------------------------------------------------------------------------
# Ground truth and metrics (NumPy on the host)
# ----------------------------------------------------------------------------


def map_images(
    log_odds: np.ndarray, gt_free: np.ndarray, gt_occupied: np.ndarray, seen: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occupancy images in [0, 1] (0.5 = unknown) and the mask they are compared over.

    The estimate is ``sigmoid(G)``; the truth is 1 on ``gt_occupied`` and 0 on
    ``gt_free`` cells inside ``seen`` (what the same trajectory observes with true depth
    and poses), 0.5 elsewhere; the mask holds the cells either one observed.
    """
    log_odds = np.asarray(log_odds, np.float64)
    est = 1.0 / (1.0 + np.exp(-log_odds))
    seen = np.asarray(seen, bool)
    gt_free, gt_occ = np.asarray(gt_free, bool) & seen, np.asarray(gt_occupied, bool) & seen
    gt = np.full(est.shape, 0.5)
    gt[gt_free] = 0.0
    gt[gt_occ] = 1.0
    return est, gt, (log_odds != 0) | gt_free | gt_occ


def map_metrics(
    log_odds: np.ndarray,
    gt_free: np.ndarray,
    gt_occupied: np.ndarray,
    seen: np.ndarray,
    *,
    resolution: float,
) -> dict[str, float]:
    """Map quality of ``G`` (log-odds) against the truth, over the cells either observed.

    * ``chamfer`` (m): symmetric 2D Chamfer distance, the mean of the two directed mean
      nearest-neighbour distances between the estimate's occupied cells (G > 0) and the
      true occupied cells inside ``seen``, as 2D point sets (the supplement's "occupied
      regions as a 2D point cloud"); NaN when either set is empty;
    * ``mae`` and ``psnr`` (dB, peak 1) between the images of :func:`map_images`;
    * ``occupied_cells``, ``gt_occupied_cells``: the sizes of the two point sets.
    """
    from scipy.spatial import cKDTree

    est, gt, mask = map_images(log_odds, gt_free, gt_occupied, seen)
    err = (est - gt)[mask]
    mae = float(np.mean(np.abs(err))) if err.size else float("nan")
    mse = float(np.mean(err**2)) if err.size else float("nan")
    # A perfect map has MSE 0: cap PSNR at 120 dB rather than divide by zero.
    psnr = float(10 * np.log10(1.0 / max(mse, 1e-12))) if err.size else float("nan")
    a = np.argwhere(np.asarray(log_odds) > 0) * resolution
    b = np.argwhere(gt == 1.0) * resolution
    if len(a) and len(b):
        d_ab = cKDTree(b).query(a)[0]
        d_ba = cKDTree(a).query(b)[0]
        chamfer = float(0.5 * (d_ab.mean() + d_ba.mean()))
    else:
        chamfer = float("nan")
    return {
        "chamfer": chamfer,
        "mae": mae,
        "psnr": psnr,
        "occupied_cells": float(len(a)),
        "gt_occupied_cells": float(len(b)),
    }
