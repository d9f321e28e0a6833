"""One test query of a dataset through every protocol and estimator (:func:`localize_test_query`,
what :func:`mmn.evaluation.evaluate` runs per frame), and what the ``vote`` estimator needs about a
test submap: :class:`VoteContext`, :func:`submap_ground`, :func:`rig_camera_height`,
:func:`mapping_camera_height`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import ConfigError, DataFormatError
from ..geometry import rotation_from_axis_angle
from ..lidar_map import load_map
from ..pose_voting import (camera_height_above_ground, gravity_in_image, GroundModel, RankVerifier,
                           VotePrior)
from ..retrieval import pairwise_sq_distances, top_k
from ..robotcar import G_CAMERA_IMAGE
from ..utils import derive_seed, rng
from .estimators import PRIOR_ESTIMATORS
from .prior import prior_record
from .protocols import (ALL_PROTOCOLS, build_correspondences, FrameRecord, HONEST_PROTOCOLS,
                        localize_frame, mutual_mask, random_descriptors)
from .settings import get_settings, LocalizationSettings
from .sift_map import (query_sift_descriptors, sift_map_distances, sift_map_quantiles, sift_map_topk,
                       SiftMap)


#: Roll and pitch error (1 sigma, degrees) of the simulated IMU that gives the vote estimator its up
#: direction: a consumer-grade MEMS IMU's (the RobotCar's own INS is far better, ~0.05 deg).
DEFAULT_IMU_TILT_SIGMA_DEG = 1.0


def localize_test_query(query, patch_desc: np.ndarray, volume_desc: np.ndarray, *,
                        protocols: Sequence[str] = ALL_PROTOCOLS, estimators: Sequence[str] = ("magsac",),
                        settings: str | LocalizationSettings | None = None, seed: int = 0,
                        sift_map: SiftMap | None = None, vote: VoteContext | None = None) -> list[FrameRecord]:
    """One :class:`mmn.dataset.TestQuery` through every protocol and estimator -> frame records.

    Retrieval: top-K of the patch descriptors among the submap's volume descriptors (squared L2),
    the same for every protocol that uses it; each estimator takes its own first K columns
    (:meth:`mmn.localize.LocalizationSettings.k_for`). ``sift_map`` is needed for the ``sift_map`` protocol,
    ``vote`` (the submap's :class:`VoteContext`) for the ``vote`` estimator (and its ``prior``
    floor, :mod:`mmn.localize.prior`): the query's up
    direction comes from its INS attitude (roll and pitch only, what an IMU measures); with a match
    likelihood, ``honest`` and ``random`` poses are verified with every descriptor rank of their
    own descriptors, ``sift_map`` poses likewise with the SIFT map's own likelihood
    (``vote.sift_likelihood``), the other protocols (and any without a likelihood) by their inlier
    count.
    """
    cfg = get_settings(settings)
    kp2d = query.keypoints[:, :2] if len(query.keypoints) else np.zeros((0, 2))
    kp3d = query.points3d
    P, M = len(kp2d), len(kp3d)
    gt = np.asarray(query.gt_pairs, np.int64).reshape(-1, 2)
    meta = {"traversal": query.run, "submap": int(query.submap), "camera": query.camera,
            "timestamp": int(query.timestamp), "image_id": query.image_id,
            "num_patches": P, "num_volumes": M, "num_gt_pairs": int(len(gt))}
    k_max = cfg.max_k(estimators)
    if M and P:
        idx, dist = top_k(patch_desc, volume_desc, k_max)
    else:
        idx, dist = np.zeros((P, 0), np.int64), np.zeros((P, 0))
    mask = None
    if cfg.mutual_k and idx.shape[1]:
        mask = mutual_mask(patch_desc, volume_desc, idx, cfg.mutual_k)
    # estimators that take the same K share one set of correspondences (the first K columns)
    by_k: dict[int, list[str]] = {}
    for est in estimators:
        by_k.setdefault(cfg.k_for(est), []).append(est)
    out = []
    sift_dist = sift_idx = None
    for protocol in protocols:
        if protocol == "prior":          # no correspondences: a pose drawn from the priors
            for est in estimators:
                prior = vote.prior(query, seed=seed) if est in PRIOR_ESTIMATORS and vote is not None else None
                out.append(prior_record(query, est, prior=prior, seed=seed, frame=meta))
            continue
        if protocol == "sift_map":
            if sift_map is None:
                raise ConfigError("the sift_map protocol needs a SiftMap (build_sift_map)")
            qd = query_sift_descriptors(query)
            sift_dist = sift_map_distances(qd, sift_map, M)
            sift_idx = sift_map_topk(qd, sift_map, M, k_max, distances=sift_dist)
        records = {}
        for k, group in by_k.items():
            if protocol == "sift_map":
                sidx, sdist = sift_idx[0][:, :k], sift_idx[1][:, :k]
                corr = build_correspondences("sift_map", sidx, sdist, kp2d, kp3d, gt,
                                             ratio=cfg.ratio if sidx.shape[1] >= 2 else None,
                                             mask=np.isfinite(sdist))
            elif protocol in ("honest", "random"):
                corr = build_correspondences(protocol, idx, dist, kp2d, kp3d, gt, k=k,
                                             ratio=cfg.ratio if min(k, M) >= 2 else None,
                                             mask=mask if protocol == "honest" else None,
                                             seed=seed, key=query.image_id)
            else:
                corr = build_correspondences(protocol, idx, dist, kp2d, kp3d, gt, k=k)
            for est in group:
                records[est] = _localize_one(query, corr, protocol, est, cfg, meta, seed, vote,
                                             patch_desc, volume_desc, sift_dist)
        out.extend(records[est] for est in estimators)
    return out


def _localize_one(query, corr, protocol: str, est: str, cfg: LocalizationSettings, meta: dict, seed: int,
                  vote, patch_desc, volume_desc, sift_dist) -> FrameRecord:
    """One protocol's correspondences through one estimator (with the vote's prior where it needs one)."""
    opts = cfg.estimator_options(est, query.K)
    if protocol not in HONEST_PROTOCOLS:
        opts.pop("min_inliers", None)
    prior = None
    if est in PRIOR_ESTIMATORS and vote is not None:
        prior = vote.prior(query, patch_desc if protocol == "honest" else None, volume_desc,
                           random_key=query.image_id if protocol == "random" else None, seed=seed,
                           sift_distances=sift_dist if protocol == "sift_map" else None)
    return localize_frame(corr, query.K, est, T_world_camera_true=query.T_submap_camera,
                          seed=derive_seed(seed, "pnp", protocol, query.image_id) % (2**31),
                          frame=meta, prior=prior, **opts)


@dataclass
class VoteContext:
    """What the ``vote`` estimator needs about one test submap (see :mod:`mmn.pose_voting`).

    ``ground`` the submap's :class:`mmn.pose_voting.GroundModel` (from the ground points the map
    builder removed), ``camera_height_m`` the camera's height above the ground (measured on the
    mapping traversals, :func:`rig_camera_height`), ``likelihood`` the checkpoint's
    :class:`mmn.pose_voting.MatchLikelihood` (None: verify by inlier count), ``sift_likelihood``
    the SIFT map's own (:func:`mmn.calibration.fit_sift_map_likelihood`; None: the SIFT map's poses
    are verified by inlier count).
    ``imu_tilt_sigma_deg``: the simulated IMU's error, the 1-sigma error of its roll and of its
    pitch: each query's up direction is tilted about a random horizontal axis by a Rayleigh-distributed
    angle of that scale (seeded per image). The default, :data:`DEFAULT_IMU_TILT_SIGMA_DEG`, is a
    consumer-grade MEMS IMU's; 0 uses the INS attitude as it is. ``gravity_source``: the
    (R_submap_image, up) pair the up direction is measured from when the query is localised in
    another drive's submap (its own INS attitude and its own submap's up; None: the query's pose
    and this submap's up). The prior states the IMU's accuracy (``imu_tilt_sigma_deg``, as on a spec
    sheet) beside its up direction: the vote may correct each pose's tilt within it
    (``LocalizationSettings.vote_refine_tilt``).
    """

    ground: Any
    camera_height_m: float
    likelihood: Any = None
    imu_tilt_sigma_deg: float = 0.0     # roll and pitch error (1 sigma each) of the simulated IMU
    gravity_source: tuple | None = None
    sift_likelihood: Any = None

    def prior(self, query, patch_desc=None, volume_desc=None, random_key=None, seed: int = 0,
              sift_distances=None):
        """The :class:`mmn.pose_voting.VotePrior` of ``query``; a verifier from ``patch_desc`` (the
        query's descriptors), from the random baseline's descriptors drawn with ``random_key``, or
        from ``sift_distances`` ((P, M), :func:`mmn.localize.sift_map.sift_map_distances`) with
        ``sift_likelihood``."""
        if self.gravity_source is None:
            R_submap_image = np.asarray(query.T_submap_camera)[:3, :3] @ G_CAMERA_IMAGE[:3, :3]
            gravity = gravity_in_image(R_submap_image, self.ground.E[2])
        else:
            gravity = gravity_in_image(*self.gravity_source)
        if self.imu_tilt_sigma_deg:
            g = rng(seed, "imu-tilt", query.image_id)
            axis = np.cross(gravity, g.normal(size=3))
            tilt = math.radians(self.imu_tilt_sigma_deg) * float(np.linalg.norm(g.normal(size=2)))
            axis *= tilt / np.linalg.norm(axis)
            gravity = rotation_from_axis_angle(axis) @ gravity
        verifier = None
        kp = query.keypoints[:, :2] if len(query.keypoints) else np.zeros((0, 2))
        M = len(query.points3d)
        if sift_distances is not None:
            if self.sift_likelihood is not None and len(kp) and M:
                verifier = RankVerifier.from_quantiles(kp, query.points3d, sift_map_quantiles(sift_distances),
                                                       self.sift_likelihood, query.image_size)
        elif self.likelihood is not None and len(kp) and M:
            if random_key is not None:
                q, d = random_descriptors(len(kp), M, seed=seed, key=random_key)
                dist = pairwise_sq_distances(q, d)
            elif patch_desc is not None and volume_desc is not None and len(patch_desc) == len(kp):
                dist = pairwise_sq_distances(patch_desc, volume_desc)
            else:
                dist = None
            if dist is not None:
                verifier = RankVerifier.from_distances(kp, query.points3d, dist, self.likelihood,
                                                       query.image_size)
        return VotePrior(gravity, self.ground, self.camera_height_m, verifier,
                         float(self.imu_tilt_sigma_deg))


def submap_ground(world_path, run: str, submap: int):
    """The :class:`mmn.pose_voting.GroundModel` of a map's submap (its removed ground points)."""
    lmap = load_map(Path(world_path) / "maps" / run)
    sm = lmap.load_submap(int(submap), ground=True)
    if sm.ground_points is None or not len(sm.ground_points):
        raise DataFormatError(f"submap {submap} has no ground points (the vote estimator needs them)",
                              lmap.path / "index.json")
    return GroundModel.from_points(sm.ground_points, sm.up, source=str(lmap.path))


def mapping_runs_of(world_meta: dict, evaluated_runs) -> list[str]:
    """The traversals a localisation may learn its rig constants from: every run of the dataset's
    world that is not being evaluated (or, when every run is, every run but the held-out one).

    Args:
        world_meta: the dataset's ``meta["world"]`` (``runs``, ``test_run``).
        evaluated_runs: the runs whose queries are localised.
    """
    evaluated = set(evaluated_runs)
    runs = list(world_meta["runs"])
    return [r for r in runs if r not in evaluated] or [r for r in runs if r != world_meta.get("test_run")]


def mapping_camera_height(world_path, world_meta: dict, evaluated_runs) -> tuple[float, list[str]]:
    """The rig's camera height above the ground, measured on the mapping traversals
    (:func:`mapping_runs_of`), never on the traversals being localised.

    Returns:
        ``(height_m, runs)``: the height and the mapping runs it may come from (the first ones
        :func:`rig_camera_height` finds usable).
    """
    runs = mapping_runs_of(world_meta, evaluated_runs)
    return rig_camera_height(world_path, runs), runs


def rig_camera_height(world_path, runs: Sequence[str], max_submaps: int = 2) -> float:
    """Median height of the cameras above the ground, measured on the first submaps of ``runs``.

    A constant of the rig (its mounting height), measured on the mapping traversals' own maps and
    INS poses, never on the traversal being localised.
    """
    heights = []
    for run in runs:
        lmap = load_map(Path(world_path) / "maps" / run)
        for i in range(min(int(max_submaps), len(lmap))):
            sm = lmap.load_submap(i, ground=True)
            if sm.ground_points is None or len(sm.ground_points) < 3:
                continue
            ground = GroundModel.from_points(sm.ground_points, sm.up)
            for cam in sm.cameras:
                if len(sm.cameras[cam]):
                    centres = lmap.camera_poses(i, cam)[:, :3, 3]
                    heights.append(camera_height_above_ground(centres, ground))
        if heights:
            break
    h = np.concatenate(heights) if heights else np.zeros(0)
    h = h[np.isfinite(h)]
    if not len(h):
        raise DataFormatError(f"no camera above mapped ground in the first submaps of {list(runs)}",
                              Path(world_path) / "maps")
    return float(np.median(h))
