"""Absolute pose of a panoramic (central, 360°) camera from bearing–point pairs, in JAX.

A correspondence pairs a unit bearing ``b`` in the query camera's frame with a map point
``p`` in the reference frame. The pose ``(R, t)`` follows :func:`jpanocal.poses.transform`:
the point lands at ``R p + t`` in the query frame, so a correct pair has
``b ∝ R p + t`` with a positive factor. A panorama sees every direction, so the usual
pinhole projection is replaced by bearings and the error of a pair is an angle
(:func:`angular_errors`).

* :func:`dlt_pose`: the linear solver, 6 or more pairs. ``[b]ₓ (R p + t) = 0`` is linear
  in the 12 entries of ``[R | t]``; the null vector of the stacked system (points
  centred and scaled first, Hartley's normalisation) is projected onto SO(3), and ``t``
  is then re-solved in closed form given ``R`` (:func:`translation_given_rotation`).
* :func:`upright_pose`: gravity known (both frames upright), 3 or more pairs: ``R`` is a
  yaw, and ``[b]ₓ (R p + t) = 0`` is linear in ``(cos ψ, sin ψ, t)``.
* :func:`refine_pose`: Levenberg–Marquardt on SE(3) (left perturbation
  ``R ← Exp(ω) R, t ← Exp(ω) t + v``) of the tangential residuals ``b × (R p + t)/‖R p + t‖``
  (norm ``sin`` of the angular error).
* :func:`ransac_pose`: RANSAC with every hypothesis solved at once under ``jax.vmap``,
  scored by the truncated squared angular error (MSAC), then refined on its inliers.

Pure functions of one problem, padded to a fixed size with a ``mask``/``weights``: they
run as they are, under ``jit`` and under ``vmap``. Nothing here is jitted.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = [
    "SAMPLE_SIZE",
    "PoseEstimate",
    "angular_errors",
    "dlt_pose",
    "ransac_pose",
    "refine_pose",
    "translation_given_rotation",
    "upright_pose",
]

#: Pairs per minimal sample of each solver.
SAMPLE_SIZE = {"dlt": 6, "upright": 3}


class PoseEstimate(NamedTuple):
    """What :func:`ransac_pose` returns.

    ``R (3, 3)``, ``t (3,)``: reference → query (``poses.transform``); identity and zero
    where no finite estimate exists. ``inliers (n,)`` bool; ``n_inliers ()`` int32;
    ``success ()`` bool: enough valid pairs, a finite pose and at least ``min_inliers``
    inliers.
    """

    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    inliers: Bool[Array, " n"]
    n_inliers: Int[Array, ""]
    success: Bool[Array, ""]


def _hat(v):
    """The cross-product matrix ``[v]ₓ`` of ``v (..., 3)``."""
    z = jnp.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return jnp.stack(
        [jnp.stack([z, -w, y], -1), jnp.stack([w, z, -x], -1), jnp.stack([-y, x, z], -1)], -2
    )


def _so3_exp(w):
    """Rodrigues' formula; the Taylor branch keeps the value and its derivative exact at 0."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-10
    safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / safe)
    K = _hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def _weights(n: int, weights, dtype=jnp.float32):
    return jnp.ones((n,), dtype) if weights is None else jnp.asarray(weights).astype(dtype)


def _unit(x):
    # Normalise rows; a zero row (a point at the camera centre) stays zero instead of NaN.
    n2 = jnp.sum(x * x, axis=-1, keepdims=True)
    return x / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))


def angular_errors(
    bearings: Float[ArrayLike, "n 3"],
    points: Float[ArrayLike, "n 3"],
    R: Float[ArrayLike, "3 3"],
    t: Float[ArrayLike, "3"],
) -> Float[Array, " n"]:
    """Angle (radians, in ``[0, π]``) between each bearing and ``R p + t``.

    A point that lands at the camera centre gets π (it cannot support the pose); a point
    behind the bearing (``b · (R p + t) < 0``) gets more than π/2, so cheirality is part
    of the error.
    """
    b = _unit(jnp.asarray(bearings, jnp.float32))
    q = jnp.asarray(points, jnp.float32) @ jnp.asarray(R, jnp.float32).T
    q = q + jnp.asarray(t, jnp.float32)[None, :]
    nq = jnp.sqrt(jnp.sum(q * q, axis=-1))
    cos = jnp.sum(b * q, axis=-1) / jnp.where(nq > 0, nq, 1.0)
    # atan2 of (|b × q|, b · q) is accurate near 0 where arccos(cos) is not.
    sin = jnp.sqrt(jnp.sum(jnp.cross(b, q) ** 2, axis=-1)) / jnp.where(nq > 0, nq, 1.0)
    return jnp.where(nq > 0, jnp.arctan2(sin, cos), jnp.pi)


