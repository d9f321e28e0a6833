"""The work units of a generation (scans or frames of one sensor) and the worker processes that run
them (top-level functions, so that spawned workers find them)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataFormatError
from ..geometry import invert_se3
from ..robotcar import mosaic, Rig, write_lms_scan, write_raw_image
from ..utils import atomic_path, derive_seed
from .camera import _CameraOptics
from .conditions import Conditions
from .config import CAMERAS, LIDAR, WorldConfig
from .lidar import simulate_scans
from .lighting import Lighting
from .raycast import _RAYS_CAST
from .reader import load_scene
from .render import render_image


_WORKER: dict = {}


def _worker_init(config_dict: dict, seed: int, out: str, nthreads: int) -> None:
    _WORKER.clear()
    _WORKER.update(config=WorldConfig.from_dict(config_dict), seed=seed, out=Path(out),
                   nthreads=nthreads, scenes={}, optics={})


def _worker_scene(name: str):
    """The traversal's scene, read back from its ground-truth ``scene.npz``: the sensors see
    exactly the geometry that the ground truth records."""
    scenes = _WORKER["scenes"]
    if name not in scenes:
        while len(scenes) >= 2:
            scenes.pop(next(iter(scenes)))
        scene = load_scene(_WORKER["out"] / "ground_truth" / name / "scene.npz")
        if _WORKER["nthreads"] == 1 and hasattr(scene, "threads"):
            scene.threads = 1
        scenes[name] = (scene, scene.raycasting_scene())
    return scenes[name]


def _worker_optics(cam: str) -> _CameraOptics:
    if cam not in _WORKER["optics"]:
        _WORKER["optics"][cam] = _CameraOptics(cam, _WORKER["config"].camera)
    return _WORKER["optics"][cam]


def _rig_local() -> tuple[np.ndarray, dict]:
    rig = Rig.sdk()
    T_vehicle_laser = rig.T_vehicle_sensor["lms_front"]
    T_vehicle_cam = {c: invert_se3(rig.G_camera_vehicle[c]) for c in CAMERAS}
    return T_vehicle_laser, T_vehicle_cam


@dataclass
class _Work:
    """One work unit: consecutive scans or frames of one sensor, with their true poses."""

    kind: str                    # "lidar" or "camera"
    run: str
    index: int                   # traversal index
    sensor: str
    start: int                   # index of the first scan/frame in the sensor's timestamps
    timestamps: np.ndarray
    poses: np.ndarray            # (n, 4, 4) T_local_sensor
    conditions: Conditions | None = None


def _lidar_task(w: _Work) -> dict:
    scene, rc = _worker_scene(w.run)
    rays0, t0 = _RAYS_CAST[0], time.process_time()
    cfg, seed = _WORKER["config"], _WORKER["seed"]
    seeds = [derive_seed(seed, "lidar", w.index, w.start + k) for k in range(len(w.timestamps))]
    scans = simulate_scans(scene, rc, w.poses, cfg.lidar, seeds, _WORKER["nthreads"])
    run_dir = _WORKER["out"] / w.run / LIDAR
    counts, labels = [], []
    for t, (xyr, lab) in zip(w.timestamps, scans):
        write_lms_scan(run_dir / f"{int(t)}.bin", xyr)
        counts.append(len(lab))
        labels.append(lab)
    return {"kind": "lidar", "run": w.index, "start": w.start, "counts": np.array(counts),
            "labels": np.concatenate(labels) if labels else np.zeros(0, np.uint8),
            "rays": _RAYS_CAST[0] - rays0, "units": len(w.timestamps),
            "cpu_s": time.process_time() - t0}


def _camera_task(w: _Work) -> dict:
    import cv2

    scene, rc = _worker_scene(w.run)
    cfg, seed = _WORKER["config"], _WORKER["seed"]
    optics = _worker_optics(w.sensor)
    light = Lighting.from_conditions(w.conditions)
    out = _WORKER["out"]
    rays0, t0 = _RAYS_CAST[0], time.process_time()
    done = 0
    comp = [] if cfg.camera.png_compression is None else \
        [cv2.IMWRITE_PNG_COMPRESSION, int(cfg.camera.png_compression)]
    gt_dir = out / "ground_truth" / w.run / w.sensor
    for k, (ts, T_lc) in enumerate(zip(w.timestamps, w.poses)):
        img_path = out / w.run / w.sensor / f"{int(ts)}.png"
        cls_path, depth_path = gt_dir / f"{int(ts)}_class.png", gt_dir / f"{int(ts)}_depth.png"
        if img_path.exists() and cls_path.exists() and depth_path.exists():
            done += 1
            continue                     # complete from an interrupted run (files are atomic)
        raw, cls_map, depth_mm, _ = render_image(
            scene, rc, optics, T_lc, light, derive_seed(seed, "camera", w.index, w.sensor, w.start + k),
            _WORKER["nthreads"])
        for path, arr in ((cls_path, cls_map), (depth_path, depth_mm)):
            with atomic_path(path) as tmp:
                if not cv2.imwrite(str(tmp), arr, comp):
                    raise DataFormatError("OpenCV could not write the image", path)
        _write_raw(img_path, raw, comp)                # last: the frame's marker
    return {"kind": "camera", "run": w.index, "rays": _RAYS_CAST[0] - rays0,
            "units": len(w.timestamps), "skipped": done, "cpu_s": time.process_time() - t0}


def _write_raw(path: Path, raw: np.ndarray, comp) -> None:
    """Write the raw Bayer PNG with :func:`mmn.robotcar.write_raw_image` (mosaic of a grey RGB)."""
    if not comp:
        write_raw_image(path, np.repeat(raw[:, :, None], 3, axis=2), "rggb")
        return
    import cv2

    mos = mosaic(np.repeat(raw[:, :, None], 3, axis=2), "rggb")   # == raw, as write_raw_image does
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), mos, comp):
            raise DataFormatError("OpenCV could not write the image", path)


def _run_task(work: _Work) -> dict:
    return {"lidar": _lidar_task, "camera": _camera_task}[work.kind](work)
