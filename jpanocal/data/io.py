"""The record every loader returns, and the shared file helpers of the loaders.

A :class:`Panorama` is one panorama with its ground truth:

* ``image``: ``(h, w, 3)`` float32 RGB in ``[0, 1]``;
* ``depth``: ``(h, w)`` float32 metres, Euclidean ray length, ``0`` where invalid, or
  ``None`` when the panorama has no ground truth (no valid pixel);
* ``room``: the room's name (``"office_3"``, ``"hallway_1"``), used for per-room splits;
* ``camera_id``: unique within the dataset;
* ``meta``: a dict (domain, area, room type, source files, pose when known, ...).

Images and depth are NumPy arrays: loaders run on the host, and callers move batches
to the device. The panorama frame is the one of :mod:`jpanocal.equirect`.

Depth files are ``.png`` (single-channel 16-bit), ``.npy`` (a float or integer ``(h, w)``
array) or ``.exr`` (:mod:`jpanocal.data.exr`); :func:`read_depth` picks by extension.
Every depth reader ends with the one validity rule of :mod:`jpanocal.data.validity`.
A file that cannot be used (unreadable, truncated, an unusable dtype, an 8-bit depth
PNG, more than :data:`MAX_PIXELS` pixels) raises :class:`BadFileError`, one line
naming the file; loaders with ``skip_bad=True`` log it and go on.
"""

from __future__ import annotations

import inspect
import itertools
import logging
import re
import warnings
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from jpanocal.data.validity import MAX_DEPTH, MIN_DEPTH, check_depth_range, clean_depth

__all__ = [
    "BadFileError",
    "DEPTH_EXTENSIONS",
    "DEPTH_FORMATS",
    "Entry",
    "FileDataset",
    "MAX_PIXELS",
    "Panorama",
    "SkipCounter",
    "batched",
    "check_split",
    "room_key",
    "split_cameras",
    "read_depth",
    "read_depth_png",
    "read_depth_npy",
    "read_rgb",
    "resize_depth",
    "resize_rgb",
    "write_depth_png",
    "write_rgb",
]

log = logging.getLogger("jpanocal.data")

# Stanford2D3D stores depth as uint16 in units of 1/512 m; 65535 marks a missing value.
DEPTH_UNITS_PER_METRE = 512.0
DEPTH_MISSING = 65535

#: The largest image or depth map read, in pixels: a 16384×8192 panorama (16K). A file
#: above it (a decompression bomb such as a 20000×10000 PNG) is refused from its header,
#: before anything is decoded. Raise it here for larger panoramas.
MAX_PIXELS = 16384 * 8192
#: Depth file extensions, in the order a loader looks for them.
DEPTH_EXTENSIONS = (".png", ".npy", ".exr")
#: What the depth readers accept, for error messages.
DEPTH_FORMATS = ".png (single-channel 16-bit), .npy (float or integer (h, w)), .exr (float)"
_NPY_KINDS = "fiu"  # float, signed and unsigned integer dtypes
_PNG_16BIT = ("I;16", "I;16B", "I;16L", "I")  # Pillow's modes of a 16-bit grey PNG
_PNG_KINDS = {"1": "1-bit", "L": "8-bit grey", "LA": "8-bit grey", "P": "palette", "PA": "palette"}
_PNG_KINDS |= {"RGB": "colour", "RGBA": "colour"}


class Panorama(NamedTuple):
    """One panorama: image ``(h, w, 3)`` float32 in [0, 1], depth ``(h, w)`` metres (0 =
    invalid) or None (no ground truth)."""

    image: np.ndarray
    depth: np.ndarray | None
    room: str
    camera_id: str
    meta: dict[str, Any]


class BadFileError(ValueError):
    """A data file that cannot be used; the message names the file."""


def _too_large(path: Path, size: int | str) -> BadFileError:
    return BadFileError(
        f"{path}: image of {size} pixels is beyond the limit of {MAX_PIXELS} pixels "
        "(jpanocal.data.io.MAX_PIXELS; a decompression bomb?)"
    )


