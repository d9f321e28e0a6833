"""Lidar map reconstruction: push-broom scans + INS -> disjoint 60 m submaps, ground removed.

Stage 1 of the pipeline (notebook 01). Works on any run folder in the RobotCar layout, synthetic or
real::

    python -m mmn map WORLD_DIR                # every run of a synthetic world -> WORLD_DIR/maps/<run>
    python -m mmn map /data/2014-06-26-09-53-12 --out /data/maps/2014-06-26-09-53-12

How a submap is built (the paper's Sec. IV-A, with the details of the authors' code):

1. Every scan is placed with the INS pose interpolated at its timestamp and the laser extrinsics:
   ``p_world = T_ins(t_scan) @ G_ins_laser @ [x, y, 0, 1]``.
2. The traversal is cut into disjoint submaps every ``submap_length_m`` (60 m) of cumulative travel.
3. Each submap is expressed in its local frame: the laser pose at the submap's first camera frame.
4. The ground is removed per submap, either with the paper's single RANSAC plane (0.6 m tolerance)
   or, by default, with a local ground surface that follows slopes, camber and kerbs (``grid``).

For a synthetic world, every point also carries its ground-truth class and its position rebuilt with
the *true* poses (fields ``label`` and ``tx ty tz``), so later stages can measure against truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import classes, configs
from .errors import ConfigError, DataFormatError, MissingFileError, MMNWarning
from .configs import Config
from .geometry import invert_se3
from .inputs import add_input_arguments, folder_of, world_from_args
from .pointcloud import read_cloud, write_cloud
from .robotcar import InsTable, read_ins, RobotCarRun
from .sources import open_source
from .utils import import_open3d, progress, read_json, rng, run_stage, write_json_atomic


INDEX_FORMAT = "mmn-lidar-map/1"


# ================================================================================ configuration
@dataclass
class MapConfig(Config):
    """How submaps are cut and how the ground is removed."""

    submap_length_m: float = 60.0
    min_last_submap_m: float = 30.0   # a shorter tail of the traversal is dropped
    min_range_m: float = 1.0          # returns closer than this hit the vehicle itself
    max_range_m: float = 50.0
    ground: str = "grid"              # "grid" (default, follows slopes and kerbs) or "plane" (paper)
    plane_threshold_m: float = 0.6    # the paper's single-plane tolerance
    plane_iterations: int = 1000
    grid_cell_m: float = 1.0          # ground surface resolution
    grid_window_m: float = 6.0        # objects narrower than this are not mistaken for ground
    grid_threshold_m: float = 0.25    # height above the local ground surface still called ground
    grid_band_m: float = 0.3          # points this close above the opened surface refine it
    grid_low_m: float = 0.08          # below this, a point is ground whatever its normal
    grid_min_cos_up: float = 0.8      # above it, only upward-facing points are ground
    format: str = "pcd"               # "pcd" or "ply"
    seed: int = 0

    def validate(self):
        if self.ground not in ("grid", "plane"):
            raise ConfigError(f"ground removal must be 'grid' or 'plane', got {self.ground!r}")
        if self.format not in ("pcd", "ply"):
            raise ConfigError(f"format must be 'pcd' or 'ply', got {self.format!r}")
        if self.submap_length_m <= 0:
            raise ConfigError("submap_length_m must be positive")


configs.register("map", "default", MapConfig(), "grid ground removal (follows slopes and kerbs)")
configs.register("map", "paper", MapConfig(ground="plane"), "the paper's single-plane ground removal")


# ===================================================================================== the data
@dataclass
class Submap:
    """One submap, in its local frame (the laser pose at its first camera frame)."""

    id: int
    run: str
    points: np.ndarray            # (N, 3) float32, ground removed
    intensity: np.ndarray         # (N,) float32 lidar reflectance
    labels: np.ndarray            # (N,) uint8 ground-truth class (255 = unknown)
    origin: np.ndarray            # (4, 4) T_ned_submap from the INS
    t_start: int
    t_end: int
    cameras: dict                 # camera -> int64 timestamps inside the submap's time range
    true_points: np.ndarray | None = None    # (N, 3) the same points built with the true poses
    origin_true: np.ndarray | None = None    # (4, 4) the submap frame under the true poses
    ground_points: np.ndarray | None = None  # (G, 3) the removed ground
    ground_labels: np.ndarray | None = None
    ground_true_points: np.ndarray | None = None

    @property
    def up(self) -> np.ndarray:
        """Unit vector pointing up (against gravity) in the submap frame."""
        return -self.origin[:3, :3].T @ np.array([0.0, 0.0, 1.0])

    @property
    def all_points(self) -> np.ndarray:
        """Ground and non-ground points together (the map before ground removal)."""
        if self.ground_points is None:
            return self.points
        return np.concatenate([self.points, self.ground_points])


@dataclass
class LidarMap:
    """The submaps of one run, as written by :func:`build_map` (``maps/<run>/index.json``)."""

    path: Path
    index: dict

    @property
    def run(self) -> str:
        return self.index["run"]

    @property
    def submaps(self) -> list[dict]:
        return self.index["submaps"]

    def __len__(self) -> int:
        return len(self.submaps)

    @property
    def run_path(self) -> Path:
        return (self.path / self.index["run_path"]).resolve()

    def robotcar_run(self) -> RobotCarRun:
        """The run, with the SDK folders it was built with (else looked up as RobotCarRun does)."""
        sdk = {k: (self.path / self.index[k]).resolve() for k in ("models_path", "extrinsics_path")
               if self.index.get(k)}
        return RobotCarRun(self.run_path, models_dir=sdk.get("models_path"),
                           extrinsics_dir=sdk.get("extrinsics_path"))

    def load_submap(self, i: int, ground: bool = True) -> Submap:
        entry = self.submaps[i]
        f = read_cloud(self.path / entry["file"])
        sm = Submap(
            id=int(entry["id"]), run=self.run,
            points=np.stack([f["x"], f["y"], f["z"]], 1).astype(np.float32),
            intensity=f.get("intensity", np.zeros(len(f["x"]), np.float32)),
            labels=f.get("label", np.full(len(f["x"]), classes.UNKNOWN, np.uint8)),
            origin=np.array(entry["origin"], dtype=np.float64),
            t_start=int(entry["t_start"]), t_end=int(entry["t_end"]),
            cameras={c: np.array(v, dtype=np.int64) for c, v in entry["cameras"].items()},
            origin_true=None if entry.get("origin_true") is None else np.array(entry["origin_true"]),
        )
        if "tx" in f:
            sm.true_points = np.stack([f["tx"], f["ty"], f["tz"]], 1).astype(np.float32)
        if ground and entry.get("ground_file"):
            g = read_cloud(self.path / entry["ground_file"])
            sm.ground_points = np.stack([g["x"], g["y"], g["z"]], 1).astype(np.float32)
            sm.ground_labels = g.get("label", np.full(len(g["x"]), classes.UNKNOWN, np.uint8))
            if "tx" in g:
                sm.ground_true_points = np.stack([g["tx"], g["ty"], g["tz"]], 1).astype(np.float32)
        return sm

    def camera_poses(self, i: int, camera: str, timestamps=None, true: bool = False) -> np.ndarray:
        """Camera poses ``T_submap_camera`` (N, 4, 4) of submap ``i`` (INS-based, or true)."""
        entry = self.submaps[i]
        run = self.robotcar_run()
        ts = np.array(entry["cameras"][camera] if timestamps is None else timestamps, dtype=np.int64)
        if true:
            truth = _truth_files(run.path)
            if truth is None:
                raise MissingFileError("no ground truth for this run (not a synthetic world)", run.path)
            ins = read_ins(truth["ins_true"])
            origin = np.array(entry["origin_true"])
        else:
            ins = run.ins
            origin = np.array(entry["origin"])
        return invert_se3(origin) @ ins.poses_at(ts) @ run.rig.T_ins_camera(camera)


def load_map(path: str | os.PathLike) -> LidarMap:
    """Open ``maps/<run>`` (or its ``index.json``)."""
    path = Path(path)
    if path.name == "index.json":
        path = path.parent
    index = read_json(path / "index.json")
    if index.get("format") != INDEX_FORMAT:
        raise DataFormatError(f"not an mmn Lidar map index (format {index.get('format')!r})",
                              path / "index.json")
    return LidarMap(path, index)


# ==================================================================================== building
def _truth_files(run_dir: Path) -> dict | None:
    """Ground-truth files of a synthetic run (``<world>/ground_truth/<run>/``), or None."""
    gt = run_dir.parent / "ground_truth" / run_dir.name
    if not (gt / "ins_true.csv").exists():
        return None
    return {"ins_true": gt / "ins_true.csv", "labels": gt / "lms_front_labels.npz"}


def _present(timestamps: np.ndarray, path_of, folder: Path, what: str) -> np.ndarray:
    """The timestamps whose files exist (a RobotCar download may lack whole chunks), with a warning."""
    keep = np.fromiter((path_of(int(t)).exists() for t in timestamps), bool, len(timestamps))
    if not keep.all():
        warnings.warn(f"{folder}: {int((~keep).sum())} of {len(keep)} {what} listed in the timestamps have "
                      "no file (chunks not downloaded?); left out", MMNWarning, stacklevel=3)
    return timestamps[keep]


def _load_scans(run: RobotCarRun, timestamps: np.ndarray, cfg: MapConfig):
    """Read scans -> points in the laser frame (P, 3), reflectance (P,), scan index (P,), beam (P,)."""
    pts, refl, scan_idx, keep_idx = [], [], [], []
    for i, ts in enumerate(timestamps):      # one submap's scans: the submap bar is the stage's
        s = run.scan(ts)
        r = np.hypot(s[:, 0], s[:, 1])
        keep = (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
        pts.append(s[keep, :2])
        refl.append(s[keep, 2])
        scan_idx.append(np.full(int(keep.sum()), i, np.int64))
        keep_idx.append(np.flatnonzero(keep))
    if not pts:
        return (np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))
    xy = np.concatenate(pts)
    xyz = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
    return xyz, np.concatenate(refl), np.concatenate(scan_idx), np.concatenate(keep_idx)


def _place(points_laser: np.ndarray, scan_idx: np.ndarray, T_submap_laser: np.ndarray) -> np.ndarray:
    """Transform laser-frame points with their scan's pose (vectorised over all points)."""
    R = T_submap_laser[scan_idx, :3, :3]
    t = T_submap_laser[scan_idx, :3, 3]
    return np.einsum("nij,nj->ni", R, points_laser) + t


