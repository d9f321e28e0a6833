"""Surface materials and the texture noise the shaders sample.

:data:`MATERIALS` names the materials (``M`` maps a name to its id, the value of a triangle's
``tri_material``); per material a glossiness, a Lidar reflectance and a Lidar dropout probability.
``C`` maps a semantic class name to its id (:mod:`mmn.classes`). The noise part holds two tileable
band-limited noise tables and the lookups every shader uses: :func:`_tex` (a texel of a table),
:func:`_hash01` (a random value per integer cell) and :func:`_fade` (contrast of a pattern seen
with a given pixel footprint).
"""

from __future__ import annotations

import numpy as np

from .. import classes


C = classes.ID          # semantic class name -> id, as triangles are labelled


# ========================================================================================== materials
MATERIALS = ("asphalt", "paving", "kerb", "brick", "stone", "render", "glass", "frame", "door",
             "ledge", "roof", "tiles", "metal", "sign", "bollard", "car_paint", "car_cabin", "tyre",
             "bark", "leaf", "fascia", "lamp", "pipe")
M = {name: i for i, name in enumerate(MATERIALS)}
N_MAT = len(MATERIALS)

# per material: glossiness (sky reflection weight), Lidar reflectance, Lidar dropout probability
_GLOSS = np.zeros(N_MAT, np.float32)
_REFL = np.full(N_MAT, 0.3, np.float32)
_DROP = np.full(N_MAT, 0.02, np.float32)
for _name, _g, _r, _d in [
    ("asphalt", 0.02, 0.12, 0.01), ("paving", 0.01, 0.30, 0.01), ("kerb", 0.01, 0.35, 0.01),
    ("brick", 0.0, 0.35, 0.02), ("stone", 0.0, 0.45, 0.02), ("render", 0.0, 0.55, 0.02),
    ("glass", 0.55, 0.05, 0.60), ("frame", 0.08, 0.55, 0.02), ("door", 0.05, 0.30, 0.02),
    ("ledge", 0.0, 0.50, 0.02), ("roof", 0.02, 0.20, 0.03), ("tiles", 0.03, 0.25, 0.03),
    ("metal", 0.12, 0.30, 0.03), ("sign", 0.15, 0.90, 0.01), ("bollard", 0.08, 0.30, 0.02),
    ("car_paint", 0.30, 0.35, 0.05), ("car_cabin", 0.45, 0.12, 0.45), ("tyre", 0.02, 0.05, 0.10),
    ("bark", 0.0, 0.30, 0.03), ("leaf", 0.05, 0.45, 0.12), ("fascia", 0.06, 0.50, 0.02),
    ("lamp", 0.2, 0.50, 0.05), ("pipe", 0.1, 0.25, 0.03)]:
    _GLOSS[M[_name]], _REFL[M[_name]], _DROP[M[_name]] = _g, _r, _d
MARKING_REFLECTANCE = 0.8   # road paint is retro-reflective
N_PARAMS = 32               # float parameters per texture instance
_CHUNK = 1 << 15            # points per albedo work unit (fits the L2 cache)


# ============================================================================================== noise
def _noise_table(n: int, seed: int, fmin: float, fmax: float, beta: float) -> np.ndarray:
    """A tileable (n, n) band-limited noise texture, zero mean, unit standard deviation."""
    g = np.random.default_rng(seed)
    spec = np.fft.fft2(g.standard_normal((n, n)))
    f = np.hypot(np.fft.fftfreq(n)[:, None] * n, np.fft.fftfreq(n)[None, :] * n)
    amp = np.where((f >= fmin) & (f <= fmax), np.maximum(f, 1e-9) ** (-beta), 0.0)
    out = np.real(np.fft.ifft2(spec * amp))
    out = (out - out.mean()) / out.std()
    return out.astype(np.float32)


_NT = 512                       # texels per side (power of two: indices wrap with a mask)
_NMASK = _NT - 1
_NSHIFT = 9                     # log2(_NT)
_NOFF = np.float32(65536.0)     # keeps scaled coordinates positive, so int() truncation is floor
_SMOOTH = _noise_table(_NT, 7001, 1.0, 48.0, 1.0).ravel()   # blotches: features of 10+ texels
_FINE = _noise_table(_NT, 7002, 40.0, 128.0, 0.0).ravel()   # grain: features of ~4 texels


def _tex(table: np.ndarray, u: np.ndarray, v: np.ndarray, scale: float) -> np.ndarray:
    """Nearest-texel lookup of a tileable noise table (flattened) at (u, v) * scale texels."""
    s = np.float32(scale)
    iu = (u * s + _NOFF).astype(np.int32)
    iv = (v * s + _NOFF).astype(np.int32)
    iv &= _NMASK
    iv <<= _NSHIFT
    iu &= _NMASK
    iu |= iv
    return table.take(iu)


def _hash01(i: np.ndarray, j: np.ndarray, seed) -> np.ndarray:
    """A float32 in [0, 1) per integer cell (i, j): per-brick, per-slab random values."""
    h = (i.astype(np.uint32) * np.uint32(0x8DA6B343)) ^ (j.astype(np.uint32) * np.uint32(0xD8163841))
    h ^= np.asarray(seed).astype(np.uint32)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _fade(period, footprint):
    """Contrast weight of a pattern with this period (m) seen with this pixel footprint (m)."""
    if footprint is None:
        return np.float32(1.0)
    return np.clip(period / np.maximum(footprint, 1e-6) * 0.5 - 0.5, 0.0, 1.0).astype(np.float32)
