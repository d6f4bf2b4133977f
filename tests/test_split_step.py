"""The split calibration step (issue 19): the k-NN searches between two compiled programs.

* ``neighbors.record_searches`` / ``host_search`` / ``replay_searches`` answer a function's
  searches outside it and give exactly what the in-program kd-tree callback gives
  (indices, distances, gradients), also under ``vmap``;
* ``make_step(split=True)`` and the one-program step (``split=False``) make the same
  update from the same state, batch and key, for the default ``ours`` (with its re-level),
  over two steps;
* neither compiled program of the split step holds a host callback, which is what lets
  JAX's persistent compilation cache store them (``jpanocal.compile_cache``).

The cheap 2-conv BN network (tests/_standins.py) at 16×32.
"""

from __future__ import annotations

import _standins
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jpanocal import calibrate as C
from jpanocal import neighbors

H, W = 16, 32


def _cloud(seed, n):
    return jnp.asarray(np.random.default_rng(seed).normal(size=(n, 3)), jnp.float32)


def _loss(q, r, ok):
    d, idx = neighbors.knn(q, r, 4, ref_mask=ok, method="kdtree")
    (self_idx,) = neighbors.knn_indices_many([(q, q, None, 3)], method="kdtree")
    gathered = q[jnp.where(self_idx >= 0, self_idx, 0)]
    return jnp.sum(jnp.where(jnp.isfinite(d), d, 0.0)) + 0.1 * jnp.sum(gathered**2), idx


def test_record_host_replay_equals_the_callback_search_values_and_gradients():
    q, r = _cloud(0, 200), _cloud(1, 300)
    ok = jnp.asarray(np.random.default_rng(2).random(300) > 0.3)
    (_, _), searches, ks = neighbors.record_searches(_loss, q, r, ok)
    assert ks == [4, 3] and len(searches) == 2
    indices = neighbors.host_search(searches, ks)
    assert [i.shape for i in indices] == [(200, 4), (200, 3)]

    def split(q):
        return neighbors.replay_searches(indices, _loss, q, r, ok)

    (want, want_idx), g_want = jax.value_and_grad(_loss, has_aux=True)(q, r, ok)
    (got, got_idx), g_got = jax.value_and_grad(split, has_aux=True)(q)
    np.testing.assert_array_equal(np.asarray(got_idx), np.asarray(want_idx))
    # Same indices, same gathers, same arithmetic: identical up to float32 rounding.
    np.testing.assert_allclose(float(got), float(want), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), rtol=1e-5, atol=1e-6)
    # Masked references never come back; padding stays −1.
    got_idx = np.asarray(got_idx)
    assert np.all(np.asarray(ok)[got_idx[got_idx >= 0]])


def test_record_and_replay_work_under_vmap_and_check_their_indices():
    qs = jnp.stack([_cloud(3, 50), _cloud(4, 50)])
    rs = jnp.stack([_cloud(5, 60), _cloud(6, 60)])
    ok = jnp.ones((2, 60), bool)
    ks_seen = []

    def rec(q, r, o):
        _, s, ks = neighbors.record_searches(_loss, q, r, o)
        ks_seen[:] = ks
        return s

    searches = jax.jit(jax.vmap(rec))(qs, rs, ok)
    indices = neighbors.host_search(searches, ks_seen)
    assert indices[0].shape == (2, 50, 4)
    out = jax.jit(jax.vmap(lambda q, r, o, ix: neighbors.replay_searches(ix, _loss, q, r, o)[0]))(
        qs, rs, ok, indices
    )
    want = jax.vmap(lambda q, r, o: _loss(q, r, o)[0])(qs, rs, ok)
    np.testing.assert_allclose(np.asarray(out), np.asarray(want), rtol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        neighbors.replay_searches([indices[1][0], indices[0][0]], _loss, qs[0], rs[0], ok[0])
    first = [i[0] for i in indices]
    with pytest.raises(RuntimeError, match="more searches"):
        neighbors.replay_searches(first[:1], _loss, qs[0], rs[0], ok[0])
    with pytest.raises(RuntimeError, match="left unused"):
        neighbors.replay_searches([*first, first[0]], _loss, qs[0], rs[0], ok[0])


@pytest.fixture(scope="module")
def setup():
    model, variables, room = _standins.mini_with_room(H, W)
    batch = C.make_batch(room, [0, 1], 3)  # one padded slot
    batch["aug"] = np.asarray([False, True, False])
    return model, variables, jax.tree_util.tree_map(jnp.asarray, batch)


def _leaves(tree):
    return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)])


_STEPS: dict = {}


def _config(method):
    return C.CalibConfig(
        method=method, loss=C.LossConfig(knn_method="kdtree"), optim=C.OptimConfig(lr=1e-3)
    )


def _step(model, method, split):
    # One compile per (method, split) for the whole module.
    if (method, split) not in _STEPS:
        _STEPS[method, split] = C.make_step(model, _config(method), split=split)
    return _STEPS[method, split]


# The default ours: ours-original's terms plus the frozen-scale clouds and the re-level
# (each compile here costs tens of seconds on two cores, so one method).
@pytest.mark.parametrize("method", ["ours"])
def test_split_step_makes_the_one_program_steps_update(setup, method):
    model, variables, batch = setup
    cfg = _config(method)
    runs = {}
    for split in (False, True):
        step = _step(model, method, split)
        assert hasattr(step, "prepare") == split
        state = C.init_state(variables, cfg)
        history = []
        for i in range(2):
            state, m = step(state, batch, jax.random.key(10 + i))
            history.append({k: float(v) for k, v in m.items()})
        runs[split] = (state, history)
    (s0, h0), (s1, h1) = runs[False], runs[True]
    for a, b in zip(h0, h1, strict=True):
        assert a.keys() == b.keys() and a["accepted"] == b["accepted"] == 1.0
        for k in a:
            # Same indices; the forward passes are compiled into different programs,
            # whose float32 fusion may round differently (~1e-7 relative). level_shift
            # is a difference of two mean log depths of order 1, so its rounding is
            # absolute: a few ulp(1) ≈ 1e-7 each (measured 2.7e-7).
            atol = 1e-6 if k == "level_shift" else 1e-7
            np.testing.assert_allclose(b[k], a[k], rtol=2e-5, atol=atol, err_msg=k)
    # The updates themselves: Adam divides by sqrt(v), so a 1e-7 gradient difference
    # can move a parameter by ~1e-7·lr/|g|; 1e-5 of the largest parameter bounds it.
    p0, p1 = _leaves(s0.params), _leaves(s1.params)
    assert np.abs(p1 - _leaves(variables["params"])).max() > 1e-5  # it did move
    np.testing.assert_allclose(p1, p0, atol=1e-5 * np.abs(p0).max())


def test_split_programs_hold_no_host_callback(setup):
    model, variables, batch = setup
    step = _step(model, "ours", True)
    state = C.init_state(variables, _config("ours"))
    key = jax.random.key(0)
    prep = step.prepare.lower(state, batch, key).as_text()
    terms, pred, searches, leaves = step.prepare(state, batch, key)
    assert len(step.ks) == len(searches) > 0
    indices = neighbors.host_search(searches, step.ks)
    upd = step.update.lower(state, batch, terms, pred, leaves, indices).as_text()
    fused = _step(model, "ours", False).lower(state, batch, key).as_text()
    assert "callback" in fused  # the probe finds the kd-tree callback where it is
    assert "callback" not in prep and "callback" not in upd
