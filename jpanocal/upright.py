"""Levelling a tilted panorama: the gravity direction from a predicted depth map, and the
rotation that brings the panorama upright (issue 14; the ``rotation`` domain).

Why. A panorama rotates exactly: any camera rotation ``R`` is a resampling of the sphere,
with no missing pixels, and the depth along a ray does not change. A network trained on
upright cameras (every indoor panorama dataset is gravity-aligned) mistakes a tilted
floor for a slope, and its error on the ``rotation`` domain (pitch and roll up to 22.5°)
is 2.5 times the source's. Predicting on the levelled panorama and rotating the depth
back removes most of it (BENCHMARKS.md, "Levelling tilted cameras"): the paper's losses
cannot, since a tilt is not a scale.

How. The up direction is the mean normal of the surfaces that face it: the floor and the
ceiling. :func:`up_direction` finds them in the predicted depth's normals
(``normals.grid_normals``), in cones of shrinking width around the current estimate.
Under a tilt the network bends the floor towards the camera's own horizontal, so one
estimate under-corrects; :func:`level` therefore predicts again on the levelled
panorama and composes the corrections (a fixed-point iteration). It fires only when the
total correction exceeds a threshold: a rotation, even a correct one, resamples the
image and the depth, which costs accuracy on an upright camera. On noisy cameras the
normals are noisy too, and the estimate can converge on a tilt that is not there; a
second estimate on the panorama turned half a turn (an exact column roll) must agree
with the first. Images are levelled with nearest-neighbour sampling
(:func:`level_image`), which keeps their noise as it is: a bilinear resampling lowers
its spread by up to half, and the network's BatchNorm statistics re-estimated for that
noise no longer fit.

Frame (``equirect``): Z is up. ``rotate_panorama(x, R)`` is the panorama of a camera
rotated by ``R`` relative to ``x``'s: ``out(d) = x(Rᵀ d)``. With ``R = level(...)[0]``,
``R @ up = z``, so the output is upright; ``rotate_panorama(depth', R.T)`` brings a depth
predicted on it back to the input's frame.

Library functions take one panorama; the iteration is host code (the cone selection is
data-dependent), called once per image.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jpanocal import equirect, normals

__all__ = [
    "UPRIGHT_AGREE",
    "UPRIGHT_CONVERGED",
    "UPRIGHT_ITERATIONS",
    "UPRIGHT_THRESHOLD",
    "level",
    "level_image",
    "rotate_panorama",
    "rotation_to_up",
    "tilt_degrees",
    "up_direction",
]

#: Corrections :func:`level` composes (one prediction each, and one more on the levelled
#: panorama to check that the estimate converged).
UPRIGHT_ITERATIONS = 5
#: :func:`level` rotates an image only if its estimated tilt exceeds this (degrees) and
#: the estimate converged. On upright cameras of the synthetic world the estimate reads
#: 0.2–10° (``low_camera`` up to 19° in the rare worst case); on the ``rotation``
#: domain's 5–30° tilts it recovers all but 7° on average (experiments/upright.py).
UPRIGHT_THRESHOLD = 12.0
#: The estimate has converged when the levelled panorama asks for a correction below
#: this (degrees).
#: A network outside the sizes it was trained at reads noise as tilt, round after round.
UPRIGHT_CONVERGED = 3.0
#: :func:`level` rotates an image only if a second estimate, made on the panorama turned
#: half a turn about the vertical, converged too and its up direction lies within this
#: of the first's (degrees). On world seed 20 000 (experiments/upright.py) the 13 tilted
#: ``rotation`` cameras the estimate levels agree to 0.2–8.9° (median 1.3°); of the
#: untilted cameras whose estimate converged above the threshold, one ``low_camera``
#: image disagreed by 14.9° (another agreed, 3.7°), and with bilinear sampling the noisy
#: cameras' misfires disagreed by up to 17° or did not converge (residual 3.4–3.9°).
UPRIGHT_AGREE = 10.0
#: Half-angles (degrees) of the cones around the current up estimate whose normals count.
CONES = (35.0, 20.0, 10.0)
#: Fewer normals than this in a cone: keep the estimate of the wider cone.
MIN_NORMALS = 50


@functools.lru_cache(maxsize=1)
def _kernels() -> tuple[Callable, Callable]:
    """The levelling's two kernels, jitted on first use (nothing is jitted at import) and
    compiled once per size (``jax.jit`` caches by shape): the normals of a depth map and
    the source pixels of a panorama's rays. The levelling is host code that calls them
    once per round; they replace a few hundred op-by-op dispatches a round (BENCHMARKS.md,
    "The levelling's normals and source pixels compiled": 1.21–1.24×). The same functions
    as ``equirect``'s and ``normals``', not a second version."""
    return (
        jax.jit(lambda depth: normals.grid_normals(equirect.backproject(depth))),
        jax.jit(lambda points: equirect.project(points, points.shape[0], points.shape[1])[:2]),
    )


def _normals(depth):
    """``normals.grid_normals(equirect.backproject(depth))``, compiled."""
    return _kernels()[0](depth)


def _pixels(points):
    """``equirect.project(points, h, w)[:2]`` of rays ``(h, w, 3)``, compiled."""
    return _kernels()[1](points)


@functools.lru_cache(maxsize=8)
def _rays(h: int, w: int) -> np.ndarray:
    """``equirect.ray_directions(h, w)`` in float64, made once per size (read-only)."""
    rays = np.asarray(equirect.ray_directions(h, w), np.float64)
    rays.setflags(write=False)
    return rays


def rotate_panorama(image, R, *, interpolation: str = "bilinear") -> np.ndarray:
    """The panorama ``image`` (``(h, w)`` or ``(h, w, C)``) as seen by a camera rotated by
    ``R`` (3 × 3, orthonormal): ``out(d) = image(Rᵀ d)`` for every output ray ``d``.
    ``interpolation``: ``"bilinear"`` (``equirect.sample``: columns wrap, rows clamp) or
    ``"nearest"`` (each output pixel a copy of the input pixel nearest ``Rᵀ d``). Depth is
    a ray length and does not change under a rotation, so a depth map rotates like an
    image. :func:`level_image` is how a camera's image is levelled (nearest)."""
    x = np.asarray(image)
    if x.ndim not in (2, 3):
        raise ValueError(f"expected a panorama (h, w) or (h, w, C), got shape {x.shape}")
    if interpolation not in ("bilinear", "nearest"):
        raise ValueError(f"expected interpolation 'bilinear' or 'nearest', got {interpolation!r}")
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise ValueError(f"expected a 3 × 3 rotation, got shape {R.shape} or not orthonormal")
    if not np.isfinite(x).all():
        raise ValueError("expected a finite panorama, got NaN or inf values")
    h, w = x.shape[:2]
    src = _rays(h, w) @ R  # rows: (Rᵀ d)ᵀ
    row, col = _pixels(jnp.asarray(src, jnp.float32))
    if interpolation == "nearest":
        r = np.clip(np.rint(np.asarray(row)), 0, h - 1).astype(np.intp)
        c = np.mod(np.rint(np.asarray(col)).astype(np.intp), w)
        return np.asarray(x, np.float32)[r, c]
    return np.asarray(equirect.sample(jnp.asarray(x, jnp.float32), row, col))


