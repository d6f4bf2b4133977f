"""Rigid motions between panorama viewpoints.

Convention (DESIGN.md §3): ``transform(points, R, t) = points @ R.T + t`` maps points
expressed in the source view into the synthetic view; in jaxlie's naming this is
``T_new_src @ p_src``. The PyTorch original writes ``(p − t₀) @ R.T``, the same
family with ``t = −R t₀``.

Rotations are built as ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (intrinsic z-y'-x'');
:func:`rotation_from_ypr` states the exact effect of a yaw on panorama columns.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from jpanocal import _validate as v

__all__ = ["rotation_from_ypr", "sample_pose", "transform", "invert"]


def _rz(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _ry(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def _rx(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def rotation_from_ypr(
    yaw: Float[ArrayLike, ""],
    *,
    pitch: Float[ArrayLike, ""] = 0.0,
    roll: Float[ArrayLike, ""] = 0.0,
) -> Float[Array, "3 3"]:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, radians, ``(3, 3)`` float32.

    Yaw is a rotation about the up axis +Z. Rotating points by ``Rz(yaw)`` adds
    ``yaw`` to every azimuth, which in the panorama frame (``a = π − 2π(c+0.5)/w``)
    moves content by ``−yaw · w / 2π`` columns: ``transform(backproject(D), Rz(2π s/w), 0)``
    is the cloud of ``jnp.roll(D, −s, axis=1)``.
    """
    for name, x in (("yaw", yaw), ("pitch", pitch), ("roll", roll)):
        v.check_finite(name, x)
    yaw, pitch, roll = (jnp.asarray(x, jnp.float32) for x in (yaw, pitch, roll))
    for name, x in (("yaw", yaw), ("pitch", pitch), ("roll", roll)):
        if x.ndim != 0:
            raise ValueError(f"expected {name} to be a scalar, got shape {x.shape}")
    return _rz(yaw) @ _ry(pitch) @ _rx(roll)


def transform(
    points: Float[ArrayLike, "*n 3"], R: Float[ArrayLike, "3 3"], t: Float[ArrayLike, "3"]
) -> Float[Array, "*n 3"]:
    """``points @ R.T + t``: source-view points ``(..., 3)`` into the new view."""
    v.check_last_dim("points", points, 3, "(..., 3)")
    v.check_rotation("R", R)
    v.check_translation("t", t)
    p = jnp.asarray(points)
    t = jnp.asarray(t).reshape((1,) * (p.ndim - 1) + (3,))
    return p @ jnp.asarray(R).T + t


def invert(R: Float[ArrayLike, "3 3"], t: Float[ArrayLike, "3"]):
    """The inverse motion ``(Rᵀ, −Rᵀ t)``, so that ``transform(transform(p, R, t), *invert(R, t)) = p``."""
    v.check_rotation("R", R)
    v.check_translation("t", t)
    R = jnp.asarray(R)
    return R.T, -(R.T @ jnp.asarray(t))


def sample_pose(
    key: jax.Array,
    *,
    max_translation: tuple[float, float, float] = (0.5, 0.5, 0.5),
    yaw_range: tuple[float, float] = (0.0, 2 * math.pi),
    pitch_range: tuple[float, float] = (0.0, 0.0),
    roll_range: tuple[float, float] = (0.0, 0.0),
) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    """A random pose ``(R, t)``: ``t ~ U[−m, m]`` per axis, angles uniform in their ranges.

    The defaults are the paper's (Sec. 3.1): a random yaw and ``t ∈ [−0.5, 0.5]³`` m.
    """
    kt, ky, kp, kr = jax.random.split(key, 4)
    m = jnp.asarray(max_translation, jnp.float32)
    if m.shape != (3,):
        raise ValueError(f"expected max_translation of shape (3,), got {m.shape}")
    t = jax.random.uniform(kt, (3,), jnp.float32, -1.0, 1.0) * m

    def draw(k, rng):
        lo, hi = rng
        return jax.random.uniform(k, (), jnp.float32, lo, hi)

    R = rotation_from_ypr(
        draw(ky, yaw_range), pitch=draw(kp, pitch_range), roll=draw(kr, roll_range)
    )
    return R, t
