"""Room sampling and dataset generation for the synthetic world (NumPy on the host).

* the per-domain sampling ranges (``_Style``, ``_STYLES``) and colour palettes;
* ``_furniture`` (box furniture against walls or free-standing), ``_openings`` (doors,
  windows, open doorways as recess boxes) and free camera positions (``_free``);
* ``_sample_once``, one raw draw, and :func:`sample_room`, which redraws rooms whose
  mean log depth falls outside the domain's :data:`~jpanocal.data.synthetic.rooms.LOG_DEPTH_RANGE`;
* :func:`make_panoramas` (render rooms in memory, with the domain shift applied) and
  :func:`make_dataset` (write them to disk in the Stanford2D3D layout).

Sampling runs in NumPy from a generator seeded by the key's data: deterministic given
a seed, and not traceable.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jpanocal import _validate as v
from jpanocal._signature import forwards_to
from jpanocal.data.io import Panorama, write_depth_png, write_rgb
from jpanocal.data.synthetic.rooms import (
    _ROOM_FACES,
    CHECKS,
    DOMAINS,
    GLASS,
    LOG_DEPTH_RANGE,
    MAX_BOXES,
    MAX_OPENINGS,
    N_LIGHTS,
    N_SURFACES,
    PHOTOMETRIC_DOMAINS,
    PLAIN,
    POSTER,
    SOURCE,
    STRIPES,
    TILES,
    WOOD,
    RoomSpec,
    box_room,
)
from jpanocal.data.synthetic.shading import render_depth_jit, render_jit

__all__ = ["make_dataset", "make_panoramas", "sample_room"]

# ----------------------------------------------------------------------------
# Domains and room sampling (NumPy on the host, seeded from the key)
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Style:
    """Sampling ranges of one domain's geometry and look."""

    room_types: tuple[str, ...]
    width: tuple[float, float]  # x extent
    length: tuple[float, float]  # y extent
    height: tuple[float, float]
    cam_height: tuple[float, float]
    n_boxes: tuple[int, int]
    furniture: str  # "A": low wide (tables, beds, cabinets); "B": tall slim shelves, stools
    wall_families: tuple[int, ...]
    floor_families: tuple[int, ...]
    box_families: tuple[int, ...]
    palette: str  # "warm" or "cool"
    light: tuple[float, float] = (1.6, 2.2)
    ambient: tuple[float, float] = (0.22, 0.32)
    corridor: bool = False  # hallways: one long axis


# The source domain has Matterport-like variety (issue 14): footprints about 2.5–12 m,
# ceilings 2.3–4.5 m, cameras at 1.0–1.7 m, furniture and doors of real sizes, so that
# mean ln D spans about 0.1–1.0 and the network can learn scale cues. The target
# geometric domains sit clearly outside it: ``large`` above (mean ln D ≥ 1.3, mostly a
# wider footprint), ``small`` below (≤ −0.1), ``low_camera`` at a robot's height.
_STYLE_SOURCE = _Style(
    room_types=("office", "conferenceRoom", "lounge", "bedroom", "openspace"),
    width=(2.5, 7.0),
    length=(3.0, 12.0),
    height=(2.3, 4.5),
    cam_height=(1.0, 1.7),
    n_boxes=(0, 8),
    furniture="A",
    wall_families=(PLAIN, STRIPES, POSTER),
    floor_families=(CHECKS, PLAIN),
    box_families=(PLAIN, CHECKS, STRIPES),
    palette="warm",
)

