"""Data: the synthetic world and loaders for the real datasets' own layouts.

All loaders return :class:`jpanocal.data.io.Panorama` records
(``image (h, w, 3)`` float32 in [0, 1], ``depth (h, w)`` metres, ``room``, ``camera_id``,
``meta``) and stream them lazily:

* :class:`jpanocal.data.stanford.StanfordDataset` — ``area_N/pano/{rgb,depth}``;
* :class:`jpanocal.data.omniscenes.OmniScenesDataset` — panoramas + room cloud + poses;
* :class:`jpanocal.data.folder.FolderDataset` — ``rgb/*.png`` + ``depth/*.png|*.npy``;
* :mod:`jpanocal.data.synthetic` — procedural rooms (``make_panoramas`` in memory,
  ``make_dataset`` to disk in the Stanford2D3D layout).

:func:`open_dataset` picks a loader by name, for command-line tools.
"""

from __future__ import annotations

from jpanocal.data.io import BadFileError, Entry, FileDataset, Panorama, batched, split_cameras

__all__ = [
    "BadFileError",
    "Entry",
    "FileDataset",
    "LOADERS",
    "Panorama",
    "batched",
    "open_dataset",
    "split_cameras",
]

LOADERS = ("stanford", "omniscenes", "folder")


def open_dataset(kind: str, root, *, h: int = 256, w: int = 512, **kwargs) -> FileDataset:
    """``open_dataset("stanford", root, h=h, w=w, scene="large", skip_bad=True)`` and the like.

    ``kind`` is one of :data:`LOADERS`; ``kwargs`` go to the loader (``skip_bad``,
    ``progress``, ``areas``, ``room_types``, ``scene``, ``split``, ``rooms``,
    ``filter_out_of_room``, ``depth_scale``, ``missing``).
    """
    if kind == "stanford":
        from jpanocal.data.stanford import StanfordDataset as cls
    elif kind == "omniscenes":
        from jpanocal.data.omniscenes import OmniScenesDataset as cls
    elif kind == "folder":
        from jpanocal.data.folder import FolderDataset as cls
    else:
        raise ValueError(f"expected kind in {LOADERS}, got {kind!r}")
    return cls(root, h, w, **kwargs)
