"""Surface normals of point clouds (paper §3.1, the point-to-plane loss, Eq. 6).

:func:`estimate_normals` is the PCA estimate the PyTorch original uses through
PyTorch3D's ``estimate_pointcloud_normals(neighborhood_size=15)``: the covariance of
the k nearest neighbours (the point itself included), and the eigenvector of its
smallest eigenvalue. :func:`grid_normals` is a cheap alternative from image-grid
neighbours of an ``(h, w, 3)`` panorama cloud.

Sign rule (PyTorch3D ``disambiguate_directions=True``, after Tombari, Salti and Di
Stefano, "Unique Signatures of Histograms for Local Surface Description", ECCV
2010): with ``proj_j = n · (x_j − p)`` over the k neighbours ``x_j`` of ``p``, the
normal is flipped when fewer than ``k / 2`` of the ``proj_j`` are strictly positive,
so that it points towards the majority of its neighbours.

The smallest eigenpair is computed in closed form (trigonometric eigenvalues of a
symmetric 3×3 matrix, eigenvector from the largest cross product of the rows of
``C − λ I``) instead of a batched LAPACK ``eigh`` (0.10 s for 131k matrices on this
CPU; the closed form is a handful of fused elementwise ops). Its derivative is a
custom JVP, ``dv = −(C − λI)⁺ dC v``, with the pseudo-inverse regularised so that
degenerate (colinear or isotropic) neighbourhoods give finite gradients rather than
the ``1/(λ₀ − λ₁)`` blow-up of ``eigh``'s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v
from jpanocal import neighbors

__all__ = ["estimate_normals", "grid_normals", "smallest_eigenvector"]

_TINY = 1e-30
# Covariance traces (m²) at or below this are degenerate for the eigenvector's JVP: a
# neighbourhood spread of 1e-10 m; above it, 1/trace times the regularised solve's
# 1/det (≤ ~1e12) stays far inside float32's range.
_DEGENERATE_TRACE = 1e-20


def _cov_from_xyz(x, y, z, count):
    """``Σ_k d_k d_kᵀ / count`` of centred coordinates ``x, y, z (n, k)`` as ``(n, 3, 3)``."""
    xx, yy, zz = jnp.sum(x * x, -1), jnp.sum(y * y, -1), jnp.sum(z * z, -1)
    xy, xz, yz = jnp.sum(x * y, -1), jnp.sum(x * z, -1), jnp.sum(y * z, -1)
    rows = [jnp.stack(r, axis=-1) for r in ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))]
    return jnp.stack(rows, axis=-2) / count[:, None, None]


# The 3×3 algebra below works on the matrix *entries* as separate arrays of shape ``*b``
# (structure of arrays): on an ``(n, 3, 3)`` array XLA:CPU vectorises only along the minor
# 3, and the eigenvector's forward and JVP ran ~3× slower that way.


def _entries(M):
    """The nine entries ``M[..., i, j]`` as nested lists of ``*b`` arrays."""
    return [[M[..., i, j] for j in range(3)] for i in range(3)]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _safe_normalize(x):
    # Zero vectors stay zero (and get a zero gradient) instead of 0/0.
    sq = _dot(x, x)
    ok = sq > _TINY
    inv = lax.rsqrt(jnp.where(ok, sq, 1.0))
    return [jnp.where(ok, c * inv, 0.0) for c in x]


def _solve3(G, b):
    """``G⁻¹ b`` for symmetric positive definite ``G`` (entries) by Cramer's rule, via the
    adjugate (instead of a batched LU solve); 0 where ``G`` is singular."""
    c12, c20, c01 = _cross(G[1], G[2]), _cross(G[2], G[0]), _cross(G[0], G[1])
    det = _dot(G[0], c12)
    # A zero covariance (all neighbours coincide) has no normal to differentiate: 0.
    ok = jnp.abs(det) > 1e-30  # depends on primals only: the JVP stays linear
    det = jnp.where(ok, det, 1.0)
    return [
        jnp.where(ok, (c12[i] * b[0] + c20[i] * b[1] + c01[i] * b[2]) / det, 0.0) for i in range(3)
    ]


def _eig_min_forward(C):
    """Smallest eigenvalue and a unit eigenvector (three ``*b`` arrays) of symmetric ``C``."""
    c = _entries(C)
    tr = c[0][0] + c[1][1] + c[2][2]
    s = jnp.maximum(jnp.abs(tr), _TINY)
    A = [[x / s for x in row] for row in c]  # scale to O(1): eigenvectors unchanged
    q = (A[0][0] + A[1][1] + A[2][2]) / 3
    off = A[0][1] ** 2 + A[0][2] ** 2 + A[1][2] ** 2
    p2 = (A[0][0] - q) ** 2 + (A[1][1] - q) ** 2 + (A[2][2] - q) ** 2 + 2 * off
    p = jnp.sqrt(jnp.maximum(p2 / 6, 0.0))
    pp = jnp.maximum(p, _TINY)
    B = [[(A[i][j] - (q if i == j else 0.0)) / pp for j in range(3)] for i in range(3)]
    det_b = _dot(B[0], _cross(B[1], B[2]))
    r = jnp.clip(det_b / 2, -1.0, 1.0)
    phi = jnp.arccos(r) / 3
    lam = q + 2 * p * jnp.cos(phi + 2 * np.pi / 3)
    M = [[A[i][j] - (lam if i == j else 0.0) for j in range(3)] for i in range(3)]
    crosses = [_cross(M[0], M[1]), _cross(M[0], M[2]), _cross(M[1], M[2])]
    norms = [_dot(x, x) for x in crosses]
    # The largest cross product (the first one on ties, as argmax).
    first = (norms[0] >= norms[1]) & (norms[0] >= norms[2])
    second = norms[1] >= norms[2]
    best = [
        jnp.where(first, crosses[0][i], jnp.where(second, crosses[1][i], crosses[2][i]))
        for i in range(3)
    ]
    vec = _safe_normalize(best)
    # A fully isotropic (or zero) covariance has no preferred direction: report +z.
    some = jnp.maximum(jnp.maximum(norms[0], norms[1]), norms[2]) > 1e-20
    vec = [jnp.where(some, vec[i], float(i == 2)) for i in range(3)]
    return lam * s, vec


@jax.custom_jvp
def smallest_eigenvector(C: Float[Array, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Unit eigenvector of the smallest eigenvalue of symmetric ``C (..., 3, 3)`` (sign arbitrary)."""
    return jnp.stack(_eig_min_forward(C)[1], axis=-1)


