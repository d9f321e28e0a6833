"""The simulated RobotCar rig: traversals of the procedural city written as Oxford RobotCar runs.

The Oxford RobotCar data cannot be downloaded here, so the kit drives a simulated copy of the RobotCar
rig (the SDK's extrinsics, the front SICK LMS-151 push-broom lidar, the two side Grasshopper cameras
and the INS) through the procedural city of :mod:`mmn.scene`, several times under different
conditions, and writes what the sensors saw in the exact RobotCar formats with the writers of
:mod:`mmn.robotcar`. The same loaders then read real RobotCar runs.

What one traversal simulates
----------------------------
* **Trajectory** -- the vehicle follows the city's route in its lane with a per-traversal lateral
  offset and a slow wander, a smooth speed profile (slower in turns and in traffic), yaw from the
  path, pitch and roll from the road's slope plus a little body roll/squat; the pose is a C2 function
  of time (cubic splines of arc length, arc length a cubic spline of time).
* **INS** (50 Hz) -- the true pose of the INS frame; ``gps/ins.csv`` adds the traversal's INS error
  (first-order Gauss-Markov drift of position and attitude plus white noise; :class:`InsErrorConfig`),
  ``ground_truth/<run>/ins_true.csv`` keeps the true poses at the same timestamps.
* **Lidar** (50 Hz) -- 541 beams over 270 deg in the laser's x-y plane, one instant per scan, range
  noise, random and material-dependent dropouts (dropped beams are omitted from the ``.bin``), a
  reflectance value; the class of every return goes to ``lms_front_labels.npz``.
* **Cameras** -- mono_left and mono_right with the RobotCar intrinsics (scaled with the resolution),
  a mild radial distortion written as the RobotCar LUT and rendered exactly (rays through the
  distorted pixels), ray-cast shading: Lambert sun with cast shadows, sky and ground ambient with a
  short-range occlusion term, gloss with ray-traced reflections on glass and car paint, a sky coloured
  by ray direction only (never by position), auto-exposure, white balance, vignetting, optical blur,
  shot and read noise in the raw Bayer domain, a tone curve and 8-bit rggb PNGs. Per image a class and
  a depth map are ray cast at the pixel centres of the *undistorted* image.

Output (``python -m mmn world --preset P --seed N --out DIR``)::

    DIR/world.json, DIR/models/, DIR/extrinsics/, DIR/<run>/ (RobotCar layout),
    DIR/ground_truth/<run>/ (ins_true.csv, conditions.json, scene.npz, lms_front_labels.npz,
                             <camera>/<ts>_class.png, <camera>/<ts>_depth.png, complete.json)

Precision of what is written (fixed, so that the last bits of a CPU's vectorised math do not reach
the files; :mod:`mmn.world_comparison` checks two generations against these)::

    gps/ins.csv, ins_true.csv    positions and altitude 1e-6 m, roll/pitch/yaw 1e-6 rad, velocities
                                 1e-6 m/s, latitude/longitude 1e-10 deg (fixed decimals, as RobotCar)
    lms_front/<ts>.bin           range quantised to 1 mm (the LMS-151's step), x and y rounded to
                                 1e-6 m, reflectance to whole counts; float64 as the SDK reads it
    <camera>/<ts>.png            8-bit raw Bayer levels
    <ts>_depth.png, _class.png   depth in whole millimetres (uint16), class ids (uint8)
    scene.npz                    vertex and instance positions 1e-6 m (float64), the rest exact
    *.json                       derived floats (lengths, durations, RMS errors) 9 significant digits
    models/, extrinsics/         exact (``repr``): computed by scalar arithmetic, the same everywhere

Generation is deterministic per seed: on one machine, bitwise identical files whatever the number
of workers; on another CPU (other SIMD paths in numpy and in Embree's ray casting) the
fixed-precision files above are identical in practice, and the sensor data differ in a few lidar
returns and pixels, within :class:`mmn.world_comparison.WorldTolerances`. It is
resumable per traversal (``complete.json`` is written last; a traversal without it is redone, frames
already complete are kept) and parallel over frames and scans with up to two worker processes.
Python access: :class:`World`, :class:`GroundTruth`, :func:`generate_world`, :func:`ensure_world`.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as _dt
import json
import math
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from . import __version__
from .errors import ConfigError, DataFormatError, MissingFileError, MMNWarning
from .geometry import invert_se3, make_se3, rotation_from_rpy, xyzrpy_from_se3
from .robotcar import (CameraModel, G_CAMERA_IMAGE, mosaic, read_ins, Rig, RobotCarRun, SDK_EXTRINSICS,
                       write_camera_model, write_extrinsics, write_ins, write_lms_scan, write_raw_image,
                       write_timestamps)
from .scene import build_city, CityConfig, Scene
from .utils import (atomic_path, data_root, derive_seed, import_open3d, progress, read_json, rng,
                    round_floats, run_stage, temporary_environ, write_json_atomic)


FORMAT = "mmn-world/1"
CAMERAS = ("mono_left", "mono_right")
LIDAR = "lms_front"
#: Origin of the scene's local frame in the INS (northing, easting, down) frame: central Oxford,
#: UTM zone 30U, about 65 m above the ellipsoid.
ORIGIN_NED = (5735400.0, 620100.0, -65.0)
UTM_ZONE = "30U"
OXFORD_LAT_LON = (51.754, -1.256)
#: The SDK's intrinsics of the 1024x1024 side cameras (fx, fy, cx, cy).
SDK_INTRINSICS = {"mono_left": (400.0, 400.0, 500.107605, 511.461426),
                  "mono_right": (400.0, 400.0, 502.503754, 490.259033)}
SDK_IMAGE_SIZE = 1024
_COMPLETE = "complete.json"
_KEEP = {"README.md", ".gitignore", ".gitkeep"}   # may sit in a world folder; never deleted
_STARTED = "generation.json"
# Work units: fixed sizes (never the number of workers) so that results do not depend on scheduling.
_SCANS_PER_TASK = 400
_FRAMES_PER_TASK = 12


# =============================================================================== configuration
@dataclass(frozen=True)
class InsErrorConfig:
    """Per-traversal INS error: slow drift (first-order Gauss-Markov) plus white noise.

    The defaults are those of a good GPS/INS (RobotCar's NovAtel SPAN): decimetres of position drift
    over a kilometre, centimetre and hundredth-of-a-degree noise. ``enabled=False`` writes the true
    poses into ``gps/ins.csv``.
    """

    enabled: bool = True
    position_drift_m: float = 0.15        # std of the horizontal drift (per axis)
    vertical_drift_m: float = 0.10
    position_drift_tau_s: float = 240.0   # correlation time of the position drift (a GPS-aided INS
                                          # drifts over minutes: a few cm between the lidar pass and
                                          # the camera views of a point, ~1 px at 10 m in `small`)
    heading_drift_deg: float = 0.08
    attitude_drift_deg: float = 0.03      # roll and pitch
    attitude_drift_tau_s: float = 90.0
    position_noise_m: float = 0.01        # white noise per 50 Hz sample, per axis
    heading_noise_deg: float = 0.02
    attitude_noise_deg: float = 0.01


@dataclass(frozen=True)
class LidarConfig:
    """The front SICK LMS-151 (push-broom, one instant per scan as the SDK treats it)."""

    rate_hz: float = 50.0
    beams: int = 541
    fov_deg: float = 270.0
    max_range_m: float = 50.0
    min_range_m: float = 0.5
    range_noise_m: float = 0.012          # 1-sigma range noise
    random_dropout: float = 0.005         # beams lost for no reason
    grazing_cos: float = 0.06             # below this incidence cosine returns fade out
    reflectance_scale: float = 1000.0     # reflectance written in [~0, scale] (LMS-like remission)
    reflectance_noise: float = 0.03       # relative


@dataclass(frozen=True)
class CameraConfig:
    """The two side cameras. Resolution and intrinsics scale together from the SDK's 1024x1024."""

    size: int = 1024                      # square images, size x size
    rate_hz: float = 16.0
    distortion_k1: float = -0.030         # radial distortion in normalised coordinates
    distortion_k2: float = 0.0020
    samples_per_pixel: int = 1            # 1, 2 or 4 (rotated-grid supersampling)
    blur_sigma_px: float = 0.45           # optical blur (lens + anti-aliasing filter); the
                                          # bilinear resampling to the raw grid adds ~0.3 px
    ambient_occlusion: bool = True        # one short occlusion ray per hit pixel
    reflections: bool = True              # ray-traced reflections on glossy surfaces
    full_well_e: float = 9000.0
    read_noise_e: float = 6.0
    png_compression: int | None = None    # None: OpenCV's default (the fastest here); 0-9

    @property
    def scale(self) -> float:
        return self.size / SDK_IMAGE_SIZE


@dataclass(frozen=True)
class DriveConfig:
    """How the vehicle drives the route."""

    route_start_m: float = 0.0
    route_length_m: float | None = None   # None: the whole route
    vehicle_height_m: float = 1.55        # vehicle origin (the stereo camera) above the road
    speed_mps: tuple = (7.0, 9.5)         # per-traversal cruising speed range
    lateral_bias_m: float = 0.5           # per-traversal lane offset drawn in [-bias, +bias]
    lateral_wander_m: float = 0.15        # slow wander amplitude
    max_lateral_accel: float = 1.6        # m/s^2: slows the vehicle in turns
    max_accel: float = 1.2                # m/s^2
    slowdowns_per_km: float = 1.5         # traffic: places where the vehicle slows to ~3 m/s
    sensor_margin_s: float = 0.3          # sensors start/stop this long inside the INS range


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a world besides the seed (stored in world.json)."""

    preset: str = "small"
    city: str = "small"                   # mmn.scene.CityConfig preset
    conditions: tuple = ("sunny_morning", "overcast", "dusk", "winter_cloudy")
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    ins_error: InsErrorConfig = field(default_factory=InsErrorConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    # Keep only the triangles within this distance (m) of the driven path (None: the whole city);
    # the fixture uses it to stay small. The sensors see the cropped scene, so the truth holds.
    scene_crop_m: float | None = None

    @property
    def runs(self) -> int:
        return len(self.conditions)

    @classmethod
    def preset_config(cls, name: str, runs: int | None = None, ins_error: bool = True,
                      **overrides) -> "WorldConfig":
        """The named preset, optionally with ``runs`` traversals and the INS error off.

        ``overrides`` may replace top-level fields or, with ``camera_size=...``-style keys, fields of
        the nested configurations (``camera_``, ``lidar_``, ``drive_``, ``ins_``).
        """
        if name not in PRESETS:
            raise ConfigError(f"unknown world preset {name!r}; choose one of {sorted(PRESETS)}")
        cfg = PRESETS[name]
        if runs is not None:
            if int(runs) < 1:
                raise ConfigError(f"runs must be >= 1, got {runs}")
            cfg = dataclasses.replace(cfg, conditions=_conditions_for(cfg.conditions, int(runs)))
        nested = {"camera_": "camera", "lidar_": "lidar", "drive_": "drive", "ins_": "ins_error"}
        top, sub = {}, {v: {} for v in nested.values()}
        for k, v in overrides.items():
            for prefix, attr in nested.items():
                if k.startswith(prefix) and k[len(prefix):] in {f.name for f in
                                                                dataclasses.fields(getattr(cfg, attr))}:
                    sub[attr][k[len(prefix):]] = v
                    break
            else:
                if k not in {f.name for f in dataclasses.fields(cls)}:
                    raise ConfigError(f"unknown world option {k!r}")
                top[k] = v
        for attr, vals in sub.items():
            if vals:
                top[attr] = dataclasses.replace(getattr(cfg, attr), **vals)
        cfg = dataclasses.replace(cfg, **top)
        if not ins_error:
            cfg = dataclasses.replace(cfg, ins_error=dataclasses.replace(cfg.ins_error, enabled=False))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        for c in self.conditions:
            if c not in CONDITION_LIBRARY:
                raise ConfigError(f"unknown conditions {c!r}; known: {sorted(CONDITION_LIBRARY)}")
        if self.camera.size % 2 or self.camera.size < 16:
            raise ConfigError(f"camera size must be even and >= 16, got {self.camera.size}")
        if self.camera.samples_per_pixel not in (1, 2, 4):
            raise ConfigError("samples_per_pixel must be 1, 2 or 4")
        if not self.conditions:
            raise ConfigError("a world needs at least one traversal")

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> "WorldConfig":
        d = dict(d)
        subs = {"camera": CameraConfig, "lidar": LidarConfig, "ins_error": InsErrorConfig,
                "drive": DriveConfig}
        for k, typ in subs.items():
            if k in d:
                vals = dict(d[k])
                if k == "drive" and "speed_mps" in vals:
                    vals["speed_mps"] = tuple(vals["speed_mps"])
                d[k] = typ(**vals)
        d["conditions"] = tuple(d.get("conditions", ()))
        return cls(**d)


def _conditions_for(base: tuple, runs: int) -> tuple:
    """``runs`` traversal conditions: the preset's training ones cycled, its test one kept last."""
    train, test = list(base[:-1]) or list(base), base[-1]
    if runs == 1:
        return (test,)
    pool = train + [c for c in CONDITION_LIBRARY if c not in train and c != test]
    return tuple(pool[i % len(pool)] for i in range(runs - 1)) + (test,)


# The presets. Resolution, camera rate and traversal count of tiny and small were chosen by measuring
# generation and mining on the 2-core target machine (benchmarks/bench_world.py, bench_mining.py; the
# machine was shared with other jobs, so wall times there were longer than on an idle machine):
#   tiny  3 x 300 m, 256^2 at 2.5 Hz, 593 images: 50 CPU s in the workers + 4 s in the main
#         process -> 30 s on 2 idle cores; mining 30 s; 693 training pairs (>= 500).
#   small 5 x 1 km, 288^2 at 5 Hz, 6,855 images: 6 min 32 s on 2 idle cores (391 s generating,
#         12.4 CPU min); mining 2.3 min; 12,525 training pairs (>= 10,000; mining precision 96.8 %).
#         Alternatives measured on the idle machine with OpenCV's default SIFT contrast threshold
#         (0.04; the kit's 0.005 adds ~30 % pairs): 320^2 at 4 Hz 6,804 pairs, 320^2 at 6 Hz
#         10,837 pairs in 9.2 min, 288^2 at 6 Hz 11,043 pairs in 8.5 min. Pairs grow with the frame
#         rate (views per track) and the traversals, not with the resolution; the time grows with
#         all three (--camera-rate, --runs, --camera-size).
#   full  8 x 5 km, 1024^2 at 8 Hz: ~1.5 s per image per core, about a day on 2 cores (use --runs,
#         --camera-rate, --camera-size to trade scale for time).
# A side-camera frame every ~2-3 m still shows a facade point in 5-10 frames (tiny: median 10).
PRESETS = {
    "fixture": WorldConfig(
        preset="fixture", city="tiny", conditions=("winter_sunny",),   # bare trees: a small file
        camera=CameraConfig(size=160, rate_hz=4.0, samples_per_pixel=1, png_compression=9),
        drive=DriveConfig(route_start_m=20.0, route_length_m=40.0, speed_mps=(10.0, 10.0),
                          slowdowns_per_km=0.0),
        scene_crop_m=40.0),
    "tiny": WorldConfig(
        preset="tiny", city="tiny", conditions=("sunny_morning", "overcast", "winter_cloudy"),
        camera=CameraConfig(size=256, rate_hz=2.5, samples_per_pixel=1)),
    "small": WorldConfig(
        preset="small", city="small",
        conditions=("sunny_morning", "overcast", "dusk", "sunny_afternoon", "winter_cloudy"),
        camera=CameraConfig(size=288, rate_hz=5.0, samples_per_pixel=1)),
    "full": WorldConfig(
        preset="full", city="full",
        conditions=("sunny_morning", "overcast", "sunny_afternoon", "dusk", "partly_cloudy",
                    "autumn_rain", "sunny_evening", "winter_cloudy"),
        camera=CameraConfig(size=1024, rate_hz=8.0, samples_per_pixel=1)),
}


# ================================================================================ conditions
# Each traversal's conditions: a date and time (which fix the sun's position over Oxford), the sky
# (cloud cover, overcast = how diffuse the light is, haze), the season (trees) and the camera's
# behaviour. Per-traversal random jitter is added on top (see plan_conditions).
CONDITION_LIBRARY = {
    "sunny_morning": dict(month=6, hour=9.9, cloud_cover=0.10, overcast=0.0, haze=0.15,
                          season="summer"),
    "overcast": dict(month=10, hour=12.4, cloud_cover=1.0, overcast=1.0, haze=0.4, season="autumn"),
    "sunny_afternoon": dict(month=7, hour=15.3, cloud_cover=0.30, overcast=0.1, haze=0.2,
                            season="summer"),
    "dusk": dict(month=12, sun_elevation_deg=2.5, cloud_cover=0.3, overcast=0.15, haze=0.3,
                 season="winter", max_gain=3.0, max_exposure=2.5),   # under-exposed at full gain
    "winter_cloudy": dict(month=2, hour=13.2, cloud_cover=0.75, overcast=0.6, haze=0.3,
                          season="winter"),
    "partly_cloudy": dict(month=4, hour=11.2, cloud_cover=0.5, overcast=0.3, haze=0.2,
                          season="spring"),
    "autumn_rain": dict(month=11, hour=10.5, cloud_cover=1.0, overcast=1.0, haze=0.7,
                        season="autumn", exposure_key=0.14),
    "sunny_evening": dict(month=8, sun_elevation_deg=12.0, cloud_cover=0.15, overcast=0.0,
                          haze=0.3, season="summer"),
    "winter_sunny": dict(month=1, hour=11.8, cloud_cover=0.15, overcast=0.0, haze=0.2,
                         season="winter"),
    "spring_morning": dict(month=3, hour=9.2, cloud_cover=0.35, overcast=0.2, haze=0.3,
                           season="spring"),
    "overcast_summer": dict(month=6, hour=14.0, cloud_cover=1.0, overcast=0.9, haze=0.3,
                            season="summer"),
}


#: Season names -> the value :meth:`mmn.scene.City.scene` takes (0 summer ... 1 winter).
SEASONS = {"summer": 0.0, "spring": 0.35, "autumn": 0.6, "winter": 1.0}


@dataclass(frozen=True)
class Conditions:
    """The conditions of one traversal (written to ``ground_truth/<run>/conditions.json``)."""

    name: str
    run: str                        # the run folder name (RobotCar style, the start time in UTC)
    start_unix_us: int
    season: str
    season_value: float             # mmn.scene's season: 0 = summer foliage ... 1 = bare winter trees
    sun_azimuth_deg: float          # from north, clockwise (towards east)
    sun_elevation_deg: float
    cloud_cover: float
    overcast: float
    haze: float
    exposure_key: float
    max_exposure: float
    max_gain: float
    white_balance: tuple
    cloud_seed: int
    traversal_seed: int
    speed_mps: float
    lateral_bias_m: float

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def sun_position(when_utc: _dt.datetime, lat_deg: float = OXFORD_LAT_LON[0],
                 lon_deg: float = OXFORD_LAT_LON[1]) -> tuple[float, float]:
    """Solar (azimuth from north clockwise, elevation) in degrees (low-precision almanac, ~0.1 deg)."""
    jd = when_utc.timestamp() / 86400.0 + 2440587.5
    n = jd - 2451545.0
    L = (280.460 + 0.9856474 * n) % 360.0
    g = math.radians((357.528 + 0.9856003 * n) % 360.0)
    lam = math.radians(L + 1.915 * math.sin(g) + 0.020 * math.sin(2 * g))
    eps = math.radians(23.439 - 4e-7 * n)
    ra = math.atan2(math.cos(eps) * math.sin(lam), math.cos(lam))
    dec = math.asin(math.sin(eps) * math.sin(lam))
    gmst_h = (18.697374558 + 24.06570982441908 * n) % 24.0
    ha = math.radians(gmst_h * 15.0 + lon_deg) - ra
    lat = math.radians(lat_deg)
    el = math.asin(math.sin(lat) * math.sin(dec) + math.cos(lat) * math.cos(dec) * math.cos(ha))
    az = math.atan2(-math.sin(ha), math.tan(dec) * math.cos(lat) - math.sin(lat) * math.cos(ha))
    return math.degrees(az) % 360.0, math.degrees(el)


def _time_for_elevation(date: _dt.date, elevation_deg: float) -> float:
    """The afternoon hour (UTC) at which the sun sinks to ``elevation_deg`` (bisection)."""
    lo, hi = 12.0, 22.0
    for _ in range(50):
        mid = (lo + hi) / 2
        when = _dt.datetime(date.year, date.month, date.day, tzinfo=_dt.timezone.utc) + \
            _dt.timedelta(hours=mid)
        if sun_position(when)[1] > elevation_deg:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def plan_conditions(config: WorldConfig, seed: int) -> list[Conditions]:
    """The conditions of every traversal: dates in increasing order, so run names sort by index."""
    out: list[Conditions] = []
    current = _dt.date(2014, 5, 6)
    for i, name in enumerate(config.conditions):
        spec = CONDITION_LIBRARY[name]
        g = rng(seed, "conditions", i)
        year = current.year + (1 if spec["month"] < current.month or
                               (spec["month"] == current.month and current.day >= 20) else 0)
        day = int(g.integers(1, 29))
        if year == current.year and spec["month"] == current.month:
            day = int(g.integers(current.day + 1, 29))
        date = _dt.date(year, spec["month"], day)
        current = date
        if "sun_elevation_deg" in spec:
            hour = _time_for_elevation(date, spec["sun_elevation_deg"] + g.uniform(-0.5, 0.5))
        else:
            hour = spec["hour"] + g.uniform(-0.4, 0.4)
        start = _dt.datetime(date.year, date.month, date.day, tzinfo=_dt.timezone.utc) + \
            _dt.timedelta(seconds=int(round(hour * 3600)))
        az, el = sun_position(start)
        wb_jitter = g.normal(0.0, 0.03, size=2)
        warm = 0.10 if el < 8 else 0.0                  # dusk: camera white balance leaves it warm
        wb = (float(1.0 + wb_jitter[0] + warm), 1.0, float(1.0 + wb_jitter[1] - warm))
        lo, hi = config.drive.speed_mps
        out.append(Conditions(
            name=name, run=start.strftime("%Y-%m-%d-%H-%M-%S"),
            start_unix_us=int(start.timestamp()) * 1_000_000 + int(g.integers(0, 1_000_000)),
            season=spec["season"], season_value=SEASONS[spec["season"]],
            sun_azimuth_deg=float(az), sun_elevation_deg=float(el),
            cloud_cover=float(np.clip(spec["cloud_cover"] + g.uniform(-0.05, 0.05), 0, 1)),
            overcast=float(spec["overcast"]), haze=float(spec["haze"]),
            exposure_key=float(spec.get("exposure_key", 0.16)),
            max_exposure=float(spec.get("max_exposure", 4.0)),   # the camera's limits: beyond
            max_gain=float(spec.get("max_gain", 2.0)), white_balance=wb,  # them, images darken
            cloud_seed=int(derive_seed(seed, "clouds", i) % (2 ** 31)),
            traversal_seed=int(derive_seed(seed, "traversal", i) % (2 ** 31)),
            speed_mps=float(g.uniform(lo, hi)),
            lateral_bias_m=float(g.uniform(-1, 1) * config.drive.lateral_bias_m)))
    names = [c.run for c in out]
    if len(set(names)) != len(names):  # pragma: no cover - dates strictly increase
        raise ConfigError("two traversals got the same run name")
    return out


# ================================================================================= trajectory
class Trajectory:
    """The vehicle's true pose as a C2 function of time (seconds since the run's first INS sample).

    Poses are ``T_local_vehicle`` in the scene's local NED frame (add ``ORIGIN_NED`` for the INS frame).
    """

    def __init__(self, s, xyz, rpy, t_of_s, length_m):
        from scipy.interpolate import CubicSpline

        self.length_m = float(length_m)
        self.duration_s = float(t_of_s[-1])
        self._pos = CubicSpline(s, xyz, axis=0)
        self._rpy = CubicSpline(s, rpy, axis=0)
        self._s_of_t = CubicSpline(t_of_s, s)
        self._s_range = (float(s[0]), float(s[-1]))

    def arc_length(self, t) -> np.ndarray:
        return np.clip(self._s_of_t(np.asarray(t, dtype=np.float64)), *self._s_range)

    def poses(self, t) -> np.ndarray:
        """(N, 4, 4) ``T_local_vehicle`` at times ``t`` (seconds)."""
        s = self.arc_length(t)
        return make_se3(rotation_from_rpy(self._rpy(s)), self._pos(s))

    def speed(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return self._s_of_t(t, 1)


def _smooth(values: np.ndarray, sigma_samples: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(values, sigma_samples, axis=0, mode="nearest")


def plan_trajectory(city, config: WorldConfig, cond: Conditions, seed: int, index: int,
                    ds: float = 0.25) -> Trajectory:
    """Drive the city's route once: lane, lateral offset, speed profile, attitude from the road."""
    drive = config.drive
    route_xy = np.asarray(city.route_xy, dtype=np.float64)
    route_s = np.asarray(city.route_s, dtype=np.float64)
    s0 = float(np.clip(drive.route_start_m, 0, route_s[-1]))
    s1 = float(route_s[-1]) if drive.route_length_m is None else min(float(route_s[-1]),
                                                                      s0 + drive.route_length_m)
    if s1 - s0 < 10.0:
        raise ConfigError(f"the route stretch to drive is too short ({s1 - s0:.1f} m)")
    g = rng(seed, "trajectory", index)
    grid = np.arange(s0, s1, ds)
    centre = np.stack([np.interp(grid, route_s, route_xy[:, 0]),
                       np.interp(grid, route_s, route_xy[:, 1])], axis=1)
    centre = _smooth(centre, 2.0 / ds)
    tang = np.gradient(centre, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    side = np.stack([tang[:, 1], -tang[:, 0]], axis=1)           # left of the driving direction
    if getattr(city, "drive_side", "left") == "right":
        side = -side
    u = (grid - s0)
    wander = np.zeros_like(u)
    for _ in range(3):
        wl = g.uniform(40.0, 140.0)
        wander += np.sin(2 * np.pi * u / wl + g.uniform(0, 2 * np.pi)) / 3.0
    lateral = float(city.lane_offset_m) + cond.lateral_bias_m + drive.lateral_wander_m * wander
    path = _smooth(centre + side * lateral[:, None], 1.5 / ds)
    # Re-parameterise by the arc length of the driven path.
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.unwrap(np.arctan2(np.gradient(path[:, 1], s), np.gradient(path[:, 0], s)))
    heading = _smooth(heading, 0.5 / ds)
    curvature = _smooth(np.gradient(heading, s), 1.0 / ds)

    # Speed: cruising speed with slow variation, traffic slow-downs, curvature and accel limits.
    v = cond.speed_mps * (1.0 + 0.06 * np.sin(2 * np.pi * s / g.uniform(150, 300) + g.uniform(0, 6.3)))
    n_slow = g.poisson(drive.slowdowns_per_km * s[-1] / 1000.0)
    for c in g.uniform(0.15, 0.9, size=n_slow) * s[-1]:
        v = np.minimum(v, 3.0 + (v - 3.0) * (1 - np.exp(-0.5 * ((s - c) / 12.0) ** 2)))
    v = np.minimum(v, np.sqrt(drive.max_lateral_accel / np.maximum(np.abs(curvature), 1e-6)))
    v = np.maximum(v, 2.0)
    for i in range(1, v.size):                    # accelerate no faster than max_accel
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * drive.max_accel * ds))
    for i in range(v.size - 2, -1, -1):           # brake no harder than max_accel
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * drive.max_accel * ds))
    v = _smooth(v, 4.0 / ds)
    t = np.concatenate([[0.0], np.cumsum(2 * np.diff(s) / (v[1:] + v[:-1]))])

    # Attitude from the road under the wheels (axles 2.7 m apart, track 1.55 m) plus body dynamics.
    fwd = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    right = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    centre_axles = path - 0.45 * fwd              # the car's centre is behind the stereo camera
    wheelbase, track = 2.7, 1.55
    zf = city.ground_down(centre_axles + 0.5 * wheelbase * fwd)
    zr = city.ground_down(centre_axles - 0.5 * wheelbase * fwd)
    zl = city.ground_down(centre_axles - 0.5 * track * right)
    zrt = city.ground_down(centre_axles + 0.5 * track * right)
    z_ground = city.ground_down(path)
    pitch = np.arctan2(zr - zf, wheelbase)
    roll = np.arctan2(zrt - zl, track)
    a_lat = v ** 2 * curvature
    a_long = np.gradient(v, t)
    roll = roll - math.radians(0.45) * a_lat      # body rolls out of the turn
    pitch = pitch + math.radians(0.35) * a_long   # squats when accelerating
    pitch, roll = _smooth(pitch, 1.0 / ds), _smooth(roll, 1.0 / ds)
    z_ground = _smooth(z_ground, 0.5 / ds)
    rpy = np.stack([roll, pitch, heading], axis=1)
    R = rotation_from_rpy(rpy)
    xyz = np.concatenate([path, z_ground[:, None]], axis=1) - drive.vehicle_height_m * R[:, :, 2]
    return Trajectory(s, xyz, rpy, t, s[-1])


