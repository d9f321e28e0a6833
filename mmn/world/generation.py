"""Generating a world: the plan of each traversal, what the main process writes, the work shared
with the workers, and the world folders (:func:`generate_world`, :func:`ensure_world`)."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__, configs
from ..errors import ConfigError, MMNWarning
from ..geometry import xyzrpy_from_se3
from ..robotcar import (Rig, SDK_EXTRINSICS, write_camera_model, write_extrinsics, write_ins,
                        write_timestamps)
from ..pools import process_pool, scheduler_address
from ..scene import build_city
from ..utils import (atomic_path, data_root, progress, read_json, rng, round_floats,
                     write_json_atomic)
from .camera import camera_model
from .conditions import Conditions, plan_conditions
from .config import _STARTED, CAMERAS, FORMAT, LIDAR, ORIGIN_NED, UTM_ZONE, WorldConfig
from .lighting import Lighting
from .reader import GenerationReport, World
from .trajectory import ins_error, plan_trajectory, Trajectory, wrap_angle
from .workers import _rig_local, _run_task, _Work, _WORKER, _worker_init


_COMPLETE = "complete.json"
_KEEP = {"README.md", ".gitignore", ".gitkeep"}   # may sit in a world folder; never deleted


# Work units: fixed sizes (never the number of workers) so that results do not depend on scheduling.
_SCANS_PER_TASK = 400
_FRAMES_PER_TASK = 12


@dataclass
class RunPlan:
    """Everything needed to simulate one traversal (picklable; sent to the workers)."""

    index: int
    conditions: Conditions
    trajectory: Trajectory
    ins_timestamps: np.ndarray
    lidar_timestamps: np.ndarray
    camera_timestamps: dict

    @property
    def name(self) -> str:
        return self.conditions.run

    def seconds(self, ts) -> np.ndarray:
        return (np.asarray(ts, dtype=np.int64) - self.ins_timestamps[0]).astype(np.float64) / 1e6


def _sensor_timestamps(t0_us: int, t_first: float, t_last: float, rate_hz: float, jitter_us: int,
                       g: np.random.Generator) -> np.ndarray:
    period = 1e6 / rate_hz
    phase = g.uniform(0, period)
    n = int(math.floor(((t_last - t_first) * 1e6 - phase) / period)) + 1
    ts = t0_us + int(round(t_first * 1e6)) + np.round(phase + period * np.arange(max(n, 0))).astype(
        np.int64)
    if jitter_us:
        ts = ts + g.integers(-jitter_us, jitter_us + 1, size=ts.size)
    return ts


def plan_run(city, config: WorldConfig, cond: Conditions, seed: int, index: int) -> RunPlan:
    traj = plan_trajectory(city, config, cond, seed, index)
    g = rng(seed, "timestamps", index)
    t0 = cond.start_unix_us
    n_ins = int(math.floor(traj.duration_s * 50.0)) + 1
    ins_ts = t0 + 20000 * np.arange(n_ins, dtype=np.int64)
    ins_ts[1:-1] += g.integers(-150, 151, size=max(n_ins - 2, 0))
    ins_ts[-1] = min(ins_ts[-1], t0 + int(math.floor(traj.duration_s * 1e6)))
    margin = config.drive.sensor_margin_s
    t_first, t_last = margin, (ins_ts[-1] - t0) / 1e6 - margin
    lidar = _sensor_timestamps(t0, t_first, t_last, config.lidar.rate_hz, 100, g)
    cams = {c: _sensor_timestamps(t0, t_first, t_last, config.camera.rate_hz, 300, g) for c in CAMERAS}
    return RunPlan(index, cond, traj, ins_ts, lidar, cams)


def _build_city(config: WorldConfig, seed: int):
    return build_city(configs.get("city", config.city), seed)


def _config_record(config: WorldConfig, seed: int) -> dict:
    return {"format": FORMAT, "preset": config.preset, "seed": int(seed), "config": config.to_dict()}


def _write_static(out: Path, config: WorldConfig) -> None:
    for cam in CAMERAS:
        write_camera_model(out / "models", camera_model(cam, config.camera))
    for sensor, vals in SDK_EXTRINSICS.items():
        write_extrinsics(out / "extrinsics" / f"{sensor}.txt", vals)


def _deflate_npz(path: Path, level: int = 6) -> None:
    """Re-write an uncompressed ``.npz`` with deflate (same members, fixed dates: deterministic)."""
    import zipfile

    with zipfile.ZipFile(path) as src:
        members = [(i, src.read(i.filename)) for i in src.infolist()]
    if all(i.compress_type == zipfile.ZIP_DEFLATED for i, _ in members):
        return
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w") as dst:
            for info, data in members:
                new = zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0))
                new.external_attr = info.external_attr
                new.compress_type = zipfile.ZIP_DEFLATED
                dst.writestr(new, data, compresslevel=level)


def crop_scene(scene, path_xy: np.ndarray, radius_m: float):
    """The scene's triangles with a vertex within ``radius_m`` (horizontally) of a path (M, 2)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(np.asarray(path_xy, dtype=np.float64))
    near_vertex = tree.query(scene.vertices[:, :2], distance_upper_bound=radius_m)[0] <= radius_m
    keep = near_vertex[scene.triangles].any(axis=1)
    used = np.zeros(len(scene.vertices), bool)
    used[scene.triangles[keep].ravel()] = True
    remap = np.cumsum(used) - 1
    tris = remap[scene.triangles[keep]].astype(np.int32)
    cropped = type(scene)(scene.vertices[used], tris, scene.tri_class[keep], scene.tri_material[keep],
                          scene.tri_instance[keep], scene.tri_variant[keep], scene.inst_origin,
                          scene.inst_axes, scene.inst_params, season=scene.season)
    cropped.info = dict(getattr(scene, "info", None) or {}, cropped_to_m=float(radius_m),
                        triangles=int(keep.sum()))
    return cropped


