"""The light of a traversal: sun, sky and ambient from its conditions, and the sky's radiance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .conditions import Conditions


# Small fixed-size products are written out: BLAS threads in big (N, 3) @ (3, 3) products fight with
# open3d's threads and the worker processes for the two cores.
def _dot(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 3) . (3,) -> (N,)."""
    return a[:, 0] * v[0] + a[:, 1] * v[1] + a[:, 2] * v[2]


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
