"""The room description of the synthetic world: sizes, surface ids, domains, :class:`RoomSpec`.

* the padded sizes :data:`MAX_BOXES`, :data:`MAX_OPENINGS` and ``N_LIGHTS``, and the
  surface ids (``N_SURFACES``: the six room faces, then the boxes, then the openings'
  back faces);
* the texture families ``PLAIN`` … ``GLASS`` (``FAMILY_NAMES``), evaluated by
  :mod:`~jpanocal.data.synthetic.shading`;
* the domains (:data:`DOMAINS`: ``SOURCE``, :data:`PHOTOMETRIC_DOMAINS`,
  :data:`GEOMETRIC_DOMAINS`) and their log-depth bands :data:`LOG_DEPTH_RANGE`;
* :class:`Appearance`, the textures and lights that shading reads, and :class:`RoomSpec`
  (a JAX pytree with fixed padded shapes, an :class:`Appearance` with a room's geometry
  and cameras), and :func:`box_room`, a plain room with grey textures (for tests).

Plain data: nothing here traces, renders or draws at random.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

__all__ = [
    "CHECKS",
    "DOMAINS",
    "FAMILY_NAMES",
    "GEOMETRIC_DOMAINS",
    "GLASS",
    "MAX_BOXES",
    "MAX_OPENINGS",
    "LOG_DEPTH_RANGE",
    "N_LIGHTS",
    "N_SURFACES",
    "PHOTOMETRIC_DOMAINS",
    "PLAIN",
    "POSTER",
    "SOURCE",
    "STRIPES",
    "TILES",
    "WOOD",
    "Appearance",
    "RoomSpec",
    "box_room",
]

MAX_BOXES = 8
MAX_OPENINGS = 4
N_LIGHTS = 2
# Surface ids: 0..5 the room faces (−x, +x, −y, +y, floor, ceiling), then the boxes,
# then the openings' back faces.
_ROOM_FACES = 6
N_SURFACES = _ROOM_FACES + MAX_BOXES + MAX_OPENINGS

# Texture families.
PLAIN, STRIPES, CHECKS, WOOD, TILES, POSTER, GLASS = range(7)
FAMILY_NAMES = ("plain", "stripes", "checks", "wood", "tiles", "poster", "glass")

SOURCE = "source"
PHOTOMETRIC_DOMAINS = (
    "low_light",
    "white_balance",
    "gamma",
    "speckle",
    "gaussian",
    "salt_pepper",
)
GEOMETRIC_DOMAINS = ("dataset", "large", "small", "rotation", "low_camera")
#: The source domain, then the paper's ten target domains, then ``low_camera`` (a
#: robot's camera at 0.4–0.7 m, as the paper's OmniScenes robot captures).
DOMAINS = (SOURCE, "dataset", *PHOTOMETRIC_DOMAINS, "large", "small", "rotation", "low_camera")

#: The band of ``mean(ln D)`` (over all pixels of a panorama; ``D`` in metres) that
#: every camera of a sampled room satisfies; :func:`sample_room` redraws rooms outside
#: it. The statistic is the stretch trigger's (:func:`jpanocal.stretch.scene_scale`):
#: the source spans the original's thresholds (0.1, 0.9) as Matterport3D does, ``large``
#: lies above and ``small`` below them with a margin.
LOG_DEPTH_RANGE = {
    SOURCE: (0.1, 1.0),
    "dataset": (0.1, 1.0),
    "large": (1.3, 2.8),
    "small": (-1.0, -0.1),
    "rotation": (0.1, 1.0),
    "low_camera": (0.0, 1.0),
    **{d: (0.1, 1.0) for d in PHOTOMETRIC_DOMAINS},
}


# ----------------------------------------------------------------------------
# The room description
# ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Appearance:
    """What a scene looks like: a texture per surface id and the lights, the fields that
    :mod:`~jpanocal.data.synthetic.shading` reads (``_albedo`` only the ``tex_*`` ones).

    The base of :class:`RoomSpec` and of the navigation simulator's
    :class:`~jpanocal.apps.navigation.scene.FloorPlan`, which each document their own
    surface ids and padded sizes. Not a pytree by itself: each subclass registers one.
    """

    # Fields are NumPy arrays when built and jax arrays or tracers inside jit; JAX's
    # pytree machinery also rebuilds the class with arbitrary leaves, hence ``Any``.
    tex_family: Any
    tex_c1: Any
    tex_c2: Any
    tex_scale: Any
    tex_param: Any
    tex_seed: Any
    light_pos: Any
    light_intensity: Any
    ambient: Any


@dataclass(frozen=True, eq=False)
class RoomSpec(Appearance):
    """One procedural room. All lengths in metres, world frame Z up, floor at z = 0.

    Array fields have fixed padded shapes so that :func:`render` compiles once per
    ``(h, w)``; unused boxes/openings/lights are switched off by their ``*_valid`` flag
    or a zero intensity.

    Attributes:
        room_lo, room_hi: ``(3,)`` corners of the room box.
        box_lo, box_hi: ``(MAX_BOXES, 3)`` furniture boxes; ``box_valid`` ``(MAX_BOXES,)``.
        open_lo, open_hi: ``(MAX_OPENINGS, 3)`` recess boxes of doors/windows behind a
            wall (they overlap the wall plane); ``open_valid`` ``(MAX_OPENINGS,)``.
        tex_family: ``(N_SURFACES,)`` int32 texture family per surface.
        tex_c1, tex_c2: ``(N_SURFACES, 3)`` the family's two colours (linear RGB).
        tex_scale: ``(N_SURFACES,)`` the pattern period in metres.
        tex_param: ``(N_SURFACES, 4)`` family parameters (stripe angle; poster rectangle
            ``(u0, v0, width, height)``).
        tex_seed: ``(N_SURFACES,)`` int32 noise seed.
        light_pos: ``(N_LIGHTS, 3)``; light_intensity ``(N_LIGHTS,)``; ambient ``()``.
        cam_pos: ``(n_cameras, 3)`` camera centres; cam_rot ``(n_cameras, 3, 3)``
            camera-to-world rotations (world ray = ``R @`` panorama ray).
        domain, room_type: metadata (static under ``jit``).
    """

    # The texture and light fields are :class:`Appearance`'s (first in field order).
    room_lo: Any
    room_hi: Any
    box_lo: Any
    box_hi: Any
    box_valid: Any
    open_lo: Any
    open_hi: Any
    open_valid: Any
    cam_pos: Any
    cam_rot: Any
    domain: str = SOURCE
    room_type: str = "office"

    @property
    def n_cameras(self) -> int:
        return int(np.shape(self.cam_pos)[0])

    @property
    def n_boxes(self) -> int:
        return int(np.sum(np.asarray(self.box_valid)))


_DATA_FIELDS = [
    f.name for f in dataclasses.fields(RoomSpec) if f.name not in ("domain", "room_type")
]
jax.tree_util.register_dataclass(
    RoomSpec, data_fields=_DATA_FIELDS, meta_fields=["domain", "room_type"]
)


_Vec3 = Sequence[float] | np.ndarray  # a 3-vector in metres


def box_room(
    lo: _Vec3,
    hi: _Vec3,
    cameras: Sequence[_Vec3] | np.ndarray,
    *,
    boxes: Sequence[tuple[_Vec3, _Vec3]] = (),
    openings: Sequence[tuple[_Vec3, _Vec3]] = (),
    rotations: np.ndarray | None = None,
) -> RoomSpec:
    """A plain room ``[lo, hi]`` with optional boxes/openings and grey textures (for tests)."""
    f32 = np.float32
    if len(boxes) > MAX_BOXES or len(openings) > MAX_OPENINGS:
        raise ValueError(f"expected at most {MAX_BOXES} boxes and {MAX_OPENINGS} openings")
    box_lo = np.zeros((MAX_BOXES, 3), f32)
    box_hi = np.zeros((MAX_BOXES, 3), f32)
    for i, (a, b) in enumerate(boxes):
        box_lo[i], box_hi[i] = a, b
    open_lo = np.zeros((MAX_OPENINGS, 3), f32)
    open_hi = np.zeros((MAX_OPENINGS, 3), f32)
    for i, (a, b) in enumerate(openings):
        open_lo[i], open_hi[i] = a, b
    cams = np.asarray(cameras, f32).reshape(-1, 3)
    rot = (
        np.broadcast_to(np.eye(3, dtype=f32), (len(cams), 3, 3)) if rotations is None else rotations
    )
    lo_a, hi_a = np.asarray(lo, f32), np.asarray(hi, f32)
    return RoomSpec(
        room_lo=lo_a,
        room_hi=hi_a,
        box_lo=box_lo,
        box_hi=box_hi,
        box_valid=np.arange(MAX_BOXES) < len(boxes),
        open_lo=open_lo,
        open_hi=open_hi,
        open_valid=np.arange(MAX_OPENINGS) < len(openings),
        tex_family=np.full((N_SURFACES,), CHECKS, np.int32),
        tex_c1=np.full((N_SURFACES, 3), 0.7, f32),
        tex_c2=np.full((N_SURFACES, 3), 0.4, f32),
        tex_scale=np.full((N_SURFACES,), 0.5, f32),
        tex_param=np.zeros((N_SURFACES, 4), f32),
        tex_seed=np.arange(N_SURFACES, dtype=np.int32),
        light_pos=np.stack([(lo_a + hi_a) / 2 + np.array([0, 0, 0.4], f32)] * N_LIGHTS).astype(f32),
        light_intensity=np.array([1.0] + [0.0] * (N_LIGHTS - 1), f32),
        ambient=np.asarray(0.3, f32),
        cam_pos=cams,
        cam_rot=np.ascontiguousarray(rot, dtype=f32),
    )