# ================================================================================== INS error
def ins_error(config: InsErrorConfig, t: np.ndarray, seed: int, index: int) -> np.ndarray:
    """The INS error (N, 6) (northing, easting, down, roll, pitch, yaw) at sample times ``t`` (s)."""
    t = np.asarray(t, dtype=np.float64)
    err = np.zeros((t.size, 6))
    if not config.enabled or t.size == 0:
        return err
    g = rng(seed, "ins_error", index)
    dt = np.diff(t, prepend=t[0])
    sig = np.array([config.position_drift_m, config.position_drift_m, config.vertical_drift_m,
                    math.radians(config.attitude_drift_deg), math.radians(config.attitude_drift_deg),
                    math.radians(config.heading_drift_deg)])
    tau = np.array([config.position_drift_tau_s] * 3 + [config.attitude_drift_tau_s] * 3)
    w = g.standard_normal((t.size, 6))
    drift = np.empty((t.size, 6))
    drift[0] = sig * w[0]
    phi = np.exp(-dt[:, None] / tau)
    q = sig * np.sqrt(1.0 - phi ** 2)
    for k in range(1, t.size):                   # first-order Gauss-Markov (stationary)
        drift[k] = phi[k] * drift[k - 1] + q[k] * w[k]
    white = g.standard_normal((t.size, 6)) * np.array(
        [config.position_noise_m] * 3 + [math.radians(config.attitude_noise_deg)] * 2
        + [math.radians(config.heading_noise_deg)])
    return drift + white


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi]; values already inside are returned bit for bit."""
    a = np.asarray(a, dtype=np.float64)
    return np.where(np.abs(a) > np.pi, (a + np.pi) % (2 * np.pi) - np.pi, a)


# ==================================================================================== camera
def camera_model(name: str, cfg: CameraConfig) -> CameraModel:
    """The RobotCar camera model of ``name`` at ``cfg.size`` (intrinsics scaled, LUT of the distortion).

    Pixel centres are at integer coordinates, so scaling maps ``u -> (u + 0.5) * s - 0.5``.
    """
    s = cfg.scale
    fx, fy, cx, cy = SDK_INTRINSICS[name]
    fx, fy, cx, cy = fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5
    n = cfg.size
    c, r = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    x, y = (c.ravel() - cx) / fx, (r.ravel() - cy) / fy
    f = _distortion_factor(x * x + y * y, cfg)
    lut = np.stack([fx * x * f + cx, fy * y * f + cy])
    return CameraModel(name=name, fx=fx, fy=fy, cx=cx, cy=cy, G_camera_image=G_CAMERA_IMAGE.copy(),
                       lut=lut)


def _distortion_factor(r2: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    return 1.0 + cfg.distortion_k1 * r2 + cfg.distortion_k2 * r2 * r2


def _undistort_normalised(xd: np.ndarray, yd: np.ndarray, cfg: CameraConfig):
    """Invert the radial distortion (Newton on the radius; exact to ~1e-12)."""
    rd = np.hypot(xd, yd)
    ru = rd.copy()
    k1, k2 = cfg.distortion_k1, cfg.distortion_k2
    for _ in range(20):
        f = ru * (1 + k1 * ru ** 2 + k2 * ru ** 4) - rd
        ru = ru - f / (1 + 3 * k1 * ru ** 2 + 5 * k2 * ru ** 4)
    scale = np.where(rd > 0, ru / np.where(rd > 0, rd, 1.0), 1.0)
    return xd * scale, yd * scale


_SAMPLE_OFFSETS = {1: [(0.0, 0.0)], 2: [(-0.25, -0.25), (0.25, 0.25)],
                   4: [(-0.125, -0.375), (0.375, -0.125), (0.125, 0.375), (-0.375, 0.125)]}


class _CameraOptics:
    """Precomputed per-camera tables: the render canvas, its rays, and the resampling to the raw grid.

    The renderer casts its rays through the pixel centres of the *undistorted* image, on a canvas
    that extends the undistorted grid just far enough to cover the whole raw image (the pixels whose
    bilinear footprint a raw pixel centre touches; ~14 % more than the undistorted grid at the
    presets' distortion). The raw (distorted) image is resampled from the canvas at the exact
    undistorted position of every raw pixel centre (the inverse of the LUT), and the ground-truth
    class and depth maps are the same cast at the undistorted pixel centres: exact, with no second
    cast.
    """

    def __init__(self, name: str, cfg: CameraConfig):
        self.name, self.cfg = name, cfg
        self.model = camera_model(name, cfg)
        n = cfg.size
        m = self.model
        c, r = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
        # where each raw pixel centre lies in the undistorted grid
        xu, yu = _undistort_normalised((c.ravel() - m.cx) / m.fx, (r.ravel() - m.cy) / m.fy, cfg)
        U, V = xu * m.fx + m.cx, yu * m.fy + m.cy
        iu, iv = np.floor(U).astype(np.int64), np.floor(V).astype(np.int64)
        u0, v0 = min(0, int(iu.min())), min(0, int(iv.min()))
        u1, v1 = max(n - 1, int(iu.max()) + 1), max(n - 1, int(iv.max()) + 1)
        H, W = v1 - v0 + 1, u1 - u0 + 1
        need = np.zeros((H, W), bool)
        need[-v0:-v0 + n, -u0:-u0 + n] = True              # the undistorted grid (ground truth)
        for du in (0, 1):
            for dv in (0, 1):
                need[iv + dv - v0, iu + du - u0] = True     # the bilinear footprints of raw pixels
        self.canvas_shape = (H, W)
        self.canvas_index = np.flatnonzero(need)
        cu = (self.canvas_index % W + u0).astype(np.float64)
        cv = (self.canvas_index // W + v0).astype(np.float64)
        self.canvas_rays = [
            _unit(np.stack([np.ones_like(cu), (cu + ox - m.cx) / m.fx, (cv + oy - m.cy) / m.fy],
                           axis=1)).astype(np.float32)        # camera frame
            for ox, oy in _SAMPLE_OFFSETS[cfg.samples_per_pixel]]
        # the undistorted pixels, in raster order, as positions in canvas_index
        gt_flat = ((r.ravel().astype(np.int64) - v0) * W + c.ravel().astype(np.int64) - u0)
        self.gt_index = np.searchsorted(self.canvas_index, gt_flat)
        xg, yg = (c.ravel() - m.cx) / m.fx, (r.ravel() - m.cy) / m.fy
        self.gt_rays = _unit(np.stack([np.ones_like(xg), xg, yg], axis=1)).astype(np.float32)
        self.map_u = (U - u0).reshape(n, n).astype(np.float32)
        self.map_v = (V - v0).reshape(n, n).astype(np.float32)
        rr = (np.hypot((c - m.cx) / m.fx, (r - m.cy) / m.fy)).astype(np.float32)
        self.vignette = (1.0 / (1.0 + 0.12 * rr ** 2) ** 2).astype(np.float32)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]


# Small fixed-size products are written out: BLAS threads in big (N, 3) @ (3, 3) products fight with
# open3d's threads and the worker processes for the two cores.
def _dot(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 3) . (3,) -> (N,)."""
    return a[:, 0] * v[0] + a[:, 1] * v[1] + a[:, 2] * v[2]


# ================================================================================ lighting
@dataclass
class Lighting:
    """Rendering parameters derived from :class:`Conditions` (all radiometric values linear)."""

    sun_dir: np.ndarray          # towards the sun, local NED
    sun_rgb: np.ndarray          # direct irradiance (0 under a full overcast)
    zenith_rgb: np.ndarray
    horizon_rgb: np.ndarray
    overcast_rgb: np.ndarray
    overcast: float
    cloud_cover: float
    cloud_rgb: np.ndarray
    ground_rgb: np.ndarray       # light bounced off the ground (ambient from below)
    sky_ambient_rgb: np.ndarray  # irradiance from the sky on an upward surface
    glow: float
    cloud_seed: int
    cloud_offset: np.ndarray
    exposure_key: float
    max_exposure: float
    max_gain: float
    white_balance: np.ndarray

    @classmethod
    def from_conditions(cls, c: Conditions) -> "Lighting":
        az, el = math.radians(c.sun_azimuth_deg), math.radians(c.sun_elevation_deg)
        sun_dir = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])
        el_deg = max(c.sun_elevation_deg, 0.0)
        airmass = 1.0 / (math.sin(math.radians(el_deg)) + 0.50572 * (el_deg + 6.07995) ** -1.6364)
        tau = np.array([0.09, 0.16, 0.32]) * (1.0 + c.haze)
        trans = np.exp(-tau * airmass)
        # sky brightness follows the sun's elevation (about 1 for a high sun, ~0.1 at sunset:
        # the daylight illuminance falls by one to two orders of magnitude)
        day = 0.02 + 1.25 * max(math.sin(math.radians(c.sun_elevation_deg)), 0.0)
        direct = 3.2 * trans * (1.0 - c.overcast) * (1.0 - 0.3 * c.cloud_cover * (1 - c.overcast))
        if c.sun_elevation_deg <= 0:
            direct = direct * 0.0
        warm = float(np.clip(1.0 - el_deg / 20.0, 0.0, 1.0))
        zenith = np.array([0.16, 0.30, 0.62]) * 1.3 * day
        horizon = np.array([0.55, 0.62, 0.72]) * 1.2 * day * (1 - warm) + \
            np.array([0.95, 0.55, 0.30]) * 1.2 * day * warm
        overcast_rgb = np.array([0.78, 0.80, 0.84]) * 1.3 * day
        amb = (1 - c.overcast) * (0.6 * zenith + 0.4 * horizon) + c.overcast * overcast_rgb * 0.9
        amb = amb * (1.0 + 0.25 * c.cloud_cover * (1 - c.overcast))
        ground = 0.18 * (direct * max(math.sin(math.radians(el_deg)), 0.0) + amb)
        g = np.random.default_rng(c.cloud_seed)
        return cls(sun_dir=sun_dir, sun_rgb=direct, zenith_rgb=zenith, horizon_rgb=horizon,
                   overcast_rgb=overcast_rgb, overcast=c.overcast, cloud_cover=c.cloud_cover,
                   cloud_rgb=np.array([0.9, 0.9, 0.92]) * 1.35 * day * (1 - 0.35 * c.overcast)
                   + 0.25 * direct * warm * np.array([1.0, 0.6, 0.4]),
                   ground_rgb=ground, sky_ambient_rgb=amb, glow=float(1.0 - c.overcast),
                   cloud_seed=c.cloud_seed, cloud_offset=g.uniform(0, 100, size=2),
                   exposure_key=c.exposure_key, max_exposure=c.max_exposure, max_gain=c.max_gain,
                   white_balance=np.asarray(c.white_balance, dtype=np.float64))


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic lattice hash -> [0, 1) (uint64 arithmetic wraps on purpose)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ \
            (iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)) ^ np.uint64(seed * 0x165667B1 + 1)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(29)
    return (h >> np.uint64(40)).astype(np.float64) / float(1 << 24)


