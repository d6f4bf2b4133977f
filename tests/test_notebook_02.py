"""notebooks/02_losses.ipynb runs top to bottom and saves its figure."""

from __future__ import annotations

from notebook_runner import run_notebook


def test_notebook_02_runs(tmp_path):
    _, text = run_notebook("02_losses.ipynb", tmp_path)
    assert "saved 02_losses.png" in text and "Chamfer loss" in text
    assert (tmp_path / "02_losses.png").stat().st_size > 10_000
