"""The side cameras' models (RobotCar intrinsics and distortion LUT) and the renderer's ray tables."""

from __future__ import annotations

import numpy as np

from ..robotcar import CameraModel, G_CAMERA_IMAGE
from .config import CameraConfig, SDK_INTRINSICS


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
    """Distorted over undistorted radius (normalised) at the undistorted squared radius ``r2``."""
    if cfg.lens == "equidistant":            # r_d = theta = atan(r_u)
        r = np.sqrt(r2)
        return np.where(r > 0, np.arctan(r) / np.where(r > 0, r, 1.0), 1.0)
    return 1.0 + cfg.distortion_k1 * r2 + cfg.distortion_k2 * r2 * r2


#: The equidistant lens' half field: raw pixels farther off axis lie outside its image circle.
FISHEYE_HALF_FIELD_RAD = np.pi / 2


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
    cast. An equidistant (fisheye) lens casts through the raw pixel centres instead (``_fisheye``).
    """

    def __init__(self, name: str, cfg: CameraConfig):
        self.name, self.cfg = name, cfg
        self.model = camera_model(name, cfg)
        n = cfg.size
        m = self.model
        c, r = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
        rr = (np.hypot((c - m.cx) / m.fx, (r - m.cy) / m.fy)).astype(np.float32)
        self.vignette = (1.0 / (1.0 + 0.12 * rr ** 2) ** 2).astype(np.float32)
        xg, yg = (c.ravel() - m.cx) / m.fx, (r.ravel() - m.cy) / m.fy
        self.gt_rays = _unit(np.stack([np.ones_like(xg), xg, yg], axis=1)).astype(np.float32)
        if cfg.lens == "equidistant":
            self._fisheye(c, r)
            return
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
        self.map_u = (U - u0).reshape(n, n).astype(np.float32)
        self.map_v = (V - v0).reshape(n, n).astype(np.float32)

    def _fisheye(self, c: np.ndarray, r: np.ndarray) -> None:
        """An equidistant lens: no undistorted canvas can cover its raw image (the undistorted radius
        tan(theta) is unbounded), so the rays go through the raw pixel centres themselves and the
        ground truth (at the undistorted pixel centres) is cast separately (``gt_index`` None)."""
        m, n = self.model, self.cfg.size
        self.canvas_shape = (n, n)
        theta_of = {}
        for ox, oy in _SAMPLE_OFFSETS[self.cfg.samples_per_pixel]:
            xd, yd = (c.ravel() + ox - m.cx) / m.fx, (r.ravel() + oy - m.cy) / m.fy
            theta = np.hypot(xd, yd)
            theta_of[(ox, oy)] = (xd, yd, theta)
        # pixels whose every sample lies inside the image circle; the rest stay black
        inside = np.logical_and.reduce([t < FISHEYE_HALF_FIELD_RAD for _, _, t in theta_of.values()])
        self.canvas_index = np.flatnonzero(inside)
        self.canvas_rays = []
        for xd, yd, theta in theta_of.values():
            s = np.where(theta > 0, np.sin(theta) / np.where(theta > 0, theta, 1.0), 1.0)
            ray = np.stack([np.cos(theta), xd * s, yd * s], axis=1)[inside]
            self.canvas_rays.append(ray.astype(np.float32))
        self.gt_index = None
        self.map_u = c.astype(np.float32)
        self.map_v = r.astype(np.float32)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
