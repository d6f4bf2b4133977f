"""The report of a job: versions, the per-image CSV, the Markdown table, the before/after
figure (``jpanocal.pipeline`` writes them; re-exported there)."""

from __future__ import annotations

import csv
import platform
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

__all__ = ["SHOWN", "before_after_figure", "table", "versions", "write_csv"]

SHOWN = ("mae", "scale_free_mae", "abs_rel", "rmse", "sq_rel", "delta1")


def versions() -> dict[str, str]:
    import flax
    import optax

    import jpanocal

    return {
        "jpanocal": jpanocal.__version__,
        "jax": jax.__version__,
        "flax": flax.__version__,
        "optax": optax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "devices": str(jax.devices()),
        # Which exact kd-tree served method="kdtree"/"auto" (same neighbours up to ties).
        "kdtree": _kdtree_version(),
        # The oneDNN that ran conv="onednn" in this process (None if nothing used it).
        "onednn": _onednn_version(),
    }


def _onednn_version() -> str | None:
    from jpanocal.models import onednn

    return onednn.version()


def _kdtree_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    from jpanocal import neighbors

    name = neighbors.kdtree_backend()
    try:
        return f"{name} {version(name)}"
    except PackageNotFoundError:
        return name


def write_csv(path: Path, rows: Sequence[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys)
        wr.writeheader()
        wr.writerows(rows)


def table(rows: dict[str, dict], *, metrics: Sequence[str] = SHOWN) -> str:
    """A Markdown table: one row per label, one column per metric."""
    head = "| | " + " | ".join(metrics) + " |"
    sep = "|---|" + "---|" * len(metrics)
    body = [
        f"| {label} | " + " | ".join(f"{m.get(k, float('nan')):.4f}" for k in metrics) + " |"
        for label, m in rows.items()
    ]
    return "\n".join([head, sep, *body])


def before_after_figure(path: Path, panoramas, before, after, *, n: int = 3) -> Path:
    """RGB, depth before, depth after and ground truth for the first ``n`` panoramas.

    The three depth panels of a row share one colour scale (0 to the largest 99th
    percentile of the ground truth and the two predictions) and one colour bar, so that before and after compare by eye; their
    titles carry the image's MAE.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(n, len(panoramas))
    fig, axes = plt.subplots(
        n,
        5,
        figsize=(13.6, 1.9 * n + 0.6),
        squeeze=False,
        gridspec_kw={"width_ratios": [1, 1, 1, 1, 0.05]},
    )
    for i in range(n):
        p = panoramas[i]
        has_gt = p.depth is not None and np.any(np.asarray(p.depth) > 0)
        gt = np.asarray(p.depth) if p.depth is not None else np.zeros_like(before[i])
        # One scale for the row, wide enough for over-estimates to show rather than clip.
        depths = [np.asarray(d) for d in (gt, before[i], after[i])]
        p99 = [
            float(np.percentile(d[np.isfinite(d) & (d > 0)], 99)) for d in depths if np.any(d > 0)
        ]
        vmax = max(p99) if p99 else 1.0

        def title(name, d, gt=gt, has_gt=has_gt):
            if not has_gt:
                return name
            ok = gt > 0
            return f"{name}, MAE {np.mean(np.abs(d[ok] - gt[ok])):.3f} m"

        panels = [
            ("RGB", np.asarray(p.image)),
            (title("before", before[i]), before[i]),
            (title("after", after[i]), after[i]),
            ("ground truth", gt),
        ]
        im = None
        for ax, (name, img) in zip(axes[i, :4], panels, strict=True):
            if img.ndim == 3:
                ax.imshow(np.clip(img, 0, 1))
            else:
                im = ax.imshow(img, cmap="turbo", vmin=0.0, vmax=vmax)
            ax.set_title(name, fontsize=8)
            ax.axis("off")
        fig.colorbar(im, cax=axes[i, 4], label="depth [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
