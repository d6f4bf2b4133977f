"""Matterport3D panoramas as rendered by Pano3D (Albanis et al., 2021), in its own layout.

Layout (one folder per Matterport3D building, inside a part folder such as ``M3D_high``)::

    root/<part>/<building>/<name>_emission_center_0.png   colour, 8-bit PNG
    root/<part>/<building>/<name>_depth_center_0.exr      depth, float EXR, metres; inf = hole

``root`` may also be the part folder itself (``root/<building>/...``). This is the
naming of Pano3D's own loader: the depth file is the colour file with ``emission``
replaced by ``depth`` and ``.png`` by ``.exr``, and the stereo placements replace
``center`` by ``up``, ``down``, ``left`` or ``right`` (``position=``). Depth is the
Euclidean range in metres; its holes (``inf``) and every value outside
``[min_depth, max_depth]`` become 0 (:mod:`jpanocal.data.validity`). Reading EXR needs
the ``OpenEXR`` bindings (a core dependency).

The building (a Matterport3D scan id such as ``1LXtFkjw3qL``) is the ``room`` of the
per-room splits, and the part folder is ``meta["area"]``.
"""

from __future__ import annotations

from pathlib import Path

from jpanocal.data.io import Entry, FileDataset

__all__ = ["POSITIONS", "Pano3DDataset", "color_suffix"]

#: Pano3D's camera placements: the centre view and the four stereo views around it.
POSITIONS = ("center", "up", "down", "left", "right")


def color_suffix(*, position: str = "center", color: str = "emission") -> str:
    """The end of a colour file's name (``_emission_center_0.png``)."""
    return f"_{color}_{position}_0.png"


class Pano3DDataset(FileDataset):
    """Pano3D's Matterport3D (or GibsonV2) renders with EXR depth, streamed as :class:`Panorama`.

    Args:
        root: a folder of part folders, or one part folder (holding building folders).
        h, w: output size (RGB area-resized, depth nearest-resized).
        skip_bad, progress, min_depth, max_depth, allow_aspect: as for every :class:`FileDataset`.
        position: one of :data:`POSITIONS` (``"center"``, the monocular view).
        color: the colour render's name in the file names (``"emission"``).
        buildings: keep only these building folders.
    """

    name = "pano3d"

    def _scan(
        self,
        root: Path,
        *,
        position: str = "center",
        color: str = "emission",
        buildings: list[str] | tuple[str, ...] | None = None,
    ) -> None:
        if position not in POSITIONS:
            raise ValueError(f"expected position in {POSITIONS}, got {position!r}")
        suffix = color_suffix(position=position, color=color)
        self.position = position

        def entry(rgb: Path) -> Entry | None:
            building = rgb.parent.name
            if buildings is not None and building not in buildings:
                return None
            part = rgb.parent.parent.name if rgb.parent.parent != root else ""
            depth = rgb.with_name(rgb.name[: -len(suffix)] + f"_depth_{position}_0.exr")
            cam = "/".join(x for x in (part, building, rgb.name[: -len(suffix)]) if x)
            meta = {"area": part, "building": building, "position": position}
            return Entry(cam, building, {"rgb": rgb, "depth": depth}, meta)

        self._collect(
            sorted({*root.glob(f"*/*{suffix}"), *root.glob(f"*/*/*{suffix}")}),
            entry,
            empty=f"{root}: empty dataset, no <building>/*{suffix} (Pano3D layout) "
            "under it or its part folders",
        )
