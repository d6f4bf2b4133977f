"""Multi-room floor plans for the navigation simulator: the geometry, its queries, sampling.

A :class:`FloorPlan` is a union of axis-aligned **free-space boxes** (rooms, corridors
and the doorways that join them, world frame, metres, Z up, floor at ``z = 0``) with
box **obstacles** (furniture) standing inside it. Everything outside the union is wall:
walls are the complement, so they have no thickness of their own and a gap between two
rooms is a solid wall until a doorway box bridges it. The synthetic world's
:class:`~jpanocal.data.synthetic.RoomSpec` is one box room; a plan is several such rooms
(their sizes, furniture and textures drawn from the same per-domain styles,
``jpanocal.data.synthetic.sampling``) joined by doorways.

* :func:`floor_plan` builds a plan from boxes (grey checks textures, for tests) and
  :func:`sample_floorplan` draws a textured one (a chain of rooms, or rooms along a
  corridor) from a key;
* :func:`inside`, :func:`collides` and :func:`move` are the agent's true geometry (JAX);
  :func:`free_space` rasterises the true free space onto a :class:`GridSpec`;
* :func:`spawn_poses` and :func:`sample_goal` draw start poses and point goals (NumPy).

Poses are ``(x, y, θ)``: a position on the floor and the heading, radians
counter-clockwise from +X. Surface ids (textures): wall of free box ``j`` is ``j``, its
floor ``F + j``, its ceiling ``2F + j``, obstacle ``i`` is ``3F + i`` (``F`` =
:data:`MAX_FREE`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jpanocal.data.synthetic import rooms as R
from jpanocal.data.synthetic import sampling as S

__all__ = [
    "FORWARD",
    "LEFT",
    "MAX_FREE",
    "MAX_OBSTACLES",
    "N_SURFACES",
    "RIGHT",
    "STOP",
    "FloorPlan",
    "GridSpec",
    "collides",
    "floor_plan",
    "free_space",
    "inside",
    "move",
    "sample_floorplan",
    "sample_goal",
    "spawn_poses",
    "true_occupancy",
]

MAX_FREE = 16
MAX_OBSTACLES = 16
N_SURFACES = 3 * MAX_FREE + MAX_OBSTACLES
#: Actions: forward 0.25 m, turn left (counter-clockwise) or right 10°, stop (paper §4.1).
FORWARD, LEFT, RIGHT, STOP = range(4)
#: Wall thickness between neighbouring rooms (the gap a doorway box bridges), metres.
WALL = 0.15
#: Doorway widths (m), a little wider than the synthetic world's doors (0.8-1.0 m). The
#: bundled 64×128 model predicts the wall plane across a doorway (1.5 m where the truth
#: is 2.5 m, measured for 1.1-2.4 m wide, lintel or floor-to-ceiling openings alike),
#: so with predicted depth an agent often maps its room as closed.
DOOR_WIDTH = (1.0, 1.4)
#: Doorway height (m), capped at 0.2 m below the ceiling.
DOOR_HEIGHT = 2.1
# Boundary points of the agent's disc in the collision test: with 72 points (5°) a wall
# corner can reach at most r·(1 − cos 2.5°) ≈ 0.2 mm inside the disc unseen (r = 0.18 m).
_DISC_POINTS = 72


@dataclass(frozen=True, eq=False)
class FloorPlan(R.Appearance):
    """A floor plan: free-space boxes, obstacles, textures and lights. Lengths in metres.

    Its textures and lights are those of a synthetic room
    (:class:`~jpanocal.data.synthetic.Appearance`, the first fields), so the synthetic
    world's texturing reads a plan as it reads a ``RoomSpec``.

    Attributes:
        free_lo, free_hi: ``(MAX_FREE, 3)`` free-space boxes (z from 0 to the ceiling);
            ``free_valid`` ``(MAX_FREE,)``. Overlapping boxes merge; doorway boxes
            overlap the two rooms they join.
        obs_lo, obs_hi: ``(MAX_OBSTACLES, 3)`` furniture boxes; ``obs_valid``.
        tex_family, tex_c1, tex_c2, tex_scale, tex_param, tex_seed: per surface
            ``(N_SURFACES, ...)``, the texture of :mod:`jpanocal.data.synthetic.shading`.
        light_pos ``(MAX_FREE, 3)``, light_intensity ``(MAX_FREE,)``: one light per
            free box, lighting only points inside that box; ambient ``()``.
        names: what each valid free box is (``"room"``, ``"corridor"``, ``"door"``).
    """

    free_lo: Any
    free_hi: Any
    free_valid: Any
    obs_lo: Any
    obs_hi: Any
    obs_valid: Any
    names: tuple[str, ...] = ()

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` ``(2,)`` of the union of the free boxes in x, y (host arrays)."""
        valid = np.asarray(self.free_valid)
        return (
            np.asarray(self.free_lo)[valid, :2].min(0),
            np.asarray(self.free_hi)[valid, :2].max(0),
        )


