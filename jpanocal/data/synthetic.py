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
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jpanocal import _validate as v
from jpanocal import equirect
from jpanocal.data.io import Panorama, split_cameras, write_depth_png, write_rgb

__all__ = [
    "DOMAINS",
    "GEOMETRIC_DOMAINS",
    "MAX_BOXES",
    "MAX_OPENINGS",
    "MEAN_DEPTH_RANGE",
    "PHOTOMETRIC_DOMAINS",
    "RoomSpec",
    "box_room",
    "make_dataset",
    "make_panoramas",
    "render",
    "render_depth",
    "sample_room",
    "split_cameras",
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
GEOMETRIC_DOMAINS = ("dataset", "large", "small", "rotation")
#: The source domain, then the paper's ten target domains.
DOMAINS = (SOURCE, "dataset", *PHOTOMETRIC_DOMAINS, "large", "small", "rotation")

#: Mean depth (metres, over all pixels of a panorama) that every camera of a sampled
#: room satisfies; :func:`sample_room` redraws rooms that fall outside it.
MEAN_DEPTH_RANGE = {
    SOURCE: (1.3, 2.3),
    "dataset": (1.3, 2.3),
    "large": (2.5, 12.0),
    "small": (0.5, 1.0),
    "rotation": (1.3, 2.3),
    **{d: (1.3, 2.3) for d in PHOTOMETRIC_DOMAINS},
}


# ----------------------------------------------------------------------------
# The room description
# ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RoomSpec:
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

    # Fields are NumPy arrays when built and jax arrays or tracers inside jit; JAX's
    # pytree machinery also rebuilds the class with arbitrary leaves, hence ``Any``.
    room_lo: Any
    room_hi: Any
    box_lo: Any
    box_hi: Any
    box_valid: Any
    open_lo: Any
    open_hi: Any
    open_valid: Any
    tex_family: Any
    tex_c1: Any
    tex_c2: Any
    tex_scale: Any
    tex_param: Any
    tex_seed: Any
    light_pos: Any
    light_intensity: Any
    ambient: Any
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


# ----------------------------------------------------------------------------
# Ray casting (pure JAX, vectorised over rays)
# ----------------------------------------------------------------------------

_BIG = 1e30


def _safe_dir(d):
    # An axis-parallel ray has d_k = 0: replace by a tiny value of either sign so that
    # (bound − o) / d is a huge finite number of the right sign instead of NaN/Inf.
    return jnp.where(jnp.abs(d) < 1e-12, 1e-12, d)


def _exit(o, d, lo, hi):
    """Exit distance from boxes ``[lo, hi]`` along rays ``d`` (slab method) and the exit axis.

    Shapes broadcast: ``o, d (..., 3)`` against ``lo, hi (..., 3)``.
    """
    sd = _safe_dir(d)
    t_far = jnp.maximum((lo - o) / sd, (hi - o) / sd)
    return jnp.min(t_far, axis=-1), jnp.argmin(t_far, axis=-1)


def _entry(o, d, lo, hi):
    """Entry distance into boxes (``inf`` when missed or behind the origin) and the entry axis."""
    sd = _safe_dir(d)
    t1, t2 = (lo - o) / sd, (hi - o) / sd
    t_near_ax = jnp.minimum(t1, t2)
    t_near = jnp.max(t_near_ax, axis=-1)
    t_far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    return jnp.where(hit, t_near, jnp.inf), jnp.argmax(t_near_ax, axis=-1)


def _cast(spec: RoomSpec, o, d):
    """First hit along rays ``d (n, 3)`` from ``o (3,)``: distance, surface id, hit axis.

    Surfaces: the room's exit face (or, through an opening, the recess's back face or
    its jamb, which shares the wall's texture), then the nearest furniture entry face.
    Boxes and openings are tested all at once, broadcast over a second axis.
    """
    o = jnp.asarray(o).reshape(1, 3)
    t, axis = _exit(o, d, jnp.reshape(spec.room_lo, (1, 3)), jnp.reshape(spec.room_hi, (1, 3)))
    positive = jnp.take_along_axis(d, axis[:, None], axis=1)[:, 0] > 0
    surface = 2 * axis + positive.astype(jnp.int32)
    p = o + t[:, None] * d
    # Openings (non-overlapping): a wall hit inside one's cross-section continues into
    # its recess, whose exit is the hit; its far face is parallel to the wall.
    o_lo, o_hi = jnp.asarray(spec.open_lo)[None], jnp.asarray(spec.open_hi)[None]  # (1, J, 3)
    inside = jnp.all((p[:, None] >= o_lo - 1e-4) & (p[:, None] <= o_hi + 1e-4), axis=-1)
    inside = inside & jnp.asarray(spec.open_valid)[None]
    t_j, axis_j = _exit(o[:, None], d[:, None], o_lo, o_hi)  # (n, J)
    j = jnp.argmax(inside, axis=-1)
    any_in = jnp.any(inside, axis=-1)
    t_o = jnp.take_along_axis(t_j, j[:, None], axis=1)[:, 0]
    axis_o = jnp.take_along_axis(axis_j, j[:, None], axis=1)[:, 0]
    surf_o = jnp.where(axis_o == axis, _ROOM_FACES + MAX_BOXES + j, surface)
    t = jnp.where(any_in, t_o, t)
    surface = jnp.where(any_in, surf_o, surface)
    axis = jnp.where(any_in, axis_o, axis)
    # Furniture: the nearest entry among valid boxes, if nearer than the walls.
    b_lo, b_hi = jnp.asarray(spec.box_lo)[None], jnp.asarray(spec.box_hi)[None]
    t_b, axis_b = _entry(o[:, None], d[:, None], b_lo, b_hi)  # (n, B)
    t_b = jnp.where(jnp.asarray(spec.box_valid)[None], t_b, jnp.inf)
    i = jnp.argmin(t_b, axis=-1)
    t_i = jnp.take_along_axis(t_b, i[:, None], axis=1)[:, 0]
    closer = t_i < t
    t = jnp.where(closer, t_i, t)
    surface = jnp.where(closer, _ROOM_FACES + i, surface)
    axis = jnp.where(closer, jnp.take_along_axis(axis_b, i[:, None], axis=1)[:, 0], axis)
    return t, surface.astype(jnp.int32), axis.astype(jnp.int32)


def _world_rays(spec: RoomSpec, camera_index, h: int, w: int):
    R = jnp.asarray(spec.cam_rot)[camera_index]
    o = jnp.asarray(spec.cam_pos)[camera_index]
    d = equirect.ray_directions(h, w).reshape(-1, 3) @ R.T
    return o, d, R


def render_depth(
    spec: RoomSpec, camera_index: Int[Array, ""] | int, h: int, w: int
) -> Float[Array, "h w"]:
    """Exact Euclidean depth ``(h, w)`` in metres of camera ``camera_index`` (no shading)."""
    v.check_size(h, w)
    o, d, _ = _world_rays(spec, camera_index, h, w)
    t, _, _ = _cast(spec, o, d)
    return t.reshape(h, w).astype(jnp.float32)


# ----------------------------------------------------------------------------
# Procedural textures
# ----------------------------------------------------------------------------


def _hash(ix, iy, seed):
    """Integer hash of lattice cells → uniform [0, 1) float32; identical on every backend."""
    u = jnp.uint32
    x = jax.lax.bitcast_convert_type(ix.astype(jnp.int32), u) * u(0x9E3779B1)
    x = x ^ (jax.lax.bitcast_convert_type(iy.astype(jnp.int32), u) * u(0x85EBCA77))
    x = x ^ (jax.lax.bitcast_convert_type(seed.astype(jnp.int32), u) * u(0xC2B2AE3D))
    x = x ^ (x >> 15)
    x = x * u(0x2C1B3C6D)
    x = x ^ (x >> 12)
    x = x * u(0x297A2D39)
    x = x ^ (x >> 15)
    return (x >> 8).astype(jnp.float32) / float(1 << 24)


def _value_noise(u, v, seed):
    iu, iv = jnp.floor(u), jnp.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    iu, iv = iu.astype(jnp.int32), iv.astype(jnp.int32)
    a, b = _hash(iu, iv, seed), _hash(iu + 1, iv, seed)
    c, e = _hash(iu, iv + 1, seed), _hash(iu + 1, iv + 1, seed)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + e * fu) * fv


