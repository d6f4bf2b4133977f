"""Photometric domain shifts of the supplement (Sec. "Domain Setup").

Pure functions of one image ``(h, w, 3)`` float in [0, 1] (and a key for the noises):
low light, white balance, gamma, and speckle / Gaussian / salt-and-pepper noise. They
apply to synthetic and real panoramas alike; :func:`apply_shift` dispatches on a domain
name of :data:`jpanocal.data.synthetic.DOMAINS` and is the identity for the geometric
domains.

The three noises follow ``skimage.util.random_noise`` (the original's library). With
``backend="skimage"`` (the reference, the default) they run in NumPy with an integer
seed drawn from ``key``: reproducible, but not traceable under ``jit``/``vmap``. With
``backend="jax"`` they are the same formulas in ``jax.numpy`` and jittable (different
random numbers, same distribution). The original draws fresh noise on every read.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from jpanocal import _validate as v

__all__ = [
    "GAMMA",
    "GAUSSIAN_VAR",
    "LOW_LIGHT_FACTOR",
    "PHOTOMETRIC_SHIFTS",
    "SALT_PEPPER_AMOUNT",
    "SPECKLE_VAR",
    "WHITE_BALANCE",
    "apply_shift",
    "gamma",
    "gaussian",
    "low_light",
    "salt_pepper",
    "speckle",
    "white_balance",
]

PHOTOMETRIC_SHIFTS = ("low_light", "white_balance", "gamma", "speckle", "gaussian", "salt_pepper")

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
_GEOMETRIC = ("source", "dataset", "large", "small", "rotation", "low_camera")


def _image(image) -> Array:
    v.check_image("image", image)
    if np.shape(image)[-1] != 3:
        raise ValueError(f"expected image of shape (h, w, 3), got {np.shape(image)}")
    return jnp.asarray(image, jnp.float32)


def low_light(image: Float[ArrayLike, "h w 3"]) -> Float[Array, "h w 3"]:
    """Intensity × 0.75. (The original floors uint8 values, ``img // c``; we stay in float.)"""
    return _image(image) * LOW_LIGHT_FACTOR


def white_balance(image: Float[ArrayLike, "h w 3"]) -> Float[Array, "h w 3"]:
    """``I @ diag(0.7, 0.9, 0.8)``: per-channel gains, clipped to [0, 1]."""
    gains = jnp.asarray(WHITE_BALANCE, jnp.float32).reshape(1, 1, 3)
    return jnp.clip(_image(image) * gains, 0.0, 1.0)


def gamma(image: Float[ArrayLike, "h w 3"]) -> Float[Array, "h w 3"]:
    """``I ** 1.5`` on the image clipped to [0, 1] (a negative base would give NaN)."""
    return jnp.clip(_image(image), 0.0, 1.0) ** GAMMA


def _seed(key) -> int:
    # An integer seed for NumPy's generator, drawn from the key: needs a concrete key.
    if not v.is_concrete(key):
        raise ValueError(
            "the skimage noise backend needs a concrete key; use backend='jax' under jit"
        )
    return int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max))


def _check_backend(backend: str) -> None:
    if backend not in ("skimage", "jax"):
        raise ValueError(f"expected backend 'skimage' or 'jax', got {backend!r}")


def _skimage_noise(key, image, **kwargs) -> Array:
    from skimage.util import random_noise

    seed = _seed(key)  # first: a traced key is the likelier mistake under jit
    if not v.is_concrete(image):
        raise ValueError(
            "the skimage noise backend needs a concrete image; use backend='jax' under jit"
        )
    img = np.asarray(_image(image), np.float64)
    out = random_noise(img, rng=seed, clip=True, **kwargs)
    return jnp.asarray(out, jnp.float32)


def _normal(key, img, var) -> Array:
    return jax.random.normal(key, img.shape, jnp.float32) * jnp.sqrt(var)


def _jax_salt_pepper(key, img, amount) -> Array:
    k_hit, k_salt = jax.random.split(key)
    hit = jax.random.uniform(k_hit, img.shape) < amount
    salt = jax.random.uniform(k_salt, img.shape) < 0.5
    return jnp.where(hit, salt.astype(jnp.float32), img)


# skimage's ``random_noise`` modes in jax.numpy: ``(key, image clipped to [0, 1], param)``.
_JAX_NOISE = {
    "speckle": lambda key, img, var: jnp.clip(img + img * _normal(key, img, var), 0.0, 1.0),
    "gaussian": lambda key, img, var: jnp.clip(img + _normal(key, img, var), 0.0, 1.0),
    "s&p": _jax_salt_pepper,
}


def _noise(key, image, mode: str, backend: str, **params) -> Array:
    """The noise ``mode`` with ``params`` (``var`` or ``amount``) on ``backend``."""
    _check_backend(backend)
    if backend == "skimage":
        return _skimage_noise(key, image, mode=mode, **params)
    return _JAX_NOISE[mode](key, jnp.clip(_image(image), 0.0, 1.0), **params)


def speckle(
    key: jax.Array,
    image: Float[ArrayLike, "h w 3"],
    *,
    var: float = SPECKLE_VAR,
    backend: str = "skimage",
) -> Float[Array, "h w 3"]:
    """Multiplicative noise ``I + I·n``, ``n ~ N(0, var)`` per element, clipped to [0, 1]."""
    return _noise(key, image, "speckle", backend, var=var)


def gaussian(
    key: jax.Array,
    image: Float[ArrayLike, "h w 3"],
    *,
    var: float = GAUSSIAN_VAR,
    backend: str = "skimage",
) -> Float[Array, "h w 3"]:
    """Additive noise ``I + n``, ``n ~ N(0, var)`` per element, clipped to [0, 1]."""
    return _noise(key, image, "gaussian", backend, var=var)


def salt_pepper(
    key: jax.Array,
    image: Float[ArrayLike, "h w 3"],
    *,
    amount: float = SALT_PEPPER_AMOUNT,
    backend: str = "skimage",
) -> Float[Array, "h w 3"]:
    """A fraction ``amount`` of the elements set to 0 or 1 (half each), as skimage's ``s&p``."""
    return _noise(key, image, "s&p", backend, amount=amount)


def apply_shift(
    key: jax.Array, image: Float[ArrayLike, "h w 3"], domain: str, *, backend: str = "skimage"
) -> Float[Array, "h w 3"]:
    """The photometric shift of ``domain`` applied to ``image``; identity for geometric domains.

    Geometric domains (``source``, ``dataset``, ``large``, ``small``, ``rotation``,
    ``low_camera``) change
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
