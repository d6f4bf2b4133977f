"""3D60 (Zioulis et al., ECCV 2018 / 3DV 2019) in its own layout: renders of Matterport3D,
Stanford2D3D and SunCG from three stereo placements.

Layout (as extracted from its three volumes)::

    root/Center_Left_Down/<source>/<sample>_color_0_Left_Down_0.0.png   colour, 8-bit PNG
    root/Center_Left_Down/<source>/<sample>_depth_0_Left_Down_0.0.exr   depth, float EXR, metres
    root/Right/<source>/<sample>_color_0_Right_0.0.png  (and _depth_..., likewise Up/)

``<source>`` is ``Matterport3D``, ``Stanford2D3D`` or ``SunCG``; ``root`` may also be a
placement folder itself (``root/<source>/...``). The depth file is the colour file with
``color`` replaced by ``depth`` and ``.png`` by ``.exr`` (3D60's split files list them
side by side). Depth is the Euclidean range in metres; its holes are ``inf`` and become
0 with every value outside ``[min_depth, max_depth]`` (:mod:`jpanocal.data.validity`).
EXR is read with the ``OpenEXR`` bindings (a core dependency).

Rooms: a Matterport3D sample is named ``<k>_<house>`` (``10_ed1e790a…ae881``: the k-th
viewpoint of one house), so a name whose first part is a number groups by the rest;
any other name is its own room. The source is ``meta["area"]``.
"""

from __future__ import annotations

from pathlib import Path

from jpanocal.data.io import Entry, FileDataset

__all__ = ["PLACEMENTS", "ThreeD60Dataset", "sample_room"]

#: 3D60's placements: the file-name token → the folder that holds it.
PLACEMENTS = {"Left_Down": "Center_Left_Down", "Right": "Right", "Up": "Up"}


def sample_room(sample: str) -> str:
    """The room (here: house) of a 3D60 sample name: ``"10_ed1e…1"`` → ``"ed1e…1"``."""
    head, sep, rest = sample.partition("_")
    return rest if sep and head.isdigit() and rest else sample


class ThreeD60Dataset(FileDataset):
    """3D60 panoramas with EXR depth, streamed as :class:`Panorama`.

    Args:
        root: the 3D60 folder (holding ``Center_Left_Down/`` ...) or one placement folder.
        h, w: output size (RGB area-resized, depth nearest-resized).
        skip_bad, progress, min_depth, max_depth, allow_aspect: as for every :class:`FileDataset`.
        placement: ``"Left_Down"`` (the centre view, default), ``"Right"`` or ``"Up"``.
        sources: keep only these sources (``["Matterport3D"]``).
    """

    name = "3d60"

    def _scan(
        self,
        root: Path,
        *,
        placement: str = "Left_Down",
        sources: list[str] | tuple[str, ...] | None = None,
    ) -> None:
        if placement not in PLACEMENTS:
            raise ValueError(f"expected placement in {tuple(PLACEMENTS)}, got {placement!r}")
        suffix = f"_color_0_{placement}_0.0.png"
        base = root / PLACEMENTS[placement] if (root / PLACEMENTS[placement]).is_dir() else root
        self.placement = placement

        def entry(rgb: Path) -> Entry | None:
            source, sample = rgb.parent.name, rgb.name[: -len(suffix)]
            if sources is not None and source not in sources:
                return None
            depth = rgb.with_name(f"{sample}_depth_0_{placement}_0.0.exr")
            meta = {"area": source, "sample": sample, "placement": placement}
            files = {"rgb": rgb, "depth": depth}
            return Entry(f"{source}/{sample}", sample_room(sample), files, meta)

        self._collect(
            sorted(base.glob(f"*/*{suffix}")),
            entry,
            empty=f"{root}: empty dataset, no {PLACEMENTS[placement]}/<source>/*{suffix} "
            "(3D60 layout)",
        )
