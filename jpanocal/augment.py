"""Panorama synthesis for augmentation, and the photometric domain shifts.

Two independent parts live here:

1. the paper's augmentation A(I, D̂) (Eq. 7), built on ``warp`` and ``stretch``;
2. the photometric domain shifts of the supplement (low light, white balance,
   gamma, speckle/Gaussian/salt-and-pepper noise), pure functions of an image and
   a key, applicable to synthetic and real panoramas alike.
"""

from __future__ import annotations

# ----------------------------------------------------------------------------
# Part 1: the paper's augmentation A(I, D̂)
# ----------------------------------------------------------------------------
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from jpanocal import _validate as v
from jpanocal import equirect, poses, stretch, warp

#: The original's bounds on ``mean(ln D̂)`` for small / large scenes (DESIGN.md §4).
LOG_THRESHOLDS = (0.1, 0.9)


def scene_scale(
    depth: Float[ArrayLike, "h w"],
    *,
    trigger: str = "log",
    thresholds: tuple[float, float] = LOG_THRESHOLDS,
    delta: tuple[float, float] = (1.0, 2.5),
) -> tuple[Bool[Array, ""], Bool[Array, ""]]:
    """Is the scene large, is it small? The trigger of Eq. 4 and Eq. 7.

    ``trigger="log"`` (parity, the code): ``m = mean(ln D̂)`` over valid pixels;
    large if ``m > thresholds[1]``, small if ``m < thresholds[0]`` (0.1 / 0.9, i.e.
    geometric-mean depth below 1.105 m or above 2.460 m).
    ``trigger="mean"`` (the paper's text): ``m = avg(D̂)``; large if ``m > delta[1]``,
    small if ``m < delta[0]``.

    Valid pixels have depth > 0 and finite (the original averages over the pixels
    whose *image* is not black; for a network prediction, which is positive, the two
    differ only at black pixels). A map without valid pixels is neither large nor
    small (a medium scene). Returns two bool scalars.
    """
    v.check_depth("depth", depth)
    d, mask = equirect.valid_depth(jnp.asarray(depth, jnp.float32))
    if trigger == "log":
        values, (lo, hi) = jnp.log(jnp.where(mask, d, 1.0)), thresholds
    elif trigger == "mean":
        values, (lo, hi) = d, delta
    else:
        raise ValueError(f"expected trigger 'log' or 'mean', got {trigger!r}")
    count = mask.sum()
    m = jnp.where(mask, values, 0.0).sum() / jnp.maximum(count, 1)
    some = count > 0
    return some & (m > hi), some & (m < lo)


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
    delta: tuple[float, float] = (1.0, 2.5),
    trigger: str = "log",
    thresholds: tuple[float, float] = LOG_THRESHOLDS,
    direction: str = "code",
    max_translation: tuple[float, float, float] = (0.5, 0.5, 0.5),
    yaw_range: tuple[float, float] = (0.0, 2 * math.pi),
    pitch_range: tuple[float, float] = (0.0, 0.0),
    roll_range: tuple[float, float] = (0.0, 0.0),
) -> SynthesisParams:
    """Draw the branch, k and pose that :func:`synthesize` uses with the same key."""
    large, small = scene_scale(depth, trigger=trigger, thresholds=thresholds, delta=delta)
    (l_lo, l_hi), (s_lo, s_hi) = stretch_range(sigma, direction)
    k_pose, k_k = jax.random.split(key)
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


