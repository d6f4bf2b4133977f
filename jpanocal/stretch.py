"""Panorama stretching: the paper's S_img^k and S_dpt^k (Eq. 2–3).

Stretching a scene by ``k`` along x and y (z unchanged) moves a point at colatitude
θ (angle from the zenith +Z) and range ρ to

    tan θ' = k tan θ,        ρ' = ρ · sqrt(k² sin²θ + cos²θ).

So the stretched panorama at output colatitude θ' shows the input at

    θ = atan2(sin θ' / k, cos θ')          (the branch past the horizon is handled by atan2)

in the same column (azimuth is unchanged), and its range is

    ρ' = ρ(θ) · sqrt(k² sin²θ + cos²θ) = ρ(θ) / sqrt(sin²θ' / k² + cos²θ').

Both forms of the range factor are the same number; we evaluate the second one on
the output grid. With exact pixel-centre angles this gives the key property
(DESIGN.md §4): ``backproject(stretch_depth(D, k))`` is the point cloud of ``D``
with x and y scaled by ``k``, resampled onto the panorama grid.

The operation is a per-column vertical resample: output row ``r`` reads the input at
the continuous row of colatitude θ(θ'_r), bilinearly (the column coordinate is an
integer, so the horizontal weight is exactly 0 and the column wrap of
:func:`jpanocal.equirect.sample` never engages). Rows clamp to the edge: the zenith
row is never blended with the nadir row.

``parity=True`` reproduces the PyTorch original (HorizonNet's ``pano_stretch`` with
SciPy's legacy ``mode='wrap'``):

* rows wrap with SciPy's legacy period ``h − 1``, so for ``k > 1`` the outermost
  rows blend in the opposite pole (about half a row at each end);
* the depth factor uses end-point angles ``θ'_r = π r / (h − 1)`` instead of pixel
  centres (about 1e-3 relative error in the range).

Invalid depth (0, negative, NaN, ±Inf) is never blended into valid depth: the depth
map is resampled with weights renormalised over the valid neighbours, and an output
pixel is valid (non-zero) only when valid neighbours carry more than half of its
interpolation weight. Its value is then the renormalised interpolation of the valid ones.

:func:`scene_scale` is the trigger that decides whether a scene is stretched at all
(large or small, Eq. 4 and Eq. 7), with its thresholds :data:`LOG_THRESHOLDS` and
:data:`MEAN_THRESHOLDS`. It is defined here, once, because both the stretch loss
(:func:`jpanocal.losses.stretch_factors`) and the augmentation
(:func:`jpanocal.augment.synthesize`) use it, and this module sits below both.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v
from jpanocal import equirect

__all__ = [
    "FLOOR_ELEVATION",
    "HEIGHT_BAND",
    "LOG_THRESHOLDS",
    "MEAN_THRESHOLDS",
    "TRIGGERS",
    "camera_height",
    "range_factor",
    "scene_scale",
    "source_rows",
    "stretch_depth",
    "stretch_image",
]

#: The original's bounds on ``mean(ln D̂)`` for small / large scenes (DESIGN.md §4):
#: geometric-mean depth below e^0.1 ≈ 1.105 m or above e^0.9 ≈ 2.460 m.
LOG_THRESHOLDS: tuple[float, float] = (0.1, 0.9)
#: The paper's bounds δ on ``mean(D̂)`` (m) for small / large scenes, ``trigger="mean"``.
MEAN_THRESHOLDS: tuple[float, float] = (1.0, 2.5)
#: Degrees below the horizon from which a level camera sees the floor in most rooms.
FLOOR_ELEVATION: float = 50.0
#: ``trigger="floor"``'s default band (m) of the predicted camera height: the synthetic
#: source world's cameras (1.0–1.7 m). A model's own band (the 5th/95th percentiles of its
#: predictions on source panoramas) is in its meta (``calibrate.HEIGHT_BAND_KEY``).
HEIGHT_BAND: tuple[float, float] = (1.0, 1.7)
#: The scene-scale triggers of :func:`scene_scale`.
TRIGGERS = ("log", "mean", "floor")


def _check_k(k) -> jnp.ndarray:
    if jnp.ndim(k) != 0:
        raise ValueError(f"expected k to be a scalar, got shape {jnp.shape(k)}")
    # Concrete k is checked eagerly; a traced k (random k inside jit) cannot be.
    v.check_positive("k", k)
    return jnp.asarray(k, jnp.float32)


def _output_colatitude(h: int) -> jnp.ndarray:
    e, _ = equirect.pixel_to_angles(jnp.arange(h, dtype=jnp.float32), 0.0, h, 1)
    return jnp.pi / 2 - e


def source_rows(h: int, k: Float[ArrayLike, ""], *, parity: bool = False) -> Float[Array, " h"]:
    """Continuous input row read by each output row of a ``k``-stretch, ``(h,)``.

    Rows use the frame's pixel-centre convention (row ``r`` at colatitude
    ``π (r + 0.5) / h``). The result lies in ``(−0.5, h − 0.5)``; with ``parity``
    it is wrapped into ``[0, h − 1)`` as SciPy's legacy ``mode='wrap'`` does.
    """
    v.check_size(h, 1)
    k = _check_k(k)
    colat_out = _output_colatitude(h)
    colat_in = jnp.arctan2(jnp.sin(colat_out) / k, jnp.cos(colat_out))
    row, _ = equirect.angles_to_pixel(jnp.pi / 2 - colat_in, 0.0, h, 1)
    if parity and h > 1:
        row = jnp.mod(row, h - 1.0)
    return row


def range_factor(h: int, k: Float[ArrayLike, ""], *, parity: bool = False) -> Float[Array, " h"]:
    """Per-row factor ``ρ'/ρ = 1 / sqrt(sin²θ'/k² + cos²θ')`` of a ``k``-stretch, ``(h,)``.

    θ' is the output row's colatitude: the pixel centre ``π (r + 0.5) / h``, or with
    ``parity`` the original's end-point angle ``π r / (h − 1)``.
    """
    v.check_size(h, 1)
    k = _check_k(k)
    if parity and h > 1:
        colat = jnp.pi * jnp.arange(h, dtype=jnp.float32) / (h - 1)
    else:
        colat = _output_colatitude(h)
    s, c = jnp.sin(colat), jnp.cos(colat)
    # Always ≥ min(1, 1/k²) > 0: no guard needed, gradients stay finite at the poles.
    return 1.0 / jnp.sqrt(s * s / (k * k) + c * c)


def _lerp_rows(x: jnp.ndarray, row: jnp.ndarray) -> jnp.ndarray:
    """Bilinear sampling of ``x (h, w, ...)`` at rows ``row (h,)`` and integer columns.

    Identical to ``equirect.sample(x, row[:, None], arange(w)[None, :])`` (whose
    horizontal weight is then 0) but gathers whole rows, which is several times faster.
    """
    h = x.shape[0]
    row = jnp.clip(row, 0.0, h - 1.0)
    r0f = jnp.floor(row)
    f = (row - r0f).reshape((h,) + (1,) * (x.ndim - 1))
    r0 = r0f.astype(jnp.int32)
    r1 = jnp.minimum(r0 + 1, h - 1)
    return x[r0] * (1.0 - f) + x[r1] * f


def stretch_image(
    image: Float[ArrayLike, "h w c"], k: Float[ArrayLike, ""], *, parity: bool = False
) -> Float[Array, "h w c"]:
    """S_img^k (Eq. 2): the panorama of the scene stretched by ``k`` along x and y.

    Args:
      image: ``(h, w, C)`` float, any channels (RGB in [0, 1] for the network).
      k: positive scalar stretch factor; may be traced (drawn at random inside jit).
      parity: reproduce the original's legacy row wrap (see the module docstring).

    Returns:
      ``(h, w, C)`` float32, bilinear per-column vertical resample of ``image``.
    """
    h, _, _ = v.check_image("image", image)
    img = jnp.asarray(image, jnp.float32)
    return _lerp_rows(img, source_rows(h, k, parity=parity))


def stretch_depth(
    depth: Float[ArrayLike, "h w"], k: Float[ArrayLike, ""], *, parity: bool = False
) -> Float[Array, "h w"]:
    """S_dpt^k (Eq. 3): the range map of the scene stretched by ``k`` along x and y.

    ``out[r] = D(θ(θ'_r)) / sqrt(sin²θ'_r / k² + cos²θ'_r)`` (module docstring), so
    that ``backproject(out)`` is ``backproject(depth)`` with x, y scaled by ``k``.
    The paper's un-stretch ``S_dpt^{1/k}`` is ``stretch_depth(D, 1 / k)``.

    Args:
      depth: ``(h, w)`` metres, Euclidean ray length; ≤ 0 / NaN / Inf are invalid.
      k: positive scalar stretch factor; may be traced.
      parity: the original's legacy row wrap and end-point angles in the factor.

    Returns:
      ``(h, w)`` float32 range in metres; 0 where the output is invalid.
    """
    h, _ = v.check_depth("depth", depth)
    d, mask = equirect.valid_depth(jnp.asarray(depth, jnp.float32))
    rows = source_rows(h, k, parity=parity)
    num = _lerp_rows(d, rows)
    den = _lerp_rows(mask.astype(jnp.float32), rows)
    ok = den > 0.5
    value = num / jnp.where(ok, den, 1.0)
    return jnp.where(ok, value * range_factor(h, k, parity=parity)[:, None], 0.0)


def camera_height(
    depth: Float[ArrayLike, "h w"], *, elevation: float = FLOOR_ELEVATION
) -> tuple[Float[Array, ""], Bool[Array, ""]]:
    """The camera's height above the floor that ``depth`` implies, and whether it has one.

    The median of ``D · sin(−e)`` (a point's drop below the camera) over the valid
    pixels seen more than ``elevation`` degrees below the horizon, where a level camera
    sees its floor in most rooms. It scales with the depth: a prediction ``k`` times too
    near puts the camera ``k`` times too low. No valid pixel there: ``(0, False)``.
    """
    v.check_depth("depth", depth)
    h, w = jnp.shape(depth)
    e, _ = equirect.angles(h, w)
    d, mask = equirect.valid_depth(jnp.asarray(depth, jnp.float32))
    sel = mask & (e < -jnp.deg2rad(elevation))[:, None]
    drop = jnp.where(sel, d * -jnp.sin(e)[:, None], jnp.nan)
    some = jnp.any(sel)
    return jnp.where(some, jnp.nanmedian(drop), 0.0), some


def scene_scale(
    depth: Float[ArrayLike, "h w"],
    *,
    trigger: str = "log",
    thresholds: tuple[float, float] = LOG_THRESHOLDS,
    delta: tuple[float, float] = MEAN_THRESHOLDS,
    height_band: tuple[float, float] = HEIGHT_BAND,
) -> tuple[Bool[Array, ""], Bool[Array, ""]]:
    """Is the scene large, is it small? The trigger of Eq. 4 (stretch loss) and Eq. 7.

    ``trigger="log"`` (parity, the code): ``m = mean(ln D̂)`` over valid pixels;
    large if ``m > thresholds[1]``, small if ``m < thresholds[0]`` (0.1 / 0.9, i.e.
    geometric-mean depth below 1.105 m or above 2.460 m).
    ``trigger="mean"`` (the paper's text): ``m = avg(D̂)``; large if ``m > delta[1]``,
    small if ``m < delta[0]``.
    ``trigger="floor"`` (jpanocal, issue 14): the camera height the prediction implies
    (:func:`camera_height`) first, since cameras stand at about the same height in rooms
    of every size: large (the prediction too near) if it lies below ``height_band[0]``,
    small if above ``height_band[1]``; inside the band (or with no floor in view) the
    ``"log"`` rule with ``thresholds`` decides. A low camera (a robot's) reads as
    "large" unless ``height_band`` is its own.

    Valid pixels have depth > 0 and finite (the original averages over the pixels
    whose *image* is not black; for a network prediction, which is positive, the two
    differ only at black pixels). A map without valid pixels is neither large nor
    small (a medium scene). Returns two bool scalars; no gradient is meaningful here
    (callers that trace a gradient stop it on ``depth``).
    """
    v.check_depth("depth", depth)
    if trigger not in TRIGGERS:
        raise ValueError(f"expected trigger in {TRIGGERS}, got {trigger!r}")
    d, mask = equirect.valid_depth(jnp.asarray(depth, jnp.float32))
    if trigger == "mean":
        values, (lo, hi) = d, delta
    else:
        values, (lo, hi) = jnp.log(jnp.where(mask, d, 1.0)), thresholds
    count = jnp.sum(mask)
    m = jnp.sum(jnp.where(mask, values, 0.0)) / jnp.maximum(count, 1).astype(jnp.float32)
    some = count > 0
    large, small = some & (m > hi), some & (m < lo)
    if trigger == "floor":
        cam, seen = camera_height(d)
        low, high = seen & (cam < height_band[0]), seen & (cam > height_band[1])
        in_band = ~(low | high)
        large, small = low | (in_band & large), high | (in_band & small)
    return large, small
