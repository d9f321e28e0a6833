"""Readers and writers for the Oxford RobotCar on-disk formats.

The same code reads a real RobotCar traversal and the synthetic world's output (which is written
with the writers below), so the loaders are exercised by every test.

Formats (as the Oxford RobotCar SDK reads them):

* ``gps/ins.csv`` -- 15 columns, poses as ``northing, easting, down, roll, pitch, yaw``.
* ``<sensor>.timestamps`` -- lines ``<unix microseconds> <chunk>``.
* ``lms_front/<ts>.bin`` -- float64 little-endian triples ``(x, y, reflectance)`` in the laser frame.
* ``mono_left/<ts>.png`` -- raw Bayer (``rggb`` for the mono cameras, ``gbrg`` for stereo).
* ``models/<name>.txt`` (+ ``<name>_distortion_lut.bin``) and ``extrinsics/<sensor>.txt``.

Every reader raises :class:`~mmn.errors.MMNError` subclasses that name the file: missing file,
truncated scan, wrong header, non-monotonic timestamps, NaN values, a time outside the INS range.
Pose interpolation is done right: slerp on rotations, linear on positions, true division, and
arguments are never modified (the SDK's Python ``interpolate_poses`` gets both wrong).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import ConfigError, DataFormatError, MissingFileError, OutOfRangeError
from .geometry import (invert_se3, make_se3, quat_from_rotation, rotation_from_quat, se3_from_xyzrpy,
                       slerp, xyzrpy_from_se3)
from .utils import atomic_path


INS_COLUMNS = ("timestamp", "ins_status", "latitude", "longitude", "altitude", "northing", "easting",
               "down", "utm_zone", "velocity_north", "velocity_east", "velocity_down", "roll", "pitch",
               "yaw")
_TEXT_COLUMNS = {"ins_status", "utm_zone"}
BAYER_PATTERNS = {"mono_left": "rggb", "mono_right": "rggb", "mono_rear": "rggb",
                  "stereo/left": "gbrg", "stereo/centre": "gbrg", "stereo/right": "gbrg"}
CAMERA_MODEL_NAMES = {"mono_left": "mono_left", "mono_right": "mono_right", "mono_rear": "mono_rear",
                      "stereo/left": "stereo_wide_left", "stereo/centre": "stereo_narrow_left",
                      "stereo/right": "stereo_wide_right"}
LMS_BEAMS = 541  # 270 degrees at 0.5 degree steps


def _require_file(path: str | os.PathLike) -> Path:
    path = Path(path)
    if not path.is_file():
        raise MissingFileError("file not found" if not path.exists() else "not a file", path)
    return path


def _check_finite(values: np.ndarray, path: Path, what: str) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        idx = np.argwhere(bad)[0]
        raise DataFormatError(f"{what} contains NaN or infinite values (first at index {tuple(idx)})",
                              path)


def _check_increasing(ts: np.ndarray, path: Path, what: str = "timestamps") -> None:
    if ts.size >= 2:
        d = np.diff(ts)
        if (d <= 0).any():
            i = int(np.argmax(d <= 0))
            raise DataFormatError(f"non-monotonic {what}: entry {i + 1} ({ts[i + 1]}) does not come "
                                  f"after entry {i} ({ts[i]})", path)


# ============================================================================================ INS
@dataclass(frozen=True)
class InsTable:
    """An INS solution: timestamps (unix microseconds) and poses in the (northing, easting, down) frame.

    ``xyzrpy`` holds ``northing, easting, down, roll, pitch, yaw``; ``columns`` every numeric column
    of the file by name (velocities, latitude...).
    """

    path: Path | None
    timestamps: np.ndarray
    xyzrpy: np.ndarray
    columns: dict = field(default_factory=dict, repr=False)
    status: tuple = field(default=(), repr=False)

    def __len__(self) -> int:
        return int(self.timestamps.size)

    @cached_property
    def _poses(self) -> np.ndarray:
        return se3_from_xyzrpy(self.xyzrpy)

    @cached_property
    def _quats(self) -> np.ndarray:
        return quat_from_rotation(self._poses[:, :3, :3])

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) poses ``T_world_ins`` of the rows (a copy)."""
        return self._poses.copy()

    @property
    def time_range(self) -> tuple[int, int]:
        return int(self.timestamps[0]), int(self.timestamps[-1])

    def poses_at(self, timestamps, origin_timestamp: int | None = None) -> np.ndarray:
        """INS poses ``T_world_ins(t)`` interpolated at ``timestamps`` -> (N, 4, 4).

        Rotation by slerp, position linearly, with the fraction ``(t - t0) / (t1 - t0)`` computed by
        true division. With ``origin_timestamp`` the poses are relative to the pose at that time:
        ``inv(T(origin)) @ T(t)`` (what the SDK's ``interpolate_ins_poses`` returns). Raises
        :class:`OutOfRangeError` naming the file for a time outside the table.
        """
        q = np.array(timestamps, dtype=np.int64, copy=True).reshape(-1)  # never touch the caller's
        t0, t1 = self.time_range
        outside = (q < t0) | (q > t1)
        if outside.any():
            bad = q[outside]
            raise OutOfRangeError(
                f"{outside.sum()} requested time(s) outside the INS range [{t0}, {t1}] "
                f"(first: {bad[0]}, {(bad[0] - (t0 if bad[0] < t0 else t1)) / 1e6:+.3f} s beyond)",
                self.path)
        ts = self.timestamps
        hi = np.clip(np.searchsorted(ts, q, side="right"), 1, ts.size - 1)
        lo = hi - 1
        frac = (q - ts[lo]).astype(np.float64) / (ts[hi] - ts[lo]).astype(np.float64)
        frac = np.clip(frac, 0.0, 1.0)
        xyz = self.xyzrpy[lo, :3] + frac[:, None] * (self.xyzrpy[hi, :3] - self.xyzrpy[lo, :3])
        R = rotation_from_quat(slerp(self._quats[lo], self._quats[hi], frac))
        T = make_se3(R, xyz)
        if origin_timestamp is not None:
            T = invert_se3(self.poses_at([origin_timestamp])[0]) @ T
        return T

    def xyzrpy_at(self, timestamps) -> np.ndarray:
        return xyzrpy_from_se3(self.poses_at(timestamps))