def translation_given_rotation(
    bearings: Float[ArrayLike, "n 3"],
    points: Float[ArrayLike, "n 3"],
    R: Float[ArrayLike, "3 3"],
    *,
    weights: Float[ArrayLike, " n"] | Bool[ArrayLike, " n"] | None = None,
) -> Float[Array, "3"]:
    """The least-squares ``t`` of ``[b]ₓ (R p + t) = 0`` for a fixed ``R``.

    With ``P = I − b bᵀ`` (``[b]ₓᵀ[b]ₓ`` for a unit ``b``): ``t = −(Σ w P)⁻¹ Σ w P R p``.
    A small ridge keeps it finite when every bearing is parallel (then ``t`` is not
    determined along them).
    """
    b = _unit(jnp.asarray(bearings, jnp.float32))
    p = jnp.asarray(points, jnp.float32)
    w = _weights(b.shape[0], weights)
    P = jnp.eye(3, dtype=jnp.float32)[None] - b[:, :, None] * b[:, None, :]
    A = jnp.sum(w[:, None, None] * P, axis=0)
    rhs = -jnp.sum(w[:, None] * jnp.einsum("nij,nj->ni", P, p @ jnp.asarray(R).T), axis=0)
    return jnp.linalg.solve(A + 1e-6 * jnp.eye(3, dtype=jnp.float32), rhs)


def _normalisation(p, w):
    """Centroid and mean distance of the weighted points (Hartley normalisation)."""
    total = jnp.maximum(jnp.sum(w), 1e-12)
    mu = jnp.sum(w[:, None] * p, axis=0) / total
    d = jnp.sqrt(jnp.sum((p - mu[None]) ** 2, axis=-1))
    sigma = jnp.maximum(jnp.sum(w * d) / total, 1e-6)
    return mu, sigma


def dlt_pose(
    bearings: Float[ArrayLike, "n 3"],
    points: Float[ArrayLike, "n 3"],
    *,
    weights: Float[ArrayLike, " n"] | Bool[ArrayLike, " n"] | None = None,
) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """Linear absolute pose from ``n ≥ 6`` bearing–point pairs (rows with weight 0 ignored).

    ``[b]ₓ M (p', 1) = 0`` with ``M = [R | t']`` and normalised points ``p' = (p − μ)/σ``
    gives 3 rows (rank 2) of a homogeneous system in ``vec(M)`` per pair; its smallest
    right singular vector is ``M`` up to scale and sign. The sign with ``det > 0`` is the
    rotation's, SVD projects it onto SO(3), and ``t`` is re-solved given ``R``. Noise-free
    pairs in general position give the exact pose.
    """
    b = _unit(jnp.asarray(bearings, jnp.float32))
    p = jnp.asarray(points, jnp.float32)
    w = _weights(b.shape[0], weights)
    mu, sigma = _normalisation(p, w)
    X = jnp.concatenate([(p - mu[None]) / sigma, jnp.ones_like(p[:, :1])], axis=-1)  # (n, 4)
    K = _hat(b)  # (n, 3, 3)
    # Row block of pair i: X_iᵀ ⊗ [b_i]ₓ acting on vec(M) (column-major).
    rows = (X[:, None, :, None] * K[:, :, None, :]).reshape(-1, 3, 12)
    A = (w[:, None, None] * rows).reshape(-1, 12)
    _, _, vt = jnp.linalg.svd(A, full_matrices=False)
    M = vt[-1].reshape(4, 3).T
    M = jnp.where(jnp.linalg.det(M[:, :3]) < 0, -M, M)
    U, _, Vt = jnp.linalg.svd(M[:, :3])
    D = jnp.diag(jnp.stack([1.0, 1.0, jnp.sign(jnp.linalg.det(U @ Vt))]).astype(jnp.float32))
    R = U @ D @ Vt
    return R, translation_given_rotation(b, p, R, weights=w)