def level_image(image, R) -> np.ndarray:
    """A camera's image ``(h, w, C)`` levelled by ``R``: :func:`rotate_panorama` with
    nearest-neighbour sampling, so that every pixel keeps its own value and its noise.

    Why not bilinear: an interpolated pixel averages up to four, which lowers the
    variance of independent pixel noise by up to 4× and smears salt-and-pepper impulses.
    A network whose shallow BatchNorm statistics were re-estimated for a noisy camera (the
    noise gate, ``calibrate/shallow_bn``) then sees an image cleaner than its statistics,
    and its prediction degrades, whatever the rotation: levelling each untilted
    ``gaussian`` camera by its own estimate raised their mean MAE by 40 % with bilinear
    sampling (8 of 18 by more than half) and by 8 % with nearest, and with nearest the
    noisy misfires stopped (BENCHMARKS.md, "Levelling noisy cameras"). Depth maps, which
    have no such statistics, are rotated back bilinearly."""
    return rotate_panorama(image, R, interpolation="nearest")


def up_direction(depth, *, prior=(0.0, 0.0, 1.0), cones=CONES) -> np.ndarray:
    """The up direction (unit, in ``depth``'s camera frame) of one depth map ``(h, w)``:
    the mean of the normals within each cone around the current estimate (starting at
    ``prior``), each flipped to the estimate's side. These are the floor's and the
    ceiling's; the walls' normals are perpendicular to up and fall outside every cone."""
    d = np.asarray(depth, np.float32)
    if d.ndim != 2:
        raise ValueError(f"expected one depth map (h, w), got shape {d.shape}")
    if not np.isfinite(d).all():
        raise ValueError("expected a finite depth map, got NaN or inf values")
    n = np.asarray(_normals(jnp.asarray(d))).reshape(-1, 3)
    n = n[np.linalg.norm(n, axis=1) > 0.5]  # invalid pixels have no normal
    g = np.asarray(prior, np.float64)
    g = g / np.linalg.norm(g)
    for half in cones:
        s = n @ g
        sel = np.abs(s) > math.cos(math.radians(half))
        if sel.sum() < MIN_NORMALS:
            break
        m = (n[sel] * np.sign(s[sel])[:, None]).mean(0)
        g = m / np.linalg.norm(m)
    return g