def _remove_temporaries(folder: Path) -> None:
    if folder.is_dir():
        for p in folder.rglob(".*.tmp*"):
            p.unlink(missing_ok=True)


def _write_run_start(out: Path, plan: RunPlan, config: WorldConfig, seed: int, scene) -> dict:
    """INS files, conditions and the scene: everything of a traversal that the main process writes."""
    run_dir, gt_dir = out / plan.name, out / "ground_truth" / plan.name
    _remove_temporaries(run_dir)
    _remove_temporaries(gt_dir)
    rig = Rig.sdk()
    T_vehicle_ins = rig.T_vehicle_sensor["ins"]
    t = plan.seconds(plan.ins_timestamps)
    T_local_ins = plan.trajectory.poses(t) @ T_vehicle_ins
    true = xyzrpy_from_se3(T_local_ins)
    true[:, :3] += np.asarray(ORIGIN_NED)
    vel = np.gradient(true[:, :3], t, axis=0)
    err = ins_error(config.ins_error, t, seed, plan.index)
    meas = true + err
    meas[:, 5] = wrap_angle(meas[:, 5])
    write_ins(gt_dir / "ins_true.csv", plan.ins_timestamps, true, velocities=vel, utm_zone=UTM_ZONE)
    write_ins(run_dir / "gps" / "ins.csv", plan.ins_timestamps, meas, velocities=vel,
              utm_zone=UTM_ZONE)
    (run_dir / LIDAR).mkdir(parents=True, exist_ok=True)
    for cam in CAMERAS:
        (run_dir / cam).mkdir(parents=True, exist_ok=True)
        (gt_dir / cam).mkdir(parents=True, exist_ok=True)
    path = gt_dir / "scene.npz"
    scene.save(path, np.asarray(ORIGIN_NED))
    _deflate_npz(path)
    c = plan.conditions
    info = {"run": plan.name, "index": plan.index, "test_run": False, **c.to_dict(),
            "sun_direction_ned": Lighting.from_conditions(c).sun_dir,
            "ins_error": dataclasses.asdict(config.ins_error),
            "length_m": plan.trajectory.length_m, "duration_s": plan.trajectory.duration_s,
            "mean_speed_mps": plan.trajectory.length_m / plan.trajectory.duration_s,
            "parked_cars_seed": c.traversal_seed,
            "ins_error_rms": {"position_m": float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, 1)))),
                              "heading_deg": float(np.degrees(np.sqrt(np.mean(err[:, 5] ** 2))))}}
    return info


