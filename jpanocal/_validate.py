"""Input checks shared by the library's pure functions.

Every check runs at trace time on static shapes and dtypes, so it costs nothing
under ``jit``. Messages name the argument, what was expected and what arrived:
``expected depth of shape (h, w), got (1, 256, 512)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _shape(x) -> tuple[int, ...]:
    return tuple(np.shape(x))


def check_float(name: str, x) -> None:
    dtype = jnp.result_type(x)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"expected {name} to have a floating dtype, got {dtype}")


def check_rank(name: str, x, rank: int, layout: str) -> None:
    if np.ndim(x) != rank:
        raise ValueError(f"expected {name} of shape {layout}, got {_shape(x)}")


def check_depth(name: str, depth) -> tuple[int, int]:
    """A depth map ``(h, w)`` with a float dtype and non-empty sides."""
    check_rank(name, depth, 2, "(h, w)")
    check_float(name, depth)
    h, w = _shape(depth)
    if h == 0 or w == 0:
        raise ValueError(f"expected {name} with h > 0 and w > 0, got {(h, w)}")
    return h, w


def check_image(name: str, image) -> tuple[int, int, int]:
    """An image ``(h, w, C)`` with a float dtype and non-empty sides."""
    check_rank(name, image, 3, "(h, w, C)")
    check_float(name, image)
    h, w, c = _shape(image)
    if h == 0 or w == 0:
        raise ValueError(f"expected {name} with h > 0 and w > 0, got {(h, w, c)}")
    return h, w, c


def check_size(h, w) -> None:
    for name, v in (("h", h), ("w", w)):
        if not isinstance(v, int | np.integer) or v <= 0:
            raise ValueError(f"expected {name} to be a positive int, got {v!r}")


def check_last_dim(name: str, x, size: int, layout: str) -> None:
    if np.ndim(x) < 1 or _shape(x)[-1] != size:
        raise ValueError(f"expected {name} of shape {layout}, got {_shape(x)}")


def is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_finite(name: str, x) -> None:
    """Raise if ``x`` is concrete and holds NaN or Inf; traced values pass through."""
    if is_concrete(x) and not np.all(np.isfinite(np.asarray(x, dtype=np.float64))):
        raise ValueError(f"expected {name} to be finite, got {np.asarray(x)!r}")


def check_positive(name: str, x) -> None:
    check_finite(name, x)
    if is_concrete(x) and not np.all(np.asarray(x) > 0):
        raise ValueError(f"expected {name} > 0, got {np.asarray(x)!r}")


def check_rotation(name: str, R) -> None:
    if _shape(R) != (3, 3):
        raise ValueError(f"expected {name} of shape (3, 3), got {_shape(R)}")
    check_float(name, R)
    check_finite(name, R)


def check_translation(name: str, t) -> None:
    if _shape(t) != (3,):
        raise ValueError(f"expected {name} of shape (3,), got {_shape(t)}")
    check_float(name, t)
    check_finite(name, t)


__all__ = [
    "check_depth",
    "check_finite",
    "check_float",
    "check_image",
    "check_last_dim",
    "check_positive",
    "check_rank",
    "check_rotation",
    "check_size",
    "check_translation",
    "is_concrete",
]