_DATA = [f.name for f in dataclasses.fields(FloorPlan) if f.name != "names"]
jax.tree_util.register_dataclass(FloorPlan, data_fields=_DATA, meta_fields=["names"])


@dataclass(frozen=True)
class GridSpec:
    """A top-down grid: ``shape = (ny, nx)`` cells of ``resolution`` metres.

    Cell ``[iy, ix]`` covers ``origin + [ix, ix + 1) × [iy, iy + 1)`` cells; its centre
    is ``origin + (ix + 0.5, iy + 0.5) · resolution``. Row index is y, column index x
    (plot with ``origin="lower"``). Hashable: a static argument under ``jit``.
    """

    origin: tuple[float, float]
    shape: tuple[int, int]
    resolution: float

    def centres(self) -> Float[Array, "ny nx 2"]:
        ny, nx = self.shape
        xs = self.origin[0] + (jnp.arange(nx, dtype=jnp.float32) + 0.5) * self.resolution
        ys = self.origin[1] + (jnp.arange(ny, dtype=jnp.float32) + 0.5) * self.resolution
        gx, gy = jnp.meshgrid(xs, ys)
        return jnp.stack([gx, gy], axis=-1)

    def cell(self, xy) -> tuple[int, int]:
        """``(iy, ix)`` of the cell holding point ``xy`` (host; may fall outside the grid)."""
        ix = int(math.floor((float(xy[0]) - self.origin[0]) / self.resolution))
        iy = int(math.floor((float(xy[1]) - self.origin[1]) / self.resolution))
        return iy, ix

    @staticmethod
    def centred(centre, size: float, resolution: float) -> GridSpec:
        """A square grid of side ``size`` metres centred on ``centre`` ``(x, y)``."""
        n = int(math.ceil(size / resolution))
        half = n * resolution / 2
        return GridSpec((float(centre[0]) - half, float(centre[1]) - half), (n, n), resolution)


# ----------------------------------------------------------------------------
# Building plans
# ----------------------------------------------------------------------------

_Box = tuple[Sequence[float], Sequence[float]]


