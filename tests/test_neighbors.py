"""knn: exactness against a float64 brute force, masks, padding, NaN, gradients, errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _params import KNN_METHODS

import oracles
from jpanocal import neighbors
from jpanocal.neighbors import knn

METHODS = KNN_METHODS


def _cloud(n, seed):
    return np.random.default_rng(seed).uniform(-3, 3, (n, 3)).astype(np.float32)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(("n", "m", "k"), [(300, 700, 1), (300, 1100, 15), (5, 40, 3)])
def test_knn_matches_brute_force(maybe_jit, method, n, m, k):
    q, r = _cloud(n, 0), _cloud(m, 1)
    mask = np.random.default_rng(2).uniform(size=m) > 0.3
    # block_size 64 exercises the query padding and several blocks
    f = maybe_jit(lambda q, r, mk: knn(q, r, k, ref_mask=mk, method=method, block_size=64))
    d, idx = f(q, r, mask)
    od, oidx = oracles.knn_brute(q, r, k, mask)
    np.testing.assert_array_equal(np.asarray(idx), oidx)
    # The same float32 differences, squared and summed over 3 coordinates, against float64
    # on the same float32 inputs: a few ulps, measured 1.8e-7 relative (was rtol 1e-5,
    # atol 1e-6: the nearest squared distances here are ≥ 0.0019).
    np.testing.assert_allclose(np.asarray(d), od, rtol=1e-6)
    assert mask[np.asarray(idx)].all()


@pytest.mark.parametrize("method", METHODS)
def test_padding_when_fewer_valid_refs_than_k(method):
    q, r = _cloud(10, 0), _cloud(20, 1)
    mask = np.zeros(20, bool)
    mask[[3, 7]] = True
    d, idx = jax.jit(lambda q, r, mk: knn(q, r, 5, ref_mask=mk, method=method))(q, r, mask)
    idx, d = np.asarray(idx), np.asarray(d)
    assert set(np.unique(idx[:, :2])) <= {3, 7}
    assert (idx[:, 2:] == -1).all() and np.isinf(d[:, 2:]).all()
    assert np.isfinite(d[:, :2]).all()


@pytest.mark.parametrize("method", METHODS)
def test_nan_points_never_neighbours(method):
    q, r = _cloud(50, 0), _cloud(80, 1)
    r[::3] = np.nan
    q[5] = np.nan
    d, idx = jax.jit(lambda q, r: knn(q, r, 4, method=method))(q, r)
    idx = np.asarray(idx)
    assert not np.isin(idx, np.arange(0, 80, 3)).any()
    assert (idx[5] == -1).all() and np.isinf(np.asarray(d)[5]).all()
    od, oidx = oracles.knn_brute(q, r, 4)
    np.testing.assert_array_equal(idx, oidx)


@pytest.mark.parametrize("method", METHODS)
def test_gradient_matches_finite_differences(method):
    # Queries on a 1.5 m lattice, each with its own 3 refs at 0.1, 0.2, 0.3 m: the
    # neighbour sets and their order cannot change under the 1e-3 FD step, so the
    # loss is smooth there and FD is a fair reference.
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(*[np.arange(3.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    q = (1.5 * g + rng.uniform(-0.05, 0.05, g.shape)).astype(np.float32)
    u = rng.normal(size=(3,) + q.shape)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    r = np.concatenate([q + s * u[i] for i, s in enumerate((0.1, 0.2, 0.3))]).astype(np.float32)

    @jax.jit
    def f(q, r):
        d, _ = knn(q, r, 3, method=method)
        return jnp.sum(d * jnp.arange(1.0, 4.0)[None, :])

    gq, gr = jax.jit(jax.grad(f, argnums=(0, 1)))(q, r)
    for g, x, which in ((gq, q, 0), (gr, r, 1)):
        dirn = rng.normal(size=x.shape).astype(np.float32)
        eps = 1e-3
        xp, xm = x + eps * dirn, x - eps * dirn
        args_p = (xp, r) if which == 0 else (q, xp)
        args_m = (xm, r) if which == 0 else (q, xm)
        fd = (f(*args_p) - f(*args_m)) / (2 * eps)
        # float32 FD: the loss (9.72, a sum of 81 terms) is resolved to a few ulps (~2e-6)
        # and the perturbed coordinates (≤ 4.5 m) to 2.4e-7 of the 1e-3 step, so the
        # quotient (~1.35 along the query direction) to ~1e-3 relative. Measured: 1.4e-3
        # (queries, kd-tree) and 5e-5 (references).
        np.testing.assert_allclose(float(jnp.sum(g * dirn)), float(fd), rtol=5e-3)


@pytest.mark.parametrize("method", METHODS)
def test_padding_and_nan_give_zero_gradient(method):
    q, r = _cloud(6, 0), _cloud(8, 1)
    r[2] = np.nan
    mask = np.zeros(8, bool)
    mask[:3] = True  # two valid (0, 1), one NaN (2)
    f = lambda q, r: jnp.sum(
        jnp.where(jnp.isfinite(d := knn(q, r, 4, ref_mask=mask, method=method)[0]), d, 0.0)
    )
    gq, gr = jax.jit(jax.grad(f, argnums=(0, 1)))(q, r)
    assert np.all(np.isfinite(np.asarray(gq))) and np.all(np.isfinite(np.asarray(gr)))
    assert np.all(np.asarray(gr)[2:] == 0)


@pytest.mark.parametrize("method", METHODS)
def test_vmap_equals_loop(method):
    qs = np.stack([_cloud(30, i) for i in range(3)])
    rs = np.stack([_cloud(50, 10 + i) for i in range(3)])
    f = jax.jit(lambda q, r: knn(q, r, 2, method=method))
    d, idx = jax.jit(jax.vmap(f))(qs, rs)
    for i in range(3):
        di, ii = f(qs[i], rs[i])
        np.testing.assert_array_equal(np.asarray(idx[i]), np.asarray(ii))
        np.testing.assert_allclose(np.asarray(d[i]), np.asarray(di), rtol=1e-6)


def test_auto_is_kdtree_on_cpu():
    q, r = _cloud(20, 0), _cloud(30, 1)
    a = knn(q, r, 2, method="auto")[1]
    b = knn(q, r, 2, method="kdtree")[1]
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (
            (np.zeros((4, 2), np.float32), np.zeros((5, 3), np.float32), 1),
            {},
            r"query of shape \(n, 3\), got \(4, 2\)",
        ),
        (
            (np.zeros((4, 3), np.float32), np.zeros((1, 5, 3), np.float32), 1),
            {},
            r"ref of shape \(m, 3\), got \(1, 5, 3\)",
        ),
        ((np.zeros((4, 3), np.float32), np.zeros((5, 3), np.float32), 0), {}, "k to be an int ≥ 1"),
        ((np.zeros((4, 3), np.float32), np.zeros((5, 3), np.float32), 6), {}, "k ≤ m = 5"),
        (
            (np.zeros((4, 3), np.float32), np.zeros((5, 3), np.float32), 1),
            {"ref_mask": np.ones(5)},
            "dtype bool",
        ),
        (
            (np.zeros((4, 3), np.float32), np.zeros((5, 3), np.float32), 1),
            {"ref_mask": np.ones(4, bool)},
            r"ref_mask of shape",
        ),
        (
            (np.zeros((4, 3), np.float32), np.zeros((5, 3), np.float32), 1),
            {"method": "faiss"},
            "method in",
        ),
        ((np.zeros((4, 3), np.int32), np.zeros((5, 3), np.float32), 1), {}, "floating dtype"),
    ],
)
def test_bad_input_raises(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        knn(*args, **kwargs)


@pytest.mark.parametrize("method", ["kdtree", "blockwise"])
def test_knn_indices_many_equals_knn(method):
    """Several searches in one call give knn()'s indices, padding and masking included."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(120, 3)).astype(np.float32)
    b = rng.normal(size=(90, 3)).astype(np.float32)
    a[3] = np.nan  # a NaN query gets no neighbours; as a reference it is never chosen
    ok_a = rng.uniform(size=120) > 0.3
    ok_b = np.zeros(90, bool)
    ok_b[:4] = True  # fewer valid references than k: padded with -1
    got = neighbors.knn_indices_many([(a, a, ok_a, 7), (a, b, ok_b, 6)], method=method)
    want = (
        neighbors.knn(a, a, 7, ref_mask=ok_a, method=method)[1],
        neighbors.knn(a, b, 6, ref_mask=ok_b, method=method)[1],
    )
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert np.all(np.asarray(got[0])[3] == -1) and not np.any(np.asarray(got[0]) == 3)
    assert np.all(np.asarray(got[1])[:, 4:] == -1)
    with pytest.raises(ValueError, match="k ≤ m"):
        neighbors.knn_indices_many([(a, b, ok_b, 91)], method=method)


