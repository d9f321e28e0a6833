"""Reading a generated world: :class:`World` (the folder, its runs) and :class:`GroundTruth` (what the
world knows about one traversal), as later stages import them; no simulation code."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import DataFormatError, MissingFileError
from ..robotcar import read_ins, Rig, RobotCarRun, RunSet
from ..scene import Scene
from ..utils import import_open3d, read_json
from .config import _STARTED, FORMAT, ORIGIN_NED, WorldConfig


def load_scene(path):
    """Read a ``scene.npz`` (``mmn.scene.Scene.load``: local frame, with its appearance)."""
    return Scene.load(path)


# Here rather than in generation.py: World.report holds one, and the reader imports no simulation.
@dataclass
class GenerationReport:
    """What :func:`~mmn.world.generate_world` did (``World.report``)."""

    path: Path
    runs: list
    generated: list
    skipped: list
    scans: int
    frames: dict
    metres: float
    seconds: float
    lidar_rays: int = 0          # rays cast for the lidar
    camera_rays: int = 0         # rays cast for the cameras (primary, shadow, occlusion, mirror, truth)
    lidar_cpu_s: float = 0.0     # CPU seconds spent in the lidar and camera work units
    camera_cpu_s: float = 0.0

    def summary(self) -> str:
        frames = ", ".join(f"{c} {n}" for c, n in self.frames.items())
        return (f"world {self.path}: {len(self.runs)} runs ({len(self.generated)} generated, "
                f"{len(self.skipped)} already complete), {self.scans} lidar scans, frames: {frames}, "
                f"{self.metres:.0f} m driven, {self.seconds:.1f} s")


class GroundTruth:
    """What the synthetic world knows about one traversal (``DIR/ground_truth/<run>/``)."""

    def __init__(self, path, origin_ned=ORIGIN_NED, rig: Rig | None = None):
        self.path = Path(path)
        if not self.path.is_dir():
            raise MissingFileError("ground-truth folder not found", self.path)
        self.run_name = self.path.name
        self.origin_ned = np.asarray(origin_ned, dtype=np.float64)
        self._rig = rig

    def __repr__(self) -> str:
        return f"GroundTruth({str(self.path)!r})"

    @cached_property
    def ins_true(self):
        """The true INS poses (:class:`mmn.robotcar.InsTable`) at the timestamps of ``gps/ins.csv``."""
        return read_ins(self.path / "ins_true.csv")

    @cached_property
    def conditions(self) -> dict:
        return read_json(self.path / "conditions.json")

    @cached_property
    def _scene(self):
        path = self.path / "scene.npz"
        if not path.exists():
            raise MissingFileError("scene geometry not found", path)
        return load_scene(path)

    def scene_mesh(self):
        """The traversal's scene (:class:`mmn.scene.Scene`, local coordinates; + ``origin_ned``)."""
        return self._scene

    @cached_property
    def _raycasting(self):
        return self._scene.raycasting_scene()

    def raycasting_scene(self):
        """An open3d RaycastingScene of the true surfaces in the scene's LOCAL frame (NED - origin)."""
        return self._raycasting

    def to_local(self, points_world_ned) -> np.ndarray:
        return np.asarray(points_world_ned, dtype=np.float64) - self.origin_ned

    def surface_distance(self, points_world_ned) -> np.ndarray:
        """Unsigned distance (m) from points in the INS (northing, easting, down) frame to the true
        surfaces (N,) float64."""
        o3d = import_open3d()
        pts = self.to_local(points_world_ned).reshape(-1, 3)
        if pts.size == 0:
            return np.zeros(0)
        if not np.isfinite(pts).all():
            raise DataFormatError("surface_distance got NaN or infinite points")
        d = self._raycasting.compute_distance(o3d.core.Tensor(pts.astype(np.float32)))
        return d.numpy().astype(np.float64)

    @cached_property
    def _labels(self):
        path = self.path / "lms_front_labels.npz"
        if not path.exists():
            raise MissingFileError("lidar labels not found", path)
        with np.load(path, allow_pickle=False) as z:
            ts, off, lab = z["timestamps"], z["offsets"], z["labels"]
        if off.size != ts.size + 1 or off[-1] != lab.size:
            raise DataFormatError("inconsistent offsets/labels", path)
        return {int(t): i for i, t in enumerate(ts)}, off, lab

    def lidar_labels(self, timestamp: int) -> np.ndarray:
        """The class (uint8) of every return of the scan at ``timestamp``, in ``.bin`` order."""
        index, off, lab = self._labels
        i = index.get(int(timestamp))
        if i is None:
            raise MissingFileError(f"no lidar labels for scan {timestamp}",
                                   self.path / "lms_front_labels.npz")
        return lab[off[i]:off[i + 1]].copy()

    def _read_png(self, camera: str, timestamp: int, kind: str) -> np.ndarray:
        import cv2

        path = self.path / camera / f"{int(timestamp)}_{kind}.png"
        if not path.exists():
            raise MissingFileError(f"no ground-truth {kind} map", path)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DataFormatError("not a readable PNG", path)
        return img

    def image_class(self, camera: str, timestamp: int) -> np.ndarray:
        """(H, W) uint8 class per pixel of the undistorted image (0 = sky / no surface)."""
        return self._read_png(camera, timestamp, "class")

    def image_depth(self, camera: str, timestamp: int) -> np.ndarray:
        """(H, W) float32 depth (image-frame z, metres) of the undistorted image, NaN where none."""
        mm = self._read_png(camera, timestamp, "depth").astype(np.float32)
        mm[mm == 0] = np.nan
        return mm / 1000.0

    # ---- true sensor poses (from the true INS and the rig)
    @property
    def rig(self) -> Rig:
        return self._rig or Rig.sdk()

    def laser_poses(self, timestamps) -> np.ndarray:
        """True ``T_world_laser`` (N, 4, 4) in the INS frame, interpolated from ``ins_true``."""
        return self.ins_true.poses_at(timestamps) @ self.rig.G_ins_laser

    def camera_poses(self, camera: str, timestamps) -> np.ndarray:
        """True ``T_world_camera`` (N, 4, 4) in the INS frame."""
        return self.ins_true.poses_at(timestamps) @ self.rig.T_ins_camera(camera)


