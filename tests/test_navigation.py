"""Navigation simulator and mapping (jpanocal.apps.navigation): rendering, occupancy maps,
scan matching, collisions, the planner and the map metrics, each against an independent
expectation (the synthetic world's own ray caster, NumPy rasterisations of the true
boxes, known offsets, hand-made grids)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jpanocal.apps.navigation as N
from jpanocal.data import synthetic

ROOM = ((0.0, 0.0, 0.0), (4.0, 3.0, 2.6))
TABLE = ((2.5, 0.8, 0.0), (3.2, 1.6, 0.75))
SHELF = ((0.3, 2.2, 0.0), (0.9, 2.7, 1.8))


def _room_plan():
    return N.floor_plan([ROOM], obstacles=[TABLE, SHELF])


_render_depth = jax.jit(N.render_depth, static_argnames=("h", "w"))


def _depth(plan, pose, h=64, w=128):
    return _render_depth(plan, jnp.asarray(pose, jnp.float32), h=h, w=w)


def test_render_depth_matches_the_synthetic_worlds_ray_caster():
    # One free box with furniture is a synthetic-world box room: two independent ray
    # casters (the union-of-boxes exit here, the room box's slab exit there) agree to
    # float32 rounding.
    plan = _room_plan()
    room = synthetic.box_room(*ROOM, [(1.3, 0.7, 1.25)], boxes=[TABLE, SHELF])
    expected = np.asarray(synthetic.render_depth_jit(room, 0, h=16, w=32))
    ours = np.asarray(_depth(plan, (1.3, 0.7, 0.0), 16, 32))
    np.testing.assert_allclose(ours, expected, atol=1e-4)
    # A heading of 2π·3/w looks 3 columns further round: the same panorama rolled.
    yawed = _depth(plan, (1.3, 0.7, 2 * math.pi * 3 / 32), 16, 32)
    np.testing.assert_allclose(np.asarray(yawed), np.roll(expected, 3, axis=1), atol=1e-4)


def test_render_sees_through_a_doorway_and_stops_at_walls():
    # Room A [0, 3] × [0, 2.5], room B [3.15, 6] × [0, 2.5], a doorway at y ∈ [0.8, 1.8].
    plan = N.floor_plan(
        [
            ((0, 0, 0), (3.0, 2.5, 2.5)),
            ((3.15, 0, 0), (6.0, 2.5, 2.5)),
            ((2.95, 0.8, 0), (3.2, 1.8, 2.1)),
        ]
    )
    h, w = 32, 64
    e = math.pi / 2 - math.pi * (h // 2 + 0.5) / h  # elevation of row h/2 (just below 0)
    through = np.asarray(_depth(plan, (1.0, 1.3, 0.0), h, w))
    wall = np.asarray(_depth(plan, (1.0, 0.4, 0.0), h, w))
    # Column w/2 looks along +X (a half-column off the axis: azimuth −π/w).
    a = -math.pi / w
    horizontal = lambda x: (x - 1.0) / (math.cos(a) * math.cos(e))
    assert through[h // 2, w // 2] == pytest.approx(horizontal(6.0), rel=1e-4)  # room B's far wall
    assert wall[h // 2, w // 2] == pytest.approx(horizontal(3.0), rel=1e-4)  # room A's wall
    # Outside every free box the camera sees nothing (depth 0: invalid).
    assert np.all(np.asarray(_depth(plan, (3.07, 0.3, 0.0), h, w)) == 0)


def _numpy_free(grid, boxes_free, obstacles):
    """An independent rasterisation: cell centres in a free box and outside obstacles."""
    ny, nx = grid.shape
    x = grid.origin[0] + (np.arange(nx) + 0.5) * grid.resolution
    y = grid.origin[1] + (np.arange(ny) + 0.5) * grid.resolution
    X, Y = np.meshgrid(x, y)
    free = np.zeros(X.shape, bool)
    for lo, hi in boxes_free:
        free |= (X >= lo[0]) & (X <= hi[0]) & (Y >= lo[1]) & (Y <= hi[1])
    for lo, hi in obstacles:
        free &= ~((X > lo[0]) & (X < hi[0]) & (Y > lo[1]) & (Y < hi[1]))
    return free


def test_mapping_true_depth_reproduces_the_true_occupancy():
    plan = _room_plan()
    cfg = N.MapConfig(resolution=0.05)
    grid = N.GridSpec((-0.5, -0.5), (100, 120), 0.05)
    lm = jax.jit(N.local_map, static_argnames=("config",))
    integ = jax.jit(N.integrate, static_argnames=("grid", "config"))
    G = jnp.zeros(grid.shape)
    for pose in [(1.0, 1.5, 0.3), (3.0, 2.5, 2.0), (2.0, 0.4, -1.0), (3.6, 0.4, 1.0)]:
        occ, free = lm(_depth(plan, pose), config=cfg)
        assert not np.any(np.asarray(occ) & np.asarray(free))
        G = integ(G, occ, free, jnp.asarray(pose), grid=grid, config=cfg)
    G = np.asarray(G)
    true_free = _numpy_free(grid, [ROOM], [TABLE, SHELF])
    est_free = G < 0
    iou = (est_free & true_free).sum() / (est_free | true_free).sum()
    # 0.937 measured: the misses are the floor behind the table (hidden from every view
    # at agent height) and cells cut by the walls' and furniture's edges at 5 cm.
    assert iou >= 0.9
    # Occupied cells against the true surfaces (non-free cells next to free ones): each
    # surface cell has an estimated occupied cell within one cell, and (almost) every
    # occupied cell lies within one cell of a surface. One cell of tolerance: a surface
    # exactly on a cell boundary is hit from either side. Recall 0.92 measured: the
    # shelf's back and the wall behind it are hidden from all four views.
    from scipy import ndimage

    ring = np.ones((3, 3), bool)
    surface = ndimage.binary_dilation(true_free, ring) & ~true_free
    est_occ = G > 0
    assert (surface & ndimage.binary_dilation(est_occ, ring)).sum() / surface.sum() >= 0.9
    assert (est_occ & ndimage.binary_dilation(surface, ring)).sum() / est_occ.sum() >= 0.95
    # The library's truth is the same rasterisation.
    free_lib, surface_lib = N.true_occupancy(plan, grid)
    np.testing.assert_array_equal(free_lib, true_free)
    np.testing.assert_array_equal(surface_lib, surface)


@pytest.mark.parametrize("s", [0.6, 1.5])
def test_an_estimated_floor_maps_a_scaled_depth_as_if_the_scale_were_known(s):
    # Depth s × the truth (a network wrong in scale; the bundled model's floor sits at
    # 0.5–0.65×, issue 17). With floor="estimate" the local map equals the map that a
    # camera of height s · 1.25 m, with the height band scaled by s, makes of it: the
    # heights are right, while the ranges keep the prediction's scale.
    plan = _room_plan()
    depth = s * _depth(plan, (1.5, 1.4, 0.4))
    lm = jax.jit(N.local_map, static_argnames=("config",))
    est = N.MapConfig(resolution=0.05, floor="estimate")
    known = N.MapConfig(
        resolution=0.05,
        cam_height=s * est.cam_height,
        floor_margin=s * est.floor_margin,
        agent_height=s * est.agent_height,
    )
    for x, y in zip(lm(depth, config=est), lm(depth, config=known), strict=True):
        assert np.asarray(y).any()
        assert np.mean(np.asarray(x) != np.asarray(y)) < 0.002
    # On the true depth the estimate finds the true floor: the same map as "camera".
    true = s**-1 * depth
    for x, y in zip(
        lm(true, config=est), lm(true, config=N.MapConfig(resolution=0.05)), strict=True
    ):
        assert np.mean(np.asarray(x) != np.asarray(y)) < 0.002


def test_floor_option_is_checked():
    with pytest.raises(ValueError, match="floor"):
        N.MapConfig(floor="ceiling")


def test_all_invalid_depth_gives_an_unknown_local_map():
    fn = jax.jit(N.local_map, static_argnames=("config",))
    occ, free = fn(jnp.zeros((16, 32)), config=N.MapConfig(resolution=0.1))
    assert not np.any(occ) and not np.any(free)


@pytest.mark.parametrize(
    "delta",
    [(0.12, -0.06, math.radians(5.0)), (0.0, 0.0, math.radians(-10.0))],
    ids=["xyθ", "turn"],
)
def test_scan_matching_recovers_a_known_offset(delta):
    plan = _room_plan()
    cfg = N.MapConfig()
    a = jnp.asarray((1.5, 1.4, 0.4))
    b = N.compose(a, jnp.asarray(delta))
    lm = jax.jit(N.local_map, static_argnames=("config",))
    prev, cur = lm(_depth(plan, a), config=cfg)[0], lm(_depth(plan, b), config=cfg)[0]
    # The odometry is off by (−5 cm, +4 cm, −2°); the search spans ±15 cm and ±6°.
    odo = jnp.asarray(delta) + jnp.asarray((-0.05, 0.04, math.radians(-2.0)))
    est, _, matched = jax.jit(N.match, static_argnames=("grid", "config"))(
        prev, cur, odo, grid=N.local_grid(cfg)
    )
    assert bool(matched)
    # The fine stage steps 1.7 cm and 0.5°; the odometry prior may pull by one step.
    np.testing.assert_allclose(np.asarray(est[:2]), delta[:2], atol=0.03)
    assert abs(float(est[2]) - delta[2]) <= math.radians(1.0)


def test_scan_matching_without_structure_returns_the_odometry():
    empty = jnp.zeros((82, 82), bool)
    odo = jnp.asarray((0.25, 0.01, 0.02))
    cfg = N.MapConfig(max_range=2.0)
    fn = jax.jit(N.match, static_argnames=("grid",))
    est, _, matched = fn(empty, empty, odo, grid=N.local_grid(cfg))
    assert not bool(matched)
    np.testing.assert_allclose(np.asarray(est), np.asarray(odo), atol=1e-6)


def test_compose_and_relative_are_inverse():
    p = jnp.asarray((1.0, -2.0, 3.0))
    q = jnp.asarray((0.3, 0.5, -2.9))
    np.testing.assert_allclose(np.asarray(N.compose(p, N.relative(p, q))), np.asarray(q), atol=1e-5)


def test_collision_check_stops_the_agent_at_a_wall():
    plan = _room_plan()
    r = 0.18
    pose = jnp.asarray((0.5, 0.4, 0.0))  # facing +x along y = 0.4, clear of the table
    step = jax.jit(N.move, static_argnames=("radius",))
    xs, hits = [], []
    for _ in range(20):
        pose, collided = step(plan, pose, jnp.int32(N.FORWARD), radius=r)
        xs.append(float(pose[0]))
        hits.append(bool(collided))
    first = hits.index(True)
    # Free moves advance 0.25 m until the next one would put the disc into the wall at
    # x = 4: it stops within one step of x = 4 − r, and stays there.
    np.testing.assert_allclose(np.diff([0.5] + xs[:first]), 0.25, atol=1e-5)
    assert 4.0 - r - 0.25 < xs[first] <= 4.0 - r
    assert all(hits[first:]) and len(set(xs[first:])) == 1
    # Turning never collides; a left turn adds 10°.
    turned, collided = step(plan, pose, jnp.int32(N.LEFT), radius=r)
    assert not bool(collided) and float(turned[2]) == pytest.approx(math.radians(10.0), abs=1e-5)


def test_collides_agrees_with_the_exact_clearance():
    # In one box room the clearance is closed-form: the distance to the nearest wall,
    # and to each furniture rectangle. Poses more than 1 mm from the threshold r agree.
    plan = _room_plan()
    r = 0.18
    rng = np.random.default_rng(0)
    pts = rng.uniform((-0.1, -0.1), (4.1, 3.1), (300, 2)).astype(np.float32)
    fn = jax.jit(jax.vmap(lambda p: N.collides(plan, p, radius=r)))
    got = np.asarray(fn(jnp.asarray(pts)))
    wall = np.minimum.reduce([pts[:, 0], 4.0 - pts[:, 0], pts[:, 1], 3.0 - pts[:, 1]])
    clear = wall
    for lo, hi in (TABLE, SHELF):
        gap = pts - np.clip(pts, lo[:2], hi[:2])
        clear = np.minimum(clear, np.hypot(gap[:, 0], gap[:, 1]))
    decided = np.abs(clear - r) > 1e-3
    np.testing.assert_array_equal(got[decided], (clear < r)[decided])


def test_planner_finds_the_gap_and_the_frontier():
    # A 40 × 40 map: known free left half, a wall at column 20 with a gap at rows 18..22,
    # unknown right half beyond the wall.
    g = np.zeros((40, 40), np.float32)
    g[:, :20] = -2.0
    g[:, 20] = 3.0
    g[18:23, 20] = -2.0
    g[18:23, 21:25] = -2.0
    cost = N.cost_map(g, radius=0.1, resolution=0.1, config=N.PlanConfig(inflate=0.0))
    front = N.frontiers(g)
    # Frontier: free cells next to unknown ones, only beyond the gap here.
    assert front.any() and np.all(np.argwhere(front)[:, 1] >= 21)
    path = N.shortest_path(cost, (5, 5), front, radius_cells=1)
    assert path is not None and path[0] == (5, 5) and front[path[-1]]
    assert any(c == 20 and 18 <= r_ <= 22 for r_, c in path)  # through the gap
    # Without the gap there is no path.
    g2 = g.copy()
    g2[:, 20] = 3.0
    assert (
        N.shortest_path(N.cost_map(g2, radius=0.1, resolution=0.1), (5, 5), front, radius_cells=1)
        is None
    )


def test_nearest_reachable_cell_stops_at_the_wall_before_an_enclosed_target():
    # Free 20 × 20 map with a wall at column 10: from (5, 2) nothing beyond it is
    # reachable, so the reachable cell nearest the target (5, 15) is (5, 9), the last
    # before the wall on the target's row (straight-line distance 6 cells).
    from jpanocal.apps.navigation import planning

    g = np.full((20, 20), -2.0, np.float32)
    g[:, 10] = 3.0
    cost = N.cost_map(g, radius=0.0, resolution=0.1, config=N.PlanConfig(inflate=0.0))
    cell = planning.nearest_cell(cost, (5, 2), (5.0, 15.0), radius_cells=0)
    assert cell == (5, 9)
    # A target off the map: the nearest reachable cell is on the border it faces.
    assert planning.nearest_cell(cost, (5, 2), (5.0, -30.0), radius_cells=0) == (5, 0)
    g[:, 10] = -2.0  # no wall: the target's own cell
    cost = N.cost_map(g, radius=0.0, resolution=0.1, config=N.PlanConfig(inflate=0.0))
    assert planning.nearest_cell(cost, (5, 2), (5.0, 15.0), radius_cells=0) == (5, 15)


def test_point_goal_inside_a_false_obstacle_is_still_pursued():
    # Known free 4 × 4 m (0.1 m cells), the agent at (2.3, 2.0) facing +x and the goal
    # at (3.0, 2.0), which the map marks occupied for 0.2 m around it (a doorway the
    # network filled in). Goals are navigable, so the policy drives on (forward). With
    # goal_clear = 0 there is no path; the reachable cell nearest the goal lies within
    # `reached` of the agent, so it turns in place to look again, and after
    # PlanConfig.patience such turns it ends as unreachable.
    from jpanocal.apps.navigation import agent

    grid = N.GridSpec((0.0, 0.0), (40, 40), 0.1)
    g = np.full((40, 40), -2.0, np.float32)
    yy, xx = np.mgrid[:40, :40]
    g[np.hypot(xx + 0.5 - 30, yy + 0.5 - 20) <= 2.0] = 3.0
    blocked = np.zeros((40, 40), bool)
    est, goal = np.array([2.3, 2.0, 0.0]), np.array([3.0, 2.0])
    config = N.AgentConfig(h=32, w=64)
    assert agent._policy("pointgoal", g, blocked, est, goal, grid, config, {"t": 0}) == (
        N.FORWARD,
        None,
    )
    blind = dataclasses.replace(
        config, planner=dataclasses.replace(config.planner, goal_clear=0.0, patience=3)
    )
    memory = {"t": 0}
    steps = [
        agent._policy("pointgoal", g, blocked, est, goal, grid, blind, memory) for _ in range(4)
    ]
    assert steps == [(N.LEFT, None)] * 3 + [(None, "unreachable")]


def test_map_metrics_of_perfect_and_shifted_maps():
    grid_free = np.zeros((30, 30), bool)
    grid_free[5:25, 5:25] = True
    from scipy import ndimage

    surface = ndimage.binary_dilation(grid_free, np.ones((3, 3), bool)) & ~grid_free
    seen = np.ones_like(grid_free)
    perfect = np.where(surface, 6.0, np.where(grid_free, -6.0, 0.0))
    m = N.map_metrics(perfect, grid_free, surface, seen, resolution=0.1)
    assert m["chamfer"] == 0.0 and m["mae"] < 0.003 and m["psnr"] > 50
    # The same map two cells off in x: every point moves 0.2 m; nearest neighbours are
    # at most 0.2 m away, and the square's two x-facing sides are exactly 0.2 m off.
    shifted = np.roll(perfect, 2, axis=1)
    m2 = N.map_metrics(shifted, grid_free, surface, seen, resolution=0.1)
    assert 0.05 < m2["chamfer"] <= 0.2 + 1e-9 and m2["mae"] > m["mae"]


def _experiment():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import navigation

    return navigation


def _summary_rows(scene=0, pairs=((0.4, 0.5), (0.6, 0.6), (0.2, 0.4))):
    rows = []
    for j, (a, b) in enumerate(pairs):
        for method, explored in (("none", a), ("ours", b)):
            rows.append(
                {"scene": scene, "start": j, "task": "exploration", "method": method,
                 "explored": explored, "explored_m2": 10 * explored, "collisions": 1.0,
                 "collision_rate": 0.01, "success": float("nan"), "seconds": 1.0}
            )  # fmt: skip
    return rows


def test_experiment_summary_intervals_and_paired_differences():
    # experiments/navigation.py's table: per method the mean with its bootstrap interval,
    # and the difference from no adaptation paired by (scene, start).
    X = _experiment()
    tables, top = X.summarize(_summary_rows(), ["none", "ours"])
    ours = tables["exploration"]["ours"]
    assert ours["episodes"] == 3 and top["collisions"]["ours"] == 3.0
    lo, hi = ours["ci"]["explored"]
    assert lo <= ours["explored"] <= hi and 0.4 <= lo and hi <= 0.6
    mean, lo, hi = ours["vs_none"]["explored"]
    assert mean == pytest.approx(0.1) and 0.0 <= lo <= mean <= hi <= 0.2 + 1e-12
    assert ours["ci"]["collision_rate"] == pytest.approx([0.01, 0.01])
    assert "vs_none" not in tables["exploration"]["none"]
    assert "ours (n=3)" in X.markdown(tables)


def test_experiment_merge_summarises_runs_of_disjoint_scenes(tmp_path):
    # --merge: the episodes of runs over scenes 0 and 1 give the table of both scenes;
    # the same scene twice is refused.
    import json

    X = _experiment()
    args = vars(X.parse(["--methods", "none", "ours", "--tasks", "exploration"]))
    for name, scene, pairs in (("a", 0, ((0.4, 0.5),)), ("b", 1, ((0.2, 0.5),))):
        rows = _summary_rows(scene, pairs)
        payload = {"episodes": rows, "seconds_total": 2.0, "config": {}, "env": {},
                   "args": args | {"first_scene": scene, "starts": 1 + scene, "out": name,
                            "merge": None}}  # fmt: skip
        (tmp_path / name).mkdir()
        (tmp_path / name / "navigation.json").write_text(json.dumps(payload, default=str))
    out = tmp_path / "merged"
    assert X.main(["--merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    merged = json.loads((out / "navigation.json").read_text())
    assert len(merged["episodes"]) == 4 and merged["args"]["scenes"] == 2
    assert merged["args"]["starts"] == {"0": 1, "1": 1}
    assert merged["tables"]["exploration"]["ours"]["vs_none"]["explored"][0] == pytest.approx(0.2)
    with pytest.raises(SystemExit, match="twice"):
        X.main(["--merge", str(tmp_path / "b"), str(tmp_path / "b"), "--out", str(out)])