def _value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    xi, yi = np.floor(x), np.floor(y)
    fx, fy = x - xi, y - yi
    ux = fx * fx * fx * (fx * (fx * 6 - 15) + 10)
    uy = fy * fy * fy * (fy * (fy * 6 - 15) + 10)
    xi, yi = xi.astype(np.int64), yi.astype(np.int64)
    a, b = _hash01(xi, yi, seed), _hash01(xi + 1, yi, seed)
    c, d = _hash01(xi, yi + 1, seed), _hash01(xi + 1, yi + 1, seed)
    return (a + (b - a) * ux) * (1 - uy) + (c + (d - c) * ux) * uy


def _fbm(x, y, seed, octaves=4):
    total, amp, norm = 0.0, 1.0, 0.0
    for o in range(octaves):
        total = total + amp * _value_noise(x, y, seed + 17 * o)
        norm += amp
        x, y, amp = x * 2.03 + 5.1, y * 2.03 - 3.7, amp * 0.5
    return total / norm


def sky_radiance(dirs: np.ndarray, light: Lighting) -> np.ndarray:
    """Sky colour (N, 3) seen along unit directions (local NED); a function of direction only."""
    d = np.asarray(dirs, dtype=np.float64)
    up = np.clip(-d[:, 2], -1.0, 1.0)
    upc = np.clip(up, 0.0, 1.0)
    k = (1.0 - upc) ** 3
    clear = light.horizon_rgb * k[:, None] + light.zenith_rgb * (1 - k)[:, None]
    cos_sun = _dot(d, light.sun_dir)
    glow = light.glow * (0.6 * np.exp((cos_sun - 1.0) / 0.08) + 4.0 * np.exp((cos_sun - 1.0) / 0.002))
    sun_tint = light.sun_rgb / max(float(light.sun_rgb.max()), 1e-6) if light.sun_rgb.max() > 0 else \
        np.array([1.0, 0.7, 0.5])
    clear = clear + glow[:, None] * sun_tint * 0.5 * (light.zenith_rgb.sum() + 0.2)
    oc = light.overcast_rgb * ((1 + 2 * upc) / 3.0)[:, None]
    sky = clear * (1 - light.overcast) + oc * light.overcast
    if light.cloud_cover > 0:
        sel = up > 0.02
        if sel.any():
            h = 1.0 / (up[sel] + 0.12)
            x = d[sel, 0] * h * 1.6 + light.cloud_offset[0]
            y = d[sel, 1] * h * 1.6 + light.cloud_offset[1]
            n = _fbm(x, y, light.cloud_seed, octaves=4)
            thr = 0.68 - 0.36 * light.cloud_cover
            mask = np.clip((n - thr) / 0.12, 0.0, 1.0) * np.clip(up[sel] / 0.08, 0, 1)
            shade = 0.75 + 0.35 * np.clip(cos_sun[sel], 0, 1)
            cloud = light.cloud_rgb * shade[:, None] * (0.85 + 0.3 * n)[:, None]
            sky[sel] = sky[sel] * (1 - mask[:, None]) + cloud * mask[:, None]
    below = up < 0
    if below.any():  # reflections that look down see a dim ground
        sky[below] = light.ground_rgb * 0.8
    return sky


