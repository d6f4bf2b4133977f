"""Surface normals of point clouds (paper §3.1, the point-to-plane loss, Eq. 4).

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


def _cross(a, b):
    return jnp.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


def _safe_normalize(x):
    # Zero vectors stay zero (and get a zero gradient) instead of 0/0.
    sq = jnp.sum(x * x, axis=-1, keepdims=True)
    ok = sq > _TINY
    return jnp.where(ok, x * lax.rsqrt(jnp.where(ok, sq, 1.0)), 0.0)


def _matvec(M, x):
    # (..., 3, 3) @ (..., 3) as broadcast multiply + sum: XLA:CPU lowers the batched
    # einsum to millions of tiny dots (and its transpose to more), ~4× slower here.
    return jnp.sum(M * x[..., None, :], axis=-1)


def _cov_from_xyz(x, y, z, count):
    """``Σ_k d_k d_kᵀ / count`` of centred coordinates ``x, y, z (n, k)`` as ``(n, 3, 3)``."""
    xx, yy, zz = jnp.sum(x * x, -1), jnp.sum(y * y, -1), jnp.sum(z * z, -1)
    xy, xz, yz = jnp.sum(x * y, -1), jnp.sum(x * z, -1), jnp.sum(y * z, -1)
    rows = [jnp.stack(r, axis=-1) for r in ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))]
    return jnp.stack(rows, axis=-2) / count[:, None, None]


def _det3(M):
    # Explicit cofactor expansion: jnp.linalg.det is a batched LU on CPU, ~50× slower here.
    return (
        M[..., 0, 0] * (M[..., 1, 1] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 1])
        - M[..., 0, 1] * (M[..., 1, 0] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 0])
        + M[..., 0, 2] * (M[..., 1, 0] * M[..., 2, 1] - M[..., 1, 1] * M[..., 2, 0])
    )


def _solve3(G, b):
    # Cramer's rule via the adjugate (G is symmetric positive definite here), instead
    # of a batched LU solve.
    r0, r1, r2 = G[..., 0, :], G[..., 1, :], G[..., 2, :]
    adj = jnp.stack([_cross(r1, r2), _cross(r2, r0), _cross(r0, r1)], axis=-1)
    det = jnp.sum(r0 * _cross(r1, r2), axis=-1, keepdims=True)
    # A zero covariance (all neighbours coincide) has no normal to differentiate: 0.
    ok = jnp.abs(det) > 1e-30
    x = _matvec(adj, b) / jnp.where(ok, det, 1.0)
    return jnp.where(ok, x, 0.0)  # ok depends on primals only: the JVP stays linear


def _eig_min_forward(C):
    """Smallest eigenvalue and a unit eigenvector of symmetric ``(..., 3, 3)`` matrices."""
    tr = C[..., 0, 0] + C[..., 1, 1] + C[..., 2, 2]
    s = jnp.maximum(jnp.abs(tr), _TINY)[..., None, None]
    A = C / s  # scale to O(1): eigenvectors unchanged, float32 range respected
    q = (A[..., 0, 0] + A[..., 1, 1] + A[..., 2, 2]) / 3
    off = A[..., 0, 1] ** 2 + A[..., 0, 2] ** 2 + A[..., 1, 2] ** 2
    p2 = (A[..., 0, 0] - q) ** 2 + (A[..., 1, 1] - q) ** 2 + (A[..., 2, 2] - q) ** 2 + 2 * off
    p = jnp.sqrt(jnp.maximum(p2 / 6, 0.0))
    eye = jnp.broadcast_to(jnp.eye(3, dtype=C.dtype), C.shape)
    B = (A - q[..., None, None] * eye) / jnp.maximum(p, _TINY)[..., None, None]
    r = jnp.clip(_det3(B) / 2, -1.0, 1.0)
    phi = jnp.arccos(r) / 3
    lam = q + 2 * p * jnp.cos(phi + 2 * np.pi / 3)
    M = A - lam[..., None, None] * eye
    crosses = jnp.stack(
        [
            _cross(M[..., 0, :], M[..., 1, :]),
            _cross(M[..., 0, :], M[..., 2, :]),
            _cross(M[..., 1, :], M[..., 2, :]),
        ],
        axis=-2,
    )
    norms = jnp.sum(crosses * crosses, axis=-1)
    best = jnp.take_along_axis(crosses, jnp.argmax(norms, axis=-1)[..., None, None], axis=-2)[
        ..., 0, :
    ]
    vec = _safe_normalize(best)
    # A fully isotropic (or zero) covariance has no preferred direction: report +z.
    vec = jnp.where(jnp.max(norms, axis=-1, keepdims=True) > 1e-20, vec, eye[..., 2, :])
    return lam * s[..., 0, 0], vec


@jax.custom_jvp
def smallest_eigenvector(C: Float[Array, "*b 3 3"]) -> Float[Array, "*b 3"]:
    """Unit eigenvector of the smallest eigenvalue of symmetric ``C (..., 3, 3)`` (sign arbitrary)."""
    return _eig_min_forward(C)[1]


@smallest_eigenvector.defjvp
def _smallest_eigenvector_jvp(primals, tangents):
    (C,), (dC,) = primals, tangents
    lam, vec = _eig_min_forward(C)
    tr = jnp.maximum(jnp.abs(jnp.trace(C, axis1=-2, axis2=-1)), _TINY)[..., None, None]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=C.dtype), C.shape)
    vvT = vec[..., :, None] * vec[..., None, :]
    # (C − λI + tr·vvᵀ)⁻¹ = Σ_{j≠0} v_j v_jᵀ/(λ_j − λ) + vvᵀ/tr; the ε·tr·I term bounds
    # the 1/(λ_j − λ) factors for degenerate neighbourhoods (a relative 1e-6 bias).
    G = C - lam[..., None, None] * eye + tr * vvT + 1e-6 * tr * eye
    rhs = _matvec(dC, vec)
    rhs = rhs - jnp.sum(rhs * vec, -1, keepdims=True) * vec
    dv = -_solve3(G / tr, rhs / tr[..., 0])  # scaled to O(1) entries before the 3×3 solve
    dv = dv - jnp.sum(dv * vec, -1, keepdims=True) * vec
    return vec, dv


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
    neighbors._check_mask("mask", mask, n, "(n,)")
    ok = jnp.asarray(mask) & jnp.all(jnp.isfinite(points), axis=-1)
    clean = jnp.where(ok[:, None], points, 0.0)
    _, idx = neighbors.knn(clean, clean, k, ref_mask=ok, method=knn_method)
    return _normals_from_neighbors(clean, idx, ok)


def _normals_from_neighbors(points, idx, ok):
    """PCA normals from neighbour indices ``(n, k)`` (−1 = padding) of ``points (n, 3)``."""
    k = idx.shape[1]
    nb_ok = idx >= 0
    w = nb_ok.astype(points.dtype)  # (n, k)
    count = jnp.maximum(jnp.sum(w, axis=1), 1.0)  # (n,)
    # Centre on the point first: the covariance is translation invariant, and this
    # avoids the float32 cancellation of ‖x‖ ≫ neighbourhood size.
    nb = neighbors._gather_xyz(points, jnp.where(nb_ok, idx, 0))
    rel = [(c - points[:, j, None]) * w for j, c in enumerate(nb)]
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
    n = _safe_normalize(_cross(du, dv))
    toward_viewer = jnp.sum(n * p, axis=-1, keepdims=True) <= 0
    return jnp.where(toward_viewer, n, -n)