_STYLES = {
    SOURCE: _STYLE_SOURCE,
    "dataset": dataclasses.replace(
        _STYLE_SOURCE,
        furniture="B",
        wall_families=(TILES, WOOD, CHECKS),
        floor_families=(WOOD, TILES),
        box_families=(WOOD, TILES),
        palette="cool",
    ),
    "large": dataclasses.replace(
        _STYLE_SOURCE,
        room_types=("concourse", "auditorium", "lobby"),
        width=(16.0, 30.0),
        length=(18.0, 40.0),
        height=(5.0, 9.0),
        cam_height=(1.0, 1.7),
        n_boxes=(0, 8),
    ),
    "small": dataclasses.replace(
        _STYLE_SOURCE,
        room_types=("WC", "pantry", "storage", "copyRoom"),
        width=(0.75, 1.15),
        length=(0.85, 1.3),
        height=(1.9, 2.2),
        cam_height=(0.9, 1.2),
        n_boxes=(0, 3),
    ),
    # A robot's camera (the paper's OmniScenes TurtleBot captures): source rooms seen
    # from 0.4–0.7 m.
    "low_camera": dataclasses.replace(_STYLE_SOURCE, cam_height=(0.4, 0.7)),
}
_STYLES["rotation"] = _STYLE_SOURCE
for _d in PHOTOMETRIC_DOMAINS:
    _STYLES[_d] = _STYLE_SOURCE


def _light_scale(width: float, length: float) -> float:
    """Light intensity relative to a 4 m room: the falloff is ~1/d², so wider rooms get
    brighter lamps (linear in the footprint's side), as real large rooms have more light."""
    return max(1.0, math.sqrt(width * length) / 4.0)


def _palette(rng: np.random.Generator, palette: str, n: int) -> np.ndarray:
    """``n`` colours (linear RGB) from a warm (beige/wood/red) or cool (grey/blue/green) range."""
    if palette == "warm":
        base = np.array([0.75, 0.62, 0.48])
        jitter = rng.uniform([-0.25, -0.25, -0.25], [0.2, 0.2, 0.15], (n, 3))
    else:
        base = np.array([0.52, 0.62, 0.70])
        jitter = rng.uniform([-0.25, -0.25, -0.2], [0.15, 0.2, 0.25], (n, 3))
    bright = rng.uniform(0.55, 1.15, (n, 1))
    return np.clip((base + jitter) * bright, 0.05, 0.95).astype(np.float32)


def _seed_from_key(key) -> np.random.Generator:
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    words = np.asarray(key, dtype=np.uint32).ravel().tolist()
    return np.random.default_rng(words)


# The furniture kinds of each style (``_Style.furniture``): (smallest, largest) size
# (x, y, z) in metres, drawn uniformly in between.
_FURNITURE = {
    "A": {
        "table": ([0.8, 0.6, 0.7], [1.8, 1.2, 0.78]),
        "bed": ([1.0, 1.8, 0.4], [1.6, 2.1, 0.6]),
        "cabinet": ([0.5, 0.4, 0.8], [1.4, 0.6, 1.2]),
        "sofa": ([1.4, 0.7, 0.7], [2.2, 0.9, 0.9]),
    },
    "B": {
        "shelf": ([0.6, 0.3, 1.6], [1.2, 0.45, 2.1]),
        "stool": ([0.3, 0.3, 0.4], [0.45, 0.45, 0.7]),
        "locker": ([0.4, 0.4, 1.7], [0.6, 0.6, 2.0]),
        "desk": ([1.0, 0.5, 0.72], [1.6, 0.7, 0.76]),
    },
}


