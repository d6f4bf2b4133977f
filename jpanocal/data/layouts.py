"""Which on-disk layout a dataset folder is in (``--format auto``).

Each layout is recognised by what its own loader reads, tried in the order of
:data:`LAYOUTS` (the first match wins):

* ``stanford``: ``area_*/`` folders (Stanford2D3D, and ``jpanocal synth``'s output);
* ``omniscenes``: ``pcd/`` beside a ``<split>_pano/`` folder;
* ``pano3d``: ``<building>/*_emission_center_0.png`` (Pano3D's Matterport3D), in ``root``
  or one part folder below it;
* ``3d60``: ``*_color_0_Left_Down_0.0.png`` in ``<source>/``, in ``root`` or in
  ``Center_Left_Down/``;
* ``structured3d``: ``scene_*/2D_rendering/<room>/panorama/``;
* ``folder``: ``rgb/``.

Only folder names and the first matching file are looked at, so detection is cheap on
a large dataset.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

__all__ = ["LAYOUTS", "WHAT", "detect_layout"]

#: The layouts ``--format auto`` tells apart, in the order they are tried.
LAYOUTS = ("stanford", "omniscenes", "pano3d", "3d60", "structured3d", "folder")
#: What each layout is recognised by, for the error of an unrecognised folder.
WHAT = {
    "stanford": "Stanford2D3D area_*/pano/rgb/*_rgb.png",
    "omniscenes": "OmniScenes <split>_pano/ + pcd/",
    "pano3d": "Matterport3D/Pano3D [<part>/]<building>/*_emission_center_0.png + *_depth_center_0.exr",
    "3d60": "3D60 [Center_Left_Down/]<source>/*_color_0_Left_Down_0.0.png + *_depth_*.exr",
    "structured3d": "Structured3D scene_*/2D_rendering/<room>/panorama/full/rgb_rawlight.png",
    "folder": "folder rgb/*.png|*.jpg + depth/*.png|*.npy|*.exr",
}


def _any(root: Path, *patterns: str) -> bool:
    return any(next(iter(root.glob(p)), None) is not None for p in patterns)


def _dirs(root: Path, pattern: str) -> bool:
    return any(p.is_dir() for p in root.glob(pattern))


_TESTS: dict[str, Callable[[Path], bool]] = {
    "stanford": lambda r: _dirs(r, "area_*"),
    "omniscenes": lambda r: (r / "pcd").is_dir() and _dirs(r, "*_pano"),
    "pano3d": lambda r: _any(r, "*/*_emission_center_0.png", "*/*/*_emission_center_0.png"),
    "3d60": lambda r: _any(
        r, "*/*_color_0_Left_Down_0.0.png", "Center_Left_Down/*/*_color_0_Left_Down_0.0.png"
    ),
    "structured3d": lambda r: _dirs(r, "scene_*/2D_rendering/*/panorama"),
    "folder": lambda r: (r / "rgb").is_dir(),
}


def detect_layout(root: str | Path) -> str:
    """The name (one of :data:`LAYOUTS`) of the layout of dataset folder ``root``.

    Raises ``FileNotFoundError`` when ``root`` is not a folder and ``ValueError`` (one
    line listing what was looked for) when no layout matches.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: dataset folder not found")
    for name in LAYOUTS:
        if _TESTS[name](root):
            return name
    raise ValueError(
        f"{root}: unrecognised dataset layout; looked for "
        + "; ".join(WHAT[n] for n in LAYOUTS)
        + " (or pass --format)"
    )
