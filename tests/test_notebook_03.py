"""notebooks/03_synthetic_world.ipynb runs top to bottom and draws its two figures."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "03_synthetic_world.ipynb"


@pytest.mark.slow
def test_notebook_03_runs(tmp_path, monkeypatch):
    from nbclient import NotebookClient

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("JPANOCAL_NB_OUT", str(tmp_path))
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "saved with outputs"
    )
    NotebookClient(
        nb,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK.parent)}},
    ).execute()
    assert (tmp_path / "synthetic_gallery.png").stat().st_size > 10_000
    assert (tmp_path / "mean_depth_hist.png").stat().st_size > 5_000
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) == 2
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    for domain in ("source", "dataset", "large", "small", "rotation"):
        assert f"{domain:9s} mean depth" in text
    assert text.count("100% inside") == 5