def synthesize(
    key: jax.Array,
    image: Float[ArrayLike, "h w c"],
    depth: Float[ArrayLike, "h w"],
    *,
    sigma: float = 0.8,
    delta: tuple[float, float] = (1.0, 2.5),
    trigger: str = "log",
    thresholds: tuple[float, float] = LOG_THRESHOLDS,
    direction: str = "code",
    mode: str = "soft",
    max_translation: tuple[float, float, float] = (0.5, 0.5, 0.5),
    yaw_range: tuple[float, float] = (0.0, 2 * math.pi),
    pitch_range: tuple[float, float] = (0.0, 0.0),
    roll_range: tuple[float, float] = (0.0, 0.0),
) -> Float[Array, "h w c"]:
    """The paper's augmentation A(I, D̂) (Eq. 7): one new panorama ``(h, w, C)``.

    A medium scene (:func:`scene_scale` says neither large nor small) is rendered at
    a random pose ``W(I, D̂; R, t)`` (``warp`` in ``mode``, holes black); a large or
    small one is stretched, ``S_img^k(I)`` with k from :func:`stretch_range`.
    Pose ranges default to the paper's: yaw U[0, 2π), ``t ∈ [−0.5, 0.5]³`` m.

    Both branches are computed and the result is selected with ``jnp.where``, so a
    ``jax.vmap`` over a batch whose images take different branches is exact (and a
    single call costs one warp plus one stretch). No gradient flows into ``depth``
    through the warp; the stretch is differentiable in ``image``.
    """
    h, w, _ = v.check_image("image", image)
    if v.check_depth("depth", depth) != (h, w):
        raise ValueError(f"expected depth of shape {(h, w)} to match image, got {jnp.shape(depth)}")
    p = synthesis_params(
        key,
        depth,
        sigma=sigma,
        delta=delta,
        trigger=trigger,
        thresholds=thresholds,
        direction=direction,
        max_translation=max_translation,
        yaw_range=yaw_range,
        pitch_range=pitch_range,
        roll_range=roll_range,
    )
    warped = warp.warp(image, depth, p.R, p.t, mode=mode).image
    stretched = stretch.stretch_image(image, p.k)
    return jnp.where(p.stretched, stretched, warped)


# ----------------------------------------------------------------------------
# Part 2: photometric domain shifts
# ----------------------------------------------------------------------------
#
# Domain shifts of the supplement (Sec. "Domain Setup"), as pure functions of one image
# ``(h, w, 3)`` float in [0, 1] (and a key for the noises). They apply to synthetic and
# real panoramas alike; :func:`apply_shift` dispatches on a domain name of
# :data:`jpanocal.data.synthetic.DOMAINS` and is the identity for the geometric domains.
#
# The three noises follow ``skimage.util.random_noise`` (the original's library). With
# ``backend="skimage"`` (the reference, the default) they run in NumPy with an integer
# seed drawn from ``key``: reproducible, but not traceable under ``jit``/``vmap``. With
# ``backend="jax"`` they are the same formulas in ``jax.numpy`` and jittable (different
# random numbers, same distribution). The original draws fresh noise on every read.

PHOTOMETRIC_SHIFTS = ("low_light", "white_balance", "gamma", "speckle", "gaussian", "salt_pepper")

# Part 2 keeps its own (underscored) imports so that the two parts merge without clashes.
import jax as _jax  # noqa: E402
import jax.numpy as _jnp  # noqa: E402
import numpy as _np  # noqa: E402
from jaxtyping import Array as _Array  # noqa: E402
from jaxtyping import ArrayLike as _ArrayLike  # noqa: E402
from jaxtyping import Float as _Float  # noqa: E402

from jpanocal import _validate as _v  # noqa: E402

#: "We lower each pixel intensity by 25%" (supplement).
LOW_LIGHT_FACTOR = 0.75
#: Diagonal white-balance matrix diag(0.7, 0.9, 0.8) on RGB (supplement).
WHITE_BALANCE = (0.7, 0.9, 0.8)
#: "We set the image gamma to 1.5": the original computes ``(I / 255) ** 1.5`` (its
#: ``synthetic_mod_color``), i.e. ``skimage.exposure.adjust_gamma(I, 1.5)``, which
#: darkens mid-tones. We use that reading: ``gamma(I) = I ** 1.5``.
GAMMA = 1.5
SPECKLE_VAR = 0.06
GAUSSIAN_VAR = 0.005
SALT_PEPPER_AMOUNT = 0.005
_GEOMETRIC = ("source", "dataset", "large", "small", "rotation")


def _image(image) -> _Array:
    _v.check_image("image", image)
    if _np.shape(image)[-1] != 3:
        raise ValueError(f"expected image of shape (h, w, 3), got {_np.shape(image)}")
    return _jnp.asarray(image, _jnp.float32)


def low_light(image: _Float[_ArrayLike, "h w 3"]) -> _Float[_Array, "h w 3"]:
    """Intensity × 0.75. (The original floors uint8 values, ``img // c``; we stay in float.)"""
    return _image(image) * LOW_LIGHT_FACTOR


def white_balance(image: _Float[_ArrayLike, "h w 3"]) -> _Float[_Array, "h w 3"]:
    """``I @ diag(0.7, 0.9, 0.8)``: per-channel gains, clipped to [0, 1]."""
    gains = _jnp.asarray(WHITE_BALANCE, _jnp.float32).reshape(1, 1, 3)
    return _jnp.clip(_image(image) * gains, 0.0, 1.0)


