"""Procedural textures, shading and the renderer of the synthetic world (pure JAX).

* textures: ``_hash`` (an integer lattice hash, identical on every backend),
  ``_value_noise``, ``_surface_uv`` and ``_albedo``, which evaluates every texture family
  of :mod:`~jpanocal.data.synthetic.rooms` at the hit points (metric 2D surface
  coordinates) and selects each surface's own;
* shading: hard furniture shadows (``_shadow``, ``_shadows``), corner ambient occlusion,
  Lambertian point lights with a soft falloff (``_shade``);
* :func:`render`, RGB (``samples`` jittered rays per pixel) and exact depth of one camera;
* the host-side callers' jits :func:`render_jit` and :func:`render_depth_jit`, built on
  first use by the lazy ``_compiled`` cache (nothing is jitted at import).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jpanocal import _validate as v
from jpanocal import equirect
from jpanocal.data.synthetic.raycast import _cast, _entry, _world_rays, render_depth
from jpanocal.data.synthetic.rooms import GLASS, N_LIGHTS, Appearance, RoomSpec

__all__ = ["render", "render_depth_jit", "render_jit"]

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


def _albedo(spec: Appearance, surface, p, axis):
    """Texture colour ``(n, 3)`` of each hit, all families evaluated then selected (only
    the ``tex_*`` fields are read: a navigation floor plan is textured here too)."""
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