def _surface_uv(p, axis):
    """2D surface coordinates (metres) of hit points ``p (n, 3)`` on a face ⟂ ``axis``."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    u = jnp.where(axis == 0, y, x)
    v = jnp.where(axis == 2, y, z)
    return u, v


def _albedo(spec: RoomSpec, surface, p, axis):
    """Texture colour ``(n, 3)`` of each hit, all families evaluated then selected."""
    fam = jnp.asarray(spec.tex_family)[surface]
    c1 = jnp.asarray(spec.tex_c1)[surface]
    c2 = jnp.asarray(spec.tex_c2)[surface]
    s = jnp.asarray(spec.tex_scale)[surface]
    prm = jnp.asarray(spec.tex_param)[surface]
    seed = jnp.asarray(spec.tex_seed)[surface]
    u, v = _surface_uv(p, axis)
    # Fine speckle (1.5 cm cells): shared by several families, a metric texture cue.
    speck = _hash(jnp.floor(u / 0.015), jnp.floor(v / 0.015), seed) - 0.5
    plain = c1 * (1 + 0.12 * speck)[:, None]
    ang = prm[:, 0]
    phase = (u * jnp.cos(ang) + v * jnp.sin(ang)) / s
    stripe = jnp.clip(0.5 + 2.0 * jnp.sin(2 * jnp.pi * phase), 0, 1)
    stripes = c1 + (c2 - c1) * stripe[:, None]
    parity = jnp.mod(jnp.floor(u / s) + jnp.floor(v / s), 2)
    checks = c1 + (c2 - c1) * parity[:, None]
    # Wood: planks of width s along u, rings from warped noise along the grain.
    plank = jnp.floor(v / s)
    n = _value_noise(u * 2.0 / s, v * 14.0 / s, seed)
    rings = jnp.mod(u * 3.0 / s + 4.0 * n + 7.3 * _hash(plank, plank, seed), 1.0)
    grain = 0.5 + 0.5 * jnp.cos(2 * jnp.pi * rings)
    plank_shade = 0.85 + 0.3 * _hash(plank, seed, seed)
    gap = jnp.minimum(jnp.mod(v / s, 1.0), 1 - jnp.mod(v / s, 1.0)) < 0.03
    wood = (c1 + (c2 - c1) * grain[:, None]) * jnp.where(gap, 0.55, plank_shade)[:, None]
    # Tiles: per-tile tint, dark grout lines.
    fu, fv = jnp.mod(u / s, 1.0), jnp.mod(v / s, 1.0)
    grout = jnp.minimum(jnp.minimum(fu, 1 - fu), jnp.minimum(fv, 1 - fv)) < 0.04
    tint = 0.85 + 0.3 * _hash(jnp.floor(u / s), jnp.floor(v / s), seed)
    tiles = jnp.where(grout[:, None], c2 * 0.6, c1 * tint[:, None])
    # Poster: a rectangle of coloured blocks on a plain wall.
    pu, pv = (
        (u - prm[:, 0]) / jnp.maximum(prm[:, 2], 1e-3),
        (v - prm[:, 1]) / jnp.maximum(prm[:, 3], 1e-3),
    )
    in_poster = (pu >= 0) & (pu <= 1) & (pv >= 0) & (pv <= 1)
    cell_u, cell_v = jnp.floor(pu * 4), jnp.floor(pv * 3)
    block = jnp.stack([_hash(cell_u, cell_v, seed + k) for k in range(3)], axis=-1)
    frame = (jnp.minimum(jnp.minimum(pu, 1 - pu), jnp.minimum(pv, 1 - pv)) < 0.04)[:, None]
    poster = jnp.where(
        in_poster[:, None], jnp.where(frame, 0.08, 0.25 + 0.7 * block * (0.5 + c2)), plain
    )
    glass = c1 + 0.15 * (v - jnp.floor(v))[:, None] * c2
    table = jnp.stack([plain, stripes, checks, wood, tiles, poster, glass], axis=0)
    out = jnp.take_along_axis(table, fam[None, :, None].astype(jnp.int32), axis=0)[0]
    return jnp.clip(out, 0.0, 1.0), fam == GLASS


# ----------------------------------------------------------------------------
# Shading
# ----------------------------------------------------------------------------


def _shadow(spec: RoomSpec, p, to_light, dist):
    """1 where the segment from ``p (n, 3)`` to the light is free of furniture, else 0."""
    b_lo, b_hi = jnp.asarray(spec.box_lo)[None], jnp.asarray(spec.box_hi)[None]
    t_b, _ = _entry(p[:, None], to_light[:, None], b_lo, b_hi)  # (n, B)
    blocked = jnp.asarray(spec.box_valid)[None] & (t_b < dist[:, None])
    return 1.0 - jnp.any(blocked, axis=-1).astype(jnp.float32)


def _ambient_occlusion(spec: RoomSpec, p, axis):
    """Darkening near the room's edges and corners (distance to the other room planes)."""
    lo, hi = spec.room_lo.reshape(1, 3), spec.room_hi.reshape(1, 3)
    gap = jnp.minimum(p - lo, hi - p)  # (n, 3) distance to the nearest plane per axis
    occ = 1.0 - 0.35 * jnp.exp(-jnp.maximum(gap, 0.0) / 0.25)
    own = jax.nn.one_hot(axis, 3, dtype=jnp.float32)
    return jnp.prod(jnp.where(own > 0, 1.0, occ), axis=-1)


