"""The supervised bound ``gt``: every entry is supervised by the depth of the image it sees.

Issue 39: ``gt`` trained its augmented views (a panorama re-rendered at a random pose, or
stretched by k) against the *original* camera's depth. Now each view is synthesised from
the true depth (``augment.synthesize_with_depth``) and its target is that view's depth:
``S_dpt^k(D)`` for a stretch, the z-buffer splat's range for a warp. Checked against the
analytic box room (``tests/oracles.box_depth``) and through the step's own wiring.
"""

from __future__ import annotations

import _standins
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import oracles
from jpanocal import augment
from jpanocal import calibrate as C
from jpanocal.calibrate.step import synthesized_batch
from jpanocal.calibrate.terms import SYNTH_STREAM

H, W = 64, 128
RAYS = oracles.rays(H, W)
MEDIUM = ((-2.0, -1.6, -1.3), (2.4, 1.8, 1.5))  # mean ln D ≈ 0.62: a warp
LARGE = ((-4.5, -4.0, -1.6), (4.0, 5.0, 2.6))  # mean ln D ≈ 1.1 > 0.9: a stretch
jpair = jax.jit(augment.synthesize_with_depth)


def box(b):
    d = oracles.box_depth(RAYS, *b)
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.random((H, W, 3)), jnp.float32), jnp.asarray(d, jnp.float32)


def test_warped_view_target_is_the_depth_rendered_at_that_pose():
    img, d = box(MEDIUM)
    key = jax.random.key(2)
    p = augment.synthesis_params(key, d)
    assert not bool(p.stretched) and np.linalg.norm(p.t) > 0.5  # a clearly moved camera
    _, target = jpair(key, img, d)
    R, t = np.asarray(p.R, np.float64), np.asarray(p.t, np.float64)
    # The new camera sits at −Rᵀt, its pixel ray d points along Rᵀd in the source frame.
    analytic = oracles.box_depth(RAYS @ R, *MEDIUM, origin=-R.T @ t)
    target = np.asarray(target)
    valid = target > 0
    assert valid.mean() > 0.8  # the 4-pixel z-buffer footprint leaves few holes
    rel = np.abs(target[valid] - analytic[valid]) / analytic[valid]
    # As test_warp's z-buffer check at 64×128: a pixel blends samples up to one pixel
    # (2.8°) away, so on oblique walls and at creases the range is off by a few per cent;
    # measured median 0.3 %, 95th percentile under 3 %.
    assert np.median(rel) < 0.01
    assert (rel < 0.03).mean() >= 0.95
    # The old target (the original camera's depth) is far off for the same view.
    old = np.abs(np.asarray(d)[valid] - analytic[valid]) / analytic[valid]
    assert np.median(old) > 0.1


def test_stretched_view_target_is_the_box_scaled_by_k():
    img, d = box(LARGE)
    for seed in range(2):
        key = jax.random.key(seed)
        p = augment.synthesis_params(key, d)
        assert bool(p.stretched)
        k = float(p.k)
        image, target = jpair(key, img, d)
        # The image is synthesize's stretch (the same draw), the target S_dpt^k(D). Jitted
        # against op by op: XLA fuses the row maps' atan2 differently (measured 3.8e-6).
        np.testing.assert_allclose(image, augment.synthesize(key, img, d), atol=1e-5)
        scale = np.asarray([k, k, 1.0])
        analytic = oracles.box_depth(
            RAYS, np.multiply(LARGE[0], scale), np.multiply(LARGE[1], scale)
        )
        rel = (np.abs(np.asarray(target) - analytic) / analytic)[1:-1]  # polar rows clamp
        # Bilinear resampling along a column: on a face off by second order in the row
        # spacing, across a crease by up to several per cent (stretch's own tests).
        assert np.median(rel) < 0.003
        assert np.percentile(rel, 90) < 0.015
        # The old target (the unstretched depth) is off wherever a wall is in view (the
        # floor and ceiling keep their range under a stretch in x and y): measured 90th
        # percentile 49-53 %.
        old = np.abs(np.asarray(d) - analytic)[1:-1] / analytic[1:-1]
        assert np.percentile(old, 90) > 0.3


@pytest.fixture(scope="module")
def mini():
    model, variables, room = _standins.mini_with_room(32, 64, cameras=2)
    return model, variables, room


def test_the_step_supervises_each_view_with_its_own_depth(mini):
    """Through the step's wiring: the gt term's target for an augmented entry is
    ``synthesize_with_depth`` of the entry's key; an original entry keeps its depth;
    and the loss is 0 where the network would predict exactly those targets."""
    model, variables, room = mini
    cfg = C.CalibConfig(method="gt")
    state = C.init_state(variables, cfg)
    batch = jax.tree_util.tree_map(
        jnp.asarray, C.make_batch(room, [0, 0, 1], 4, aug=[False, True, True])
    )
    key = jax.random.key(5)
    synth = synthesized_batch(model, cfg, state.params, state, batch, key)
    keys = jax.vmap(lambda k: jax.random.fold_in(k, SYNTH_STREAM))(jax.random.split(key, 4))
    for i in (1, 2):
        im, dep = augment.synthesize_with_depth(keys[i], batch["image"][i], batch["depth"][i])
        # Vmapped against one call op by op: the splat's weight sums round in another
        # order (measured up to 1.4e-5 on values in [0, 1] and on metres); a wrong key or
        # a wrong depth moves most pixels by 0.1 or more.
        np.testing.assert_allclose(synth["image"][i], im, atol=1e-4)
        np.testing.assert_allclose(synth["depth"][i], dep, atol=1e-4)
        assert not np.allclose(synth["depth"][i], batch["depth"][i])
    np.testing.assert_array_equal(synth["depth"][0], batch["depth"][0])
    np.testing.assert_array_equal(synth["image"][3], batch["image"][3])  # padding
    terms, _ = C.batch_terms(model, cfg, state.params, state, batch, key)
    np.testing.assert_allclose(terms["gt"]["b"], synth["depth"], atol=1e-6)
    exact = {"gt": {**terms["gt"], "a": terms["gt"]["b"]}}
    per, _ = jax.vmap(lambda t: C.panorama_loss(t, cfg.loss))(exact)
    np.testing.assert_allclose(per, 0.0, atol=1e-7)
    per_net, _ = jax.vmap(lambda t: C.panorama_loss(t, cfg.loss))(terms)
    assert np.all(np.asarray(per_net)[:3] > 0)  # the untrained network does not


def test_unsupervised_methods_keep_the_original_depth(mini):
    """Only a method that reads ground truth synthesises from it: ours' augmented views
    are A(I, D̂) with the network's prediction, and the batch's depth is left as it was."""
    model, variables, room = mini
    cfg = C.CalibConfig(method="ours")
    state = C.init_state(variables, cfg)
    batch = jax.tree_util.tree_map(jnp.asarray, C.make_batch(room, [0, 1], 2, aug=[True, True]))
    key = jax.random.key(1)
    synth = synthesized_batch(model, cfg, state.params, state, batch, key)
    np.testing.assert_array_equal(synth["depth"], batch["depth"])
    keys = jax.vmap(lambda k: jax.random.fold_in(k, SYNTH_STREAM))(jax.random.split(key, 2))
    pred = C.predict_sharded(model, variables, np.asarray(batch["image"]))
    want = augment.synthesize(keys[0], batch["image"][0], jnp.asarray(pred[0]))
    np.testing.assert_allclose(synth["image"][0], want, atol=1e-4)  # as above
