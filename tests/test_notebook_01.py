"""notebooks/01_panorama_geometry.ipynb runs top to bottom and shows its figures."""

from __future__ import annotations

import re

from notebook_runner import images, run_notebook


def test_notebook_01_runs_and_shows_its_figures(tmp_path):
    outputs, text = run_notebook("01_panorama_geometry.ipynb", tmp_path)
    assert len(images(outputs)) >= 4  # RGB/depth, point cloud, stretches, warps
    errors = [
        float(x)
        for x in re.findall(r"median relative error vs the stretched box ([0-9.e+-]+)", text)
    ]
    assert len(errors) == 2 and max(errors) < 1e-3
    cover = [float(x) for x in re.findall(r"coverage ([0-9.]+)", text)]
    assert len(cover) == 2 and min(cover) > 0.8