# ================================================================================= raycasting
_RAYS_CAST = [0]      # rays cast and occlusion-tested by this process (for the benchmarks)
#: CPU seconds per rendering stage spent in this process (``benchmarks/bench_world.py --frames``).
STAGE_CPU_S: dict = {}


@contextlib.contextmanager
def _stage(name: str):
    t0 = time.process_time()
    try:
        yield
    finally:
        STAGE_CPU_S[name] = STAGE_CPU_S.get(name, 0.0) + time.process_time() - t0


def _cast(rc, origins: np.ndarray, dirs: np.ndarray, nthreads: int, exact: bool = True):
    """Cast rays -> (t_hit (N,) with inf for a miss, primitive id (N,), normal (N, 3)).

    ``exact=True``: float64 / int64 arrays (the lidar and the tests); ``False``: open3d's own float32
    / uint32 arrays, which the renderer uses as they are.
    """
    o3d = import_open3d()
    _RAYS_CAST[0] += len(dirs)
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    res = rc.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
    t, prim = res["t_hit"].numpy(), res["primitive_ids"].numpy()
    normals = res["primitive_normals"].numpy()
    if not exact:
        return t.copy(), prim.copy(), normals.copy()
    return t.astype(np.float64), prim.astype(np.int64), normals.astype(np.float64)


