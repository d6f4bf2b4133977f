"""What the notebook makers share: writing their cells as a notebook in ``notebooks/``."""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_notebook

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"

#: The first imports of a notebook that draws with matplotlib's file backend (Agg) and
#: writes under a folder: the opening of the first code cell of notebooks 07 and 08.
HEADLESS_IMPORTS = (
    "import os\n"
    "from pathlib import Path\n\n"
    "import jax\n"
    "import matplotlib\n"
    "matplotlib.use('Agg')\n"
    "import matplotlib.pyplot as plt\n"
    "import numpy as np\n\n"
)


def write(cells, name: str) -> Path:
    """Write ``cells`` (nbformat v4 cells) to ``notebooks/<name>``, without outputs, with
    the Python 3 kernel, and say so.

    nbformat gives every new cell a random id; the cells take the ids of the notebook
    already there instead, position by position, so that running a maker whose cells
    have not changed leaves its notebook byte for byte as it was.
    """
    path = NOTEBOOKS / name
    nb = new_notebook(
        cells=cells,
        metadata={
            "kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}
        },
    )
    if path.exists():
        old = nbformat.read(path, as_version=4)
        for cell, was in zip(nb.cells, old.cells, strict=False):
            if "id" in was:
                cell["id"] = was["id"]
    nbformat.write(nb, path)
    print(f"wrote {path}")
    return path
