"""A generic folder of panoramas: ``rgb/*.png|jpg`` with ``depth/<same stem>.png|.npy|.exr``.

Depth in metres is ``raw / depth_scale``. ``depth_scale=None`` picks 1000 for PNGs
(16-bit millimetre depth, the common convention) and 1 for ``.npy`` and ``.exr``
(metres). Invalid depth (non-finite, <= 0, outside ``[min_depth, max_depth]``, and the
optional ``missing`` code of a PNG) becomes 0 (:mod:`jpanocal.data.validity`). Each
panorama is its own room unless the stem reads ``<room>__<camera>`` (two underscores).
"""

from __future__ import annotations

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
from jpanocal.data.validity import MAX_DEPTH, MIN_DEPTH

__all__ = ["FolderDataset"]

_IMAGE_EXT = (".png", ".jpg", ".jpeg")


class FolderDataset(FileDataset):
    """``root/rgb/*.{png,jpg}`` + ``root/depth/*.{png,npy,exr}``, streamed as :class:`Panorama`."""

    name = "folder"

    def __init__(
        self,
        root: str | Path,
        h: int = 256,
        w: int = 512,
        *,
        depth_scale: float | None = None,
        missing: int | None = None,
        skip_bad: bool = False,
        progress: bool = False,
        min_depth: float = MIN_DEPTH,
        max_depth: float = MAX_DEPTH,
    ) -> None:
        super().__init__(
            h, w, skip_bad=skip_bad, progress=progress, min_depth=min_depth, max_depth=max_depth
        )
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: dataset folder not found")
        rgb_dir, depth_dir = root / "rgb", root / "depth"
        for d in (rgb_dir, depth_dir):
            if not d.is_dir():
                raise BadFileError(
                    f"{d}: missing (expected {root}/rgb/*.png|*.jpg and {root}/depth/ "
                    f"with depth as {DEPTH_FORMATS})"
                )
        if depth_scale is not None and not depth_scale > 0:
            raise ValueError(f"expected depth_scale > 0, got {depth_scale!r}")
        self.root, self.depth_scale, self.missing = root, depth_scale, missing
        for rgb in sorted(p for p in rgb_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT):
            cands = [depth_dir / f"{rgb.stem}{ext}" for ext in DEPTH_EXTENSIONS]
            depth = next((c for c in cands if c.is_file()), None)
            room, _, cam = rgb.stem.partition("__")
            files = {"rgb": rgb} if depth is None else {"rgb": rgb, "depth": depth}
            self.entries.append(
                Entry(rgb.stem, room if cam else rgb.stem, files, {"dataset": self.name})
            )
        if not self.entries:
            raise BadFileError(f"{rgb_dir}: empty dataset, no *.png/*.jpg images")

    def _read(self, entry: Entry):
        image = read_rgb(entry.files["rgb"])
        path = entry.files.get("depth")
        if path is None:
            stem = Path(entry.files["rgb"]).stem
            exts = "|".join(DEPTH_EXTENSIONS)
            raise BadFileError(
                f"{self.root / 'depth' / stem}{{{exts}}}: depth file not found for "
                f"{entry.files['rgb']} (accepted: {DEPTH_FORMATS})"
            )
        depth = read_depth(path, scale=self.depth_scale, missing=self.missing, **self.depth_range)
        return image, depth, {}
