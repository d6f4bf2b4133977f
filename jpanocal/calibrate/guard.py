"""Whether a finished calibration's network may be presented as its result (issue 18).

The step's divergence guard (``calibrate.step``) reverts each update that leaves
non-finite parameters or collapses the prediction. This module judges the run as a
whole, host side, on what the pipeline evaluated: a network is *not* a result if

* a parameter or running statistic is NaN or Inf;
* it collapsed: on the evaluation panoramas it predicts valid (> 0, finite) depth on
  fewer than :data:`~jpanocal.calibrate.step.COLLAPSE_RATIO` × the pixels that the
  input network did;
* no update was applied: every step was skipped (non-finite loss or gradient) or
  reverted, so the "calibrated" network is the input one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from jpanocal.calibrate.step import COLLAPSE_RATIO

__all__ = ["coverage", "failure", "tree_finite"]


def tree_finite(tree: Any) -> bool:
    """Whether every floating-point leaf of ``tree`` is finite."""
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.asarray(leaf)
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            return False
    return True


def coverage(pred: Any) -> float:
    """The fraction of pixels of ``pred`` (any shape) with valid (> 0, finite) depth."""
    a = np.asarray(pred, np.float32)
    if a.size == 0:
        return float("nan")
    return float(np.mean(np.isfinite(a) & (a > 0)))


def failure(
    variables: Any,
    before: Any,
    after: Any,
    history: Sequence[dict],
    *,
    ratio: float = COLLAPSE_RATIO,
) -> str | None:
    """Why the network ``variables`` is not a usable result, or None if it is.

    ``before``/``after``: the input and the calibrated network's predictions on the
    same evaluation panoramas; ``history``: the run's per-step metrics (``accepted``).
    """
    if not tree_finite(variables):
        return "its parameters hold NaN or Inf"
    c0, c1 = coverage(before), coverage(after)
    if np.isfinite(c0) and c0 > 0 and not c1 >= ratio * c0:
        return (
            f"it collapsed: it predicts valid depth on {c1:.0%} of the evaluation pixels, "
            f"{c0:.0%} before calibration"
        )
    applied = sum(bool(h.get("accepted", h.get("finite", 1.0))) for h in history)
    if history and not applied:
        return (
            f"no update was applied: all {len(history)} steps were skipped (non-finite loss) "
            "or reverted by the divergence guard"
        )
    return None
