"""Ray casting of a :class:`~jpanocal.data.synthetic.rooms.RoomSpec` (pure JAX, vectorised over rays).

The slab method against the room box (exit), the openings' recess boxes (a wall hit
inside an opening continues into its recess) and the furniture boxes (entry), all
tested at once by broadcasting: ``_exit``, ``_entry``, ``_cast`` (first hit: distance,
surface id, hit axis), ``_world_rays`` (a camera's rays in the world frame), and
:func:`render_depth`, the exact Euclidean depth of one camera without shading.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from jpanocal import _validate as v
from jpanocal import equirect
from jpanocal.data.synthetic.rooms import _ROOM_FACES, MAX_BOXES, RoomSpec

__all__ = ["render_depth"]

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