def _write_run_end(out: Path, plan: RunPlan, info: dict, lidar_results: list) -> dict:
    run_dir, gt_dir = out / plan.name, out / "ground_truth" / plan.name
    lidar_results = sorted(lidar_results, key=lambda r: r["start"])
    counts = np.concatenate([r["counts"] for r in lidar_results]) if lidar_results else np.zeros(0)
    labels = np.concatenate([r["labels"] for r in lidar_results]) if lidar_results else \
        np.zeros(0, np.uint8)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    with atomic_path(gt_dir / "lms_front_labels.npz") as tmp:
        np.savez_compressed(tmp, timestamps=plan.lidar_timestamps, offsets=offsets,
                            labels=labels.astype(np.uint8))
    write_timestamps(run_dir / f"{LIDAR}.timestamps", plan.lidar_timestamps)
    for cam in CAMERAS:
        write_timestamps(run_dir / f"{cam}.timestamps", plan.camera_timestamps[cam])
    write_json_atomic(gt_dir / "conditions.json", round_floats(info))
    summary = {"run": plan.name, "scans": int(plan.lidar_timestamps.size),
               "lidar_points": int(labels.size),
               "frames": {c: int(plan.camera_timestamps[c].size) for c in CAMERAS},
               "ins_samples": int(plan.ins_timestamps.size), "length_m": plan.trajectory.length_m,
               "duration_s": plan.trajectory.duration_s}
    summary = round_floats(summary)
    write_json_atomic(gt_dir / _COMPLETE, summary)          # last: the traversal's marker
    return summary


def _tasks_for(plan: RunPlan) -> list[_Work]:
    """The traversal's work units, with the true sensor poses computed here (small to send)."""
    T_vl, T_vc = _rig_local()
    tasks = []
    n = plan.lidar_timestamps.size
    for a in range(0, n, _SCANS_PER_TASK):
        ts = plan.lidar_timestamps[a:a + _SCANS_PER_TASK]
        tasks.append(_Work("lidar", plan.name, plan.index, LIDAR, a, ts,
                           plan.trajectory.poses(plan.seconds(ts)) @ T_vl))
    for cam in CAMERAS:
        m = plan.camera_timestamps[cam].size
        for a in range(0, m, _FRAMES_PER_TASK):
            ts = plan.camera_timestamps[cam][a:a + _FRAMES_PER_TASK]
            tasks.append(_Work("camera", plan.name, plan.index, cam, a, ts,
                               plan.trajectory.poses(plan.seconds(ts)) @ T_vc[cam], plan.conditions))
    return tasks