def floor_plan(
    free: Sequence[_Box],
    *,
    obstacles: Sequence[_Box] = (),
    names: Sequence[str] | None = None,
    light: float = 1.8,
    ambient: float = 0.3,
) -> FloorPlan:
    """A plan from free-space boxes and obstacle boxes, with grey checks textures (tests)."""
    if not 1 <= len(free) <= MAX_FREE or len(obstacles) > MAX_OBSTACLES:
        raise ValueError(
            f"expected 1..{MAX_FREE} free boxes and at most {MAX_OBSTACLES} obstacles, "
            f"got {len(free)} and {len(obstacles)}"
        )
    f32 = np.float32
    free_lo, free_hi = np.zeros((MAX_FREE, 3), f32), np.zeros((MAX_FREE, 3), f32)
    for j, (a, b) in enumerate(free):
        free_lo[j], free_hi[j] = a, b
    obs_lo, obs_hi = np.zeros((MAX_OBSTACLES, 3), f32), np.zeros((MAX_OBSTACLES, 3), f32)
    for i, (a, b) in enumerate(obstacles):
        obs_lo[i], obs_hi[i] = a, b
    if np.any(free_hi[: len(free)] <= free_lo[: len(free)]):
        raise ValueError("expected every free box to have lo < hi")
    centre = (free_lo + free_hi) / 2
    light_pos = np.concatenate([centre[:, :2], free_hi[:, 2:] - 0.15], axis=1)
    valid = np.arange(MAX_FREE) < len(free)
    return FloorPlan(
        free_lo=free_lo,
        free_hi=free_hi,
        free_valid=valid,
        obs_lo=obs_lo,
        obs_hi=obs_hi,
        obs_valid=np.arange(MAX_OBSTACLES) < len(obstacles),
        tex_family=np.full((N_SURFACES,), R.CHECKS, np.int32),
        tex_c1=np.full((N_SURFACES, 3), 0.7, f32),
        tex_c2=np.full((N_SURFACES, 3), 0.4, f32),
        tex_scale=np.full((N_SURFACES,), 0.5, f32),
        tex_param=np.zeros((N_SURFACES, 4), f32),
        tex_seed=np.arange(N_SURFACES, dtype=np.int32),
        light_pos=light_pos.astype(f32),
        light_intensity=np.where(valid, light, 0.0).astype(f32),
        ambient=np.asarray(ambient, f32),
        names=tuple(names) if names is not None else ("room",) * len(free),
    )


def _doorway(rng, lo_a, hi_a, lo_b, hi_b, axis: int, height: float):
    """Doorway box joining box a and box b (b beyond a along ``axis``), or None if they
    share less than a door's width."""
    other = 1 - axis
    s0, s1 = max(lo_a[other], lo_b[other]) + 0.15, min(hi_a[other], hi_b[other]) - 0.15
    width = rng.uniform(*DOOR_WIDTH)
    if s1 - s0 < width:
        return None
    start = rng.uniform(s0, s1 - width)
    lo, hi = np.zeros(3), np.zeros(3)
    lo[other], hi[other] = start, start + width
    # Overlap each room by 5 cm so that the union of the three boxes is connected.
    lo[axis], hi[axis] = hi_a[axis] - 0.05, lo_b[axis] + 0.05
    hi[2] = height
    return lo, hi


def _layout(rng, style, n_rooms: int, layout: str):
    """Room boxes and doorway boxes of a chain or a corridor layout (NumPy, metres)."""
    H = rng.uniform(*style.height)
    door_h = min(H - 0.2, DOOR_HEIGHT)
    rooms, doors, names = [], [], []
    if layout == "chain":  # rooms side by side along x, a doorway in each shared wall
        x = 0.0
        for _ in range(n_rooms):
            W, L = rng.uniform(*style.width), rng.uniform(*style.length)
            y0 = rng.uniform(-0.4, 0.4)
            rooms.append((np.array([x, y0, 0.0]), np.array([x + W, y0 + L, H])))
            x += W + WALL
        for a, b in zip(rooms[:-1], rooms[1:], strict=False):
            d = _doorway(rng, a[0], a[1], b[0], b[1], 0, door_h)
            if d is None:  # too little shared wall: align b with a
                raise RuntimeError("chain layout without a shared wall")
            doors.append(d)
        names = ["room"] * n_rooms + ["door"] * len(doors)
    elif layout == "corridor":  # rooms along the +y side of a corridor along x
        cw = rng.uniform(1.2, 1.6)
        x = 0.0
        for _ in range(n_rooms):
            W, L = rng.uniform(*style.width), rng.uniform(*style.length)
            rooms.append((np.array([x, cw + WALL, 0.0]), np.array([x + W, cw + WALL + L, H])))
            x += W + WALL
        end = x - WALL
        # The corridor is one overlapping segment per room, each with its own light (one
        # light over a long corridor leaves its ends, and the view through a doorway, dark).
        segments = [
            (
                np.array([max(a[0][0] - 0.1, 0.0), 0.0, 0.0]),
                np.array([min(a[1][0] + WALL + 0.1, end), cw, H]),
            )
            for a in rooms
        ]
        for a, seg in zip(rooms, segments, strict=True):
            doors.append(_doorway(rng, seg[0], seg[1], a[0], a[1], 1, door_h))
        rooms.extend(segments)
        names = ["room"] * n_rooms + ["corridor"] * n_rooms + ["door"] * len(doors)
    else:
        raise ValueError(f"expected layout 'chain' or 'corridor', got {layout!r}")
    return rooms, doors, names, H


