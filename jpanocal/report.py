"""The report of a job: versions, the per-image CSV, the Markdown table, the before/after
figure of panoramas spread over the rooms (``jpanocal.pipeline`` writes them;
re-exported there)."""

from __future__ import annotations

import csv
import platform
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

__all__ = ["SHOWN", "before_after_figure", "spread_over_rooms", "table", "versions", "write_csv"]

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


def spread_over_rooms(panoramas: Sequence, n: int) -> list[int]:
    """Indices of up to ``n`` panoramas taken round-robin over their rooms
    (``data.io.room_key``, in order of first appearance): the first of each room, then
    the second of each, and so on, so that ``n`` rooms or more give ``n`` rooms."""
    from jpanocal.data.io import room_key

    rooms: dict[str, list[int]] = {}
    for i, p in enumerate(panoramas):
        rooms.setdefault(room_key(p), []).append(i)
    picked: list[int] = []
    depth = 0
    while len(picked) < min(n, len(panoramas)):
        for idx in rooms.values():
            if depth < len(idx) and len(picked) < n:
                picked.append(idx[depth])
        depth += 1
    return picked


def _label(p) -> str:
    text = f"{p.room} · {p.camera_id}" if str(p.camera_id) != str(p.room) else str(p.room)
    return text if len(text) <= 44 else text[:41] + "..."


def before_after_figure(path: Path, panoramas, before, after, *, n: int = 3) -> Path:
    """RGB, depth before, depth after and ground truth for ``n`` panoramas spread over
    the rooms (:func:`spread_over_rooms`); the suptitle names them.

    The ground-truth column is drawn only when one of the shown panoramas has ground
    truth (a row without says so). The depth panels of a row share one colour scale (0
    to the largest 99th percentile of the ground truth and the two predictions) and one
    colour bar, so that before and after compare by eye; with ground truth their titles
    carry the image's MAE.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = spread_over_rooms(panoramas, n)
    rows = max(len(shown), 1)
    has_gt = [p.depth is not None and np.any(np.asarray(p.depth) > 0) for p in panoramas]
    with_gt = any(has_gt[i] for i in shown)
    cols = 4 if with_gt else 3
    fig, axes = plt.subplots(
        rows,
        cols + 1,
        figsize=(3.4 * cols + 0.4, 1.9 * rows + 0.8),
        squeeze=False,
        gridspec_kw={"width_ratios": [1] * cols + [0.05]},
    )
    for r, i in enumerate(shown):
        p = panoramas[i]
        b, a = np.asarray(before[i]), np.asarray(after[i])
        gt = np.asarray(p.depth) if has_gt[i] else None
        # One scale for the row, wide enough for over-estimates to show rather than clip.
        depths = [d for d in (gt, b, a) if d is not None]
        p99 = [
            float(np.percentile(d[np.isfinite(d) & (d > 0)], 99)) for d in depths if np.any(d > 0)
        ]
        vmax = max(p99) if p99 else 1.0

        def title(name, d, gt=gt):
            if gt is None:
                return name
            ok = gt > 0
            return f"{name}, MAE {np.mean(np.abs(d[ok] - gt[ok])):.3f} m"

        panels = [(_label(p), np.asarray(p.image)), (title("before", b), b), (title("after", a), a)]
        if with_gt:
            panels.append(("ground truth" if gt is not None else "no ground truth", gt))
        im = None
        for ax, (name, img) in zip(axes[r, :cols], panels, strict=True):
            if img is None:
                pass
            elif img.ndim == 3:
                ax.imshow(np.clip(img, 0, 1))
            else:
                im = ax.imshow(img, cmap="turbo", vmin=0.0, vmax=vmax)
            ax.set_title(name, fontsize=8)
            ax.axis("off")
        fig.colorbar(im, cax=axes[r, cols], label="depth [m]")
    n_rooms = len({_room(p) for p in panoramas})
    fig.suptitle(
        f"{len(shown)} of {len(panoramas)} evaluated panoramas, "
        f"from {len({_room(panoramas[i]) for i in shown})} of {n_rooms} room(s): "
        + ", ".join(str(panoramas[i].camera_id) for i in shown)
        + ("" if with_gt else " (no ground truth)"),
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _room(p) -> str:
    from jpanocal.data.io import room_key

    return room_key(p)
