"""OmniScenes-style data: panoramas, a point cloud per room and a 3×4 pose per panorama.

Layout (the original code's)::

    root/<split>_pano/<video>/<frame>.jpg|png     video = <anything>_<roomtype>_<roomno>[_...]
    root/<split>_pose/<video>/<frame>.txt         3×4 [R | t], original convention
    root/pcd/<roomtype>_<roomno>.txt              whitespace x y z [r g b] per line

Ground-truth depth is rendered from the room's cloud by :func:`depth_from_pointcloud`.
The original's pose ``(R₀, t₀)`` maps a world point to the camera as ``(p − t₀) @ R₀ᵀ``;
in our convention (``transform(p, R, t) = p @ Rᵀ + t``) that is ``R = R₀``, ``t = −R₀ t₀``.
The camera centre in the world is ``t₀``.

The original projects the cloud in depth order and lets ``index_put_`` pick among
equal pixels, so its depth depends on write order; ours is a z-buffer with a stable
rule (nearest range wins, ties go to the lower point index).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jpanocal.data.io import BadFileError, Entry, FileDataset, read_rgb

__all__ = [
    "OmniScenesDataset",
    "depth_from_pointcloud",
    "out_of_room",
    "read_pose",
    "read_pointcloud",
]


def depth_from_pointcloud(points, R, t, h: int, w: int, *, min_range: float = 1e-6) -> np.ndarray:
    """Z-buffer depth ``(h, w)`` float32 metres of world ``points (n, 3)`` seen from pose ``(R, t)``.

    Camera-frame points are ``points @ Rᵀ + t`` (:func:`jpanocal.poses.transform`). Each
    point goes to the pixel whose centre is nearest to its (row, col) in the frame of
    :mod:`jpanocal.equirect` (rows clamp, columns wrap). Per pixel the smallest range
    wins (``np.minimum.at``: a minimum does not depend on the order the points arrive in,
    so neither does the result). Pixels without points are 0. NumPy float64 on the host;
    deterministic. (Until 2026-12-18 a three-key ``np.lexsort`` chose the winner, with the
    same result 3.3× slower: BENCHMARKS.md, "Data".)
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"expected points of shape (n, 3), got {pts.shape}")
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(-1)
    if R.shape != (3, 3):
        raise ValueError(f"expected R of shape (3, 3), got {R.shape}")
    if t.shape != (3,):
        raise ValueError(f"expected t of shape (3,), got {np.shape(t)}")
    for name, val in (("h", h), ("w", w)):
        if not isinstance(val, int | np.integer) or val <= 0:
            raise ValueError(f"expected {name} to be a positive int, got {val!r}")
    cam = pts @ R.T + t
    rng = np.linalg.norm(cam, axis=-1)
    keep = np.isfinite(rng) & (rng > min_range)
    cam, rng = cam[keep], rng[keep]
    elev = np.arctan2(cam[:, 2], np.linalg.norm(cam[:, :2], axis=-1))
    azim = np.arctan2(cam[:, 1], cam[:, 0])
    row = (np.pi / 2 - elev) * h / np.pi - 0.5
    col = (np.pi - azim) * w / (2 * np.pi) - 0.5
    r = np.clip(np.rint(row), 0, h - 1).astype(np.int64)
    c = np.mod(np.rint(col), w).astype(np.int64)
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, r * w + c, rng)
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(h, w).astype(np.float32)


def out_of_room(points, position, *, q: float = 0.05) -> bool:
    """The original's filter: is ``position (3,)`` outside the q–(1−q) quantile box of ``points``?

    Quantiles are taken as the original does (sorted values at ``int(n q)`` and
    ``int(n (1 − q))``), with strict inequalities.
    """
    pts = np.asarray(points, np.float64)
    pos = np.asarray(position, np.float64).reshape(-1)
    n = len(pts)
    if n == 0:
        return True
    srt = np.sort(pts, axis=0)
    lo, hi = srt[int(n * q)], srt[min(int(n * (1 - q)), n - 1)]
    return not bool(np.all((lo < pos) & (pos < hi)))


def _read_numbers(path: str | Path, what: str, missing: str) -> tuple[Path, np.ndarray]:
    """``path`` and its whitespace numbers as a 2-d float64 array; :class:`BadFileError`
    (``"<path>: <missing> not found"``, ``"<path>: unreadable <what> (...)"``) otherwise."""
    path = Path(path)
    if not path.is_file():
        raise BadFileError(f"{path}: {missing} not found")
    try:
        return path, np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise BadFileError(f"{path}: unreadable {what} ({err})") from err