def test_kdtree_backend_choice(monkeypatch):
    monkeypatch.delenv("JPANOCAL_KDTREE", raising=False)
    assert neighbors.kdtree_backend() == "pykdtree"  # a core dependency
    monkeypatch.setenv("JPANOCAL_KDTREE", "SciPy ")
    assert neighbors.kdtree_backend() == "scipy"
    monkeypatch.setenv("JPANOCAL_KDTREE", "faiss")
    with pytest.raises(ValueError, match="JPANOCAL_KDTREE"):
        neighbors.kdtree_backend()
    monkeypatch.setenv("JPANOCAL_KDTREE", "pykdtree")
    monkeypatch.setattr(neighbors, "_pykdtree", lambda: None)  # as if not installed
    with pytest.raises(ImportError, match="pip install pykdtree"):
        neighbors.kdtree_backend()
    monkeypatch.delenv("JPANOCAL_KDTREE")
    assert neighbors.kdtree_backend() == "scipy"  # the fallback


def test_kdtree_backends_agree_on_a_panorama(monkeypatch):
    """Both trees on a grid-like panorama cloud (many exact ties), masked and NaN refs,
    through one compiled function: the variable is read at run time."""
    from jpanocal import demo, equirect, poses

    src = np.asarray(equirect.backproject(demo.box_room_depth(32, 64)).reshape(-1, 3))
    R, t = poses.rotation_from_ypr(0.3), np.asarray([0.2, -0.1, 0.05], np.float32)
    q = np.asarray(poses.transform(src, R, t))
    r = src.copy()
    r[::7] = np.nan
    mask = np.random.default_rng(0).uniform(size=len(r)) > 0.2
    f = jax.jit(lambda q, r, m: knn(q, r, 15, ref_mask=m, method="kdtree"))
    calls = {"scipy": 0}
    real = neighbors._scipy_query

    def counted(*a):
        calls["scipy"] += 1
        return real(*a)

    monkeypatch.setattr(neighbors, "_scipy_query", counted)
    out = {}
    for backend in ("pykdtree", "scipy"):
        monkeypatch.setenv("JPANOCAL_KDTREE", backend)
        out[backend] = [np.asarray(a) for a in f(q, r, mask)]
    assert calls["scipy"] == 1  # the second call ran SciPy, the first did not
    (d_p, i_p), (d_s, i_s) = out["pykdtree"], out["scipy"]
    ok = mask & np.isfinite(r).all(1)
    assert ok[i_p].all() and ok[i_s].all()
    np.testing.assert_array_equal(d_p, d_s)  # the same distances, column by column
    # Indices differ only where distances tie exactly.
    differ = i_p != i_s
    # A backstop only: the loop below checks that every differing index is an exact tie.
    # Measured: 0 of the 30,720 indices differ.
    assert differ.mean() < 0.05
    for row, col in zip(*np.nonzero(differ), strict=True):
        assert np.count_nonzero(d_s[row] == d_s[row, col]) > 1


