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
from jpanocal.data.validity import MAX_DEPTH, MIN_DEPTH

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

    def __init__(
        self,
        root: str | Path,
        h: int = 256,
        w: int = 512,
        *,
        areas: Sequence[str] | None = None,
        room_types: Sequence[str] | None = None,
        scene: str | None = None,
        skip_bad: bool = False,
        progress: bool = False,
        min_depth: float = MIN_DEPTH,
        max_depth: float = MAX_DEPTH,
        allow_aspect: bool = False,
    ) -> None:
        super().__init__(
            h,
            w,
            skip_bad=skip_bad,
            progress=progress,
            min_depth=min_depth,
            max_depth=max_depth,
            allow_aspect=allow_aspect,
        )
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: dataset folder not found")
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
        self.root = root
        for area in area_dirs:
            rgb_dir = area / "pano" / "rgb"
            if not rgb_dir.is_dir():
                raise BadFileError(f"{rgb_dir}: missing (expected {area.name}/pano/rgb/*_rgb.png)")
            for rgb in sorted(rgb_dir.glob("*_rgb.png")):
                try:
                    fields = parse_name(rgb.name)
                except BadFileError as err:
                    if not skip_bad:
                        raise
                    self.skipped.record(err)
                    continue
                if room_types is not None and fields["room_type"] not in room_types:
                    continue
                stem = rgb.name[: -len("_rgb.png")]
                files = {"rgb": rgb, "depth": area / "pano" / "depth" / f"{stem}_depth.png"}
                pose = area / "pano" / "pose" / f"{stem}_pose.json"
                if pose.is_file():
                    files["pose"] = pose
                meta = {
                    "area": area.name,
                    "room_type": fields["room_type"],
                    "uuid": fields["uuid"],
                    "dataset": self.name,
                }
                cam_id = f"{area.name}/{stem}"
                self.entries.append(Entry(cam_id, fields["room"], files, meta))
        if not self.entries:
            what = f" of room types {tuple(room_types)}" if room_types is not None else ""
            raise BadFileError(f"{root}: empty dataset, no panoramas{what} under area_*/pano/rgb/")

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
