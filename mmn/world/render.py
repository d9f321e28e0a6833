"""The camera renderer: ray-cast shading, reflections and the sensor model down to raw Bayer levels."""

from __future__ import annotations

import weakref

import numpy as np

from .camera import _CameraOptics
from .config import CameraConfig
from .lighting import Lighting, sky_radiance
from .raycast import _cast, _occluded, _stage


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
        # and fisheye lenses have no sample there and cast them separately).
        with _stage("ground truth"):
            if cfg.samples_per_pixel == 1 and optics.gt_index is not None:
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
