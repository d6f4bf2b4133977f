"""The job behind ``jpanocal predict``: depth, as files, for every panorama of a folder.

The input is one image path, a flat folder of ``.png``/``.jpg``/``.jpeg`` panoramas, or a
folder with an ``rgb/`` subfolder (the ``folder`` layout; ``rgb/`` wins when it holds
images). Every image must be a 2:1 equirectangular panorama; it is resized (area
anti-aliasing, :func:`jpanocal.data.io.resize_rgb`) to the model's input size ``(h, w)``,
and the depth is written **at that size**, not at the input's. For ``<stem>.png``:

* ``<stem>_depth.npy``: ``(h, w)`` float32 metres, Euclidean ray length, 0 = invalid;
* ``<stem>_depth.png``: uint16 in units of 1/512 m, 65535 = missing (0, or beyond
  65534/512 ≈ 128 m): :func:`jpanocal.data.io.write_depth_png`, read back in metres by
  :func:`jpanocal.data.io.read_depth_png`. The encoding is also recorded in
  ``predict.json`` (``depth_png``), the folder's sidecar;
* ``<stem>.ply`` (optional): the valid pixels as a coloured point cloud, binary
  little-endian PLY, ``x y z`` float32 metres in the panorama frame of
  :mod:`jpanocal.equirect` (Z up, :func:`jpanocal.equirect.backproject`) and
  ``red green blue`` uchar from the resized image;
* ``predict.json``: checkpoint, size, versions, batch size, devices, the per-file list
  and the seconds taken.

Every user error is a ``ValueError`` or ``FileNotFoundError`` with one line of text
(``cli.main`` prints it and exits with status 2).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import ArrayLike, Float, UInt8

from jpanocal.data.io import (
    DEPTH_MISSING,
    DEPTH_UNITS_PER_METRE,
    BadFileError,
    batched,
    read_rgb,
    resize_rgb,
    write_depth_png,
)
from jpanocal.resolution import DEFAULT_SIZE, job_size, native_size, resolve_size

__all__ = [
    "DEFAULT_SIZE",
    "IMAGE_EXTENSIONS",
    "check_panoramas",
    "list_images",
    "native_size",
    "point_cloud",
    "predict_folder",
    "resolve_size",
    "run_predict",
    "write_ply",
]

log = logging.getLogger("jpanocal.predict")

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")

_PathLike = str | os.PathLike


def _images_in(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    )


def list_images(path: _PathLike) -> list[Path]:
    """The panoramas at ``path``: the image itself, or a folder's images in name order.

    A folder's ``rgb/`` subfolder is used when it holds images (the ``folder`` layout),
    otherwise the folder's own images; subfolders are not searched further. Raises
    ``FileNotFoundError`` for a missing path and ``ValueError`` when nothing is found or
    two images share a stem (their outputs would collide).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such image or folder: {path}")
    if path.is_file():
        if path.suffix.lower() not in IMAGE_EXTENSIONS:
            raise ValueError(f"{path}: expected an image ({', '.join(IMAGE_EXTENSIONS)})")
        return [path]
    rgb = path / "rgb"
    images = _images_in(rgb) if rgb.is_dir() else []
    images = images or _images_in(path)
    if not images:
        exts = "/".join(f"*{e}" for e in IMAGE_EXTENSIONS)
        raise ValueError(f"no images found in {path} (looked for {exts} there and in rgb/)")
    stems: dict[str, Path] = {}
    for p in images:
        if p.stem in stems:
            raise ValueError(f"two images share the stem {p.stem!r}: {stems[p.stem]} and {p}")
        stems[p.stem] = p
    return images


def check_panoramas(
    paths: Sequence[_PathLike], *, allow_aspect: bool = False
) -> list[tuple[int, int]]:
    """``(H, W)`` of each image, read from its header only (nothing is decoded).

    Raises ``BadFileError`` (a ``ValueError``) naming the first file that is unreadable
    or, unless ``allow_aspect``, is not a 2:1 equirectangular panorama (``W == 2 H``);
    with ``allow_aspect`` such an image is resampled to the model's 2:1 size.
    """
    from PIL import Image, UnidentifiedImageError

    sizes = []
    for p in paths:
        try:
            with Image.open(p) as im:
                width, height = im.size
        except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as err:
            raise BadFileError(f"{p}: unreadable image ({type(err).__name__})") from None
        if width != 2 * height and not allow_aspect:
            raise BadFileError(
                f"{p}: expected a 2:1 equirectangular panorama (width = 2 × height), "
                f"got {height}×{width} (h×w); --allow-aspect resamples it"
            )
        sizes.append((height, width))
    return sizes