def rotation_to_up(up) -> np.ndarray:
    """The smallest rotation ``R`` with ``R @ up = z`` (Rodrigues; no yaw is added)."""
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(u, z)
    s, c = np.linalg.norm(v), float(u @ z)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        return np.diag([1.0, -1.0, -1.0])  # upside down: half a turn about x
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k * ((1 - c) / s**2)


def tilt_degrees(R) -> float:
    """The angle between ``R``'s image of the camera's up axis and the vertical (degrees):
    the tilt a levelling rotation ``R`` removes, whatever its yaw."""
    return math.degrees(math.acos(float(np.clip(np.asarray(R)[2, 2], -1.0, 1.0))))


def _estimate(predict: Callable, x: np.ndarray, iterations: int) -> tuple[np.ndarray, float]:
    """``iterations`` rounds of the fixed-point iteration and the check: the levelling
    rotation estimated for ``x`` and the correction its levelled view still asks for."""
    R = np.eye(3)
    for i in range(iterations + 1):
        view = x if i == 0 else level_image(x, R)
        step = rotation_to_up(up_direction(np.asarray(predict(view))))
        if i == iterations:
            return R, tilt_degrees(step)
        R = step @ R
    raise AssertionError("unreachable")


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def level(
    predict: Callable,
    image,
    *,
    iterations: int = UPRIGHT_ITERATIONS,
    threshold: float = UPRIGHT_THRESHOLD,
) -> tuple[np.ndarray, dict]:
    """The levelling rotation of one panorama ``image`` ``(h, w, 3)``, from the network
    ``predict`` (``image → depth (h, w)``): ``(R, info)``.

    Each of ``iterations`` rounds predicts the depth of the panorama levelled so far
    (:func:`level_image`), reads its :func:`up_direction` and composes the correction;
    one more prediction, on the levelled panorama, gives the correction it still asks for
    (``residual``). Where the total tilt exceeds ``threshold`` degrees and the residual is
    below :data:`UPRIGHT_CONVERGED`, the same estimate is made once more on the panorama
    turned half a turn about the vertical (its columns rolled by ``w // 2``, an exact
    rotation the network does not see as one): the camera's tilt does not depend on
    where the panorama's seam is, an artefact of the network's reading does. ``R`` is the
    identity unless that second estimate converged too and its up direction lies within
    :data:`UPRIGHT_AGREE` degrees of the first's.

    ``info``: ``tilt`` (the estimated tilt, degrees), ``residual``, ``converged``,
    ``agreement`` (the angle between the two estimates' up directions, degrees; None
    where no second estimate was made), ``twin_residual``, ``fired`` and ``threshold``."""
    if int(iterations) < 1:
        raise ValueError(f"expected iterations >= 1, got {iterations}")
    if not (math.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"expected a finite threshold >= 0 (degrees), got {threshold}")
    x = np.asarray(image, np.float32)
    R, residual = _estimate(predict, x, int(iterations))
    tilt = tilt_degrees(R)
    converged = residual < UPRIGHT_CONVERGED
    agreement = twin_residual = None
    fired = False
    if tilt > threshold and converged:
        shift = x.shape[1] // 2
        R2, twin_residual = _estimate(predict, np.roll(x, shift, axis=1), int(iterations))
        # A ray d of the rolled panorama is the ray yaw(2π·shift/w)·d of the original.
        up = R.T[:, 2]
        up2 = _yaw(2 * math.pi * shift / x.shape[1]) @ R2.T[:, 2]
        agreement = math.degrees(math.acos(float(np.clip(up @ up2, -1.0, 1.0))))
        fired = bool(twin_residual < UPRIGHT_CONVERGED and agreement < UPRIGHT_AGREE)
    info = {
        "tilt": tilt,
        "residual": residual,
        "converged": bool(converged),
        "agreement": agreement,
        "twin_residual": twin_residual,
        "fired": fired,
        "threshold": float(threshold),
    }
    return (R if fired else np.eye(3)), info