def _occluded(rc, origins: np.ndarray, dirs: np.ndarray, tfar: float, nthreads: int) -> np.ndarray:
    """Whether each ray meets a surface at ``0 <= t <= tfar`` (t in units of its direction's length)."""
    o3d = import_open3d()
    _RAYS_CAST[0] += len(dirs)
    rays = np.empty((len(dirs), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    return rc.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(tfar),
                              nthreads=nthreads).numpy().astype(bool)


# ===================================================================================== lidar
def beam_angles(cfg: LidarConfig) -> np.ndarray:
    """Beam angles (radians) in the laser's x-y plane: -135 deg ... +135 deg at 0.5 deg."""
    half = math.radians(cfg.fov_deg / 2)
    return np.linspace(-half, half, cfg.beams)


# What the LMS-151 reports: ranges in whole millimetres and integer reflectance counts. x, y are the
# SDK's r cos(theta), r sin(theta), rounded to micrometres so that the file does not carry the last
# bits of the CPU's vectorised trigonometry.
LIDAR_RANGE_STEP_M = 0.001
SCAN_XY_DECIMALS = 6


def simulate_scans(scene, rc, T_local_laser: np.ndarray, cfg: LidarConfig, seeds: list[int],
                   nthreads: int = 0):
    """Simulate scans at laser poses (S, 4, 4) -> list of ``(xyr (n, 3) float64, labels (n,) uint8)``.

    ``xyr`` is what the ``.bin`` holds: x, y in the laser frame and the reflectance. Beams with no
    return (no surface within range, a dropout) are omitted, as the SDK's files do.
    """
    theta = beam_angles(cfg)
    d_laser = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)
    S, B = len(T_local_laser), theta.size
    dirs = np.einsum("sij,bj->sbi", T_local_laser[:, :3, :3], d_laser).reshape(-1, 3)
    origins = np.repeat(T_local_laser[:, :3, 3], B, axis=0)
    t, prim, normals = _cast(rc, origins, dirs, nthreads)
    out = []
    for k in range(S):
        sl = slice(k * B, (k + 1) * B)
        g = np.random.default_rng(seeds[k])
        noise, u_drop, u_refl = g.standard_normal(B), g.random(B), g.standard_normal(B)
        tk, pk = t[sl], prim[sl]
        hit = np.isfinite(tk) & (tk <= cfg.max_range_m)
        idx = np.nonzero(hit)[0]
        tri = pk[idx]
        cos_inc = np.abs(np.einsum("ij,ij->i", normals[sl][idx], dirs[sl][idx]))
        pts = origins[sl][idx] + dirs[sl][idx] * tk[idx, None]
        refl = np.clip(np.asarray(scene.lidar_reflectance(pts, tri, cos_inc), dtype=np.float64), 0, 1)
        p_drop = np.asarray(scene.lidar_dropout(tri), dtype=np.float64) + cfg.random_dropout
        p_drop = p_drop + np.clip(1.0 - cos_inc / cfg.grazing_cos, 0.0, 1.0)
        p_drop = p_drop + 0.5 * (tk[idx] / cfg.max_range_m) ** 2 * (1.0 - refl)
        r = np.round((tk[idx] + cfg.range_noise_m * noise[idx]) / LIDAR_RANGE_STEP_M) * LIDAR_RANGE_STEP_M
        keep = (u_drop[idx] >= p_drop) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
        r, th, refl, tri = r[keep], theta[idx[keep]], refl[keep], tri[keep]
        value = cfg.reflectance_scale * refl * (1.0 + cfg.reflectance_noise * u_refl[idx[keep]])
        xyr = np.stack([np.round(r * np.cos(th), SCAN_XY_DECIMALS),
                        np.round(r * np.sin(th), SCAN_XY_DECIMALS),
                        np.round(np.clip(value, 0.0, None))], axis=1)
        out.append((xyr, np.asarray(scene.tri_class, dtype=np.uint8)[tri]))
    return out