def read_ins(path: str | os.PathLike) -> InsTable:
    """Read ``gps/ins.csv`` (checks header, numbers, NaNs and strictly increasing timestamps)."""
    path = _require_file(path)
    with open(path, "r", newline="") as f:
        lines = [ln.strip() for ln in f.read().splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        raise DataFormatError("empty file (expected the 15-column INS header)", path)
    header = tuple(c.strip() for c in lines[0].split(","))
    if header != INS_COLUMNS:
        raise DataFormatError(f"wrong header: expected {','.join(INS_COLUMNS)!r}, "
                              f"got {lines[0]!r}", path)
    rows = [ln.split(",") for ln in lines[1:]]
    if len(rows) < 2:
        raise DataFormatError(f"needs at least 2 rows to interpolate, has {len(rows)}", path)
    for i, r in enumerate(rows):
        if len(r) != len(INS_COLUMNS):
            raise DataFormatError(f"line {i + 2} has {len(r)} fields, expected {len(INS_COLUMNS)} "
                                  "(truncated file?)", path)
    table = np.array(rows, dtype=object)
    columns: dict[str, np.ndarray] = {}
    for j, name in enumerate(INS_COLUMNS):
        if name in _TEXT_COLUMNS:
            continue
        try:
            if name == "timestamp":
                columns[name] = np.array([int(v) for v in table[:, j]], dtype=np.int64)
            else:
                columns[name] = table[:, j].astype(np.float64)
        except ValueError as e:
            raise DataFormatError(f"column {name!r} is not numeric ({e})", path) from e
    xyzrpy = np.stack([columns[c] for c in ("northing", "easting", "down", "roll", "pitch", "yaw")],
                      axis=1)
    _check_finite(xyzrpy, path, "poses (northing, easting, down, roll, pitch, yaw)")
    ts = columns["timestamp"]
    _check_increasing(ts, path, "INS timestamps")
    return InsTable(path=path, timestamps=ts, xyzrpy=xyzrpy, columns=columns,
                    status=tuple(table[:, 1].tolist()))


# Decimals written per ins.csv column, as the RobotCar files print them: 1e-10 degree (~10 um) for
# latitude/longitude, micrometres for positions, um/s for velocities, microradians for the attitude.
# Fixed decimals keep the file identical where two CPUs' math libraries differ in the last bits.
INS_DECIMALS = {"latitude": 10, "longitude": 10, "altitude": 6, "northing": 6, "easting": 6,
                "down": 6, "velocity_north": 6, "velocity_east": 6, "velocity_down": 6, "roll": 6,
                "pitch": 6, "yaw": 6}


def _fixed(value: float, decimals: int) -> str:
    text = f"{float(value):.{decimals}f}"
    return "0." + "0" * decimals if text.lstrip("-") == "0." + "0" * decimals else text  # no "-0.0"


def write_ins(path: str | os.PathLike, timestamps, xyzrpy, velocities=None, utm_zone: str = "30U",
              status: str = "INS_SOLUTION_GOOD") -> None:
    """Write ``gps/ins.csv`` with the fixed decimals of :data:`INS_DECIMALS`.

    Args:
        path: the file to write (atomically).
        timestamps: (N,) unix microseconds, increasing.
        xyzrpy: (N, 6) northing, easting, down, roll, pitch, yaw (metres, radians).
        velocities: (N, 3) north, east, down velocities; default finite differences.
        utm_zone: the ``utm_zone`` column; latitude, longitude and altitude are derived from it.
        status: the ``ins_status`` column.

    A round trip returns the poses to within half the last printed digit (5e-7 m, 5e-7 rad).
    """
    ts = np.asarray(timestamps, dtype=np.int64).reshape(-1)
    xyzrpy = np.asarray(xyzrpy, dtype=np.float64)
    if xyzrpy.shape != (ts.size, 6):
        raise ValueError(f"xyzrpy must have shape ({ts.size}, 6), got {xyzrpy.shape}")
    if velocities is None:
        t = ts.astype(np.float64) / 1e6
        velocities = np.gradient(xyzrpy[:, :3], t, axis=0) if ts.size > 1 else np.zeros((ts.size, 3))
    velocities = np.asarray(velocities, dtype=np.float64).reshape(ts.size, 3)
    zone = int("".join(ch for ch in utm_zone if ch.isdigit()) or 30)
    lat, lon = utm_to_latlon(xyzrpy[:, 0], xyzrpy[:, 1], zone)
    values = {"latitude": lat, "longitude": lon, "altitude": -xyzrpy[:, 2],
              "northing": xyzrpy[:, 0], "easting": xyzrpy[:, 1], "down": xyzrpy[:, 2],
              "velocity_north": velocities[:, 0], "velocity_east": velocities[:, 1],
              "velocity_down": velocities[:, 2], "roll": xyzrpy[:, 3], "pitch": xyzrpy[:, 4],
              "yaw": xyzrpy[:, 5]}
    out = [",".join(INS_COLUMNS)]
    for i in range(ts.size):
        row = []
        for col in INS_COLUMNS:
            if col == "timestamp":
                row.append(str(int(ts[i])))
            elif col == "ins_status":
                row.append(status)
            elif col == "utm_zone":
                row.append(utm_zone)
            else:
                row.append(_fixed(values[col][i], INS_DECIMALS[col]))
        out.append(",".join(row))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(out) + "\n")


