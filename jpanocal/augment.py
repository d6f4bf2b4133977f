"""The paper's panorama synthesis for augmentation, A(I, D̂) (Eq. 7).

A medium scene is rendered at a random pose with ``warp``; a large or small one (the
scene-scale trigger :func:`jpanocal.stretch.scene_scale`, shared with the stretch
loss) is stretched with ``stretch``. The photometric domain shifts of the supplement
live in :mod:`jpanocal.shifts`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v
from jpanocal import equirect, poses, stretch, warp
from jpanocal._signature import forwards_to

# The scene-scale trigger and its thresholds are defined once, in jpanocal.stretch
# (below both this module and jpanocal.losses); re-exported here as augment's API.
from jpanocal.stretch import HEIGHT_BAND, LOG_THRESHOLDS, MEAN_THRESHOLDS, scene_scale

__all__ = [
    "LOG_THRESHOLDS",
    "MEAN_THRESHOLDS",
    "SynthesisParams",
    "room_translation",
    "scene_scale",
    "stretch_range",
    "synthesis_params",
    "synthesize",
    "synthesize_with_depth",
]


def stretch_range(sigma: float, direction: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """``((lo, hi) for large scenes, (lo, hi) for small scenes)`` of the augmentation's k.

    ``direction="code"`` (parity): large → ``U[σ⁻³, σ⁻⁴]`` = [1.953, 2.441], small →
    ``U[σ⁴, σ³]`` = [0.4096, 0.512] for σ = 0.8 (the original makes a large scene
    larger still, "to aid stretch loss training"). ``direction="paper"`` (Sec. 3.2):
    large → ``U(σ², σ)`` = [0.64, 0.8], small → ``U(1/σ, 1/σ²)`` = [1.25, 1.5625].
    """
    if direction == "code":
        return (sigma**-3, sigma**-4), (sigma**4, sigma**3)
    if direction == "paper":
        return (sigma**2, sigma), (1 / sigma, sigma**-2)
    raise ValueError(f"expected direction 'code' or 'paper', got {direction!r}")


def room_translation(
    depth: Float[ArrayLike, "h w"],
    max_translation: tuple[float, float, float],
    fraction: float,
) -> Float[Array, "3"]:
    """The translation range per axis scaled to the room the prediction shows:
    ``min(max_translation, fraction · m)``, ``m`` the median horizontal distance
    ``D · cos(elevation)`` over the valid pixels (``max_translation`` where none is valid).

    Why (issue 40): the paper's ``t̃ ~ U[−0.5, 0.5]³`` m puts the synthetic camera outside
    a 0.8 m closet; a quarter of the median distance to the walls keeps it inside rooms of
    every size, and caps at the paper's range in ordinary ones.
    """
    v.check_depth("depth", depth)
    h, w = jnp.shape(depth)
    d, ok = equirect.valid_depth(jnp.asarray(depth, jnp.float32))
    e, _ = equirect.angles(h, w)
    horizontal = jnp.where(ok, d * jnp.cos(e)[:, None], jnp.nan)
    m = jnp.nanmedian(horizontal)
    cap = jnp.asarray(max_translation, jnp.float32)
    return jnp.where(jnp.any(ok), jnp.minimum(cap, fraction * m), cap)


class SynthesisParams(NamedTuple):
    """The random choices of one A(I, D̂): ``stretched`` (bool scalar, else warped),
    ``k`` (stretch factor, 1 for a warp), and the pose ``R (3, 3)``, ``t (3,)``."""

    stretched: Bool[Array, ""]
    k: Float[Array, ""]
    R: Float[Array, "3 3"]
    t: Float[Array, "3"]


def synthesis_params(
    key: jax.Array,
    depth: Float[ArrayLike, "h w"],
    *,
    sigma: float = 0.8,
    delta: tuple[float, float] = MEAN_THRESHOLDS,
    trigger: str = "log",
    thresholds: tuple[float, float] = LOG_THRESHOLDS,
    height_band: tuple[float, float] = HEIGHT_BAND,
    direction: str = "code",
    max_translation: tuple[float, float, float] = (0.5, 0.5, 0.5),
    room_fraction: float | None = None,
    yaw_range: tuple[float, float] = (0.0, 2 * math.pi),
    pitch_range: tuple[float, float] = (0.0, 0.0),
    roll_range: tuple[float, float] = (0.0, 0.0),
) -> SynthesisParams:
    """Draw the branch, k and pose that :func:`synthesize` uses with the same key.

    ``room_fraction`` (None: the paper's fixed range): the translation's range is
    :func:`room_translation` of ``depth`` (``AugConfig.translation="room"``)."""
    large, small = scene_scale(
        depth, trigger=trigger, thresholds=thresholds, delta=delta, height_band=height_band
    )
    (l_lo, l_hi), (s_lo, s_hi) = stretch_range(sigma, direction)
    k_pose, k_k = jax.random.split(key)
    if room_fraction is not None:
        max_translation = room_translation(depth, max_translation, room_fraction)
    R, t = poses.sample_pose(
        k_pose,
        max_translation=max_translation,
        yaw_range=yaw_range,
        pitch_range=pitch_range,
        roll_range=roll_range,
    )
    u = jax.random.uniform(k_k, (), jnp.float32)
    k = jnp.where(large, l_lo + u * (l_hi - l_lo), jnp.where(small, s_lo + u * (s_hi - s_lo), 1.0))
    return SynthesisParams(large | small, k.astype(jnp.float32), R, t)


@forwards_to(synthesis_params)
def synthesize(
    key: jax.Array,
    image: Float[ArrayLike, "h w c"],
    depth: Float[ArrayLike, "h w"],
    *,
    mode: str = "soft",
    hole_fill: int = 0,
    **draw,
) -> Float[Array, "h w c"]:
    """The paper's augmentation A(I, D̂) (Eq. 7): one new panorama ``(h, w, C)``.

    A medium scene (:func:`scene_scale` says neither large nor small) is rendered at
    a random pose ``W(I, D̂; R, t)`` (``warp`` in ``mode``, holes black); a large or
    small one is stretched, ``S_img^k(I)`` with k from :func:`stretch_range`.
    Pose ranges default to the paper's: yaw U[0, 2π), ``t ∈ [−0.5, 0.5]³`` m. The
    keyword arguments besides ``mode`` are :func:`synthesis_params`'s (the draw).

    ``hole_fill``: rounds of :func:`jpanocal.warp.fill_holes` on a warped view (0, the
    original's: its holes stay black; ``AugConfig.hole_fill``).

    Both branches are computed and the result is selected with ``jnp.where``, so a
    ``jax.vmap`` over a batch whose images take different branches is exact (and a
    single call costs one warp plus one stretch). No gradient flows into ``depth``
    through the warp; the stretch is differentiable in ``image``.
    """
    h, w, _ = v.check_image("image", image)
    if v.check_depth("depth", depth) != (h, w):
        raise ValueError(f"expected depth of shape {(h, w)} to match image, got {jnp.shape(depth)}")
    p = synthesis_params(key, depth, **draw)
    warped = _filled(warp.warp(image, depth, p.R, p.t, mode=mode), hole_fill)
    stretched = stretch.stretch_image(image, p.k)
    return jnp.where(p.stretched, stretched, warped)


def _filled(res: warp.WarpResult, rounds: int):
    """A warped view's image, its holes filled by ``rounds`` of :func:`warp.fill_holes`."""
    return warp.fill_holes(res.image, res.mask, iterations=rounds) if rounds else res.image


@forwards_to(synthesis_params)
def synthesize_with_depth(
    key: jax.Array,
    image: Float[ArrayLike, "h w c"],
    depth: Float[ArrayLike, "h w"],
    *,
    hole_fill: int = 0,
    **draw,
) -> tuple[Float[Array, "h w c"], Float[Array, "h w"]]:
    """A(I, D) with the *true* depth ``D``: the new panorama and its depth, ``(h, w, C)``
    and ``(h, w)`` (0 where the view shows nothing), the supervised bound's pair.

    The same draw as :func:`synthesize` with the same key and ``depth`` (the branch, k and
    pose of :func:`synthesis_params`), but the geometry is ``depth``'s: a stretched view is
    ``(S_img^k(I), S_dpt^k(D))``, a warped one is the z-buffer splat of ``I`` and ``D``
    together (``warp(..., mode="zbuffer")``: one splat gives the image and the range from
    the new viewpoint, the nearest surface winning, holes 0), so every pixel's depth is the
    depth of the surface that pixel shows. Used by the ``gt`` method, whose target must
    be the depth of the image it sees (issue 39: with the original camera's depth as the
    target of a view rendered elsewhere, "supervision" trained on misaligned pairs).
    ``hole_fill`` fills the warped image's holes (:func:`synthesize`); their depth stays 0.
    """
    h, w, _ = v.check_image("image", image)
    if v.check_depth("depth", depth) != (h, w):
        raise ValueError(f"expected depth of shape {(h, w)} to match image, got {jnp.shape(depth)}")
    p = synthesis_params(key, depth, **draw)
    warped = warp.warp(image, depth, p.R, p.t, mode="zbuffer")
    stretched = stretch.stretch_image(image, p.k), stretch.stretch_depth(depth, p.k)
    pick = lambda a, b: jnp.where(p.stretched, a, b)
    return pick(stretched[0], _filled(warped, hole_fill)), pick(stretched[1], warped.depth)
