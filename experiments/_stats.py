"""Statistics of the paper tables: bootstrap intervals, scale-free MAE, scale drift.

Plain NumPy (float64), outside ``jit``: these run on a few hundred numbers per table.

* :func:`bootstrap_mean` — percentile bootstrap CI of a mean (rooms of one domain);
* :func:`nested_bootstrap_mean` — the same for a mean of group means (domains, then
  rooms within each);
* :func:`relative_change`, :func:`sign_count` — the paired per-room effect and its sign;
* :func:`scale_free_mae` — MAE after per-image median scaling of the prediction;
* :func:`mean_log_depth`, :func:`scale_drift` — the change of ``mean(ln D̂)`` that
  calibration causes (a pure global rescaling by ``k`` shows up as ``ln k``).

Valid pixels follow ``jpanocal.metrics.depth_metrics``: ground truth finite and ``> 0``,
prediction finite (and ``> 0`` here, since a median ratio and a logarithm need it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "N_RESAMPLES",
    "bootstrap_mean",
    "mean_log_depth",
    "nested_bootstrap_mean",
    "relative_change",
    "scale_drift",
    "scale_free_mae",
    "sign_count",
]

#: Bootstrap resamples of every interval in the tables.
N_RESAMPLES = 2000


def _values(x, what: str) -> np.ndarray:
    a = np.asarray(x, np.float64).reshape(-1)
    if a.size == 0:
        raise ValueError(f"expected at least one {what}, got none")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"expected finite {what}, got {a[~np.isfinite(a)][:3]} among them")
    return a


def _interval(stats: np.ndarray, level: float) -> tuple[float, float]:
    if not 0 < level < 1:
        raise ValueError(f"expected level in (0, 1), got {level}")
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def bootstrap_mean(
    x: Sequence[float],
    *,
    n_resamples: int = N_RESAMPLES,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(mean, lo, hi)``: the sample mean and its percentile bootstrap interval.

    Resamples ``x`` with replacement ``n_resamples`` times (``numpy.random.default_rng
    (seed)``) and takes the ``(1 ± level)/2`` quantiles of the resampled means. For
    large ``n`` the interval tends to ``mean ± z·s/√n`` (``s`` the plug-in standard
    deviation, divisor ``n``); with one value it collapses onto it (no spread to see).
    """
    a = _values(x, "value")
    rng = np.random.default_rng(seed)
    means = a[rng.integers(0, a.size, (n_resamples, a.size))].mean(axis=1)
    return (float(a.mean()), *_interval(means, level))


def nested_bootstrap_mean(
    groups: Mapping[str, Sequence[float]] | Sequence[Sequence[float]],
    *,
    n_resamples: int = N_RESAMPLES,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``(mean, lo, hi)`` of the mean of group means (each domain weighs the same).

    Two-stage bootstrap: each resample draws the groups with replacement, then, inside
    every drawn group independently, its values with replacement; the statistic is the
    mean over the drawn groups of their resampled means. Its variance is, in
    expectation, ``V = (1/G)·mean_g (m_g − m̄)² + (1/G²)·Σ_g s_g²/n_g`` (``m_g`` and
    ``s_g²`` the plug-in mean and variance of group ``g``). Since the spread of the
    group means already holds the within-group noise, the interval is conservative: with
    no true between-group variation it is about √2 wider than the one-level interval.
    """
    vals = [
        _values(g, "value per group")
        for g in (groups.values() if isinstance(groups, Mapping) else groups)
    ]
    if not vals:
        raise ValueError("expected at least one group, got none")
    n_groups = len(vals)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n_groups, n_resamples * n_groups)  # (resample, slot), flat
    slots = np.argsort(picks, kind="stable")
    ends = np.cumsum(np.bincount(picks, minlength=n_groups))
    starts = ends - np.bincount(picks, minlength=n_groups)
    means = np.empty(picks.size)
    for g, a in enumerate(vals):
        # Every slot that drew group g gets its own resample of g's values.
        at = slots[starts[g] : ends[g]]
        means[at] = a[rng.integers(0, a.size, (at.size, a.size))].mean(axis=1)
    stats = means.reshape(n_resamples, n_groups).mean(axis=1)
    grand = float(np.mean([a.mean() for a in vals]))
    return (grand, *_interval(stats, level))


def relative_change(before: float, after: float) -> float:
    """``after/before − 1``: negative when the error went down (−0.1 is 10 % lower)."""
    if not before > 0:
        raise ValueError(f"expected a positive error before, got {before}")
    return float(after) / float(before) - 1.0


def sign_count(changes: Sequence[float]) -> tuple[int, int]:
    """``(improved, n)``: how many of ``n`` paired changes are strictly negative."""
    a = _values(changes, "change")
    return int((a < 0).sum()), int(a.size)


def _valid(pred, gt, mask=None) -> np.ndarray:
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    return ok if mask is None else ok & np.asarray(mask, bool)


def scale_free_mae(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    min_depth: float = 0.1,
    max_depth: float = 10.0,
) -> float:
    """MAE (m) of ``s·pred`` against ``gt`` with ``s = median(gt) / median(pred)``.

    Both medians and the mean run over the valid pixels (see the module docstring).
    ``gt`` is clamped to ``[min_depth, max_depth]`` as in ``metrics.depth_metrics``; the
    prediction is not clamped (a clamp would break the invariance ``s·(c·pred) =
    s'·pred`` for every ``c > 0``, which is the point of the metric). NaN without valid
    pixels.

    Args:
      pred, gt: ``(h, w)`` depth in metres.
      mask: optional ``(h, w)`` bool, restricts the valid set further.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"expected pred of shape {gt.shape} like gt, got {pred.shape}")
    ok = _valid(pred, gt, mask)
    if not ok.any():
        return float("nan")
    p, g = pred[ok], np.clip(gt[ok], min_depth, max_depth)
    return float(np.abs(p * (np.median(g) / np.median(p)) - g).mean())


def mean_log_depth(pred: np.ndarray, gt: np.ndarray, *, mask: np.ndarray | None = None) -> float:
    """``mean(ln pred)`` over the valid pixels (the stretch trigger's statistic); NaN if none."""
    pred = np.asarray(pred, np.float64)
    ok = _valid(pred, np.asarray(gt, np.float64), mask)
    return float(np.log(pred[ok]).mean()) if ok.any() else float("nan")


def scale_drift(
    before: Sequence[np.ndarray], after: Sequence[np.ndarray], gts: Sequence[np.ndarray]
) -> float:
    """Mean over images of ``mean(ln after) − mean(ln before)`` (ln metres).

    Each image's two means run over the same pixels (valid for ``gt`` and both
    predictions), so a calibration that only rescales depth by ``k`` gives ``ln k``.
    Images without such pixels are skipped; NaN if none is left.
    """
    if not len(before) == len(after) == len(gts):
        raise ValueError(
            f"expected as many images each, got {len(before)}, {len(after)}, {len(gts)}"
        )
    d = []
    for b, a, g in zip(before, after, gts, strict=True):
        b, a = np.asarray(b, np.float64), np.asarray(a, np.float64)
        ok = _valid(b, np.asarray(g, np.float64)) & np.isfinite(a) & (a > 0)
        if ok.any():
            d.append(np.log(a[ok]).mean() - np.log(b[ok]).mean())
    return float(np.mean(d)) if d else float("nan")
