"""notebooks/05_compare_methods.ipynb: a small version of Figure 6."""

from __future__ import annotations

import pytest

from notebook_runner import run_notebook


@pytest.mark.slow
def test_notebook_05(tmp_path):
    work = tmp_path / "notebooks"
    _, text = run_notebook("05_compare_methods.ipynb", work)
    assert "saved compare_methods.png" in text and "no adaptation" in text
    assert (work / "compare_methods.png").stat().st_size > 5000
