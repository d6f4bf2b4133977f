"""Exact k-nearest neighbours between two point clouds (DESIGN.md §5).

:func:`knn` is the hot path of the geometric losses (paper §3.1, Eq. 5–6): three
131,072 × 131,072 searches per image per step. Two exact back ends share one
contract:

* ``method="blockwise"``: pure JAX, O(block · m) memory, the choice on GPU/TPU.
  Points are centred on the reference mean and augmented to 5-vectors
  ``q̃ = (−2q, ‖q‖², 1)``, ``r̃ = (r, 1, ‖r‖²)`` so that one matmul gives
  ``‖q‖² − 2 q·r + ‖r‖²``. ``lax.map`` runs over query blocks and, inside, over
  reference tiles of 256 points keeping only each tile's *minimum*: this layout
  stays on XLA's fused matmul+reduce path (a plain ``argmin``/``top_k`` over a
  distance block does not). The winning tiles are then resolved exactly with
  explicit differences ``‖q − r‖²``:

  - k = 1: the argmin over tile minima picks one tile; its 256 points are
    gathered and the exact argmin taken.
  - k > 1: the true k nearest neighbours lie in the k tiles with the smallest
    tile minima (if a neighbour p sat in another tile, those k tiles would each
    hold a point at least as close as p, so p would not be among the k
    nearest, up to ties). Those k tiles (k · 256 candidates) are gathered and an
    exact ``top_k`` taken.

* ``method="kdtree"``: a host kd-tree through :func:`jax.pure_callback`
  (``vmap_method="sequential"``), so it works under ``jit``, ``vmap`` and
  ``grad``. About 16× faster than blockwise on this 2-core CPU at 131k points
  (BENCHMARKS.md, contended run). Two tree back ends give the same exact result
  (up to the order of exactly tied neighbours):

  - ``pykdtree`` (a core dependency since issue 19; the ``fast`` extra is kept, empty;
    LGPL-3.0, imported, not bundled): OpenMP queries, 1.3–1.6× faster than SciPy
    for the losses' two k = 15 searches at 131k points (BENCHMARKS.md). Used when it is
    installed.
  - SciPy's ``cKDTree``: always available (SciPy comes with scikit-image).

  ``JPANOCAL_KDTREE=scipy`` or ``=pykdtree`` in the environment forces one; it is
  read at every search, so it also applies to functions already compiled.
  :func:`kdtree_backend` says which one runs. Both search in float64.

* ``method="auto"``: kdtree on the CPU backend, blockwise on accelerators.

Gradients: the search runs on ``stop_gradient`` inputs and the indices carry no
gradient. The returned squared distances are recomputed in JAX from the gathered
points, so gradients flow to both clouds.

Validity and padding: a reference point is a candidate only where ``ref_mask`` is
True *and* all its coordinates are finite (NaN/Inf points are treated as masked).
A query with a non-finite coordinate has no neighbours. Where fewer than ``k``
candidates exist, the missing slots are padding: ``idx = −1`` and
``sq_dist = +inf`` (with a zero gradient). Results are sorted nearest first; the
order among exactly tied distances is unspecified.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jpanocal import _validate as v
from jpanocal._openmp import passive_wait

__all__ = [
    "knn",
    "knn_indices_many",
    "kdtree_backend",
    "host_search",
    "record_searches",
    "replay_searches",
    "KDTREE_BACKENDS",
    "METHODS",
    "TILE",
]

METHODS = ("auto", "blockwise", "kdtree")
TILE = 256  # reference tile: 256 keeps the (block, tile) product in cache (measured)
_DEFAULT_BLOCK = 8192  # query block of the tile-minimum pass (measured best of 4k–32k)
_RESOLVE_BLOCK = 1024  # queries per exact resolve for k > 1: memory 1024·k·256·3 floats
_LEAFSIZE = 16  # kd-tree leaf size: both libraries' default (see the note in _scipy_query)
_FAR = 1e30  # ‖r‖² of masked references: never the minimum, finite so 0·_FAR stays 0
KDTREE_BACKENDS = ("pykdtree", "scipy")
_KDTREE_ENV = "JPANOCAL_KDTREE"


@functools.cache
def _pykdtree():
    # pykdtree ships its own libgomp; it loads with OMP_WAIT_POLICY=PASSIVE unless the
    # user chose a policy (jpanocal._openmp: its spinning workers slowed the losses).
    with passive_wait():
        try:
            from pykdtree.kdtree import KDTree
        except ImportError:
            return None
    return KDTree


def kdtree_backend() -> str:
    """The tree behind ``method="kdtree"`` now: ``"pykdtree"`` or ``"scipy"``.

    ``$JPANOCAL_KDTREE`` if set, else pykdtree when it is installed, else SciPy.
    """
    want = os.environ.get(_KDTREE_ENV, "").strip().lower()
    if not want:
        return "pykdtree" if _pykdtree() is not None else "scipy"
    if want not in KDTREE_BACKENDS:
        raise ValueError(f"expected ${_KDTREE_ENV} in {KDTREE_BACKENDS}, got {want!r}")
    if want == "pykdtree" and _pykdtree() is None:
        raise ImportError(
            f"${_KDTREE_ENV}=pykdtree but pykdtree is not installed: "
            "pip install pykdtree (a jpanocal dependency; was the install incomplete?)"
        )
    return want


def check_points(name: str, x, layout: str) -> int:
    """The number of points of a float ``(n, 3)`` cloud ``x``; ``ValueError`` otherwise
    (shared by the losses' and the normals' input checks)."""
    v.check_rank(name, x, 2, layout)
    v.check_last_dim(name, x, 3, layout)
    v.check_float(name, x)
    return int(np.shape(x)[0])


def check_mask(name: str, mask, n: int, layout: str) -> None:
    """``ValueError`` unless ``mask`` is a bool array of shape ``(n,)``."""
    if np.shape(mask) != (n,):
        raise ValueError(f"expected {name} of shape {layout} = ({n},), got {np.shape(mask)}")
    if jnp.result_type(mask) != jnp.bool_:
        raise ValueError(f"expected {name} to have dtype bool, got {jnp.result_type(mask)}")


def _round_up(x: int, m: int) -> int:
    return -(-x // m) * m


def _gather_xyz(points, idx):
    """``points[idx]`` for ``(m, 3)`` points and ``(n, k)`` indices, as three ``(n, k)`` arrays.

    Structure of arrays: XLA:CPU vectorises an ``(n, k)`` array along ``k`` but an
    ``(n, k, 3)`` one only along its minor 3, so the neighbourhood arithmetic (centring,
    covariance, residuals) and its gradient run ~4× / ~2× faster this way (131k × 15
    neighbours: 14 ms instead of 57 ms for the normals' covariance, BENCHMARKS.md).
    """
    return tuple(points[:, c][idx] for c in range(3))


def offsets_xyz(query, ref, idx):
    """``ref[idx] − query[:, None]`` as three ``(n, k)`` arrays (x, y, z).

    Padding (``idx = −1``) reads ``ref[0]``: callers mask those entries.
    """
    nb = _gather_xyz(ref, jnp.where(idx >= 0, idx, 0))
    return [c - query[:, j, None] for j, c in enumerate(nb)]


def _blockwise(query, ref, ref_ok, k: int, block: int):
    """Indices ``(n, k)`` int32 of the nearest valid refs (−1 where none); no gradient."""
    n, m = query.shape[0], ref.shape[0]
    # Centre on the valid reference mean: the expanded form loses ~‖x‖²·eps of
    # precision, so smaller coordinates keep the tile minima honest.
    w = ref_ok.astype(jnp.float32)[:, None]
    centre = jnp.sum(ref * w, axis=0) / jnp.maximum(jnp.sum(w), 1.0)
    q = query - centre[None, :]
    r = jnp.where(ref_ok[:, None], ref - centre[None, :], 0.0)

    m_pad = max(_round_up(m, TILE), _round_up(k, TILE))
    n_tiles = m_pad // TILE
    r = jnp.pad(r, ((0, m_pad - m), (0, 0)))
    ok = jnp.pad(ref_ok, (0, m_pad - m))
    r_sq = jnp.where(ok, jnp.sum(r * r, axis=-1), _FAR)
    r_aug = jnp.concatenate([r, jnp.ones((m_pad, 1), r.dtype), r_sq[:, None]], axis=-1)
    r_tiles = r_aug.reshape(n_tiles, TILE, 5)
    # Coordinate-major tiles (n_tiles, 3, TILE): the exact resolve below then works on
    # (b, TILE) rows (vectorised), not on (b, TILE, 3) (minor dimension 3).
    r_pts = jnp.swapaxes(r.reshape(n_tiles, TILE, 3), 1, 2)
    r_far = jnp.where(ok, 0.0, jnp.inf).reshape(n_tiles, TILE)

    block = min(block, _round_up(n, 8))
    n_pad = _round_up(n, block)
    q = jnp.pad(q, ((0, n_pad - n), (0, 0)))
    q_aug = jnp.concatenate([-2.0 * q, jnp.sum(q * q, -1, keepdims=True), jnp.ones((n_pad, 1))], -1)
    kt = min(k, n_tiles)

    def exact(qs, tiles):
        # Exact squared distances to every point of the chosen tiles (qs: (b,3), tiles: (b,kt)).
        cand = r_pts[tiles]  # (b, kt, 3, TILE)
        d = sum(jnp.square(cand[:, :, c, :] - qs[:, None, c, None]) for c in range(3))
        d = (d + r_far[tiles]).reshape(qs.shape[0], kt * TILE)
        local = jnp.arange(TILE, dtype=jnp.int32)[None, None, :]
        gidx = (tiles[:, :, None] * TILE + local).reshape(qs.shape[0], kt * TILE)
        return d, gidx

    def one_block(args):
        qa, qs = args
        tile_min = lax.map(lambda rt: (qa @ rt.T).min(-1), r_tiles).T  # (block, n_tiles)
        if k == 1:
            tiles = jnp.argmin(tile_min, axis=-1).astype(jnp.int32)[:, None]
            d, gidx = exact(qs, tiles)
            j = jnp.argmin(d, axis=-1)
            return jnp.take_along_axis(gidx, j[:, None], axis=-1)
        _, tiles = lax.top_k(-tile_min, kt)

        def resolve(a):
            d, gidx = exact(*a)
            _, j = lax.top_k(-d, k)
            return jnp.take_along_axis(gidx, j, axis=-1)

        rb = min(_RESOLVE_BLOCK, block)
        while block % rb:
            rb //= 2
        out = lax.map(resolve, (qs.reshape(-1, rb, 3), tiles.astype(jnp.int32).reshape(-1, rb, kt)))
        return out.reshape(block, k)

    idx = lax.map(one_block, (q_aug.reshape(-1, block, 5), q.reshape(-1, block, 3)))
    idx = idx.reshape(n_pad, k)[:n]
    return jnp.where(ok[idx], idx, -1).astype(jnp.int32)


def _kdtree_host(query, ref, ref_ok, k: int):
    query = np.asarray(query, np.float64)
    ref_ok = np.asarray(ref_ok, bool)
    out = np.full((query.shape[0], k), -1, np.int32)
    if query.shape[0] == 0 or not ref_ok.any():
        return out
    # The tree holds the valid references only. (pykdtree's query mask would keep the
    # rest in the tree: masked points sit at the origin, where the masked *queries* also
    # sit, and each of those queries then scanned a leaf of ~10⁵ identical points: a
    # calibration step at 256×512 took 35 s instead of 7.)
    valid = None if ref_ok.all() else np.flatnonzero(ref_ok)
    ref = np.asarray(ref, np.float64)
    ref = ref if valid is None else ref[valid]
    # knn_indices_many zeroes non-finite queries before the callback; the check keeps
    # this function safe on its own, and copies only when it has to.
    q_ok = np.all(np.isfinite(query), axis=-1)
    if not q_ok.all():
        query = np.where(q_ok[:, None], query, 0.0)
    if kdtree_backend() == "pykdtree":
        _, j = _pykdtree()(ref, leafsize=_LEAFSIZE).query(query, k=k, sqr_dists=True)
        # Missing neighbours come back as uint32's maximum, whose int32 view is −1.
        j = np.ascontiguousarray(j, np.uint32).reshape(query.shape[0], k).view(np.int32)
    else:
        j = _scipy_query(query, ref, k)  # missing neighbours: index len(ref)
        if valid is None:
            j = j.astype(np.int32)
    if valid is not None:
        # Back to global indices: a sentinel −1 appended to ``valid`` maps both padding
        # conventions (−1 and len(valid)) in one take (a boolean-mask scatter costs
        # ~10 ms at 2M entries).
        j = np.append(valid, -1).astype(np.int32)[j]
    # (Every reference valid: padding only exists when k > m, which knn() rejects.)
    out = j
    if not q_ok.all():
        out[~q_ok] = -1
    return out


def _scipy_query(query, ref, k):
    from scipy.spatial import cKDTree

    # Unbalanced, non-compact build: 2× faster to build here, same exact queries.
    # Leaf size 32 measured ~6 % faster for two k = 15 searches at 131k points, within
    # this machine's noise, so both trees keep 16.
    tree = cKDTree(ref, leafsize=_LEAFSIZE, balanced_tree=False, compact_nodes=False)
    _, j = tree.query(query, k=k, workers=-1)
    return np.asarray(j).reshape(query.shape[0], k)


def _kdtree_many(searches):
    """Several kdtree searches ``[(query, ref, ref_ok, k), ...]`` in ONE host callback.

    One callback instead of several keeps the searches from running concurrently on
    the host (each already uses every core through ``workers=-1``) and pays the
    callback's fixed cost once.
    """
    shapes = tuple(jax.ShapeDtypeStruct((q.shape[0], k), jnp.int32) for q, _, _, k in searches)
    ks = [k for *_, k in searches]

    def host(*flat):
        return tuple(
            _kdtree_host(flat[3 * i], flat[3 * i + 1], flat[3 * i + 2], k) for i, k in enumerate(ks)
        )

    flat = [a for q, r, ok, _ in searches for a in (q, r, ok)]
    return jax.pure_callback(host, shapes, *flat, vmap_method="sequential")


# ---------------------------------------------------------------- split searches
#
# A compiled function that contains a host callback cannot be stored in JAX's
# persistent compilation cache (its executable holds a Python object). The calibration
# step therefore runs its kd-tree searches *between* two compiled calls (issue 19):
#
# 1. ``record_searches(fn)`` traces ``fn`` with every :func:`knn_indices_many` call
#    recorded instead of run: the prepared ``(query, ref, ref_ok)`` arrays come back as
#    ``fn``'s outputs (``-1`` indices stand in, and XLA drops whatever only they feed);
# 2. :func:`host_search` runs the recorded searches on concrete arrays (the same
#    ``_kdtree_host`` as the fused path, so the indices are identical);
# 3. ``replay_searches(indices, fn)`` traces ``fn`` again with each search, in call
#    order, answered by the given indices.
#
# Both wrappers are pure functions of their arrays, so they work under ``jit`` and
# ``vmap`` (call them inside the vmapped function: the recorded arrays are then
# batched outputs like any other). The plan is thread-local trace-time state.

_PLAN = threading.local()


class _Plan:
    def __init__(self, mode: str, indices=()):
        self.mode, self.indices, self.recorded, self.ks = mode, list(indices), [], []

    def take(self, q, r, ok, k: int, n: int):
        if self.mode == "record":
            self.recorded.append((q, r, ok))
            self.ks.append(int(k))
            return jnp.full((n, k), -1, jnp.int32)
        if not self.indices:
            raise RuntimeError("replay_searches: more searches than recorded indices")
        idx = jnp.asarray(self.indices.pop(0))
        if idx.shape != (n, k):
            raise ValueError(
                f"replay_searches: expected indices of shape ({n}, {k}) for this search, "
                f"got {idx.shape} (was the function traced with different inputs?)"
            )
        return idx.astype(jnp.int32)


@contextlib.contextmanager
def _planned(plan: _Plan):
    if getattr(_PLAN, "plan", None) is not None:
        raise RuntimeError("record_searches/replay_searches do not nest")
    _PLAN.plan = plan
    try:
        yield plan
    finally:
        _PLAN.plan = None


def record_searches(fn: Callable, *args, **kwargs):
    """``(fn(*args, **kwargs), searches, ks)`` with every k-NN search recorded, not run.

    ``searches`` is a list of ``(query (n, 3), ref (m, 3), ref_ok (m,))`` arrays (the
    prepared, gradient-free inputs of :func:`knn_indices_many`, in call order) and
    ``ks`` the list of their static ``k``. ``fn``'s own result is computed with
    ``-1`` (padding) indices and is meaningless; return ``searches`` from a compiled
    function and XLA removes the rest. Only searches that would run on the kd-tree
    back end are recorded: ``method="blockwise"`` runs as usual.
    """
    with _planned(_Plan("record")) as plan:
        out = fn(*args, **kwargs)
    return out, plan.recorded, plan.ks


def replay_searches(indices: Sequence[ArrayLike], fn: Callable, *args, **kwargs):
    """``fn(*args, **kwargs)`` with its k-NN searches answered by ``indices``, in order.

    ``indices[i]`` is the ``(n, k)`` int32 answer to the ``i``-th recorded search
    (:func:`host_search`); every search that would run on the kd-tree back end must
    be answered, with the shape it asks for.
    """
    with _planned(_Plan("replay", indices)) as plan:
        out = fn(*args, **kwargs)
    if plan.indices:
        raise RuntimeError(f"replay_searches: {len(plan.indices)} indices left unused")
    return out


def host_search(searches, ks: Sequence[int]) -> list[np.ndarray]:
    """Run recorded searches on concrete arrays: ``(…, n, k)`` int32 indices each.

    ``searches`` as returned by :func:`record_searches`, possibly with leading batch
    axes (a vmapped record): each leading index is searched on its own, sequentially
    (each search already uses every core). Exactly the kd-tree path of :func:`knn`.
    """
    out = []
    for (q, r, ok), k in zip(searches, ks, strict=True):
        q, r, ok = np.asarray(q), np.asarray(r), np.asarray(ok)
        lead = q.shape[:-2]
        qf = q.reshape((-1, *q.shape[-2:]))
        rf = r.reshape((-1, *r.shape[-2:]))
        okf = ok.reshape((-1, ok.shape[-1]))
        res = [_kdtree_host(qf[i], rf[i], okf[i], k) for i in range(qf.shape[0])]
        stacked = np.stack(res) if res else np.zeros((0, q.shape[-2], k), np.int32)
        out.append(stacked.reshape((*lead, q.shape[-2], k)).astype(np.int32))
    return out


def knn_indices_many(
    searches: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike | None, int]],
    *,
    method: str = "auto",
    block_size: int | None = None,
) -> tuple[Int[Array, "n k"], ...]:
    """Neighbour *indices* of several independent searches ``(query, ref, ref_mask, k)``
    (``ref_mask`` may be None: all valid).

    The index half of :func:`knn` (same validity, padding and tie rules; no gradient),
    for callers that gather the neighbours themselves and need more than one search:
    with ``method="kdtree"`` all of them run in a single host callback. Inputs are
    checked as in :func:`knn`.
    """
    if method not in METHODS:
        raise ValueError(f"expected method in {METHODS}, got {method!r}")
    if block_size is not None and (not isinstance(block_size, int) or block_size < 8):
        raise ValueError(f"expected block_size to be an int ≥ 8, got {block_size!r}")
    if method == "auto":
        method = "kdtree" if jax.default_backend() == "cpu" else "blockwise"
    prepared = []
    for query, ref, ref_mask, k in searches:
        n = check_points("query", query, "(n, 3)")
        m = check_points("ref", ref, "(m, 3)")
        if not isinstance(k, int | np.integer) or isinstance(k, bool) or k < 1:
            raise ValueError(f"expected k to be an int ≥ 1, got {k!r}")
        if k > m:
            raise ValueError(f"expected k ≤ m = {m} reference points, got k = {k}")
        query = jnp.asarray(query, jnp.float32)
        ref = jnp.asarray(ref, jnp.float32)
        if ref_mask is None:
            ref_mask = jnp.ones((m,), bool)
        check_mask("ref_mask", ref_mask, m, "(m,)")
        ref_ok = jnp.asarray(ref_mask) & jnp.all(jnp.isfinite(ref), axis=-1)
        q_ok = jnp.all(jnp.isfinite(query), axis=-1)
        # NaN rows are zeroed before the search (they are already excluded by the
        # masks), and the search sees no gradient.
        q_s = lax.stop_gradient(jnp.where(q_ok[:, None], query, 0.0))
        r_s = lax.stop_gradient(jnp.where(ref_ok[:, None], ref, 0.0))
        prepared.append((q_s, r_s, ref_ok, int(k), q_ok, n))
    plan = getattr(_PLAN, "plan", None)
    if method == "kdtree" and plan is not None:
        raw = [plan.take(q, r, ok, k, n) for q, r, ok, k, _, n in prepared]
    elif method == "kdtree":
        live = [p for p in prepared if p[5] > 0]
        found = iter(_kdtree_many([p[:4] for p in live]) if live else ())
        raw = [next(found) if p[5] > 0 else jnp.zeros((0, p[3]), jnp.int32) for p in prepared]
    else:
        raw = [
            _blockwise(q, r, ok, k, block_size or _DEFAULT_BLOCK)
            if n
            else jnp.zeros((0, k), jnp.int32)
            for q, r, ok, k, _, n in prepared
        ]
    return tuple(
        jnp.where((idx >= 0) & p[4][:, None], idx, -1).astype(jnp.int32)
        for idx, p in zip(raw, prepared, strict=True)
    )


def knn(
    query: Float[ArrayLike, "n 3"],
    ref: Float[ArrayLike, "m 3"],
    k: int,
    *,
    ref_mask: Bool[ArrayLike, " m"] | None = None,
    method: str = "auto",
    block_size: int | None = None,
) -> tuple[Float[Array, "n k"], Int[Array, "n k"]]:
    """The ``k`` nearest valid reference points of every query point, exactly.

    Args:
      query: ``(n, 3)`` points (any frame, metres); rows with NaN/Inf get no neighbours.
      ref: ``(m, 3)`` points in the same frame.
      k: number of neighbours, ``1 ≤ k ≤ m`` (static). Fewer than ``k`` *valid*
        references is allowed: the missing slots are padding.
      ref_mask: ``(m,)`` bool; False rows are never returned. Default: all True.
      method: ``"auto"`` (kdtree on CPU, blockwise elsewhere), ``"blockwise"`` or ``"kdtree"``.
      block_size: query block of the blockwise pass (default 8192); ignored by kdtree.

    Returns:
      ``sq_dists (n, k)`` float32 squared Euclidean distances (m²), ascending, with
      gradients to both clouds; ``idx (n, k)`` int32 indices into ``ref``. Padding:
      ``idx = −1``, ``sq_dist = inf``.
    """
    (idx,) = knn_indices_many(
        [(query, ref, ref_mask, k)], method=method, block_size=block_size
    )  # checks the inputs; −1 marks padding and non-finite queries
    query = jnp.asarray(query, jnp.float32)
    ref = jnp.asarray(ref, jnp.float32)
    ref_ok = jnp.all(jnp.isfinite(ref), axis=-1)
    if ref_mask is not None:
        ref_ok = ref_ok & jnp.asarray(ref_mask)
    q_ok = jnp.all(jnp.isfinite(query), axis=-1)
    valid = idx >= 0
    # Gather at a safe index so that padding has finite values and a zero gradient.
    # NaN points are replaced by 0 first: where() routes their gradient to 0, and
    # 0·NaN in the backward pass of the unselected branch would otherwise leak NaN.
    ref_clean = jnp.where(ref_ok[:, None], ref, 0.0)
    query_clean = jnp.where(q_ok[:, None], query, 0.0)
    nearest = _gather_xyz(ref_clean, jnp.where(valid, idx, 0))
    d = sum(jnp.square(c - query_clean[:, j, None]) for j, c in enumerate(nearest))
    return jnp.where(valid, d, jnp.inf), idx
