"""Planning on the global map: traversability, frontiers, shortest paths, the next action.

Host-side (NumPy, SciPy, scikit-image): the planner runs once per step on the map the
agent has built, outside ``jit``.

* :func:`cost_map`: obstacles are cells with ``G > occupied`` (log-odds) or marked by a
  collision; they are inflated by the agent's radius plus ``inflate`` (a Euclidean
  distance transform). Free cells cost 1, unknown cells ``unknown_cost`` (optimistic:
  the point-goal planner may cross unexplored space), inflated cells are impassable.
* :func:`frontiers`: known-free cells with an unknown 4-neighbour.
* :func:`shortest_path`: Dijkstra on the 8-connected grid with diagonal steps of √2
  (``skimage.graph.MCP_Geometric``) from the agent's cell to the cheapest of a set of
  goal cells. The agent runs all of it on :func:`window`, the bounding box of the known
  cells (plus a margin, the start and the goals), not on the whole map.
* :func:`next_action`: turn towards a look-ahead point on the path, or move forward
  once the heading is within ``tolerance`` of it.

An agent whose own cell is inflated (spawned in a corner, or after drift) may leave it:
cells within its radius of the start that are not themselves obstacles get a high but
finite cost, so the path first backs out of the inflated band.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jpanocal.apps.navigation.scene import FORWARD, LEFT, RIGHT, GridSpec

__all__ = [
    "PlanConfig",
    "cost_map",
    "farthest_cell",
    "frontiers",
    "next_action",
    "shortest_path",
    "window",
]


@dataclass(frozen=True)
class PlanConfig:
    """Planner thresholds (log-odds), costs and the look-ahead (metres, radians)."""

    occupied: float = 0.0  # G above this is an obstacle
    free: float = -0.2  # G below this is known free (for frontiers)
    inflate: float = 0.05  # clearance beyond the agent's radius
    unknown_cost: float = 2.0
    escape_cost: float = 20.0
    lookahead: float = 0.45
    tolerance: float = math.radians(7.0)
    approach: float = 0.3  # exploration goals: cells this close to a frontier,
    min_trip: float = 0.5  # and at least this far from the agent
    reached: float = 0.4  # an exploration goal this close is reached
    commit: int = 10  # steps an explorer keeps its goal whatever the map says
    # Point goals are navigable (``sample_goal`` keeps the agent's radius + 0.1 m of
    # clearance around them, as Habitat's are), so the map's obstacles this close to the
    # goal are ignored: a doorway the depth network fills in does not hide the goal.
    goal_clear: float = 0.25
    # Turns a point-goal agent without a path to its goal makes at the reachable cell
    # nearest the goal, looking again, before it ends as ``unreachable``: 36 is a full
    # turn of 10° steps.
    patience: int = 36
    # Fallbacks (inflate, occupied) when no path exists: no extra clearance, then only
    # obstacles seen about twice net (a single spurious hit adds 0.85).
    relax: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.0, 1.5))


def cost_map(
    log_odds: np.ndarray,
    *,
    radius: float,
    resolution: float,
    collisions: np.ndarray | None = None,
    config: PlanConfig = PlanConfig(),
) -> np.ndarray:
    """Per-cell step cost of an agent of ``radius`` on the map: 1 (known free),
    ``unknown_cost``, ``inf`` (inflated: too close to an obstacle) or -1 (an obstacle)."""
    from scipy import ndimage

    g = np.asarray(log_odds)
    obstacle = g > config.occupied
    if collisions is not None:
        obstacle |= np.asarray(collisions, bool)
    if obstacle.any():
        clearance = ndimage.distance_transform_edt(~obstacle) * resolution
    else:
        clearance = np.full(g.shape, np.inf)
    cost = np.where(g < config.free, 1.0, config.unknown_cost)
    cost = np.where(clearance <= radius + config.inflate, np.inf, cost)
    # Obstacles themselves are -1: as impassable as +inf to the search (skimage's MCP
    # skips negative costs), but never opened by the escape of an inflated start.
    return np.where(obstacle, -1.0, cost)


def frontiers(log_odds: np.ndarray, *, config: PlanConfig = PlanConfig()) -> np.ndarray:
    """Known-free cells next to an unknown cell (4-neighbourhood), never on the border."""
    g = np.asarray(log_odds)
    free = g < config.free
    unknown = np.abs(g) < 1e-6
    near = np.zeros_like(unknown)
    near[1:] |= unknown[:-1]
    near[:-1] |= unknown[1:]
    near[:, 1:] |= unknown[:, :-1]
    near[:, :-1] |= unknown[:, 1:]
    out = free & near
    out[0], out[-1], out[:, 0], out[:, -1] = False, False, False, False
    return out


def window(known: np.ndarray, cells: list[tuple[int, int]], margin: int) -> tuple[slice, slice]:
    """Row and column slices of the box around the ``known`` cells and ``cells``, grown by
    ``margin`` cells and clipped to the map: where a search needs to look."""
    rows, cols = np.nonzero(known)
    rows = np.concatenate([rows, [c[0] for c in cells]]).astype(int)
    cols = np.concatenate([cols, [c[1] for c in cells]]).astype(int)
    ny, nx = known.shape
    r0, r1 = max(int(rows.min()) - margin, 0), min(int(rows.max()) + margin + 1, ny)
    c0, c1 = max(int(cols.min()) - margin, 0), min(int(cols.max()) + margin + 1, nx)
    return slice(r0, r1), slice(c0, c1)


def shortest_path(
    cost: np.ndarray,
    start: tuple[int, int],
    goals: np.ndarray,
    *,
    radius_cells: int,
    config: PlanConfig = PlanConfig(),
) -> list[tuple[int, int]] | None:
    """The cheapest path of cells from ``start`` to any cell of the ``goals`` mask, or None.

    ``cost``: :func:`cost_map`; ``radius_cells``: the agent's radius in cells. If the
    start is impassable, the inflated (not obstacle) cells within ``radius_cells + 2``
    of it, and the start itself, cost ``config.escape_cost`` instead, so the path backs
    out first.
    """
    from skimage.graph import MCP_Geometric

    cost = _escape(cost, start, radius_cells, config)
    if cost is None:
        return None
    passable = np.isfinite(cost) & (cost > 0)
    ends = [tuple(int(i) for i in c) for c in np.argwhere(np.asarray(goals, bool) & passable)]
    if not ends:
        return None
    mcp = MCP_Geometric(cost)
    dist, _ = mcp.find_costs([tuple(start)], ends=ends, find_all_ends=False)
    reached = [e for e in ends if np.isfinite(dist[e])]
    if not reached:
        return None
    best = min(reached, key=lambda e: dist[e])
    return [tuple(int(i) for i in rc) for rc in mcp.traceback(best)]


def _escape(cost, start, radius_cells: int, config: PlanConfig):
    """``cost`` with an impassable start opened (see :func:`shortest_path`), or None when
    the start lies off the map."""
    ny, nx = cost.shape
    if not (0 <= start[0] < ny and 0 <= start[1] < nx):
        return None
    cost = np.asarray(cost, np.float64)
    if not np.isfinite(cost[start]) or cost[start] < 0:
        yy, xx = np.ogrid[:ny, :nx]
        zone = (yy - start[0]) ** 2 + (xx - start[1]) ** 2 <= (radius_cells + 2) ** 2
        cost = np.where(zone & np.isposinf(cost), config.escape_cost, cost)
        cost[start] = max(cost[start], config.escape_cost)
    return cost


def _reachable(cost, start, radius_cells: int, config: PlanConfig):
    """Geodesic distances from ``start`` and the mask of passable cells that it reaches,
    or None when the start lies off the map."""
    from skimage.graph import MCP_Geometric

    cost = _escape(cost, start, radius_cells, config)
    if cost is None:
        return None
    dist, _ = MCP_Geometric(cost).find_costs([tuple(start)])
    return dist, np.isfinite(dist) & np.isfinite(cost) & (cost > 0)


def farthest_cell(
    cost: np.ndarray,
    start: tuple[int, int],
    candidates: np.ndarray,
    *,
    radius_cells: int,
    config: PlanConfig = PlanConfig(),
) -> tuple[int, int] | None:
    """The candidate cell farthest from ``start`` along a path (geodesic), or None when
    none is reachable: where an explorer without a reachable frontier goes to look again."""
    found = _reachable(cost, start, radius_cells, config)
    if found is None:
        return None
    dist, ok = found
    ok = ok & np.asarray(candidates, bool)
    if not ok.any():
        return None
    flat = np.where(ok, dist, -1.0)
    return tuple(int(i) for i in np.unravel_index(np.argmax(flat), flat.shape))


def nearest_cell(
    cost: np.ndarray,
    start: tuple[int, int],
    target: tuple[float, float],
    *,
    radius_cells: int,
    config: PlanConfig = PlanConfig(),
) -> tuple[int, int] | None:
    """The reachable cell nearest (in a straight line) to ``target``, a (row, column)
    position that may lie off the map or inside an obstacle; of the cells within ¾ of a
    cell of that distance, the one nearest ``start`` along a path (so that a ring of equally
    near cells around an obstacle does not send the agent round it). None when ``start``
    is off the map. Where a point-goal agent without a path to its goal goes to look
    again."""
    found = _reachable(cost, start, radius_cells, config)
    if found is None:
        return None
    dist, ok = found
    cells = np.argwhere(ok)
    if not len(cells):
        return None
    d = np.hypot(cells[:, 0] - target[0], cells[:, 1] - target[1])
    near = cells[d <= d.min() + 0.75]
    return tuple(int(i) for i in near[int(np.argmin(dist[near[:, 0], near[:, 1]]))])


def next_action(
    pose: np.ndarray,
    path: list[tuple[int, int]],
    *,
    grid: GridSpec,
    config: PlanConfig = PlanConfig(),
) -> int:
    """``FORWARD``, ``LEFT`` or ``RIGHT`` towards the path's look-ahead point."""
    centres = [
        (grid.origin[0] + (c + 0.5) * grid.resolution, grid.origin[1] + (r + 0.5) * grid.resolution)
        for r, c in path
    ]
    x, y, th = (float(a) for a in pose)
    target = centres[-1]
    for p in centres:
        if math.hypot(p[0] - x, p[1] - y) >= config.lookahead:
            target = p
            break
    err = math.atan2(target[1] - y, target[0] - x) - th
    err = (err + math.pi) % (2 * math.pi) - math.pi
    if abs(err) <= config.tolerance:
        return FORWARD
    return LEFT if err > 0 else RIGHT