def _rz(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def upright_pose(
    bearings: Float[ArrayLike, "n 3"],
    points: Float[ArrayLike, "n 3"],
    *,
    weights: Float[ArrayLike, " n"] | Bool[ArrayLike, " n"] | None = None,
) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """Linear pose with known gravity from ``n ≥ 3`` pairs: ``R = Rz(ψ)``, any ``t``.

    ``R p = c·(pₓ, p_y, 0) + s·(−p_y, pₓ, 0) + (0, 0, p_z)`` makes ``[b]ₓ (R p + t) = 0``
    linear in ``x = (c, s, tₓ, t_y, t_z)``: weighted normal equations, then
    ``ψ = atan2(s, c)`` and ``t`` re-solved given ``R``.
    """
    b = _unit(jnp.asarray(bearings, jnp.float32))
    p = jnp.asarray(points, jnp.float32)
    w = _weights(b.shape[0], weights)
    mu, sigma = _normalisation(p, w)
    # Centring in xy only: a yaw commutes with a shift along z but not with one in xy,
    # so shift by (μx, μy, 0) and fold it into t afterwards (scaling is harmless).
    shift = jnp.stack([mu[0], mu[1], 0.0]).astype(jnp.float32)
    q = (p - shift[None]) / sigma
    zero = jnp.zeros_like(q[:, 0])
    a = jnp.stack([q[:, 0], q[:, 1], zero], -1)
    d = jnp.stack([-q[:, 1], q[:, 0], zero], -1)
    e = jnp.stack([zero, zero, q[:, 2]], -1)
    K = _hat(b)
    G = jnp.concatenate(
        [jnp.einsum("nij,nj->ni", K, a)[..., None], jnp.einsum("nij,nj->ni", K, d)[..., None], K],
        axis=-1,
    )  # (n, 3, 5)
    rhs = -jnp.einsum("nij,nj->ni", K, e)
    GtG = jnp.einsum("n,nki,nkj->ij", w, G, G)
    Gtr = jnp.einsum("n,nki,nk->i", w, G, rhs)
    x = jnp.linalg.solve(GtG + 1e-9 * jnp.eye(5, dtype=jnp.float32), Gtr)
    R = _rz(jnp.arctan2(x[1], x[0]))
    return R, translation_given_rotation(b, p, R, weights=w)


def _residuals(b, p, w, R, t):
    q = p @ R.T + t[None]
    return (jnp.sqrt(w)[:, None] * jnp.cross(b, _unit(q))).reshape(-1)


def _jacobian(b, p, w, R, t):
    """d residuals / d (ω, v) at 0, ``(3n, 6)``, in closed form.

    ``Exp(ω) (R p + t) + v`` moves ``q = R p + t`` by ``−[q]ₓ ω + v``; ``u = q/‖q‖`` by
    ``(I − u uᵀ)/‖q‖`` of that; the residual ``b × u`` by ``[b]ₓ`` of that.
    """
    q = p @ R.T + t[None]
    nq = jnp.sqrt(jnp.sum(q * q, axis=-1))
    nq = jnp.where(nq > 0, nq, 1.0)
    u = q / nq[:, None]
    proj = (jnp.eye(3, dtype=q.dtype)[None] - u[:, :, None] * u[:, None, :]) / nq[:, None, None]
    dq = jnp.concatenate(
        [-_hat(q), jnp.broadcast_to(jnp.eye(3, dtype=q.dtype), q.shape + (3,))], -1
    )
    J = jnp.einsum("nij,njk,nkl->nil", _hat(b), proj, dq)
    return (jnp.sqrt(w)[:, None, None] * J).reshape(-1, 6)


def _perturbed(R, t, delta):
    E = _so3_exp(delta[:3])
    return E @ R, E @ t + delta[3:]


def refine_pose(
    bearings: Float[ArrayLike, "n 3"],
    points: Float[ArrayLike, "n 3"],
    R: Float[ArrayLike, "3 3"],
    t: Float[ArrayLike, "3"],
    *,
    weights: Float[ArrayLike, " n"] | Bool[ArrayLike, " n"] | None = None,
    iterations: int = 10,
    damping: float = 1e-3,
) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """Levenberg–Marquardt on SE(3) of ``Σ w ‖b × (R p + t)/‖R p + t‖‖²`` from ``(R, t)``.

    Each iteration linearises at the current pose with the left perturbation
    ``(ω, v)`` (closed-form Jacobian), solves ``(JᵀJ + λ diag JᵀJ) δ = −Jᵀ r`` and keeps the step only if the
    cost drops (``λ`` ÷ 10, else × 10). The cost never increases; a pose with no
    weighted pair is returned unchanged.
    """
    b = _unit(jnp.asarray(bearings, jnp.float32))
    p = jnp.asarray(points, jnp.float32)
    w = _weights(b.shape[0], weights)
    R = jnp.asarray(R, jnp.float32)
    t = jnp.asarray(t, jnp.float32)

    def cost(R_, t_):
        r = _residuals(b, p, w, R_, t_)
        return jnp.sum(r * r)

    def body(_, carry):
        R_, t_, lam, c = carry
        r = _residuals(b, p, w, R_, t_)
        J = _jacobian(b, p, w, R_, t_)
        H = J.T @ J
        g = J.T @ r
        A = H + lam * jnp.diag(jnp.diag(H)) + 1e-12 * jnp.eye(6, dtype=jnp.float32)
        delta = jnp.linalg.solve(A, -g)
        R_new, t_new = _perturbed(R_, t_, delta)
        c_new = cost(R_new, t_new)
        better = jnp.isfinite(c_new) & (c_new < c)
        return (
            jnp.where(better, R_new, R_),
            jnp.where(better, t_new, t_),
            jnp.where(better, lam * 0.1, lam * 10.0),
            jnp.where(better, c_new, c),
        )

    init = (R, t, jnp.float32(damping), cost(R, t))
    R, t, _, _ = jax.lax.fori_loop(0, iterations, body, init)
    return R, t


def _minimal(solver: str):
    if solver == "dlt":
        return dlt_pose
    if solver == "upright":
        return upright_pose
    raise ValueError(f"expected solver in {tuple(SAMPLE_SIZE)}, got {solver!r}")


def ransac_pose(
    key: jax.Array,
    bearings: Float[ArrayLike, "n 3"],
    points: Float[ArrayLike, "n 3"],
    *,
    mask: Bool[ArrayLike, " n"] | None = None,
    solver: str = "dlt",
    hypotheses: int = 512,
    threshold: float | Float[ArrayLike, ""] = 0.035,
    min_inliers: int = 12,
    refine_rounds: int = 2,
    iterations: int = 10,
) -> PoseEstimate:
    """RANSAC for the pose of a panorama from bearing–point pairs (``mask`` marks the real
    rows of a padded problem).

    ``hypotheses`` minimal samples (``SAMPLE_SIZE[solver]`` distinct valid pairs each,
    drawn from ``key``) are solved at once under ``vmap``; each is scored over all valid
    pairs by ``Σ min(e², τ²)`` with ``e`` the angular error and ``τ = threshold``
    (radians), and the best one is refined (:func:`refine_pose`) on its inliers
    (``e < τ``), ``refine_rounds`` times with the inliers re-selected in between.

    Failure (fewer valid pairs than a sample, no finite hypothesis, or fewer than
    ``min_inliers`` inliers) gives ``success=False``, never NaN: the pose falls back to
    the identity where it is not finite.
    """
    s = SAMPLE_SIZE.get(solver)
    minimal = _minimal(solver)
    b = _unit(jnp.asarray(bearings, jnp.float32))
    p = jnp.asarray(points, jnp.float32)
    n = b.shape[0]
    valid = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    valid = valid & jnp.all(jnp.isfinite(b), -1) & jnp.all(jnp.isfinite(p), -1)
    b = jnp.where(valid[:, None], b, jnp.array([1.0, 0.0, 0.0], jnp.float32)[None])
    p = jnp.where(valid[:, None], p, jnp.array([1.0, 0.0, 0.0], jnp.float32)[None])
    n_valid = jnp.sum(valid)
    if n < s:
        eye = jnp.eye(3, dtype=jnp.float32)
        none = jnp.zeros((n,), bool)
        return PoseEstimate(eye, jnp.zeros(3, jnp.float32), none, jnp.int32(0), jnp.bool_(False))
    prob = valid.astype(jnp.float32) + 1e-12
    prob = prob / jnp.sum(prob)
    keys = jax.random.split(key, hypotheses)
    idx = jax.vmap(lambda k: jax.random.choice(k, n, (s,), replace=False, p=prob))(keys)
    Rs, ts = jax.vmap(minimal)(b[idx], p[idx])
    errs = jax.vmap(angular_errors, in_axes=(None, None, 0, 0))(b, p, Rs, ts)
    tau2 = jnp.asarray(threshold, jnp.float32) ** 2
    score = jnp.sum(jnp.where(valid[None], jnp.minimum(errs**2, tau2), 0.0), axis=-1)
    finite = jnp.all(jnp.isfinite(Rs), (1, 2)) & jnp.all(jnp.isfinite(ts), 1)
    score = jnp.where(finite & jnp.isfinite(score), score, jnp.inf)
    best = jnp.argmin(score)
    R, t = Rs[best], ts[best]

    def round_(_, pose):
        # One copy of the LM loop in the compiled program, whatever refine_rounds is.
        inl = valid & (angular_errors(b, p, *pose) < threshold)
        return refine_pose(b, p, *pose, weights=inl, iterations=iterations)

    R, t = jax.lax.fori_loop(0, refine_rounds, round_, (R, t))
    inliers = valid & (angular_errors(b, p, R, t) < threshold)
    n_inliers = jnp.sum(inliers).astype(jnp.int32)
    ok = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    R = jnp.where(ok, R, jnp.eye(3, dtype=jnp.float32))
    t = jnp.where(ok, t, 0.0)
    success = ok & (n_valid >= s) & (n_inliers >= min_inliers) & jnp.isfinite(score[best])
    return PoseEstimate(R, t, inliers & ok, n_inliers, success)
