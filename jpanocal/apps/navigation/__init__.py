"""Robot navigation with panoramic depth (paper §4.1, Table 2, Table B.2), self-contained.

Habitat and Gibson are not available here, so the agent runs in its own simulator built
on the synthetic world: multi-room floor plans (rooms, corridors, doorways and box
furniture, with the synthetic world's per-domain sizes, textures and light model), ray
cast in JAX. One concern per module, in dependency order:

* :mod:`~jpanocal.apps.navigation.scene`: :class:`FloorPlan`, :class:`GridSpec`, plan
  sampling, the true geometry (collisions, motion, free space), start poses and goals;
* :mod:`~jpanocal.apps.navigation.raycast`: the agent's panorama (RGB and exact depth);
* :mod:`~jpanocal.apps.navigation.mapping`: local maps L̂_t, the log-odds global map G_t,
  map metrics;
* :mod:`~jpanocal.apps.navigation.tracking`: odometry noise and scan matching, which
  stands in for the paper's learned pose network C_Φ (it is **not** learned);
* :mod:`~jpanocal.apps.navigation.planning`: frontiers and shortest paths (Dijkstra) on
  the global map, the next action;
* :mod:`~jpanocal.apps.navigation.agent`: episodes (exploration, point goal, SLAM on a
  fixed trajectory), calibration in the loop, metrics.

Every public name is importable from ``jpanocal.apps.navigation`` itself.
"""

from jpanocal.apps.navigation.agent import (
    PAPER_N_AUG,
    PAPER_N_FWD,
    TASKS,
    AgentConfig,
    CalibLoop,
    DepthNet,
    Episode,
    calibrate_views,
    episode_metrics,
    ground_truth,
    run_episode,
)
from jpanocal.apps.navigation.mapping import (
    MapConfig,
    integrate,
    local_grid,
    local_map,
    map_images,
    map_metrics,
    to_global,
)
from jpanocal.apps.navigation.planning import (
    PlanConfig,
    cost_map,
    frontiers,
    next_action,
    shortest_path,
    window,
)
from jpanocal.apps.navigation.raycast import render, render_depth
from jpanocal.apps.navigation.scene import (
    FORWARD,
    LEFT,
    MAX_FREE,
    MAX_OBSTACLES,
    RIGHT,
    STOP,
    FloorPlan,
    GridSpec,
    collides,
    floor_plan,
    free_space,
    inside,
    move,
    sample_floorplan,
    sample_goal,
    spawn_poses,
    true_occupancy,
)
from jpanocal.apps.navigation.tracking import (
    OdometryNoise,
    TrackConfig,
    compose,
    match,
    odometry,
    relative,
    wrap_angle,
)

__all__ = [
    "FORWARD",
    "LEFT",
    "MAX_FREE",
    "MAX_OBSTACLES",
    "PAPER_N_AUG",
    "PAPER_N_FWD",
    "RIGHT",
    "STOP",
    "TASKS",
    "AgentConfig",
    "CalibLoop",
    "DepthNet",
    "Episode",
    "FloorPlan",
    "GridSpec",
    "MapConfig",
    "OdometryNoise",
    "PlanConfig",
    "TrackConfig",
    "calibrate_views",
    "collides",
    "compose",
    "cost_map",
    "episode_metrics",
    "floor_plan",
    "free_space",
    "frontiers",
    "ground_truth",
    "inside",
    "integrate",
    "local_grid",
    "local_map",
    "map_images",
    "map_metrics",
    "match",
    "move",
    "next_action",
    "odometry",
    "relative",
    "render",
    "render_depth",
    "run_episode",
    "sample_floorplan",
    "sample_goal",
    "shortest_path",
    "spawn_poses",
    "to_global",
    "true_occupancy",
    "window",
    "wrap_angle",
]
