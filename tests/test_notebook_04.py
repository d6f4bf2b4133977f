"""notebooks/04_calibrate_a_room.ipynb: one room from biased to calibrated, with error maps."""

from __future__ import annotations

import pytest

from notebook_runner import run_notebook


@pytest.mark.slow
def test_notebook_04(tmp_path):
    work = tmp_path / "notebooks"
    _, text = run_notebook("04_calibrate_a_room.ipynb", work)
    assert "saved calibrate_a_room.png" in text and "MAE" in text
    assert (work / "calibrate_a_room.png").stat().st_size > 5000
