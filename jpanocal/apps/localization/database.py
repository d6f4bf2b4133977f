"""The map and the view database of map-free localization (paper Sec. 4.2, supplement).

* :func:`build_map`: the map is the reference panorama's point cloud ``B(D̂_ref)`` with
  its colours, in the reference camera's frame.
* :func:`sample_view_poses`: ``N_t`` camera centres drawn uniformly (a scrambled Halton
  sequence, so that a few dozen cover the box evenly) in the map's bounding box, shrunk by
  ``margin`` and kept in free space, times ``N_r`` yaws (gravity known).
* :func:`build_database`: each pose rendered from the map with :func:`jpanocal.warp.warp`,
  its global descriptor and local features, and for every keypoint the 3D map point read
  from the rendered depth.

Poses follow :func:`jpanocal.poses.transform`: a view's ``(R, t)`` maps reference-frame
points into the view's frame; its camera centre in the reference frame is ``−Rᵀ t``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float

from jpanocal import equirect
from jpanocal.apps.localization.features import (
    FEATURES,
    Features,
    global_descriptor,
    local_features,
)

__all__ = [
    "DatabaseConfig",
    "MapCloud",
    "ViewDatabase",
    "build_database",
    "build_map",
    "sample_view_poses",
    "view_points",
]


@dataclasses.dataclass(frozen=True)
class DatabaseConfig:
    """How the view database is built. The supplement uses ``n_translations=100`` and
    ``n_rotations=8``; the defaults are smaller for a CPU. ``n_rotations=1`` by default
    because here a yaw of the database camera changes nothing that the pipeline sees: a
    yaw of ``2π k / N_r`` (with ``N_r`` dividing ``w``) rolls the rendered view by whole
    columns, the global descriptor is invariant to that roll and the keypoints are
    detected across the seam, so rotated copies of a view are near-duplicates that fill
    the top-K with one translation (NetVLAD and SuperPoint on a perspective crop, the
    paper's, are not yaw-invariant; ours are).

    ``margin`` (m): the bounding box of the map (its 2nd–98th percentiles per axis) is
    shrunk by this on every side in x and y. ``height_range`` (m): camera heights relative
    to the reference camera. ``clearance`` (m): a centre must be this far in front of the
    surface that the reference sees in its direction, and this far from every map point.
    ``include_reference``: the first translation is the reference camera's own centre.
    ``render_mode``: :func:`jpanocal.warp.warp`'s mode. ``features``, ``max_features``:
    :func:`~jpanocal.apps.localization.features.local_features`. ``keep_images``: keep
    the rendered views (for figures).
    """

    n_translations: int = 32
    n_rotations: int = 1
    margin: float = 0.3
    height_range: tuple[float, float] = (-0.2, 0.2)
    clearance: float = 0.3
    include_reference: bool = True
    render_mode: str = "zbuffer"
    features: str = "sift"
    max_features: int = 1000
    seed: int = 0
    keep_images: bool = False

    def __post_init__(self):
        if self.n_translations < 0 or self.n_rotations < 1:
            raise ValueError(
                f"expected n_translations >= 0 and n_rotations >= 1, got "
                f"{self.n_translations} and {self.n_rotations}"
            )
        if self.features not in FEATURES:
            raise ValueError(f"expected features in {FEATURES}, got {self.features!r}")
        if self.render_mode not in ("soft", "zbuffer"):
            raise ValueError(f"expected render_mode 'soft' or 'zbuffer', got {self.render_mode!r}")
        if self.height_range[0] > self.height_range[1]:
            raise ValueError(
                f"expected height_range (lo, hi) with lo <= hi, got {self.height_range}"
            )


class MapCloud(NamedTuple):
    """The map ``B(D̂_ref)``: ``points (n, 3)`` metres in the reference frame and their
    ``colors (n, 3)``, valid pixels only."""

    points: Float[np.ndarray, "n 3"]
    colors: Float[np.ndarray, "n 3"]


class ViewDatabase(NamedTuple):
    """Synthetic views of one map.

    ``R (N, 3, 3)``, ``t (N, 3)``: reference → view; ``descriptors (N, d)``: global;
    ``features``: one :class:`Features` per view, ``points`` in the reference frame;
    ``images (N, h, w, 3)`` and ``masks (N, h, w)`` when kept (else None); ``h, w``: the
    views' size; ``timings``: seconds spent (render, global, local, total).
    """

    R: Float[np.ndarray, "N 3 3"]
    t: Float[np.ndarray, "N 3"]
    descriptors: Float[np.ndarray, "N d"]
    features: list[Features]
    images: Float[np.ndarray, "N h w 3"] | None
    masks: Bool[np.ndarray, "N h w"] | None
    h: int
    w: int
    timings: dict

    @property
    def size(self) -> int:
        return int(self.R.shape[0])


def build_map(ref_image: Float[ArrayLike, "h w 3"], ref_depth: Float[ArrayLike, "h w"]) -> MapCloud:
    """The coloured point cloud ``B(D_ref)`` of the valid pixels (depth > 0 and finite)."""
    img = np.asarray(ref_image, np.float32)
    depth, valid = equirect.valid_depth(jnp.asarray(ref_depth, jnp.float32))
    if img.shape[:2] != depth.shape:
        raise ValueError(f"expected ref_depth of shape {img.shape[:2]}, got {depth.shape}")
    pts = np.asarray(equirect.backproject(depth))
    valid = np.asarray(valid)
    return MapCloud(pts[valid].astype(np.float32), img[valid].astype(np.float32))


def _yaw(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)


def _free(centres, points, depth, clearance):
    """Centres in front of the reference's surface in their direction, off every point."""
    from scipy.spatial import cKDTree

    h, w = depth.shape
    row, col, rng = (np.asarray(a) for a in equirect.project(jnp.asarray(centres), h, w))
    r = np.clip(np.round(row).astype(int), 0, h - 1)
    c = np.mod(np.round(col).astype(int), w)
    surface = depth[r, c]
    ok = (surface > 0) & (rng + clearance < surface)
    if len(points):
        dist, _ = cKDTree(points).query(centres, k=1)
        ok &= dist > clearance
    return ok


def sample_view_poses(
    ref_depth: Float[ArrayLike, "h w"], *, config: DatabaseConfig | None = None
) -> tuple[Float[np.ndarray, "N 3 3"], Float[np.ndarray, "N 3"]]:
    """The ``N_t × N_r`` database poses ``(R, t)`` (reference → view), centres first.

    Centres are drawn from a scrambled Halton sequence (seed ``config.seed``), uniform
    in the shrunk bounding box, and kept when free (:class:`DatabaseConfig`); at most
    ``200 · N_t`` draws are tried, so a map with little free space gives fewer poses, and
    an empty or degenerate map gives none. Yaws are ``2π k / N_r``.
    """
    from scipy.stats import qmc

    cfg = config or DatabaseConfig()
    depth = np.asarray(equirect.valid_depth(jnp.asarray(ref_depth, jnp.float32))[0])
    pts = np.asarray(equirect.backproject(depth))[depth > 0]
    none = (np.zeros((0, 3, 3), np.float32), np.zeros((0, 3), np.float32))
    if cfg.n_translations < 1 or len(pts) < 4:
        return none
    lo = np.percentile(pts, 2, axis=0)
    hi = np.percentile(pts, 98, axis=0)
    lo[:2] += cfg.margin
    hi[:2] -= cfg.margin
    lo[2], hi[2] = cfg.height_range
    centres = [np.zeros(3)] if cfg.include_reference else []
    if np.all(hi[:2] > lo[:2]) and hi[2] >= lo[2]:
        draws = qmc.Halton(d=3, scramble=True, seed=cfg.seed).random(200 * cfg.n_translations)
        cand = lo + draws * (hi - lo)
        ok = _free(cand.astype(np.float32), pts, depth, cfg.clearance)
        centres += list(cand[ok][: cfg.n_translations - len(centres)])
    centres = np.asarray(centres[: cfg.n_translations], np.float32).reshape(-1, 3)
    Rs, ts = [], []
    for c in centres:
        for k in range(cfg.n_rotations):
            R = _yaw(2 * math.pi * k / cfg.n_rotations)
            Rs.append(R)
            ts.append(-R @ c)
    if not Rs:
        return none
    return np.stack(Rs).astype(np.float32), np.stack(ts).astype(np.float32)


@functools.cache
def _compiled(which: str, mode: str = "zbuffer"):
    # The host-side database builder's jits, built on first use (never at import), as
    # jpanocal.data.synthetic's render_jit: the builder is not traceable (scikit-image).
    from jpanocal import warp

    if which == "warp":
        return jax.jit(functools.partial(warp.warp, mode=mode))
    return jax.jit(lambda image, mask: global_descriptor(image, mask=mask))


def view_points(
    positions: Float[ArrayLike, "n 2"],
    depth: Float[ArrayLike, "h w"],
    R: Float[ArrayLike, "3 3"],
    t: Float[ArrayLike, "3"],
) -> Float[np.ndarray, "n 3"]:
    """Reference-frame points of keypoints ``(row, col)`` of a view with depth ``depth``.

    The range is the rendered depth at the nearest pixel (no blending across depth
    edges), along the keypoint's own (sub-pixel) ray; ``p_ref = Rᵀ (p_view − t)``. NaN
    where the depth is 0 (a hole).
    """
    pos = np.asarray(positions, np.float64).reshape(-1, 2)
    d = np.asarray(depth, np.float64)
    h, w = d.shape
    r = np.clip(np.round(pos[:, 0]).astype(int), 0, h - 1)
    c = np.mod(np.round(pos[:, 1]).astype(int), w)
    rng = d[r, c]
    e, a = (np.asarray(x, np.float64) for x in equirect.pixel_to_angles(pos[:, 0], pos[:, 1], h, w))
    ray = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    p_view = rng[:, None] * ray
    Rm = np.asarray(R, np.float64)
    p_ref = (p_view - np.asarray(t, np.float64)[None]) @ Rm  # Rᵀ (p − t), row-wise
    p_ref[~(rng > 0)] = np.nan
    return p_ref.astype(np.float32)


def build_database(
    ref_image: Float[ArrayLike, "h w 3"],
    ref_depth: Float[ArrayLike, "h w"],
    *,
    config: DatabaseConfig | None = None,
) -> ViewDatabase:
    """Render the database views of one reference panorama and describe them.

    Each pose of :func:`sample_view_poses` is rendered from ``(ref_image, ref_depth)``
    with :func:`jpanocal.warp.warp` (``config.render_mode``); the view gets its global
    descriptor (holes masked) and its local features, each with the map point under it
    (:func:`view_points`); keypoints over holes are dropped. No free pose gives an empty
    database (``size == 0``), which :func:`~jpanocal.apps.localization.pipeline.localize`
    reports as not localized.
    """
    cfg = config or DatabaseConfig()
    t0 = time.perf_counter()
    img = np.asarray(ref_image, np.float32)
    depth = np.asarray(ref_depth, np.float32)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected ref_image of shape (h, w, 3), got {img.shape}")
    if depth.shape != img.shape[:2]:
        raise ValueError(f"expected ref_depth of shape {img.shape[:2]}, got {depth.shape}")
    h, w = depth.shape
    Rs, ts = sample_view_poses(depth, config=cfg)
    warp_fn = _compiled("warp", cfg.render_mode)
    describe = _compiled("global")
    descs, feats, images, masks = [], [], [], []
    times = {"render_s": 0.0, "global_s": 0.0, "local_s": 0.0}
    for R, t in zip(Rs, ts, strict=True):
        a = time.perf_counter()
        view = warp_fn(img, depth, R, t)
        v_img, v_depth, v_mask = (np.asarray(x) for x in view)
        b = time.perf_counter()
        descs.append(np.asarray(describe(v_img, v_mask)))
        c = time.perf_counter()
        f = local_features(v_img, mask=v_mask, method=cfg.features, max_features=cfg.max_features)
        pts = view_points(f.positions, v_depth, R, t)
        ok = np.all(np.isfinite(pts), axis=-1)
        feats.append(Features(f.positions[ok], f.descriptors[ok], pts[ok]))
        d = time.perf_counter()
        times["render_s"] += b - a
        times["global_s"] += c - b
        times["local_s"] += d - c
        if cfg.keep_images:
            images.append(v_img)
            masks.append(v_mask)
    dim = descs[0].shape[0] if descs else 0
    times["total_s"] = time.perf_counter() - t0
    return ViewDatabase(
        R=Rs,
        t=ts,
        descriptors=np.stack(descs) if descs else np.zeros((0, dim), np.float32),
        features=feats if feats else [],
        images=np.stack(images) if images else None,
        masks=np.stack(masks) if masks else None,
        h=h,
        w=w,
        timings=times,
    )