def _hit_frame(spec: RoomSpec, o, d):
    t, surface, axis = _cast(spec, o, d)
    p = o.reshape(1, 3) + t[:, None] * d
    sign = -jnp.sign(jnp.take_along_axis(d, axis[:, None], axis=1))
    normal = jax.nn.one_hot(axis, 3, dtype=jnp.float32) * sign
    # Lift the shadow-ray origin off the surface so that it does not hit its own box.
    return t, surface, axis, p, normal, p + 1e-3 * normal


def _light_vectors(spec: RoomSpec, p_off, k):
    vec = jnp.asarray(spec.light_pos)[k].reshape(1, 3) - p_off
    dist = jnp.sqrt(jnp.sum(vec * vec, axis=-1))
    return vec / jnp.maximum(dist, 1e-6)[:, None], dist


def _shadows(spec: RoomSpec, o, d):
    """Shadow factors ``(N_LIGHTS, n)`` of the first hits along ``d``: 1 lit, 0 blocked."""
    *_, p_off = _hit_frame(spec, o, d)
    out = []
    for k in range(N_LIGHTS):
        to_light, dist = _light_vectors(spec, p_off, k)
        out.append(_shadow(spec, p_off, to_light, dist))
    return jnp.stack(out)


def _shade(spec: RoomSpec, o, d, shadows):
    """Colour ``(n, 3)`` of the first hits along ``d``, given their shadow factors."""
    _, surface, axis, p, normal, p_off = _hit_frame(spec, o, d)
    albedo, emissive = _albedo(spec, surface, p, axis)
    light = jnp.broadcast_to(spec.ambient, surface.shape).astype(jnp.float32)
    for k in range(N_LIGHTS):
        to_light, dist = _light_vectors(spec, p_off, k)
        ndotl = jnp.maximum(jnp.sum(normal * to_light, axis=-1), 0.0)
        # Soft inverse-square falloff: finite at the light, ~1/d² far away.
        falloff = 1.0 / (1.0 + (dist / 2.5) ** 2)
        light = light + spec.light_intensity[k] * ndotl * falloff * (0.25 + 0.75 * shadows[k])
    ao = _ambient_occlusion(spec, p, axis)
    color = albedo * (light * ao)[:, None]
    return jnp.where(emissive[:, None], albedo, color)