def _clearances(plan: FloorPlan, grid: GridSpec) -> np.ndarray:
    """Distance (m) from each free cell centre to the nearest non-free cell (0 outside)."""
    from scipy import ndimage

    free = np.asarray(free_space(plan, grid))
    return ndimage.distance_transform_edt(free) * grid.resolution


def _connected(plan: FloorPlan, radius: float) -> bool:
    """Whether the places an agent of ``radius`` fits form one connected region."""
    from scipy import ndimage

    lo, hi = plan.bounds
    grid = GridSpec((float(lo[0]) - 0.2, float(lo[1]) - 0.2), _shape(lo, hi, 0.05), 0.05)
    ok = _clearances(plan, grid) > radius + 0.05
    labels, n = ndimage.label(ok)
    if n <= 1:
        return n == 1
    sizes = np.bincount(labels.ravel())[1:]
    return bool(sizes.max() >= 0.99 * sizes.sum())


def _shape(lo, hi, res: float) -> tuple[int, int]:
    size = np.asarray(hi) - np.asarray(lo) + 0.4
    return int(math.ceil(size[1] / res)), int(math.ceil(size[0] / res))


def sample_floorplan(
    key: jax.Array,
    *,
    n_rooms: int = 3,
    style: str = "source",
    layout: str | None = None,
    furniture: tuple[int, int] = (0, 3),
    radius: float = 0.18,
) -> FloorPlan:
    """Draw a plan of ``n_rooms`` rooms of a synthetic-world ``style`` from ``key``.

    ``style`` names a domain of :data:`jpanocal.data.synthetic.DOMAINS` whose room sizes,
    furniture kind, texture families and palette are used (photometric domains share the
    source style; apply their shift to the rendered images). ``layout``: ``"chain"``
    (rooms side by side, a doorway in each shared wall) or ``"corridor"`` (rooms along
    one side of a corridor, a doorway each); None draws one. Furniture that blocks a
    doorway's approach or disconnects the free space (for an agent of ``radius``) is
    dropped. Deterministic in ``key`` (NumPy, outside ``jit``).
    """
    if not 1 <= n_rooms <= 5:
        raise ValueError(f"expected 1 <= n_rooms <= 5, got {n_rooms}")
    st = S._STYLES[style] if style in S._STYLES else None
    if st is None:
        raise ValueError(f"expected style in {sorted(S._STYLES)}, got {style!r}")
    rng = S._seed_from_key(key)
    layout = layout or str(rng.choice(["chain", "corridor"]))
    rooms, doors, names, H = _layout(rng, st, n_rooms, layout)
    boxes = rooms + doors
    # Furniture per room (the synthetic world's sampler), away from the doorways.
    keep_out = [(d[0] - [0.7, 0.7, 0], d[1] + [0.7, 0.7, 0]) for d in doors]
    obstacles = []
    for lo, hi in rooms[:n_rooms]:
        n = int(rng.integers(furniture[0], furniture[1] + 1))
        for b_lo, b_hi in S._furniture(rng, st, lo, hi, n):
            clear = all(
                np.any(b_hi[:2] <= k_lo[:2]) or np.any(b_lo[:2] >= k_hi[:2])
                for k_lo, k_hi in keep_out
            )
            if clear and len(obstacles) < MAX_OBSTACLES:
                obstacles.append((b_lo, b_hi))
    plan = floor_plan(boxes, obstacles=obstacles, names=names)
    while obstacles and not _connected(plan, radius):
        obstacles.pop(int(rng.integers(len(obstacles))))
        plan = floor_plan(boxes, obstacles=obstacles, names=names)
    return _textured(rng, st, plan, len(boxes), len(obstacles), H)


