"""Batches, splits and schedules of a calibration run (host side, no jit).

``filter_panoramas`` drops or refuses unusable panoramas, ``make_batch`` stacks a step's
panoramas (padded to one shape, so one compile), ``split_rooms`` is the per-room offline
split and ``offline_schedule`` the step list of an offline run, a pure function of the
seed. ``calibrate.loops`` drives them.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from jpanocal.data.io import split_cameras

log = logging.getLogger("jpanocal.calibrate")

__all__ = ["filter_panoramas", "make_batch", "offline_schedule", "room_folder", "split_rooms"]


def _check_panorama(p, h: int | None = None, w: int | None = None) -> str | None:
    """Why a panorama cannot be used, or None if it can."""
    image = np.asarray(p.image)
    if image.ndim != 3 or image.shape[-1] != 3:
        return f"expected image of shape (h, w, 3), got {image.shape}"
    if h is not None and image.shape[:2] != (h, w):
        return f"expected image of shape ({h}, {w}, 3), got {image.shape}"
    if image.shape[0] % 32 or image.shape[1] % 32:
        return f"expected h and w divisible by 32, got {image.shape[:2]}"
    if not np.all(np.isfinite(image)):
        return "image holds NaN or Inf"
    return None


def filter_panoramas(panoramas: Sequence, *, skip_bad: bool) -> list:
    """Drop (and log) unusable panoramas under ``skip_bad``; otherwise raise ``ValueError``."""
    out, hw = [], None
    for i, p in enumerate(panoramas):
        why = _check_panorama(p, *(hw or (None, None)))
        if why is None:
            hw = hw or tuple(np.asarray(p.image).shape[:2])
            out.append(p)
        elif skip_bad:
            log.warning("skipping panorama %d (room %s): %s", i, getattr(p, "room", "?"), why)
        else:
            raise ValueError(f"panorama {i}: {why} (use skip_bad to skip it)")
    return out


def make_batch(
    panoramas: Sequence,
    indices: Sequence[int],
    batch_size: int,
    *,
    aug: Sequence[bool] | None = None,
    with_depth: bool = True,
    source: Sequence | None = None,
    source_indices: Sequence[int] | None = None,
) -> dict:
    """Stack ``panoramas[indices]`` into a batch dict, padded to ``batch_size``.

    Padding repeats the last panorama with ``valid=False`` so that every step has the
    same shape (one compilation) and no padded entry can produce a NaN.
    """
    idx = list(indices)
    n = len(idx)
    if n == 0 or n > batch_size:
        raise ValueError(f"expected 1..{batch_size} indices, got {n}")
    pad = idx + [idx[-1]] * (batch_size - n)
    batch = {
        "image": np.stack([np.asarray(panoramas[i].image, np.float32) for i in pad]),
        "valid": np.arange(batch_size) < n,
    }
    if with_depth:
        batch["depth"] = np.stack([_depth_or_zeros(panoramas[i]) for i in pad])
    # Always present (all False without augmentation): one batch structure, one compile.
    a = list(aug) if aug is not None else [False] * n
    batch["aug"] = np.asarray(a + [False] * (batch_size - n), bool)
    if source is not None:
        sidx = list(source_indices) + [source_indices[-1]] * (batch_size - n)
        batch["src_image"] = np.stack([np.asarray(source[i].image, np.float32) for i in sidx])
        batch["src_depth"] = np.stack([np.asarray(source[i].depth, np.float32) for i in sidx])
    return batch


def _depth_or_zeros(p):
    if p.depth is None:
        return np.zeros(np.asarray(p.image).shape[:2], np.float32)
    return np.asarray(p.depth, np.float32)


def split_rooms(
    panoramas: Sequence, fraction: float, *, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Per-room split of ``panoramas`` into (train indices, held-out indices).

    The one split rule of the project, ``jpanocal.data.io.split_cameras``: rooms keyed by
    ``(meta["area"], room)``, ``max(1, round(fraction · n))`` training cameras per room,
    always leaving a held-out camera in a room of two or more, deterministic in ``seed``
    and independent of the input order. A room with a single panorama trains on it.
    """
    if not 0 < fraction < 1:
        raise ValueError(f"expected split fraction in (0, 1), got {fraction}")
    items = [
        _Item(i, getattr(p, "room", 0), getattr(p, "camera_id", str(i)), getattr(p, "meta", {}))
        for i, p in enumerate(panoramas)
    ]
    train, test = split_cameras(items, fraction, seed=seed)
    return [it.index for it in train], [it.index for it in test]


class _Item(NamedTuple):
    # What split_cameras reads of a panorama, plus its position in the input.
    index: int
    room: Any
    camera_id: Any
    meta: dict


def offline_schedule(
    train: Sequence[int], n_aug: int, batch_size: int, epochs: int, *, key: jax.Array
) -> list[tuple[list[int], list[bool], int]]:
    """The step list of an offline run: originals plus ``n_aug`` augmented copies of each.

    Each epoch shuffles the ``len(train) · (1 + n_aug)`` entries with a permutation
    drawn from ``fold_in(key, epoch)``: a pure function of the seed.
    """
    entries = [(i, a > 0) for i in train for a in range(1 + n_aug)]
    out = []
    for e in range(epochs):
        perm = np.asarray(jax.random.permutation(jax.random.fold_in(key, e), len(entries)))
        order = [entries[j] for j in perm]
        for s in range(0, len(order), batch_size):
            chunk = order[s : s + batch_size]
            out.append(([i for i, _ in chunk], [a for _, a in chunk], e))
    return out


def room_folder(room: str) -> str:
    """A folder name for a room key (``"area_1/office_3"`` → ``"area_1_office_3"``)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in room).strip("_") or "room"
