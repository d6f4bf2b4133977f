"""Image descriptors for map-free localization: one global descriptor, local keypoints.

The paper uses NetVLAD (global) and SuperPoint + SuperGlue (local); neither can be
downloaded here, so both are replaced by training-free ones:

* :func:`global_descriptor` (JAX): per horizontal band of the panorama, at ``scales``
  resolutions, a gradient-orientation histogram and the magnitude spectrum of the band's
  column profile, plus a joint colour histogram at full resolution. All three are
  invariant to a yaw of the camera, which rolls the columns: histograms ignore column
  order (gradients wrap at the seam), and a circular shift changes only the phase of a
  discrete Fourier transform. The spectrum keeps the angular layout (how wide walls,
  doors and furniture appear), which changes with the camera's position.
* :func:`local_features` (scikit-image SIFT or ORB, host side): keypoints and
  descriptors on the equirectangular image, detected on a copy padded by wrapping columns
  so that the seam is not an image border; holes of a rendered view are filled from the
  nearest valid pixel first, and keypoints next to a hole are dropped.
* :func:`match_features`: mutual nearest neighbours with Lowe's ratio test
  (``skimage.feature.match_descriptors(cross_check=True, max_ratio=...)``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Shaped

__all__ = [
    "FEATURES",
    "Features",
    "empty_features",
    "global_descriptor",
    "local_features",
    "match_features",
]

#: Local feature extractors (scikit-image).
FEATURES = ("sift", "orb")


# ----------------------------------------------------------------------------
# Global descriptor
# ----------------------------------------------------------------------------


def _shift_rows(x, d: int):
    """``x`` moved down by ``d`` rows (up for ``d < 0``), the edge row repeated."""
    h = x.shape[0]
    idx = jnp.clip(jnp.arange(h) - d, 0, h - 1)
    return x[idx]


def _blur(x, step: int):
    """Separable [1, 2, 1]/4 blur with taps ``step`` apart (à trous): columns wrap, rows
    clamp. It commutes with a column roll, unlike a subsampling pyramid."""
    x = 0.25 * jnp.roll(x, step, axis=1) + 0.5 * x + 0.25 * jnp.roll(x, -step, axis=1)
    return 0.25 * _shift_rows(x, step) + 0.5 * x + 0.25 * _shift_rows(x, -step)


def _band_index(h: int, bands: int):
    return (jnp.arange(h) * bands) // h


def _normalised(x, axis=-1):
    return x / jnp.maximum(jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=True)), 1e-12)


def _band_sums(values, band, bands: int):
    """Sum ``values (h, w, k)`` over the rows of each band → ``(bands, k)``."""
    onehot = (band[:, None] == jnp.arange(bands)[None, :]).astype(values.dtype)  # (h, B)
    return jnp.einsum("hb,hk->bk", onehot, values.sum(1))


def _orientation_histograms(gray, weight, bands: int, bins: int, step: int = 1):
    # Central differences ``step`` pixels apart; columns wrap (the seam is not an edge),
    # rows clamp.
    gx = 0.5 * (jnp.roll(gray, -step, axis=1) - jnp.roll(gray, step, axis=1))
    gy = 0.5 * (_shift_rows(gray, -step) - _shift_rows(gray, step))
    # A gradient is trusted only where the pixel and its four neighbours are valid.
    ok = weight * jnp.roll(weight, step, 1) * jnp.roll(weight, -step, 1)
    ok = ok * _shift_rows(weight, step) * _shift_rows(weight, -step)
    mag = jnp.sqrt(gx * gx + gy * gy) * ok
    ang = jnp.arctan2(gy, gx)
    idx = jnp.clip(jnp.floor((ang + jnp.pi) / (2 * jnp.pi) * bins).astype(jnp.int32), 0, bins - 1)
    onehot = (idx[..., None] == jnp.arange(bins)[None, None]).astype(jnp.float32) * mag[..., None]
    hist = _band_sums(onehot, _band_index(gray.shape[0], bands), bands)
    return jnp.sqrt(hist / jnp.maximum(hist.sum(-1, keepdims=True), 1e-12))


def _profile_spectra(gray, weight, bands: int, frequencies: int):
    band = _band_index(gray.shape[0], bands)
    onehot = (band[:, None] == jnp.arange(bands)[None, :]).astype(jnp.float32)  # (h, B)
    num = jnp.einsum("hb,hw->bw", onehot, gray * weight)
    den = jnp.einsum("hb,hw->bw", onehot, weight)
    band_mean = num.sum(1) / jnp.maximum(den.sum(1), 1e-12)
    # Columns with no valid pixel take the band's mean, so a hole adds no structure.
    profile = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), band_mean[:, None])
    spec = jnp.abs(jnp.fft.rfft(profile - band_mean[:, None], axis=1))
    return spec[:, 1 : frequencies + 1]


def _colour_histograms(image, weight, bands: int, bins: int):
    q = jnp.clip(jnp.floor(image * bins).astype(jnp.int32), 0, bins - 1)
    idx = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
    onehot = (idx[..., None] == jnp.arange(bins**3)[None, None]).astype(jnp.float32)
    onehot = onehot * weight[..., None]
    hist = _band_sums(onehot, _band_index(image.shape[0], bands), bands)
    return jnp.sqrt(hist / jnp.maximum(hist.sum(-1, keepdims=True), 1e-12))


def global_descriptor(
    image: Float[ArrayLike, "h w 3"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
    bands: int = 4,
    scales: int = 2,
    orientation_bins: int = 8,
    frequencies: int = 8,
    colour_bins: int = 4,
) -> Float[Array, " d"]:
    """A yaw-invariant, training-free global descriptor of a panorama (our NetVLAD stand-in).

    Rows are split into ``bands`` horizontal bands. At each of ``scales`` scales (an
    undecimated pyramid: scale ``s`` blurs with taps ``2^(s−1)`` apart, holes renormalised,
    and differentiates ``2^s`` pixels apart), per band: a ``orientation_bins``-bin histogram of
    gradient orientations weighted by magnitude, and the magnitudes of the first
    ``frequencies`` non-constant Fourier coefficients of the band's mean grey level per
    column. At full resolution, per band: a joint RGB histogram of ``colour_bins³`` bins.
    Histograms are square-rooted (Hellinger); each block is L2-normalised and the whole
    vector is L2-normalised, so Euclidean distances lie in ``[0, 2]``. Pixels where
    ``mask`` is False (holes of a rendered view) are ignored. Every step commutes with a
    column roll, so a yaw by a whole number of pixels leaves the descriptor unchanged up
    to float rounding.
    """
    img = jnp.asarray(image, jnp.float32)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected image of shape (h, w, 3), got {img.shape}")
    h, w = img.shape[:2]
    if scales < 1:
        raise ValueError(f"expected scales >= 1, got {scales}")
    weight = jnp.ones((h, w), jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32)
    blocks = [_colour_histograms(img, weight, bands, colour_bins)]
    gray, cw = img.mean(-1) * weight, weight
    for s in range(scales):
        if s:
            # Normalised convolution: blur the masked image and the mask alike.
            gray, cw = _blur(gray, 2 ** (s - 1)), _blur(cw, 2 ** (s - 1))
        g = gray / jnp.where(cw > 0, cw, 1.0)
        valid = (cw > 0.5).astype(jnp.float32)
        blocks.append(_orientation_histograms(g, valid, bands, orientation_bins, 2**s))
        blocks.append(_profile_spectra(g, valid, bands, frequencies))
    flat = [_normalised(b.reshape(-1)) for b in blocks]
    return _normalised(jnp.concatenate(flat))


# ----------------------------------------------------------------------------
# Local features (host side, scikit-image)
# ----------------------------------------------------------------------------


class Features(NamedTuple):
    """Keypoints of one panorama.

    ``positions (n, 2)``: float32 ``(row, col)``, pixel centres at integers, ``col`` in
    ``[0, w)``; ``descriptors (n, d)``: float32 (SIFT) or bool (ORB); ``points (n, 3)``:
    float32 map points in the reference frame (views of the database), or NaN (a query).
    """

    positions: Float[np.ndarray, "n 2"]
    descriptors: Shaped[np.ndarray, "n d"]
    points: Float[np.ndarray, "n 3"]


def empty_features(*, method: str = "sift") -> Features:
    """No keypoints, with the descriptor width of ``method``."""
    d, dtype = (128, np.float32) if method == "sift" else (256, bool)
    return Features(
        np.zeros((0, 2), np.float32), np.zeros((0, d), dtype), np.zeros((0, 3), np.float32)
    )


def _fill_holes(gray: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Every invalid pixel takes the value of its nearest valid pixel (no hole edges)."""
    from scipy import ndimage

    if valid.all() or not valid.any():
        return gray
    _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
    return gray[ri, ci]


