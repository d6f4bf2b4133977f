"""EXR depth maps (the format of 3D60, Pano3D and other renders of Matterport3D).

Read through the ``OpenEXR`` Python bindings of the OpenEXR project (BSD-3-Clause), a
core dependency; should the import fail (a broken install), an EXR file gives one line
saying how to reinstall it.

A depth EXR holds one channel (any name: ``Y``, ``Z``, ``R``, ...) or R, G and B with
equal values (an optional ``A`` is ignored), of HALF (float16) or FLOAT (float32) pixels,
in metres unless ``scale`` says otherwise. The image size is checked against
:data:`jpanocal.data.io.MAX_PIXELS` from the header, before any pixel is decoded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jpanocal.data import io
from jpanocal.data.validity import MAX_DEPTH, MIN_DEPTH, clean_depth

__all__ = ["EXTRA", "read_depth_exr", "write_depth_exr"]

#: How to install the EXR reader (a core dependency; this is for a broken install).
EXTRA = "pip install 'OpenEXR>=3.3'"
_FLOAT_DTYPES = (np.float16, np.float32)


class _Missing(ImportError):
    pass


def _openexr():
    try:
        import OpenEXR
    except ImportError as err:
        raise _Missing(str(err)) from err
    return OpenEXR


def _bad(path: Path, why: str) -> io.BadFileError:
    return io.BadFileError(f"{path}: {why}")


def _depth_channel(path: Path, channels: dict) -> np.ndarray:
    names = sorted(channels)
    if len(names) == 1:
        return channels[names[0]]
    rgb = {"R", "G", "B"}
    if rgb <= set(names) and set(names) <= rgb | {"A"}:
        r, g, b = (channels[c] for c in ("R", "G", "B"))
        if not (np.array_equal(r, g, equal_nan=True) and np.array_equal(r, b, equal_nan=True)):
            raise _bad(path, "expected a depth EXR with equal R, G and B channels; they differ")
        return r
    raise _bad(
        path,
        f"expected a depth EXR with one channel or equal R, G, B channels, got channels {names}",
    )


def read_depth_exr(
    path: str | Path,
    *,
    scale: float = 1.0,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> np.ndarray:
    """A depth EXR → ``(h, w)`` float32 metres (``value / scale``), invalid pixels 0
    (:mod:`jpanocal.data.validity`: ``inf`` holes, NaN, out of range)."""
    path = Path(path)
    if not path.is_file():
        raise _bad(path, "file not found")
    try:
        exr = _openexr()
    except _Missing as err:
        raise ImportError(
            f"{path}: reading EXR depth needs the OpenEXR bindings: {EXTRA} ({err})"
        ) from None
    try:
        header = exr.File(str(path), header_only=True).header()
        lo, hi = (np.asarray(v, np.int64) for v in header["dataWindow"])
        w, h = (hi - lo + 1).tolist()
    except Exception as err:  # the bindings raise RuntimeError, ValueError, ... on bad files
        raise _bad(path, f"unreadable or truncated EXR ({type(err).__name__}: {err})") from None
    if h * w > io.MAX_PIXELS:
        raise _bad(path, f"EXR of {w}×{h} pixels is beyond the limit of {io.MAX_PIXELS} pixels")
    try:
        f = exr.File(str(path), separate_channels=True)
        channels = {name: np.asarray(ch.pixels) for name, ch in f.channels().items()}
    except Exception as err:
        raise _bad(path, f"unreadable or truncated EXR ({type(err).__name__}: {err})") from None
    if not channels:
        raise _bad(path, "unreadable or truncated EXR (no pixel data)")
    depth = _depth_channel(path, channels)
    if depth.dtype not in _FLOAT_DTYPES:
        raise _bad(path, f"expected a HALF or FLOAT depth EXR, got pixels of dtype {depth.dtype}")
    if depth.shape != (h, w):
        raise _bad(path, f"expected depth of shape ({h}, {w}), got {depth.shape} (subsampled?)")
    d = depth.astype(np.float64) / float(scale)
    return clean_depth(d, min_depth=min_depth, max_depth=max_depth)


def write_depth_exr(
    path: str | Path, depth: np.ndarray, *, channels: str = "Y", dtype: type = np.float32
) -> Path:
    """``(h, w)`` metres → a ZIP-compressed scanline EXR (for tests and tools).

    ``channels="Y"`` writes one channel, ``"RGB"`` the same values in R, G and B;
    ``dtype`` is ``np.float32`` (FLOAT) or ``np.float16`` (HALF). Values are written as
    given (inf and NaN included).
    """
    try:
        exr = _openexr()
    except _Missing as err:
        raise ImportError(f"writing EXR needs the OpenEXR bindings: {EXTRA} ({err})") from None
    d = np.ascontiguousarray(np.asarray(depth).astype(dtype))
    if d.ndim != 2:
        raise ValueError(f"expected depth of shape (h, w), got {d.shape}")
    if channels == "Y":
        chans = {"Y": d}
    elif channels == "RGB":
        chans = {c: d.copy() for c in "RGB"}
    else:
        raise ValueError(f"expected channels 'Y' or 'RGB', got {channels!r}")
    header = {"compression": exr.ZIP_COMPRESSION, "type": exr.scanlineimage}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    exr.File(header, chans).write(str(path))
    return path
