"""Camera localisation from 2D-3D matches: PnP inside RANSAC, evaluation protocols, pose errors, metrics.

The paper's last stage (Sec. III-D and V): every SIFT patch of a query image is matched to its top-K
nearest ISS volumes of the submap, and the camera pose is solved from these putative 2D-3D
correspondences by PnP inside RANSAC. The evaluation loop over a dataset is
:func:`mmn.evaluation.evaluate` (notebook 06, ``python -m mmn evaluate``). The parts:

* :mod:`~mmn.localize.accuracy` pose errors (translation, geodesic, Euler-norm) and the gates.
* :mod:`~mmn.localize.estimators` :func:`estimate_pose` (EPnP, MAGSAC++, vote); PnP frames.
* :mod:`~mmn.localize.protocols` honest/paper/oracle/random matches; :class:`FrameRecord`.
* :mod:`~mmn.localize.prior` the priors-only floor: a pose drawn from what an estimator is told.
* :mod:`~mmn.localize.summary` records into metrics, Fig. 8 curves, a Table I-style table.
* :mod:`~mmn.localize.settings` the no-ground-truth choices (:class:`LocalizationSettings`).
* :mod:`~mmn.localize.sift_map` the traditional SIFT-map baseline.
* :mod:`~mmn.localize.queries` a dataset's test query through every protocol; vote context.
* :mod:`~mmn.localize.cross` the same queries in another drive's map (a coarse position prior).
* :mod:`~mmn.localize.synthetic` synthetic frames with a known pose (tests, benchmarks, 06).
"""

from ..retrieval import top_k
from ..robotcar import G_CAMERA_IMAGE
from .accuracy import (AUTHORS_EULER_GATE_RAD, euler_norm_error, GATES, PAPER_GATE, pose_errors,
                          rotation_error_deg, translation_error, within_gate)
from .estimators import (camera_pose_from_pnp, estimate_pose, estimator_config, ESTIMATORS,
                         FAILURES, MIN_CORRESPONDENCES, pnp_pose_from_camera, PoseResult,
                         PRIOR_ESTIMATORS, ransac_iterations_needed, reprojection_residuals,
                         vote_config)
from .protocols import (ALL_PROTOCOLS, CROSS_PROTOCOLS, build_correspondences, Correspondences,
                        ESTIMATOR_LINESTYLES, FrameRecord, PROTOCOL_COLORS,
                        HONEST_PROTOCOLS, localize_frame, localize_query, mutual_mask,
                        ORACLE_PROTOCOLS, PROTOCOL_LABELS, PROTOCOLS, random_descriptors,
                        random_topk)
from .prior import prior_poses, prior_record, PRIOR_DRAWS
from .summary import (format_table, group_records, plot_success_curves, success_curve, summarize,
                      TABLE_COLUMNS)
from .settings import DEFAULT_SETTINGS, get_settings, LocalizationSettings
from .sift_map import (build_sift_map, find_sift_map_likelihood, query_sift_descriptors, sift_map_distances,
                       sift_map_quantiles, sift_map_topk, SiftMap, SiftMapConfig)
from .queries import (DEFAULT_IMU_TILT_SIGMA_DEG, localize_test_query, mapping_camera_height, mapping_runs_of,
                      rig_camera_height, submap_ground, VoteContext)
from .cross import (choose_submap, CrossPlan, CrossTraversal, CrossTraversalConfig, localize_cross_plan,
                    map_database, MapSubmap, MapTraversal, position_prior, retarget_query)
from .synthetic import (synthetic_camera_pose, synthetic_correspondences, SYNTHETIC_IMAGE_SIZE,
                        SYNTHETIC_K, synthetic_query, synthetic_visible_points, SyntheticQuery)

__all__ = [
    # accuracy
    "PAPER_GATE", "GATES", "AUTHORS_EULER_GATE_RAD", "translation_error", "rotation_error_deg",
    "euler_norm_error", "pose_errors", "within_gate",
    # cross-traversal
    "CrossTraversal", "CrossTraversalConfig", "CrossPlan", "localize_cross_plan", "MapTraversal", "MapSubmap", "map_database",
    "choose_submap", "position_prior", "retarget_query", "CROSS_PROTOCOLS",
    # prior
    "prior_poses", "prior_record", "PRIOR_DRAWS", "DEFAULT_IMU_TILT_SIGMA_DEG",
    # estimators
    "ESTIMATORS", "PRIOR_ESTIMATORS", "MIN_CORRESPONDENCES", "FAILURES", "camera_pose_from_pnp",
    "pnp_pose_from_camera", "reprojection_residuals", "ransac_iterations_needed", "PoseResult",
    "estimator_config", "vote_config", "estimate_pose",
    # protocols
    "PROTOCOLS", "ALL_PROTOCOLS", "HONEST_PROTOCOLS", "ORACLE_PROTOCOLS", "PROTOCOL_LABELS",
    "Correspondences", "random_descriptors", "random_topk", "build_correspondences", "FrameRecord",
    "localize_frame", "localize_query", "mutual_mask", "PROTOCOL_COLORS", "ESTIMATOR_LINESTYLES",
    # summary
    "summarize", "group_records", "success_curve", "plot_success_curves", "TABLE_COLUMNS",
    "format_table",
    # settings
    "LocalizationSettings", "DEFAULT_SETTINGS", "get_settings",
    # sift_map
    "SiftMap", "SiftMapConfig", "query_sift_descriptors", "build_sift_map", "sift_map_topk",
    "sift_map_distances", "sift_map_quantiles", "find_sift_map_likelihood",
    # queries
    "localize_test_query", "VoteContext", "submap_ground", "rig_camera_height", "mapping_camera_height",
    "mapping_runs_of",
    # synthetic
    "SYNTHETIC_K", "SYNTHETIC_IMAGE_SIZE", "synthetic_camera_pose", "synthetic_visible_points",
    "synthetic_correspondences", "SyntheticQuery", "synthetic_query",
    # used through this package by the tests (the old module imported them)
    "G_CAMERA_IMAGE", "top_k",
]
