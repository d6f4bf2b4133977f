"""notebooks/02_losses.ipynb runs top to bottom and writes its figure."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]


def test_notebook_02_runs(tmp_path):
    nb = nbformat.read(ROOT / "notebooks" / "02_losses.ipynb", as_version=4)
    os.environ["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    text = "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "saved 02_losses.png" in text and "Chamfer loss" in text
    assert (tmp_path / "02_losses.png").stat().st_size > 10_000