def _extractor(method: str, max_features: int):
    from skimage.feature import ORB, SIFT

    if method == "sift":
        return SIFT()
    if method == "orb":
        return ORB(n_keypoints=max_features, fast_threshold=0.05)
    raise ValueError(f"expected features in {FEATURES}, got {method!r}")


def local_features(
    image: Float[ArrayLike, "h w 3"],
    *,
    mask: Bool[ArrayLike, "h w"] | None = None,
    method: str = "sift",
    max_features: int = 1000,
    pad_fraction: float = 0.125,
) -> Features:
    """SIFT (default) or ORB keypoints and descriptors of a panorama (host side).

    The grey image is padded by ``pad_fraction · w`` wrapped columns on both sides, so
    that features across the seam are found like any other; keypoints whose centre lies
    in the padding are dropped (each is found again inside). Where ``mask`` is False the
    image is filled from the nearest valid pixel and keypoints within one pixel of such a
    pixel are dropped. SIFT keeps its ``max_features`` largest-scale keypoints. An image
    without any feature gives empty :class:`Features` (never an exception).
    ``points`` are NaN: the database fills them from rendered depth.
    """
    from skimage.color import rgb2gray

    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected image of shape (h, w, 3), got {img.shape}")
    h, w = img.shape[:2]
    valid = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    ext = _extractor(method, max_features)
    if not valid.any():
        return empty_features(method=method)
    gray = _fill_holes(rgb2gray(np.clip(img, 0.0, 1.0)), valid)
    pad = int(round(pad_fraction * w))
    padded = np.concatenate([gray[:, w - pad :], gray, gray[:, :pad]], axis=1) if pad else gray
    try:
        ext.detect_and_extract(padded)
    except RuntimeError:  # skimage raises when it finds nothing (a flat image)
        return empty_features(method=method)
    pos = np.asarray(ext.positions if method == "sift" else ext.keypoints, np.float64)
    desc = np.asarray(ext.descriptors)
    col = pos[:, 1] - pad
    keep = (col >= -0.5) & (col < w - 0.5)
    if method == "sift" and keep.sum() > max_features:
        order = np.argsort(-np.asarray(ext.sigmas))
        top = np.zeros_like(keep)
        top[order[np.cumsum(keep[order]) <= max_features]] = True
        keep &= top
    pos = np.stack([pos[keep, 0], np.mod(col[keep], w)], axis=-1)
    desc = desc[keep]
    if not valid.all():
        from scipy import ndimage

        # 3×3 erosion with the columns wrapped (the seam is not a border).
        ring = np.concatenate([valid[:, -1:], valid, valid[:, :1]], axis=1)
        solid = ndimage.binary_erosion(ring, np.ones((3, 3), bool), border_value=1)[:, 1:-1]
        r = np.clip(np.round(pos[:, 0]).astype(int), 0, h - 1)
        c = np.mod(np.round(pos[:, 1]).astype(int), w)
        ok = solid[r, c]
        pos, desc = pos[ok], desc[ok]
    desc = desc.astype(np.float32) if method == "sift" else desc.astype(bool)
    n = len(pos)
    return Features(pos.astype(np.float32), desc, np.full((n, 3), np.nan, np.float32))


def match_features(a: Features, b: Features, *, ratio: float = 0.8) -> Int[np.ndarray, "m 2"]:
    """Mutual nearest neighbours of the descriptors that pass Lowe's ratio test.

    Returns ``(m, 2)`` int32 index pairs ``(i in a, j in b)``; ``(0, 2)`` when either set
    is empty. SIFT descriptors use the Euclidean distance, ORB's the Hamming distance.
    """
    from skimage.feature import match_descriptors

    if len(a.descriptors) == 0 or len(b.descriptors) == 0:
        return np.zeros((0, 2), np.int32)
    if len(b.descriptors) == 1 or len(a.descriptors) == 1:
        # No second neighbour: the ratio test is undefined, so nothing passes it.
        return np.zeros((0, 2), np.int32)
    m = match_descriptors(a.descriptors, b.descriptors, cross_check=True, max_ratio=ratio)
    return np.asarray(m, np.int32).reshape(-1, 2)
