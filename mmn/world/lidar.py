"""The front SICK LMS-151 push-broom lidar: its beams and the simulated scans."""

from __future__ import annotations

import math

import numpy as np

from .config import LidarConfig
from .raycast import _cast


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
