"""The absolute-pose solver of map-free localization against float64 NumPy/SciPy oracles.

Poses follow ``poses.transform``: a reference point ``p`` lands at ``R p + t`` in the
query frame and a correct pair has ``b ∝ R p + t``. The oracles below re-derive the
linear solver and the refinement's minimum from scratch in float64 (NumPy SVD, SciPy's
``least_squares``), without importing the library's solver.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from jpanocal.apps.localization import solver as S

# --- oracles and data ------------------------------------------------------------------


def _hat(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def dlt_oracle(b, p):
    """float64 DLT: null vector of the stacked ``[b]ₓ [R | t] (p, 1) = 0``, projected onto
    SO(3), then the least-squares ``t`` given ``R``."""
    b = np.asarray(b, np.float64)
    p = np.asarray(p, np.float64)
    mu = p.mean(0)
    sigma = np.linalg.norm(p - mu, axis=1).mean()
    X = np.c_[(p - mu) / sigma, np.ones(len(p))]
    A = np.concatenate([np.kron(X[i][None], _hat(b[i])) for i in range(len(b))])
    M = np.linalg.svd(A)[2][-1].reshape(4, 3).T
    if np.linalg.det(M[:, :3]) < 0:
        M = -M
    U, _, Vt = np.linalg.svd(M[:, :3])
    R = U @ Vt
    # t given R: least squares of (I - b b^T)(R p + t) = 0.
    P = np.eye(3)[None] - b[:, :, None] * b[:, None, :]
    t = -np.linalg.solve(P.sum(0), np.einsum("nij,nj->i", P, p @ R.T))
    return R, t


def cost_oracle(b, p, R, t):
    q = p @ R.T + t
    r = np.cross(b, q / np.linalg.norm(q, axis=1, keepdims=True))
    return float(np.sum(r * r))


def refine_oracle(b, p, R0, t0):
    """SciPy's ``least_squares`` on the same residuals, ``b × (R p + t)/‖R p + t‖``."""

    def res(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        q = p @ R.T + x[3:]
        return np.cross(b, q / np.linalg.norm(q, axis=1, keepdims=True)).ravel()

    x0 = np.r_[Rotation.from_matrix(R0).as_rotvec(), t0]
    x = least_squares(res, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    return Rotation.from_rotvec(x[:3]).as_matrix(), x[3:]


def problem(seed, n, *, outliers=0.0, noise=0.0, upright=False):
    """Random pose, points 1–4 m from the reference in every direction, their bearings
    (``noise``: Gaussian, radians per axis), a fraction of them replaced by random rays."""
    rng = np.random.default_rng(seed)
    if upright:
        yaw = rng.uniform(-math.pi, math.pi)
        R = Rotation.from_euler("z", yaw).as_matrix()
    else:
        R = Rotation.random(random_state=seed).as_matrix()
    t = rng.uniform(-1.0, 1.0, 3)
    d = rng.normal(size=(n, 3))
    p = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1.0, 4.0, (n, 1))
    q = p @ R.T + t
    b = q / np.linalg.norm(q, axis=1, keepdims=True)
    b = b + noise * rng.normal(size=b.shape)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    bad = rng.choice(n, int(round(outliers * n)), replace=False)
    r = rng.normal(size=(len(bad), 3))
    b[bad] = r / np.linalg.norm(r, axis=1, keepdims=True)
    inlier = np.ones(n, bool)
    inlier[bad] = False
    return b.astype(np.float32), p.astype(np.float32), R, t, inlier


def rot_deg(R, R_true):
    # SciPy's rotation vector of R R_trueᵀ (orthonormalised first): accurate near 0°, where
    # arccos((tr − 1)/2) turns a 1e-7 deviation from orthogonality into ~0.02°.
    M = np.asarray(R, np.float64) @ np.asarray(R_true, np.float64).T
    return math.degrees(Rotation.from_matrix(M).magnitude())


# --- tests -------------------------------------------------------------------------------


def test_angular_errors_match_numpy(maybe_jit):
    b, p, R, t, _ = problem(0, 20, noise=0.01)
    got = np.asarray(maybe_jit(S.angular_errors)(b, p, R.astype(np.float32), t.astype(np.float32)))
    q = p.astype(np.float64) @ R.T + t
    # Normalised in float64 first: arccos near 0 amplifies a 1e-7 error in |b| by 1/sin.
    b64 = b / np.linalg.norm(b.astype(np.float64), axis=1, keepdims=True)
    cos = np.sum(b64 * q, 1) / np.linalg.norm(q, axis=1)
    np.testing.assert_allclose(got, np.arccos(np.clip(cos, -1, 1)), atol=2e-6)
    # A point behind the bearing is more than 90° off; one at the camera centre gets π.
    eye, zero = np.eye(3, dtype=np.float32), np.zeros(3, np.float32)
    odd = S.angular_errors(
        np.array([[1, 0, 0], [1, 0, 0]], np.float32),
        np.array([[-2, 0.1, 0], [0, 0, 0]], np.float32),
        eye,
        zero,
    )
    assert odd[0] > math.pi / 2 and odd[1] == pytest.approx(math.pi)


@pytest.mark.parametrize("seed", range(6))
def test_dlt_recovers_a_noiseless_pose(seed, maybe_jit):
    # Six pairs is the linear solver's minimum; float32 SVD keeps the error near 1e-6.
    b, p, R, t, _ = problem(seed, 6)
    R_est, t_est = maybe_jit(S.dlt_pose)(b, p)
    assert np.abs(np.asarray(R_est) - R).max() < 1e-4
    assert np.abs(np.asarray(t_est) - t).max() < 1e-4


@pytest.mark.parametrize("seed", range(4))
def test_upright_recovers_a_noiseless_yaw_pose(seed, maybe_jit):
    b, p, R, t, _ = problem(seed, 3, upright=True)
    R_est, t_est = maybe_jit(S.upright_pose)(b, p)
    assert np.abs(np.asarray(R_est) - R).max() < 1e-4
    assert np.abs(np.asarray(t_est) - t).max() < 1e-4


def test_dlt_matches_the_float64_oracle_on_noisy_pairs():
    # Same algebra, float32 against float64: with 0.1° of noise over 100 pairs the two
    # null vectors agree to ~1e-5; 1e-3 leaves room for float32 rounding of the SVD.
    b, p, R, t, _ = problem(7, 100, noise=2e-3)
    R_est, t_est = S.dlt_pose(b, p)
    R_o, t_o = dlt_oracle(b, p)
    assert np.abs(np.asarray(R_est) - R_o).max() < 1e-3
    assert np.abs(np.asarray(t_est) - t_o).max() < 1e-3
    # The mask drops rows: a weighted solve over 100 rows, 40 of them garbage with
    # weight 0, equals the solve over the 60 others.
    junk = np.random.default_rng(1).normal(size=(40, 3)).astype(np.float32)
    w = np.r_[np.ones(60), np.zeros(40)].astype(np.float32)
    R_w, t_w = S.dlt_pose(np.r_[b[:60], junk], np.r_[p[:60], junk], weights=w)
    R_60, t_60 = S.dlt_pose(b[:60], p[:60])
    np.testing.assert_allclose(np.asarray(R_w), np.asarray(R_60), atol=1e-4)
    np.testing.assert_allclose(np.asarray(t_w), np.asarray(t_60), atol=1e-4)


def test_refine_pose_reaches_the_scipy_minimum(maybe_jit):
    b, p, R, t, _ = problem(3, 80, noise=3e-3)
    # Start 3° and 10 cm away from the truth.
    R0 = (Rotation.from_rotvec([0.03, -0.03, 0.02]).as_matrix() @ R).astype(np.float32)
    t0 = (t + np.array([0.1, -0.05, 0.05])).astype(np.float32)
    fn = maybe_jit(functools.partial(S.refine_pose, iterations=15))
    R_est, t_est = (np.asarray(x, np.float64) for x in fn(b, p, R0, t0))
    R_o, t_o = refine_oracle(b.astype(np.float64), p.astype(np.float64), R0, t0)
    # Both minimise the same cost: equal minima (float32 residuals: ~1e-9 of a cost
    # ~1e-3), and the same minimiser to ~1e-4 (its sensitivity to float32 rounding).
    assert cost_oracle(b, p, R_est, t_est) == pytest.approx(cost_oracle(b, p, R_o, t_o), rel=1e-3)
    assert rot_deg(R_est, R_o) < 0.01
    assert np.abs(t_est - t_o).max() < 1e-3
    # And the cost never goes up, even from the minimum itself.
    R1, t1 = fn(b, p, R_est.astype(np.float32), t_est.astype(np.float32))
    assert cost_oracle(b, p, np.asarray(R1, np.float64), np.asarray(t1, np.float64)) <= (
        cost_oracle(b, p, R_est, t_est) * (1 + 1e-5)
    )


N_PAD = 256  # every RANSAC problem here is padded to one size: one compilation


@functools.cache
def _ransac():
    # RANSAC is only run jitted: eagerly its LM loop and vmapped solves are dispatched
    # op by op (~20 s per call on the 2-core CPU against 0.1 s compiled).
    return jax.jit(functools.partial(S.ransac_pose, threshold=0.01, hypotheses=512))


def _padded(key, b, p, *, seed=0):
    """RANSAC on ``(b, p)`` padded with masked random rows to :data:`N_PAD`."""
    junk = np.random.default_rng(seed).normal(size=(N_PAD - len(b), 3)).astype(np.float32)
    mask = np.arange(N_PAD) < len(b)
    return _ransac()(key, np.r_[b, junk], np.r_[p, junk], mask=mask)


@pytest.mark.parametrize("seed", range(4))
def test_ransac_recovers_a_noiseless_pose_among_30_percent_outliers(seed):
    b, p, R, t, inlier = problem(seed, 200, outliers=0.3)
    est = _padded(jax.random.key(seed), b, p, seed=seed)
    assert bool(est.success)
    assert np.abs(np.asarray(est.R) - R).max() < 1e-4
    assert np.abs(np.asarray(est.t) - t).max() < 1e-4
    np.testing.assert_array_equal(np.asarray(est.inliers)[:200], inlier)


@pytest.mark.parametrize("seed", range(8))
def test_ransac_with_outliers_and_noise_matches_the_oracle(seed):
    # 30 % random rays and 1 mrad (0.06°) Gaussian noise on the rest, threshold 10 mrad.
    # Expected error of the least-squares pose: ~σ·d/√n ≈ 1e-3 · 2.5 m / 12 ≈ 0.2 mm and
    # ≈ 0.005°; the tolerances (5 mm, 0.05°) are 10× that, against the truth. Against the
    # float64 oracle on the true inliers (same cost, same set) they are much tighter.
    b, p, R, t, inlier = problem(100 + seed, 200, outliers=0.3, noise=1e-3)
    # 56 masked garbage rows of padding must change nothing.
    est = _padded(jax.random.key(seed), b, p, seed=seed)
    assert bool(est.success)
    R_est, t_est = np.asarray(est.R, np.float64), np.asarray(est.t, np.float64)
    assert rot_deg(R_est, R) < 0.05 and np.linalg.norm(t_est - t) < 5e-3
    found = np.asarray(est.inliers)
    assert not found[200:].any()
    assert (found[:200] == inlier).mean() > 0.99
    R_o, t_o = refine_oracle(b[inlier].astype(np.float64), p[inlier].astype(np.float64), R, t)
    assert rot_deg(R_est, R_o) < 0.01 and np.linalg.norm(t_est - t_o) < 1e-3


def test_ransac_fails_cleanly_on_degenerate_input():
    b, p, *_ = problem(5, N_PAD)
    fn = _ransac()
    for mask in (np.zeros(N_PAD, bool), np.arange(N_PAD) < 5):  # no pair; fewer than a sample
        est = fn(jax.random.key(0), b, p, mask=mask)
        assert not bool(est.success)
        assert np.all(np.isfinite(np.asarray(est.R))) and np.all(np.isfinite(np.asarray(est.t)))
        assert not np.asarray(est.inliers)[~mask].any()
    # All bearings random: no pose explains 12 of them.
    rays = np.random.default_rng(0).normal(size=(N_PAD, 3)).astype(np.float32)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    est = fn(jax.random.key(0), rays, p, mask=np.ones(N_PAD, bool))
    assert not bool(est.success) and np.all(np.isfinite(np.asarray(est.R)))
    # Too few rows for a sample at all (a static shape): a failure, not an exception.
    est = S.ransac_pose(jax.random.key(0), b[:4], p[:4])
    assert not bool(est.success) and est.inliers.shape == (4,)
    with pytest.raises(ValueError, match="solver"):
        S.ransac_pose(jax.random.key(0), b, p, solver="p3p")


def test_upright_ransac_works_under_vmap_over_problems():
    # One sample per function, batched by the caller: two problems at once.
    probs = [problem(s, 64, outliers=0.2, upright=True) for s in (1, 2)]
    b = jnp.stack([x[0] for x in probs])
    p = jnp.stack([x[1] for x in probs])
    fn = jax.jit(
        jax.vmap(lambda k, b_, p_: S.ransac_pose(k, b_, p_, solver="upright", threshold=0.01))
    )
    est = fn(jax.random.split(jax.random.key(0), 2), b, p)
    for i, (_, _, R, t, _) in enumerate(probs):
        assert np.abs(np.asarray(est.R[i]) - R).max() < 1e-4
        assert np.abs(np.asarray(est.t[i]) - t).max() < 1e-4