def _textured(rng, style, plan: FloorPlan, n_free: int, n_obs: int, H: float) -> FloorPlan:
    """Textures, colours and lights of the synthetic world's ``style`` on ``plan``."""
    f32 = np.float32
    F = MAX_FREE
    fam = np.full(N_SURFACES, R.PLAIN, np.int32)
    walls = [f for f in style.wall_families if f != R.POSTER] or [R.PLAIN]
    for j in range(n_free):
        fam[j] = rng.choice(walls)
        fam[F + j] = rng.choice(style.floor_families)
    fam[3 * F : 3 * F + MAX_OBSTACLES] = rng.choice(style.box_families, MAX_OBSTACLES)
    c1 = S._palette(rng, style.palette, N_SURFACES)
    c2 = np.clip(c1 * rng.uniform(0.45, 0.8, (N_SURFACES, 1)), 0, 1).astype(f32)
    c1[2 * F : 3 * F] = np.clip(0.85 + rng.uniform(-0.05, 0.05, (F, 3)), 0, 1)  # ceilings
    # A doorway shows the wall and floor of the first room it opens from.
    for j, name in enumerate(plan.names):
        if name == "door":
            src = _room_of_door(plan, j)
            for s in (0, F):
                fam[s + j], c1[s + j], c2[s + j] = fam[s + src], c1[s + src], c2[s + src]
    scale = rng.uniform(0.25, 0.6, N_SURFACES).astype(f32)
    param = np.zeros((N_SURFACES, 4), f32)
    param[:, 0] = np.where(rng.random(N_SURFACES) < 0.8, 0.0, math.pi / 2)
    lights = np.asarray(plan.light_intensity).copy()
    light_pos = np.asarray(plan.light_pos).copy()
    for j, name in enumerate(plan.names):
        lights[j] = (0.6 if name == "corridor" else 1.0) * rng.uniform(*style.light)
    for j, name in enumerate(plan.names):  # a doorway is lit by the room it opens from
        if name == "door":
            src = _room_of_door(plan, j)
            lights[j], light_pos[j] = lights[src], light_pos[src]
    return dataclasses.replace(
        plan,
        tex_family=fam,
        tex_c1=c1.astype(f32),
        tex_c2=c2,
        tex_scale=scale,
        tex_param=param,
        tex_seed=rng.integers(0, 2**31 - 1, N_SURFACES).astype(np.int32),
        light_intensity=lights.astype(f32),
        light_pos=light_pos.astype(f32),
        ambient=np.asarray(rng.uniform(*style.ambient), f32),
    )


def _room_of_door(plan: FloorPlan, j: int) -> int:
    lo, hi = np.asarray(plan.free_lo), np.asarray(plan.free_hi)
    for k, name in enumerate(plan.names):
        if name != "door" and np.all(lo[j] < hi[k]) and np.all(hi[j] > lo[k]):
            return k
    return j


# ----------------------------------------------------------------------------
# The true geometry: inside, collisions, motion (JAX)
# ----------------------------------------------------------------------------