# ==================================================================================== render
# The renderer works in float32: open3d casts float32 rays, and scene coordinates stay within a few km
# of the local origin (< 0.3 mm).
_F32 = np.float32
_OCCLUSION_M = 2.5           # length of the ambient-occlusion ray
_OCCLUSION_DARKENING = 0.6   # ambient light lost where it is blocked
_RAY_OFFSET_M = 0.01         # secondary rays start this far off the surface (no self-hits)


def render_image(scene, rc, optics: _CameraOptics, T_local_camera: np.ndarray, light: Lighting,
                 seed: int, nthreads: int = 0):
    """Render one raw Bayer image (H, W) uint8 and its ground truth in the undistorted grid.

    Returns ``(raw, class_map (H, W) uint8, depth_mm (H, W) uint16, stats)``.
    """
    import cv2

    with _stage("total"):
        cfg = optics.cfg
        n = cfg.size
        R, o = T_local_camera[:3, :3], T_local_camera[:3, 3]
        H, W = optics.canvas_shape
        canvas = np.zeros((H * W, 3), _F32)
        primary = None
        for table in optics.canvas_rays:
            radiance, t, prim = _shade(scene, rc, o, _rotate32(table, R), light, cfg, nthreads,
                                       1.0 / optics.model.fx)
            canvas[optics.canvas_index] += radiance
            primary = (t, prim) if primary is None else primary
        if len(optics.canvas_rays) > 1:
            canvas *= _F32(1.0 / len(optics.canvas_rays))
        with _stage("sensor model"):
            img = cv2.remap(canvas.reshape(H, W, 3), optics.map_u, optics.map_v, cv2.INTER_LINEAR)
            img *= optics.vignette[:, :, None]
            if cfg.blur_sigma_px > 0:
                img = cv2.GaussianBlur(img, (0, 0), cfg.blur_sigma_px)
            raw, exposure = _sensor(img, light, cfg, seed)

        # Ground truth at the undistorted pixel centres: the canvas's own cast (supersampled images
        # have no sample there and cast them separately).
        with _stage("ground truth"):
            if cfg.samples_per_pixel == 1:
                t, prim = primary[0][optics.gt_index], primary[1][optics.gt_index]
            else:
                t, prim, _ = _cast(rc, o, _rotate32(optics.gt_rays, R), nthreads, exact=False)
            hit = np.isfinite(t)
            cls_map = np.zeros(n * n, dtype=np.uint8)
            cls_map[hit] = scene.tri_class[prim[hit]]
            depth = np.where(hit, t.astype(np.float64) * optics.gt_rays[:, 0], 0.0)
            depth_mm = np.round(depth * 1000.0)
            depth_mm = np.where((depth_mm > 0) & (depth_mm <= 65535), depth_mm, 0).astype(np.uint16)
    stats = {"exposure": exposure}
    return raw, cls_map.reshape(n, n), depth_mm.reshape(n, n), stats


