"""notebooks/01_panorama_geometry.ipynb runs top to bottom and shows its figures."""

from __future__ import annotations

import os
import re
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "01_panorama_geometry.ipynb"


def test_notebook_01_runs_and_shows_its_figures():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "saved with outputs"
    )
    env_path = os.environ.get("PYTHONPATH", "")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env_path) if p)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        NotebookClient(
            nb,
            timeout=300,
            kernel_name="python3",
            resources={"metadata": {"path": str(NOTEBOOK.parent)}},
        ).execute()
    finally:
        os.environ["PYTHONPATH"] = env_path
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    pngs = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(pngs) >= 4  # RGB/depth, point cloud, stretches, warps
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    errors = [
        float(x)
        for x in re.findall(r"median relative error vs the stretched box ([0-9.e+-]+)", text)
    ]
    assert len(errors) == 2 and max(errors) < 1e-3
    cover = [float(x) for x in re.findall(r"coverage ([0-9.]+)", text)]
    assert len(cover) == 2 and min(cover) > 0.8