def utm_to_latlon(northing, easting, zone: int, northern: bool = True):
    """Inverse transverse Mercator on WGS84 (Snyder's series; sub-metre accurate), in degrees."""
    a, f, k0 = 6378137.0, 1 / 298.257223563, 0.9996
    e2 = f * (2 - f)
    ep2 = e2 / (1 - e2)
    x = np.asarray(easting, dtype=np.float64) - 500000.0
    y = np.asarray(northing, dtype=np.float64) - (0.0 if northern else 10000000.0)
    m = y / k0
    mu = m / (a * (1 - e2 / 4 - 3 * e2 ** 2 / 64 - 5 * e2 ** 3 / 256))
    e1 = (1 - math.sqrt(1 - e2)) / (1 + math.sqrt(1 - e2))
    phi1 = (mu + (3 * e1 / 2 - 27 * e1 ** 3 / 32) * np.sin(2 * mu)
            + (21 * e1 ** 2 / 16 - 55 * e1 ** 4 / 32) * np.sin(4 * mu)
            + (151 * e1 ** 3 / 96) * np.sin(6 * mu))
    n1 = a / np.sqrt(1 - e2 * np.sin(phi1) ** 2)
    t1 = np.tan(phi1) ** 2
    c1 = ep2 * np.cos(phi1) ** 2
    r1 = a * (1 - e2) / (1 - e2 * np.sin(phi1) ** 2) ** 1.5
    d = x / (n1 * k0)
    lat = phi1 - (n1 * np.tan(phi1) / r1) * (
        d ** 2 / 2 - (5 + 3 * t1 + 10 * c1 - 4 * c1 ** 2 - 9 * ep2) * d ** 4 / 24
        + (61 + 90 * t1 + 298 * c1 + 45 * t1 ** 2 - 252 * ep2 - 3 * c1 ** 2) * d ** 6 / 720)
    lon = (d - (1 + 2 * t1 + c1) * d ** 3 / 6
           + (5 - 2 * c1 + 28 * t1 - 3 * c1 ** 2 + 8 * ep2 + 24 * t1 ** 2) * d ** 5 / 120) / np.cos(phi1)
    lon0 = math.radians((zone - 1) * 6 - 180 + 3)
    return np.degrees(lat), np.degrees(lon + lon0)


