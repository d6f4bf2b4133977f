"""The navigation agent: episodes of exploration, point-goal navigation and fixed-trajectory
SLAM, with calibration of its depth network in the loop (paper §4.1, Figure 3).

Each step of :func:`run_episode`:

1. the simulator renders the panorama at the true pose (:mod:`.raycast`), with the
   episode's photometric shift applied (``AgentConfig.shift``);
2. a panorama seen right after a forward action joins the calibration cache; when the
   cache holds ``N_fwd`` of them the depth network is calibrated on them (each augmented
   ``N_aug`` times, at most ``max_steps`` optimizer steps) and the rest of the episode
   uses the calibrated network; what was mapped before stays in the map;
3. depth → local map L̂_t (:func:`~.mapping.local_map`); the pose estimate is the
   previous one composed with the scan-matched motion (:func:`~.tracking.match`, fused
   with the odometry; not learned); L̂_t is added to the log-odds map G_t;
4. the policy picks an action: the next move towards a frontier goal, kept for a while,
   or, with no frontier left in reach, towards a patrol point (exploration); towards the
   goal or ``STOP`` (point goal); or the recorded action (SLAM replay);
5. the simulator moves the agent (a colliding move does not happen and is counted; the
   agent marks the blocked cell ahead, as Active Neural SLAM does) and reads the odometry.

The **truth** is kept alongside: the cells that true depth at the true pose would have
observed (``seen``), which define the explored area and the region the map is scored on.
The agent knows its start pose; its map is in world coordinates on a square of
``map_size`` metres centred on the start (the simulator never tells it the plan's size).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jpanocal import shifts
from jpanocal.apps.navigation import mapping, planning, raycast, scene, tracking
from jpanocal.apps.navigation.scene import FORWARD, LEFT, STOP, FloorPlan, GridSpec

__all__ = [
    "PAPER_N_AUG",
    "PAPER_N_FWD",
    "TASKS",
    "AgentConfig",
    "CalibLoop",
    "DepthNet",
    "Episode",
    "calibrate_views",
    "episode_metrics",
    "ground_truth",
    "run_episode",
]

TASKS = ("exploration", "pointgoal", "slam")
#: The paper's cache sizes (supplement §A): 25 panoramas for exploration and SLAM, 3 for
#: point goals, each augmented N_aug = 10 times.
PAPER_N_FWD = {"exploration": 25, "slam": 25, "pointgoal": 3}
PAPER_N_AUG = 10


@dataclass(frozen=True)
class AgentConfig:
    """The agent and its simulator. ``h``, ``w``: panorama size (take the depth model's).

    ``shift``: a photometric domain of :mod:`jpanocal.shifts` applied to every panorama
    (``"source"``: none). ``noise``: the odometry's. ``track``: False dead-reckons on the
    odometry instead of scan matching. An episode ends with ``invalid_depth`` after
    ``max_invalid`` panoramas in a row whose valid depth covers less than ``min_valid``.
    """

    h: int
    w: int
    samples: int = 4
    radius: float = 0.18
    forward: float = 0.25
    turn: float = math.radians(10.0)
    map: mapping.MapConfig = field(default_factory=mapping.MapConfig)
    tracker: tracking.TrackConfig = field(default_factory=tracking.TrackConfig)
    planner: planning.PlanConfig = field(default_factory=planning.PlanConfig)
    noise: tracking.OdometryNoise = field(default_factory=tracking.OdometryNoise)
    track: bool = True
    map_size: float = 24.0
    shift: str = "source"
    stop_radius: float = 0.15
    success_radius: float = 0.2
    max_invalid: int = 3
    min_valid: float = 0.01


@dataclass(frozen=True)
class CalibLoop:
    """Calibration in the loop. ``method``: ``"none"`` or a :data:`jpanocal.calibrate.METHODS`
    name (not the UDA ones, which need source data). ``n_fwd=None``: the task's
    :data:`PAPER_N_FWD`. Defaults are small for a CPU (``N_aug`` 2, ≤ 24 steps);
    :meth:`paper` gives the paper's N_aug = 10 and its bound of 300 steps.
    """

    method: str = "none"
    n_fwd: int | None = None
    n_aug: int = 2
    max_steps: int = 24
    lr: float = 1e-4
    batch_size: int = 4

    @classmethod
    def paper(cls, method: str) -> CalibLoop:
        return cls(method=method, n_aug=PAPER_N_AUG, max_steps=300)

    def cache_size(self, task: str) -> int:
        return PAPER_N_FWD[task] if self.n_fwd is None else int(self.n_fwd)


def calibrate_views(
    key: jax.Array, model, variables: dict, images: Sequence[np.ndarray], *, calib: CalibLoop
) -> tuple[dict, dict]:
    """Calibrate ``variables`` on the cached ``images`` (no depth): ``(variables, info)``.

    The offline protocol of :func:`jpanocal.calibrate.calibrate_offline` on one "room"
    of cached views: every view plus ``n_aug`` augmented copies (A(I, D̂), synthesised in
    the step), shuffled, one epoch, cut at ``max_steps``.
    """
    from jpanocal import calibrate as C
    from jpanocal.data.io import Panorama

    method = C.get_method(calib.method)
    if method.source or method.supervised:
        raise ValueError(f"method {calib.method!r} needs labelled data; not usable in the loop")
    pans = [
        Panorama(np.asarray(im, np.float32), None, "episode", f"v{i}", {})
        for i, im in enumerate(images)
    ]
    config = C.CalibConfig(
        method=calib.method,
        optim=C.OptimConfig(lr=calib.lr, batch_size=calib.batch_size),
        aug=C.AugConfig(n_aug=calib.n_aug),
    )
    n_aug = calib.n_aug if method.augment else 0
    schedule = C.offline_schedule(
        list(range(len(pans))), n_aug, calib.batch_size, 1, key=jax.random.fold_in(key, 1)
    )[: calib.max_steps]
    step = C.cached_step(model, config)
    state = C.init_state(variables, config)
    t0 = time.perf_counter()
    for s, (idx, aug, _) in enumerate(schedule):
        batch = C.make_batch(pans, idx, calib.batch_size, aug=aug if method.augment else None)
        state, _ = step(state, batch, jax.random.fold_in(key, s))
    jax.block_until_ready(state.params)
    info = {
        "steps": len(schedule),
        "skipped": int(state.skipped),
        "seconds": time.perf_counter() - t0,
    }
    return C.state_variables(state), info


class DepthNet:
    """The agent's depth network: ``net(image, gt_depth) -> depth`` (``gt_depth`` unused)
    and :meth:`calibrated`, a new ``DepthNet`` after calibration on cached views."""

    def __init__(self, model, variables: dict):
        from jpanocal.calibrate.network import cached_predict

        self.model, self.variables = model, variables
        self._predict = cached_predict(model)

    def __call__(self, image: np.ndarray, gt_depth: np.ndarray | None = None) -> np.ndarray:
        return np.asarray(self._predict(self.variables, jnp.asarray(image)[None]))[0]

    def calibrated(self, key: jax.Array, images, *, calib: CalibLoop) -> tuple[DepthNet, dict]:
        variables, info = calibrate_views(key, self.model, self.variables, images, calib=calib)
        return DepthNet(self.model, variables), info


def ground_truth(image: np.ndarray, gt_depth: np.ndarray) -> np.ndarray:
    """The oracle depth source: the simulator's exact depth."""
    return gt_depth


@dataclass
class Episode:
    """What an episode did. Poses ``(T + 1, 3)``: before each action and the final one
    (every episode observes and maps its final pose).

    ``end``: why it ended (``max_steps``, ``explored``, ``stop``, ``replay_end`` or the
    failure); ``failure``: None, or ``start_in_collision``, ``invalid_depth``,
    ``unreachable``, ``max_steps`` (a point goal never stopped). ``log_odds`` and
    ``seen`` live on ``grid``; ``snapshots`` maps a step to a copy of G at that step.
    """

    task: str
    method: str
    actions: list[int]
    collided: list[bool]
    true_poses: np.ndarray
    est_poses: np.ndarray
    log_odds: np.ndarray
    seen: np.ndarray
    grid: GridSpec
    end: str
    failure: str | None = None
    goal: np.ndarray | None = None
    success: bool | None = None
    calibrated_at: int | None = None
    exhausted_at: int | None = None
    calibration: dict = field(default_factory=dict)
    matched: float = 0.0
    seconds: float = 0.0
    snapshots: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def collisions(self) -> int:
        return int(sum(self.collided))


@functools.lru_cache(maxsize=8)
def _kernels(config: AgentConfig, shape: tuple[int, int]):
    """The per-step JAX work, jitted once per config and map shape (the caller's jit).

    The map's world offset is subtracted from the poses by the caller, so that one
    compiled step serves every start (the grid is static under ``jit``).
    """
    canon = GridSpec((0.0, 0.0), shape, config.map.resolution)
    loc = mapping.local_grid(config.map)
    mc = config.map

    def observe(plan, pose):
        return raycast.render(
            plan, pose, h=config.h, w=config.w, cam_height=mc.cam_height, samples=config.samples
        )

    def update(log_odds, seen, prev_occ, depth, gt_depth, odo, est, true):
        """Local maps, the tracked pose, G_t and the truth's observed cells."""
        occ, free = mapping.local_map(depth, config=mc)
        gt_occ, gt_free = mapping.local_map(gt_depth, config=mc)
        if config.track:
            delta, _, matched = tracking.match(prev_occ, occ, odo, grid=loc, config=config.tracker)
        else:
            delta, matched = odo, jnp.asarray(False)
        est = tracking.compose(est, delta)
        log_odds = mapping.integrate(log_odds, occ, free, est, grid=canon, config=mc)
        s_occ, s_free = mapping.to_global(gt_occ, gt_free, true, grid=canon, config=mc)
        return log_odds, seen | s_occ | s_free, occ, est, matched

    def act(key, plan, pose, action):
        """The true move, whether it collided, and the odometry's reading of it."""
        new, collided = scene.move(
            plan, pose, action, radius=config.radius, forward=config.forward, turn=config.turn
        )
        motion = tracking.relative(pose, new)
        return (
            new,
            collided,
            tracking.odometry(key, motion, noise=config.noise, step=config.forward),
        )

    return {"observe": jax.jit(observe), "update": jax.jit(update), "act": jax.jit(act)}


def _centres(grid: GridSpec) -> np.ndarray:
    """Cell centres ``(ny, nx, 2)`` on the host (NumPy: the planner's windows change shape
    every step, and eager JAX would compile each new shape)."""
    ny, nx = grid.shape
    xs = grid.origin[0] + (np.arange(nx) + 0.5) * grid.resolution
    ys = grid.origin[1] + (np.arange(ny) + 0.5) * grid.resolution
    return np.stack(np.meshgrid(xs, ys), axis=-1)


def _frontier_goals(g, centres, est, config: AgentConfig) -> np.ndarray:
    """Known free cells within ``approach`` of a frontier (a frontier cell itself may lie in
    the inflated band), at least ``min_trip`` from the agent (nearer is no trip at all)."""
    from scipy import ndimage

    pc, res = config.planner, config.map.resolution
    r = max(1, int(round(pc.approach / res)))
    disk = np.hypot(*np.mgrid[-r : r + 1, -r : r + 1]) <= r
    near = ndimage.binary_dilation(planning.frontiers(g, config=pc), structure=disk)
    away = np.linalg.norm(centres - np.asarray(est)[:2], axis=-1) > pc.min_trip
    return near & away & (g < pc.free)


def _disc(centres, xy, radius: float) -> np.ndarray:
    return np.linalg.norm(centres - np.asarray(xy[:2], np.float64), axis=-1) <= radius


def _policy(task, log_odds, collisions, est, goal, grid: GridSpec, config: AgentConfig, memory):
    """The next action and, if the episode must end, why (host side).

    Paths are planned with the planner's own thresholds, then each relaxation of
    ``PlanConfig.relax`` (less inflation, then only confident obstacles), so that a
    doorway narrowed by depth errors is still tried. An explorer keeps its goal (in
    ``memory``) for ``PlanConfig.commit`` steps and then while it is still near a
    frontier, until it is reached: replanning to the nearest frontier every step makes it
    dither, since with predicted depth the frontiers move with every view (Active Neural
    SLAM likewise keeps a long-term goal for 25 steps). With no reachable frontier it patrols: it drives to the known free cell
    farthest from it along a path and looks again, until its steps run out (the paper's
    exploration has a fixed number of steps); with nowhere to go it ends (``explored``).
    A point goal is pursued by :func:`_toward_goal`.
    """
    pc = config.planner
    res = grid.resolution
    start = grid.cell(est[:2])
    if task == "pointgoal" and math.hypot(goal[0] - est[0], goal[1] - est[1]) < config.stop_radius:
        return STOP, "stop"
    known = np.abs(log_odds) > 1e-6
    target = memory.get("target")
    if target is not None and math.hypot(target[0] - est[0], target[1] - est[1]) < pc.reached:
        target = memory["target"] = None
    cells = [start] + ([grid.cell(goal)] if task == "pointgoal" else [])
    rs, cs = planning.window(known, cells, int(round(1.0 / res)) + 1)
    g = log_odds[rs, cs]
    sub = GridSpec((grid.origin[0] + cs.start * res, grid.origin[1] + rs.start * res), g.shape, res)
    centres = _centres(sub)
    local_start = (start[0] - rs.start, start[1] - cs.start)
    radius_cells = int(math.ceil(config.radius / res))
    blocked = collisions[rs, cs]

    def plan(goals, levels, g=g):
        for inflate, occupied in levels:
            level = dataclasses.replace(pc, inflate=inflate, occupied=occupied)
            cost = planning.cost_map(
                g, radius=config.radius, resolution=res, collisions=blocked, config=level
            )
            path = planning.shortest_path(
                cost, local_start, goals, radius_cells=radius_cells, config=level
            )
            if path is not None:
                return path
        return None

    levels = [(pc.inflate, pc.occupied), *pc.relax]
    act = lambda path: (planning.next_action(est, path, grid=sub, config=pc), None)
    if task == "pointgoal":
        return _toward_goal(
            g, blocked, centres, sub, local_start, est, goal, plan, levels, config, memory
        )
    frontier = _frontier_goals(g, centres, est, config)
    if target is not None:
        # Keep a goal for ``commit`` steps, then only while it is still near a frontier;
        # a patrol goal until it is reached. Drop it when no path leads there.
        iy, ix = sub.cell(target[:2])
        inside_ = 0 <= iy < g.shape[0] and 0 <= ix < g.shape[1]
        fresh = memory["t"] - target[3] < pc.commit
        keep = target[2] == "patrol" or fresh or (inside_ and frontier[iy, ix])
        path = plan(_disc(centres, target, res), levels) if keep else None
        if path is not None:
            return act(path)
        target = memory["target"] = None
    path = plan(frontier, levels)
    if path is not None:
        end = centres[path[-1]]
        memory["target"] = (float(end[0]), float(end[1]), "frontier", memory["t"])
        return act(path)
    memory["exhausted"] = True
    cost = planning.cost_map(g, radius=config.radius, resolution=res, collisions=blocked, config=pc)
    far = ~_disc(centres, est, 1.0) & (g < pc.free)
    cell = planning.farthest_cell(cost, local_start, far, radius_cells=radius_cells, config=pc)
    if cell is None:
        return None, "explored"
    end = centres[cell]
    memory["target"] = (float(end[0]), float(end[1]), "patrol", memory["t"])
    path = plan(_disc(centres, end, res), levels[:1])
    return act(path) if path is not None else (LEFT, None)


def _toward_goal(
    g, blocked, centres, sub: GridSpec, start, est, goal, plan, levels, config, memory
):
    """The point-goal policy: a path to the goal, where the map's obstacles within
    ``PlanConfig.goal_clear`` of the goal are ignored (goals are navigable); without one,
    drive to the reachable cell nearest the goal and turn there to look again, and end as
    ``unreachable`` after ``PlanConfig.patience`` turns there without a path (a path
    found resets the count)."""
    pc, res = config.planner, sub.resolution
    g = np.where(_disc(centres, goal, pc.goal_clear) & (g > 0), 0.0, g)
    path = plan(_disc(centres, goal, max(config.stop_radius - res, res)), levels, g)
    if path is not None:
        memory["stuck"] = 0
        return planning.next_action(est, path, grid=sub, config=pc), None
    radius_cells = int(math.ceil(config.radius / res))
    cost = planning.cost_map(g, radius=config.radius, resolution=res, collisions=blocked, config=pc)
    target = ((goal[1] - sub.origin[1]) / res - 0.5, (goal[0] - sub.origin[0]) / res - 0.5)
    cell = planning.nearest_cell(cost, start, target, radius_cells=radius_cells, config=pc)
    if cell is not None and np.hypot(*(centres[cell] - np.asarray(est[:2]))) > pc.reached:
        path = plan(_disc(centres, centres[cell], res), levels[:1], g)
        if path is not None:
            return planning.next_action(est, path, grid=sub, config=pc), None
    memory["stuck"] = memory.get("stuck", 0) + 1
    if memory["stuck"] > pc.patience:
        return None, "unreachable"
    return LEFT, None


def _mark_collision(collisions: np.ndarray, est, grid: GridSpec, config: AgentConfig) -> None:
    """Mark the cells just ahead of the estimated pose as blocked (a bump)."""
    ahead = config.radius + 0.05
    x, y = est[0] + ahead * math.cos(est[2]), est[1] + ahead * math.sin(est[2])
    iy, ix = grid.cell((x, y))
    r = max(1, int(round(0.05 / grid.resolution)))
    ny, nx = collisions.shape
    collisions[max(iy - r, 0) : min(iy + r + 1, ny), max(ix - r, 0) : min(ix + r + 1, nx)] = True


def run_episode(
    key: jax.Array,
    plan: FloorPlan,
    start: Sequence[float],
    *,
    task: str,
    config: AgentConfig,
    depth: Callable | None = None,
    calib: CalibLoop | None = None,
    goal: Sequence[float] | None = None,
    actions: Sequence[int] | None = None,
    max_steps: int = 500,
    snapshots: Sequence[int] = (),
) -> Episode:
    """Run one episode of ``task`` from the true ``start`` pose ``(x, y, θ)``.

    ``depth(image, gt_depth) -> depth``: a :class:`DepthNet`, or any callable (default:
    the exact depth, an oracle). ``calib``: calibration in the loop (``depth`` must then
    be a :class:`DepthNet`). ``goal``: the point goal ``(x, y)`` in the world (the agent
    is told it relative to its start; with its start known that is the same).
    ``actions``: the SLAM task's recorded trajectory, replayed as it is. Deterministic in
    ``key`` (odometry noise, noise shifts, calibration).
    """
    if task not in TASKS:
        raise ValueError(f"expected task in {TASKS}, got {task!r}")
    if task == "pointgoal" and goal is None:
        raise ValueError("the pointgoal task needs a goal")
    if task == "slam" and actions is None:
        raise ValueError("the slam task replays recorded actions: pass actions=")
    t_start = time.perf_counter()
    depth = depth or ground_truth
    calib = calib or CalibLoop()
    method = calib.method
    if method != "none" and not hasattr(depth, "calibrated"):
        raise ValueError(f"calibration ({method!r}) needs a DepthNet as depth=, got {depth!r}")
    n_fwd = calib.cache_size(task) if method != "none" else 0
    start = np.asarray(start, np.float32)
    grid = GridSpec.centred(start[:2], config.map_size, config.map.resolution)
    k = _kernels(config, grid.shape)
    off = np.asarray([grid.origin[0], grid.origin[1], 0.0], np.float32)
    log_odds = jnp.zeros(grid.shape, jnp.float32)
    seen = jnp.zeros(grid.shape, bool)
    collision_map = np.zeros(grid.shape, bool)
    true, est = jnp.asarray(start), jnp.asarray(start)
    ep = Episode(
        task, method, [], [], np.zeros((0, 3)), np.zeros((0, 3)), None, None, grid, "max_steps"
    )
    ep.goal = None if goal is None else np.asarray(goal, np.float32)
    trues, ests = [np.asarray(true)], [np.asarray(est)]
    if bool(scene.collides(plan, true[:2], radius=config.radius)):
        ep.end = ep.failure = "start_in_collision"
    cache, invalid, matched, memory = [], 0, 0, {}
    prev_occ = jnp.zeros((config.map.local_cells,) * 2, bool)
    odo = jnp.zeros(3, jnp.float32)  # the first step's "motion": none, and nothing to match
    k_odo, k_shift, k_cal = jax.random.split(key, 3)
    for t in range(0 if ep.failure else max_steps + 1):  # the last pass only observes
        image, gt_depth = k["observe"](plan, true)
        image = np.asarray(shifts.apply_shift(jax.random.fold_in(k_shift, t), image, config.shift))
        if ep.actions and ep.actions[-1] == FORWARD and len(cache) < n_fwd:
            cache.append(image)
            if len(cache) == n_fwd:
                depth, info = depth.calibrated(jax.random.fold_in(k_cal, t), cache, calib=calib)
                ep.calibrated_at, ep.calibration = t, info
        d = np.asarray(depth(image, np.asarray(gt_depth)), np.float32)
        blind = np.mean(d > 0) < config.min_valid
        invalid = invalid + 1 if blind else 0
        if invalid >= config.max_invalid:
            ep.end = ep.failure = "invalid_depth"
            break
        log_odds, seen, prev_occ, est, ok = k["update"](
            log_odds, seen, prev_occ, d, gt_depth, odo, est - off, true - off
        )
        est = est + off
        matched += int(ok) if t else 0
        ests[-1] = np.asarray(est)
        if t in snapshots:
            ep.snapshots[t] = np.asarray(log_odds)
        memory["t"] = t
        if t == max_steps:
            break  # ep.end stays "max_steps"
        if task == "slam":
            if t >= len(actions):
                ep.end = "replay_end"
                break
            action, why = int(actions[t]), None
        elif blind:  # nothing to plan on: turn to look elsewhere
            action, why = LEFT, None
        else:
            g = np.asarray(log_odds)
            action, why = _policy(task, g, collision_map, ests[-1], ep.goal, grid, config, memory)
            if memory.get("exhausted") and ep.exhausted_at is None:
                ep.exhausted_at = t
        if action is None:
            ep.end = why
            ep.failure = None if why == "explored" else why
            break
        true, collided, odo = k["act"](jax.random.fold_in(k_odo, t), plan, true, jnp.int32(action))
        ep.actions.append(action)
        ep.collided.append(bool(collided))
        if collided:
            _mark_collision(collision_map, ests[-1], grid, config)
        trues.append(np.asarray(true))
        ests.append(np.asarray(tracking.compose(est, odo)))  # replaced after the next match
        if action == STOP:
            ep.end = "stop"
            break
    if task == "pointgoal" and ep.failure is None:
        dist = float(np.hypot(*(np.asarray(true)[:2] - ep.goal)))
        ep.success = ep.end == "stop" and dist <= config.success_radius
        ep.failure = None if ep.end == "stop" else ep.end
    elif task == "pointgoal":
        ep.success = False
    ep.true_poses, ep.est_poses = np.stack(trues), np.stack(ests)
    ep.log_odds, ep.seen = np.asarray(log_odds), np.asarray(seen)
    ep.matched = matched / max(len(ests) - 1, 1)
    ep.seconds = time.perf_counter() - t_start
    return ep


def episode_metrics(episode: Episode, plan: FloorPlan) -> dict[str, float]:
    """Table 2's metrics of an episode: exploration, collisions, pose track, map quality.

    * ``explored`` (ratio) and ``explored_m2``: the true free area inside ``seen`` over
      (and in) the plan's whole free area;
    * ``collisions`` (count) and ``collision_rate`` (per step);
    * ``t_error`` (m), ``r_error`` (degrees): mean over the poses of the estimate's error;
    * ``chamfer``, ``map_mae``, ``map_psnr``: :func:`~.mapping.map_metrics`;
    * ``success`` (point goal, 1/0) and ``steps``.
    """
    grid = episode.grid
    gt_free, gt_occ = scene.true_occupancy(plan, grid)
    area = float(gt_free.sum())
    explored = float((gt_free & episode.seen).sum())
    m = mapping.map_metrics(
        episode.log_odds, gt_free, gt_occ, episode.seen, resolution=grid.resolution
    )
    tp, ep_ = episode.true_poses, episode.est_poses
    t_err = np.hypot(*(tp[:, :2] - ep_[:, :2]).T)
    r_err = np.degrees(np.abs(np.asarray(tracking.wrap_angle(tp[:, 2] - ep_[:, 2]))))
    steps = max(episode.steps, 1)
    return {
        "steps": float(episode.steps),
        "explored": explored / max(area, 1.0),
        "explored_m2": explored * grid.resolution**2,
        "collisions": float(episode.collisions),
        "collision_rate": episode.collisions / steps,
        "t_error": float(np.mean(t_err)),
        "r_error": float(np.mean(r_err)),
        "chamfer": m["chamfer"],
        "map_mae": m["mae"],
        "map_psnr": m["psnr"],
        "success": float(bool(episode.success)) if episode.success is not None else float("nan"),
        "seconds": episode.seconds,
    }
