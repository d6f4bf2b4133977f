"""Ray casting and shading of a :class:`~jpanocal.apps.navigation.scene.FloorPlan` (pure JAX).

The agent's camera sits ``cam_height`` above the floor at pose ``(x, y, θ)``, upright,
looking along its heading at column ``w/2`` (the frame of :mod:`jpanocal.equirect`
rotated by ``Rz(θ)``).

* **Walls** are where a ray leaves the union of the free boxes. From a camera inside the
  union, the exit is the end of the connected run of ray intervals that starts at 0:
  ``t ← max{t_out(j) : t_in(j) ≤ t}``, iterated until no run grows (vectorised over rays
  and boxes; ``MAX_FREE`` iterations always suffice). A camera outside every free box sees
  depth 0 (invalid) everywhere.
* **Obstacles**: the nearest box entry, the synthetic world's slab test
  (``jpanocal.data.synthetic.raycast._entry``).
* **Shading** reuses the synthetic world's procedural textures
  (``jpanocal.data.synthetic.shading._albedo``, evaluated from each hit's metric surface
  coordinates) with its Lambertian light model: each hit is lit by the light of the free box
  its ray leaves the union through (walls block light between rooms), hard shadows of the
  obstacles, a soft ``1 / (1 + (d / 2.5)²)`` falloff, an ambient term and corner
  darkening against the hit box's own planes. Not photo-real; textured, so a depth
  network sees structure.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from jpanocal import _validate as v
from jpanocal import equirect, poses
from jpanocal.apps.navigation.scene import MAX_FREE, FloorPlan
from jpanocal.data.synthetic.raycast import _entry, _safe_dir
from jpanocal.data.synthetic.shading import _albedo

__all__ = ["render", "render_depth"]

# Union runs: a box entered within this distance of the current exit continues the run
# (doorway boxes overlap their rooms by 5 cm, so this only absorbs rounding).
_EPS = 1e-4
_JITTER = {
    1: ((0.0, 0.0),),
    4: ((-0.25, -0.25), (-0.25, 0.25), (0.25, -0.25), (0.25, 0.25)),
}


def _exit_union(plan: FloorPlan, o, d):
    """Where rays ``d (n, 3)`` from ``o (3,)`` leave the union: distance, box, face axis."""
    sd = _safe_dir(d)[:, None, :]
    lo, hi = jnp.asarray(plan.free_lo)[None], jnp.asarray(plan.free_hi)[None]
    o = jnp.reshape(o, (1, 1, 3))
    t1, t2 = (lo - o) / sd, (hi - o) / sd  # (n, F, 3)
    t_in = jnp.max(jnp.minimum(t1, t2), -1)
    far = jnp.maximum(t1, t2)
    t_out, axis_out = jnp.min(far, -1), jnp.argmin(far, -1)
    ok = jnp.asarray(plan.free_valid)[None] & (t_in <= t_out) & (t_out > 0)

    def extend(state):
        t, _, i = state
        run = ok & (t_in <= t[:, None] + _EPS)
        new = jnp.maximum(t, jnp.max(jnp.where(run, t_out, 0.0), -1))
        return new, jnp.any(new > t), i + 1

    # Each pass adds at least one box to every run that grows, so MAX_FREE passes always
    # suffice; the loop stops as soon as no run grows (a few passes in practice).
    t0 = jnp.zeros(d.shape[0], jnp.float32)
    state = (t0, jnp.asarray(True), jnp.asarray(0))
    t, _, _ = jax.lax.while_loop(lambda s: s[1] & (s[2] < MAX_FREE), extend, state)
    run = ok & (t_in <= t[:, None] + _EPS)
    j = jnp.argmax(jnp.where(run, t_out, -jnp.inf), -1)
    axis = jnp.take_along_axis(axis_out, j[:, None], 1)[:, 0]
    return t, j, axis


def _cast(plan: FloorPlan, o, d):
    """First hit along rays ``d (n, 3)``: distance, surface id, hit axis, and the free box
    the ray leaves the union through (its light and planes shade the hit)."""
    t, j, axis = _exit_union(plan, o, d)
    dz = d[:, 2]
    surface = jnp.where(axis == 2, jnp.where(dz < 0, MAX_FREE + j, 2 * MAX_FREE + j), j)
    obs_lo, obs_hi = jnp.asarray(plan.obs_lo)[None], jnp.asarray(plan.obs_hi)[None]
    t_b, axis_b = _entry(o[None, None], d[:, None], obs_lo, obs_hi)  # (n, O)
    t_b = jnp.where(jnp.asarray(plan.obs_valid)[None], t_b, jnp.inf)
    i = jnp.argmin(t_b, -1)
    t_i = jnp.take_along_axis(t_b, i[:, None], 1)[:, 0]
    closer = (t_i < t) & (t > 0)
    t = jnp.where(closer, t_i, t)
    surface = jnp.where(closer, 3 * MAX_FREE + i, surface)
    axis = jnp.where(closer, jnp.take_along_axis(axis_b, i[:, None], 1)[:, 0], axis)
    return t, surface.astype(jnp.int32), axis.astype(jnp.int32), j, closer


def _shade(plan: FloorPlan, o, d):
    """Colour ``(n, 3)`` of the first hits along ``d``: each hit is lit by the light of
    the free box its ray leaves the union through (its room, seen through doorways)."""
    t, surface, axis, box, on_obstacle = _cast(plan, o, d)
    p = o[None] + t[:, None] * d
    sign = -jnp.sign(jnp.take_along_axis(d, axis[:, None], 1))
    normal = jax.nn.one_hot(axis, 3, dtype=jnp.float32) * sign
    albedo, _ = _albedo(plan, surface, p, axis)  # a plan is an Appearance
    p_off = p + 1e-3 * normal  # off the surface, so that a shadow ray misses its own box
    vec = jnp.asarray(plan.light_pos)[box] - p_off
    dist = jnp.sqrt(jnp.sum(vec * vec, -1))
    to_light = vec / jnp.maximum(dist, 1e-6)[:, None]
    ndotl = jnp.maximum(jnp.sum(normal * to_light, -1), 0.0)
    obs_lo, obs_hi = jnp.asarray(plan.obs_lo)[None], jnp.asarray(plan.obs_hi)[None]
    t_b, _ = _entry(p_off[:, None], to_light[:, None], obs_lo, obs_hi)  # (n, O)
    blocked = jnp.any(jnp.asarray(plan.obs_valid)[None] & (t_b < dist[:, None]), -1)
    falloff = 1.0 / (1.0 + (dist / 2.5) ** 2)
    gain = jnp.asarray(plan.light_intensity)[box]
    light = plan.ambient + gain * ndotl * falloff * jnp.where(blocked, 0.25, 1.0)
    # Corner darkening against the planes of that box (walls, floor and ceiling only).
    gap = jnp.minimum(p - jnp.asarray(plan.free_lo)[box], jnp.asarray(plan.free_hi)[box] - p)
    occ = 1.0 - 0.35 * jnp.exp(-jnp.maximum(gap, 0.0) / 0.25)
    own = jax.nn.one_hot(axis, 3, dtype=jnp.float32) > 0
    ao = jnp.where(on_obstacle, 1.0, jnp.prod(jnp.where(own, 1.0, occ), -1))
    return albedo * (light * ao)[:, None]


def _camera(pose, cam_height: float):
    pose = jnp.asarray(pose, jnp.float32)
    o = jnp.stack([pose[0], pose[1], jnp.asarray(cam_height, jnp.float32)])
    return o, poses.rotation_from_ypr(pose[2])


def render_depth(
    plan: FloorPlan, pose: Float[ArrayLike, "3"], *, h: int, w: int, cam_height: float = 1.25
) -> Float[Array, "h w"]:
    """Exact Euclidean depth ``(h, w)`` (metres) of the camera at ``pose``; 0 where the
    camera is outside the free space."""
    v.check_size(h, w)
    o, R = _camera(pose, cam_height)
    d = equirect.ray_directions(h, w).reshape(-1, 3) @ R.T
    t, *_ = _cast(plan, o, d)
    return t.reshape(h, w).astype(jnp.float32)


def render(
    plan: FloorPlan,
    pose: Float[ArrayLike, "3"],
    *,
    h: int,
    w: int,
    cam_height: float = 1.25,
    samples: int = 4,
) -> tuple[Float[Array, "h w 3"], Float[Array, "h w"]]:
    """The agent's panorama at ``pose``: RGB ``(h, w, 3)`` in [0, 1] and depth ``(h, w)``.

    Depth along each pixel's central ray (:func:`render_depth`); colour averaged over
    ``samples`` (1, or 4 on a 2×2 sub-pixel pattern) rays, as the synthetic world's
    ``render``. Pure JAX: jit it at the call site (``h``, ``w``, ``samples`` static).
    """
    v.check_size(h, w)
    if samples not in _JITTER:
        raise ValueError(f"expected samples in {sorted(_JITTER)}, got {samples!r}")
    o, R = _camera(pose, cam_height)
    depth = render_depth(plan, pose, h=h, w=w, cam_height=cam_height)
    rows = jnp.arange(h, dtype=jnp.float32)[None, :, None]
    cols = jnp.arange(w, dtype=jnp.float32)[None, None, :]
    jitter = jnp.asarray(_JITTER[samples], jnp.float32)
    e, a = equirect.pixel_to_angles(
        rows + jitter[:, 0, None, None], cols + jitter[:, 1, None, None], h, w
    )
    ce = jnp.cos(e)
    ray = jnp.stack(jnp.broadcast_arrays(ce * jnp.cos(a), ce * jnp.sin(a), jnp.sin(e)), -1)
    # One sub-pixel pattern at a time: a quarter of the working set of one batch of all
    # 4·h·w rays (34-59 ms against 63-68 ms at 64×128 on a loaded 2-core CPU).
    rays = ray.reshape(samples, -1, 3) @ R.T
    color = jax.lax.map(lambda r: _shade(plan, o, r), rays).reshape(samples, h, w, 3)
    image = jnp.clip(jnp.mean(color, 0), 0.0, 1.0)
    # Outside the free space (depth 0) the camera sees nothing: black.
    return jnp.where(depth[..., None] > 0, image, 0.0).astype(jnp.float32), depth