def _furniture(rng, style: _Style, lo, hi, n):
    """``n`` axis-aligned boxes against walls or free-standing, inside the room."""
    boxes = []
    size = hi - lo
    kinds = _FURNITURE[style.furniture]
    for _ in range(n * 4):  # a few tries per item; overlapping boxes are allowed
        if len(boxes) == n:
            break
        dims = kinds[rng.choice(list(kinds))]
        d = rng.uniform(dims[0], dims[1])
        d[2] = min(d[2], size[2] - 0.3)
        if rng.random() < 0.5:
            d[:2] = d[1::-1]
        d[:2] = np.minimum(d[:2], size[:2] * 0.6)
        if rng.random() < 0.6:  # against a wall
            c = rng.uniform(lo[:2] + d[:2] / 2, hi[:2] - d[:2] / 2)
            ax = rng.integers(2)
            c[ax] = lo[ax] + d[ax] / 2 + 0.02 if rng.random() < 0.5 else hi[ax] - d[ax] / 2 - 0.02
        else:
            c = rng.uniform(
                lo[:2] + d[:2] / 2 + 0.3,
                np.maximum(hi[:2] - d[:2] / 2 - 0.3, lo[:2] + d[:2] / 2 + 0.3),
            )
        b_lo = np.array([c[0] - d[0] / 2, c[1] - d[1] / 2, lo[2]])
        b_hi = np.array([c[0] + d[0] / 2, c[1] + d[1] / 2, lo[2] + d[2]])
        boxes.append((np.maximum(b_lo, lo), np.minimum(b_hi, hi)))
    return boxes


def _openings(rng, lo, hi, large: bool):
    """Doors (open: a corridor stub beyond the wall; closed: a shallow recess) and windows."""
    out = []
    n = rng.integers(1, MAX_OPENINGS + 1)
    used: list[tuple[int, int, float, float]] = []
    for _ in range(n * 4):
        if len(out) == n:
            break
        ax = int(rng.integers(2))  # the wall's normal axis (x or y)
        side = int(rng.integers(2))
        other = 1 - ax
        kind = rng.choice(["open_door", "closed_door", "window"], p=[0.35, 0.3, 0.35])
        width = rng.uniform(0.8, 1.0) if kind != "window" else rng.uniform(0.8, 1.8)
        span = hi[other] - lo[other]
        if span < width + 0.3:
            continue
        start = rng.uniform(lo[other] + 0.15, hi[other] - width - 0.15)
        if any(
            u_ax == ax and u_side == side and start < e + 0.1 and start + width > s - 0.1
            for u_ax, u_side, s, e in used
        ):
            continue
        if kind == "window":
            z0, z1 = rng.uniform(0.8, 1.0), min(hi[2] - 0.25, rng.uniform(1.9, 2.3))
            depth = rng.uniform(0.12, 0.3)
        else:
            z0, z1 = lo[2], min(hi[2] - 0.1, rng.uniform(2.0, 2.2))
            depth = (
                rng.uniform(1.0, 3.0 if large else 2.0)
                if kind == "open_door"
                else rng.uniform(0.04, 0.08)
            )
        o_lo, o_hi = np.array(lo, float), np.array(hi, float)
        o_lo[other], o_hi[other] = start, start + width
        o_lo[2], o_hi[2] = z0, z1
        wall = hi[ax] if side else lo[ax]
        # The recess overlaps the wall by 1 cm so that wall hits inside it are "inside".
        o_lo[ax], o_hi[ax] = (wall - 0.01, wall + depth) if side else (wall - depth, wall + 0.01)
        used.append((ax, side, start, start + width))
        out.append((o_lo, o_hi, str(kind)))
    return out


def _free(p, boxes, lo, hi, margin=0.3):
    if np.any(p[:2] < lo[:2] + margin) or np.any(p[:2] > hi[:2] - margin):
        return False
    return all(
        not (np.all(p >= b_lo - margin) and np.all(p <= b_hi + margin)) for b_lo, b_hi in boxes
    )


# Free space kept around a camera (walls and furniture): large scenes keep the camera
# away from the walls, as a person standing in a hallway or lobby would.
_CAMERA_MARGIN = {"small": 0.25, "large": 2.0}