def generate_world(out, preset: str = "small", seed: int = 0, runs: int | None = None,
                   ins_error: bool = True, workers: int = 2, overwrite: bool = False,
                   config: WorldConfig | None = None, show_progress: bool | None = None,
                   scheduler: str | None = None, **overrides) -> "World":
    """Generate (or resume) a world in ``out`` and return it as a :class:`World`.

    ``preset`` names a world preset (``mmn.configs.names("world")``); ``runs``
    changes the number of traversals (the last one is the test run); ``ins_error=False`` writes true
    poses into ``gps/ins.csv``; ``overrides`` change preset fields (``camera_size=320``,
    ``drive_route_length_m=200`` ...; see :func:`mmn.world.config.preset`). Finished traversals are
    kept; partial ones are redone (their complete frames are kept). ``workers`` processes (at most 2
    are useful on the target machine) share the frames and scans, or the workers of a Dask cluster
    (``scheduler``, default ``$MMN_SCHEDULER``: :mod:`mmn.pools`); the files are the same.
    """
    t_start = time.perf_counter()
    out = Path(out)
    if config is None:
        config = configs.get("world", preset, runs=runs, ins_error=ins_error, **overrides)
    record = _config_record(config, seed)
    foreign = [p for p in out.iterdir() if p.name not in _KEEP] if out.is_dir() else []
    is_world = (out / "world.json").exists() or (out / _STARTED).exists()
    if overwrite and foreign:
        if not is_world:
            raise ConfigError("refusing to overwrite a folder that is not an mmn world "
                              "(no world.json or generation.json)", out)
        for p in foreign:                     # a README beside the world survives
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        foreign = []
    if (out / _STARTED).exists():
        previous = read_json(out / _STARTED)
        if previous != json.loads(json.dumps(record)):
            raise ConfigError("this folder holds a world generated with other settings "
                              f"(preset {previous.get('preset')!r}, seed {previous.get('seed')}); "
                              "use overwrite=True / --overwrite or another folder", out / _STARTED)
    elif foreign:
        raise ConfigError("output folder exists and is not empty (not an mmn world in progress)", out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / _STARTED, record)
    _write_static(out, config)

    city = _build_city(config, seed)
    conds = plan_conditions(config, seed)
    plans = [plan_run(city, config, c, seed, i) for i, c in enumerate(conds)]
    pending = [p for p in plans if not (out / "ground_truth" / p.name / _COMPLETE).exists()]
    skipped = [p.name for p in plans if p not in pending]
    stats = {"lidar_rays": 0, "camera_rays": 0, "lidar_cpu_s": 0.0, "camera_cpu_s": 0.0}
    infos: dict[int, dict] = {}
    lidar_results: dict[int, list] = {p.index: [] for p in pending}
    remaining: dict[int, int] = {}
    by_index = {p.index: p for p in plans}
    units_total = sum(p.lidar_timestamps.size + sum(v.size for v in p.camera_timestamps.values())
                      for p in pending)
    disable = True if show_progress is False else None     # None: the MMN_PROGRESS default
    bar_runs = progress(total=len(plans), desc="traversals", disable=disable, initial=len(skipped))
    bar_units = progress(total=units_total, desc="scans+frames", unit="frame", leave=False,
                         disable=disable)

    def prepare(p: RunPlan) -> list:
        """Write what the main process writes for a traversal; return its work units."""
        scene = city.scene(p.index, season=p.conditions.season_value,
                           traversal_seed=p.conditions.traversal_seed)
        if config.scene_crop_m is not None:
            xy = p.trajectory.poses(np.linspace(0, p.trajectory.duration_s, 200))[:, :2, 3]
            scene = crop_scene(scene, xy, config.scene_crop_m)
        infos[p.index] = _write_run_start(out, p, config, seed, scene)
        infos[p.index]["test_run"] = p.index == len(plans) - 1
        infos[p.index]["scene"] = {k: v for k, v in (getattr(scene, "info", None) or {}).items()
                                   if not k.startswith("time")}     # timings are not deterministic
        tasks = _tasks_for(p)
        remaining[p.index] = len(tasks)
        return tasks

    def finished(res):
        stats[res["kind"] + "_rays"] += res["rays"]
        stats[res["kind"] + "_cpu_s"] += res["cpu_s"]
        bar_units.update(res["units"])
        if res["kind"] == "lidar":
            lidar_results[res["run"]].append(res)
        remaining[res["run"]] -= 1
        if remaining[res["run"]] == 0:
            _write_run_end(out, by_index[res["run"]], infos[res["run"]], lidar_results[res["run"]])
            lidar_results[res["run"]] = []
            bar_runs.update(1)

    workers = max(1, int(workers))
    if pending and workers == 1 and scheduler_address(scheduler) is None:
        _worker_init(config.to_dict(), seed, str(out), 0)
        try:
            for p in pending:
                for task in prepare(p):
                    finished(_run_task(task))
        finally:
            _WORKER.clear()
    elif pending:
        import concurrent.futures as cf

        with process_pool(workers, _worker_init, (config.to_dict(), seed, str(out), 1),
                          scheduler=scheduler) as pool:
            futures = []
            for p in pending:            # the workers render traversal k while k + 1 is prepared
                futures += [pool.submit(_run_task, t) for t in prepare(p)]
                for fut in [f for f in futures if f.done()]:
                    futures.remove(fut)
                    finished(fut.result())
            for fut in cf.as_completed(futures):
                finished(fut.result())
    bar_units.close()
    bar_runs.close()

    runs_meta = []
    for p in plans:
        done = read_json(out / "ground_truth" / p.name / _COMPLETE)
        runs_meta.append({"name": p.name, "conditions": p.conditions.name,
                          "season": p.conditions.season, **{k: done[k] for k in
                                                            ("scans", "frames", "length_m",
                                                             "duration_s")}})
    meta = {**record, "runs": [p.name for p in plans], "test_run": plans[-1].name,
            "train_runs": [p.name for p in plans[:-1]], "origin_ned": list(ORIGIN_NED),
            "utm_zone": UTM_ZONE, "cameras": list(CAMERAS), "lidar": LIDAR,
            "image_size": [config.camera.size, config.camera.size], "traversals": runs_meta,
            "mmn_version": _version()}
    write_json_atomic(out / "world.json", meta)            # last
    world = World(out)
    world.report = GenerationReport(
        path=out, runs=[p.name for p in plans], generated=[p.name for p in pending], skipped=skipped,
        scans=sum(r["scans"] for r in runs_meta),
        frames={c: sum(r["frames"][c] for r in runs_meta) for c in CAMERAS},
        metres=sum(r["length_m"] for r in runs_meta), seconds=time.perf_counter() - t_start,
        lidar_rays=stats["lidar_rays"], camera_rays=stats["camera_rays"],
        lidar_cpu_s=stats["lidar_cpu_s"], camera_cpu_s=stats["camera_cpu_s"])
    return world


