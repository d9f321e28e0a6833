"""The vehicle's true trajectory along the city's route, and the INS error added to it."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError
from ..geometry import make_se3, rotation_from_rpy
from ..utils import rng
from .conditions import Conditions
from .config import InsErrorConfig, WorldConfig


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