@pytest.mark.parametrize("backend", ["pykdtree", "scipy"])
def test_kdtree_holds_only_valid_refs(monkeypatch, backend):
    """Masked refs stay out of the tree. pykdtree's own query mask would keep them in
    it: zeroed at the origin, next to the zeroed masked queries, they made each such
    query scan one leaf of ~10⁵ identical points (a 256×512 step: 35 s instead of 7)."""
    monkeypatch.setenv("JPANOCAL_KDTREE", backend)
    sizes = []
    if backend == "pykdtree":
        real = neighbors._pykdtree()

        def tree(data, **kw):
            sizes.append(len(data))
            return real(data, **kw)

        monkeypatch.setattr(neighbors, "_pykdtree", lambda: tree)
    else:
        real = neighbors._scipy_query

        def tree(query, ref, k):
            sizes.append(len(ref))
            return real(query, ref, k)

        monkeypatch.setattr(neighbors, "_scipy_query", tree)
    q, r = _cloud(200, 0), _cloud(500, 1)
    mask = np.zeros(500, bool)
    mask[::5] = True
    q[:50] = 0.0  # queries at the origin, where the masked refs are zeroed
    d, idx = jax.jit(lambda q, r, m: knn(q, r, 4, ref_mask=m, method="kdtree"))(q, r, mask)
    assert sizes == [100]
    od, oidx = oracles.knn_brute(q, r, 4, mask)
    np.testing.assert_array_equal(np.asarray(idx), oidx)
