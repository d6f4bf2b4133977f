"""Data: the synthetic world and loaders for the real datasets' own layouts.

All loaders return :class:`jpanocal.data.io.Panorama` records
(``image (h, w, 3)`` float32 in [0, 1], ``depth (h, w)`` metres or None, ``room``,
``camera_id``, ``meta``) and stream them lazily:

* :class:`jpanocal.data.stanford.StanfordDataset` — ``area_N/pano/{rgb,depth}``;
* :class:`jpanocal.data.omniscenes.OmniScenesDataset` — panoramas + room cloud + poses;
* :class:`jpanocal.data.pano3d.Pano3DDataset` — Matterport3D as rendered by Pano3D
  (EXR depth);
* :class:`jpanocal.data.threed60.ThreeD60Dataset` — 3D60 (EXR depth);
* :class:`jpanocal.data.structured3d.Structured3DDataset` — Structured3D's panoramas
  (16-bit millimetre depth);
* :class:`jpanocal.data.folder.FolderDataset` — ``rgb/*.png`` + ``depth/*.png|*.npy|*.exr``;
* :mod:`jpanocal.data.synthetic` — procedural rooms (``make_panoramas`` in memory,
  ``make_dataset`` to disk in the Stanford2D3D layout).

Depth validity is one rule, :mod:`jpanocal.data.validity` (``min_depth``,
``max_depth``). :func:`open_dataset` picks a loader by name, or by the folder's layout
with ``"auto"`` (:mod:`jpanocal.data.layouts`), for command-line tools.
"""

from __future__ import annotations

from pathlib import Path

from jpanocal.data.io import BadFileError, Entry, FileDataset, Panorama, batched, split_cameras
from jpanocal.data.layouts import LAYOUTS, detect_layout
from jpanocal.data.validity import MAX_DEPTH, MIN_DEPTH

__all__ = [
    "BadFileError",
    "Entry",
    "FileDataset",
    "LAYOUTS",
    "LOADERS",
    "MAX_DEPTH",
    "MIN_DEPTH",
    "Panorama",
    "batched",
    "detect_layout",
    "open_dataset",
    "split_cameras",
]

#: The names :func:`open_dataset` takes: ``"auto"`` and each layout.
LOADERS = ("auto", *LAYOUTS)


def _loader(kind: str) -> type[FileDataset]:
    if kind == "stanford":
        from jpanocal.data.stanford import StanfordDataset as cls
    elif kind == "omniscenes":
        from jpanocal.data.omniscenes import OmniScenesDataset as cls
    elif kind == "pano3d":
        from jpanocal.data.pano3d import Pano3DDataset as cls
    elif kind == "3d60":
        from jpanocal.data.threed60 import ThreeD60Dataset as cls
    elif kind == "structured3d":
        from jpanocal.data.structured3d import Structured3DDataset as cls
    elif kind == "folder":
        from jpanocal.data.folder import FolderDataset as cls
    else:
        raise ValueError(f"expected kind in {LOADERS}, got {kind!r}")
    return cls


def open_dataset(
    kind: str,
    root: str | Path,
    *,
    h: int = 256,
    w: int = 512,
    omniscenes_split: str | None = None,
    room_pattern: str | None = None,
    **kwargs,
) -> FileDataset:
    """``open_dataset("stanford", root, h=h, w=w, scene="large", skip_bad=True)`` and the like.

    ``kind`` is one of :data:`LOADERS`; ``"auto"`` reads the layout from the folder
    (:func:`jpanocal.data.layouts.detect_layout`). ``omniscenes_split`` is OmniScenes'
    own split (its ``split=``), ignored by the other layouts. ``room_pattern`` groups a
    folder's panoramas into rooms (:mod:`jpanocal.data.folder`); the other layouts name
    their rooms themselves, so it is refused there. ``kwargs`` go to the loader:
    ``skip_bad``, ``progress``, ``min_depth``, ``max_depth``, ``allow_aspect`` for all; ``areas``,
    ``room_types``, ``scene`` (Stanford2D3D); ``rooms``, ``filter_out_of_room``
    (OmniScenes); ``position``, ``buildings`` (Pano3D); ``placement``, ``sources``
    (3D60); ``configuration``, ``lighting``, ``scenes`` (Structured3D); ``depth_scale``,
    ``missing`` (folder).
    """
    if kind not in LOADERS:
        raise ValueError(f"expected kind in {LOADERS}, got {kind!r}")
    if kind == "auto":
        kind = detect_layout(root)
    if kind == "omniscenes" and omniscenes_split is not None:
        kwargs["split"] = omniscenes_split
    if room_pattern is not None:
        if kind != "folder":
            raise ValueError(
                f"--room-pattern groups the panoramas of a folder layout; {root} is in the "
                f"{kind} layout, which names its rooms itself"
            )
        kwargs["room_pattern"] = room_pattern
    return _loader(kind)(root, h, w, **kwargs)
