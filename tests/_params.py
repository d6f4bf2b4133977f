"""Shared test parameters.

``KNN_METHODS``: every exact neighbour back end, as values of ``knn(method=...)``. The
two kd-tree entries pass the same ``"kdtree"`` and carry a ``kdtree_backend`` mark that
``conftest._kdtree_backend`` turns into ``$JPANOCAL_KDTREE`` for the test. pykdtree is
in the ``test`` extra, so CI runs both trees; without it the pykdtree cases fail with
the install hint rather than skip.
"""

from __future__ import annotations

import pytest

KNN_METHODS = [
    "blockwise",
    pytest.param("kdtree", id="kdtree-pykdtree", marks=pytest.mark.kdtree_backend("pykdtree")),
    pytest.param("kdtree", id="kdtree-scipy", marks=pytest.mark.kdtree_backend("scipy")),
]