def inside(
    plan: FloorPlan, xy: Float[ArrayLike, "*n 2"], *, obstacles: bool = True
) -> Bool[Array, "*n"]:
    """Whether floor points ``xy`` lie in the free space: the union of the free boxes in
    x, y, outside every obstacle's footprint (``obstacles=False``: the union alone).
    Boundaries count as free."""
    xy = jnp.asarray(xy, jnp.float32)
    p = xy.reshape(-1, 1, 2)
    lo, hi = jnp.asarray(plan.free_lo)[None, :, :2], jnp.asarray(plan.free_hi)[None, :, :2]
    in_box = jnp.all((p >= lo) & (p <= hi), -1) & jnp.asarray(plan.free_valid)[None]
    inside_ = jnp.any(in_box, -1)
    if obstacles:
        o_lo, o_hi = jnp.asarray(plan.obs_lo)[None, :, :2], jnp.asarray(plan.obs_hi)[None, :, :2]
        in_obs = jnp.all((p > o_lo) & (p < o_hi), -1) & jnp.asarray(plan.obs_valid)[None]
        inside_ = inside_ & ~jnp.any(in_obs, -1)
    return inside_.reshape(xy.shape[:-1])


def collides(
    plan: FloorPlan, xy: Float[ArrayLike, "2"], *, radius: float = 0.18
) -> Bool[Array, ""]:
    """Whether the agent's disc of ``radius`` at ``xy`` overlaps a wall or an obstacle.

    Obstacles: the exact disc-rectangle distance. Walls (outside the union of the free
    boxes): the centre and 72 points of the disc's boundary must all lie in the union;
    a wall corner between two boundary points can reach at most r(1 − cos 2.5°) inside
    unseen (0.2 mm at r = 0.18 m).
    """
    c = jnp.asarray(xy, jnp.float32)
    ang = jnp.arange(_DISC_POINTS, dtype=jnp.float32) * (2 * jnp.pi / _DISC_POINTS)
    ring = c[None] + radius * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    pts = jnp.concatenate([c[None], ring], 0)[:, None, :]
    lo, hi = jnp.asarray(plan.free_lo)[None, :, :2], jnp.asarray(plan.free_hi)[None, :, :2]
    in_box = jnp.all((pts >= lo) & (pts <= hi), -1) & jnp.asarray(plan.free_valid)[None]
    covered = jnp.any(in_box, -1)
    o_lo, o_hi = jnp.asarray(plan.obs_lo)[:, :2], jnp.asarray(plan.obs_hi)[:, :2]
    gap = c[None] - jnp.clip(c[None], o_lo, o_hi)  # (O, 2): from the nearest footprint point
    hit = (jnp.sum(gap * gap, -1) < radius**2) & jnp.asarray(plan.obs_valid)
    return ~jnp.all(covered) | jnp.any(hit)


def move(
    plan: FloorPlan,
    pose: Float[ArrayLike, "3"],
    action: Int[ArrayLike, ""],
    *,
    radius: float = 0.18,
    forward: float = 0.25,
    turn: float = math.radians(10.0),
) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """The true pose after ``action`` and whether it collided (then the pose is unchanged).

    A forward move is checked at its end point and its midpoint (a 0.25 m move cannot
    pass through a 0.15 m wall unseen that way, since a free disc needs 2r + 0.15 m). Turns
    rotate in place and never collide; ``STOP`` does nothing.
    """
    pose = jnp.asarray(pose, jnp.float32)
    action = jnp.asarray(action)
    th = pose[2]
    step = jnp.stack([jnp.cos(th), jnp.sin(th)]) * forward
    end, mid = pose[:2] + step, pose[:2] + 0.5 * step
    blocked = collides(plan, end, radius=radius) | collides(plan, mid, radius=radius)
    is_fwd = action == FORWARD
    collided = is_fwd & blocked
    xy = jnp.where(is_fwd & ~blocked, end, pose[:2])
    dth = jnp.where(action == LEFT, turn, jnp.where(action == RIGHT, -turn, 0.0))
    th = jnp.mod(th + dth + jnp.pi, 2 * jnp.pi) - jnp.pi
    return jnp.stack([xy[0], xy[1], th]).astype(jnp.float32), collided


def free_space(plan: FloorPlan, grid: GridSpec) -> Bool[Array, "ny nx"]:
    """The true free space at the centres of ``grid``'s cells (:func:`inside`)."""
    return inside(plan, grid.centres())