_JITTER = {
    1: ((0.0, 0.0),),
    4: ((-0.25, -0.25), (-0.25, 0.25), (0.25, -0.25), (0.25, 0.25)),
}


def render(
    spec: RoomSpec, camera_index: Int[Array, ""] | int, h: int, w: int, *, samples: int = 4
) -> tuple[Float[Array, "h w 3"], Float[Array, "h w"]]:
    """Render camera ``camera_index`` of ``spec``: RGB ``(h, w, 3)`` in [0, 1] and depth ``(h, w)``.

    Depth is the exact Euclidean distance (metres) from the camera centre to the first
    surface along each pixel's central ray, in the panorama frame of
    :mod:`jpanocal.equirect` rotated into the world by the camera's ``R``. The image
    averages ``samples`` (1, or 4 on a stratified 2×2 sub-pixel pattern) rays per pixel
    for anti-aliasing; the furniture shadows of a pixel come from its central ray. Pure JAX:
    jit it at the call site with ``static_argnames=("h", "w", "samples")``.
    """
    v.check_size(h, w)
    if samples not in _JITTER:
        raise ValueError(f"expected samples in {sorted(_JITTER)}, got {samples!r}")
    o, d, R = _world_rays(spec, camera_index, h, w)
    t, _, _ = _cast(spec, o, d)
    depth = t.reshape(h, w).astype(jnp.float32)
    # All sub-pixel rays in one batch: one copy of the shading graph, not ``samples``.
    rows = jnp.arange(h, dtype=jnp.float32)[None, :, None]
    cols = jnp.arange(w, dtype=jnp.float32)[None, None, :]
    jitter = jnp.asarray(_JITTER[samples], jnp.float32)  # (S, 2)
    e, a = equirect.pixel_to_angles(
        rows + jitter[:, 0, None, None], cols + jitter[:, 1, None, None], h, w
    )
    ce = jnp.cos(e)
    ray = jnp.stack(
        jnp.broadcast_arrays(ce * jnp.cos(a), ce * jnp.sin(a), jnp.sin(e)), axis=-1
    )  # (S, h, w, 3)
    # Shadows come from the central ray only and are shared by its sub-rays: the
    # shadow test is the costliest part of shading, and its edges need no anti-aliasing.
    shadows = jnp.tile(_shadows(spec, o, d), (1, samples))
    color = _shade(spec, o, ray.reshape(-1, 3) @ R.T, shadows).reshape(samples, h, w, 3)
    image = jnp.clip(jnp.mean(color, axis=0), 0.0, 1.0)
    return image.astype(jnp.float32), depth


@functools.cache
def _compiled(which: str):
    # The host-side generators' jitted renderers, built on first use (never at import).
    if which == "render":
        return jax.jit(render, static_argnames=("h", "w", "samples"))
    return jax.jit(render_depth, static_argnames=("h", "w"))


def _one_camera(spec: RoomSpec, camera_index: int) -> RoomSpec:
    # Keep only the camera being rendered and drop the static metadata, so that the
    # caller-side jit compiles once per (h, w) whatever the domain or camera count.
    c = int(camera_index)
    if not 0 <= c < spec.n_cameras:
        raise ValueError(f"expected camera_index in [0, {spec.n_cameras}), got {camera_index!r}")
    return dataclasses.replace(
        spec,
        cam_pos=np.asarray(spec.cam_pos)[c : c + 1],
        cam_rot=np.asarray(spec.cam_rot)[c : c + 1],
        domain="",
        room_type="",
    )


def render_jit(spec: RoomSpec, camera_index: int, *, h: int, w: int, samples: int = 4):
    """The caller-side jit of :func:`render` used by :func:`make_panoramas` (host arrays in)."""
    return _compiled("render")(_one_camera(spec, camera_index), 0, h=h, w=w, samples=samples)


def render_depth_jit(spec: RoomSpec, camera_index: int, *, h: int, w: int):
    """The caller-side jit of :func:`render_depth`, used by :func:`sample_room`'s band check."""
    return _compiled("depth")(_one_camera(spec, camera_index), 0, h=h, w=w)