def _version() -> str:
    return __version__


def world_folder_name(preset: str, seed: int, runs: int | None = None, ins_error: bool = True) -> str:
    name = f"{preset}-seed{int(seed)}"
    if runs is not None:
        name += f"-runs{int(runs)}"
    if not ins_error:
        name += "-noinserr"
    return name


def ensure_world(preset: str = "small", seed: int = 0, root=None, runs: int | None = None,
                 ins_error: bool = True, workers: int = 2, **kwargs) -> "World":
    """The world ``<root>/<preset>-seed<seed>`` (root: ``data_root()/worlds``), generated if missing
    and resumed if partial."""
    root = Path(root) if root is not None else data_root() / "worlds"
    out = root / world_folder_name(preset, seed, runs, ins_error)
    if (out / "world.json").exists():
        w = World(out)
        if w.preset == preset and w.seed == seed:
            overrides = {k: v for k, v in kwargs.items()
                         if k not in ("overwrite", "config", "show_progress", "scheduler")}
            try:
                expected = None if kwargs.get("config") is not None else configs.get(
                    "world", preset, runs=runs, ins_error=ins_error, **overrides).to_dict()
            except ConfigError:
                expected = None
            if expected is not None and w.world_config.to_dict() != expected:
                # a world cached by an older version of the kit: still valid, but not what this
                # version's preset generates (its numbers differ from the documented ones)
                warnings.warn(f"the cached world {out} was generated with other {preset!r} preset "
                              f"settings than this version of mmn uses; delete the folder to "
                              f"regenerate it", MMNWarning, stacklevel=2)
            return w
    return generate_world(out, preset=preset, seed=seed, runs=runs, ins_error=ins_error,
                          workers=workers, **kwargs)
