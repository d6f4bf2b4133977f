"""Navigation episodes (jpanocal.apps.navigation.run_episode) on a tiny two-room scene with
exact depth: exploration, point goals, the SLAM replay, the degenerate cases and the
calibration cache. Every episode shares one AgentConfig, so the step compiles once."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jpanocal.apps.navigation as N

# Room A [0, 3] × [0, 2.5] and room B [3.15, 6] × [0, 2.5], joined by a 1 m doorway;
# a low cabinet in room A. Free area 15.0 m², room A alone 7.1 m² (47 %).
PLAN = N.floor_plan(
    [
        ((0, 0, 0), (3.0, 2.5, 2.5)),
        ((3.15, 0, 0), (6.0, 2.5, 2.5)),
        ((2.95, 0.8, 0), (3.2, 1.8, 2.1)),
    ],
    obstacles=[((1.8, 1.8, 0), (2.4, 2.5, 0.8))],
    names=["room", "room", "door"],
)
START = (1.0, 1.25, 0.0)
CONFIG = N.AgentConfig(
    h=32, w=64, samples=1, map=N.MapConfig(resolution=0.1, max_range=3.0), map_size=14.0
)


def _run(task, **kw):
    kw.setdefault("max_steps", 40)
    return N.run_episode(
        jax.random.key(0), PLAN, kw.pop("start", START), task=task, config=CONFIG, **kw
    )


@pytest.fixture(scope="module")
def exploration():
    return _run("exploration")


def test_exploration_explores_the_second_room_and_is_deterministic(exploration):
    ep = exploration
    m = N.episode_metrics(ep, PLAN)
    first = N.episode_metrics(_run("exploration", max_steps=1), PLAN)
    # Threshold: the first panorama sees room A and a slice of B through the doorway
    # (51 % of the free area, measured); 85 % needs the agent to have crossed into room
    # B. 40 steps allow it: the doorway is 2 m (8 forward steps) from the start, plus
    # turns. Measured: 89 % after 30 steps, 100 % after 40.
    assert first["explored"] < 0.6
    assert m["explored"] >= 0.85
    assert ep.failure is None and ep.steps >= 1
    assert np.any(ep.true_poses[:, 0] > 3.2)  # it went through the doorway
    again = _run("exploration")
    assert again.actions == ep.actions
    np.testing.assert_array_equal(again.log_odds, ep.log_odds)
    np.testing.assert_array_equal(again.est_poses, ep.est_poses)


def test_slam_replay_reproduces_the_recorded_trajectory(exploration):
    replay = _run("slam", actions=exploration.actions, max_steps=len(exploration.actions) + 5)
    assert replay.actions == exploration.actions and replay.end == "replay_end"
    np.testing.assert_allclose(replay.true_poses, exploration.true_poses, atol=1e-6)
    np.testing.assert_array_equal(replay.log_odds, exploration.log_odds)


def test_point_goal_in_the_other_room_is_reached():
    goal = (4.8, 1.5)
    ep = _run("pointgoal", goal=goal, max_steps=80)
    assert ep.end == "stop" and ep.success
    assert math.hypot(*(ep.true_poses[-1, :2] - goal)) <= CONFIG.success_radius


def test_corner_spawn_escapes_and_a_start_in_a_wall_fails_cleanly():
    # Touching both walls of room A's corner (1 cm of clearance): inside the planner's
    # inflated band, so the path must first back out of it.
    corner = (CONFIG.radius + 0.01, CONFIG.radius + 0.01, math.radians(-135.0))
    ep = _run("exploration", start=corner, max_steps=25)
    assert ep.failure is None and ep.steps == 25
    assert np.hypot(*(ep.true_poses[-1, :2] - corner[:2])) > 0.3  # it got out
    bad = _run("exploration", start=(3.07, 0.3, 0.0))  # inside the wall between rooms
    assert bad.failure == "start_in_collision" and bad.steps == 0
    assert bad.end == "start_in_collision"


def test_unreachable_goal_ends_the_episode_with_the_failure_recorded():
    # Beyond room B's far wall (x = 6): the agent drives to the reachable place nearest
    # the goal (17 forward steps, measured), looks around there for PlanConfig.patience
    # turns (a full turn), then gives up: 55 steps, measured.
    ep = _run("pointgoal", goal=(8.0, 1.25), max_steps=80)
    assert ep.failure == "unreachable" and ep.success is False
    assert ep.true_poses[-1, 0] > 5.0  # it went as near as it could first
    assert (
        ep.steps < 80
        and ep.actions[-CONFIG.planner.patience :].count(N.LEFT) == CONFIG.planner.patience
    )
    m = N.episode_metrics(ep, PLAN)
    assert m["success"] == 0.0 and np.isfinite(m["explored"])


def test_all_invalid_depth_ends_the_episode_with_the_failure_recorded():
    blind = lambda image, gt_depth: np.zeros_like(gt_depth)
    ep = _run("exploration", depth=blind)
    assert ep.failure == "invalid_depth" and ep.end == "invalid_depth"
    assert ep.steps == CONFIG.max_invalid - 1  # it acts until the third blind panorama
    assert not np.any(ep.log_odds)  # nothing was mapped from depth
    m = N.episode_metrics(ep, PLAN)
    assert np.isnan(m["chamfer"]) and m["explored"] > 0  # the truth still saw the room


class _Recorder:
    """A stand-in depth network: exact depth, and a record of what calibration got."""

    def __init__(self):
        self.calls = []

    def __call__(self, image, gt_depth):
        return gt_depth

    def calibrated(self, key, images, *, calib):
        self.calls.append([np.asarray(im) for im in images])
        return self, {"steps": 0}


def test_calibration_caches_the_panoramas_seen_after_forward_actions():
    rec = _Recorder()
    calib = N.CalibLoop(method="ours", n_fwd=3)
    ep = _run("exploration", depth=rec, calib=calib, max_steps=8)
    assert len(rec.calls) == 1 and len(rec.calls[0]) == 3
    # The panoramas after the first three forward actions, re-rendered at the true poses.
    after = [t + 1 for t, a in enumerate(ep.actions) if a == N.FORWARD][:3]
    observe = N.agent._kernels(CONFIG, ep.grid.shape)["observe"]  # the episode's renderer
    for t, image in zip(after, rec.calls[0], strict=True):
        expected, _ = observe(PLAN, jnp.asarray(ep.true_poses[t]))
        np.testing.assert_allclose(image, np.asarray(expected), atol=1e-6)
    assert ep.calibrated_at == after[-1]
    # Without a network to calibrate, asking for calibration is an error.
    with pytest.raises(ValueError, match="DepthNet"):
        _run("exploration", calib=calib)
