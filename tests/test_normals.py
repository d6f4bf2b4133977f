"""Normals: float64 PCA oracle, planes, the sign rule, degenerate gradients, grid normals."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import demo, equirect, normals


def test_smallest_eigenvector_matches_eigh():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 3, 3))
    c = (a @ a.transpose(0, 2, 1)).astype(np.float32)
    ref = np.linalg.eigh(c.astype(np.float64))[1][..., 0]
    got = np.asarray(jax.jit(normals.smallest_eigenvector)(jnp.asarray(c)))
    # 1 − |cos| floors at the float32 norm of ``got`` (~1e-7); the eigenvector error itself
    # (~eps / relative eigengap, gaps ≥ 0.009 of the trace here) is far below it.
    # Measured 1.1e-7 (tightened from 1e-4).
    assert np.abs(np.sum(got * ref, -1)).min() > 1 - 1e-6


def test_smallest_eigenvector_jvp_matches_float64_finite_differences():
    # Well-separated spectra (eigenvalue gaps ≥ 0.5 of the trace scale): the custom JVP
    # against central differences of float64 eigh, signs aligned to the primal.
    rng = np.random.default_rng(1)
    q = np.linalg.qr(rng.normal(size=(200, 3, 3)))[0]
    lam = np.sort(rng.uniform(0, 1, (200, 3)), -1) + np.asarray([0.0, 0.5, 1.0])
    c = np.einsum("nij,nj,nkj->nik", q, lam, q)
    dc = rng.normal(size=c.shape)
    dc = dc + dc.transpose(0, 2, 1)

    def v64(m):
        return np.linalg.eigh(m)[1][..., 0]

    h = 1e-6
    v0 = v64(c)
    vp, vm = v64(c + h * dc), v64(c - h * dc)
    vp *= np.sign(np.sum(vp * v0, -1, keepdims=True))
    vm *= np.sign(np.sum(vm * v0, -1, keepdims=True))
    ref = (vp - vm) / (2 * h)
    v, dv = jax.jit(lambda a, b: jax.jvp(normals.smallest_eigenvector, (a,), (b,)))(
        jnp.asarray(c, jnp.float32), jnp.asarray(dc, jnp.float32)
    )
    sign = np.sign(np.sum(np.asarray(v) * v0, -1, keepdims=True))
    # Measured: 4e-6 of the largest derivative (float32 inputs, the 1e-6·tr regulariser).
    np.testing.assert_allclose(np.asarray(dv) * sign, ref, rtol=0, atol=5e-5 * np.abs(ref).max())


@pytest.mark.parametrize(
    "c", [np.diag([1.0, 1.0, 0.0]), np.diag([1.0, 0.0, 0.0]), np.zeros((3, 3)), np.eye(3)]
)
def test_degenerate_covariances_are_finite(c):
    c = jnp.asarray(c, jnp.float32)
    v = jax.jit(normals.smallest_eigenvector)(c)
    jac = jax.jit(jax.jacfwd(normals.smallest_eigenvector))(c)
    assert np.isfinite(np.asarray(v)).all() and np.isfinite(np.asarray(jac)).all()
    assert abs(float(jnp.linalg.norm(v)) - 1) < 1e-6  # float32 unit vector; measured 0
    # Reverse mode under jit too: for the zero covariance this was NaN (XLA-optimised
    # transpose of the clamped 1/trace factors), even with a zero cotangent.
    for weight in (0.0, 1.0):
        g = jax.jit(jax.grad(lambda c_, w=weight: w * normals.smallest_eigenvector(c_).sum()))(c)
        assert np.isfinite(np.asarray(g)).all()


def test_estimate_normals_matches_pca_oracle(maybe_jit):
    rng = np.random.default_rng(1)
    p = rng.uniform(-1, 1, (400, 3)).astype(np.float32)
    p[:, 2] = 0.3 * np.sin(2 * p[:, 0]) + 0.01 * p[:, 2]
    got = np.asarray(maybe_jit(lambda x: normals.estimate_normals(x, k=15))(p))
    ref = oracles.pca_normals(p, 15)
    # The float32 normalisation floor, as above: measured 1 − |cos| = 1.0e-7 (was 1e-4).
    assert np.abs(np.sum(got * ref, -1)).min() > 1 - 1e-6


def test_sign_rule_points_to_the_neighbour_majority():
    rng = np.random.default_rng(2)
    p = rng.uniform(-1, 1, (300, 3)).astype(np.float32)
    p[:, 2] = 0.2 * p[:, 0] ** 2  # convex upwards: most neighbours lie above the tangent plane
    n = np.asarray(jax.jit(normals.estimate_normals)(p))
    _, idx = oracles.knn_brute(p, p, 15)
    s = oracles.pca_normals(p, 15)
    n_pos = (np.einsum("nd,nkd->nk", s, p[idx] - p[:, None]) > 0).sum(1)
    expected = np.where((n_pos < 7.5)[:, None], -s, s)  # PyTorch3D: flip if n_pos < K/2
    # The float32 normalisation floor, as above: measured 1 − cos = 9.4e-8 (was 1e-4).
    assert (np.sum(n * expected, -1) > 1 - 1e-6).all()
    assert (expected[:, 2] > 0).mean() > 0.85  # on this bowl: mostly upwards (measured 0.90)


def test_masked_points_are_excluded_and_get_zero():
    rng = np.random.default_rng(3)
    p = rng.uniform(-1, 1, (200, 3)).astype(np.float32)
    p[:, 2] = 0.0
    p[:20] = [0.0, 0.0, 5.0]  # masked outliers would tilt the plane
    mask = np.ones(200, bool)
    mask[:20] = False
    n = np.asarray(jax.jit(lambda x, m: normals.estimate_normals(x, mask=m))(p, mask))
    assert (n[:20] == 0).all()
    assert np.abs(n[20:, 2]).min() > 1 - 1e-6  # float32 floor; measured 6e-8 (was 1e-4)
    g = jax.jit(
        jax.grad(lambda x: jnp.sum(normals.estimate_normals(x, mask=jnp.asarray(mask)) ** 3))
    )(p)
    assert np.isfinite(np.asarray(g)).all()


def test_vmap_equals_loop():
    rng = np.random.default_rng(4)
    ps = rng.uniform(-1, 1, (3, 100, 3)).astype(np.float32)
    batched = jax.vmap(lambda x: normals.estimate_normals(x, k=8))(ps)
    for i in range(3):
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(normals.estimate_normals(ps[i], k=8)), atol=1e-5
        )  # float32 reassociation in the batched kernels, amplified by 1/eigengap: a 1-ulp
        # change of these points moves their normals by up to 6.4e-6 (measured; the vmap
        # itself measured 0 here)


def test_grid_normals_agree_on_walls_and_differ_at_edges():
    depth = demo.box_room_depth(64, 128)
    pts = equirect.backproject(depth)
    g = np.asarray(jax.jit(normals.grid_normals)(pts))
    kn = np.asarray(jax.jit(normals.estimate_normals)(pts.reshape(-1, 3))).reshape(64, 128, 3)
    # Which wall each pixel sees: the axis whose exit distance is the minimum.
    p = np.asarray(pts)
    lo, hi = np.array([-2.0, -1.5, -1.2]), np.array([3.0, 2.5, 1.4])
    gap = np.minimum(np.abs(p - lo), np.abs(p - hi))
    axis = gap.argmin(-1)
    wall = (
        axis * 2 + (np.abs(p - hi) < np.abs(p - lo))[np.arange(64)[:, None], np.arange(128), axis]
    )
    # A pixel is inside a wall when its 8 grid neighbours (wrapped columns, clamped
    # rows) see the same wall; otherwise the central differences straddle an edge.
    pad = np.concatenate([wall[:1], wall, wall[-1:]], 0)
    same = np.ones_like(wall, bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            same &= np.roll(pad, -dc, axis=1)[1 + dr : 65 + dr] == wall
    inner = same.copy()
    inner[:1] = inner[-1:] = False  # pole rows: one-sided row differences
    truth = np.eye(3)[axis]
    # On a plane the central-difference cross product is exact up to float32 rounding:
    # measured 1 − |cos| = 6e-8 (tightened from 1e-3).
    assert np.abs(np.sum(g * truth, -1))[inner].min() > 1 - 1e-6
    cos = np.abs(np.sum(g * kn, -1))
    # kNN neighbourhoods are 3-D balls: they also straddle an edge within ~0.3 m of it.
    far = inner & (np.sort(gap, -1)[..., 1] > 0.3)
    # Near the poles the 64×128 grid is sparse, so a 15-NN ball can be wider than 0.3 m:
    # require agreement on 99% of those pixels. 1 − cos < 1e-3 (2.6°) tells a ball on one
    # wall (exact to float32) from one that reaches another wall (off by up to 1.5e-2):
    # measured 99.05% of these pixels agree to 1e-6 and 0.61% are off by more than 1e-3.
    assert np.quantile(cos[far], 0.01) > 0.999
    # Grid normals face the viewer.
    assert (np.sum(g * p, -1) <= 1e-6).all()
    # At the box's edges (grid neighbours on two walls) the grid normal is a blend of two
    # walls, unlike the truth of either.
    edge = ~same
    assert np.abs(np.sum(g * truth, -1))[edge].min() < 0.95


def test_bad_input():
    with pytest.raises(ValueError, match=r"points of shape \(n, 3\)"):
        normals.estimate_normals(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="dtype bool"):
        normals.estimate_normals(np.zeros((20, 3), np.float32), mask=np.ones(20))
    with pytest.raises(ValueError, match=r"points of shape \(h, w, 3\)"):
        normals.grid_normals(np.zeros((20, 3), np.float32))
