"""Structured3D panoramas (Zheng et al., ECCV 2020) in the dataset's own layout.

Layout (Structured3D's ``data_organization.md``)::

    root/scene_<id>/2D_rendering/<room id>/panorama/<full|simple|empty>/rgb_<raw|warm|cold>light.png
    root/scene_<id>/2D_rendering/<room id>/panorama/<full|simple|empty>/depth.png
    root/scene_<id>/2D_rendering/<room id>/panorama/camera_xyz.txt   (camera centre, mm)

``depth.png`` is uint16 in millimetres, and 0 means no reading (so: depth 0 here); every
value outside ``[min_depth, max_depth]`` is invalid too (:mod:`jpanocal.data.validity`).
``configuration`` picks the furniture (``full``, ``simple``, ``empty``) and ``lighting``
the render (``raw``, ``warm``, ``cold``).

Each room of a scene has one panorama, so the scene (one house) is the ``room`` of the
per-room splits; the room id is ``meta["room_id"]``, and ``meta["camera_location"]`` is
the camera centre in metres when ``camera_xyz.txt`` exists.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jpanocal.data.io import BadFileError, Entry, FileDataset, read_depth_png, read_rgb

__all__ = ["CONFIGURATIONS", "LIGHTINGS", "MM_PER_METRE", "Structured3DDataset"]

CONFIGURATIONS = ("full", "simple", "empty")
LIGHTINGS = ("raw", "warm", "cold")
#: Structured3D's depth and camera positions are in millimetres.
MM_PER_METRE = 1000.0


class Structured3DDataset(FileDataset):
    """Structured3D's panoramic renders with 16-bit depth, streamed as :class:`Panorama`.

    Args:
        root: the folder holding the ``scene_*`` folders.
        h, w: output size (RGB area-resized, depth nearest-resized).
        skip_bad, progress, min_depth, max_depth, allow_aspect: as for every :class:`FileDataset`.
        scenes: keep only these ``scene_*`` folders.
        configuration: ``"full"`` (default), ``"simple"`` or ``"empty"``.
        lighting: ``"raw"`` (default), ``"warm"`` or ``"cold"``.
    """

    name = "structured3d"

    def _scan(
        self,
        root: Path,
        *,
        scenes: list[str] | tuple[str, ...] | None = None,
        configuration: str = "full",
        lighting: str = "raw",
    ) -> None:
        if configuration not in CONFIGURATIONS:
            raise ValueError(f"expected configuration in {CONFIGURATIONS}, got {configuration!r}")
        if lighting not in LIGHTINGS:
            raise ValueError(f"expected lighting in {LIGHTINGS}, got {lighting!r}")
        rgb_name = f"rgb_{lighting}light.png"

        def entry(pano: Path) -> Entry | None:
            scene, room_id = pano.parents[2].name, pano.parent.name
            if scenes is not None and scene not in scenes:
                return None
            rgb = pano / configuration / rgb_name
            if not rgb.is_file():
                return None  # a room rendered without this configuration or lighting
            files = {"rgb": rgb, "depth": pano / configuration / "depth.png"}
            if (pano / "camera_xyz.txt").is_file():
                files["camera"] = pano / "camera_xyz.txt"
            meta = {"room_id": room_id, "configuration": configuration, "lighting": lighting}
            return Entry(f"{scene}/{room_id}", scene, files, meta)

        self._collect(
            sorted(root.glob("scene_*/2D_rendering/*/panorama")),
            entry,
            empty=f"{root}: empty dataset, no scene_*/2D_rendering/<room>/panorama/"
            f"{configuration}/{rgb_name} (Structured3D layout)",
        )

    def _read(self, entry: Entry):
        image = read_rgb(entry.files["rgb"])
        depth = read_depth_png(
            entry.files["depth"], scale=MM_PER_METRE, missing=None, **self.depth_range
        )
        extra = {}
        if "camera" in entry.files:
            try:
                xyz = np.loadtxt(entry.files["camera"], dtype=np.float64).reshape(-1)
            except (OSError, ValueError) as err:
                raise BadFileError(f"{entry.files['camera']}: unreadable camera ({err})") from None
            if xyz.shape != (3,):
                raise BadFileError(
                    f"{entry.files['camera']}: expected 3 numbers (x y z, mm), got {xyz.size}"
                )
            extra["camera_location"] = xyz / MM_PER_METRE
        return image, depth, extra