class World(RunSet):
    """A generated world folder (``world.json`` + runs + ground truth); a run source
    (:mod:`mmn.sources`) that knows the truth."""

    report: GenerationReport | None = None
    has_truth = True

    def __init__(self, path):
        self.path = Path(path)
        meta_path = self.path / "world.json"
        if not meta_path.exists():
            hint = " (generation unfinished: run it again to resume)" if \
                (self.path / _STARTED).exists() else ""
            raise MissingFileError("world.json not found: not a generated world" + hint, meta_path)
        self.meta = read_json(meta_path)
        if self.meta.get("format") != FORMAT:
            raise DataFormatError(f"not an mmn world (format {self.meta.get('format')!r}, expected "
                                  f"{FORMAT!r})", meta_path)
        for key in ("runs", "test_run", "preset", "seed", "config", "origin_ned"):
            if key not in self.meta:
                raise DataFormatError(f"world.json lacks {key!r}", meta_path)

    def __repr__(self) -> str:
        return (f"World({str(self.path)!r}, preset={self.preset!r}, seed={self.seed}, "
                f"runs={len(self.runs)})")

    @property
    def preset(self) -> str:
        return self.meta["preset"]

    @property
    def seed(self) -> int:
        return int(self.meta["seed"])

    @property
    def config(self) -> dict:
        return self.meta["config"]

    @property
    def world_config(self) -> WorldConfig:
        return WorldConfig.from_dict(self.meta["config"])

    @property
    def origin_ned(self) -> np.ndarray:
        return np.asarray(self.meta["origin_ned"], dtype=np.float64)

    @property
    def models_dir(self) -> Path:
        return self.path / "models"

    @property
    def extrinsics_dir(self) -> Path:
        return self.path / "extrinsics"

    def _check(self, name: str) -> None:
        if name not in self.meta["runs"]:
            raise MissingFileError(f"no run {name!r} in this world (runs: {', '.join(self.runs)})",
                                   self.path)

    @property
    def cameras(self) -> list[str]:
        return list(self.meta.get("cameras", ["mono_left", "mono_right"]))

    def run_dir(self, name: str) -> Path:
        self._check(name)
        return self.path / name

    def run(self, name: str) -> RobotCarRun:
        return RobotCarRun(self.run_dir(name), models_dir=self.models_dir,
                           extrinsics_dir=self.extrinsics_dir)

    def truth(self, name: str) -> GroundTruth:
        self._check(name)
        return GroundTruth(self.path / "ground_truth" / name, self.origin_ned,
                           Rig.load(self.extrinsics_dir))

    def conditions(self, name: str) -> dict:
        return self.truth(name).conditions