# ----------------------------------------------------------------------------
# Domains and room sampling (NumPy on the host, seeded from the key)
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Style:
    """Sampling ranges of one domain's geometry and look."""

    room_types: tuple[str, ...]
    width: tuple[float, float]  # x extent
    length: tuple[float, float]  # y extent
    height: tuple[float, float]
    cam_height: tuple[float, float]
    n_boxes: tuple[int, int]
    furniture: str  # "A": low wide (tables, beds, cabinets); "B": tall slim shelves, stools
    wall_families: tuple[int, ...]
    floor_families: tuple[int, ...]
    box_families: tuple[int, ...]
    palette: str  # "warm" or "cool"
    light: tuple[float, float] = (1.6, 2.2)
    ambient: tuple[float, float] = (0.22, 0.32)
    corridor: bool = False  # hallways: one long axis


_STYLE_SOURCE = _Style(
    room_types=("office", "conferenceRoom", "lounge"),
    width=(3.0, 4.8),
    length=(3.4, 5.6),
    height=(2.4, 2.9),
    cam_height=(1.0, 1.6),
    n_boxes=(0, 8),
    furniture="A",
    wall_families=(PLAIN, STRIPES, POSTER),
    floor_families=(CHECKS, PLAIN),
    box_families=(PLAIN, CHECKS, STRIPES),
    palette="warm",
)

_STYLES = {
    SOURCE: _STYLE_SOURCE,
    "dataset": dataclasses.replace(
        _STYLE_SOURCE,
        furniture="B",
        wall_families=(TILES, WOOD, CHECKS),
        floor_families=(WOOD, TILES),
        box_families=(WOOD, TILES),
        palette="cool",
    ),
    "large": dataclasses.replace(
        _STYLE_SOURCE,
        room_types=("hallway", "auditorium", "lobby"),
        width=(8.0, 18.0),
        length=(10.0, 24.0),
        height=(3.6, 6.0),
        cam_height=(1.0, 1.6),
        n_boxes=(0, 8),
        light=(6.0, 9.0),
    ),
    "small": dataclasses.replace(
        _STYLE_SOURCE,
        room_types=("WC", "pantry", "storage", "copyRoom"),
        width=(0.8, 1.3),
        length=(0.9, 1.5),
        height=(1.9, 2.3),
        cam_height=(0.9, 1.3),
        n_boxes=(0, 3),
        light=(0.8, 1.1),
    ),
}
_STYLES["rotation"] = _STYLE_SOURCE
for _d in PHOTOMETRIC_DOMAINS:
    _STYLES[_d] = _STYLE_SOURCE


def _palette(rng: np.random.Generator, palette: str, n: int) -> np.ndarray:
    """``n`` colours (linear RGB) from a warm (beige/wood/red) or cool (grey/blue/green) range."""
    if palette == "warm":
        base = np.array([0.75, 0.62, 0.48])
        jitter = rng.uniform([-0.25, -0.25, -0.25], [0.2, 0.2, 0.15], (n, 3))
    else:
        base = np.array([0.52, 0.62, 0.70])
        jitter = rng.uniform([-0.25, -0.25, -0.2], [0.15, 0.2, 0.25], (n, 3))
    bright = rng.uniform(0.55, 1.15, (n, 1))
    return np.clip((base + jitter) * bright, 0.05, 0.95).astype(np.float32)


def _seed_from_key(key) -> np.random.Generator:
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    words = np.asarray(key, dtype=np.uint32).ravel().tolist()
    return np.random.default_rng(words)


def _furniture(rng, style: _Style, lo, hi, n):
    """``n`` axis-aligned boxes against walls or free-standing, inside the room."""
    boxes = []
    size = hi - lo
    for _ in range(n * 4):  # a few tries per item; overlapping boxes are allowed
        if len(boxes) == n:
            break
        if style.furniture == "A":
            kind = rng.choice(["table", "bed", "cabinet", "sofa"])
            dims = {
                "table": ([0.8, 0.6, 0.7], [1.8, 1.2, 0.78]),
                "bed": ([1.0, 1.8, 0.4], [1.6, 2.1, 0.6]),
                "cabinet": ([0.5, 0.4, 0.8], [1.4, 0.6, 1.2]),
                "sofa": ([1.4, 0.7, 0.7], [2.2, 0.9, 0.9]),
            }[kind]
        else:
            kind = rng.choice(["shelf", "stool", "locker", "desk"])
            dims = {
                "shelf": ([0.6, 0.3, 1.6], [1.2, 0.45, 2.1]),
                "stool": ([0.3, 0.3, 0.4], [0.45, 0.45, 0.7]),
                "locker": ([0.4, 0.4, 1.7], [0.6, 0.6, 2.0]),
                "desk": ([1.0, 0.5, 0.72], [1.6, 0.7, 0.76]),
            }[kind]
        d = rng.uniform(dims[0], dims[1])
        d[2] = min(d[2], size[2] - 0.3)
        if rng.random() < 0.5:
            d[:2] = d[1::-1]
        d[:2] = np.minimum(d[:2], size[:2] * 0.6)
        if rng.random() < 0.6:  # against a wall
            c = rng.uniform(lo[:2] + d[:2] / 2, hi[:2] - d[:2] / 2)
            ax = rng.integers(2)
            c[ax] = lo[ax] + d[ax] / 2 + 0.02 if rng.random() < 0.5 else hi[ax] - d[ax] / 2 - 0.02
        else:
            c = rng.uniform(
                lo[:2] + d[:2] / 2 + 0.3,
                np.maximum(hi[:2] - d[:2] / 2 - 0.3, lo[:2] + d[:2] / 2 + 0.3),
            )
        b_lo = np.array([c[0] - d[0] / 2, c[1] - d[1] / 2, lo[2]])
        b_hi = np.array([c[0] + d[0] / 2, c[1] + d[1] / 2, lo[2] + d[2]])
        boxes.append((np.maximum(b_lo, lo), np.minimum(b_hi, hi)))
    return boxes


