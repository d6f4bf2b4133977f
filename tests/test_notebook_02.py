"""notebooks/02_losses.ipynb: the losses it prints are the library's on the same inputs."""

from __future__ import annotations

import re

import jax.numpy as jnp
import numpy as np

from jpanocal import demo, equirect, losses, poses, warp
from notebook_probe import floats_after, png_size
from notebook_runner import run_notebook


def _inputs():
    # The notebook's first cell, verbatim in substance.
    h, w = 64, 128
    depth = demo.box_room_depth(h, w)
    image = demo.box_room_image(depth)
    R = poses.rotation_from_ypr(0.3)
    t = jnp.asarray([0.3, -0.2, 0.05])
    view = warp.warp(image, depth, R, t, mode="zbuffer")
    src = equirect.backproject(depth).reshape(-1, 3)
    tgt = equirect.backproject(view.depth).reshape(-1, 3)
    return src, R, t, tgt, view.mask.reshape(-1)


def test_notebook_02_prints_the_library_losses(tmp_path):
    _, text = run_notebook("02_losses.ipynb", tmp_path)
    src, R, t, tgt, tgt_mask = _inputs()
    m = re.search(r"source points \((\d+), 3\) target points (\d+)", text)
    assert m is not None, text
    assert int(m.group(1)) == 64 * 128 and int(m.group(2)) == int(tgt_mask.sum())
    chamfer, normal = floats_after("Chamfer loss", text), floats_after("normal loss", text)
    assert len(chamfer) == 1 and len(normal) == 1, text
    # The kernel runs the same float32 code on the same CPU as this process: equal up to
    # float32 rounding (1e-6 relative, a few ulp), whatever the summation order.
    np.testing.assert_allclose(
        chamfer[0], float(losses.chamfer_loss(src, R, t, tgt, tgt_mask)), rtol=1e-6
    )
    np.testing.assert_allclose(
        normal[0], float(losses.normal_loss(src, R, t, tgt, tgt_mask)), rtol=1e-6
    )
    # A moved camera inside a box room: every residual is small but not zero.
    assert 0 < chamfer[0] < 0.5 and 0 < normal[0] < 0.5
    assert "saved 02_losses.png" in text
    assert png_size(tmp_path / "02_losses.png") == (11 * 80, 8 * 80)  # figsize × dpi
