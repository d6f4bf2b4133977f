"""Localization errors and accuracies (paper Sec. 5.3, Table 3 and Table B.4).

The translation error is the distance (m) between the estimated and the true camera
centres of the query in the reference frame (``−Rᵀ t`` for a pose that follows
``poses.transform``); the rotation error is the angle (°) of ``R_est R_trueᵀ``. A query
that was not localized counts as a failure: both errors are ``inf``, so it is never
accurate and it pulls the medians up (a median is ``inf`` once half the queries fail).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from jaxtyping import ArrayLike, Float

__all__ = ["THRESHOLDS", "accuracy_key", "pose_errors", "summarize_localization"]

#: The paper's accuracy thresholds, ``(metres, degrees)``.
THRESHOLDS = ((0.1, 5.0), (0.2, 10.0))


def pose_errors(
    R: Float[ArrayLike, "3 3"],
    t: Float[ArrayLike, "3"],
    R_true: Float[ArrayLike, "3 3"],
    t_true: Float[ArrayLike, "3"],
) -> tuple[float, float]:
    """``(translation error in m, rotation error in °)`` of ``(R, t)`` against the truth.

    Non-finite input gives ``(inf, inf)``.
    """
    R, t, Rt, tt = (np.asarray(x, np.float64) for x in (R, t, R_true, t_true))
    if not all(np.all(np.isfinite(x)) for x in (R, t, Rt, tt)):
        return math.inf, math.inf
    centre, centre_true = -R.T @ t, -Rt.T @ tt
    dt = float(np.linalg.norm(centre - centre_true))
    # The angle of M = R R_trueᵀ from both its cosine (trace) and its sine (skew part):
    # arccos alone is ill-conditioned near 0°, where float32 rounding would read ~0.02°.
    M = R @ Rt.T
    cos = (np.trace(M) - 1.0) / 2.0
    sin = np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]) / 2.0
    return dt, math.degrees(math.atan2(sin, cos))


def accuracy_key(metres: float, degrees: float) -> str:
    """The summary key of one accuracy threshold, ``"acc_0.1m_5deg"``."""
    return f"acc_{metres:g}m_{degrees:g}deg"


def summarize_localization(
    t_errors: Sequence[float],
    r_errors: Sequence[float],
    success: Sequence[bool],
    *,
    thresholds: Sequence[tuple[float, float]] = THRESHOLDS,
) -> dict[str, float]:
    """Median errors and accuracies over queries; failures count as ``inf`` errors.

    Returns ``queries``, ``localized`` (count), ``failures`` (count), ``median_t_m``,
    ``median_r_deg`` (``inf`` when half the queries or more fail) and one
    :func:`accuracy_key` per threshold (fraction of all queries, failures included).
    No query gives zero counts and NaN statistics.
    """
    te = np.asarray(t_errors, np.float64).reshape(-1)
    re = np.asarray(r_errors, np.float64).reshape(-1)
    ok = np.asarray(success, bool).reshape(-1)
    if not (te.shape == re.shape == ok.shape):
        raise ValueError(
            f"expected errors and success of one length, got {te.shape}, {re.shape}, {ok.shape}"
        )
    te = np.where(ok & np.isfinite(te), te, np.inf)
    re = np.where(ok & np.isfinite(re), re, np.inf)
    n = int(te.size)
    out = {
        "queries": float(n),
        "localized": float(np.sum(np.isfinite(te))),
        "failures": float(n - np.sum(np.isfinite(te))),
        "median_t_m": float(np.median(te)) if n else math.nan,
        "median_r_deg": float(np.median(re)) if n else math.nan,
    }
    for m, d in thresholds:
        out[accuracy_key(m, d)] = float(np.mean((te < m) & (re < d))) if n else math.nan
    return out