def _openings(rng, lo, hi, large: bool):
    """Doors (open: a corridor stub beyond the wall; closed: a shallow recess) and windows."""
    out = []
    n = rng.integers(1, MAX_OPENINGS + 1)
    used: list[tuple[int, int, float, float]] = []
    for _ in range(n * 4):
        if len(out) == n:
            break
        ax = int(rng.integers(2))  # the wall's normal axis (x or y)
        side = int(rng.integers(2))
        other = 1 - ax
        kind = rng.choice(["open_door", "closed_door", "window"], p=[0.35, 0.3, 0.35])
        width = rng.uniform(0.8, 1.0) if kind != "window" else rng.uniform(0.8, 1.8)
        span = hi[other] - lo[other]
        if span < width + 0.3:
            continue
        start = rng.uniform(lo[other] + 0.15, hi[other] - width - 0.15)
        if any(
            u_ax == ax and u_side == side and start < e + 0.1 and start + width > s - 0.1
            for u_ax, u_side, s, e in used
        ):
            continue
        if kind == "window":
            z0, z1 = rng.uniform(0.8, 1.0), min(hi[2] - 0.25, rng.uniform(1.9, 2.3))
            depth = rng.uniform(0.12, 0.3)
        else:
            z0, z1 = lo[2], min(hi[2] - 0.1, rng.uniform(2.0, 2.2))
            depth = (
                rng.uniform(1.0, 3.0 if large else 2.0)
                if kind == "open_door"
                else rng.uniform(0.04, 0.08)
            )
        o_lo, o_hi = np.array(lo, float), np.array(hi, float)
        o_lo[other], o_hi[other] = start, start + width
        o_lo[2], o_hi[2] = z0, z1
        wall = hi[ax] if side else lo[ax]
        # The recess overlaps the wall by 1 cm so that wall hits inside it are "inside".
        o_lo[ax], o_hi[ax] = (wall - 0.01, wall + depth) if side else (wall - depth, wall + 0.01)
        used.append((ax, side, start, start + width))
        out.append((o_lo, o_hi, str(kind)))
    return out


def _free(p, boxes, lo, hi, margin=0.3):
    if np.any(p[:2] < lo[:2] + margin) or np.any(p[:2] > hi[:2] - margin):
        return False
    return all(
        not (np.all(p >= b_lo - margin) and np.all(p <= b_hi + margin)) for b_lo, b_hi in boxes
    )


# Free space kept around a camera (walls and furniture): large scenes keep the camera
# away from the walls, as a person standing in a hallway or lobby would.
_CAMERA_MARGIN = {"small": 0.25, "large": 1.2}