def _sample_once(rng: np.random.Generator, domain: str, n_cameras: int) -> RoomSpec:
    style = _STYLES[domain]
    f32 = np.float32
    room_type = str(rng.choice(style.room_types))
    W, L, H = rng.uniform(*style.width), rng.uniform(*style.length), rng.uniform(*style.height)
    if room_type == "concourse":  # long, with a high ceiling
        W, L = rng.uniform(12.0, 18.0), rng.uniform(40.0, 60.0)
    lo = np.array([-W / 2, -L / 2, 0.0])
    hi = np.array([W / 2, L / 2, H])
    n_boxes = int(rng.integers(style.n_boxes[0], style.n_boxes[1] + 1))
    if room_type == "concourse":
        n_boxes = min(n_boxes, 2)
    boxes = _furniture(rng, style, lo, hi, n_boxes)
    openings = _openings(rng, lo, hi, large=domain == "large")

    cams = []
    for _ in range(2000):
        if len(cams) == n_cameras:
            break
        p = np.array([*rng.uniform(lo[:2], hi[:2]), rng.uniform(*style.cam_height)])
        if _free(p, boxes, lo, hi, margin=_CAMERA_MARGIN.get(domain, 0.35)):
            cams.append(p)
    if len(cams) < n_cameras:  # crowded room: drop furniture and use the centre area
        boxes = boxes[: len(boxes) // 2]
        while len(cams) < n_cameras:
            cams.append(
                np.array([*rng.uniform(lo[:2] * 0.3, hi[:2] * 0.3), np.mean(style.cam_height)])
            )
    if domain == "rotation":
        from jpanocal.poses import rotation_from_ypr

        rots = []
        for _ in cams:
            yaw = rng.uniform(-math.pi, math.pi)
            pitch, roll = rng.uniform(-math.pi / 8, math.pi / 8, 2)
            rots.append(np.asarray(rotation_from_ypr(yaw, pitch=pitch, roll=roll), f32))
        cam_rot = np.stack(rots)
    else:
        cam_rot = np.broadcast_to(np.eye(3, dtype=f32), (len(cams), 3, 3)).copy()

    spec = box_room(
        lo, hi, cams, boxes=boxes, openings=[(a, b) for a, b, _ in openings], rotations=cam_rot
    )
    # Textures.
    fam = np.empty(N_SURFACES, np.int32)
    wall_fam = rng.choice(style.wall_families)
    fam[:4] = [
        wall_fam if rng.random() < 0.7 else rng.choice(style.wall_families) for _ in range(4)
    ]
    fam[4] = rng.choice(style.floor_families)
    fam[5] = PLAIN
    fam[_ROOM_FACES : _ROOM_FACES + MAX_BOXES] = rng.choice(style.box_families, MAX_BOXES)
    c1 = _palette(rng, style.palette, N_SURFACES)
    c2 = np.clip(c1 * rng.uniform(0.45, 0.8, (N_SURFACES, 1)), 0, 1).astype(f32)
    c1[5] = np.clip(0.85 + rng.uniform(-0.05, 0.05, 3), 0, 1)  # light ceilings
    if fam[4] == CHECKS:
        c2[4] = np.clip(c1[4] * 0.35, 0, 1)
    scale = rng.uniform(0.25, 0.6, N_SURFACES).astype(f32)
    scale[4] = rng.uniform(0.3, 0.6)
    param = np.zeros((N_SURFACES, 4), f32)
    # Stripe angle: mostly 0 (phase along u: vertical stripes on walls, the usual
    # wallpaper), sometimes horizontal.
    param[:, 0] = np.where(rng.random(N_SURFACES) < 0.8, 0.0, math.pi / 2)
    for s in range(4):
        ax = s // 2
        other = 1 - ax
        u0 = rng.uniform(lo[other] + 0.2, max(hi[other] - 1.4, lo[other] + 0.3))
        param[s] = (
            param[s]
            if fam[s] != POSTER
            else [u0, rng.uniform(1.0, 1.4), rng.uniform(0.6, 1.2), rng.uniform(0.5, 0.9)]
        )
    base = _ROOM_FACES + MAX_BOXES
    for j, (_, _, kind) in enumerate(openings):
        if kind == "window":
            fam[base + j] = GLASS
            c1[base + j] = np.array([0.82, 0.9, 0.98]) * rng.uniform(0.85, 1.0)
            c2[base + j] = [0.2, 0.2, 0.2]
        elif kind == "closed_door":
            fam[base + j] = WOOD
            c1[base + j], c2[base + j] = [0.55, 0.36, 0.2], [0.35, 0.22, 0.12]
            scale[base + j] = 0.5
        else:  # the corridor beyond an open doorway
            fam[base + j] = PLAIN
            c1[base + j] = c1[0] * 0.8
    for j in range(len(openings), MAX_OPENINGS):
        fam[base + j] = PLAIN
    # Lights: one or two near the ceiling, the second weaker.
    n_lights = int(rng.integers(1, N_LIGHTS + 1))
    lpos = np.stack(
        [np.array([*rng.uniform(lo[:2] * 0.6, hi[:2] * 0.6), H - 0.15]) for _ in range(N_LIGHTS)]
    )
    lint = np.array([rng.uniform(*style.light), rng.uniform(0.3, 0.7) * style.light[0]])
    lint *= _light_scale(W, L)
    lint[n_lights:] = 0.0
    return dataclasses.replace(
        spec,
        tex_family=fam,
        tex_c1=c1.astype(f32),
        tex_c2=c2.astype(f32),
        tex_scale=scale.astype(f32),
        tex_param=param,
        tex_seed=rng.integers(0, 2**31 - 1, N_SURFACES).astype(np.int32),
        light_pos=lpos.astype(f32),
        light_intensity=lint.astype(f32),
        ambient=np.asarray(rng.uniform(*style.ambient), f32),
        domain=domain,
        room_type=room_type,
    )


def _check_domain(domain: str) -> None:
    if domain not in DOMAINS:
        raise ValueError(f"expected domain in {DOMAINS}, got {domain!r}")


def _mean_log_depths(spec: RoomSpec, h: int = 16, w: int = 32) -> np.ndarray:
    """``mean(ln D)`` per camera (every ray hits a surface, so every pixel is valid)."""
    return np.array(
        [
            float(jnp.mean(jnp.log(render_depth_jit(spec, i, h=h, w=w))))
            for i in range(spec.n_cameras)
        ]
    )


def sample_room(
    key: jax.Array, domain: str, *, n_cameras: int = 4, max_tries: int = 50
) -> RoomSpec:
    """Draw a room of ``domain`` with ``n_cameras`` cameras in free space, from ``key``.

    The geometry ranges of each domain are chosen so that the mean log depth of its
    panoramas lies in :data:`LOG_DEPTH_RANGE`; the room outside that band (at
    16×32, for every camera) is redrawn (at most ``max_tries`` times), so the band is a
    guarantee. Sampling runs in NumPy from a generator seeded by the key's data, so it
    is deterministic and not traceable (call it outside ``jit``).
    """
    _check_domain(domain)
    if not isinstance(n_cameras, int) or n_cameras < 1:
        raise ValueError(f"expected n_cameras to be a positive int, got {n_cameras!r}")
    rng = _seed_from_key(key)
    lo, hi = LOG_DEPTH_RANGE[domain]
    spec = None
    for _ in range(max_tries):
        spec = _sample_once(rng, domain, n_cameras)
        m = _mean_log_depths(spec)
        if np.all((m > lo) & (m < hi)):
            return spec
    logging.getLogger("jpanocal.data").warning(
        "sample_room(%s): no room in the log-depth band %s after %d tries",
        domain,
        (lo, hi),
        max_tries,
    )
    return spec


def _apply_shift(key, image, domain):
    if domain not in PHOTOMETRIC_DOMAINS:
        return image
    from jpanocal import shifts

    return shifts.apply_shift(key, image, domain)


def make_panoramas(
    domain: str,
    *,
    n_rooms: int,
    cameras_per_room: int = 4,
    h: int = 256,
    w: int = 512,
    seed: int = 0,
    samples: int = 4,
    progress: bool = False,
) -> list[Panorama]:
    """Render ``n_rooms × cameras_per_room`` panoramas of ``domain`` in memory.

    Deterministic in ``seed``: room ``i`` is drawn from ``fold_in(key(seed), i)``, so the
    first rooms do not depend on ``n_rooms``. Photometric domains render source rooms
    and apply :func:`jpanocal.shifts.apply_shift` with a key derived from the room's.
    Rooms are named ``<roomtype>_<i>`` (Stanford2D3D style); camera ids are unique.
    """
    _check_domain(domain)
    v.check_size(h, w)
    out = []
    it = range(n_rooms)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"synth {domain}", unit="room")
    root = jax.random.key(seed)
    for i in it:
        k_room, k_shift = jax.random.split(jax.random.fold_in(root, i))
        spec = sample_room(k_room, domain, n_cameras=cameras_per_room)
        room = f"{spec.room_type}_{i}"
        for c in range(spec.n_cameras):
            image, depth = render_jit(spec, c, h=h, w=w, samples=samples)
            image = np.asarray(
                _apply_shift(jax.random.fold_in(k_shift, c), image, domain), np.float32
            )
            meta = {
                "domain": domain,
                "room_type": spec.room_type,
                "room_index": i,
                "camera_index": c,
                "position": np.asarray(spec.cam_pos[c]),
                "rotation": np.asarray(spec.cam_rot[c]),
                "seed": seed,
            }
            cam_id = f"{domain}{seed}r{i:04d}c{c:02d}"
            out.append(Panorama(image, np.asarray(depth, np.float32), room, cam_id, meta))
    return out


