"""The synthetic panoramic world: procedural rooms ray cast in JAX (DESIGN.md §6).

A room (:class:`RoomSpec`) is an axis-aligned box in world coordinates (metres, Z up,
floor at ``z = 0``) with

* up to :data:`MAX_BOXES` axis-aligned box furniture items;
* up to :data:`MAX_OPENINGS` doors, windows and open doorways, modelled as *recess
  boxes* behind a wall: a ray that meets the wall inside the opening continues into
  the recess, so open doorways show depth beyond the wall (a corridor stub), closed
  doors sit a few centimetres deep and windows end on a bright glass pane;
* a procedural texture per surface (families: plain with speckle, stripes, checks,
  wood-like noise, tiles, posters), evaluated from the hit point's 2D surface
  coordinates in metres, so texture scale is metric and shrinks with distance;
* one or two point lights (Lambertian shading, soft ``1 / (1 + (d / r0)²)`` falloff,
  ambient term, hard shadows of the furniture softened by an ambient floor, and a
  cheap corner ambient occlusion);
* camera positions in free space, each with a camera-to-world rotation ``R``.

:func:`render` casts one ray per pixel (from :func:`jpanocal.equirect.ray_directions`,
rotated by ``R``, from the camera position): depth is the exact Euclidean distance to the
first hit along the central ray; the image averages ``samples`` jittered rays per pixel
(anti-aliasing). Everything is vectorised over pixels; no Python loop per pixel.

:func:`sample_room` draws a spec for one of :data:`DOMAINS`; :func:`make_panoramas`
renders rooms in memory with the domain shift applied, :func:`make_dataset` writes them
to disk in the Stanford2D3D layout. Everything is deterministic given a seed.

One concern per module, in dependency order (each imports only those above it); every
public name is importable from ``jpanocal.data.synthetic`` itself:

* :mod:`~jpanocal.data.synthetic.rooms`: the room description (:class:`RoomSpec` and
  its textures and lights, :class:`Appearance`; :func:`box_room`), the padded sizes,
  surface ids, texture families and domains;
* :mod:`~jpanocal.data.synthetic.raycast`: ray casting and :func:`render_depth`;
* :mod:`~jpanocal.data.synthetic.shading`: textures, shading, :func:`render` and the
  callers' jits ``render_jit`` / ``render_depth_jit`` (built on first use);
* :mod:`~jpanocal.data.synthetic.sampling`: the domains' styles, furniture, openings,
  :func:`sample_room`, :func:`make_panoramas`, :func:`make_dataset`.
"""

from __future__ import annotations

from jpanocal.data.io import split_cameras
from jpanocal.data.synthetic.raycast import render_depth
from jpanocal.data.synthetic.rooms import (
    DOMAINS,
    GEOMETRIC_DOMAINS,
    LOG_DEPTH_RANGE,
    MAX_BOXES,
    MAX_OPENINGS,
    PHOTOMETRIC_DOMAINS,
    Appearance,
    RoomSpec,
    box_room,
)
from jpanocal.data.synthetic.sampling import make_dataset, make_panoramas, sample_room
from jpanocal.data.synthetic.shading import render

# isort: split
# Names of the single-file module that were never in ``__all__`` but that callers use as
# ``synthetic.X`` (``SOURCE``, ``render_jit``, ...): still importable from here, and the
# ``X as X`` form marks each as a re-export.
from jpanocal.data.synthetic.rooms import CHECKS as CHECKS
from jpanocal.data.synthetic.rooms import FAMILY_NAMES as FAMILY_NAMES
from jpanocal.data.synthetic.rooms import GLASS as GLASS
from jpanocal.data.synthetic.rooms import N_LIGHTS as N_LIGHTS
from jpanocal.data.synthetic.rooms import N_SURFACES as N_SURFACES
from jpanocal.data.synthetic.rooms import PLAIN as PLAIN
from jpanocal.data.synthetic.rooms import POSTER as POSTER
from jpanocal.data.synthetic.rooms import SOURCE as SOURCE
from jpanocal.data.synthetic.rooms import STRIPES as STRIPES
from jpanocal.data.synthetic.rooms import TILES as TILES
from jpanocal.data.synthetic.rooms import WOOD as WOOD
from jpanocal.data.synthetic.shading import render_depth_jit as render_depth_jit
from jpanocal.data.synthetic.shading import render_jit as render_jit

__all__ = [
    "DOMAINS",
    "GEOMETRIC_DOMAINS",
    "MAX_BOXES",
    "MAX_OPENINGS",
    "LOG_DEPTH_RANGE",
    "PHOTOMETRIC_DOMAINS",
    "Appearance",
    "RoomSpec",
    "box_room",
    "make_dataset",
    "make_panoramas",
    "render",
    "render_depth",
    "sample_room",
    "split_cameras",
]