def _sample_once(rng: np.random.Generator, domain: str, n_cameras: int) -> RoomSpec:
    style = _STYLES[domain]
    f32 = np.float32
    room_type = str(rng.choice(style.room_types))
    W, L, H = rng.uniform(*style.width), rng.uniform(*style.length), rng.uniform(*style.height)
    if room_type == "hallway":  # long and narrow, lower ceiling
        W, L, H = rng.uniform(4.2, 6.0), rng.uniform(18.0, 36.0), rng.uniform(3.2, 4.0)
    lo = np.array([-W / 2, -L / 2, 0.0])
    hi = np.array([W / 2, L / 2, H])
    n_boxes = int(rng.integers(style.n_boxes[0], style.n_boxes[1] + 1))
    if room_type == "hallway":
        n_boxes = min(n_boxes, 2)
    boxes = _furniture(rng, style, lo, hi, n_boxes)
    openings = _openings(rng, lo, hi, large=domain == "large")

    cams = []
    for _ in range(2000):
        if len(cams) == n_cameras:
            break
        p = np.array([*rng.uniform(lo[:2], hi[:2]), rng.uniform(*style.cam_height)])
        if _free(p, boxes, lo, hi, margin=_CAMERA_MARGIN.get(domain, 0.35)):
            cams.append(p)
    if len(cams) < n_cameras:  # crowded room: drop furniture and use the centre area
        boxes = boxes[: len(boxes) // 2]
        while len(cams) < n_cameras:
            cams.append(
                np.array([*rng.uniform(lo[:2] * 0.3, hi[:2] * 0.3), np.mean(style.cam_height)])
            )
    if domain == "rotation":
        from jpanocal.poses import rotation_from_ypr

        rots = []
        for _ in cams:
            yaw = rng.uniform(-math.pi, math.pi)
            pitch, roll = rng.uniform(-math.pi / 8, math.pi / 8, 2)
            rots.append(np.asarray(rotation_from_ypr(yaw, pitch, roll), f32))
        cam_rot = np.stack(rots)
    else:
        cam_rot = np.broadcast_to(np.eye(3, dtype=f32), (len(cams), 3, 3)).copy()

    spec = box_room(
        lo, hi, cams, boxes=boxes, openings=[(a, b) for a, b, _ in openings], rotations=cam_rot
    )
    # Textures.
    fam = np.empty(N_SURFACES, np.int32)
    wall_fam = rng.choice(style.wall_families)
    fam[:4] = [
        wall_fam if rng.random() < 0.7 else rng.choice(style.wall_families) for _ in range(4)
    ]
    fam[4] = rng.choice(style.floor_families)
    fam[5] = PLAIN
    fam[_ROOM_FACES : _ROOM_FACES + MAX_BOXES] = rng.choice(style.box_families, MAX_BOXES)
    c1 = _palette(rng, style.palette, N_SURFACES)
    c2 = np.clip(c1 * rng.uniform(0.45, 0.8, (N_SURFACES, 1)), 0, 1).astype(f32)
    c1[5] = np.clip(0.85 + rng.uniform(-0.05, 0.05, 3), 0, 1)  # light ceilings
    if fam[4] == CHECKS:
        c2[4] = np.clip(c1[4] * 0.35, 0, 1)
    scale = rng.uniform(0.25, 0.6, N_SURFACES).astype(f32)
    scale[4] = rng.uniform(0.3, 0.6)
    param = np.zeros((N_SURFACES, 4), f32)
    # Stripe angle: mostly 0 (phase along u: vertical stripes on walls, the usual
    # wallpaper), sometimes horizontal.
    param[:, 0] = np.where(rng.random(N_SURFACES) < 0.8, 0.0, math.pi / 2)
    for s in range(4):
        ax = s // 2
        other = 1 - ax
        u0 = rng.uniform(lo[other] + 0.2, max(hi[other] - 1.4, lo[other] + 0.3))
        param[s] = (
            param[s]
            if fam[s] != POSTER
            else [u0, rng.uniform(1.0, 1.4), rng.uniform(0.6, 1.2), rng.uniform(0.5, 0.9)]
        )
    base = _ROOM_FACES + MAX_BOXES
    for j, (_, _, kind) in enumerate(openings):
        if kind == "window":
            fam[base + j] = GLASS
            c1[base + j] = np.array([0.82, 0.9, 0.98]) * rng.uniform(0.85, 1.0)
            c2[base + j] = [0.2, 0.2, 0.2]
        elif kind == "closed_door":
            fam[base + j] = WOOD
            c1[base + j], c2[base + j] = [0.55, 0.36, 0.2], [0.35, 0.22, 0.12]
            scale[base + j] = 0.5
        else:  # the corridor beyond an open doorway
            fam[base + j] = PLAIN
            c1[base + j] = c1[0] * 0.8
    for j in range(len(openings), MAX_OPENINGS):
        fam[base + j] = PLAIN
    # Lights: one or two near the ceiling, the second weaker.
    n_lights = int(rng.integers(1, N_LIGHTS + 1))
    lpos = np.stack(
        [np.array([*rng.uniform(lo[:2] * 0.6, hi[:2] * 0.6), H - 0.15]) for _ in range(N_LIGHTS)]
    )
    lint = np.array([rng.uniform(*style.light), rng.uniform(0.3, 0.7) * style.light[0]])
    lint[n_lights:] = 0.0
    return dataclasses.replace(
        spec,
        tex_family=fam,
        tex_c1=c1.astype(f32),
        tex_c2=c2.astype(f32),
        tex_scale=scale.astype(f32),
        tex_param=param,
        tex_seed=rng.integers(0, 2**31 - 1, N_SURFACES).astype(np.int32),
        light_pos=lpos.astype(f32),
        light_intensity=lint.astype(f32),
        ambient=np.asarray(rng.uniform(*style.ambient), f32),
        domain=domain,
        room_type=room_type,
    )


def _check_domain(domain: str) -> None:
    if domain not in DOMAINS:
        raise ValueError(f"expected domain in {DOMAINS}, got {domain!r}")


def _mean_depths(spec: RoomSpec, h: int = 16, w: int = 32) -> np.ndarray:
    return np.array(
        [float(jnp.mean(render_depth_jit(spec, i, h=h, w=w))) for i in range(spec.n_cameras)]
    )


def sample_room(
    key: jax.Array, domain: str = SOURCE, *, n_cameras: int = 4, max_tries: int = 50
) -> RoomSpec:
    """Draw a room of ``domain`` with ``n_cameras`` cameras in free space, from ``key``.

    The geometry ranges of each domain are chosen so that the mean depth of its
    panoramas lies in :data:`MEAN_DEPTH_RANGE`; the rare room outside that band (at
    16×32, for every camera) is redrawn (at most ``max_tries`` times), so the band is a
    guarantee. Sampling runs in NumPy from a generator seeded by the key's data, so it
    is deterministic and not traceable (call it outside ``jit``).
    """
    _check_domain(domain)
    if not isinstance(n_cameras, int) or n_cameras < 1:
        raise ValueError(f"expected n_cameras to be a positive int, got {n_cameras!r}")
    rng = _seed_from_key(key)
    lo, hi = MEAN_DEPTH_RANGE[domain]
    spec = None
    for _ in range(max_tries):
        spec = _sample_once(rng, domain, n_cameras)
        m = _mean_depths(spec)
        if np.all((m > lo) & (m < hi)):
            return spec
    logging.getLogger("jpanocal.data").warning(
        "sample_room(%s): no room in the mean-depth band %s after %d tries",
        domain,
        (lo, hi),
        max_tries,
    )
    return spec


def _apply_shift(key, image, domain):
    if domain not in PHOTOMETRIC_DOMAINS:
        return image
    from jpanocal import augment

    return augment.apply_shift(key, image, domain)


def make_panoramas(
    domain: str = SOURCE,
    *,
    n_rooms: int,
    cameras_per_room: int = 4,
    h: int = 256,
    w: int = 512,
    seed: int = 0,
    samples: int = 4,
    progress: bool = False,
) -> list[Panorama]:
    """Render ``n_rooms × cameras_per_room`` panoramas of ``domain`` in memory.

    Deterministic in ``seed``: room ``i`` is drawn from ``fold_in(key(seed), i)``, so the
    first rooms do not depend on ``n_rooms``. Photometric domains render source rooms
    and apply :func:`jpanocal.augment.apply_shift` with a key derived from the room's.
    Rooms are named ``<roomtype>_<i>`` (Stanford2D3D style); camera ids are unique.
    """
    _check_domain(domain)
    v.check_size(h, w)
    out = []
    it = range(n_rooms)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"synth {domain}", unit="room")
    root = jax.random.key(seed)
    for i in it:
        k_room, k_shift = jax.random.split(jax.random.fold_in(root, i))
        spec = sample_room(k_room, domain, n_cameras=cameras_per_room)
        room = f"{spec.room_type}_{i}"
        for c in range(spec.n_cameras):
            image, depth = render_jit(spec, c, h=h, w=w, samples=samples)
            image = np.asarray(
                _apply_shift(jax.random.fold_in(k_shift, c), image, domain), np.float32
            )
            meta = {
                "domain": domain,
                "room_type": spec.room_type,
                "room_index": i,
                "camera_index": c,
                "position": np.asarray(spec.cam_pos[c]),
                "rotation": np.asarray(spec.cam_rot[c]),
                "seed": seed,
            }
            cam_id = f"{domain}{seed}r{i:04d}c{c:02d}"
            out.append(Panorama(image, np.asarray(depth, np.float32), room, cam_id, meta))
    return out