# ===================================================================================== timestamps
def read_timestamps(path: str | os.PathLike, return_chunks: bool = False):
    """Read a ``<sensor>.timestamps`` file -> int64 array (and the chunk numbers if asked)."""
    path = _require_file(path)
    ts, chunks = [], []
    with open(path, "r") as f:
        for i, line in enumerate(f):
            line = line.strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) != 2:
                raise DataFormatError(f"line {i + 1} has {len(parts)} fields, expected "
                                      "'<timestamp> <chunk>'", path)
            try:
                ts.append(int(parts[0]))
                chunks.append(int(parts[1]))
            except ValueError as e:
                raise DataFormatError(f"line {i + 1} is not two integers: {line!r}", path) from e
    if not ts:
        raise DataFormatError("no timestamps in file", path)
    ts_arr = np.array(ts, dtype=np.int64)
    _check_increasing(ts_arr, path)
    return (ts_arr, np.array(chunks, dtype=np.int64)) if return_chunks else ts_arr


def write_timestamps(path: str | os.PathLike, timestamps, chunk: int = 1) -> None:
    ts = np.asarray(timestamps, dtype=np.int64).reshape(-1)
    with atomic_path(path) as tmp:
        tmp.write_text("".join(f"{int(t)} {chunk}\n" for t in ts))


# ========================================================================================== lidar
def read_lms_scan(path: str | os.PathLike) -> np.ndarray:
    """Read one ``lms_front/<ts>.bin`` scan -> (N, 3) float64 ``x, y, reflectance`` (laser frame)."""
    path = _require_file(path)
    size = path.stat().st_size
    if size % 24:
        raise DataFormatError(f"size {size} bytes is not a multiple of 24 (3 float64 per point): "
                              "truncated or corrupt scan", path)
    data = np.fromfile(path, dtype="<f8").reshape(-1, 3)
    _check_finite(data, path, "scan")
    return data


def write_lms_scan(path: str | os.PathLike, xyr: np.ndarray) -> None:
    xyr = np.ascontiguousarray(xyr, dtype="<f8")
    if xyr.ndim != 2 or xyr.shape[1] != 3:
        raise ValueError(f"a scan is (N, 3) x, y, reflectance; got {xyr.shape}")
    with atomic_path(path) as tmp:
        xyr.tofile(tmp)


# ========================================================================================= images
_DEMOSAIC_CODES: dict[str, int] = {}


def _demosaic_code(pattern: str) -> int:
    """The OpenCV conversion code that demosaics ``pattern`` to RGB.

    OpenCV names Bayer codes after a different pixel than the usual convention, and the naming has
    changed between versions, so the mapping is found once by demosaicing a known mosaic.
    """
    import cv2

    pattern = pattern.lower()
    if pattern in _DEMOSAIC_CODES:
        return _DEMOSAIC_CODES[pattern]
    if sorted(pattern) != sorted("rggb") or len(pattern) != 4:
        raise ValueError(f"unknown Bayer pattern {pattern!r}")
    rgb = np.empty((8, 8, 3), np.uint8)
    rgb[...] = (200, 100, 30)
    raw = mosaic(rgb, pattern)
    for name in ("COLOR_BayerBG2RGB", "COLOR_BayerGB2RGB", "COLOR_BayerRG2RGB", "COLOR_BayerGR2RGB"):
        code = getattr(cv2, name)
        if np.array_equal(cv2.cvtColor(raw, code)[3, 3], rgb[3, 3]):
            _DEMOSAIC_CODES[pattern] = code
            return code
    raise RuntimeError(f"no OpenCV demosaicing code reproduces pattern {pattern}")  # pragma: no cover


