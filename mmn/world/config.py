"""What defines a world: the rig's constants, the sensor and drive configurations, the presets and
the named traversal conditions."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .. import configs
from ..configs import Config
from ..errors import ConfigError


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
#: Camera lenses: a mild radial distortion, or an equidistant fisheye (r_d = f theta) whose image
#: circle spans 180 deg.
LENSES = ("radial", "equidistant")
_STARTED = "generation.json"     # written when a generation starts (world.json when it ends)


@dataclass(frozen=True)
class InsErrorConfig(Config):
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
class LidarConfig(Config):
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
class CameraConfig(Config):
    """The two side cameras. Resolution and intrinsics scale together from the SDK's 1024x1024."""

    size: int = 1024                      # square images, size x size
    rate_hz: float = 16.0
    lens: str = "radial"                  # "radial" (k1, k2 below) or "equidistant" (a ~180 deg
                                          # fisheye as on the real RobotCar mono cameras)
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
class DriveConfig(Config):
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
class WorldConfig(Config):
    """Everything that defines a world besides the seed (stored in world.json)."""

    preset: str = "small"
    city: str = "small"                   # a city preset (mmn.configs.names("city"))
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

    def validate(self) -> None:
        for c in self.conditions:
            if c not in CONDITION_LIBRARY:
                raise ConfigError(f"unknown conditions {c!r}; known: {sorted(CONDITION_LIBRARY)}")
        if self.camera.size % 2 or self.camera.size < 16:
            raise ConfigError(f"camera size must be even and >= 16, got {self.camera.size}")
        if self.camera.samples_per_pixel not in (1, 2, 4):
            raise ConfigError("samples_per_pixel must be 1, 2 or 4")
        if self.camera.lens not in LENSES:
            raise ConfigError(f"camera lens must be one of {LENSES}, got {self.camera.lens!r}")
        if not self.conditions:
            raise ConfigError("a world needs at least one traversal")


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
#   large 6 x 11.5 km of distinct streets (a meandering route), small's cameras: ~11x small's
#         training places and 5 mapping traversals in place of 4 (issue 16's training world).
#   full  8 x 5 km, 1024^2 at 8 Hz: ~1.5 s per image per core, about a day on 2 cores (use --runs,
#         --camera-rate, --camera-size to trade scale for time).
# A side-camera frame every ~2-3 m still shows a facade point in 5-10 frames (tiny: median 10).
_PRESETS = {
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
    "large": WorldConfig(
        preset="large", city="large",
        conditions=("sunny_morning", "overcast", "dusk", "autumn_rain", "sunny_afternoon", "winter_cloudy"),
        camera=CameraConfig(size=288, rate_hz=5.0, samples_per_pixel=1)),
    "full": WorldConfig(
        preset="full", city="full",
        conditions=("sunny_morning", "overcast", "sunny_afternoon", "dusk", "partly_cloudy",
                    "autumn_rain", "sunny_evening", "winter_cloudy"),
        camera=CameraConfig(size=1024, rate_hz=8.0, samples_per_pixel=1)),
}


def preset(name: str, runs: int | None = None, ins_error: bool = True, **overrides) -> WorldConfig:
    """The world preset ``name`` (``mmn.configs.get("world", name, ...)``), optionally with ``runs``
    traversals and the INS error off.

    ``overrides`` may replace top-level fields or, with ``camera_size=...``-style keys, fields of
    the nested configurations (``camera_``, ``lidar_``, ``drive_``, ``ins_``).
    """
    cfg = _PRESETS[name]
    if runs is not None:
        if int(runs) < 1:
            raise ConfigError(f"runs must be >= 1, got {runs}")
        cfg = cfg.replace(conditions=_conditions_for(cfg.conditions, int(runs)))
    nested = {"camera_": "camera", "lidar_": "lidar", "drive_": "drive", "ins_": "ins_error"}
    top, sub = {}, {v: {} for v in nested.values()}
    for k, v in overrides.items():
        for prefix, attr in nested.items():
            if k.startswith(prefix) and k[len(prefix):] in {f.name for f in
                                                            dataclasses.fields(getattr(cfg, attr))}:
                sub[attr][k[len(prefix):]] = v
                break
        else:
            if k not in {f.name for f in dataclasses.fields(WorldConfig)}:
                raise ConfigError(f"unknown world option {k!r}")
            top[k] = v
    for attr, vals in sub.items():
        if vals:
            top[attr] = getattr(cfg, attr).replace(**vals)
    cfg = cfg.replace(**top)
    if not ins_error:
        cfg = cfg.replace(ins_error=cfg.ins_error.replace(enabled=False))
    return cfg


for _name, _description in (("fixture", "the committed test fixture: 40 m of one traversal"),
                            ("tiny", "CI and quick exercises: 3 traversals of 300 m"),
                            ("small", "the students' default: 5 traversals of 1 km"),
                            ("large", "training at scale: 6 traversals of 11.5 km, small's cameras"),
                            ("full", "8 traversals of 5 km at the real camera resolution")):
    configs.register("world", _name, lambda _n=_name, **kw: preset(_n, **kw), _description)