def make_dataset(
    root: str | Path,
    domain: str = SOURCE,
    n_rooms: int = 10,
    cameras_per_room: int = 4,
    h: int = 256,
    w: int = 512,
    seed: int = 0,
    *,
    area: str = "area_1",
    samples: int = 4,
    progress: bool = False,
) -> list[Path]:
    """Write :func:`make_panoramas` to ``root`` in the Stanford2D3D layout; returns the RGB paths.

    Files (readable by :class:`jpanocal.data.stanford.StanfordDataset`)::

        root/<area>/pano/rgb/camera_<uuid>_<roomtype>_<k>_frame_equirectangular_domain_rgb.png
        root/<area>/pano/depth/..._domain_depth.png    uint16, 1/512 m, 65535 = missing
        root/<area>/pano/pose/..._domain_pose.json     camera_location, camera_rotation (R, camera→world)

    ``<uuid>`` is a deterministic 32-hex-digit id of (domain, seed, room, camera); ``<k>``
    is the room index, so rooms are ``<roomtype>_<k>``. RGB is rounded to 8 bits and
    depth to 1/512 m, as in the real dataset.
    """
    import hashlib
    import json

    from jpanocal.data.stanford import file_stem

    root = Path(root)
    pano = root / area / "pano"
    written = []
    for p in make_panoramas(
        domain,
        n_rooms=n_rooms,
        cameras_per_room=cameras_per_room,
        h=h,
        w=w,
        seed=seed,
        samples=samples,
        progress=progress,
    ):
        uuid = hashlib.md5(f"{domain}/{seed}/{p.camera_id}".encode()).hexdigest()
        stem = file_stem(uuid, p.meta["room_type"], p.meta["room_index"])
        write_rgb(pano / "rgb" / f"{stem}_rgb.png", p.image)
        write_depth_png(pano / "depth" / f"{stem}_depth.png", p.depth)
        pose = {
            "camera_location": np.asarray(p.meta["position"], float).tolist(),
            "camera_rotation": np.asarray(p.meta["rotation"], float).tolist(),
            "domain": domain,
            "seed": seed,
            "camera_id": p.camera_id,
        }
        (pano / "pose").mkdir(parents=True, exist_ok=True)
        (pano / "pose" / f"{stem}_pose.json").write_text(json.dumps(pose, indent=1))
        written.append(pano / "rgb" / f"{stem}_rgb.png")
    return written
