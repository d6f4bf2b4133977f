"""Stanford2D3D panoramas in the dataset's own layout.

Layout (one folder per area; ``area_5a`` and ``area_5b`` are ordinary names here, the
original code crashes on them because it parses the area as an int)::

    root/area_N/pano/rgb/camera_<uuid>_<roomtype>_<k>_frame_equirectangular_domain_rgb.png
    root/area_N/pano/depth/camera_<uuid>_<roomtype>_<k>_frame_equirectangular_domain_depth.png
    root/area_N/pano/pose/camera_<uuid>_<roomtype>_<k>_frame_equirectangular_domain_pose.json  (optional)

Depth PNGs are uint16 in units of 1/512 m; 65535 marks a missing value (depth 0 here).
The room type and number come from the file name (``office_3``), so the supplement's
scene-scale subsets can be selected: ``large`` = hallway and auditorium rooms,
``small`` = pantry, WC, storage and copy rooms.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jpanocal.data.io import (
    BadFileError,
    Entry,
    FileDataset,
    read_depth_png,
    read_rgb,
)

__all__ = [
    "LARGE_ROOM_TYPES",
    "SMALL_ROOM_TYPES",
    "StanfordDataset",
    "file_stem",
    "parse_name",
]

#: The supplement's "large scene" rooms of Stanford2D3D.
LARGE_ROOM_TYPES = ("hallway", "auditorium")
#: The supplement's "small scene" rooms ("storage_room", "copy_room" in its text).
SMALL_ROOM_TYPES = ("pantry", "WC", "storage", "copyRoom")
SCENES = {"large": LARGE_ROOM_TYPES, "small": SMALL_ROOM_TYPES}

_NAME = re.compile(
    r"^camera_(?P<uuid>[0-9A-Za-z]+)_(?P<room_type>[A-Za-z]+)_(?P<room_no>\d+)"
    r"_frame_(?P<frame>[0-9A-Za-z]+)_domain_(?P<modality>[a-z]+)\.(?P<ext>png|json)$"
)


def file_stem(
    uuid: str, room_type: str, room_no: int | str, *, frame: str = "equirectangular"
) -> str:
    """``camera_<uuid>_<roomtype>_<k>_frame_<frame>_domain`` (add ``_rgb.png`` etc.)."""
    return f"camera_{uuid}_{room_type}_{room_no}_frame_{frame}_domain"


def parse_name(name: str) -> dict[str, str]:
    """Fields of a Stanford2D3D panorama file name: uuid, room_type, room_no, room, frame, modality."""
    m = _NAME.match(Path(name).name)
    if m is None:
        raise BadFileError(
            f"{name}: not a Stanford2D3D panorama name "
            "(expected camera_<uuid>_<roomtype>_<k>_frame_equirectangular_domain_<modality>.png)"
        )
    out = m.groupdict()
    out["room"] = f"{out['room_type']}_{out['room_no']}"
    return out


class StanfordDataset(FileDataset):
    """Stanford2D3D panoramas with ground-truth depth, streamed as :class:`Panorama`.

    Args:
        root: the folder holding ``area_*`` folders.
        h, w: output size (RGB area-resized, depth nearest-resized).
        areas: area folder names to read (``["area_5a", "area_5b"]``); default all.
        room_types: keep only these room types; ``scene="large"|"small"`` is the
            supplement's selection.
        skip_bad: log and count bad files instead of raising.
        progress: show a tqdm bar while iterating.
        min_depth, max_depth: the valid depth range, metres (:mod:`jpanocal.data.validity`).

    ``meta`` holds ``area``, ``room_type``, ``uuid`` and, when a pose JSON exists, its
    ``camera_location`` and ``final_camera_rotation``.
    """

    name = "stanford2d3d"

    def _scan(
        self,
        root: Path,
        *,
        areas: Sequence[str] | None = None,
        room_types: Sequence[str] | None = None,
        scene: str | None = None,
    ) -> None:
        if scene is not None:
            if scene not in SCENES:
                raise ValueError(f"expected scene in {tuple(SCENES)}, got {scene!r}")
            room_types = SCENES[scene]
        area_dirs = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("area_"))
        if not area_dirs:
            raise BadFileError(
                f"{root}: no area_* folders (expected root/area_N/pano/rgb/*_rgb.png)"
            )
        if areas is not None:
            missing = sorted(set(areas) - {p.name for p in area_dirs})
            if missing:
                raise FileNotFoundError(f"{root}: areas not found: {missing}")
            area_dirs = [p for p in area_dirs if p.name in set(areas)]

        def rgb_files():
            for area in area_dirs:
                rgb_dir = area / "pano" / "rgb"
                if not rgb_dir.is_dir():
                    raise BadFileError(
                        f"{rgb_dir}: missing (expected {area.name}/pano/rgb/*_rgb.png)"
                    )
                yield from sorted(rgb_dir.glob("*_rgb.png"))

        def entry(rgb: Path) -> Entry | None:
            fields = parse_name(rgb.name)
            if room_types is not None and fields["room_type"] not in room_types:
                return None
            area, stem = rgb.parents[2], rgb.name[: -len("_rgb.png")]
            files = {"rgb": rgb, "depth": area / "pano" / "depth" / f"{stem}_depth.png"}
            pose = area / "pano" / "pose" / f"{stem}_pose.json"
            if pose.is_file():
                files["pose"] = pose
            meta = {"area": area.name, "room_type": fields["room_type"], "uuid": fields["uuid"]}
            return Entry(f"{area.name}/{stem}", fields["room"], files, meta)

        what = f" of room types {tuple(room_types)}" if room_types is not None else ""
        self._collect(
            rgb_files(),
            entry,
            empty=f"{root}: empty dataset, no panoramas{what} under area_*/pano/rgb/",
        )

    def _read(self, entry: Entry):
        image = read_rgb(entry.files["rgb"])
        depth = read_depth_png(entry.files["depth"], **self.depth_range)
        extra = {}
        if "pose" in entry.files:
            try:
                pose = json.loads(Path(entry.files["pose"]).read_text())
            except (OSError, ValueError) as err:
                raise BadFileError(f"{entry.files['pose']}: unreadable pose JSON ({err})") from err
            for k in ("camera_location", "final_camera_rotation", "camera_rotation"):
                if k in pose:
                    extra[k] = np.asarray(pose[k], np.float64)
        return image, depth, extra