def _rotate32(a: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rows of ``a`` (N, 3) float32 rotated by ``R`` -> (N, 3) float32 (no BLAS threads)."""
    return np.einsum("ij,kj->ik", a, np.asarray(R, dtype=_F32))


def _dot32(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) arrays, or of (N, 3) with (3,)."""
    if b.ndim == 1:
        b = b.astype(_F32)
        return a[:, 0] * b[0] + a[:, 1] * b[1] + a[:, 2] * b[2]
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _shade(scene, rc, origin, d, light: Lighting, cfg: CameraConfig, nthreads: int,
           pixel_angle: float):
    """Radiance (N, 3) float32 along unit rays ``d`` (N, 3) float32 from ``origin``
    (``pixel_angle``: radians per pixel), with the primary cast's ``t_hit`` and primitive ids."""
    with _stage("primary cast"):
        t, prim, nrm = _cast(rc, origin, d, nthreads, exact=False)
    hit = np.isfinite(t)
    out = np.empty((len(d), 3), _F32)
    idx = np.flatnonzero(hit)
    if idx.size < len(d):
        miss = np.flatnonzero(~hit)
        with _stage("sky"):
            out[miss] = sky_radiance(d[miss], light)
    if idx.size == 0:
        return out, t, prim
    dh, th, tri, n = d[idx], t[idx], prim[idx], nrm[idx]
    facing = _dot32(n, dh)
    n *= np.where(facing > 0, _F32(-1), _F32(1))[:, None]   # normals face the viewer
    cos_v = np.minimum(np.abs(facing), _F32(1))
    p = dh * th[:, None]
    p += np.asarray(origin, _F32)
    footprint = th * _F32(pixel_angle) / np.maximum(cos_v, _F32(0.3))  # pixel size on the surface
    col = _surface_radiance(scene, rc, p, tri, n, light, cfg, nthreads, shadows=True,
                            occlusion=cfg.ambient_occlusion, footprint=footprint)
    gloss = scene.glossiness(tri)
    g = np.flatnonzero(gloss > 0.02)
    if g.size:
        cg, ng, gg = cos_v[g], n[g], gloss[g]
        k = gg * (_F32(0.12) + _F32(0.88) * (_F32(1) - cg) ** 5)          # Fresnel (Schlick)
        r = dh[g] + (_F32(2) * cg)[:, None] * ng
        r /= np.sqrt(_dot32(r, r))[:, None]
        # mirrors (glass, car paint, metal) reflect ray-traced surroundings; faint gloss only the sky
        mirror = gg >= 0.1 if cfg.reflections else np.zeros(g.size, bool)
        refl = np.empty((g.size, 3), _F32)
        if not mirror.all():
            with _stage("sky"):
                refl[~mirror] = sky_radiance(r[~mirror], light)
        if mirror.any():
            m = np.flatnonzero(mirror)
            refl[m] = _reflected(scene, rc, p[g[m]] + _F32(_RAY_OFFSET_M) * ng[m], r[m], light,
                                 cfg, nthreads, pixel_angle, th[g[m]])
        sun = light.sun_dir.astype(_F32)
        glint = np.exp((_dot32(r, sun) - _F32(1)) / _F32(0.0015)) * (_dot32(ng, sun) > 0)
        c = col[g]
        c *= (_F32(1) - k)[:, None]
        c += refl * k[:, None]
        c += (gg * glint)[:, None] * (light.sun_rgb * 2.0).astype(_F32)
        col[g] = c
    out[idx] = col
    return out, t, prim


def _surface_radiance(scene, rc, p, tri, n, light: Lighting, cfg: CameraConfig, nthreads: int,
                      shadows: bool, occlusion: bool, footprint=None) -> np.ndarray:
    """Lit surface colour (N, 3) float32: albedo x (sky and ground ambient, darkened where a short ray
    towards the sky is blocked, + sun x cos x shadow ray)."""
    with _stage("albedo"):
        albedo = scene.albedo(p, tri, footprint=footprint)
    n_up = -n[:, 2]
    # sky light from above, bounce light from below: a + b * n_up per channel
    amb_a = (light.sky_ambient_rgb * 0.55 + light.ground_rgb * 0.5).astype(_F32)
    amb_b = (light.sky_ambient_rgb * 0.45 - light.ground_rgb * 0.5).astype(_F32)
    irr = n_up[:, None] * amb_b
    irr += amb_a
    if occlusion:
        # one deterministic ray towards the sky side of the normal: darkens recesses (under lintels,
        # inside window reveals), the ground under cars and corners, without sampling noise
        a = n.copy()
        a[:, 2] -= _F32(0.9)                                  # n + 0.9 up, |.|^2 = 1.81 + 1.8 n_up
        a /= np.sqrt(_F32(1.81) + _F32(1.8) * n_up)[:, None]
        with _stage("occlusion rays"):
            blocked = _occluded(rc, p + _F32(_RAY_OFFSET_M) * n, a, _OCCLUSION_M, nthreads)
        irr *= (_F32(1) - _F32(_OCCLUSION_DARKENING) * blocked)[:, None]
    if light.sun_rgb.max() > 0:
        direct = np.maximum(_dot32(n, light.sun_dir), _F32(0))
        lit = np.flatnonzero(direct > 0)
        if shadows and lit.size:
            # a shadow ray that has climbed above the highest vertex can hit nothing: stop it there
            sin_el = max(-light.sun_dir[2], 1e-3)
            climb = _scene_top_up(scene) + 0.5 + float(p[lit, 2].max())
            with _stage("shadow rays"):
                shadowed = _occluded(rc, p[lit] + _F32(_RAY_OFFSET_M) * n[lit],
                                     np.broadcast_to(light.sun_dir.astype(_F32), (lit.size, 3)),
                                     min(climb / sin_el, 1e4), nthreads)
            direct[lit[shadowed]] = 0
        irr += direct[:, None] * light.sun_rgb.astype(_F32)
    albedo *= irr
    return albedo


_TOPS: "weakref.WeakKeyDictionary" = None


def _scene_top_up(scene) -> float:
    """Height (up = -z) of the scene's highest vertex, cached per scene object."""
    global _TOPS
    import weakref

    if _TOPS is None:
        _TOPS = weakref.WeakKeyDictionary()
    if scene not in _TOPS:
        _TOPS[scene] = float(-np.asarray(scene.vertices)[:, 2].min())
    return _TOPS[scene]


def _reflected(scene, rc, p, r, light: Lighting, cfg: CameraConfig, nthreads: int,
               pixel_angle: float, t_before: np.ndarray) -> np.ndarray:
    """What a glossy surface mirrors: the sky, or a surface lit without shadow or occlusion rays."""
    with _stage("reflection cast"):
        t, prim, nrm = _cast(rc, p, r, nthreads, exact=False)
    hit = np.isfinite(t)
    out = np.empty((len(r), 3), _F32)
    if not hit.all():
        with _stage("sky"):
            out[~hit] = sky_radiance(r[~hit], light)
    if hit.any():
        h = np.flatnonzero(hit)
        n, rh, th = nrm[h], r[h], t[h]
        n *= np.where(_dot32(n, rh) > 0, _F32(-1), _F32(1))[:, None]
        q = rh * th[:, None]
        q += p[h]
        fp = (t_before[h] + th) * _F32(pixel_angle)           # the mirrored pixel's footprint
        out[h] = _surface_radiance(scene, rc, q, prim[h], n, light, cfg, nthreads,
                                   shadows=False, occlusion=False, footprint=fp) * _F32(0.8)
    return out


def _sensor(img: np.ndarray, light: Lighting, cfg: CameraConfig, seed: int):
    """Auto-exposure, white balance, Bayer sampling, shot + read noise, tone curve -> raw uint8."""
    g = np.random.default_rng(seed)
    lum = _F32(0.2126) * img[..., 0] + _F32(0.7152) * img[..., 1] + _F32(0.0722) * img[..., 2]
    key = float(np.exp(np.mean(np.log(lum + _F32(1e-4)), dtype=np.float64)))
    required = light.exposure_key / max(key, 1e-6)
    exposure = min(required, light.max_exposure)
    gain = float(np.clip(required / exposure, 1.0, light.max_gain))
    wb = (light.white_balance * exposure).astype(_F32)
    raw = np.empty(img.shape[:2], dtype=_F32)
    raw[0::2, 0::2] = img[0::2, 0::2, 0] * wb[0]        # rggb
    raw[0::2, 1::2] = img[0::2, 1::2, 1] * wb[1]
    raw[1::2, 0::2] = img[1::2, 0::2, 1] * wb[1]
    raw[1::2, 1::2] = img[1::2, 1::2, 2] * wb[2]
    full = _F32(cfg.full_well_e)
    electrons = np.clip(raw, _F32(0), _F32(1.2)) * full
    electrons += np.sqrt(electrons) * g.standard_normal(raw.shape, dtype=_F32)
    electrons += _F32(cfg.read_noise_e) * g.standard_normal(raw.shape, dtype=_F32)
    v = np.maximum(electrons * _F32(gain / cfg.full_well_e), _F32(0))
    v = v * (_F32(1) + v * _F32(0.25)) / (_F32(1) + v)    # soft shoulder (white at ~1.3)
    v = np.minimum(v * _F32(1 / 0.72), _F32(1)) ** _F32(1 / 2.2)
    return np.round(v * _F32(255)).astype(np.uint8), exposure * gain


# ================================================================================== planning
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


# =================================================================================== workers
_WORKER: dict = {}


def _build_city(config: WorldConfig, seed: int):
    return build_city(CityConfig.preset(config.city), seed)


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


def load_scene(path):
    """Read a ``scene.npz`` (``mmn.scene.Scene.load``: local frame, with its appearance)."""
    return Scene.load(path)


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


# ================================================================================ generation
@dataclass
class GenerationReport:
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
                   **overrides) -> "World":
    """Generate (or resume) a world in ``out`` and return it as a :class:`World`.

    ``preset`` names a :data:`PRESETS` entry (``tiny``, ``small``, ``full``, ``fixture``); ``runs``
    changes the number of traversals (the last one is the test run); ``ins_error=False`` writes true
    poses into ``gps/ins.csv``; ``overrides`` change preset fields (``camera_size=320``,
    ``drive_route_length_m=200`` ...; see :meth:`WorldConfig.preset_config`). Finished traversals are
    kept; partial ones are redone (their complete frames are kept). ``workers`` processes (at most 2
    are useful on the target machine) share the frames and scans.
    """
    t_start = time.perf_counter()
    out = Path(out)
    if config is None:
        config = WorldConfig.preset_config(preset, runs=runs, ins_error=ins_error, **overrides)
    config.validate()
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
    if pending and workers == 1:
        _worker_init(config.to_dict(), seed, str(out), 0)
        try:
            for p in pending:
                for task in prepare(p):
                    finished(_run_task(task))
        finally:
            _WORKER.clear()
    elif pending:
        import concurrent.futures as cf
        import multiprocessing as mp

        env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "MMN_THREADS": "1"}                       # one core per worker process
        with temporary_environ(env), cf.ProcessPoolExecutor(
                workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                initargs=(config.to_dict(), seed, str(out), 1)) as pool:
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
                         if k not in ("overwrite", "config", "show_progress")}
            try:
                expected = None if kwargs.get("config") is not None else WorldConfig.preset_config(
                    preset, runs=runs, ins_error=ins_error, **overrides).to_dict()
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