@smallest_eigenvector.defjvp
def _smallest_eigenvector_jvp(primals, tangents):
    (C,), (dC,) = primals, tangents
    # A (numerically) zero covariance, e.g. a point whose neighbours are all padding, has
    # no normal to differentiate: dv = 0. Differentiated as it is, its clamped 1/trace
    # factors gave NaN gradients under jit (not eagerly) even for a zero cotangent, so the
    # rule runs on the identity there (same eigenvector: +z) and selects dv = 0.
    degenerate = jnp.abs(jnp.trace(C, axis1=-2, axis2=-1)) <= _DEGENERATE_TRACE
    C = jnp.where(degenerate[..., None, None], jnp.eye(3, dtype=C.dtype), C)
    lam, v = _eig_min_forward(C)
    c, dc = _entries(C), _entries(dC)
    tr = jnp.maximum(jnp.abs(c[0][0] + c[1][1] + c[2][2]), _TINY)
    # (C − λI + tr·vvᵀ)⁻¹ = Σ_{j≠0} v_j v_jᵀ/(λ_j − λ) + vvᵀ/tr; the ε·tr·I term bounds
    # the 1/(λ_j − λ) factors for degenerate neighbourhoods (a relative 1e-6 bias).
    # Scaled by 1/tr to O(1) entries before the 3×3 solve.
    G = [
        [
            (c[i][j] + tr * v[i] * v[j]) / tr + ((1e-6 - lam / tr) if i == j else 0.0)
            for j in range(3)
        ]
        for i in range(3)
    ]
    rhs = [_dot(dc[i], v) for i in range(3)]
    along = _dot(rhs, v)
    rhs = [(rhs[i] - along * v[i]) / tr for i in range(3)]
    dv = _solve3(G, rhs)
    along = _dot(dv, v)
    dv = [jnp.where(degenerate, 0.0, -(dv[i] - along * v[i])) for i in range(3)]
    return jnp.stack(v, axis=-1), jnp.stack(dv, axis=-1)


def _check_points(points) -> int:
    v.check_rank("points", points, 2, "(n, 3)")
    v.check_last_dim("points", points, 3, "(n, 3)")
    v.check_float("points", points)
    return int(np.shape(points)[0])


