"""Cross-traversal localisation: the held-out traversal's query images localised in the Lidar map of
*another* drive over the same streets, what a user of a Lidar map does (the map is built on one day,
the camera comes on another). The paper's protocol localises a query in the submap built from its
own drive; that protocol stays (``honest`` and the others), and this one runs beside it on the same
frames as ``cross_honest``, ``cross_random`` and ``cross_prior``.

How a query is localised, with nothing from its reference pose:

1. **Which submap.** A coarse position prior -- the query's INS/GPS position with a horizontal error
   of ``position_sigma_m`` (1 sigma per axis, seeded per image) -- picks the submap of the map
   traversal whose camera track passes nearest to it (:func:`choose_submap`).
2. **The database.** All ISS keypoints of that submap with their volumes, as the test-time database
   of the paper's protocol (the dataset's mining settings; :func:`map_database`), embedded once.
3. **The priors.** The vote estimator gets the up direction from the query's own IMU (its INS
   attitude with the IMU's error, as in the paper's protocol), the map submap's ground and the rig's
   camera height.

Errors are measured against the query's pose in the map submap's frame: from the world's truth
when it has one (the true pose relative to the map submap's true frame, which the map's points
follow up to the map drive's INS error over one submap), else from the two drives' INS poses
(``reference`` in the output says which).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..configs import Config
from ..dataset import resample_volume
from ..errors import ConfigError, DataFormatError
from ..geometry import invert_se3
from ..keypoints import iss_keypoints
from ..lidar_map import load_map
from ..mining import extract_volumes, level_rotation, MiningConfig, test_iss_config
from ..pose_voting import GroundModel
from ..robotcar import G_CAMERA_IMAGE
from ..utils import rng
from .queries import localize_test_query, VoteContext



@dataclass(frozen=True)
class CrossTraversalConfig(Config):
    """Where the map comes from and how its submap is chosen.

    ``map_run``: the traversal whose Lidar map the queries are localised in (None: the first mapping
    traversal). ``position_sigma_m``: the coarse position prior's horizontal error, 1 sigma per axis
    (a consumer GPS in a street; the INS position plus this error). ``estimators``: which of the
    evaluation's estimators also run the cross rows (None: all).
    """

    map_run: str | None = None
    position_sigma_m: float = 5.0
    estimators: tuple | None = None     # the estimators of the cross rows (None: every one evaluated)

    def validate(self):
        if not self.position_sigma_m >= 0:
            raise ConfigError(f"position_sigma_m must be >= 0, got {self.position_sigma_m}")
        if self.estimators is not None and not len(self.estimators):
            raise ConfigError("estimators of the cross rows: None (all) or at least one")


@dataclass
class MapSubmap:
    """One submap of the map traversal as a localisation database.

    ``points3d`` (M, 3) the ISS keypoints (submap frame), ``volumes`` (M, num_points, 3) their
    volumes, ``ground`` its :class:`mmn.pose_voting.GroundModel`, ``origin`` / ``origin_true``
    ``T_ned_submap`` from the map drive's INS / the truth (None without truth).
    """

    run: str
    submap: int
    points3d: np.ndarray
    volumes: np.ndarray
    ground: Any
    origin: np.ndarray
    origin_true: np.ndarray | None


class MapTraversal:
    """The submaps of the map traversal, their camera tracks (for :func:`choose_submap`), and their
    databases (built on first use, kept)."""

    def __init__(self, world_path, run: str, mining_config: MiningConfig, num_points: int, seed: int = 0):
        self.world_path = Path(world_path)
        self.run = run
        self.lmap = load_map(self.world_path / "maps" / run)
        self.mining_config = mining_config
        self.num_points = int(num_points)
        self.seed = int(seed)
        self.tracks = []            # per submap: (N, 3) camera centres in the NED frame (INS)
        for i, entry in enumerate(self.lmap.submaps):
            origin = np.asarray(entry["origin"], np.float64)
            centres = [self.lmap.camera_poses(i, cam)[:, :3, 3] for cam in entry["cameras"]
                       if len(entry["cameras"][cam])]
            c = np.concatenate(centres) if centres else np.zeros((0, 3))
            self.tracks.append(c @ origin[:3, :3].T + origin[:3, 3])
        self._databases: dict[int, MapSubmap] = {}

    def database(self, submap: int) -> MapSubmap:
        if submap not in self._databases:
            self._databases[submap] = map_database(self.lmap, submap, self.mining_config, self.num_points,
                                                   self.seed)
        return self._databases[submap]


def map_database(lmap, submap: int, config: MiningConfig, num_points: int, seed: int = 0) -> MapSubmap:
    """The test-time database of one submap of any traversal: every ISS keypoint (the test ISS
    settings) with at least ``min_volume_points`` neighbours within the volume radius, and its volume.

    Args:
        lmap: a :class:`mmn.lidar_map.LidarMap`.
        submap: the submap's index.
        config: the mining settings (the dataset's).
        num_points: points per volume fed to the network.
    """
    from scipy.spatial import cKDTree

    sm = lmap.load_submap(int(submap), ground=True)
    if sm.ground_points is None or len(sm.ground_points) < 3:
        raise DataFormatError(f"submap {submap} has no ground points", lmap.path / "index.json")
    ground = GroundModel.from_points(sm.ground_points, sm.up, source=str(lmap.path))
    pts = sm.points.astype(np.float64)
    kp3 = iss_keypoints(pts, test_iss_config(config))
    if len(kp3) == 0:
        return MapSubmap(lmap.run, int(submap), np.zeros((0, 3)), np.zeros((0, num_points, 3), np.float32),
                         ground, sm.origin, sm.origin_true)
    tree = cKDTree(pts)
    nvol = np.asarray(tree.query_ball_point(kp3.positions, config.volume_radius_m, return_length=True)) - 1
    keep = np.flatnonzero(nvol >= config.min_volume_points)
    centres = kp3.index[keep]
    seeds = [(config.seed, "volume", lmap.run, int(sm.id), int(c)) for c in centres]
    stored, real = extract_volumes(pts, tree, centres, config.volume_radius_m, config.volume_points,
                                   level_rotation(sm.origin), seeds)
    volumes = np.stack([resample_volume(stored[m], int(real[m]), num_points,
                                        (seed, "cross-points", lmap.run, int(sm.id), int(centres[m])))
                        for m in range(len(centres))]) if len(centres) else np.zeros((0, num_points, 3), np.float32)
    return MapSubmap(lmap.run, int(submap), kp3.positions[keep].astype(np.float64), volumes, ground,
                     sm.origin, sm.origin_true)


def position_prior(T_ned_camera: np.ndarray, sigma_m: float, seed: int, image_id: str) -> np.ndarray:
    """The coarse position prior: the camera's NED position with a seeded horizontal error."""
    p = np.asarray(T_ned_camera, np.float64)[:3, 3].copy()
    if sigma_m:
        p[:2] += rng(seed, "position-prior", image_id).normal(scale=float(sigma_m), size=2)
    return p


def choose_submap(prior_ned: np.ndarray, tracks: Sequence[np.ndarray]) -> tuple[int, float]:
    """(submap, horizontal distance in m) of the camera track passing nearest to the prior position."""
    best, dist = -1, np.inf
    for i, c in enumerate(tracks):
        if len(c):
            d = float(np.min(np.linalg.norm(c[:, :2] - prior_ned[:2], axis=1)))
            if d < dist:
                best, dist = i, d
    if best < 0:
        raise DataFormatError("the map traversal has no camera track")
    return best, dist


def retarget_query(query, database: MapSubmap, T_ned_camera_ins: np.ndarray,
                   T_ned_camera_true: np.ndarray | None):
    """The query as seen from the map submap: its database and its reference pose in that frame;
    nothing of the query's ground truth (pairs, true points, classes) is kept.

    Returns:
        (the retargeted query, which reference: ``"truth"`` or ``"ins"``).
    """
    if T_ned_camera_true is not None and database.origin_true is not None \
            and np.all(np.isfinite(T_ned_camera_true)):
        T_ref, reference = invert_se3(np.asarray(database.origin_true)) @ T_ned_camera_true, "truth"
    else:
        T_ref, reference = invert_se3(np.asarray(database.origin)) @ T_ned_camera_ins, "ins"
    M = len(database.points3d)
    rt = dataclasses.replace(
        query, submap=database.submap, volumes=database.volumes, volume_ids=np.arange(M),
        points3d=database.points3d, points3d_true=np.full((M, 3), np.nan), labels3d=np.full(M, 255, np.uint8),
        gt_pairs=np.zeros((0, 2), np.int64), gt_correct=np.zeros(0, bool), T_submap_camera=T_ref,
        T_submap_camera_true=np.full((4, 4), np.nan))
    return rt, reference


class CrossTraversal:
    """Localises the queries of one evaluation in the map traversal (see the module docstring).

    Args:
        world_path: the world folder (its ``maps/``).
        config: a :class:`CrossTraversalConfig`.
        map_run: the map traversal (resolved: ``config.map_run`` or the first mapping traversal).
        mining_config: the dataset's mining settings (the database is built the same way).
        num_points: points per volume of the model.
        embed_volumes: ``(K, num_points, 3) -> (K, D)`` descriptors (the model's volume branch).
        camera_height_m, likelihood, imu_tilt_sigma_deg: as for the same-drive vote estimator.
        seed: the evaluation's seed.
    """

    def __init__(self, world_path, config: CrossTraversalConfig, map_run: str, mining_config: MiningConfig,
                 num_points: int, embed_volumes, camera_height_m: float | None = None, likelihood=None,
                 imu_tilt_sigma_deg: float = 0.0, seed: int = 0):
        self.world_path = Path(world_path)
        self.config = config
        self.map = MapTraversal(world_path, map_run, mining_config, num_points, seed)
        self.embed_volumes = embed_volumes
        self.camera_height_m = camera_height_m
        self.likelihood = likelihood
        self.imu_tilt_sigma_deg = float(imu_tilt_sigma_deg)
        self.seed = int(seed)
        self._descriptors: dict[int, np.ndarray] = {}
        self._query_maps: dict[str, Any] = {}

    def info(self) -> dict:
        return {"map_run": self.map.run, "position_sigma_m": float(self.config.position_sigma_m),
                "submap_choice": "the map traversal's submap whose camera track passes nearest to the "
                                 "query's INS/GPS position plus the stated horizontal error",
                "database": "every ISS keypoint of that submap with its volume (the test-time rule)",
                "gravity": "the query's own INS roll and pitch with the IMU's error",
                "databases_built": sorted(self._descriptors)}

    def _descriptors_of(self, submap: int) -> tuple[MapSubmap, np.ndarray]:
        db = self.map.database(submap)
        if submap not in self._descriptors:
            self._descriptors[submap] = np.asarray(self.embed_volumes(db.volumes), np.float32)
        return db, self._descriptors[submap]

    def plan(self, query) -> CrossPlan:
        """Everything but the localisation itself for one query: the position prior, the chosen map
        submap (its database embedded on first use), the retargeted query, its up direction.
        Runs where the model is; :func:`localize_cross_plan` can then run anywhere."""
        if query.run not in self._query_maps:
            self._query_maps[query.run] = load_map(self.world_path / "maps" / query.run)
        entry = self._query_maps[query.run].submaps[int(query.submap)]
        origin = np.asarray(entry["origin"], np.float64)
        T_ned_ins = origin @ np.asarray(query.T_submap_camera, np.float64)
        T_ned_true = None
        if entry.get("origin_true") is not None and np.all(np.isfinite(query.T_submap_camera_true)):
            T_ned_true = np.asarray(entry["origin_true"], np.float64) @ np.asarray(query.T_submap_camera_true)
        prior_ned = position_prior(T_ned_ins, self.config.position_sigma_m, self.seed, query.image_id)
        submap, track_m = choose_submap(prior_ned, self.map.tracks)
        db, volume_desc = self._descriptors_of(submap)
        rt, reference = retarget_query(query, db, T_ned_ins, T_ned_true)
        rt = dataclasses.replace(rt, volumes=None)      # the descriptors are all localisation needs
        up_query = -origin[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        R_submap_image = np.asarray(query.T_submap_camera)[:3, :3] @ G_CAMERA_IMAGE[:3, :3]
        vote = None
        if self.camera_height_m is not None:
            vote = VoteContext(db.ground, self.camera_height_m, self.likelihood, self.imu_tilt_sigma_deg,
                               gravity_source=(R_submap_image, up_query))
        true_xy = (T_ned_true if T_ned_true is not None else T_ned_ins)[:2, 3]
        frame = dict(submap=int(query.submap), map_run=self.map.run, map_submap=int(submap),
                     position_prior_error_m=float(np.linalg.norm(prior_ned[:2] - true_xy)),
                     track_distance_m=track_m, reference=reference)
        return CrossPlan(rt, volume_desc, vote, frame, self.seed)

    def localize(self, query, patch_desc: np.ndarray, *, estimators: Sequence[str], settings) -> list:
        """The ``cross_*`` records of one query (honest, random and prior in the map traversal)."""
        return localize_cross_plan(self.plan(query), patch_desc, estimators=estimators, settings=settings)


@dataclass
class CrossPlan:
    """One query made ready for the map traversal (:meth:`CrossTraversal.plan`): the retargeted
    query (no volumes), the map submap's volume descriptors, the vote context, the record fields."""

    query: Any
    volume_desc: np.ndarray
    vote: Any
    frame: dict
    seed: int


def localize_cross_plan(plan: CrossPlan, patch_desc: np.ndarray, *, estimators: Sequence[str],
                        settings) -> list:
    """The ``cross_*`` records of one planned query (honest, random and prior in the map traversal)."""
    records = localize_test_query(plan.query, patch_desc, plan.volume_desc, protocols=("honest", "random", "prior"),
                                  estimators=estimators, settings=settings, seed=plan.seed, vote=plan.vote)
    for r in records:
        r.protocol = "cross_" + r.protocol
        r.frame.update(plan.frame)
    return records
