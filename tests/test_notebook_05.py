"""Execute notebooks/05_compare_methods.ipynb with nbclient and check its figure and printed metrics."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks" / "05_compare_methods.ipynb"


def _bundled_model_available() -> bool:
    try:
        from jpanocal import models

        return hasattr(models, "load_pretrained")
    except ImportError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(
    not _bundled_model_available(), reason="needs the bundled synthetic-small model"
)
def test_notebook_05(tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NB, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "saved with outputs"
    )
    work = tmp_path / "notebooks"
    work.mkdir()
    env_before = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = str(ROOT) + (os.pathsep + env_before if env_before else "")
    try:
        NotebookClient(
            nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(work)}}
        ).execute()
    finally:
        if env_before is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = env_before
    text = "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "saved compare_methods.png" in text and "no adaptation" in text
    assert (work / "compare_methods.png").stat().st_size > 5000