def true_occupancy(plan: FloorPlan, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(free, occupied)`` host masks of ``grid``: the free cells (:func:`free_space`) and
    the surfaces a depth sensor can hit: non-free cells with a free 8-neighbour (a band
    one cell thick along walls and around furniture; the inside of walls and furniture
    is neither)."""
    from scipy import ndimage

    free = np.asarray(free_space(plan, grid))
    band = ndimage.binary_dilation(free, structure=np.ones((3, 3), bool)) & ~free
    return free, band


# ----------------------------------------------------------------------------
# Start poses and goals (NumPy on the host)
# ----------------------------------------------------------------------------


def spawn_poses(
    key: jax.Array, plan: FloorPlan, n: int, *, radius: float = 0.18, clearance: float = 0.3
) -> np.ndarray:
    """``n`` start poses ``(n, 3)``, each at least ``radius + clearance`` from walls and
    furniture, in different rooms when the plan has enough (deterministic in ``key``)."""
    rng = S._seed_from_key(key)
    lo, hi = plan.bounds
    grid = GridSpec((float(lo[0]) - 0.2, float(lo[1]) - 0.2), _shape(lo, hi, 0.05), 0.05)
    ok = _clearances(plan, grid) > radius + clearance
    cells = np.argwhere(ok)
    if not len(cells):
        raise ValueError(f"no place in the plan with {radius + clearance} m of clearance")
    centres = np.asarray(grid.centres())
    room_of = _room_index(plan, centres[cells[:, 0], cells[:, 1]])
    rooms = [r for r in np.unique(room_of) if plan.names[r] == "room"] or list(np.unique(room_of))
    order = rng.permutation(len(rooms))
    out = []
    for i in range(n):
        pick = cells[room_of == rooms[order[i % len(rooms)]]]
        iy, ix = pick[int(rng.integers(len(pick)))]
        x, y = centres[iy, ix]
        out.append([x, y, rng.uniform(-math.pi, math.pi)])
    return np.asarray(out, np.float32)


def _room_index(plan: FloorPlan, xy: np.ndarray) -> np.ndarray:
    """The first free box holding each point ``(n, 2)`` (rooms before doorways)."""
    lo, hi = np.asarray(plan.free_lo)[:, :2], np.asarray(plan.free_hi)[:, :2]
    inside_ = np.all((xy[:, None] >= lo) & (xy[:, None] <= hi), -1) & np.asarray(plan.free_valid)
    return np.argmax(inside_, axis=1)


def sample_goal(
    key: jax.Array,
    plan: FloorPlan,
    start: ArrayLike,
    *,
    radius: float = 0.18,
    distance: tuple[float, float] = (2.0, 6.0),
    resolution: float = 0.05,
) -> np.ndarray | None:
    """A reachable point goal ``(x, y)`` whose geodesic distance from ``start`` (for a disc
    of ``radius``) lies in ``distance``; None when the plan has no such place."""
    from skimage.graph import MCP_Geometric

    rng = S._seed_from_key(key)
    lo, hi = plan.bounds
    grid = GridSpec(
        (float(lo[0]) - 0.2, float(lo[1]) - 0.2), _shape(lo, hi, resolution), resolution
    )
    ok = _clearances(plan, grid) > radius + 0.1
    cost = np.where(ok, 1.0, np.inf)
    s = grid.cell(np.asarray(start)[:2])
    if not (0 <= s[0] < cost.shape[0] and 0 <= s[1] < cost.shape[1]) or not ok[s]:
        return None
    dist, _ = MCP_Geometric(cost).find_costs([s])
    dist = dist * resolution
    cells = np.argwhere((dist >= distance[0]) & (dist <= distance[1]) & ok)
    if not len(cells):
        return None
    iy, ix = cells[int(rng.integers(len(cells)))]
    return np.asarray(grid.centres())[iy, ix].astype(np.float32)
