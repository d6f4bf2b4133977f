"""A generic folder of panoramas: ``rgb/*.png|jpg``, with optional ``depth/<same stem>.png|.npy|.exr``.

Depth is optional: a folder with ``rgb/`` alone, or a panorama whose depth file is
missing, gives ``depth=None`` (no ground truth: calibrated on, predicted, never scored).
Depth in metres is ``raw / depth_scale``. ``depth_scale=None`` picks 1000 for PNGs
(16-bit millimetre depth, the common convention) and 1 for ``.npy`` and ``.exr``
(metres). Invalid depth (non-finite, <= 0, outside ``[min_depth, max_depth]``, and the
optional ``missing`` code of a PNG) becomes 0 (:mod:`jpanocal.data.validity`).

Rooms (the unit of offline mode's per-room split): a stem ``<room>__<camera>`` (two
underscores) names its room; every other panorama belongs to one room named after the
folder. ``room_pattern``, a regular expression searched in each stem, replaces that
rule: its first group names the room (``r"^(.*)_\\d+$"`` puts ``hall_1`` and ``hall_2``
in room ``hall``); a stem it does not match is a bad file.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

from jpanocal.data.io import (
    DEPTH_EXTENSIONS,
    DEPTH_FORMATS,
    BadFileError,
    Entry,
    FileDataset,
    read_depth,
    read_rgb,
)

__all__ = ["FolderDataset", "room_of"]

log = logging.getLogger("jpanocal.data")

_IMAGE_EXT = (".png", ".jpg", ".jpeg")


def _compile(room_pattern: str | None) -> re.Pattern | None:
    if room_pattern is None:
        return None
    try:
        pattern = re.compile(room_pattern)
    except re.error as err:
        raise ValueError(f"expected --room-pattern to be a regular expression: {err}") from None
    if pattern.groups < 1:
        raise ValueError(
            f"expected --room-pattern with a group naming the room, e.g. '^(.*)_\\d+$', "
            f"got {room_pattern!r}"
        )
    return pattern


def room_of(stem: str, *, default: str, room_pattern: str | None = None) -> str | None:
    """The room of a panorama named ``stem``: ``room_pattern``'s first group when a
    pattern is given (None when it does not match), else the part before ``__``, else
    ``default``."""
    pattern = _compile(room_pattern)
    if pattern is not None:
        m = pattern.search(stem)
        return m.group(1) if m is not None and m.group(1) else None
    room, _, cam = stem.partition("__")
    return room if cam else default


class FolderDataset(FileDataset):
    """``root/rgb/*.{png,jpg}`` + optional ``root/depth/*.{png,npy,exr}``, streamed as :class:`Panorama`."""

    name = "folder"

    def _scan(
        self,
        root: Path,
        *,
        depth_scale: float | None = None,
        missing: int | None = None,
        room_pattern: str | None = None,
    ) -> None:
        rgb_dir, depth_dir = root / "rgb", root / "depth"
        if not rgb_dir.is_dir():
            raise BadFileError(
                f"{rgb_dir}: missing (expected {root}/rgb/*.png|*.jpg, and optionally "
                f"{root}/depth/ with depth as {DEPTH_FORMATS})"
            )
        if depth_scale is not None and not depth_scale > 0:
            raise ValueError(f"expected depth_scale > 0, got {depth_scale!r}")
        _compile(room_pattern)  # a bad pattern fails here, once
        self.depth_scale, self.missing = depth_scale, missing
        self.room_pattern = room_pattern
        default_room = root.resolve().name or "folder"

        def entry(rgb: Path) -> Entry:
            cands = [depth_dir / f"{rgb.stem}{ext}" for ext in DEPTH_EXTENSIONS]
            depth = next((c for c in cands if c.is_file()), None)
            room = room_of(rgb.stem, default=default_room, room_pattern=room_pattern)
            if room is None:
                raise BadFileError(
                    f"{rgb}: --room-pattern {room_pattern!r} does not match the name "
                    f"{rgb.stem!r} (or its first group is empty)"
                )
            files = {"rgb": rgb} if depth is None else {"rgb": rgb, "depth": depth}
            return Entry(rgb.stem, room, files, {})

        self._collect(
            sorted(p for p in rgb_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT),
            entry,
            empty=f"{rgb_dir}: empty dataset, no *.png/*.jpg images",
        )
        without = sum("depth" not in e.files for e in self.entries)
        #: How many panoramas have no depth file (no ground truth).
        self.without_depth = without
        if without and depth_dir.is_dir():
            # Some depth but not all: perhaps a typo or an unread format, so say which
            # names were looked for.
            first = next(e for e in self.entries if "depth" not in e.files).camera_id
            log.warning(
                "%s: %d of %d panoramas have no depth file (e.g. %s/%s{%s}; accepted: %s): "
                "calibrated on and predicted, not scored",
                root,
                without,
                len(self.entries),
                depth_dir,
                first,
                "|".join(DEPTH_EXTENSIONS),
                DEPTH_FORMATS,
            )
        elif without:
            log.info("%s: no depth/ folder: panoramas without ground truth", root)

    def _read(self, entry: Entry):
        image = read_rgb(entry.files["rgb"])
        path = entry.files.get("depth")
        if path is None:
            return image, None, {}
        depth = read_depth(path, scale=self.depth_scale, missing=self.missing, **self.depth_range)
        return image, depth, {}
