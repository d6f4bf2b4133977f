"""Map-free visual localization from one reference panorama (paper Sec. 4.2, 5.3).

A reference panorama and its depth (ground truth or predicted, calibrated or not) make
a map, the point cloud ``B(D̂_ref)``. Synthetic views of the map at ``N_t × N_r`` poses
form a database; a query panorama is localized by global retrieval, local matching and
RANSAC on bearing–point pairs, all without Structure-from-Motion.

One concern per module, in dependency order; every public name is importable from
``jpanocal.apps.localization`` itself:

* :mod:`~jpanocal.apps.localization.solver`: absolute pose from bearings (JAX): the
  linear and the upright solvers, LM refinement on SE(3), RANSAC vmapped over hypotheses;
* :mod:`~jpanocal.apps.localization.features`: the training-free global descriptor (JAX)
  and scikit-image SIFT/ORB keypoints with mutual-nearest, ratio-tested matching;
* :mod:`~jpanocal.apps.localization.database`: the map, the view poses, the rendered
  database (``jpanocal.warp``);
* :mod:`~jpanocal.apps.localization.pipeline`: :func:`localize`, its config and result;
* :mod:`~jpanocal.apps.localization.evaluate`: pose errors, medians and accuracies;
* :mod:`~jpanocal.apps.localization.queries`: posed queries in the synthetic world.

Pose convention (``jpanocal.poses.transform``): a point ``p`` in the reference camera's
frame lands at ``p @ R.T + t`` in the query camera's frame.
"""

from jpanocal.apps.localization.database import (
    DatabaseConfig,
    MapCloud,
    ViewDatabase,
    build_database,
    build_map,
    sample_view_poses,
    view_points,
)
from jpanocal.apps.localization.evaluate import (
    THRESHOLDS,
    accuracy_key,
    pose_errors,
    summarize_localization,
)
from jpanocal.apps.localization.features import (
    FEATURES,
    Features,
    empty_features,
    global_descriptor,
    local_features,
    match_features,
)
from jpanocal.apps.localization.pipeline import (
    LocalizeConfig,
    LocalizeResult,
    bearings,
    localize,
    localize_query,
    retrieve,
)
from jpanocal.apps.localization.queries import (
    Queries,
    free_in_room,
    key_generator,
    query_poses,
    relative_pose,
    render_at,
    sample_queries,
)
from jpanocal.apps.localization.solver import (
    SAMPLE_SIZE,
    PoseEstimate,
    angular_errors,
    dlt_pose,
    ransac_pose,
    refine_pose,
    translation_given_rotation,
    upright_pose,
)

__all__ = [
    "FEATURES",
    "SAMPLE_SIZE",
    "THRESHOLDS",
    "DatabaseConfig",
    "Features",
    "LocalizeConfig",
    "LocalizeResult",
    "MapCloud",
    "PoseEstimate",
    "Queries",
    "ViewDatabase",
    "accuracy_key",
    "angular_errors",
    "bearings",
    "build_database",
    "build_map",
    "dlt_pose",
    "empty_features",
    "free_in_room",
    "global_descriptor",
    "key_generator",
    "local_features",
    "localize",
    "localize_query",
    "match_features",
    "pose_errors",
    "ransac_pose",
    "refine_pose",
    "query_poses",
    "relative_pose",
    "render_at",
    "retrieve",
    "sample_queries",
    "sample_view_poses",
    "summarize_localization",
    "translation_given_rotation",
    "upright_pose",
    "view_points",
]