def estimate_normals(
    points: Float[ArrayLike, "n 3"],
    *,
    k: int = 15,
    mask: Bool[ArrayLike, " n"] | None = None,
    knn_method: str = "auto",
) -> Float[Array, "n 3"]:
    """Unit PCA normals ``(n, 3)`` of a cloud, PyTorch3D's ``estimate_pointcloud_normals``.

    Args:
      points: ``(n, 3)`` metres, any frame; NaN rows count as masked.
      k: neighbourhood size, the point itself included (the original uses 15).
      mask: ``(n,)`` bool, valid points; masked points are neither neighbours nor
        given a normal (their normal is 0).
      knn_method: passed to :func:`jpanocal.neighbors.knn`.

    The covariance is the mean over the valid neighbours of ``(x_j − μ)(x_j − μ)ᵀ``
    with ``μ`` their mean (PyTorch3D's ``get_point_covariances``); where fewer than
    ``k`` valid neighbours exist, only those enter. Signs follow the majority rule of
    the module docstring. Gradients flow to ``points`` through the covariance
    (neighbour indices carry none).
    """
    n = _check_points(points)
    points = jnp.asarray(points, jnp.float32)
    if mask is None:
        mask = jnp.ones((n,), bool)
    neighbors.check_mask("mask", mask, n, "(n,)")
    ok = jnp.asarray(mask) & jnp.all(jnp.isfinite(points), axis=-1)
    clean = jnp.where(ok[:, None], points, 0.0)
    _, idx = neighbors.knn(clean, clean, k, ref_mask=ok, method=knn_method)
    return normals_from_neighbors(clean, idx, ok)


def normals_from_neighbors(points, idx, ok):
    """PCA normals from neighbour indices ``(n, k)`` (−1 = padding) of ``points (n, 3)``."""
    k = idx.shape[1]
    nb_ok = idx >= 0
    w = nb_ok.astype(points.dtype)  # (n, k)
    count = jnp.maximum(jnp.sum(w, axis=1), 1.0)  # (n,)
    # Centre on the point first: the covariance is translation invariant, and this
    # avoids the float32 cancellation of ‖x‖ ≫ neighbourhood size.
    rel = [r * w for r in neighbors.offsets_xyz(points, points, idx)]
    diff = [(r - (jnp.sum(r, axis=1) / count)[:, None]) * w for r in rel]
    normal = smallest_eigenvector(_cov_from_xyz(*diff, count))
    nsg = lax.stop_gradient(normal)
    proj = nsg[:, 0, None] * rel[0] + nsg[:, 1, None] * rel[1] + nsg[:, 2, None] * rel[2]
    n_pos = jnp.sum((proj > 0) & nb_ok, axis=1)
    flip = n_pos < 0.5 * k
    normal = jnp.where(flip[:, None], -normal, normal)
    return jnp.where(ok[:, None], normal, 0.0)


def grid_normals(points: Float[ArrayLike, "h w 3"]) -> Float[Array, "h w 3"]:
    """Unit normals ``(h, w, 3)`` of a panorama cloud from its image-grid neighbours.

    ``n ∝ (p[r, c+1] − p[r, c−1]) × (p[r+1, c] − p[r−1, c])``: central differences,
    columns wrapped across the seam, rows clamped at the poles (one-sided there).
    Oriented towards the panorama centre (``n · p ≤ 0``), which is the viewer's side of
    every visible surface. Exact on planes away from depth edges; across a depth edge
    the difference straddles two surfaces, so it is wrong there, unlike the kNN
    estimate. Points at the origin (invalid depth) give unreliable neighbours' normals.
    """
    v.check_rank("points", points, 3, "(h, w, 3)")
    v.check_last_dim("points", points, 3, "(h, w, 3)")
    v.check_float("points", points)
    p = jnp.asarray(points, jnp.float32)
    du = jnp.roll(p, -1, axis=1) - jnp.roll(p, 1, axis=1)
    down = jnp.concatenate([p[1:], p[-1:]], axis=0)
    up = jnp.concatenate([p[:1], p[:-1]], axis=0)
    dv = down - up
    xyz = lambda a: [a[..., i] for i in range(3)]
    n = jnp.stack(_safe_normalize(_cross(xyz(du), xyz(dv))), axis=-1)
    toward_viewer = jnp.sum(n * p, axis=-1, keepdims=True) <= 0
    return jnp.where(toward_viewer, n, -n)