@forwards_to(make_panoramas)
def make_dataset(
    root: str | Path,
    domain: str,
    *,
    n_rooms: int = 10,
    seed: int = 0,
    area: str = "area_1",
    **kwargs,
) -> list[Path]:
    """Write :func:`make_panoramas` to ``root`` in the Stanford2D3D layout; returns the RGB paths.

    Files (readable by :class:`jpanocal.data.stanford.StanfordDataset`)::

        root/<area>/pano/rgb/camera_<uuid>_<roomtype>_<k>_frame_equirectangular_domain_rgb.png
        root/<area>/pano/depth/..._domain_depth.png    uint16, 1/512 m, 65535 = missing
        root/<area>/pano/pose/..._domain_pose.json     camera_location, camera_rotation (R, camera→world)

    ``<uuid>`` is a deterministic 32-hex-digit id of (domain, seed, room, camera); ``<k>``
    is the room index, so rooms are ``<roomtype>_<k>``. RGB is rounded to 8 bits and
    depth to 1/512 m, as in the real dataset. The other arguments are
    :func:`make_panoramas`'s.
    """
    import hashlib
    import json

    from jpanocal.data.stanford import file_stem

    root = Path(root)
    pano = root / area / "pano"
    written = []
    for p in make_panoramas(domain, n_rooms=n_rooms, seed=seed, **kwargs):
        uuid = hashlib.md5(f"{domain}/{seed}/{p.camera_id}".encode()).hexdigest()
        stem = file_stem(uuid, p.meta["room_type"], p.meta["room_index"])
        write_rgb(pano / "rgb" / f"{stem}_rgb.png", p.image)
        write_depth_png(pano / "depth" / f"{stem}_depth.png", p.depth)
        pose = {
            "camera_location": np.asarray(p.meta["position"], float).tolist(),
            "camera_rotation": np.asarray(p.meta["rotation"], float).tolist(),
            "domain": domain,
            "seed": seed,
            "camera_id": p.camera_id,
        }
        (pano / "pose").mkdir(parents=True, exist_ok=True)
        (pano / "pose" / f"{stem}_pose.json").write_text(json.dumps(pose, indent=1))
        written.append(pano / "rgb" / f"{stem}_rgb.png")
    return written