def cut_submaps(ins: InsTable, t_from: int, t_to: int, length_m: float, min_last_m: float):
    """Time ranges ``[t_start, t_end)`` of consecutive ``length_m`` stretches of INS travel."""
    sel = (ins.timestamps >= t_from) & (ins.timestamps <= t_to)
    ts = ins.timestamps[sel]
    xyz = ins.xyzrpy[sel, :3]
    if len(ts) < 2:
        return []
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    ranges = []
    k = 0
    while True:
        lo, hi = k * length_m, (k + 1) * length_m
        i0 = int(np.searchsorted(s, lo, side="left"))
        if i0 >= len(ts) - 1:
            break
        i1 = int(np.searchsorted(s, hi, side="left"))
        if i1 >= len(ts):
            if s[-1] - lo >= min_last_m:
                ranges.append((int(ts[i0]), int(ts[-1]) + 1, float(s[-1] - lo)))
            break
        ranges.append((int(ts[i0]), int(ts[i1]), float(length_m)))
        k += 1
    return ranges


def _level_frame(up: np.ndarray) -> np.ndarray:
    """A rotation whose third row is ``up``: maps submap points to (a, b, height)."""
    up = up / np.linalg.norm(up)
    a = np.cross(up, [0.0, 0.0, 1.0] if abs(up[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    return np.stack([a, b, up])


def ground_mask_plane(points: np.ndarray, up: np.ndarray, cfg: MapConfig, seed_key=0) -> np.ndarray:
    """The paper's ground removal: one RANSAC plane per submap (MSAC cost), ``plane_threshold_m``.

    Candidate planes are restricted to roughly horizontal ones (within 20 degrees) so that a large
    facade is never taken for the ground.
    """
    n = len(points)
    if n < 3:
        return np.zeros(n, bool)
    g = rng(cfg.seed, "ground-plane", seed_key)
    sample = points if n <= 50000 else points[g.choice(n, 50000, replace=False)]
    thr = cfg.plane_threshold_m
    best_cost, best = np.inf, None
    idx = g.integers(0, len(sample), size=(cfg.plane_iterations, 3))
    p0, p1, p2 = sample[idx[:, 0]], sample[idx[:, 1]], sample[idx[:, 2]]
    normals = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    normals[ok] /= norm[ok, None]
    ok &= np.abs(normals @ up) > np.cos(np.radians(20))
    for k in np.flatnonzero(ok):
        dist = np.abs((sample - p0[k]) @ normals[k])
        cost = np.minimum(dist, thr).sum()  # MSAC: inliers cost their distance, outliers the threshold
        if cost < best_cost:
            best_cost, best = cost, (normals[k], p0[k])
    if best is None:
        return np.zeros(n, bool)
    nrm, p = best
    inl = np.abs((points - p) @ nrm) < thr
    # One least-squares refit on the inliers, then the final inlier set.
    c = points[inl].mean(0)
    _, _, vt = np.linalg.svd(points[inl] - c, full_matrices=False)
    nrm = vt[-1]
    return np.abs((points - c) @ nrm) < thr


def ground_surface(points: np.ndarray, up: np.ndarray, cfg: MapConfig):
    """Estimate the local ground height on a grid.

    Returns ``(R, ab0, cell, est, cos_up)``: the level frame (rows: two horizontal axes and up), the
    grid origin and cell size, the ground height per cell, and for every point the |cos| between
    its local normal and up (NaN where not computed: points far above the ground).
    """
    from scipy import ndimage

    R = _level_frame(up)
    q = points @ R.T
    cell = cfg.grid_cell_m
    ab0 = q[:, :2].min(0) - cell
    ij = np.floor((q[:, :2] - ab0) / cell).astype(np.int64)
    shape = tuple(ij.max(0) + 2)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    h = q[:, 2]
    # Lowest point per cell (ground is the lowest surface under most cells).
    low = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(low, flat, h)
    low = low.reshape(shape)
    # Grey opening removes objects narrower than the window (cars, bollards, trunks) but not terrain.
    # Empty cells must not take part: +inf for the erosion, -inf for the dilation.
    w = max(3, int(round(cfg.grid_window_m / cell)) | 1)
    eroded = ndimage.minimum_filter(low, size=w, mode="nearest")
    eroded[~np.isfinite(eroded)] = -np.inf
    opened = ndimage.maximum_filter(eroded, size=w, mode="nearest")
    opened[~np.isfinite(opened)] = np.nan
    # Refine with the upward-facing points close above the opened surface: wall bases and kerb
    # faces, which face sideways, would bias the estimate upwards.
    ref = opened.reshape(-1)[flat]
    band = np.flatnonzero(np.isfinite(ref) & ((h - ref) < cfg.grid_threshold_m + 0.5))
    cos_up = np.full(len(points), np.nan)
    if band.size >= 3:
        cos_up[band] = _vertical_normals(points[band], up)
    near = np.isfinite(ref) & ((h - ref) < cfg.grid_band_m) & (cos_up > cfg.grid_min_cos_up)
    sums = np.bincount(flat[near], weights=h[near], minlength=low.size)
    cnt = np.bincount(flat[near], minlength=low.size)
    est = np.where(cnt > 0, sums / np.maximum(cnt, 1), np.nan).reshape(shape)
    # Cells without ground returns take the nearest estimated cell.
    missing = ~np.isfinite(est)
    if missing.all():
        est = np.where(np.isfinite(opened), opened, np.nanmin(np.where(np.isfinite(low), low, np.nan)))
        missing = ~np.isfinite(est)
    if missing.any():
        _, (ii, jj) = ndimage.distance_transform_edt(missing, return_indices=True)
        est = est[ii, jj]
    est = ndimage.median_filter(est, size=3, mode="nearest")
    return R, ab0, cell, est, cos_up


def _vertical_normals(points: np.ndarray, up: np.ndarray, k: int = 16) -> np.ndarray:
    """|cos| of the angle between each point's local surface normal (PCA of k neighbours) and up."""
    o3d = import_open3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    return np.abs(np.asarray(pc.normals) @ up)


def ground_mask_grid(points: np.ndarray, up: np.ndarray, cfg: MapConfig) -> np.ndarray:
    """Default ground removal: points close above a local ground surface that follows slopes and kerbs.

    A point is ground when it lies within ``grid_threshold_m`` of the surface and faces up (its local
    normal within ~35 degrees of vertical), or when it lies within ``grid_low_m`` whatever its normal
    (kerb faces, noisy returns). Wall bases therefore stay in the map.
    """
    if len(points) == 0:
        return np.zeros(0, bool)
    R, ab0, cell, est, cos_up = ground_surface(points, up, cfg)
    q = points @ R.T
    # Bilinear interpolation of the cell-centre heights.
    f = (q[:, :2] - ab0) / cell - 0.5
    i0 = np.clip(np.floor(f).astype(np.int64), 0, np.array(est.shape) - 2)
    fr = np.clip(f - i0, 0.0, 1.0)
    e00 = est[i0[:, 0], i0[:, 1]]
    e10 = est[i0[:, 0] + 1, i0[:, 1]]
    e01 = est[i0[:, 0], i0[:, 1] + 1]
    e11 = est[i0[:, 0] + 1, i0[:, 1] + 1]
    g = (e00 * (1 - fr[:, 0]) * (1 - fr[:, 1]) + e10 * fr[:, 0] * (1 - fr[:, 1])
         + e01 * (1 - fr[:, 0]) * fr[:, 1] + e11 * fr[:, 0] * fr[:, 1])
    dh = q[:, 2] - g
    facing_up = np.nan_to_num(cos_up, nan=0.0) > cfg.grid_min_cos_up
    return (dh < cfg.grid_low_m) | ((dh < cfg.grid_threshold_m) & facing_up)


def remove_ground(points: np.ndarray, up: np.ndarray, cfg: MapConfig, seed_key=0) -> np.ndarray:
    """Boolean mask of ground points, with the method chosen in ``cfg``."""
    if cfg.ground == "plane":
        return ground_mask_plane(points, up, cfg, seed_key)
    return ground_mask_grid(points, up, cfg)


def build_map(run_dir, out_dir: str | os.PathLike | None = None,
              config: MapConfig | None = None, overwrite: bool = False,
              show_progress: bool | None = None) -> LidarMap:
    """Build the submaps of one run and write them to ``out_dir`` (default ``<world>/maps/<run>``).

    ``run_dir`` is a run folder or a :class:`mmn.robotcar.RobotCarRun` (with its SDK folders, as a
    run source's ``run(name)`` gives it). Scans and images whose files are missing (a download
    without some chunks) are left out with a warning. Resumable: a finished map (``index.json``
    with the same configuration) is returned as is, and submap files already written are reused.
    ``show_progress`` False: no bar (a caller with its own, one per stage); None: ``MMN_PROGRESS``.
    """
    cfg = config or MapConfig()
    run = run_dir if isinstance(run_dir, RobotCarRun) else RobotCarRun(run_dir)
    out = Path(out_dir) if out_dir else run.path.parent / "maps" / run.name
    cfg_dict = dataclasses.asdict(cfg)
    index_path = out / "index.json"
    if index_path.exists() and not overwrite:
        existing = load_map(out)
        complete = all((out / e[k]).exists() for e in existing.submaps for k in ("file", "ground_file"))
        if existing.index.get("config") == cfg_dict and complete:
            return existing
    out.mkdir(parents=True, exist_ok=True)

    ins = run.ins
    rig = run.rig
    lidar_ts = run.timestamps(RobotCarRun.LIDAR)
    t0, t1 = ins.time_range
    inside = (lidar_ts >= t0) & (lidar_ts <= t1)
    if (~inside).any():
        warnings.warn(f"{run.path}: {int((~inside).sum())} scans outside the INS time range are "
                      "skipped", MMNWarning, stacklevel=2)
    lidar_ts = _present(lidar_ts[inside], run.scan_path, run.path / RobotCarRun.LIDAR, "scans")
    if lidar_ts.size == 0:
        raise DataFormatError("no lidar scan lies inside the INS time range", run.path)
    cams = {c: _present(run.timestamps(c), lambda t, c=c: run.image_path(c, t), run.path / c, "images")
            for c in run.cameras}
    truth = _truth_files(run.path)
    ins_true = read_ins(truth["ins_true"]) if truth else None
    labels_all = None
    if truth and truth["labels"].exists():
        with np.load(truth["labels"], allow_pickle=False) as z:
            labels_all = {"timestamps": z["timestamps"], "offsets": z["offsets"], "labels": z["labels"]}

    ranges = cut_submaps(ins, int(lidar_ts[0]), int(lidar_ts[-1]), cfg.submap_length_m,
                         cfg.min_last_submap_m)
    if not ranges:
        raise DataFormatError("the run is too short for a single submap", run.path)
    entries = []
    ext = cfg.format
    for k, (ts0, ts1, length) in enumerate(progress(ranges, desc=f"submaps {run.name}",
                                                    disable=True if show_progress is False else None)):
        sel = (lidar_ts >= ts0) & (lidar_ts < ts1)
        scan_ts = lidar_ts[sel]
        cam_in = {c: ts[(ts >= ts0) & (ts < ts1) & (ts >= t0) & (ts <= t1)] for c, ts in cams.items()}
        first_cam = min([int(v[0]) for v in cam_in.values() if v.size], default=int(ts0))
        T_origin = ins.poses_at([first_cam])[0] @ rig.G_ins_laser
        entry = {"id": k, "file": f"submap_{k:03d}.{ext}", "ground_file": f"submap_{k:03d}_ground.{ext}",
                 "origin": T_origin.tolist(), "origin_true": None, "t_start": int(ts0),
                 "t_end": int(ts1), "origin_timestamp": first_cam, "length_m": length,
                 "num_scans": int(scan_ts.size),
                 "cameras": {c: v.tolist() for c, v in cam_in.items()}}
        if ins_true is not None:
            entry["origin_true"] = (ins_true.poses_at([first_cam])[0] @ rig.G_ins_laser).tolist()
        done = (out / entry["file"]).exists() and (out / entry["ground_file"]).exists()
        if done and not overwrite:
            f = read_cloud(out / entry["file"])
            g = read_cloud(out / entry["ground_file"])
            entry["num_points"] = int(len(f["x"]))
            entry["num_ground_points"] = int(len(g["x"]))
            entries.append(entry)
            continue
        pts_l, refl, sidx, beam = _load_scans(run, scan_ts, cfg)
        T_sub_laser = invert_se3(T_origin) @ ins.poses_at(scan_ts) @ rig.G_ins_laser
        pts = _place(pts_l, sidx, T_sub_laser)
        fields = {"x": pts[:, 0].astype(np.float32), "y": pts[:, 1].astype(np.float32),
                  "z": pts[:, 2].astype(np.float32), "intensity": refl.astype(np.float32)}
        if labels_all is not None:
            fields["label"] = _labels_for(labels_all, scan_ts, sidx, beam, run.path)
        else:
            fields["label"] = np.full(len(pts), classes.UNKNOWN, np.uint8)
        if ins_true is not None:
            T_true = np.array(entry["origin_true"])
            T_sub_laser_true = invert_se3(T_true) @ ins_true.poses_at(scan_ts) @ rig.G_ins_laser
            tp = _place(pts_l, sidx, T_sub_laser_true)
            fields.update(tx=tp[:, 0].astype(np.float32), ty=tp[:, 1].astype(np.float32),
                          tz=tp[:, 2].astype(np.float32))
        up = -T_origin[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        gmask = remove_ground(pts, up, cfg, seed_key=(run.name, k))
        write_cloud(out / entry["ground_file"], {n: v[gmask] for n, v in fields.items()})
        write_cloud(out / entry["file"], {n: v[~gmask] for n, v in fields.items()})
        entry["num_points"] = int((~gmask).sum())
        entry["num_ground_points"] = int(gmask.sum())
        if entry["num_points"] == 0:
            warnings.warn(f"{out / entry['file']}: submap {k} has no points after ground removal",
                          MMNWarning, stacklevel=2)
        entries.append(entry)

    index = {"format": INDEX_FORMAT, "run": run.name,
             "run_path": os.path.relpath(run.path, out),
             **{k: os.path.relpath(d, out) for k, d in (("models_path", run.models_dir),
                                                        ("extrinsics_path", run.extrinsics_dir)) if d},
             "config": cfg_dict,
             "submap_length_m": cfg.submap_length_m,
             "ground_removal": {"method": cfg.ground,
                                **({"threshold_m": cfg.plane_threshold_m} if cfg.ground == "plane" else
                                   {"cell_m": cfg.grid_cell_m, "window_m": cfg.grid_window_m,
                                    "threshold_m": cfg.grid_threshold_m})},
             "frame": "each submap: the laser pose at its first camera frame (origin = T_ned_submap)",
             "has_truth": ins_true is not None, "submaps": entries}
    write_json_atomic(index_path, index)
    return LidarMap(out, index)


def _labels_for(labels_all: dict, scan_ts: np.ndarray, sidx: np.ndarray, beam: np.ndarray,
                run_path: Path) -> np.ndarray:
    pos = np.searchsorted(labels_all["timestamps"], scan_ts)
    if (pos >= len(labels_all["timestamps"])).any() or \
            (labels_all["timestamps"][np.minimum(pos, len(labels_all["timestamps"]) - 1)] != scan_ts).any():
        raise DataFormatError("lidar labels do not cover every scan", run_path)
    start = labels_all["offsets"][pos]
    return labels_all["labels"][start[sidx] + beam].astype(np.uint8)


def build_world_maps(world_dir: str | os.PathLike, config: MapConfig | None = None,
                     runs: list[str] | None = None, overwrite: bool = False) -> dict[str, LidarMap]:
    """Build the maps of every run of a run source (a world or a RobotCar workspace:
    ``DIR/maps/<run>``)."""
    source = open_source(world_dir)
    names = runs or source.runs
    maps = {}
    bar = progress(names, desc="maps (runs)", unit="run")
    for r in bar:                   # one bar for the stage, the run being built beside it
        bar.set_postfix_str(r)
        maps[r] = build_map(source.run(r), source.path / "maps" / r, config, overwrite, show_progress=False)
    return maps


# =================================================================================== evaluation
def ground_removal_scores(submap: Submap) -> dict:
    """Precision and recall of ground removal against the ground-truth classes of the points."""
    if submap.ground_labels is None:
        raise MissingFileError("submap loaded without its ground points")
    removed_true = classes.is_ground(submap.ground_labels)
    kept_true = classes.is_ground(submap.labels)
    known = (submap.ground_labels != classes.UNKNOWN).all() and (submap.labels != classes.UNKNOWN).all()
    if not known:
        raise MissingFileError("no ground-truth classes in this map (real data?)")
    tp = int(removed_true.sum())
    precision = tp / max(len(removed_true), 1)
    recall = tp / max(tp + int(kept_true.sum()), 1)
    return {"precision": precision, "recall": recall, "removed": len(removed_true),
            "true_ground": tp + int(kept_true.sum())}


def surface_errors(submap: Submap, truth, include_ground: bool = True) -> np.ndarray:
    """Distance (m) of every map point, placed in the world with the INS origin, to the true surfaces.

    ``truth`` is the world's ``GroundTruth`` of the run (``mmn.world.World(...).truth(run)``).
    """
    pts = submap.all_points if include_ground else submap.points
    world = pts.astype(np.float64) @ submap.origin[:3, :3].T + submap.origin[:3, 3]
    return np.asarray(truth.surface_distance(world))


def ground_removal_report(lidar_map: LidarMap, config: MapConfig | None = None) -> dict:
    """Precision/recall of a ground-removal method over every submap, against the true classes.

    The method of ``config`` (default: the map's own) is re-run on each submap's full cloud, so the
    paper's plane and the default grid can be compared on the same points.
    """
    cfg = config or MapConfig(**lidar_map.index["config"])
    tp = removed = truth = 0
    for i in range(len(lidar_map)):
        sm = lidar_map.load_submap(i)
        labels = np.concatenate([sm.labels, sm.ground_labels])
        if (labels == classes.UNKNOWN).any():
            raise MissingFileError("no ground-truth classes in this map (real data?)", lidar_map.path)
        mask = remove_ground(sm.all_points, sm.up, cfg, seed_key=(lidar_map.run, i))
        is_g = classes.is_ground(labels)
        tp += int((mask & is_g).sum())
        removed += int(mask.sum())
        truth += int(is_g.sum())
    return {"method": cfg.ground, "precision": tp / max(removed, 1), "recall": tp / max(truth, 1),
            "removed": removed, "true_ground": truth}


def surface_error_report(lidar_map: LidarMap, truth) -> dict:
    """Distances of map points to the true surfaces, with the INS poses and with the true poses."""
    d_ins, d_true = [], []
    for i in range(len(lidar_map)):
        sm = lidar_map.load_submap(i)
        d_ins.append(surface_errors(sm, truth))
        if sm.true_points is not None:
            pts = np.concatenate([sm.true_points, sm.ground_true_points]).astype(np.float64)
            d_true.append(np.asarray(truth.surface_distance(pts @ sm.origin_true[:3, :3].T
                                                            + sm.origin_true[:3, 3])))
    out = {}
    for name, d in (("ins", d_ins), ("true", d_true)):
        if d:
            d = np.concatenate(d)
            out[name] = {"median_m": float(np.median(d)), "p95_m": float(np.percentile(d, 95)),
                         "points": int(len(d))}
    return out


# ========================================================================================== CLI
def _runs_of(path: Path) -> list[tuple]:
    """``(run, out)`` pairs: every run of a run source (out ``DIR/maps/<run>``), or one run folder
    (out None: beside it)."""
    if (path / "gps" / "ins.csv").exists():
        return [(path, None)]
    source = open_source(path)
    return [(source.run(r), source.path / "maps" / r) for r in source.runs]


def main(argv=None, prog=None) -> int:
    p = argparse.ArgumentParser(prog=prog or "python -m mmn.lidar_map", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="--world is a synthetic world folder or RobotCar workspace (all its "
                                       "runs) or one RobotCar run folder; --runs names RobotCar runs.")
    add_input_arguments(p, dataset=False, checkpoint=False)
    p.add_argument("--out", type=Path, help="output folder (one run only; default <world>/maps/<run>)")
    p.add_argument("--map-preset", choices=configs.names("map"), default="default",
                   help="named configuration: 'default' (grid ground removal) or 'paper' (one plane)")
    p.add_argument("--conf", dest="map_preset", help=argparse.SUPPRESS)   # the name before --map-preset
    p.add_argument("--ground", choices=["grid", "plane"], help="override the ground removal method")
    p.add_argument("--submap-length", type=float, help="metres of travel per submap (60)")
    p.add_argument("--format", choices=["pcd", "ply"], help="point-cloud file format (pcd)")
    p.add_argument("--overwrite", action="store_true", help="rebuild even if a map exists")
    args = p.parse_args(argv)
    overrides = {k: v for k, v in (("ground", args.ground), ("submap_length_m", args.submap_length),
                                   ("format", args.format)) if v}
    cfg = configs.get("map", args.map_preset, **overrides)
    runs = _runs_of(folder_of(args) or world_from_args(args).path)
    if args.out and len(runs) > 1:
        raise ConfigError("--out takes one run; a world or workspace writes to DIR/maps/<run>")
    t = time.perf_counter()
    for run_dir, out in progress(runs, desc="runs"):
        m = build_map(run_dir, args.out or out, cfg, overwrite=args.overwrite, show_progress=False)
        pts = sum(s["num_points"] for s in m.submaps)
        gnd = sum(s["num_ground_points"] for s in m.submaps)
        print(f"{m.run}: {len(m)} submaps, {pts:,} points kept, {gnd:,} ground points removed "
              f"-> {m.path}")
    print(f"done in {time.perf_counter() - t:.1f} s")
    return 0



# ==================================================================================== figures
def plot_scan(scan: np.ndarray, ax=None, title: str | None = None):
    """One push-broom scan in the laser's own x-y plane, coloured by reflectance. The axes are not
    to the same scale: a scan is tens of metres wide and about a metre deep."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(10, 3.6), constrained_layout=True)
    sc = ax.scatter(scan[:, 1], scan[:, 0], c=scan[:, 2], s=8, cmap="viridis")
    ax.plot([0], [0], "r^", ms=9, label="laser")
    lo, hi = min(scan[:, 0].min(), 0.0), max(scan[:, 0].max(), 0.0)
    pad = 0.15 * max(hi - lo, 0.1)
    ax.set_ylim(hi + pad, lo - pad)          # x points down on the RobotCar: draw it downwards
    ax.set_xlabel("laser y (m), across the street")
    ax.set_ylabel("laser x (m), down")
    ax.set_title(title or f"one scan: {len(scan)} returns (axes not to scale)")
    plt.colorbar(sc, ax=ax, label="reflectance", pad=0.01)
    ax.legend(loc="upper left")
    ax.grid(True, alpha=0.3)
    return ax


def plot_map_top_view(lidar_map: LidarMap, ax=None, max_points_per_submap: int = 20000, seed: int = 0,
                      title: str | None = None):
    """The reconstructed map seen from above, one colour per submap (the paper's Fig. 3)."""
    import matplotlib.pyplot as plt

    ax = ax or plt.subplots(figsize=(8, 8))[1]
    cmap = plt.get_cmap("tab20")
    g = rng(seed, "plot-map")
    for i, entry in enumerate(lidar_map.submaps):
        sm = lidar_map.load_submap(i, ground=False)
        pts = sm.points.astype(np.float64)
        if len(pts) > max_points_per_submap:
            pts = pts[g.choice(len(pts), max_points_per_submap, replace=False)]
        world = pts @ sm.origin[:3, :3].T + sm.origin[:3, 3]
        ax.scatter(world[:, 1], world[:, 0], s=0.2, color=cmap(i % 20), rasterized=True)
        ax.annotate(str(i), (sm.origin[1, 3], sm.origin[0, 3]), fontsize=8, weight="bold")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.set_aspect("equal")
    ax.set_title(title or f"{lidar_map.run}: {len(lidar_map)} submaps of "
                          f"{lidar_map.index['submap_length_m']:.0f} m")
    return ax


def _level_coords(sm: Submap, pts: np.ndarray) -> np.ndarray:
    return pts.astype(np.float64) @ _level_frame(sm.up).T


def plot_ground_removal(sm: Submap, ground_mask: np.ndarray | None = None, max_points: int = 60000,
                        seed: int = 0, axes=None):
    """A submap before and after ground removal: side view (height) and top view."""
    import matplotlib.pyplot as plt

    if axes is None:
        _, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    pts = sm.all_points
    if ground_mask is None:
        ground_mask = np.zeros(len(pts), bool)
        ground_mask[len(sm.points):] = True
    g = rng(seed, "plot-ground")
    sel = g.choice(len(pts), min(max_points, len(pts)), replace=False)
    q = _level_coords(sm, pts[sel])
    gm = ground_mask[sel]
    for ax, (i, j, label) in zip(axes, [(0, 2, "height (m)"), (0, 1, "horizontal b (m)")]):
        ax.scatter(q[gm, i], q[gm, j], s=0.3, c="tab:brown", label="removed (ground)", rasterized=True)
        ax.scatter(q[~gm, i], q[~gm, j], s=0.3, c="tab:blue", label="kept", rasterized=True)
        ax.set_xlabel("horizontal a (m)")
        ax.set_ylabel(label)
        ax.legend(markerscale=20, loc="upper right")
    axes[0].set_title("side view")
    axes[1].set_title("top view")
    axes[1].set_aspect("equal")
    return axes


def plot_ground_removal_comparison(sm: Submap, masks: dict, max_points: int = 80000, seed: int = 0,
                                   band_m: tuple[float, float] = (-1.0, 3.0), fig=None):
    """Two ground removals of one submap compared point by point (``masks``: two ``{label: bool
    mask over sm.all_points}``, True = removed). Left: a side view of the band near the road
    (``band_m`` around the median ground height), points coloured by agreement -- removed by both,
    kept by both, removed by one only -- so the difference shows; right: the same from above, the
    disagreements only. Returns the figure."""
    import matplotlib.pyplot as plt

    if len(masks) != 2:
        raise ConfigError(f"compare exactly two ground masks, got {len(masks)}")
    (la, ma), (lb, mb) = masks.items()
    pts = sm.all_points
    for label, m in masks.items():
        if np.shape(m) != (len(pts),):
            raise ConfigError(f"mask {label!r} has shape {np.shape(m)}, the submap has {len(pts)} points")
    g = rng(seed, "plot-ground-comparison")
    sel = g.choice(len(pts), min(max_points, len(pts)), replace=False)
    q = _level_coords(sm, pts[sel])
    a, b = np.asarray(ma, bool)[sel], np.asarray(mb, bool)[sel]
    ground_h = float(np.median(q[a | b, 2])) if (a | b).any() else 0.0
    band = (q[:, 2] > ground_h + band_m[0]) & (q[:, 2] < ground_h + band_m[1])
    groups = [(a & b, "removed by both", "0.55", 0.5, 1),
              (~a & ~b, "kept by both", "tab:blue", 0.5, 1),
              (a & ~b, f"removed by {la} only", "tab:red", 4, 3),
              (~a & b, f"removed by {lb} only", "tab:orange", 4, 3)]
    if fig is None:
        fig = plt.figure(figsize=(15, 5.2), constrained_layout=True)
    ax_side, ax_top = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2.2, 1]})
    for m, label, colour, size, z in groups:
        k = m & band
        ax_side.scatter(q[k, 0], q[k, 2], s=size, c=colour, lw=0, zorder=z, rasterized=True,
                        label=f"{label} ({int(m.sum() * len(pts) / len(sel)):,})")
    ax_side.set(xlabel="horizontal a (m)", ylabel="height (m)",
                title=f"side view of the road band ({band_m[0]:+g} to {band_m[1]:+g} m)")
    ax_side.legend(markerscale=4, loc="upper left", fontsize=9, framealpha=0.9)
    ax_top.scatter(q[~a & ~b, 0], q[~a & ~b, 1], s=0.2, c="0.8", lw=0, rasterized=True)
    for m, label, colour, size, z in groups[2:]:
        ax_top.scatter(q[m, 0], q[m, 1], s=3, c=colour, lw=0, zorder=z, rasterized=True)
    ax_top.set(xlabel="horizontal a (m)", ylabel="horizontal b (m)", title="from above: where they disagree",
               aspect="equal")
    return fig


def project_submap(sm: Submap, T_submap_camera: np.ndarray, model, image_size):
    """Project the submap's points into a camera -> (uv (N,2), depth (N,)) of the visible ones."""
    pc = (sm.all_points.astype(np.float64) - T_submap_camera[:3, 3]) @ T_submap_camera[:3, :3]
    uv, z, vis = model.project(pc, image_size)
    return uv[vis], z[vis]


def plot_projection(image: np.ndarray, uv: np.ndarray, depth: np.ndarray, ax=None, max_depth: float = 30.0,
                    title: str | None = None):
    """Lidar points drawn over the undistorted image, coloured by depth."""
    import matplotlib.pyplot as plt

    ax = ax or plt.subplots(figsize=(6, 6))[1]
    ax.imshow(image)
    order = np.argsort(-depth)
    sc = ax.scatter(uv[order, 0], uv[order, 1], c=np.minimum(depth[order], max_depth), s=0.3,
                    cmap="turbo_r", vmin=0, vmax=max_depth)
    plt.colorbar(sc, ax=ax, label="depth (m)", shrink=0.8)
    ax.set_xlim(0, image.shape[1])
    ax.set_ylim(image.shape[0], 0)
    ax.axis("off")
    ax.set_title(title or "lidar map projected into the image")
    return ax


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "map"))