def mosaic(rgb: np.ndarray, pattern: str = "rggb") -> np.ndarray:
    """Sample an RGB image (H, W, 3) into a single-channel Bayer mosaic with ``pattern``."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got {rgb.shape}")
    channel = {"r": 0, "g": 1, "b": 2}
    raw = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    for k, ch in enumerate(pattern.lower()):
        dy, dx = divmod(k, 2)
        raw[dy::2, dx::2] = rgb[dy::2, dx::2, channel[ch]]
    return raw


def demosaic(raw: np.ndarray, pattern: str = "rggb") -> np.ndarray:
    """Demosaic a raw Bayer image to RGB (bilinear, like the SDK)."""
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(raw), _demosaic_code(pattern))


def read_raw_image(path: str | os.PathLike) -> np.ndarray:
    """Read a raw Bayer PNG -> (H, W) array, unchanged."""
    import cv2

    path = _require_file(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataFormatError("not a readable image (truncated or corrupt PNG?)", path)
    if raw.ndim != 2:
        raise DataFormatError(f"expected a single-channel raw Bayer image, got shape {raw.shape}", path)
    if raw.shape[0] % 2 or raw.shape[1] % 2:
        raise DataFormatError(f"a Bayer image has even sides, got {raw.shape}", path)
    return raw


def write_raw_image(path: str | os.PathLike, rgb: np.ndarray, pattern: str = "rggb") -> None:
    """Mosaic an RGB uint8 image and write it as a single-channel PNG."""
    import cv2

    raw = mosaic(np.asarray(rgb, dtype=np.uint8), pattern)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), raw):
            raise DataFormatError("OpenCV could not write the image", path)


# ================================================================================== camera models
G_CAMERA_IMAGE = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


#: Which projections :meth:`CameraModel.project` counts as inside a (height H, width W) image.
IN_IMAGE_RULES = {
    "kit": "depth > 0, 0.5 <= u <= W - 0.5, 0.5 <= v <= H - 0.5 (every stage of the kit)",
    "sdk": "depth >= 0, 0.5 <= u <= W, 0.5 <= v <= H (the Oxford SDK's CameraModel.project)",
}


@dataclass
class CameraModel:
    """A RobotCar camera model: pinhole intrinsics, ``G_camera_image`` and the undistortion LUT.

    The camera frame is x forward, y right, z down; the image frame z forward, x right, y down.
    ``lut`` (2, H*W) gives for every undistorted pixel ``k = r * W + c`` the distorted ``(u, v)``.
    """

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    G_camera_image: np.ndarray = field(default_factory=lambda: G_CAMERA_IMAGE.copy())
    lut: np.ndarray | None = field(default=None, repr=False)
    path: Path | None = field(default=None, repr=False)
    _maps: dict = field(default_factory=dict, repr=False)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_image_frame(self, points_camera: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> image-frame points (z along the optical axis)."""
        G_inv = invert_se3(self.G_camera_image)
        return np.asarray(points_camera, dtype=np.float64) @ G_inv[:3, :3].T + G_inv[:3, 3]

    def project(self, points_camera: np.ndarray, image_size: tuple[int, int], rule: str = "kit"):
        """Project camera-frame points -> ``(uv (N, 2), depth (N,), visible (N,) bool)``.

        ``image_size`` is ``(height, width)``; ``depth`` is the image-frame z (distance along the
        optical axis). Which points are ``visible`` (:data:`IN_IMAGE_RULES`):

        - ``"kit"`` (every stage of the kit): ``depth > 0`` and ``0.5 <= u <= W - 0.5``,
          ``0.5 <= v <= H - 0.5``. With 0-based pixel centres the image covers
          ``-0.5 <= u <= W - 0.5``, so this rule leaves out a half-pixel band along the left and top
          edges, and keeps the right and bottom edges exactly.
        - ``"sdk"`` (the Oxford SDK's ``CameraModel.project``): ``depth >= 0`` and ``0.5 <= u <= W``,
          ``0.5 <= v <= H``: the same left and top edges, plus a half-pixel band beyond the right
          and bottom edges and points at depth 0.

        So the kit's visible points are a subset of the SDK's; the difference is exactly the points
        with ``W - 0.5 < u <= W`` or ``H - 0.5 < v <= H`` (a point at depth 0 projects to infinity
        or NaN, inside neither), tested on the fixture.
        """
        if rule not in IN_IMAGE_RULES:
            raise ConfigError(f"unknown in-image rule {rule!r}; choose from {sorted(IN_IMAGE_RULES)}")
        q = self.to_image_frame(points_camera)
        z = q[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * q[:, 0] / z + self.cx
            v = self.fy * q[:, 1] / z + self.cy
        h, w = image_size
        with np.errstate(invalid="ignore"):
            if rule == "kit":
                visible = (z > 0) & (u >= 0.5) & (u <= w - 0.5) & (v >= 0.5) & (v <= h - 0.5)
            else:
                visible = (z >= 0) & (u >= 0.5) & (u <= w) & (v >= 0.5) & (v <= h)
        return np.stack([u, v], axis=1), z, visible

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit ray directions in the camera frame through undistorted pixels ``uv`` (N, 2)."""
        uv = np.asarray(uv, dtype=np.float64)
        q = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy,
                      np.ones(len(uv))], axis=1)
        d = q @ self.G_camera_image[:3, :3].T
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def undistort(self, image: np.ndarray, interpolation: str = "bilinear") -> np.ndarray:
        """Undistort an image (H, W[, C]) with the LUT (bilinear, as the SDK; 'nearest' for labels)."""
        import cv2

        if self.lut is None:
            return image.copy()
        h, w = image.shape[:2]
        if self.lut.shape[1] != h * w:
            raise DataFormatError(f"distortion LUT has {self.lut.shape[1]} entries but the image has "
                                  f"{h}x{w} = {h * w} pixels", self.path)
        if (h, w) not in self._maps:
            mx = self.lut[0].reshape(h, w).astype(np.float32)
            my = self.lut[1].reshape(h, w).astype(np.float32)
            self._maps[(h, w)] = (mx, my)
        mx, my = self._maps[(h, w)]
        flag = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
        return cv2.remap(image, mx, my, flag, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def read_camera_model(models_dir: str | os.PathLike, name: str) -> CameraModel:
    """Read ``models/<name>.txt`` and, when present, ``models/<name>_distortion_lut.bin``."""
    models_dir = Path(models_dir)
    path = _require_file(models_dir / f"{name}.txt")
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    try:
        if len(lines) < 5 or len(lines[0]) != 4 or any(len(r) != 4 for r in lines[1:5]):
            raise ValueError("expected 'fx fy cx cy' then four rows of G_camera_image")
        fx, fy, cx, cy = (float(v) for v in lines[0])
        G = np.array([[float(v) for v in r] for r in lines[1:5]])
    except ValueError as e:
        raise DataFormatError(f"bad camera model ({e})", path) from e
    _check_finite(np.array([fx, fy, cx, cy]), path, "intrinsics")
    _check_finite(G, path, "G_camera_image")
    lut = None
    lut_path = models_dir / f"{name}_distortion_lut.bin"
    if lut_path.exists():
        size = lut_path.stat().st_size
        if size % 16:
            raise DataFormatError(f"size {size} bytes is not a whole number of (u, v) float64 pairs: "
                                  "truncated LUT", lut_path)
        lut = np.fromfile(lut_path, dtype="<f8")
        lut = lut.reshape(2, lut.size // 2)
        _check_finite(lut, lut_path, "distortion LUT")
    return CameraModel(name=name, fx=fx, fy=fy, cx=cx, cy=cy, G_camera_image=G, lut=lut, path=path)


def write_camera_model(models_dir: str | os.PathLike, model: CameraModel) -> None:
    models_dir = Path(models_dir)
    rows = [" ".join(repr(float(v)) for v in (model.fx, model.fy, model.cx, model.cy))]
    rows += [" ".join(repr(float(v)) for v in r) for r in model.G_camera_image]
    with atomic_path(models_dir / f"{model.name}.txt") as tmp:
        tmp.write_text("\n".join(rows) + "\n")
    if model.lut is not None:
        with atomic_path(models_dir / f"{model.name}_distortion_lut.bin") as tmp:
            np.ascontiguousarray(model.lut, dtype="<f8").tofile(tmp)


# ===================================================================================== extrinsics
def read_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """Read ``extrinsics/<sensor>.txt`` -> the 4x4 SE3 of its ``x y z roll pitch yaw`` line."""
    path = _require_file(path)
    vals = path.read_text().split()
    try:
        if len(vals) != 6:
            raise ValueError(f"expected 6 numbers 'x y z roll pitch yaw', got {len(vals)}")
        xyzrpy = np.array([float(v) for v in vals])
    except ValueError as e:
        raise DataFormatError(f"bad extrinsics ({e})", path) from e
    _check_finite(xyzrpy, path, "extrinsics")
    return se3_from_xyzrpy(xyzrpy)


def write_extrinsics(path: str | os.PathLike, xyzrpy) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(" ".join(repr(float(v)) for v in np.asarray(xyzrpy, dtype=np.float64)) + "\n")


# The SDK's values, used by the synthetic rig.
SDK_EXTRINSICS = {
    "stereo": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "lms_front": (1.7589, 0.2268, 1.0411, -0.0437, -1.4572, 0.0356),
    "ins": (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050),
    "mono_left": (-0.0905, 1.6375, 0.2803, 0.2079, -0.2339, 1.2321),
    "mono_right": (-0.2587, -1.6810, 0.3226, -0.1961, -0.2469, -1.2675),
}


@dataclass
class Rig:
    """The vehicle's sensor extrinsics, with the SDK's conventions.

    ``lms_front.txt`` and ``ins.txt`` are sensor -> vehicle; camera files are vehicle -> camera.
    """

    T_vehicle_sensor: dict  # lms_front, ins -> 4x4 (sensor -> vehicle)
    G_camera_vehicle: dict  # camera name -> 4x4 (vehicle -> camera)
    path: Path | None = None

    @classmethod
    def load(cls, extrinsics_dir: str | os.PathLike, cameras=("mono_left", "mono_right")) -> "Rig":
        d = Path(extrinsics_dir)
        if not d.is_dir():
            raise MissingFileError("extrinsics folder not found", d)
        T = {s: read_extrinsics(d / f"{s}.txt") for s in ("lms_front", "ins")}
        G = {c: read_extrinsics(d / f"{c}.txt") for c in cameras if (d / f"{c}.txt").exists()}
        return cls(T, G, d)

    @classmethod
    def sdk(cls) -> "Rig":
        T = {s: se3_from_xyzrpy(SDK_EXTRINSICS[s]) for s in ("lms_front", "ins")}
        G = {c: se3_from_xyzrpy(SDK_EXTRINSICS[c]) for c in ("mono_left", "mono_right")}
        return cls(T, G, None)

    @property
    def G_ins_laser(self) -> np.ndarray:
        """Laser -> INS: ``inv(SE3(ins)) @ SE3(lms_front)``."""
        return invert_se3(self.T_vehicle_sensor["ins"]) @ self.T_vehicle_sensor["lms_front"]

    def G_camera_ins(self, camera: str) -> np.ndarray:
        """INS -> camera: ``SE3(camera) @ SE3(ins)``."""
        if camera not in self.G_camera_vehicle:
            raise MissingFileError(f"no extrinsics for camera {camera!r}", self.path)
        return self.G_camera_vehicle[camera] @ self.T_vehicle_sensor["ins"]

    def T_ins_camera(self, camera: str) -> np.ndarray:
        """Camera -> INS (the camera's pose in the INS frame)."""
        return invert_se3(self.G_camera_ins(camera))


# ============================================================================================ run
def _find_dir(start: Path, name: str) -> Path | None:
    env = os.environ.get("MMN_ROBOTCAR_SDK")
    candidates = [start / name, start.parent / name, start.parent.parent / name]
    if env:
        candidates.insert(0, Path(env) / name)
    for c in candidates:
        if c.is_dir():
            return c
    return None


class RunSet:
    """Traversals in the RobotCar layout listed in a JSON record (``meta``: ``runs`` in time order,
    ``test_run`` the held-out one): the base of :class:`mmn.world.World` and
    :class:`mmn.sources.RobotCarRuns`."""

    meta: dict

    @property
    def runs(self) -> list[str]:
        return list(self.meta["runs"])

    @property
    def test_run(self) -> str:
        return self.meta["test_run"]

    @property
    def train_runs(self) -> list[str]:
        """The traversals that are not held out (the paper's mapping and training traversals)."""
        return [r for r in self.runs if r != self.test_run]


class RobotCarRun:
    """One traversal folder in the RobotCar layout (real or synthetic).

    ``models/`` and ``extrinsics/`` are looked up in ``$MMN_ROBOTCAR_SDK``, the run folder, its
    parent and grand-parent, unless given.
    """

    LIDAR = "lms_front"

    def __init__(self, path: str | os.PathLike, models_dir=None, extrinsics_dir=None):
        self.path = Path(path)
        if not self.path.is_dir():
            raise MissingFileError("run folder not found", self.path)
        self.name = self.path.name
        self.models_dir = Path(models_dir) if models_dir else _find_dir(self.path, "models")
        self.extrinsics_dir = Path(extrinsics_dir) if extrinsics_dir else _find_dir(self.path,
                                                                                     "extrinsics")
        self._models: dict[str, CameraModel] = {}
        self._timestamps: dict[str, np.ndarray] = {}

    def __repr__(self) -> str:
        return f"RobotCarRun({str(self.path)!r})"

    @property
    def cameras(self) -> list[str]:
        return [c for c in ("mono_left", "mono_right", "mono_rear")
                if (self.path / f"{c}.timestamps").exists()]

    @cached_property
    def ins(self) -> InsTable:
        return read_ins(self.path / "gps" / "ins.csv")

    @cached_property
    def rig(self) -> Rig:
        if self.extrinsics_dir is None:
            raise MissingFileError("no 'extrinsics/' folder beside the run; pass extrinsics_dir or "
                                   "set MMN_ROBOTCAR_SDK to the RobotCar SDK folder", self.path)
        return Rig.load(self.extrinsics_dir, cameras=self.cameras)

    def timestamps(self, sensor: str) -> np.ndarray:
        if sensor not in self._timestamps:
            name = sensor.replace("/", "_") if sensor.startswith("stereo/") else sensor
            self._timestamps[sensor] = read_timestamps(self.path / f"{name}.timestamps")
        return self._timestamps[sensor].copy()

    def scan_path(self, timestamp: int) -> Path:
        return self.path / self.LIDAR / f"{int(timestamp)}.bin"

    def scan(self, timestamp: int) -> np.ndarray:
        return read_lms_scan(self.scan_path(timestamp))

    def image_path(self, camera: str, timestamp: int) -> Path:
        return self.path / camera / f"{int(timestamp)}.png"

    def camera_model(self, camera: str) -> CameraModel:
        if camera not in self._models:
            if self.models_dir is None:
                raise MissingFileError("no 'models/' folder beside the run; pass models_dir or set "
                                       "MMN_ROBOTCAR_SDK to the RobotCar SDK folder", self.path)
            self._models[camera] = read_camera_model(self.models_dir, CAMERA_MODEL_NAMES[camera])
        return self._models[camera]

    def raw_image(self, camera: str, timestamp: int) -> np.ndarray:
        return read_raw_image(self.image_path(camera, timestamp))

    def image(self, camera: str, timestamp: int, undistort: bool = True) -> np.ndarray:
        """The demosaiced (and by default undistorted) RGB uint8 image."""
        rgb = demosaic(self.raw_image(camera, timestamp), BAYER_PATTERNS[camera])
        return self.camera_model(camera).undistort(rgb) if undistort else rgb

    def camera_poses(self, camera: str, timestamps) -> np.ndarray:
        """Camera poses ``T_world_camera`` (N, 4, 4) at ``timestamps`` from the interpolated INS."""
        return self.ins.poses_at(timestamps) @ self.rig.T_ins_camera(camera)

    def laser_poses(self, timestamps) -> np.ndarray:
        """Laser poses ``T_world_laser`` (N, 4, 4) at ``timestamps``."""
        return self.ins.poses_at(timestamps) @ self.rig.G_ins_laser
