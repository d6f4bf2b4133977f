"""The one definition of the equirectangular panorama frame.

Every other module calls this one; nothing else writes the angle formulas.

Frame (DESIGN.md §3, the frame of the Pano3D UNet weights):

* Z is up; row 0 is the zenith.
* Pixel ``(r, c)`` of an ``(h, w)`` panorama has elevation
  ``e = π/2 − π (r + 0.5) / h`` and azimuth ``a = π − 2π (c + 0.5) / w``.
* Its unit ray is ``(cos e cos a, cos e sin a, sin e)``: column ``w/2`` looks along
  +X, column ``w/4`` along +Y.
* Continuous pixel coordinates put pixel centres at integers (the convention of
  ``scipy.ndimage.map_coordinates``). Columns wrap around the seam; rows do not.

Depth is the Euclidean ray length in metres. A depth of 0 marks an invalid pixel.
Negative and NaN depths are treated as invalid as well (mapped to 0 by
:func:`valid_depth`), so they never propagate into points or losses.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v

__all__ = [
    "angles",
    "backproject",
    "pixel_to_angles",
    "angles_to_pixel",
    "project",
    "ray_directions",
    "sample",
    "valid_depth",
]


def angles(h: int, w: int) -> tuple[Float[Array, " h"], Float[Array, " w"]]:
    """Elevation per row and azimuth per column, at pixel centres (radians)."""
    v.check_size(h, w)
    rows = jnp.arange(h, dtype=jnp.float32)
    cols = jnp.arange(w, dtype=jnp.float32)
    return pixel_to_angles(rows, cols, h, w)


def pixel_to_angles(row, col, h: int, w: int):
    """Continuous ``(row, col)`` → ``(elevation, azimuth)``; inverse of :func:`angles_to_pixel`."""
    elevation = jnp.pi / 2 - jnp.pi * (row + 0.5) / h
    azimuth = jnp.pi - 2 * jnp.pi * (col + 0.5) / w
    return elevation, azimuth


def angles_to_pixel(elevation, azimuth, h: int, w: int):
    """``(elevation, azimuth)`` → continuous ``(row, col)``, col wrapped into ``[0, w)``."""
    row = (jnp.pi / 2 - elevation) * h / jnp.pi - 0.5
    col = (jnp.pi - azimuth) * w / (2 * jnp.pi) - 0.5
    return row, jnp.mod(col, w)


def ray_directions(h: int, w: int) -> Float[Array, "h w 3"]:
    """Unit ray of every pixel centre, ``(h, w, 3)``, in the panorama frame."""
    e, a = angles(h, w)
    ce, se = jnp.cos(e)[:, None], jnp.sin(e)[:, None]
    ca, sa = jnp.cos(a)[None, :], jnp.sin(a)[None, :]
    return jnp.stack([ce * ca, ce * sa, jnp.broadcast_to(se, (h, w))], axis=-1).astype(jnp.float32)


def valid_depth(depth: Float[ArrayLike, "h w"]) -> tuple[Float[Array, "h w"], Bool[Array, "h w"]]:
    """Depth with invalid entries (≤ 0, NaN, ±Inf) set to 0, and the validity mask."""
    depth = jnp.asarray(depth)
    mask = jnp.isfinite(depth) & (depth > 0)
    return jnp.where(mask, depth, 0.0), mask


def backproject(depth: Float[ArrayLike, "h w"]) -> Float[Array, "h w 3"]:
    """The paper's B(D): points ``D[r, c] · S[r, c]`` in metres, ``(h, w, 3)``.

    Invalid depths (0, negative, NaN) give the origin, so mask them with
    :func:`valid_depth` when the points are used.
    """
    h, w = v.check_depth("depth", depth)
    d, _ = valid_depth(depth)
    return d[..., None] * ray_directions(h, w)


def _safe_norm(x, axis=-1):
    # sqrt has an infinite derivative at 0; pick a safe argument there so that
    # gradients at the origin are 0 instead of NaN.
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _safe_atan2(y, x):
    # atan2(0, 0) has an undefined derivative (the pole, or the origin).
    zero = (x == 0) & (y == 0)
    return jnp.where(zero, 0.0, jnp.arctan2(jnp.where(zero, 1.0, y), jnp.where(zero, 1.0, x)))


def project(
    points: Float[ArrayLike, "*n 3"], h: int, w: int
) -> tuple[Float[Array, "*n"], Float[Array, "*n"], Float[Array, "*n"]]:
    """Points ``(..., 3)`` → continuous ``(row, col)`` in an ``(h, w)`` panorama, and range ``‖p‖``.

    Pixel centres sit at integers; ``col`` is wrapped into ``[0, w)``; ``row`` lies in
    ``[-0.5, h - 0.5]``. The origin maps to the horizon at azimuth 0 with range 0.
    """
    v.check_size(h, w)
    v.check_last_dim("points", points, 3, "(..., 3)")
    v.check_float("points", points)
    p = jnp.asarray(points)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    horizontal = _safe_norm(p[..., :2])
    elevation = _safe_atan2(z, horizontal)
    azimuth = _safe_atan2(y, x)
    row, col = angles_to_pixel(elevation, azimuth, h, w)
    return row, col, _safe_norm(p)


def sample(
    image: Float[ArrayLike, "h w *c"], row: Float[ArrayLike, "*n"], col: Float[ArrayLike, "*n"]
) -> Float[Array, "*n *c"]:
    """Bilinear lookup at continuous ``(row, col)``; columns wrap, rows clamp to the edge.

    ``image`` is ``(h, w)`` or ``(h, w, C)``; the result has the shape of ``row`` plus
    the channel axis. Pixel centres are at integer coordinates.
    """
    image = jnp.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"expected image of shape (h, w) or (h, w, C), got {image.shape}")
    v.check_float("image", image)
    h, w = image.shape[:2]
    row = jnp.clip(jnp.asarray(row, jnp.float32), 0.0, h - 1.0)
    col = jnp.asarray(col, jnp.float32)
    r0 = jnp.floor(row)
    c0 = jnp.floor(col)
    fr = row - r0
    fc = col - c0
    r0 = r0.astype(jnp.int32)
    r1 = jnp.minimum(r0 + 1, h - 1)
    c0i = jnp.mod(c0.astype(jnp.int32), w)
    c1i = jnp.mod(c0i + 1, w)
    if image.ndim == 3:
        fr, fc = fr[..., None], fc[..., None]
    top = image[r0, c0i] * (1 - fc) + image[r0, c1i] * fc
    bottom = image[r1, c0i] * (1 - fc) + image[r1, c1i] * fc
    return top * (1 - fr) + bottom * fr