def gamma(image: _Float[_ArrayLike, "h w 3"]) -> _Float[_Array, "h w 3"]:
    """``I ** 1.5`` on the image clipped to [0, 1] (a negative base would give NaN)."""
    return _jnp.clip(_image(image), 0.0, 1.0) ** GAMMA


def _seed(key) -> int:
    # An integer seed for NumPy's generator, drawn from the key: needs a concrete key.
    if not _v.is_concrete(key):
        raise ValueError(
            "the skimage noise backend needs a concrete key; use backend='jax' under jit"
        )
    return int(_jax.random.randint(key, (), 0, _np.iinfo(_np.int32).max))


def _check_backend(backend: str) -> None:
    if backend not in ("skimage", "jax"):
        raise ValueError(f"expected backend 'skimage' or 'jax', got {backend!r}")


def _skimage_noise(key, image, **kwargs) -> _Array:
    from skimage.util import random_noise

    seed = _seed(key)  # first: a traced key is the likelier mistake under jit
    if not _v.is_concrete(image):
        raise ValueError(
            "the skimage noise backend needs a concrete image; use backend='jax' under jit"
        )
    img = _np.asarray(_image(image), _np.float64)
    out = random_noise(img, rng=seed, clip=True, **kwargs)
    return _jnp.asarray(out, _jnp.float32)


def speckle(
    key: _jax.Array,
    image: _Float[_ArrayLike, "h w 3"],
    *,
    var: float = SPECKLE_VAR,
    backend: str = "skimage",
) -> _Float[_Array, "h w 3"]:
    """Multiplicative noise ``I + I·n``, ``n ~ N(0, var)`` per element, clipped to [0, 1]."""
    _check_backend(backend)
    if backend == "skimage":
        return _skimage_noise(key, image, mode="speckle", var=var)
    img = _jnp.clip(_image(image), 0.0, 1.0)
    n = _jax.random.normal(key, img.shape, _jnp.float32) * _jnp.sqrt(var)
    return _jnp.clip(img + img * n, 0.0, 1.0)


def gaussian(
    key: _jax.Array,
    image: _Float[_ArrayLike, "h w 3"],
    *,
    var: float = GAUSSIAN_VAR,
    backend: str = "skimage",
) -> _Float[_Array, "h w 3"]:
    """Additive noise ``I + n``, ``n ~ N(0, var)`` per element, clipped to [0, 1]."""
    _check_backend(backend)
    if backend == "skimage":
        return _skimage_noise(key, image, mode="gaussian", var=var)
    img = _jnp.clip(_image(image), 0.0, 1.0)
    n = _jax.random.normal(key, img.shape, _jnp.float32) * _jnp.sqrt(var)
    return _jnp.clip(img + n, 0.0, 1.0)


def salt_pepper(
    key: _jax.Array,
    image: _Float[_ArrayLike, "h w 3"],
    *,
    amount: float = SALT_PEPPER_AMOUNT,
    backend: str = "skimage",
) -> _Float[_Array, "h w 3"]:
    """A fraction ``amount`` of the elements set to 0 or 1 (half each), as skimage's ``s&p``."""
    _check_backend(backend)
    if backend == "skimage":
        return _skimage_noise(key, image, mode="s&p", amount=amount)
    img = _jnp.clip(_image(image), 0.0, 1.0)
    k_hit, k_salt = _jax.random.split(key)
    hit = _jax.random.uniform(k_hit, img.shape) < amount
    salt = _jax.random.uniform(k_salt, img.shape) < 0.5
    return _jnp.where(hit, salt.astype(_jnp.float32), img)


def apply_shift(
    key: _jax.Array, image: _Float[_ArrayLike, "h w 3"], domain: str, *, backend: str = "skimage"
) -> _Float[_Array, "h w 3"]:
    """The photometric shift of ``domain`` applied to ``image``; identity for geometric domains.

    Geometric domains (``source``, ``dataset``, ``large``, ``small``, ``rotation``) change
    what is rendered, not the pixels, so they return the image unchanged.
    """
    if domain in _GEOMETRIC:
        return _image(image)
    if domain == "low_light":
        return low_light(image)
    if domain == "white_balance":
        return white_balance(image)
    if domain == "gamma":
        return gamma(image)
    noise = {"speckle": speckle, "gaussian": gaussian, "salt_pepper": salt_pepper}.get(domain)
    if noise is None:
        raise ValueError(f"expected domain in {_GEOMETRIC + PHOTOMETRIC_SHIFTS}, got {domain!r}")
    return noise(key, image, backend=backend)
