"""A generic folder of panoramas: ``rgb/*.png`` with ``depth/<same stem>.png`` or ``.npy``.

Depth in metres is ``raw / depth_scale``. ``depth_scale=None`` picks 1000 for PNGs
(millimetre depth, the common convention) and 1 for ``.npy`` (metres). Zero, NaN and
negative depth, and the optional ``missing`` code, become 0 (invalid). Each panorama
is its own room unless the stem reads ``<room>__<camera>`` (two underscores).
"""

from __future__ import annotations

from pathlib import Path

from jpanocal.data.io import (
    BadFileError,
    Entry,
    FileDataset,
    read_depth_npy,
    read_depth_png,
    read_rgb,
)

__all__ = ["FolderDataset"]

_IMAGE_EXT = (".png", ".jpg", ".jpeg")


class FolderDataset(FileDataset):
    """``root/rgb/*.{png,jpg}`` + ``root/depth/*.{png,npy}``, streamed as :class:`Panorama`."""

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
    ) -> None:
        super().__init__(h, w, skip_bad=skip_bad, progress=progress)
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: dataset folder not found")
        rgb_dir, depth_dir = root / "rgb", root / "depth"
        for d in (rgb_dir, depth_dir):
            if not d.is_dir():
                raise BadFileError(
                    f"{d}: missing (expected {root}/rgb/*.png and {root}/depth/*.png|*.npy)"
                )
        if depth_scale is not None and not depth_scale > 0:
            raise ValueError(f"expected depth_scale > 0, got {depth_scale!r}")
        self.root, self.depth_scale, self.missing = root, depth_scale, missing
        for rgb in sorted(p for p in rgb_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT):
            cands = [depth_dir / f"{rgb.stem}{ext}" for ext in (".png", ".npy")]
            depth = next((c for c in cands if c.is_file()), cands[0])
            room, _, cam = rgb.stem.partition("__")
            self.entries.append(
                Entry(
                    rgb.stem,
                    room if cam else rgb.stem,
                    {"rgb": rgb, "depth": depth},
                    {"dataset": self.name},
                )
            )
        if not self.entries:
            raise BadFileError(f"{rgb_dir}: empty dataset, no *.png/*.jpg images")

    def _read(self, entry: Entry):
        image = read_rgb(entry.files["rgb"])
        path = Path(entry.files["depth"])
        if not path.is_file():
            raise BadFileError(f"{path}: depth file not found for {entry.files['rgb']}")
        if path.suffix == ".npy":
            depth = read_depth_npy(path, scale=self.depth_scale or 1.0)
        else:
            depth = read_depth_png(path, scale=self.depth_scale or 1000.0, missing=self.missing)
        return image, depth, {}
