"""experiments/synth_view_bias.py: the real view at a warp's pose, and the bias statistic."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import _standins  # noqa: E402
import synth_view_bias as V  # noqa: E402

from jpanocal import calibrate as C  # noqa: E402
from jpanocal import poses, warp  # noqa: E402
from jpanocal.data import synthetic  # noqa: E402
from jpanocal.data.synthetic import shading  # noqa: E402

H, W = 32, 64


@pytest.fixture(scope="module")
def room():
    spec = synthetic.sample_room(jax.random.key(1), "source", n_cameras=2)
    image, depth = shading.render_jit(spec, 0, h=H, w=W)
    return spec, np.asarray(image), np.asarray(depth)


def test_the_moved_camera_sees_what_the_warp_of_the_true_depth_shows(room):
    """``pose_camera`` puts the camera where ``warp`` renders from: the z-buffer warp of
    the true depth at ``(R, t)`` matches the depth rendered by the moved camera where the
    warp lands (a wrong centre or rotation is off by tens of per cent)."""
    spec, image, depth = room
    R, t = poses.rotation_from_ypr(0.9), jnp.asarray([0.3, -0.2, 0.1])
    moved = V.pose_camera(spec, 0, R, t)
    assert V.inside(moved, 0)
    _, real = shading.render_jit(moved, 0, h=H, w=W)
    res = warp.warp(image, depth, R, t, mode="zbuffer")
    ok = np.asarray(res.mask)
    rel = np.abs(np.asarray(res.depth)[ok] - np.asarray(real)[ok]) / np.asarray(real)[ok]
    # As test_warp's z-buffer check: a pixel blends samples up to one pixel away, and at
    # 32×64 a pixel is 5.6°; furniture edges and occlusion boundaries add outliers.
    assert ok.mean() > 0.7 and np.median(rel) < 0.02
    wrong = V.pose_camera(spec, 0, R, -t)  # the original's convention read as ours
    _, other = shading.render_jit(wrong, 0, h=H, w=W)
    off = np.abs(np.asarray(res.depth)[ok] - np.asarray(other)[ok]) / np.asarray(other)[ok]
    assert np.median(off) > 0.05


def test_identity_pose_has_no_bias_and_cameras_outside_are_refused(room):
    spec, image, depth = room
    model, variables, _ = _standins.mini_with_room(H, W)
    fn = C.make_predict(model)
    predict = lambda x: fn(variables, jnp.asarray(x, jnp.float32))
    d_hat = np.asarray(predict(image[None]))[0]
    for mode in V.MODES:  # the warp at the identity is the image itself: no bias
        got = V.view_bias(
            predict, image, d_hat, image, depth, jnp.eye(3), jnp.zeros(3), mode=mode, gt=depth
        )
        assert abs(got["synth_real"]) < 1e-4 and got["coverage"] > 0.99
        assert got["real_truth"] == pytest.approx(got["synth_truth"], abs=1e-4)
    far = V.pose_camera(spec, 0, jnp.eye(3), jnp.asarray([100.0, 0.0, 0.0]))
    assert not V.inside(far, 0)
    rows = [
        {
            "room": 0,
            "mode": "soft",
            "synth_real": -0.1,
            "synth_truth": 0,
            "real_truth": 0,
            "coverage": 1,
        },
        {
            "room": 1,
            "mode": "soft",
            "synth_real": -0.3,
            "synth_truth": 0,
            "real_truth": 0,
            "coverage": 1,
        },
    ]
    s = V.summary(rows, seed=0, n_resamples=200)
    assert s["soft"]["rooms"] == 2 and s["soft"]["synth_real"]["mean"] == pytest.approx(-0.2)