def _open_png(path: Path):
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise BadFileError(f"{path}: file not found")
    try:
        with warnings.catch_warnings():
            # Pillow warns above its own limit and refuses above twice it; ours is
            # MAX_PIXELS, checked from the header below.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                w, h = im.size
                if w * h > MAX_PIXELS:
                    raise _too_large(path, f"{w}×{h}")
                im.load()  # decode now: a truncated PNG fails here, not later
                return im.copy()
    except Image.DecompressionBombError as err:  # above twice Pillow's own limit
        size = re.search(r"\((\d+) pixels\)", str(err))
        raise _too_large(path, size.group(1) if size else "too many") from None
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as err:
        if isinstance(err, BadFileError):
            raise
        raise BadFileError(f"{path}: unreadable or truncated image ({err})") from err


def read_rgb(path: str | Path) -> np.ndarray:
    """An 8- or 16-bit RGB(A)/grey PNG or JPEG → ``(h, w, 3)`` float32 in [0, 1]."""
    path = Path(path)
    im = _open_png(path)
    arr = np.asarray(im)
    if arr.dtype == np.uint16 or im.mode.startswith("I;16"):
        arr = arr.astype(np.float32) / 65535.0
    else:
        if im.mode not in ("RGB", "RGBA", "L"):
            im = im.convert("RGB")
            arr = np.asarray(im)
        arr = arr.astype(np.float32) / 255.0
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] < 3:
        raise BadFileError(f"{path}: expected an RGB image, got array of shape {arr.shape}")
    return np.ascontiguousarray(arr[..., :3])