def point_cloud(
    depth: Float[ArrayLike, "h w"], image: Float[ArrayLike, "h w 3"]
) -> tuple[Float[np.ndarray, "n 3"], UInt8[np.ndarray, "n 3"]]:
    """The valid pixels of ``depth`` as points (metres, :func:`equirect.backproject`, in
    row-major pixel order) and their colours (``image`` in [0, 1] as uint8, rounded)."""
    from jpanocal import equirect

    depth = np.asarray(depth, np.float32)
    image = np.asarray(image, np.float32)
    if image.shape != depth.shape + (3,):
        raise ValueError(f"expected image of shape {depth.shape + (3,)}, got {image.shape}")
    _, mask = equirect.valid_depth(depth)
    mask = np.asarray(mask)
    points = np.asarray(equirect.backproject(depth))[mask]
    colors = np.clip(np.round(image[mask].astype(np.float64) * 255.0), 0, 255)
    return points.astype(np.float32), colors.astype(np.uint8)


def write_ply(
    path: _PathLike, points: Float[ArrayLike, "n 3"], colors: UInt8[ArrayLike, "n 3"]
) -> Path:
    """A binary little-endian PLY of ``n`` vertices: ``x y z`` float32, ``red green blue``
    uchar (the layout that Open3D, MeshLab and CloudCompare read)."""
    points = np.asarray(points)
    colors = np.asarray(colors)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected points of shape (n, 3), got {points.shape}")
    if colors.shape != points.shape or colors.dtype != np.uint8:
        raise ValueError(
            f"expected colors of shape {points.shape} and dtype uint8, "
            f"got {colors.shape} {colors.dtype}"
        )
    layout = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    layout += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(points), dtype=layout)
    for i, axis in enumerate("xyz"):
        vertices[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = colors[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment jpanocal predict: metres, panorama frame, Z up\n"
        f"element vertex {len(points)}\n"
        + "".join(f"property {'float' if n in 'xyz' else 'uchar'} {n}\n" for n, _ in layout)
        + "end_header\n"
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())
    return path


def predict_folder(
    model: Any,
    variables: Mapping[str, Any],
    paths: Sequence[_PathLike],
    *,
    out: _PathLike,
    h: int,
    w: int,
    batch_size: int = 4,
    ply: bool = False,
    progress: bool = True,
    devices: Sequence[Any] | None = None,
    allow_aspect: bool = False,
    upright: Mapping[str, Any] | None = None,
    clean: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Predict and write the depth of every image of ``paths`` into ``out``.

    Images are read ``batch_size`` at a time (one batch in memory), resized to
    ``(h, w)`` and run through :func:`jpanocal.calibrate.predict_sharded`, sharded over
    ``devices`` (default ``jax.devices()``). The outputs are named after each input's
    stem (module docstring). Returns one record per image: input, its size, the files
    written, the fraction of valid pixels and the median valid depth.

    ``upright`` (a network calibrated by ``ours``: its ``meta["upright"]``,
    ``{"iterations", "threshold"}``): each image is levelled where the network reads its
    camera as tilted, and its depth rotated back
    (:func:`jpanocal.calibrate.predict_levelled`); the record adds the estimated
    ``tilt`` and whether it was ``levelled``. ``clean`` (a network calibrated by ``ours``
    whose noise gate fired: ``calibrate.shallow_bn.clean_choice`` of its meta): each image
    is predicted with the statistics its own noise verdict asks for
    (:func:`jpanocal.calibrate.predict_chosen`); the record adds whether it read ``noisy``.
    """
    from jpanocal.calibrate import predict_chosen

    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"expected batch_size to be a positive int, got {batch_size!r}")
    paths = [Path(p) for p in paths]
    sizes = check_panoramas(paths, allow_aspect=allow_aspect)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"expected --out to be a folder, got the file {out}")
    out.mkdir(parents=True, exist_ok=True)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), desc="predict", unit="pano")
    records: list[dict[str, Any]] = []
    for batch in batched(list(zip(paths, sizes, strict=True)), batch_size):
        images = np.stack([resize_rgb(read_rgb(p), h, w) for p, _ in batch])
        depths, infos = predict_chosen(
            model,
            variables,
            images,
            upright=upright,
            clean=clean,
            batch_size=batch_size,
            devices=devices,
        )
        for (path, size), image, depth, info in zip(batch, images, depths, infos, strict=True):
            records.append(_write_outputs(out, path, size, image, depth, ply=ply) | info)
        if bar is not None:
            bar.update(len(batch))
    if bar is not None:
        bar.close()
    return records


def _write_outputs(out: Path, path: Path, size, image, depth, *, ply: bool) -> dict[str, Any]:
    depth = np.asarray(depth, np.float32)
    npy, png = out / f"{path.stem}_depth.npy", out / f"{path.stem}_depth.png"
    np.save(npy, depth)
    write_depth_png(png, depth)
    valid = np.isfinite(depth) & (depth > 0)
    record: dict[str, Any] = {
        "input": str(path),
        "input_size": list(size),
        "npy": str(npy),
        "png": str(png),
        "ply": None,
        "valid_fraction": float(valid.mean()),
        "median_depth": float(np.median(depth[valid])) if valid.any() else None,
    }
    if ply:
        points, colors = point_cloud(depth, image)
        record["ply"] = str(write_ply(out / f"{path.stem}.ply", points, colors))
        record["points"] = len(points)
    return record


def run_predict(
    data: _PathLike,
    *,
    checkpoint: str,
    out: _PathLike,
    h: int | None = None,
    w: int | None = None,
    batch_size: int = 4,
    ply: bool = False,
    progress: bool = True,
    printer: Any = print,
    allow_aspect: bool = False,
    overwrite: bool = False,
) -> dict[str, Any]:
    """List, check, predict and write (:func:`predict_folder`), then ``predict.json``;
    returns its contents. Errors in the input are found before the model runs.

    ``allow_aspect``: resample images that are not 2:1 instead of refusing them.
    ``overwrite``: write into an ``out`` that holds an earlier run (its ``predict.json``);
    without it such a folder is refused before anything is read.
    """
    import jax

    from jpanocal import pipeline

    t0 = time.perf_counter()
    earlier = Path(out) / "predict.json"
    if earlier.exists() and not overwrite:
        raise ValueError(
            f"{out} holds an earlier predict run ({earlier.name}); pass --overwrite to "
            "replace its files, or choose another --out"
        )
    paths = list_images(data)
    sizes = check_panoramas(paths, allow_aspect=allow_aspect)
    odd = [p for p, (ih, iw) in zip(paths, sizes, strict=True) if iw != 2 * ih]
    if odd:
        printer(
            f"warning: {len(odd)} panorama(s) are not 2:1 and are resampled to the model's "
            f"size (--allow-aspect), the first {odd[0]}"
        )
    model, variables, meta = pipeline.load_model(checkpoint)
    h, w = job_size(meta, h=h, w=w, doing="predicting")
    variables, meta = pipeline.at_size(checkpoint, variables, meta, (h, w))
    native = native_size(meta)
    pipeline.check_compatible(model, variables, h, w)
    setting = pipeline.prediction_setting(meta, h, w, doing="predicting")
    upright, clean = setting["upright"], setting["clean"]
    t_load = time.perf_counter() - t0
    records = predict_folder(
        model,
        variables,
        paths,
        out=out,
        h=h,
        w=w,
        batch_size=batch_size,
        ply=ply,
        progress=progress,
        allow_aspect=allow_aspect,
        upright=upright,
        clean=clean,
    )
    total = time.perf_counter() - t0
    summary = {
        "checkpoint": checkpoint,
        "data": str(data),
        "size": [h, w],
        "native_size": list(native),
        # The BatchNorm statistics that ran (models.pretrained); None for an orbax checkpoint
        # that does not record them.
        "batch_stats_size": meta.get("batch_stats_size"),
        # A network calibrated by ours levels tilted cameras (calibrate.predict_levelled).
        "upright": upright,
        # A network calibrated by ours whose noise gate fired predicts each image with the
        # statistics its own verdict asks for (calibrate.predict_chosen); the thresholds.
        "noise_gate": None
        if clean is None
        else {k: clean[k] for k in ("threshold", "impulse_threshold")},
        "batch_size": batch_size,
        "devices": [str(d) for d in jax.devices()],
        "depth_png": {
            "dtype": "uint16",
            "units_per_metre": DEPTH_UNITS_PER_METRE,
            "missing": DEPTH_MISSING,
            "read_with": "jpanocal.data.io.read_depth_png",
        },
        "files": records,
        "seconds": {"load": t_load, "predict": total - t_load, "total": total},
        "versions": pipeline.versions(),
    }
    out = Path(out)
    (out / "predict.json").write_text(json.dumps(summary, indent=2))
    printer(
        f"wrote the depth of {len(records)} panorama(s) at {h}×{w} to {out} "
        f"({total:.1f} s, {len(jax.devices())} device(s))"
    )
    return summary
