"""Localize a query panorama against the view database of one reference (paper Sec. 4.2).

1. **Retrieval**: the ``top_k`` views whose global descriptors are nearest (Euclidean)
   to the query's.
2. **Local matching**: the query's keypoints are matched to each candidate's (mutual
   nearest neighbours and a ratio test); candidates are ranked by match count.
3. **Pose**: the best candidate's matches give bearing–point pairs (the query keypoint's
   ray, the map point under the view's keypoint) and :func:`~.solver.ransac_pose` solves
   the query's pose in the reference frame.

Every way to fail (an empty database, a query without features, too few matches, too few
inliers) returns a :class:`LocalizeResult` with ``success=False``, identity pose and a
``reason``; never an exception or a NaN.

The pipeline runs on the host (scikit-image), so it is not traceable; like
``jpanocal.data.synthetic.render_jit`` it jits its JAX parts itself, once per padded
problem size (``_compiled``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, Int

from jpanocal import equirect
from jpanocal.apps.localization.database import DatabaseConfig, ViewDatabase, build_database
from jpanocal.apps.localization.features import (
    Features,
    global_descriptor,
    local_features,
    match_features,
)
from jpanocal.apps.localization.solver import SAMPLE_SIZE, ransac_pose

__all__ = [
    "LocalizeConfig",
    "LocalizeResult",
    "bearings",
    "localize",
    "localize_query",
    "retrieve",
]


@dataclasses.dataclass(frozen=True)
class LocalizeConfig:
    """Every choice of :func:`localize`, each default once.

    ``database``: how the views are built (:class:`DatabaseConfig`). ``top_k``: views
    retrieved by the global descriptor. ``ratio``: Lowe's ratio test. ``min_matches``:
    fewer matches with the best candidate is a failure. ``verify``: how many of the
    candidates with the most matches are solved, the pose with the most inliers kept
    (the paper: 1, the best by match count). ``pool``: how many consecutive candidates (by
    match count) give pairs to one solve (the paper: 1). ``solver``:
    ``"dlt"`` (6 DoF) or ``"upright"`` (gravity known). ``hypotheses``: RANSAC samples.
    ``inlier_px``: the inlier threshold, in pixels of the query's width (an angle of
    ``inlier_px · 2π / w``). ``min_inliers``: fewer is a failure. ``refine_rounds``,
    ``iterations``: LM refinement. ``seed``: RANSAC's key.
    """

    database: DatabaseConfig = DatabaseConfig()
    top_k: int = 8
    ratio: float = 0.8
    min_matches: int = 12
    pool: int = 1
    verify: int = 1
    solver: str = "dlt"
    hypotheses: int = 512
    inlier_px: float = 2.0
    min_inliers: int = 12
    refine_rounds: int = 2
    iterations: int = 10
    seed: int = 0

    def __post_init__(self):
        if self.solver not in SAMPLE_SIZE:
            raise ValueError(f"expected solver in {tuple(SAMPLE_SIZE)}, got {self.solver!r}")
        for name in ("top_k", "pool", "verify", "hypotheses"):
            if getattr(self, name) < 1:
                raise ValueError(f"expected {name} >= 1, got {getattr(self, name)}")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"expected ratio in (0, 1], got {self.ratio}")
        if not self.inlier_px > 0:
            raise ValueError(f"expected inlier_px > 0, got {self.inlier_px}")


class LocalizeResult(NamedTuple):
    """The pose of a query and how it was found.

    ``R (3, 3)``, ``t (3,)``: reference → query (``poses.transform``), identity and zero
    when not localized. ``inliers``: RANSAC inlier count. ``success``: localized.
    ``reason``: why not ("" on success). ``view``: the database index of the best
    candidate (−1 if none); ``candidates`` ``(k,)`` the retrieved views, best descriptor
    first, ``match_counts`` ``(k,)`` their matches. ``matches`` ``(m, 2)``: (query
    keypoint, view keypoint) pairs that entered the solver, with ``match_views`` ``(m,)``
    the view of each and ``inlier_mask`` ``(m,)``. ``query_features``: the query's
    keypoints. ``timings``: seconds per stage.
    """

    R: Float[np.ndarray, "3 3"]
    t: Float[np.ndarray, "3"]
    inliers: int
    success: bool
    reason: str
    view: int
    candidates: Int[np.ndarray, " k"]
    match_counts: Int[np.ndarray, " k"]
    matches: Int[np.ndarray, "m 2"]
    match_views: Int[np.ndarray, " m"]
    inlier_mask: Bool[np.ndarray, " m"]
    query_features: Features
    timings: dict


def bearings(positions: Float[ArrayLike, "n 2"], h: int, w: int) -> Float[np.ndarray, "n 3"]:
    """Unit rays of continuous pixel positions ``(row, col)`` of an ``(h, w)`` panorama."""
    pos = np.asarray(positions, np.float32).reshape(-1, 2)
    e, a = (np.asarray(x) for x in equirect.pixel_to_angles(pos[:, 0], pos[:, 1], h, w))
    ce = np.cos(e)
    return np.stack([ce * np.cos(a), ce * np.sin(a), np.sin(e)], axis=-1).astype(np.float32)


def retrieve(
    database: ViewDatabase, descriptor: Float[ArrayLike, " d"], *, top_k: int
) -> Int[np.ndarray, " k"]:
    """Indices of the ``top_k`` views nearest to ``descriptor`` (Euclidean), nearest first."""
    if database.size == 0:
        return np.zeros((0,), np.int64)
    d = np.linalg.norm(database.descriptors - np.asarray(descriptor)[None], axis=-1)
    return np.argsort(d, kind="stable")[: max(int(top_k), 0)]


@functools.cache
def _compiled(which: str, *static):
    # Host-side jits, built on first use (never at import).
    if which == "global":
        return jax.jit(lambda image: global_descriptor(image))
    fixed = dict(static)  # ransac_pose's static options, as (name, value) pairs

    def solve(key, b, p, mask, threshold):
        # The threshold is traced: one compilation serves every image width.
        return ransac_pose(key, b, p, mask=mask, threshold=threshold, **fixed)

    return jax.jit(solve)


def _bucket(n: int) -> int:
    # Pad the pairs to 128 · 4^k: one compilation per bucket, not per count (a few
    # hundred matches at most up to 256×512, so one or two buckets in practice).
    size = 128
    while size < n:
        size *= 4
    return size


def _failure(reason, query_features, timings, candidates=None, counts=None, view=-1):
    z = np.zeros((0,), np.int64)
    return LocalizeResult(
        R=np.eye(3, dtype=np.float32),
        t=np.zeros(3, np.float32),
        inliers=0,
        success=False,
        reason=reason,
        view=int(view),
        candidates=z if candidates is None else np.asarray(candidates, np.int64),
        match_counts=z if counts is None else np.asarray(counts, np.int64),
        matches=np.zeros((0, 2), np.int32),
        match_views=np.zeros((0,), np.int64),
        inlier_mask=np.zeros((0,), bool),
        query_features=query_features,
        timings=timings,
    )


def localize_query(
    database: ViewDatabase,
    query_image: Float[ArrayLike, "h w 3"],
    *,
    config: LocalizeConfig | None = None,
) -> LocalizeResult:
    """Localize ``query_image`` (same size as the database's views) against ``database``."""
    cfg = config or LocalizeConfig()
    t0 = time.perf_counter()
    img = np.asarray(query_image, np.float32)
    if img.shape != (database.h, database.w, 3):
        raise ValueError(
            f"expected query_image of shape {(database.h, database.w, 3)} (the database's), "
            f"got {img.shape}"
        )
    qf = local_features(img, method=cfg.database.features, max_features=cfg.database.max_features)
    timings = {"query_features_s": time.perf_counter() - t0}
    if database.size == 0:
        return _failure("empty database", qf, timings)
    if len(qf.positions) < SAMPLE_SIZE[cfg.solver]:
        return _failure(f"query has {len(qf.positions)} features", qf, timings)
    t1 = time.perf_counter()
    cand = retrieve(database, np.asarray(_compiled("global")(img)), top_k=cfg.top_k)
    all_matches = [match_features(qf, database.features[int(i)], ratio=cfg.ratio) for i in cand]
    counts = np.array([len(m) for m in all_matches], np.int64)
    timings["retrieve_match_s"] = time.perf_counter() - t1
    order = np.argsort(-counts, kind="stable")
    need = max(cfg.min_matches, SAMPLE_SIZE[cfg.solver])
    if counts[order[0]] < need:
        best = int(cand[order[0]])
        return _failure(
            f"too few matches ({int(counts[order[0]])} < {need})", qf, timings, cand, counts, best
        )
    t2 = time.perf_counter()
    # The paper solves the candidate with the most matches (verify = 1); verify > 1 also
    # solves the next ones and keeps the pose with the most inliers.
    tries = [r for r in range(min(max(cfg.verify, 1), len(order))) if counts[order[r]] >= need]
    best = None
    for r in tries:
        used = [j for j in order[r : r + max(cfg.pool, 1)] if counts[j] > 0]
        out = _solve(database, qf, cand, all_matches, used, cfg)
        if best is None or (out[0].success, out[0].inliers) > (best[0].success, best[0].inliers):
            best = out
    est, matches, views, rank = best
    timings["pose_s"] = time.perf_counter() - t2
    timings["total_s"] = time.perf_counter() - t0
    return LocalizeResult(
        R=est.R if est.success else np.eye(3, dtype=np.float32),
        t=est.t if est.success else np.zeros(3, np.float32),
        inliers=est.inliers,
        success=est.success,
        reason="" if est.success else f"too few inliers ({est.inliers} < {cfg.min_inliers})",
        view=int(cand[rank]),
        candidates=np.asarray(cand, np.int64),
        match_counts=counts,
        matches=matches.astype(np.int32),
        match_views=views,
        inlier_mask=est.mask,
        query_features=qf,
        timings=timings,
    )


class _Estimate(NamedTuple):
    R: np.ndarray
    t: np.ndarray
    inliers: int
    success: bool
    mask: np.ndarray


def _solve(database, qf, cand, all_matches, used, cfg):
    """RANSAC on the pairs of the candidates ``cand[used]``, padded to a bucket size."""
    h, w = database.h, database.w
    matches = np.concatenate([all_matches[j] for j in used])
    views = np.concatenate([np.full(len(all_matches[j]), cand[j], np.int64) for j in used])
    b = bearings(qf.positions[matches[:, 0]], h, w)
    p = np.concatenate([database.features[int(cand[j])].points[all_matches[j][:, 1]] for j in used])
    n = len(b)
    size = _bucket(n)
    bp = np.zeros((size, 3), np.float32)
    pp = np.zeros((size, 3), np.float32)
    bp[:n], pp[:n] = b, p
    mask = np.arange(size) < n
    threshold = float(cfg.inlier_px * 2 * math.pi / w)
    names = ("solver", "hypotheses", "min_inliers", "refine_rounds", "iterations")
    solve = _compiled("ransac", *((k, getattr(cfg, k)) for k in names))
    est = solve(jax.random.key(cfg.seed), bp, pp, mask, np.float32(threshold))
    out = _Estimate(
        np.asarray(est.R, np.float32),
        np.asarray(est.t, np.float32),
        int(est.n_inliers),
        bool(est.success),
        np.asarray(est.inliers)[:n],
    )
    return out, matches, views, int(used[0])


def localize(
    query_image: Float[ArrayLike, "h w 3"],
    ref_image: Float[ArrayLike, "h w 3"],
    ref_depth: Float[ArrayLike, "h w"],
    *,
    config: LocalizeConfig | None = None,
    database: ViewDatabase | None = None,
) -> LocalizeResult:
    """Localize a query panorama from one reference panorama and its depth (Sec. 4.2).

    ``query_image``, ``ref_image``: ``(h, w, 3)`` float32 in [0, 1], the same size;
    ``ref_depth``: ``(h, w)`` metres (ground truth or predicted). The map
    ``B(ref_depth)`` is rendered into the view database (``config.database``) unless a
    ``database`` built from the same reference is given. ``R, t`` of the result follow
    ``poses.transform``: a point ``p`` in the reference frame lands at ``p @ R.T + t`` in
    the query frame.
    """
    cfg = config or LocalizeConfig()
    if database is None:
        database = build_database(ref_image, ref_depth, config=cfg.database)
    return localize_query(database, query_image, config=cfg)