def read_depth_png(
    path: str | Path,
    *,
    scale: float = DEPTH_UNITS_PER_METRE,
    missing: int | None = DEPTH_MISSING,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> np.ndarray:
    """A single-channel 16-bit depth PNG → ``(h, w)`` float32 metres (``value / scale``).

    ``missing`` (65535 for Stanford2D3D) and 0 become depth 0 (invalid), and so does
    every value outside the valid range (:mod:`jpanocal.data.validity`). An 8-bit grey,
    palette or colour PNG is refused: 8 bits of millimetres stop at 0.255 m, so it is a
    visualisation, not depth.
    """
    path = Path(path)
    im = _open_png(path)
    if im.mode not in _PNG_16BIT:
        kind = _PNG_KINDS.get(im.mode, "non-16-bit")
        raise BadFileError(
            f"{path}: {kind} depth PNG (mode {im.mode}) refused; expected depth as {DEPTH_FORMATS}"
        )
    raw = np.asarray(im)
    if raw.ndim != 2:
        raise BadFileError(f"{path}: expected a single-channel depth PNG, got shape {raw.shape}")
    raw = raw.astype(np.int64)
    depth = raw.astype(np.float64) / float(scale)
    if missing is not None:
        depth[raw == missing] = 0.0
    return clean_depth(depth, min_depth=min_depth, max_depth=max_depth)


def read_depth_npy(
    path: str | Path,
    *,
    scale: float = 1.0,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> np.ndarray:
    """A ``(h, w)`` float or integer ``.npy`` depth map → float32 metres (``value / scale``).

    Non-finite, non-positive and out-of-range values become 0 (invalid). The header is
    read first (memory-mapped), so a structured, string, object or boolean dtype, a
    wrong rank or more than :data:`MAX_PIXELS` pixels is refused before any data is read.
    """
    path = Path(path)
    if not path.is_file():
        raise BadFileError(f"{path}: file not found")
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError, TypeError) as err:
        raise BadFileError(f"{path}: unreadable or truncated .npy ({_first_line(err)})") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive opened through this name
        raise BadFileError(f"{path}: expected a .npy array, got {type(arr).__name__}")
    if arr.dtype.names is not None or arr.dtype.kind not in _NPY_KINDS:
        raise BadFileError(
            f"{path}: unreadable depth dtype {arr.dtype.str!r}; expected a float or integer "
            "(h, w) array of metres"
        )
    if arr.ndim != 2:
        raise BadFileError(f"{path}: expected depth of shape (h, w), got {arr.shape}")
    if arr.size > MAX_PIXELS:
        raise _too_large(path, f"{arr.shape[1]}×{arr.shape[0]}")
    try:
        depth = np.array(arr, np.float64) / float(scale)
    except (OSError, ValueError) as err:
        raise BadFileError(f"{path}: unreadable or truncated .npy ({_first_line(err)})") from None
    return clean_depth(depth, min_depth=min_depth, max_depth=max_depth)


def read_depth(
    path: str | Path,
    *,
    scale: float | None = None,
    missing: int | None = None,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> np.ndarray:
    """Any depth file by extension → ``(h, w)`` float32 metres, invalid pixels 0.

    ``.png``: 16-bit, ``value / scale`` with ``scale`` 1000 (millimetres) when None,
    ``missing`` marks holes; ``.npy`` and ``.exr``: ``value / scale`` with ``scale`` 1
    (metres) when None.
    """
    path = Path(path)
    if scale is not None and not scale > 0:
        raise ValueError(f"expected depth scale > 0, got {scale!r}")
    kw = {"min_depth": min_depth, "max_depth": max_depth}
    ext = path.suffix.lower()
    if ext == ".png":
        return read_depth_png(path, scale=scale or 1000.0, missing=missing, **kw)
    if ext == ".npy":
        return read_depth_npy(path, scale=scale or 1.0, **kw)
    if ext == ".exr":
        from jpanocal.data.exr import read_depth_exr

        return read_depth_exr(path, scale=scale or 1.0, **kw)
    raise BadFileError(f"{path}: unknown depth file type; expected {DEPTH_FORMATS}")


def _first_line(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def write_rgb(path: str | Path, image: np.ndarray) -> None:
    """``(h, w, 3)`` float in [0, 1] → 8-bit RGB PNG (rounded)."""
    from PIL import Image

    arr = np.clip(np.round(np.asarray(image, np.float64) * 255.0), 0, 255).astype(np.uint8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr, mode="RGB").save(path)


def write_depth_png(
    path: str | Path, depth: np.ndarray, *, scale: float = DEPTH_UNITS_PER_METRE
) -> None:
    """``(h, w)`` metres → uint16 PNG in units of ``1/scale`` m; 0/NaN and overflow → 65535."""
    from PIL import Image

    d = np.asarray(depth, np.float64)
    raw = np.round(np.where(np.isfinite(d), d, 0.0) * scale)
    bad = ~np.isfinite(d) | (d <= 0) | (raw >= DEPTH_MISSING)
    raw = np.where(bad, DEPTH_MISSING, raw).astype(np.uint16)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(raw).save(path)  # uint16 → PIL mode "I;16"


def resize_rgb(image: np.ndarray, h: int, w: int) -> np.ndarray:
    """Area (anti-aliased) resize of ``(H, W, 3)`` to ``(h, w, 3)``; identity when equal."""
    if image.shape[:2] == (h, w):
        return image
    from skimage.transform import resize

    out = resize(image, (h, w, image.shape[2]), order=1, anti_aliasing=True, preserve_range=True)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def resize_depth(depth: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest-neighbour resize ``(H, W)`` → ``(h, w)`` by pixel centres (no blending across edges)."""
    H, W = depth.shape
    if (H, W) == (h, w):
        return depth
    rows = np.minimum(((np.arange(h) + 0.5) * H / h).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * W / w).astype(np.int64), W - 1)
    return np.ascontiguousarray(depth[rows[:, None], cols[None, :]])


def batched(iterable: Iterable, n: int) -> Iterator[list]:
    """Consecutive lists of ``n`` items (the last may be shorter), lazily."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"expected n to be a positive int, got {n!r}")
    it = iter(iterable)
    while chunk := list(itertools.islice(it, n)):
        yield chunk


class SkipCounter:
    """Counts and logs bad files when a loader runs with ``skip_bad=True``."""

    def __init__(self) -> None:
        self.count = 0
        self.errors: list[str] = []

    def record(self, err: Exception) -> None:
        self.count += 1
        self.errors.append(str(err))
        log.warning("skipping bad file: %s", err)


class Entry(NamedTuple):
    """One panorama of an on-disk dataset before it is read: its files and what the name says."""

    camera_id: str
    room: str
    files: dict[str, Path]
    meta: dict[str, Any]


class FileDataset:
    """Base of the on-disk loaders: a list of :class:`Entry`, read lazily one at a time.

    ``FileDataset(root, h, w, *, skip_bad, progress, min_depth, max_depth, allow_aspect,
    **layout)``: ``root`` must be a folder (``FileNotFoundError`` otherwise); ``h, w`` is
    the output size (RGB area-resized, depth nearest-resized); the keyword arguments
    that follow are those of every loader, and ``layout`` holds the loader's own, which
    go to its :meth:`_scan`.

    Iterating streams :class:`Panorama` records (nothing is held in memory); with
    ``skip_bad=True`` a bad file is logged and counted in :attr:`skipped` and the
    iteration goes on, otherwise it raises :class:`BadFileError` naming the file.
    Subclasses implement :meth:`_scan`, which fills :attr:`entries` (with
    :meth:`_collect`), and, unless their files are read as the default :meth:`_read`
    reads them, :meth:`_read`, passing :attr:`depth_range` to the depth readers.

    Depth follows :mod:`jpanocal.data.validity` with ``min_depth`` and ``max_depth``
    (defaults 0 and 1000 m). A panorama whose depth keeps no valid pixel is returned
    with ``depth=None`` (no ground truth, left out of every metric mean) and
    ``meta["depth_invalid"] = True``, after one warning naming the file; such files are
    listed in :attr:`no_valid_depth`. A loader whose ``_read`` returns ``None`` for the
    depth (the ``folder`` layout without a depth file) gives ``depth=None`` silently.

    Panoramas are equirectangular, width = 2 × height. Another aspect is refused (a
    :class:`BadFileError` naming the file) unless ``allow_aspect=True``, which resamples
    it to ``(h, w)`` with one warning per file.
    """

    name = "dataset"

    def __init__(
        self,
        root: str | Path,
        h: int = 256,
        w: int = 512,
        *,
        skip_bad: bool = False,
        progress: bool = False,
        min_depth: float = MIN_DEPTH,
        max_depth: float = MAX_DEPTH,
        allow_aspect: bool = False,
        **layout: Any,
    ) -> None:
        try:  # a keyword the loader does not take fails first, as in its own signature
            inspect.signature(self._scan).bind(root, **layout)
        except TypeError as err:
            raise TypeError(f"{type(self).__name__}.__init__() {err}") from None
        for label, val in (("h", h), ("w", w)):
            if not isinstance(val, int | np.integer) or val <= 0:
                raise ValueError(f"expected {label} to be a positive int, got {val!r}")
        self.h, self.w = int(h), int(w)
        lo, hi = check_depth_range(min_depth, max_depth)
        self.depth_range = {"min_depth": lo, "max_depth": hi}
        self.skip_bad = skip_bad
        self.progress = progress
        self.allow_aspect = bool(allow_aspect)
        self.skipped = SkipCounter()
        self.no_valid_depth: list[str] = []
        self.entries: list[Entry] = []
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: dataset folder not found")
        self.root = root
        self._scan(root, **layout)

    def __len__(self) -> int:
        return len(self.entries)

    def _scan(self, root: Path, **layout: Any) -> None:
        """Find the panoramas of the folder ``root`` in the loader's layout (its keyword
        arguments are the loader's own) and fill :attr:`entries`, normally with
        :meth:`_collect`."""
        raise NotImplementedError

    def _read(self, entry: Entry) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any]]:
        """The entry's ``rgb`` and ``depth`` files, depth by its extension with the
        defaults of :func:`read_depth` (metres for ``.npy`` and ``.exr``), and no extra
        ``meta``; a loader of other files or units overrides it."""
        image = read_rgb(entry.files["rgb"])
        return image, read_depth(entry.files["depth"], **self.depth_range), {}

    def _bad_file(self, err: BadFileError) -> None:
        """Raise ``err``, or with ``skip_bad=True`` log it, count it in :attr:`skipped`
        and return (the caller goes on to the next file)."""
        if not self.skip_bad:
            raise err
        self.skipped.record(err)

    def _collect(
        self, found: Iterable[Any], entry: Callable[[Any], Entry | None], *, empty: str
    ) -> None:
        """Append ``entry(item)`` to :attr:`entries` for each item of ``found`` (a path,
        say), in order; ``None`` leaves the item out. A :class:`BadFileError` raised by
        ``entry`` goes through :meth:`_bad_file` (one raised while iterating ``found``
        is not caught). ``meta["dataset"]`` is the loader's :attr:`name` unless ``entry``
        set it. Raises ``BadFileError(empty)`` when :attr:`entries` ends up empty."""
        for item in found:
            try:
                new = entry(item)
            except BadFileError as err:
                self._bad_file(err)
                continue
            if new is not None:
                new.meta.setdefault("dataset", self.name)
                self.entries.append(new)
        if not self.entries:
            raise BadFileError(empty)

    def _check_aspect(self, entry: Entry, image: np.ndarray) -> None:
        H, W = image.shape[:2]
        if W == 2 * H:
            return
        where = entry.files.get("rgb") or entry.camera_id
        if not self.allow_aspect:
            raise BadFileError(
                f"{where}: expected a 2:1 equirectangular panorama (width = 2 × height), "
                f"got {H}×{W} (h×w); --allow-aspect resamples it to {self.h}×{self.w}"
            )
        log.warning(
            "%s: not 2:1 (%d×%d, h×w), resampled to %d×%d (--allow-aspect)",
            where,
            H,
            W,
            self.h,
            self.w,
        )

    def load(self, index: int | Entry) -> Panorama:
        """Read one panorama (resized to ``(h, w)``); raises :class:`BadFileError` on bad files."""
        entry = self.entries[index] if isinstance(index, int | np.integer) else index
        image, depth, extra = self._read(entry)
        self._check_aspect(entry, image)
        if depth is not None and image.shape[:2] != depth.shape:
            raise BadFileError(
                f"{entry.files.get('rgb')}: RGB of size {image.shape[:2]} but depth "
                f"{entry.files.get('depth', '')} of size {depth.shape}"
            )
        meta = {**entry.meta, **extra, "files": {k: str(v) for k, v in entry.files.items()}}
        image = resize_rgb(image, self.h, self.w)
        if depth is None:  # no depth file: a panorama without ground truth
            return Panorama(image, None, entry.room, entry.camera_id, meta)
        # The readers applied the rule already; this covers depth a loader renders itself.
        # Checked after the resize, which keeps a subset of the pixels.
        depth = resize_depth(clean_depth(depth, **self.depth_range), self.h, self.w)
        if not depth.any():
            where = entry.files.get("depth") or entry.files.get("rgb") or entry.camera_id
            lo, hi = self.depth_range["min_depth"], self.depth_range["max_depth"]
            log.warning(
                "%s: no valid depth pixel (all non-finite, <= 0 or outside [%g, %g] m); "
                "used without ground truth, left out of the metrics",
                where,
                lo,
                hi,
            )
            self.no_valid_depth.append(str(where))
            meta["depth_invalid"] = True
            return Panorama(image, None, entry.room, entry.camera_id, meta)
        return Panorama(image, depth, entry.room, entry.camera_id, meta)

    def __iter__(self) -> Iterator[Panorama]:
        entries: Iterable[Entry] = self.entries
        if self.progress:
            from tqdm import tqdm

            entries = tqdm(entries, desc=self.name, unit="pano")
        for entry in entries:
            try:
                yield self.load(entry)
            except BadFileError as err:
                self._bad_file(err)

    def batches(self, n: int) -> Iterator[list[Panorama]]:
        """Stream lists of ``n`` panoramas."""
        return batched(iter(self), n)

    def subset(self, entries: Sequence[Entry]) -> FileDataset:
        """A shallow copy restricted to ``entries`` (e.g. one side of :func:`split_cameras`)."""
        out = object.__new__(type(self))
        out.__dict__.update(self.__dict__)
        out.entries = list(entries)
        out.skipped = SkipCounter()
        out.no_valid_depth = []
        return out


def room_key(item) -> str:
    """``"area/room"`` of a panorama or entry: the unit of per-room splits and offline
    adaptation (Stanford2D3D reuses room names across areas, so the area is part of it)."""
    meta = getattr(item, "meta", {}) or {}
    return f"{meta.get('area', '')}/{getattr(item, 'room', '')}"


def split_cameras(panoramas_or_index, fraction: float, *, seed: int = 0) -> tuple[list, list]:
    """Per-room split of cameras: about ``fraction`` of each room's cameras for training.

    ``panoramas_or_index`` is a sequence of :class:`Panorama` or :class:`Entry` (anything
    with ``.room``, ``.camera_id`` and ``.meta``) or a :class:`FileDataset`. Rooms are
    keyed by ``(meta["area"], room)``, since Stanford2D3D reuses room names across areas.
    Each room gives ``max(1, round(fraction · n))`` training cameras, always leaving at
    least one test camera when the room has two or more. Deterministic in ``seed`` and
    independent of the input order; both lists keep the input order.
    """
    items = list(
        panoramas_or_index.entries
        if isinstance(panoramas_or_index, FileDataset)
        else panoramas_or_index
    )
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"expected fraction in [0, 1], got {fraction!r}")
    rooms: dict[str, list[int]] = {}
    for i, item in enumerate(items):
        rooms.setdefault(room_key(item), []).append(i)
    train_idx: set[int] = set()
    for key, idx in rooms.items():
        idx = sorted(idx, key=lambda i: items[i].camera_id)
        rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
        order = rng.permutation(len(idx))
        n = len(idx)
        n_train = max(1, int(round(fraction * n))) if fraction > 0 else 0
        if n >= 2:
            n_train = min(n_train, n - 1)
        train_idx.update(idx[j] for j in order[:n_train])
    train = [it for i, it in enumerate(items) if i in train_idx]
    test = [it for i, it in enumerate(items) if i not in train_idx]
    return train, test


def check_split(panoramas_or_index, fraction: float, *, seed: int = 0) -> tuple[list, list]:
    """:func:`split_cameras`, refusing in one line a split that would evaluate nothing.

    A room of one panorama trains on it and holds nothing out, so a dataset of
    single-panorama rooms (one panorama in all, or names that put every panorama in a
    room of its own) would train and then have nothing to evaluate. Raises
    ``ValueError`` naming the counts and the ways out; returns ``(train, test)``.
    """
    train, test = split_cameras(panoramas_or_index, fraction, seed=seed)
    if not test:
        n = len(train)
        rooms = len({room_key(it) for it in train})
        raise ValueError(
            f"nothing would be evaluated: {n} panorama(s) in {rooms} room(s), and offline "
            "mode holds out cameras only in rooms of two or more (name panoramas "
            "<room>__<camera> or pass --room-pattern to group them, add panoramas, or use "
            "--mode online, which calibrates on every panorama and evaluates them all)"
        )
    return train, test