# =================================================================================== reading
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


class World:
    """A generated world folder (``world.json`` + runs + ground truth)."""

    report: GenerationReport | None = None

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
    def runs(self) -> list[str]:
        return list(self.meta["runs"])

    @property
    def test_run(self) -> str:
        return self.meta["test_run"]

    @property
    def train_runs(self) -> list[str]:
        return [r for r in self.runs if r != self.test_run]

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

    def run(self, name: str) -> RobotCarRun:
        self._check(name)
        return RobotCarRun(self.path / name, models_dir=self.models_dir,
                           extrinsics_dir=self.extrinsics_dir)

    def truth(self, name: str) -> GroundTruth:
        self._check(name)
        return GroundTruth(self.path / "ground_truth" / name, self.origin_ned,
                           Rig.load(self.extrinsics_dir))

    def conditions(self, name: str) -> dict:
        return self.truth(name).conditions


# ======================================================================================== CLI
def main(argv=None, prog=None) -> int:
    p = argparse.ArgumentParser(
        prog=prog or "python -m mmn.world",
        description="Generate a synthetic Oxford-RobotCar world: traversals of a procedural city "
                    "in the RobotCar layout, plus ground truth (true poses, scene, classes, depth).")
    p.add_argument("--preset", default="small", choices=sorted(PRESETS),
                   help="tiny (CI), small (default, students), full (paper scale), fixture")
    p.add_argument("--seed", type=int, default=0, help="world seed (same seed -> identical files)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: $MMN_DATA_ROOT/worlds/<preset>-seed<seed>)")
    p.add_argument("--runs", type=int, default=None, help="number of traversals (last = test run)")
    p.add_argument("--no-ins-error", action="store_true",
                   help="write the true poses into gps/ins.csv (no INS drift or noise)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--overwrite", action="store_true", help="delete an existing world in --out first")
    p.add_argument("--camera-size", type=int, default=None, help="image side in pixels")
    p.add_argument("--camera-rate", type=float, default=None, help="camera frame rate (Hz)")
    p.add_argument("--route-start", type=float, default=None, help="start this far along the route (m)")
    p.add_argument("--route-length", type=float, default=None, help="drive only this far (m)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    overrides = {}
    if a.camera_size is not None:
        overrides["camera_size"] = a.camera_size
    if a.camera_rate is not None:
        overrides["camera_rate_hz"] = a.camera_rate
    if a.route_start is not None:
        overrides["drive_route_start_m"] = a.route_start
    if a.route_length is not None:
        overrides["drive_route_length_m"] = a.route_length
    out = a.out or data_root() / "worlds" / world_folder_name(a.preset, a.seed, a.runs,
                                                               not a.no_ins_error)
    world = generate_world(out, preset=a.preset, seed=a.seed, runs=a.runs,
                           ins_error=not a.no_ins_error, workers=a.workers, overwrite=a.overwrite,
                           show_progress=False if a.no_progress else None, **overrides)
    r = world.report
    print(r.summary())
    for t in world.meta["traversals"]:
        frames = sum(t["frames"].values())
        test = "  (test run)" if t["name"] == world.test_run else ""
        print(f"  {t['name']}  {t['conditions']:<16} {t['season']:<7} {t['length_m']:7.1f} m "
              f"{t['duration_s']:6.1f} s  {t['scans']:5d} scans  {frames:5d} images{test}")
    if r.generated and r.seconds > 0:
        print(f"  lidar rays {r.lidar_rays:,}  camera rays {r.camera_rays:,}  "
              f"({(r.lidar_rays + r.camera_rays) / r.seconds / 1e6:.2f} M rays/s overall)")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "world"))