def read_pose(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A 3×4 ``[R₀ | t₀]`` text file → our ``(R, t)`` (``R = R₀``, ``t = −R₀ t₀``)."""
    path, m = _read_numbers(path, "pose", "pose file")
    if m.shape != (3, 4):
        raise BadFileError(f"{path}: expected a 3×4 pose matrix, got shape {m.shape}")
    R0, t0 = m[:, :3], m[:, 3]
    return R0, -R0 @ t0


def read_pointcloud(path: str | Path) -> np.ndarray:
    """Whitespace text ``x y z [r g b]`` → ``(n, 3)`` float64 points."""
    path, data = _read_numbers(path, "point cloud", "point cloud")
    if data.ndim != 2 or data.shape[1] < 3 or len(data) == 0:
        raise BadFileError(f"{path}: expected rows of x y z [r g b], got shape {data.shape}")
    return data[:, :3]


class OmniScenesDataset(FileDataset):
    """OmniScenes-style panoramas; depth rendered from the room cloud per panorama.

    Args:
        root: the folder holding ``<split>_pano``, ``<split>_pose`` and ``pcd``.
        h, w: output size; depth is rendered directly at ``(h, w)``.
        split: OmniScenes' own split, the ``<split>_pano`` folder: e.g. ``"turtlebot"``
            (the supplement's split). The command line calls it ``--omniscenes-split``,
            apart from ``--split``, the offline training fraction.
        rooms: keep only these ``<roomtype>_<roomno>`` rooms.
        filter_out_of_room: drop panoramas whose camera centre lies outside the room
            cloud's 5–95 % quantile box (the original's filter; off by default).
        min_depth, max_depth: the valid depth range, metres (:mod:`jpanocal.data.validity`).
    """

    name = "omniscenes"

    def _scan(
        self,
        root: Path,
        *,
        split: str = "turtlebot",
        rooms: Sequence[str] | None = None,
        filter_out_of_room: bool = False,
    ) -> None:
        pano_dir = root / f"{split}_pano"
        if not pano_dir.is_dir():
            found = sorted(p.name[: -len("_pano")] for p in root.glob("*_pano") if p.is_dir())
            have = f"; splits here: {', '.join(found)} (--omniscenes-split)" if found else ""
            raise BadFileError(
                f"{pano_dir}: missing (expected {root}/{split}_pano/<video>/*.jpg){have}"
            )
        self.split, self.filter_out_of_room = split, filter_out_of_room
        self._cloud_cache: tuple[Path, np.ndarray] | None = None

        def videos():
            for video in sorted(p for p in pano_dir.iterdir() if p.is_dir()):
                parts = video.name.split("_")
                if len(parts) < 3 or not parts[2].isdigit():
                    self._bad_file(
                        BadFileError(
                            f"{video}: video folder name should read "
                            "<prefix>_<roomtype>_<roomno>[_...]"
                        )
                    )
                    continue
                room = f"{parts[1]}_{parts[2]}"
                if rooms is not None and room not in rooms:
                    continue
                for img in sorted(
                    p for p in video.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png")
                ):
                    yield parts, room, img

        def entry(item: tuple[list[str], str, Path]) -> Entry:
            parts, room, img = item
            video = img.parent
            files = {
                "rgb": img,
                "pose": root / f"{split}_pose" / video.name / f"{img.stem}.txt",
                "pcd": root / "pcd" / f"{room}.txt",
            }
            meta = {
                "room_type": parts[1],
                "video": video.name,
                "dataset": self.name,
                "split": split,
            }
            return Entry(f"{video.name}/{img.stem}", room, files, meta)

        empty = f"{pano_dir}: empty dataset, no panoramas"
        self._collect(videos(), entry, empty=empty)
        if filter_out_of_room:  # a second pass, over the panoramas found
            found, self.entries = self.entries, []
            self._collect(found, self._in_room, empty=empty)

    def _in_room(self, entry: Entry) -> Entry | None:
        """``entry``, or None when its camera centre lies outside the room cloud's box."""
        R, t = read_pose(entry.files["pose"])
        return None if out_of_room(self._cloud(entry.files["pcd"]), -R.T @ t) else entry

    def _cloud(self, path: Path) -> np.ndarray:
        # Panoramas are sorted by room, so one cached cloud serves a whole video.
        if self._cloud_cache is None or self._cloud_cache[0] != path:
            self._cloud_cache = (path, read_pointcloud(path))
        return self._cloud_cache[1]

    def _read(self, entry: Entry):
        image = read_rgb(entry.files["rgb"])
        R, t = read_pose(entry.files["pose"])
        cloud = self._cloud(entry.files["pcd"])
        # Depth is rendered at the output size; resize the image to its own size first
        # so that the size check of ``load`` compares like with like.
        from jpanocal.data.io import resize_rgb

        image = resize_rgb(image, self.h, self.w)
        depth = depth_from_pointcloud(cloud, R, t, self.h, self.w)
        return image, depth, {"R": R, "t": t, "position": -R.T @ t}
