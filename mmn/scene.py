"""The procedural city: street geometry, semantic classes and surface appearance.

The synthetic world (``mmn.world``) drives a simulated RobotCar rig through a city built here.
:func:`build_city` lays out a driving route through a street grid (straight streets joined by 90 degree
turns with a smooth arc, one gently curving street in the larger presets), then builds only what lies
near the route: a height field ground with mild slopes and road camber, kerbs, paved sidewalks, terraces
of buildings with recessed windows and doors, ledges, cornices and shop fronts, street furniture, trees
with porous crowns, and parking slots. :meth:`City.scene` adds what changes between traversals (parked
cars and the season's foliage) and returns a :class:`Scene`: one triangle mesh with a semantic class
(:mod:`mmn.classes`), a material and a texture frame per triangle.

Appearance is a pure function of the surface point and its triangle, defined in world coordinates
(:meth:`Scene.albedo`), so every view of a point sees the same texture. It follows geometry the way it
does in real streets: a recessed window is dark glass inside a lighter frame, a ledge a lighter band, a
door a darker recessed panel, a tree crown an irregular mottled blob. Wall textures (brick courses,
stone blocks, render) have moderate contrast so that strong image features mostly sit on geometric
structure, which is what the 2D-3D network must learn. No colour depends on absolute position.

Frames: everything is in a local NED frame (x north, y east, z down, metres); the route starts at the
origin. :meth:`Scene.save` adds a world origin (the ``scene.npz`` ground-truth file).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from . import classes
from .errors import ConfigError, DataFormatError, MissingFileError
from .utils import atomic_path, import_open3d, rng as make_rng


UP = np.array([0.0, 0.0, -1.0])  # NED: up is -z
C = classes.ID


# =========================================================================================== config
@dataclass
class CityConfig:
    """All the knobs of the city; defaults are the ``small`` preset (a route of about 1 km).

    Ranges are ``(low, high)`` tuples sampled per street, building or object.
    """

    route_length_m: float = 1000.0
    street_length_m: tuple = (120.0, 260.0)      # route length per street between two turns
    route_clearance_m: float = 80.0              # min distance between non-adjacent route parts
    curved_street: bool = True                   # one longer, gently curving street
    curve_radius_m: tuple = (180.0, 320.0)
    curve_angle_deg: tuple = (18.0, 35.0)
    kerb_radius_m: tuple = (4.5, 6.5)            # kerb fillet at junctions (turn arc = this + w/2)
    road_width_m: tuple = (7.0, 10.0)
    cross_road_width_m: tuple = (6.5, 8.5)
    sidewalk_width_m: tuple = (2.0, 5.0)
    kerb_height_m: tuple = (0.10, 0.15)
    kerb_width_m: float = 0.25
    lane_offset_m: float = 1.8                   # driving lane centre, left of the centreline (UK)
    max_grade: float = 0.045
    crossfall: float = 0.025                     # road camber at the kerb
    build_radius_m: float = 45.0                 # only build what is this close to the route
    stub_length_m: float = 57.0                  # streets continue this far past junctions
    block_length_m: tuple = (70.0, 160.0)        # spacing of cross streets along a route street
    t_junction_probability: float = 0.3
    ground_cell_m: float = 1.0
    # buildings
    storeys: tuple = (3, 6)
    storey_height_m: tuple = (2.8, 3.6)
    ground_floor_height_m: tuple = (3.2, 4.2)
    lot_width_m: tuple = (7.0, 22.0)
    building_depth_m: tuple = (10.0, 18.0)
    gap_probability: float = 0.07
    gap_width_m: tuple = (2.0, 5.0)
    setback_probability: float = 0.12
    setback_m: tuple = (1.0, 4.0)
    shop_probability: float = 0.35
    pitched_roof_probability: float = 0.35
    # street furniture (per 100 m of sidewalk)
    lamp_spacing_m: tuple = (24.0, 34.0)
    signs_per_100m: float = 1.6
    bollard_groups_per_100m: float = 0.5
    tree_street_fraction: float = 0.6
    tree_spacing_m: tuple = (8.0, 14.0)
    leaf_clusters: tuple = (1800, 2800)          # per tree in full foliage (3 triangles each)
    evergreen_fraction: float = 0.15
    # parked cars
    parking_side_fraction: float = 0.7
    parking_occupancy: float = 0.65

    @classmethod
    def preset(cls, name: str) -> "CityConfig":
        """``tiny`` (about 300 m, CI), ``small`` (about 1 km, the default), ``full`` (about 5 km)."""
        if name == "small":
            return cls()
        if name == "tiny":
            return cls(route_length_m=300.0, street_length_m=(110.0, 180.0), curved_street=False,
                       leaf_clusters=(1400, 2000), block_length_m=(60.0, 120.0))
        if name == "full":
            return cls(route_length_m=5000.0, street_length_m=(140.0, 320.0), leaf_clusters=(1000, 1600))
        raise ConfigError(f"unknown city preset {name!r} (expected 'tiny', 'small' or 'full')")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "CityConfig":
        known = {f.name: f for f in fields(cls)}
        unknown = set(d) - set(known)
        if unknown:
            raise ConfigError(f"unknown city config keys: {sorted(unknown)}")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        return cls(**kw).validated()

    def validated(self) -> "CityConfig":
        """Return self after checking the values are usable (raises :class:`ConfigError`)."""
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                if len(v) != 2 or not (np.isfinite(v).all() and v[0] <= v[1]):
                    raise ConfigError(f"city config {f.name}={v!r}: expected a (low, high) range")
            elif isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"city config {f.name}={v!r} is not finite")
        if self.route_length_m < 50:
            raise ConfigError(f"route_length_m={self.route_length_m} is too short (>= 50 m)")
        if self.street_length_m[0] < 40:
            raise ConfigError("street_length_m must be >= 40 m (turn arcs need room)")
        if self.road_width_m[0] / 2 <= self.lane_offset_m + 1.0:
            raise ConfigError("road_width_m too narrow for the driving lane")
        if not 0 <= self.parking_occupancy <= 1:
            raise ConfigError("parking_occupancy must lie in [0, 1]")
        if self.ground_cell_m <= 0.1 or self.ground_cell_m > 3:
            raise ConfigError("ground_cell_m must lie in (0.1, 3]")
        return self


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


# ================================================================================= mesh construction
class _Instances:
    """Texture instances: a frame (origin + 3 axes) and float parameters, shared by many triangles."""

    def __init__(self):
        self.origin, self.axes, self.params = [], [], []

    def add(self, origin, axes, params) -> int:
        p = np.zeros(N_PARAMS, np.float32)
        params = np.asarray(params, np.float32).ravel()
        p[:len(params)] = params
        self.origin.append(np.asarray(origin, np.float64))
        self.axes.append(np.asarray(axes, np.float32).reshape(3, 3))
        self.params.append(p)
        return len(self.origin) - 1

    def arrays(self):
        if not self.origin:
            return np.zeros((0, 3)), np.zeros((0, 3, 3), np.float32), np.zeros((0, N_PARAMS), np.float32)
        return np.array(self.origin), np.array(self.axes, np.float32), np.array(self.params, np.float32)


class _Mesh:
    """Accumulates triangle soup chunks with per-triangle class, material, instance and variant."""

    def __init__(self):
        self.V, self.T, self.cls, self.mat, self.inst, self.var = [], [], [], [], [], []
        self.nv = 0

    def add(self, V, T, cls, mat, inst, var=0):
        V = np.asarray(V, np.float64).reshape(-1, 3)
        T = np.asarray(T, np.int64).reshape(-1, 3)
        n = len(T)
        if n == 0:
            return
        self.V.append(V)
        self.T.append(T + self.nv)
        self.nv += len(V)
        self.cls.append(np.broadcast_to(np.asarray(cls, np.uint8), (n,)))
        self.mat.append(np.broadcast_to(np.asarray(mat, np.uint8), (n,)))
        self.inst.append(np.broadcast_to(np.asarray(inst, np.int32), (n,)))
        self.var.append(np.broadcast_to(np.asarray(var, np.uint8), (n,)))

    def arrays(self):
        if not self.T:
            return (np.zeros((0, 3)), np.zeros((0, 3), np.int32), *(np.zeros(0, np.uint8),) * 2,
                    np.zeros(0, np.int32), np.zeros(0, np.uint8))
        return (np.concatenate(self.V), np.concatenate(self.T).astype(np.int32),
                np.concatenate(self.cls), np.concatenate(self.mat),
                np.concatenate(self.inst), np.concatenate(self.var))


# box corner k has bit0 = axis0 high, bit1 = axis1 high, bit2 = axis2 high; faces as corner quads
_BOX_FACES = np.array([[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1],
                       [4, 5, 7, 6]])  # -a0, +a0, -a1, +a1, -a2, +a2
_CORNER_BITS = np.array([[(k >> i) & 1 for i in range(3)] for k in range(8)], bool)


def _quads_to_tris(Q):
    """(n, 4, 3) quads -> vertices (4n, 3), triangles (2n, 3), owner quad per triangle (2n,)."""
    n = len(Q)
    V = Q.reshape(-1, 3)
    base = (np.arange(n) * 4)[:, None]
    T = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
    return V, T, np.repeat(np.arange(n), 2)


def _boxes(lo, hi, skip=()):
    """Axis-aligned boxes (in some local frame): vertices, triangles, owner box per triangle.

    ``skip``: face numbers to leave out (0..5 = -a0, +a0, -a1, +a1, -a2, +a2), e.g. the back face of
    a moulding that sits on a wall.
    """
    lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
    n = len(lo)
    corners = np.where(_CORNER_BITS[None], hi[:, None, :], lo[:, None, :])  # (n, 8, 3)
    faces = np.array([f for i, f in enumerate(_BOX_FACES) if i not in skip])
    V = corners.reshape(-1, 3)
    base = (np.arange(n) * 8)[:, None, None]
    q = base + faces[None]                                     # (n, F, 4)
    T = np.concatenate([q[..., [0, 1, 2]], q[..., [0, 2, 3]]], axis=-1).reshape(-1, 3)
    return V, T, np.repeat(np.arange(n), 2 * len(faces))


def _tubes(p0, p1, r0, r1, sides, cap_top=True, cap_bottom=False):
    """Polygonal truncated cones from p0 to p1 (world): vertices, triangles, owner per triangle."""
    p0, p1 = np.atleast_2d(p0).astype(float), np.atleast_2d(p1).astype(float)
    n = len(p0)
    r0 = np.broadcast_to(np.asarray(r0, float), (n,))
    r1 = np.broadcast_to(np.asarray(r1, float), (n,))
    ax = p1 - p0
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ref = np.where(np.abs(ax[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(ax, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(ax, e1)
    ang = np.arange(sides) * (2 * np.pi / sides)
    ring = np.cos(ang)[None, :, None] * e1[:, None] + np.sin(ang)[None, :, None] * e2[:, None]
    bottom = p0[:, None] + r0[:, None, None] * ring
    top = p1[:, None] + r1[:, None, None] * ring
    parts = [bottom, top]
    nvt = 2 * sides
    if cap_top:
        parts.append(p1[:, None])
    if cap_bottom:
        parts.append(p0[:, None])
    per = nvt + int(cap_top) + int(cap_bottom)
    V = np.concatenate(parts, axis=1).reshape(-1, 3)
    k = np.arange(sides)
    kn = (k + 1) % sides
    tri = [np.stack([k, kn, sides + kn], 1), np.stack([k, sides + kn, sides + k], 1)]
    if cap_top:
        tri.append(np.stack([sides + k, sides + kn, np.full(sides, nvt)], 1))
    if cap_bottom:
        tri.append(np.stack([kn, k, np.full(sides, nvt + int(cap_top))], 1))
    tri = np.concatenate(tri)
    T = (np.arange(n)[:, None, None] * per + tri[None]).reshape(-1, 3)
    return V, T, np.repeat(np.arange(n), len(tri))


def _frame_to_world(local, o, eu, en):
    """Facade-local (u along the face, v up, d out of the face) -> world NED."""
    local = np.asarray(local, float).reshape(-1, 3)
    return o + local[:, :1] * eu + local[:, 2:3] * en + local[:, 1:2] * UP


# ============================================================================================ streets
class Street:
    """A street: a dense centreline polyline with a road width and a sidewalk on each side."""

    def __init__(self, points, width, sidewalk_left, sidewalk_right, kind):
        points = np.asarray(points, float)
        simple = _collapse_collinear(points)
        # few segments (straight streets): project onto all of them; dense curves: use a KD-tree
        self.points = simple if len(simple) <= 17 else points
        self.width = float(width)
        self.hw = self.width / 2
        self.sidewalk = {1: float(sidewalk_left), -1: float(sidewalk_right)}
        self.kind = kind                                  # "route" or "cross"
        d = np.diff(self.points, axis=0)
        self.seg_len = np.linalg.norm(d, axis=1)
        self.tangent = d / self.seg_len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.s[-1])
        self.tree = cKDTree(self.points)
        self.bbox = np.concatenate([self.points.min(0), self.points.max(0)])
        self.piece_offset = 0                             # first texture instance of this street
        self.trees = False

    def near_mask(self, q, margin):
        b = self.bbox
        return ((q[:, 0] > b[0] - margin) & (q[:, 0] < b[2] + margin)
                & (q[:, 1] > b[1] - margin) & (q[:, 1] < b[3] + margin))

    def project(self, q):
        """Distance to the centreline, signed lateral offset t (left > 0) and arc length s."""
        q = np.atleast_2d(q)
        nseg = len(self.seg_len)
        if nseg <= 16:
            cand = np.broadcast_to(np.arange(nseg), (len(q), nseg))
        else:
            _, idx = self.tree.query(q, k=2)
            cand = np.clip(np.concatenate([idx - 1, idx], axis=1), 0, nseg - 1)   # (n, 4) segments
        a = self.points[cand]                       # (n, 4, 2)
        tg = self.tangent[cand]
        w = q[:, None, :] - a
        along = np.clip((w * tg).sum(-1), 0.0, self.seg_len[cand])
        perp = w - along[..., None] * tg
        dist = np.hypot(perp[..., 0], perp[..., 1])
        best = np.argmin(dist, axis=1)
        r = np.arange(len(q))
        j = cand[r, best]
        wb = w[r, best]
        tb = tg[r, best]
        t = wb[:, 0] * tb[:, 1] - wb[:, 1] * tb[:, 0]   # left normal of (fx, fy) is (fy, -fx)
        sign = np.where(t >= 0, 1.0, -1.0)
        return dist[r, best], sign * dist[r, best], self.s[j] + along[r, best]

    def at(self, s):
        """Points (n, 2), unit tangents (n, 2) and left normals (n, 2) at arc lengths s."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        j = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.seg_len) - 1)
        tg = self.tangent[j]
        p = self.points[j] + (s - self.s[j])[:, None] * tg
        return p, tg, np.stack([tg[:, 1], -tg[:, 0]], 1)


def _fwd(psi):
    return np.array([math.cos(psi), math.sin(psi)])


def _right(psi):
    return np.array([-math.sin(psi), math.cos(psi)])


def _sample_straight(p0, psi, length, step):
    n = max(int(math.ceil(length / step)), 1)
    s = np.linspace(0.0, length, n + 1)
    return p0 + s[:, None] * _fwd(psi)[None], psi + 0 * s


def _sample_arc(p0, psi0, radius, angle, step):
    """Arc turning by ``angle`` (rad, > 0 = right turn, clockwise seen from above)."""
    length = abs(angle) * radius
    n = max(int(math.ceil(length / step)), 2)
    s = np.linspace(0.0, length, n + 1)
    k = math.copysign(1.0 / radius, angle)
    psi = psi0 + k * s
    c = p0 + _right(psi0) / k
    pts = c[None] - np.stack([-np.sin(psi), np.cos(psi)], 1) / k
    return pts, psi


# ============================================================================================== city
class City:
    """The static city around one route; :meth:`scene` adds a traversal's cars and foliage.

    Attributes: ``config``, ``seed``, ``route_xy`` (M, 2) dense centreline (north, east) in driving
    order, ``route_s`` (M,) arc length, ``route_heading`` (M,) yaw (rad, NED), ``drive_side`` ("left"),
    ``lane_offset_m``, ``streets`` (list of :class:`Street`), ``stats`` (counts and build timings).
    """

    drive_side = "left"

    def __init__(self, config: CityConfig, seed: int):
        t0 = time.perf_counter()
        self.config = config.validated()
        self.seed = int(seed)
        self.lane_offset_m = float(config.lane_offset_m)
        self.stats: dict = {}
        g = make_rng(seed, "city", "layout")
        self.kerb_height = float(g.uniform(*config.kerb_height_m))
        self.kerb_radius = float(g.uniform(*config.kerb_radius_m))
        self._plan_route()
        self._plan_terrain()
        t1 = time.perf_counter()
        self._inst = _Instances()
        self._mesh = _Mesh()
        self._make_road_pieces()
        self._occ = _Raster(self._bbox(), 0.5)
        self._place_buildings()
        t2 = time.perf_counter()
        self._build_ground()
        t3 = time.perf_counter()
        self._place_furniture_and_trees()
        self._plan_parking()
        t4 = time.perf_counter()
        V, T, cls_, mat, inst, var = self._mesh.arrays()
        self._static = dict(vertices=V, triangles=T, tri_class=cls_, tri_material=mat,
                            tri_instance=inst, tri_variant=var)
        self._static_instances = self._inst.arrays()
        # derived per-triangle data of the static part, computed once for all traversals
        self._static["tri_normal"] = _normals(V, T)
        self._static["uvmode"] = _uv_modes(self._static["tri_normal"], self._static_instances[1][inst])
        Vl = self._leaf["V"]
        fan = np.array([[0, 1, 2], [0, 3, 4], [0, 5, 6]])
        self._leaf["normal"] = _normals(Vl.reshape(-1, 3), (np.arange(len(Vl))[:, None, None] * 7
                                                          + fan[None]).reshape(-1, 3)).reshape(-1, 3, 3)
        del self._mesh
        self.stats.update(static_triangles=len(T), time_route_s=t1 - t0, time_buildings_s=t2 - t1,
                          time_ground_s=t3 - t2, time_objects_s=t4 - t3,
                          time_build_s=time.perf_counter() - t0)

    # ------------------------------------------------------------------------------------ route
    def _plan_route(self):
        cfg = self.config
        step = 0.25
        for attempt in range(200):
            g = make_rng(self.seed, "city", "route", attempt)
            ok = self._try_route(g, step)
            if ok:
                break
        else:  # pragma: no cover - the search always succeeds for sane configs
            raise ConfigError("could not lay out a non-overlapping route; lower route_clearance_m")
        self.route_xy = ok["xy"]
        self.route_heading = ok["psi"]
        self.route_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.route_xy, axis=0),
                                                                      axis=1))])
        self._route_tree = cKDTree(self.route_xy)
        self._lane_xy = self.route_xy + self.lane_offset_m * np.stack(
            [np.sin(self.route_heading), -np.cos(self.route_heading)], 1)
        self._lane_tree = cKDTree(self._lane_xy)
        self.junctions = ok["junctions"]
        self.streets = self._make_streets(ok, make_rng(self.seed, "city", "streets"))
        self.stats.update(route_length_m=float(self.route_s[-1]), streets=len(self.streets),
                          turns=sum(1 for j in self.junctions if j["radius"] > 0))

    def _try_route(self, g, step):
        """One random attempt at a route: streets joined by 90 degree turns, no self-overlap.

        Returns None when the attempt runs into itself (the caller retries with another stream).
        """
        cfg = self.config
        total = float(cfg.route_length_m)
        psi = float(g.uniform(0, 2 * np.pi))
        pos = np.zeros(2)
        pts, psis = [], []
        streets, junctions = [], []
        n_pts, done, k = 0, 0.0, 0
        want_curve = cfg.curved_street
        w = float(g.uniform(*cfg.road_width_m))
        min_tail = 12.0 * np.pi / 2 + 45.0        # a turn plus a short street

        def append(P, S):
            nonlocal n_pts
            if pts:
                P, S = P[1:], S[1:]
            pts.append(P), psis.append(S)
            n_pts += len(P)

        while True:
            length = float(g.uniform(*cfg.street_length_m))
            curve = None
            if want_curve and k > 0:
                want_curve = False
                length = max(length, 230.0)
                curve = (math.radians(g.uniform(*cfg.curve_angle_deg)) * float(g.choice([-1, 1])),
                         float(g.uniform(*cfg.curve_radius_m)))
            last = total - done - length < min_tail
            if last:
                length = total - done
            if curve is None:
                P, S = _sample_straight(pos, psi, length, step)
            else:
                ang, rad = curve
                arc_len = min(abs(ang) * rad, max(length - 60.0, 10.0))
                ang = math.copysign(arc_len / rad, ang)
                a = (length - arc_len) / 2
                P1, S1 = _sample_straight(pos, psi, a, step)
                P2, S2 = _sample_arc(P1[-1], psi, rad, ang, step)
                P3, S3 = _sample_straight(P2[-1], psi + ang, length - a - arc_len, step)
                P = np.concatenate([P1, P2[1:], P3[1:]])
                S = np.concatenate([S1, S2[1:], S3[1:]])
            if pts and not self._clear(P, pts, cfg.route_clearance_m, 60.0):
                return None
            a_idx = max(n_pts - 1, 0)
            append(P, S)
            streets.append(dict(a=a_idx, b=n_pts, width=w, curve=curve is not None))
            done += length
            psi, pos = float(S[-1]), P[-1]
            if last:
                break
            w_next = float(g.uniform(*cfg.road_width_m))
            radius = float(np.clip(self.kerb_radius + max(w, w_next) / 2, 8.0, 12.0))
            turn = float(g.choice([-1.0, 1.0]))
            for _ in range(2):
                Pa, Sa = _sample_arc(pos, psi, radius, turn * np.pi / 2, step)
                if self._clear(Pa, pts, cfg.route_clearance_m, 60.0):
                    break
                turn = -turn
            else:
                return None
            junctions.append(dict(xy=pos + radius * _fwd(psi), radius=radius, turn=turn,
                                  street_in=k, street_out=k + 1))
            append(Pa, Sa)
            done += radius * np.pi / 2
            psi, pos = float(Sa[-1]), Pa[-1]
            w = w_next
            k += 1
        xy = np.concatenate(pts)
        return dict(xy=xy, psi=np.concatenate(psis), streets=streets, junctions=junctions)

    @staticmethod
    def _clear(P, previous, clearance, skip_recent):
        prev = np.concatenate(previous)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(prev, axis=0), axis=1))])
        old = prev[s < s[-1] - skip_recent - clearance]
        if len(old) == 0:
            return True
        d, _ = cKDTree(old).query(P, k=1)
        return bool(d.min() >= clearance)

    def _make_streets(self, plan, g):
        """Route streets extended past the junctions, plus cross streets along them."""
        cfg = self.config
        stub = cfg.stub_length_m
        xy, psi = self.route_xy, self.route_heading
        juncs = plan["junctions"]
        # per turn: a crossing (both streets continue) or a T (one of them stops at the junction)
        shape = [int(g.choice(3, p=[1 - cfg.t_junction_probability, cfg.t_junction_probability / 2,
                                    cfg.t_junction_probability / 2])) for _ in juncs]
        rs_list = plan["streets"]
        streets, route_streets = [], []
        for k, rs in enumerate(rs_list):
            a, b = rs["a"], rs["b"]
            P = xy[a:b]
            back = fwd = stub
            # at a T the street stops inside the crossing road: its round end reaches 60 % of the
            # way to the far kerb, so the kerb line there stays straight
            hw = rs["width"] / 2
            if k > 0:
                j = juncs[k - 1]
                t_end = 0.6 * rs_list[k - 1]["width"] / 2 - hw
                back = j["radius"] + (t_end if shape[k - 1] == 2 else stub)
            if k < len(juncs):
                j = juncs[k]
                t_end = 0.6 * rs_list[k + 1]["width"] / 2 - hw
                fwd = j["radius"] + (t_end if shape[k] == 1 else stub)
            pb, _ = _sample_straight(P[0], psi[a] + np.pi, back, 1.0)
            pf, _ = _sample_straight(P[-1], psi[b - 1], fwd, 1.0)
            mid = P[::4]
            poly = _dedupe(np.concatenate([pb[::-1][:-1], mid, P[-1:], pf[1:]]), 0.05)
            sw = g.uniform(*cfg.sidewalk_width_m, size=2)
            st = Street(poly, rs["width"], sw[0], sw[1], "route")
            st.route_index = k
            st.trees = bool(g.random() < cfg.tree_street_fraction)
            streets.append(st)
            route_streets.append((st, a, b))
        # kerb fillets at the turns: street k (axis A) meets street k + 1 (axis B) at 90 degrees
        corners = []
        for k, j in enumerate(juncs):
            eA = _fwd(psi[rs_list[k]["b"] - 1])
            eB = _fwd(psi[rs_list[k + 1]["a"]])
            arms_a = (-1, 1) if shape[k] != 1 else (-1,)
            arms_b = (-1, 1) if shape[k] != 2 else (1,)
            corners += [(j["xy"], eA, eB, rs_list[k]["width"] / 2, rs_list[k + 1]["width"] / 2, sa, sb)
                        for sa in arms_a for sb in arms_b]
        # cross streets at block spacing along the straight parts of route streets
        for st, a, b in route_streets:
            s_route = self.route_s[a:b]
            s_lo, s_hi = s_route[0] + 40.0, s_route[-1] - 40.0
            pos = s_lo + g.uniform(0.0, 0.7) * cfg.block_length_m[0]
            while pos < s_hi:
                i = min(a + int(np.searchsorted(s_route, pos)), b - 1)
                lo_i, hi_i = max(i - 100, a), min(i + 100, b - 1)
                straight = abs(psi[lo_i] - psi[hi_i]) < 1e-6
                if straight:
                    c, h = xy[i], psi[i]
                    w = float(g.uniform(*cfg.cross_road_width_m))
                    ends, arms_b = [], []
                    for side in (1.0, -1.0):
                        drop = g.random() < cfg.t_junction_probability / 2
                        direction = _right(h) * side
                        L = self._arm_length(c, direction, stub)
                        arm = L > 20 and not drop
                        ends.append(c + direction * (L if arm else 0.6 * st.hw - w / 2))
                        if arm:
                            arms_b.append(side)
                    n = int(np.linalg.norm(ends[1] - ends[0]))
                    if n > 25 and arms_b:
                        corners += [(c, _fwd(h), _right(h), st.hw, w / 2, sa, sb)
                                    for sa in (-1, 1) for sb in arms_b]
                        poly = np.linspace(ends[0], ends[1], max(n, 2) + 1)
                        sw = g.uniform(*cfg.sidewalk_width_m, size=2)
                        cs = Street(poly, w, sw[0], sw[1], "cross")
                        cs.route_index = -1
                        cs.trees = bool(g.random() < cfg.tree_street_fraction * 0.6)
                        streets.append(cs)
                        self.junctions.append(dict(xy=c, radius=0.0, turn=0.0, street_in=-1,
                                                   street_out=-1))
                pos += g.uniform(*cfg.block_length_m)
        self._index_streets(streets, corners)
        return streets

    def _index_streets(self, streets, corners):
        """Spatial indexes for :meth:`fields`: which streets may be near a 32 m cell, and the
        junctions (centre, axes, half widths, which of the four corners have a kerb fillet)."""
        self._cell = 32.0
        cell_map: dict = {}
        for i, st in enumerate(streets):
            lo = np.floor((st.bbox[:2] - 26.0) / self._cell).astype(int)
            hi = np.floor((st.bbox[2:] + 26.0) / self._cell).astype(int)
            for ci in range(lo[0], hi[0] + 1):
                for cj in range(lo[1], hi[1] + 1):
                    cell_map.setdefault((ci, cj), []).append(i)
        self._cell_map = cell_map
        junctions: dict = {}
        for J, eA, eB, hwA, hwB, sa, sb in corners:
            key = (round(float(J[0]), 6), round(float(J[1]), 6))
            j = junctions.setdefault(key, dict(J=J, eA=eA, eB=eB, hwA=hwA, hwB=hwB,
                                               present=np.zeros((2, 2), bool)))
            j["present"][int(sa + 1) // 2, int(sb + 1) // 2] = True
        js = list(junctions.values())
        self._jn = dict(J=np.array([j["J"] for j in js]).reshape(-1, 2),
                        eA=np.array([j["eA"] for j in js]).reshape(-1, 2),
                        eB=np.array([j["eB"] for j in js]).reshape(-1, 2),
                        hwA=np.array([j["hwA"] for j in js]), hwB=np.array([j["hwB"] for j in js]),
                        present=np.array([j["present"] for j in js]).reshape(-1, 2, 2))
        self._jn_tree = cKDTree(self._jn["J"]) if js else None

    def _arm_length(self, c, direction, stub):
        """How far a cross street can run from c before it comes near another part of the route."""
        s = np.arange(0.0, stub + 1.0, 1.0)
        pts = c[None] + s[:, None] * direction[None]
        d_route, idx = self._route_tree.query(pts)
        # distance along the route from the crossing point: ignore the part of the route at c
        s_c = self.route_s[self._route_tree.query(c)[1]]
        far = np.abs(self.route_s[idx] - s_c) > 60.0
        bad = far & (d_route < 30.0)
        if bad.any():
            return float(max(s[np.argmax(bad)] - 10.0, 0.0))
        return float(stub)

    # ---------------------------------------------------------------------------------- terrain
    def _plan_terrain(self):
        g = make_rng(self.seed, "city", "terrain")
        cfg = self.config
        n = 3
        self._terr_dir = np.array([_fwd(a) for a in g.uniform(0, 2 * np.pi, n)])
        self._terr_lam = g.uniform(180.0, 480.0, n)
        share = g.uniform(0.6, 1.0, n)
        share = share / share.sum() * cfg.max_grade * 0.95
        self._terr_amp = share * self._terr_lam / (2 * np.pi)   # grade of A sin(2 pi x / lam)
        self._terr_phase = g.uniform(0, 2 * np.pi, n)

    def _terrain_up(self, xy):
        xy = np.atleast_2d(xy)
        arg = (xy @ self._terr_dir.T) * (2 * np.pi / self._terr_lam) + self._terr_phase
        h = (np.sin(arg) * self._terr_amp).sum(1)
        h0 = (np.sin(self._terr_phase) * self._terr_amp).sum()
        return h - h0          # zero at the route start

    # ----------------------------------------------------------------------------------- fields
    def fields(self, xy):
        """Street fields at points (N, 2): a dict of arrays.

        ``road`` signed distance to the road area (< 0 on the road, kerb at 0, filleted corners),
        ``frontage`` signed distance to the building line (< 0 on roads and sidewalks),
        ``street`` index of the nearest street, ``s`` and ``t`` (arc length, signed lateral offset
        with left > 0) along it and ``hw`` its half width.
        """
        xy = np.atleast_2d(np.asarray(xy, float))
        n = len(xy)
        b1 = np.full(n, np.inf)
        front = np.full(n, np.inf)
        near = np.full(n, -1, np.int32)
        s_n = np.zeros(n)
        t_n = np.zeros(n)
        hw_n = np.full(n, 4.0)
        cij = np.floor(xy / self._cell).astype(np.int64)
        keys = np.unique((cij[:, 0] << 32) + (cij[:, 1] & 0xFFFFFFFF))
        cand = sorted({i for k in keys.tolist()
                       for i in self._cell_map.get((k >> 32, ((k & 0xFFFFFFFF) ^ 0x80000000) - 0x80000000), ())})
        for i in cand:
            st = self.streets[i]
            idx = np.flatnonzero(st.near_mask(xy, 25.0))
            if len(idx) == 0:
                continue
            d, t, s = st.project(xy[idx])
            e = d - st.hw
            f = e - np.where(t >= 0, st.sidewalk[1], st.sidewalk[-1])
            front[idx] = np.minimum(front[idx], f)
            c1 = b1[idx]
            better = e < c1
            b1[idx] = np.where(better, e, c1)
            j = idx[better]
            near[j], s_n[j], t_n[j], hw_n[j] = i, s[better], t[better], st.hw
        road = b1
        # kerb fillets in the concave corners of junctions (junctions are >= 40 m apart: each
        # point is near at most a couple of them)
        r = self.kerb_radius
        if self._jn_tree is not None:
            jn = self._jn
            reach = r + max(jn["hwA"].max(), jn["hwB"].max())
            dist, jj = self._jn_tree.query(xy, k=min(2, len(jn["J"])), distance_upper_bound=reach * 1.5)
            dist, jj = dist.reshape(n, -1), jj.reshape(n, -1)
            for kk in range(jj.shape[1]):
                idx = np.flatnonzero(np.isfinite(dist[:, kk]))
                if len(idx) == 0:
                    continue
                j = jj[idx, kk]
                rel = xy[idx] - jn["J"][j]
                xa = (rel * jn["eA"][j]).sum(1)
                yb = (rel * jn["eB"][j]).sum(1)
                x = np.abs(xa) - jn["hwB"][j]
                y = np.abs(yb) - jn["hwA"][j]
                ok = jn["present"][j, (xa >= 0).astype(int), (yb >= 0).astype(int)]
                ok &= (x >= 0) & (x <= r) & (y >= 0) & (y <= r)
                if ok.any():
                    fil = r - np.hypot(r - x[ok], r - y[ok])
                    road[idx[ok]] = np.minimum(road[idx[ok]], fil)
        front = np.minimum(front, road - 1.0)   # keep buildings off the filleted corners
        return dict(road=road, frontage=front, street=near, s=s_n, t=t_n, hw=hw_n)

    def _height_up(self, xy, f=None, on_road=None):
        f = self.fields(xy) if f is None else f
        T = self._terrain_up(xy)
        road = f["road"] < 0 if on_road is None else on_road
        return T + np.where(road, self._camber(f["road"], f["hw"]), self.kerb_height)

    def ground_down(self, xy: np.ndarray) -> np.ndarray:
        """Ground surface height (NED down, m) at points (N, 2): the road surface on the road, the
        sidewalk (kerb top) level elsewhere. Buildings and objects are not part of it."""
        xy = np.asarray(xy, float)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ConfigError(f"ground_down expects (N, 2) points, got shape {xy.shape}")
        return -self._height_up(xy)

    def lane_xy(self) -> np.ndarray:
        """(M, 2) centre of the driving lane, aligned with ``route_xy``."""
        return self._lane_xy.copy()

    def _bbox(self):
        m = self.config.stub_length_m + self.config.build_radius_m + 30
        lo = np.min([st.bbox[:2] for st in self.streets], axis=0)
        hi = np.max([st.bbox[2:] for st in self.streets], axis=0)
        lo = np.minimum(lo, self.route_xy.min(0)) - m * 0.5
        hi = np.maximum(hi, self.route_xy.max(0)) + m * 0.5
        return lo, hi

    def _near_route(self, xy, radius):
        d, _ = self._route_tree.query(np.atleast_2d(xy), k=1, distance_upper_bound=radius + 1)
        return d <= radius

    # ------------------------------------------------------------------------------ road pieces
    def _make_road_pieces(self):
        """Texture instances of roads, kerbs and sidewalks: 4 m pieces of each street (frames for
        lane markings, slab joints and kerb blocks)."""
        g = make_rng(self.seed, "city", "road_pieces")
        self._piece_len = 4.0
        for i, st in enumerate(self.streets):
            st.piece_offset = len(self._inst.origin)
            n = int(math.ceil(st.length / self._piece_len))
            s0 = np.arange(n) * self._piece_len
            p0, _, _ = st.at(s0)
            p1, _, _ = st.at(np.minimum(s0 + self._piece_len, st.length))
            mid, _, _ = st.at(s0 + self._piece_len / 2)
            chord = p1 - p0
            chord /= np.maximum(np.linalg.norm(chord, axis=1, keepdims=True), 1e-9)
            # markings stop where another street's corridor (and kerb fillet) begins
            junction = np.zeros(n, bool)
            for j, other in enumerate(self.streets):
                if j == i:
                    continue
                m = other.near_mask(mid, other.hw + self.kerb_radius + 3)
                if m.any():
                    d, _, _ = other.project(mid[m])
                    junction[np.flatnonzero(m)[d < other.hw + self.kerb_radius + 1.0]] = True
            centre = st.width >= 6.0 and g.random() < 0.9
            edge = g.random() < 0.75
            dash, gap = (3.0, 6.0) if g.random() < 0.6 else (2.0, 4.0)
            phase = g.uniform(0, dash + gap)
            slab = g.choice([0.45, 0.6, 0.75, 0.9])
            slab_b = slab if g.random() < 0.5 else slab * 0.75
            kerb_block = g.choice([0.9, 1.0, 1.2])
            tone = g.uniform(0.85, 1.15)
            pave = np.array([0.30, 0.28, 0.25]) * g.uniform(0.75, 1.25) * g.uniform(0.9, 1.1, 3)
            seed = g.integers(0, 2 ** 20)
            for k in range(n):
                on = not junction[k]
                ax = np.array([[chord[k, 0], chord[k, 1], 0.0], [chord[k, 1], -chord[k, 0], 0.0], UP])
                self._inst.add([p0[k, 0], p0[k, 1], 0.0], ax,
                               [s0[k], st.hw, float(on and centre), dash, dash + gap, phase, slab,
                                slab_b, kerb_block, tone, pave[0], pave[1], pave[2], seed,
                                float(on and edge)])

    # -------------------------------------------------------------------------------- buildings
    def _place_buildings(self):
        cfg = self.config
        g = make_rng(self.seed, "city", "buildings")
        n_buildings = 0
        self._facades = []
        for si, st in enumerate(self.streets):
            for side in (1, -1):
                s = 0.0
                while s < st.length - 4.0:
                    if g.random() < cfg.gap_probability:
                        s += g.uniform(*cfg.gap_width_m)
                        continue
                    width = float(g.uniform(*cfg.lot_width_m))
                    depth = float(g.uniform(*cfg.building_depth_m))
                    setback = float(g.uniform(*cfg.setback_m)) if g.random() < cfg.setback_probability \
                        else float(g.uniform(0.0, 0.25))
                    style_seed = int(g.integers(0, 2 ** 31))
                    placed, s_next = self._try_lot(st, side, s, width, depth, setback, style_seed)
                    s = s_next
                    n_buildings += int(placed)
        self.stats["buildings"] = n_buildings

    def _try_lot(self, st, side, s, width, depth, setback, style_seed):
        """Fit a building lot starting near arc length s.

        Returns (placed, next s): the lot may be shortened where it would run onto another street's
        sidewalk or into another building; where it cannot start, s moves to the next free spot.
        """
        cfg = self.config
        off = st.hw + st.sidewalk[side] + setback
        ss = s + np.arange(0.25, width + 0.01, 0.5)
        p, tg, nl = st.at(ss)
        front = p + side * off * nl
        inward = side * nl                   # from the street towards the building's back
        depths = np.array([0.35, 0.5 * depth, depth - 0.35])
        samples = (front[:, None, :] + depths[None, :, None] * inward[:, None, :]).reshape(-1, 2)
        f = self.fields(samples)["frontage"].reshape(len(ss), 3)
        occ = self._occ.test(samples).reshape(len(ss), 3)
        near = self._near_route(front, cfg.build_radius_m)
        ok_full = (f >= -0.15).all(1) & ~occ.any(1) & near
        ok_short = (f[:, :2] >= -0.15).all(1) & ~occ[:, :2].any(1) & near
        for ok, d in ((ok_full, depth), (ok_short, max(0.5 * depth, 6.0))):
            if not ok[0]:
                continue
            run = len(ok) if ok.all() else int(np.argmin(ok))
            if run * 0.5 >= 5.0:
                break
        else:
            anyok = ok_short | ok_full
            first = int(np.argmax(anyok)) if anyok.any() else len(ss)
            return False, s + max(0.5, 0.5 * first)
        s0, s1 = s, s + run * 0.5
        (pa, pb), _, (na, nb) = st.at(np.array([s0, s1]))
        A = pa + side * off * na
        B = pb + side * off * nb
        self._add_building(st, side, A, B, d, style_seed)
        return True, s1

    def _add_building(self, st, side, A, B, depth, style_seed):
        g = np.random.default_rng(style_seed)
        eu2 = (B - A) / np.linalg.norm(B - A)
        en2 = -side * np.array([eu2[1], -eu2[0]])       # outward: towards the street
        W = float(np.linalg.norm(B - A))
        corners = np.array([A, B, B - depth * en2, A - depth * en2])
        self._occ.mark_quad(corners, shrink=0.6)
        ground = self._height_up(corners)
        base = float(max(ground[0], ground[1]))          # ground floor level: the higher front corner
        bottom = float(ground.min()) - base - 0.4          # walls go below the ground everywhere
        style = _building_style(g, self.config, W)
        eu = np.array([eu2[0], eu2[1], 0.0])
        en = np.array([en2[0], en2[1], 0.0])
        o = np.array([A[0], A[1], -base])
        inst = self._inst.add(o, np.stack([eu, en, UP]), style.params)
        # faces: front, right side, back, left side; each (origin, e_u, outward normal, width)
        B3 = o + W * eu
        faces = [(o, eu, en, W, "front"),
                 (B3, -en, eu, depth, "side"),
                 (B3 - depth * en, -eu, -en, W, "back"),
                 (o - depth * en, en, -eu, depth, "side")]
        for fo, fu, fn, fw, kind in faces:
            exposed = kind == "front"
            if kind == "side":
                probe = (fo + fu * fw / 2 + fn * 1.5)[:2]
                exposed = bool(self.fields(probe[None])["frontage"][0] < -0.5)
            _facade(self._mesh, inst, fo, fu, fn, fw, bottom, style, g, kind, exposed,
                    lambda xy: self._height_up(xy) - base)
        # roof
        _roof(self._mesh, inst, o, eu, en, W, depth, style, bottom)

    # ---------------------------------------------------------------------------------- ground
    def _build_ground(self):
        """The ground as one height field: a grid cut exactly along the kerb line (level 0 of the
        road distance field) into road and raised sidewalk, with vertical kerb faces between them
        and a kerb-stone strip on the sidewalk side."""
        cfg = self.config
        h = cfg.ground_cell_m
        lo, hi = self._bbox()
        nx = int(math.ceil((hi[0] - lo[0]) / h)) + 1
        ny = int(math.ceil((hi[1] - lo[1]) / h)) + 1
        # distance to the route on the grid (EDT of the rasterised route)
        mask = np.ones((nx, ny), bool)
        ij = np.round((self.route_xy - lo) / h).astype(int)
        mask[ij[:, 0], ij[:, 1]] = False
        dist = distance_transform_edt(mask) * h
        keep_v = dist <= cfg.build_radius_m + 8.0
        cell = keep_v[:-1, :-1] & keep_v[1:, :-1] & keep_v[:-1, 1:] & keep_v[1:, 1:]
        ci, cj = np.nonzero(cell)
        # drop cells hidden under buildings
        c00 = lo + np.stack([ci, cj], 1) * h
        hidden = np.ones(len(ci), bool)
        for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
            hidden &= self._occ.test(c00 + np.array([di, dj]) * h)
        ci, cj = ci[~hidden], cj[~hidden]
        used = np.zeros((nx, ny), bool)
        for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
            used[ci + di, cj + dj] = True
        ui, uj = np.nonzero(used)
        vid = np.full((nx, ny), -1, np.int64)
        vid[ui, uj] = np.arange(len(ui))
        P = lo + np.stack([ui, uj], 1) * h
        f = self.fields(P)
        road = np.minimum(f["road"], 1e3)
        attrs = np.c_[P, road, f["hw"]]                    # x, y, road distance, half width
        v00, v10 = vid[ci, cj], vid[ci + 1, cj]
        v01, v11 = vid[ci, cj + 1], vid[ci + 1, cj + 1]
        tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
        cell_piece = self._piece_of(lo + (np.stack([ci, cj], 1) + 0.5) * h)
        parent = np.concatenate([np.arange(len(ci))] * 2)
        road_t, side_t, seg, road_p, side_p, seg_p = _split_by_level(attrs[tris], 2, 0.0, parent)
        kerb_t, walk_t, _, kerb_p, walk_p, _ = _split_by_level(side_t, 2, cfg.kerb_width_m, side_p)
        for tri_a, par, on_road, cls_, mat in ((road_t, road_p, True, C["road"], M["asphalt"]),
                                              (kerb_t, kerb_p, False, C["kerb"], M["kerb"]),
                                              (walk_t, walk_p, False, C["sidewalk"], M["paving"])):
            if len(tri_a) == 0:
                continue
            flat = tri_a.reshape(-1, 4)
            up = self._terrain_up(flat[:, :2])
            if on_road:
                up = up + self._camber(flat[:, 2], flat[:, 3])
            else:
                up = up + self.kerb_height
            V = np.c_[flat[:, :2], -up]
            self._mesh.add(V, np.arange(len(flat)).reshape(-1, 3), cls_, mat, cell_piece[par])
        # vertical kerb faces along the kerb line
        if len(seg):
            a, b = seg[:, 0, :2], seg[:, 1, :2]
            ta, tb = self._terrain_up(a), self._terrain_up(b)
            kh = self.kerb_height
            Q = np.stack([np.c_[a, -ta], np.c_[b, -tb], np.c_[b, -tb - kh], np.c_[a, -ta - kh]], 1)
            V, T, own = _quads_to_tris(Q)
            self._mesh.add(V, T, C["kerb"], M["kerb"], cell_piece[seg_p][own])
        self.stats["ground_cells"] = int(len(ci))

    def _camber(self, road, hw):
        x = np.clip(-road, 0.0, hw)
        return self.config.crossfall * x * (1.0 - x / (2.0 * hw))

    def _piece_of(self, xy):
        f = self.fields(xy)
        st_idx = np.maximum(f["street"], 0)
        offs = np.array([st.piece_offset for st in self.streets])
        npieces = np.array([int(math.ceil(st.length / self._piece_len)) for st in self.streets])
        k = np.clip((f["s"] // self._piece_len).astype(int), 0, npieces[st_idx] - 1)
        return (offs[st_idx] + k).astype(np.int32)

    # ------------------------------------------------------------------- furniture and trees
    def _place_furniture_and_trees(self):
        cfg = self.config
        g = make_rng(self.seed, "city", "furniture")
        self._leaf = dict(V=[], tree=[], persist=[], variant=[])
        n_trees = n_lamps = n_signs = n_bollards = 0
        grid: dict = {}                # 4 m cells -> (x, y, radius) of placed objects (radius <= 2)

        class _Taken:
            def append(self, item):
                grid.setdefault((int(item[0] // 4), int(item[1] // 4)), []).append(item)

            def extend(self, items):
                for it in items:
                    self.append(it)

        taken = _Taken()

        def free(p, r):
            ci, cj = int(p[0] // 4), int(p[1] // 4)
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    for x, y, rr in grid.get((ci + di, cj + dj), ()):
                        if math.hypot(x - p[0], y - p[1]) < rr + r:
                            return False
            return True

        for st in self.streets:
            for side in (1, -1):
                sw = st.sidewalk[side]
                # trees
                if st.trees and sw >= 2.8:
                    s = g.uniform(2, 10)
                    while s < st.length:
                        p, tg, nl = st.at(np.array([s]))
                        pos = p[0] + side * nl[0] * (st.hw + min(1.4, sw / 2))
                        if self._sidewalk_ok(pos, 0.6) and free(pos, 2.0):
                            self._add_tree(pos, side * nl[0], g)
                            taken.append((pos[0], pos[1], 2.0))
                            n_trees += 1
                        s += g.uniform(*cfg.tree_spacing_m)
                # lamp posts near the kerb, arm over the road
                s = g.uniform(0, cfg.lamp_spacing_m[1])
                while s < st.length:
                    p, tg, nl = st.at(np.array([s]))
                    pos = p[0] + side * nl[0] * (st.hw + 0.55)
                    if self._sidewalk_ok(pos, 0.35) and free(pos, 1.0):
                        self._add_lamp(pos, -side * nl[0], g)
                        taken.append((pos[0], pos[1], 1.0))
                        n_lamps += 1
                    s += g.uniform(*cfg.lamp_spacing_m)
                # sign posts
                n = g.poisson(cfg.signs_per_100m * st.length / 100)
                for s in np.sort(g.uniform(0, st.length, n)):
                    p, tg, nl = st.at(np.array([s]))
                    pos = p[0] + side * nl[0] * (st.hw + g.uniform(0.4, 0.8))
                    if self._sidewalk_ok(pos, 0.3) and free(pos, 0.8):
                        self._add_sign(pos, tg[0], -side * nl[0], g)
                        taken.append((pos[0], pos[1], 0.8))
                        n_signs += 1
                # bollard groups
                n = g.poisson(cfg.bollard_groups_per_100m * st.length / 100)
                for s in g.uniform(0, st.length, n):
                    k = int(g.integers(3, 6))
                    spacing = g.uniform(1.3, 2.0)
                    ss = s + np.arange(k) * spacing
                    p, tg, nl = st.at(ss)
                    pos = p + side * nl * (st.hw + 0.35)
                    ok = [self._sidewalk_ok(q, 0.2) and free(q, 0.4) for q in pos]
                    if all(ok):
                        self._add_bollards(pos, g)
                        taken.extend((q[0], q[1], 0.4) for q in pos)
                        n_bollards += k
        for key in ("V", "tree", "persist", "variant"):
            self._leaf[key] = (np.concatenate(self._leaf[key]) if self._leaf[key]
                               else np.zeros((0, 7, 3) if key == "V" else (0,)))
        self.stats.update(trees=n_trees, lamps=n_lamps, signs=n_signs, bollards=n_bollards,
                          leaf_clusters=len(self._leaf["tree"]))

    def _sidewalk_ok(self, pos, clearance):
        f = self.fields(pos[None])
        return bool(f["road"][0] >= clearance and f["frontage"][0] <= -clearance
                    and self._near_route(pos, self.config.build_radius_m)[0])

    def _ground3(self, xy):
        xy = np.atleast_2d(xy)
        return np.c_[xy, -self._height_up(xy)]

    def _add_lamp(self, pos, to_road, g):
        base = self._ground3(pos)[0]
        h = g.uniform(5.0, 8.0)
        r = g.uniform(0.09, 0.15)
        colour = [(0.03, 0.03, 0.035), (0.02, 0.05, 0.03), (0.12, 0.12, 0.12)][g.integers(0, 3)]
        inst = self._inst.add(base, np.stack([np.r_[to_road, 0], np.r_[to_road[1], -to_road[0], 0], UP]),
                              list(colour) + [int(g.integers(0, 2 ** 20))])
        top = base + UP * h
        V, T, _ = _tubes(base[None] - UP * 0.2, top[None], r, r * 0.6, 8)
        self._mesh.add(V, T, C["pole"], M["metal"], inst)
        arm_end = top + np.r_[to_road, 0] * g.uniform(0.8, 1.6) + UP * 0.1
        V, T, _ = _tubes(top[None] - UP * 0.3, arm_end[None], 0.045, 0.035, 6)
        self._mesh.add(V, T, C["pole"], M["metal"], inst)
        lo = np.array([-0.3, -0.13, -0.08])
        hi = np.array([0.3, 0.13, 0.08])
        V, T, _ = _boxes(lo, hi)
        d = np.r_[to_road, 0]
        e = np.r_[to_road[1], -to_road[0], 0]
        V = arm_end + V[:, :1] * d + V[:, 1:2] * e + V[:, 2:3] * UP
        self._mesh.add(V, T, C["pole"], M["lamp"], inst)

    def _add_sign(self, pos, along, to_road, g):
        base = self._ground3(pos)[0]
        h = g.uniform(2.4, 3.2)
        top = base + UP * h
        kind = int(g.integers(0, 4))             # 0 round prohibition, 1 round blue, 2 rect blue, 3 tri
        facing = np.r_[along * g.choice([-1, 1]), 0] if g.random() < 0.5 else np.r_[to_road, 0]
        right = np.cross(UP, facing)
        right /= np.linalg.norm(right)
        size = g.uniform(0.28, 0.4)
        centre = top - UP * size * 0.9 + facing * 0.06
        colours = {0: (0.55, 0.02, 0.02, 0.75, 0.75, 0.72), 1: (0.02, 0.08, 0.40, 0.75, 0.75, 0.75),
                   2: (0.02, 0.09, 0.35, 0.75, 0.75, 0.75), 3: (0.55, 0.02, 0.02, 0.75, 0.75, 0.72)}
        inst_plate = self._inst.add(centre, np.stack([right, UP, facing]),
                                    [kind, size, *colours[kind], int(g.integers(0, 2 ** 20))])
        inst_post = self._inst.add(base, np.stack([right, facing, UP]), [0.35, 0.35, 0.36, 1])
        V, T, _ = _tubes(base[None] - UP * 0.2, top[None], 0.04, 0.04, 6)
        self._mesh.add(V, T, C["pole"], M["metal"], inst_post)
        # the plate: a thin prism, front face material "sign", edge and back "metal"
        if kind in (0, 1):
            ang = np.arange(16) * (2 * np.pi / 16)
            poly = np.stack([np.cos(ang), np.sin(ang)], 1) * size
        elif kind == 2:
            poly = np.array([[-1, -0.75], [1, -0.75], [1, 0.75], [-1, 0.75]]) * size
        else:
            ang = np.pi / 2 + np.arange(3) * 2 * np.pi / 3
            poly = np.stack([np.cos(ang), np.sin(ang)], 1) * size * 1.1
        self._add_plate(centre, right, facing, poly, 0.02, inst_plate, inst_post)

    def _add_plate(self, centre, right, facing, poly, thick, inst, inst_back):
        """A thin prism: the front face painted (material "sign"), edges and back bare metal."""
        up = UP
        n = len(poly)
        front = centre + poly[:, :1] * right + poly[:, 1:2] * up
        back = front - facing * thick
        Vf = np.concatenate([centre[None], front])
        Tf = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], 1)
        self._mesh.add(Vf, Tf, C["sign"], M["sign"], inst)
        Vb = np.concatenate([(centre - facing * thick)[None], back])
        self._mesh.add(Vb, Tf[:, [0, 2, 1]], C["sign"], M["metal"], inst_back)
        k = np.arange(n)
        Q = np.stack([front[k], front[(k + 1) % n], back[(k + 1) % n], back[k]], 1)
        V, T, _ = _quads_to_tris(Q)
        self._mesh.add(V, T, C["sign"], M["metal"], inst_back)

    def _add_bollards(self, pos, g):
        base = self._ground3(pos)
        h = g.uniform(0.85, 1.1)
        r = g.uniform(0.07, 0.11)
        colour = [(0.03, 0.03, 0.03), (0.25, 0.25, 0.25), (0.02, 0.06, 0.03)][g.integers(0, 3)]
        inst = self._inst.add(base[0], np.eye(3), list(colour) + [h, float(g.random() < 0.7)])
        V, T, _ = _tubes(base - UP * 0.1, base + UP * h, r, r * 0.9, 8)
        self._mesh.add(V, T, C["bollard"], M["bollard"], inst)

    def _add_tree(self, pos, outward, g):
        """Trunk and branches (static) and the crown's leaf clusters (filtered by season later)."""
        cfg = self.config
        base = self._ground3(pos)[0]
        f = self.fields(pos[None])
        room = float(-f["frontage"][0])           # distance to the building line
        trunk_h = g.uniform(2.4, 3.6)
        r_crown = g.uniform(1.8, 3.2)
        r_crown = min(r_crown, room + 1.2)
        r_crown = max(r_crown, 1.3)
        rv = r_crown * g.uniform(0.85, 1.25)
        r_trunk = g.uniform(0.11, 0.22)
        evergreen = g.random() < cfg.evergreen_fraction
        bark = np.array([0.10, 0.085, 0.065]) * g.uniform(0.7, 1.3)
        tint = g.uniform(0.8, 1.2, 3) * g.uniform(0.75, 1.25)
        centre = base + UP * (trunk_h + rv * 0.85) + np.r_[-outward * 0.25 * g.random(), 0]
        inst = self._inst.add(base, np.stack([np.r_[outward, 0], np.r_[outward[1], -outward[0], 0], UP]),
                              [*bark, *tint, float(evergreen), int(g.integers(0, 2 ** 20))])
        lean = np.r_[g.normal(0, 0.05, 2), 0]
        top = base + UP * (trunk_h + rv * 0.6) + lean * trunk_h
        V, T, _ = _tubes(base[None] - UP * 0.15, top[None], r_trunk, r_trunk * 0.6, 8)
        self._mesh.add(V, T, C["tree_trunk"], M["bark"], inst)
        # branches from the trunk top into the crown
        nb = int(g.integers(4, 8))
        start = top[None] - UP * g.uniform(0.0, rv * 0.5, nb)[:, None]
        az = g.uniform(0, 2 * np.pi, nb)
        el = g.uniform(0.3, 1.1, nb)
        dirs = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), -np.sin(el)], 1)
        length = g.uniform(0.6, 0.95, nb) * r_crown
        V, T, _ = _tubes(start, start + dirs * length[:, None], r_trunk * 0.35, 0.02, 5, cap_top=False)
        self._mesh.add(V, T, C["tree_trunk"], M["bark"], inst)
        # crown: a lumpy union of ellipsoids; leaf clusters mostly near its surface
        ne = int(g.integers(3, 7))
        ec = centre + g.normal(0, 1, (ne, 3)) * np.array([0.45, 0.45, 0.3]) * r_crown
        er = np.stack([g.uniform(0.5, 0.85, ne) * r_crown] * 2 + [g.uniform(0.45, 0.8, ne) * rv], 1)
        lo = (ec - er).min(0)
        hi = (ec + er).max(0)
        want = int(g.integers(*cfg.leaf_clusters))
        wave_k = g.normal(0, 2.2, (3, 3))
        wave_p = g.uniform(0, 2 * np.pi, 3)
        got = []
        for _ in range(6):
            q = lo + g.random((want * 4, 3)) * (hi - lo)
            rel = (q[:, None, :] - ec[None]) / er[None]
            val = (1.0 - (rel ** 2).sum(-1)).max(1)
            val = val + 0.25 * np.sin(q @ wave_k.T + wave_p).mean(1)
            inside = val > 0
            shell = val < 0.35
            keep = inside & (shell | (g.random(len(q)) < 0.3))
            got.append(q[keep])
            if sum(len(x) for x in got) >= want:
                break
        cen = np.concatenate(got)[:want]
        n = len(cen)
        # a cluster: three small leaves fanning out from its centre in random orientations
        a = g.normal(size=(n, 3))
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b = np.cross(a, g.normal(size=(n, 3)))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        size = g.uniform(0.09, 0.17, (n, 1, 1))
        ang = g.uniform(0, 2 * np.pi, (n, 1)) + np.arange(3)[None] * (2 * np.pi / 3) \
            + g.normal(0, 0.3, (n, 3))
        tip = (np.cos(ang)[..., None] * a[:, None] + np.sin(ang)[..., None] * b[:, None])
        side = np.cross(tip, np.cross(a, b)[:, None])
        tip = tip + g.normal(0, 0.25, (n, 3, 3))           # leaves not quite in one plane
        L = size * g.uniform(0.8, 1.3, (n, 3, 1))
        Vc = np.empty((n, 7, 3))
        Vc[:, 0] = cen
        Vc[:, 1::2] = cen[:, None] + L * (tip + 0.45 * side)
        Vc[:, 2::2] = cen[:, None] + L * (tip - 0.45 * side)
        self._leaf["V"].append(Vc)
        self._leaf["tree"].append(np.full(n, inst, np.int32))
        self._leaf["persist"].append(np.ones(n, np.float32) * 2.0 if evergreen
                                     else g.random(n).astype(np.float32))
        self._leaf["variant"].append(g.integers(0, 256, n).astype(np.uint8))

    # ---------------------------------------------------------------------------------- parking
    def _plan_parking(self):
        """Static parking slots along kerbs where a parked car leaves the driving lane free."""
        cfg = self.config
        g = make_rng(self.seed, "city", "parking")
        slots = []
        for si, st in enumerate(self.streets):
            for side in (1, -1):
                if g.random() >= cfg.parking_side_fraction:
                    continue
                slot_len = g.uniform(5.4, 6.2)
                s = g.uniform(0, slot_len)
                ss = np.arange(s, st.length - 3, slot_len)
                if len(ss) == 0:
                    continue
                p, tg, nl = st.at(ss)
                centre = p + side * nl * (st.hw - 1.2)
                ok = np.ones(len(ss), bool)
                for dl in (-2.4, 0.0, 2.4):
                    for dt in (-1.0, 1.0):
                        q = centre + dl * tg + dt * nl
                        f = self.fields(q)
                        ok &= f["road"] < -0.02
                        ok &= f["street"] == si
                        d_lane, _ = self._lane_tree.query(q)
                        ok &= d_lane > 1.35
                # not in a junction: far from other streets' corridors
                for j, other in enumerate(self.streets):
                    if j == si:
                        continue
                    m = other.near_mask(centre, other.hw + self.kerb_radius + 8)
                    if m.any():
                        d, _, _ = other.project(centre[m])
                        bad = d < other.hw + self.kerb_radius + 4.0
                        ok[np.flatnonzero(m)[bad]] = False
                ok &= self._near_route(centre, cfg.build_radius_m)
                for k in np.flatnonzero(ok):
                    slots.append((centre[k, 0], centre[k, 1], tg[k, 0], tg[k, 1], slot_len))
        self.parking_slots = np.array(slots, float).reshape(-1, 5)
        self.stats["parking_slots"] = len(self.parking_slots)

    # ------------------------------------------------------------------------------ traversals
    def scene(self, traversal_index: int, season: float, traversal_seed: int) -> "Scene":
        """The static city plus one traversal's parked cars and foliage.

        ``season``: 0 = summer (full foliage) ... 1 = winter (bare deciduous trees). The clusters
        present at a later season are a subset of those at an earlier one. ``traversal_seed`` and
        ``traversal_index`` pick which parking slots are taken and by what cars.
        """
        season = float(season)
        if not 0.0 <= season <= 1.0:
            raise ConfigError(f"season must lie in [0, 1], got {season}")
        t0 = time.perf_counter()
        st = self._static
        origin, axes, params = self._static_instances
        # foliage of this season
        keep = self._leaf["persist"] >= _leaf_drop(season)
        nc = int(keep.sum())
        fan = np.array([[0, 1, 2], [0, 3, 4], [0, 5, 6]])
        leaf_V = self._leaf["V"][keep].reshape(-1, 3)
        leaf_T = (np.arange(nc)[:, None, None] * 7 + fan[None]).reshape(-1, 3)
        # parked cars of this traversal
        g = make_rng(self.seed, "traversal", int(traversal_index), int(traversal_seed), "cars")
        extra = _Instances()
        cars = _Mesh()
        n_cars = 0
        for slot in self.parking_slots:
            if g.random() >= self.config.parking_occupancy:
                g.random(8)  # keep the stream aligned whatever happens
                continue
            self._add_car(cars, extra, len(origin), slot, g.random(8))
            n_cars += 1
        cV, cT, c_cls, c_mat, c_inst, c_var = cars.arrays()
        o2, a2, p2 = extra.arrays()
        nv0, nv1 = len(st["vertices"]), len(st["vertices"]) + len(leaf_V)
        c_norm = _normals(cV, cT)
        scene = Scene(
            np.concatenate([st["vertices"], leaf_V, cV]),
            np.concatenate([st["triangles"], leaf_T + nv0, cT + nv1]).astype(np.int32),
            np.concatenate([st["tri_class"], np.full(len(leaf_T), C["tree_crown"], np.uint8), c_cls]),
            np.concatenate([st["tri_material"], np.full(len(leaf_T), M["leaf"], np.uint8), c_mat]),
            np.concatenate([st["tri_instance"], np.repeat(self._leaf["tree"][keep], 3), c_inst]),
            np.concatenate([st["tri_variant"], np.repeat(self._leaf["variant"][keep], 3), c_var]),
            np.concatenate([origin, o2]), np.concatenate([axes, a2]), np.concatenate([params, p2]),
            season=season,
            tri_normal=np.concatenate([st["tri_normal"], self._leaf["normal"][keep].reshape(-1, 3), c_norm]),
            uvmode=np.concatenate([st["uvmode"], np.zeros(len(leaf_T) + len(cT), np.uint8)]))
        scene.info = dict(traversal_index=int(traversal_index), traversal_seed=int(traversal_seed),
                          season=season, parked_cars=n_cars, leaf_clusters=nc,
                          triangles=len(scene), time_s=time.perf_counter() - t0)
        return scene

    def _add_car(self, mesh, extra, base_inst, slot, r):
        cx, cy, tx, ty, slot_len = slot
        model = int(r[0] * len(_CAR_MODELS))
        L, W, belt, roof, cb0, cb1, ct0, ct1, wr = _CAR_MODELS[model]
        flip = -1.0 if r[1] < 0.5 else 1.0
        fwd2 = np.array([tx, ty]) * flip
        yaw_j = (r[2] - 0.5) * math.radians(2.5)
        c, s = math.cos(yaw_j), math.sin(yaw_j)
        fwd2 = np.array([c * fwd2[0] - s * fwd2[1], s * fwd2[0] + c * fwd2[1]])
        left2 = np.array([fwd2[1], -fwd2[0]])
        centre = np.array([cx, cy]) + fwd2 * (r[3] - 0.5) * max(slot_len - L - 0.6, 0.2) \
            + left2 * (r[4] - 0.5) * 0.12
        # sit the car on the ground: a plane through the wheel contact points
        wx = L / 2 - 0.8
        contacts = centre[None] + np.array([[wx, W / 2 - 0.2], [wx, -W / 2 + 0.2], [-wx, W / 2 - 0.2],
                                            [-wx, -W / 2 + 0.2]]) @ np.stack([fwd2, left2])
        zc = self._height_up(contacts, on_road=np.ones(4, bool))
        pitch = ((zc[0] + zc[1]) - (zc[2] + zc[3])) / 2 / (2 * wx)
        roll = ((zc[0] + zc[2]) - (zc[1] + zc[3])) / 2 / (W - 0.4)
        up = np.array([0.0, 0.0, -1.0])
        fwd = np.r_[fwd2, -pitch]
        fwd /= np.linalg.norm(fwd)
        left = np.r_[left2, -roll]
        left = left - (left @ fwd) * fwd
        left /= np.linalg.norm(left)
        up = np.cross(fwd, left)
        o = np.r_[centre, -zc.mean()]
        colour = _car_colour(r[5], r[6])
        inst = base_inst + extra.add(o, np.stack([fwd, left, up]),
                                     [*colour, L, W, belt, roof, cb0, cb1, ct0, ct1, wx, wr, model,
                                      int(r[7] * 2 ** 20)])
        R = np.stack([fwd, left, up], 1)   # local (x fwd, y left, z up) -> world

        def add(Vl, T, mat):
            mesh.add(o + Vl @ R.T, T, C["car"], M[mat], inst)

        # lower body: a convex side profile extruded across the width
        prof = np.array([[-L / 2, 0.28], [L / 2, 0.28], [L / 2, 0.62], [L / 2 - 0.35, belt],
                         [-L / 2 + 0.2, belt + 0.02], [-L / 2, belt - 0.15]])
        V, T = _extrude(prof, -W / 2, W / 2)
        add(V, T, "car_paint")
        # cabin: a tapered frustum
        yb, yt = W / 2 - 0.06, W / 2 - 0.22
        Vc = np.array([[cb0, -yb, belt], [cb1, -yb, belt], [cb0, yb, belt], [cb1, yb, belt],
                       [ct0, -yt, roof], [ct1, -yt, roof], [ct0, yt, roof], [ct1, yt, roof]])
        faces = np.array([[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [4, 5, 7, 6]])
        T = np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])
        add(Vc, T, "car_cabin")
        # wheels: short cylinders across the car, just proud of the body sides
        p0, p1 = [], []
        for x in (wx, -wx):
            for sgn in (1, -1):
                p0.append([x, sgn * (W / 2 - 0.2), wr])
                p1.append([x, sgn * (W / 2 + 0.015), wr])
        V, T, _ = _tubes(np.array(p0), np.array(p1), wr, wr, 10, cap_top=True, cap_bottom=False)
        add(V, T, "tyre")


def _collapse_collinear(P, tol=1e-9):
    """Drop polyline vertices where the direction does not change."""
    P = _dedupe(P)
    if len(P) <= 2:
        return P
    d = np.diff(P, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    turn = np.abs(d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]) > tol
    turn |= (d[:-1] * d[1:]).sum(1) < 0
    return P[np.r_[True, turn, True]]


def _dedupe(P, eps=1e-6):
    keep = np.r_[True, np.linalg.norm(np.diff(P, axis=0), axis=1) > eps]
    return P[keep]


def _extrude(prof, y0, y1):
    """A convex (x, z) profile extruded from y0 to y1 (local car frame): vertices, triangles."""
    n = len(prof)
    A = np.c_[prof[:, 0], np.full(n, y0), prof[:, 1]]
    B = np.c_[prof[:, 0], np.full(n, y1), prof[:, 1]]
    V = np.concatenate([A, B])
    k = np.arange(1, n - 1)
    caps = np.concatenate([np.stack([np.zeros(n - 2, int), k + 1, k], 1),
                           np.stack([np.full(n - 2, n), n + k, n + k + 1], 1)])
    j = np.arange(n)
    jn = (j + 1) % n
    sides = np.concatenate([np.stack([j, jn, n + jn], 1), np.stack([j, n + jn, n + j], 1)])
    return V, np.concatenate([caps, sides])


# L, W, belt, roof, cabin bottom x0, x1, top x0, x1, wheel radius
_CAR_MODELS = [
    (4.05, 1.76, 0.90, 1.46, -1.80, 0.70, -1.65, -0.25, 0.31),   # hatchback
    (4.60, 1.80, 0.86, 1.42, -1.25, 0.95, -0.90, 0.10, 0.32),    # saloon
    (4.75, 1.82, 0.88, 1.48, -2.20, 0.95, -2.10, 0.05, 0.32),    # estate
    (4.45, 1.86, 1.00, 1.70, -2.00, 0.85, -1.90, 0.00, 0.35),    # SUV
]
_CAR_PALETTE = np.array([
    (0.80, 0.80, 0.80), (0.02, 0.02, 0.02), (0.45, 0.46, 0.48), (0.15, 0.15, 0.16),
    (0.02, 0.04, 0.13), (0.42, 0.02, 0.02), (0.05, 0.13, 0.42), (0.04, 0.10, 0.05),
    (0.50, 0.42, 0.30), (0.60, 0.45, 0.02), (0.30, 0.30, 0.33), (0.25, 0.06, 0.03)])
_CAR_WEIGHTS = np.array([18, 16, 18, 12, 8, 7, 6, 3, 3, 1, 6, 2], float)


def _car_colour(r1, r2):
    cdf = np.cumsum(_CAR_WEIGHTS) / _CAR_WEIGHTS.sum()
    k = int(np.searchsorted(cdf, r1))
    return _CAR_PALETTE[min(k, len(_CAR_PALETTE) - 1)] * (0.9 + 0.2 * r2)


def _leaf_drop(season):
    """Clusters with persistence below this are gone: 0 in summer, 0.93 in winter (monotone)."""
    x = np.clip((season - 0.3) / 0.7, 0.0, 1.0)
    return 0.93 * x * x * (3 - 2 * x)


def _split_by_level(ta, col, level, parent):
    """Cut triangles along the level line of one of their linear vertex attributes.

    ``ta`` (T, 3, D): per vertex attributes (x, y first), interpolated linearly at the cuts;
    ``col``: which attribute is cut at ``level``; ``parent`` (T,): carried along per triangle.
    Returns (below, above, segments (S, 2, D), below_parent, above_parent, segment_parent).
    """
    f = ta[..., col] - level
    above = f >= 0
    cnt = above.sum(1)
    m0, m3 = cnt == 0, cnt == 3
    mixed = np.flatnonzero((cnt == 1) | (cnt == 2))
    D = ta.shape[-1]
    if len(mixed) == 0:
        return ta[m0], ta[m3], np.zeros((0, 2, D)), parent[m0], parent[m3], np.zeros(0, int)
    P, F, A = ta[mixed], f[mixed], above[mixed]
    la = cnt[mixed] == 1                                     # the lone vertex is above
    lone = np.where(la, np.argmax(A, 1), np.argmin(A, 1))
    order = (lone[:, None] + np.arange(3)[None]) % 3        # cyclic roll keeps the winding
    r = np.arange(len(mixed))[:, None]
    P, F = P[r, order], F[r, order]
    t1 = (F[:, 0] / (F[:, 0] - F[:, 1]))[:, None]
    t2 = (F[:, 0] / (F[:, 0] - F[:, 2]))[:, None]
    p01 = P[:, 0] + t1 * (P[:, 1] - P[:, 0])
    p02 = P[:, 0] + t2 * (P[:, 2] - P[:, 0])
    p01[:, col] = level
    p02[:, col] = level
    lone_t = np.stack([P[:, 0], p01, p02], 1)
    qa = np.stack([p01, P[:, 1], P[:, 2]], 1)
    qb = np.stack([p01, P[:, 2], p02], 1)
    pm = parent[mixed]
    below = np.concatenate([ta[m0], lone_t[~la], qa[la], qb[la]])
    above_ = np.concatenate([ta[m3], lone_t[la], qa[~la], qb[~la]])
    bp = np.concatenate([parent[m0], pm[~la], pm[la], pm[la]])
    ap = np.concatenate([parent[m3], pm[la], pm[~la], pm[~la]])
    return below, above_, np.stack([p01, p02], 1), bp, ap, pm


class _Raster:
    """A boolean occupancy raster (building footprints)."""

    def __init__(self, bbox, res):
        lo, hi = bbox
        self.lo, self.res = np.asarray(lo, float), float(res)
        self.shape = tuple((np.ceil((np.asarray(hi) - lo) / res) + 1).astype(int))
        self.grid = np.zeros(self.shape, bool)

    def _ij(self, xy):
        ij = np.floor((np.atleast_2d(xy) - self.lo) / self.res).astype(int)
        inside = (ij >= 0).all(1) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        return ij, inside

    def test(self, xy):
        ij, inside = self._ij(xy)
        out = np.zeros(len(ij), bool)
        out[inside] = self.grid[ij[inside, 0], ij[inside, 1]]
        return out

    def mark_quad(self, corners, shrink):
        A, B, Cc, D = corners
        eu = B - A
        ev = D - A
        lu, lv = np.linalg.norm(eu), np.linalg.norm(ev)
        if lu <= 2 * shrink or lv <= 2 * shrink:
            return
        u = np.arange(shrink, lu - shrink + 1e-9, self.res * 0.5) / lu
        v = np.arange(shrink, lv - shrink + 1e-9, self.res * 0.5) / lv
        pts = A + u[:, None, None] * eu + v[None, :, None] * ev
        ij, inside = self._ij(pts.reshape(-1, 2))
        self.grid[ij[inside, 0], ij[inside, 1]] = True


# ========================================================================================== facades
class _Style:
    pass


_WALLS = {
    # material, colour (linear RGB), joint colour
    "brick_red": ("brick", (0.28, 0.075, 0.04), (0.42, 0.40, 0.36)),
    "brick_brown": ("brick", (0.17, 0.075, 0.045), (0.36, 0.34, 0.31)),
    "brick_yellow": ("brick", (0.45, 0.32, 0.15), (0.52, 0.50, 0.46)),
    "stone_honey": ("stone", (0.50, 0.38, 0.21), (0.40, 0.32, 0.20)),
    "stone_grey": ("stone", (0.38, 0.37, 0.34), (0.30, 0.29, 0.27)),
    "render_white": ("render", (0.70, 0.68, 0.62), (0.0, 0.0, 0.0)),
    "render_cream": ("render", (0.66, 0.56, 0.36), (0.0, 0.0, 0.0)),
    "render_blue": ("render", (0.36, 0.46, 0.52), (0.0, 0.0, 0.0)),
    "render_pink": ("render", (0.62, 0.40, 0.34), (0.0, 0.0, 0.0)),
    "render_grey": ("render", (0.38, 0.38, 0.37), (0.0, 0.0, 0.0)),
    "render_sage": ("render", (0.38, 0.44, 0.32), (0.0, 0.0, 0.0)),
}
_WALL_WEIGHTS = {"brick_red": 4, "brick_brown": 2, "brick_yellow": 2, "stone_honey": 3, "stone_grey": 2,
                 "render_white": 2, "render_cream": 2, "render_blue": 1, "render_pink": 1,
                 "render_grey": 1, "render_sage": 1}
_FRAMES = [((0.75, 0.75, 0.73), 5), ((0.62, 0.58, 0.48), 2), ((0.45, 0.45, 0.45), 1),
           ((0.06, 0.06, 0.065), 1), ((0.14, 0.08, 0.045), 1), ((0.03, 0.10, 0.06), 0.5)]
_DOORS = [((0.15, 0.075, 0.035), 3), ((0.025, 0.025, 0.03), 2), ((0.32, 0.03, 0.03), 1.5),
          ((0.03, 0.12, 0.06), 1.5), ((0.03, 0.06, 0.22), 1), ((0.65, 0.65, 0.62), 1)]
_FASCIAS = [(0.03, 0.03, 0.04), (0.05, 0.12, 0.30), (0.35, 0.03, 0.03), (0.03, 0.15, 0.07),
            (0.60, 0.60, 0.58), (0.45, 0.30, 0.05), (0.20, 0.05, 0.20)]


def _pick(g, items):
    w = np.array([x[1] for x in items], float)
    return items[int(g.choice(len(items), p=w / w.sum()))][0]


def _building_style(g, cfg, W):
    """Per-building random architecture and materials; ``params`` feed the texture instance."""
    s = _Style()
    names = list(_WALL_WEIGHTS)
    wname = names[int(g.choice(len(names), p=np.array([_WALL_WEIGHTS[n] for n in names], float)
                               / sum(_WALL_WEIGHTS.values())))]
    s.wall_mat, wall, joint = _WALLS[wname]
    wall = np.array(wall) * g.uniform(0.85, 1.15) * g.uniform(0.94, 1.06, 3)
    s.storeys = int(g.integers(cfg.storeys[0], cfg.storeys[1] + 1))
    s.gf_h = float(g.uniform(*cfg.ground_floor_height_m))
    s.up_h = float(g.uniform(*cfg.storey_height_m))
    s.H = s.gf_h + (s.storeys - 1) * s.up_h
    s.bay = float(g.uniform(2.2, 3.6))
    s.win_w = float(min(g.uniform(0.8, 1.7), s.bay - 0.7))
    s.win_h = float(min(g.uniform(1.2, 2.1), s.up_h - 1.0))
    s.sill_h = float(g.uniform(0.7, 1.0))
    s.recess = float(g.uniform(0.10, 0.35))
    s.frame_w = float(g.uniform(0.05, 0.09))
    s.architrave = bool(g.random() < (0.7 if s.wall_mat == "render" else 0.35))
    s.arch_w = float(g.uniform(0.08, 0.16))
    s.arch_p = float(g.uniform(0.02, 0.06))
    s.mullion = int(g.choice(4, p=[0.2, 0.3, 0.3, 0.2]))   # none, vertical, cross, transom
    s.sills = bool(g.random() < 0.75)
    s.sill_p = float(g.uniform(0.04, 0.09))
    s.lintel = bool(g.random() < (0.5 if s.wall_mat != "render" else 0.2))
    s.courses = int(g.choice(3, p=[0.3, 0.35, 0.35]))      # none, first floor only, every floor
    s.course_h = float(g.uniform(0.15, 0.3))
    s.course_p = float(g.uniform(0.08, 0.22))
    s.cornice = bool(g.random() < 0.7)
    s.cornice_h = float(g.uniform(0.25, 0.5))
    s.cornice_p = float(g.uniform(0.2, 0.45))
    s.pitched = bool(g.random() < cfg.pitched_roof_probability)
    s.parapet = 0.0 if s.pitched else float(g.uniform(0.3, 1.1))
    s.pitch = float(g.uniform(25.0, 40.0))
    s.shop = bool(g.random() < cfg.shop_probability and W >= 5.0)
    s.plinth = bool(g.random() < 0.5)
    s.plinth_h = float(g.uniform(0.3, 0.7))
    s.quoins = bool(g.random() < (0.4 if s.wall_mat != "render" else 0.15))
    s.door_w = float(g.uniform(1.0, 1.3))
    s.door_h = float(min(g.uniform(2.1, 2.5), s.gf_h - 0.5))
    s.door_recess = float(g.uniform(0.12, 0.35))
    s.top_small = bool(g.random() < 0.35)                  # attic storey with smaller windows
    s.balcony = int(g.choice(3, p=[0.72, 0.14, 0.14]) if s.storeys >= 3 else 0)  # none, some, all
    s.balcony_depth = float(g.uniform(0.8, 1.3))
    s.balcony_bars = bool(g.random() < 0.6)
    s.bay_window = bool(g.random() < (0.22 if s.wall_mat != "render" else 0.1) and s.storeys >= 3)
    s.bay_depth = float(g.uniform(0.45, 0.8))
    s.bay_storeys = int(g.integers(1, max(2, s.storeys - 1)))
    s.downpipe = bool(g.random() < 0.5)
    s.chimneys = int(g.integers(0, 3)) if s.pitched else 0
    s.shop_units = 1 if W < 11 else int(g.integers(1, 3))
    s.pilaster_w = float(g.uniform(0.35, 0.6))
    s.shop_top = float(s.gf_h - 0.25 - g.uniform(0.55, 0.85))
    s.shop_riser = float(g.uniform(0.35, 0.7))
    frame = np.array(_pick(g, _FRAMES)) * g.uniform(0.9, 1.1)
    door = np.array(_pick(g, _DOORS)) * g.uniform(0.85, 1.15)
    ledge = (np.array((0.55, 0.52, 0.46)) if g.random() < 0.6 else wall * 1.25) * g.uniform(0.85, 1.1)
    roof = (np.array((0.08, 0.085, 0.095)) if g.random() < 0.55 else
            np.array((0.28, 0.09, 0.05))) * g.uniform(0.8, 1.2)
    fascia = np.array(_FASCIAS[int(g.integers(0, len(_FASCIAS)))])
    if s.wall_mat == "brick":
        course = g.uniform(0.075, 0.09)
        unit = g.uniform(0.21, 0.24)
    elif s.wall_mat == "stone":
        course = g.uniform(0.28, 0.5)
        unit = g.uniform(0.6, 1.2)
    else:
        course, unit = 0.0, 0.0
    s.params = [*wall, *joint, *frame, *ledge, *door, *roof, *fascia, course, unit,
                int(g.integers(0, 2 ** 20)), g.uniform(0.08, 0.16),
                s.shop_top + 0.12, s.gf_h - 0.15, W]
    return s


# indices into building params
_BP_WALL, _BP_JOINT, _BP_FRAME, _BP_LEDGE, _BP_DOOR, _BP_ROOF, _BP_FASCIA = 0, 3, 6, 9, 12, 15, 18
_BP_COURSE, _BP_UNIT, _BP_SEED, _BP_VAR = 21, 22, 23, 24
_BP_FASCIA_V0, _BP_FASCIA_V1, _BP_WIDTH = 25, 26, 27


class _Parts:
    """Facade-local boxes and quads with class/material/variant, turned into world triangles."""

    def __init__(self):
        self.blo, self.bhi, self.bmeta, self.bskip = [], [], [], []
        self.quads, self.qmeta = [], []

    def box(self, lo, hi, cls_, mat, var=0, skip_back=True):
        lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
        n = len(lo)
        self.blo.append(lo), self.bhi.append(hi)
        self.bmeta.append(np.stack(np.broadcast_arrays(np.full(n, cls_), np.full(n, mat),
                                                       np.asarray(var) * np.ones(n, int)), 1))
        self.bskip.append(np.full(n, skip_back))

    def quad(self, Q, cls_, mat, var=0):
        Q = np.asarray(Q, float).reshape(-1, 4, 3)
        n = len(Q)
        self.quads.append(Q)
        self.qmeta.append(np.stack(np.broadcast_arrays(np.full(n, cls_), np.full(n, mat),
                                                       np.asarray(var) * np.ones(n, int)), 1))

    def emit(self, mesh, inst, o, eu, en):
        if self.blo:
            lo, hi = np.concatenate(self.blo), np.concatenate(self.bhi)
            meta = np.concatenate(self.bmeta)
            skip = np.concatenate(self.bskip)
            for flag, faces in ((True, (4,)), (False, ())):
                m = skip == flag
                if m.any():
                    V, T, own = _boxes(lo[m], hi[m], skip=faces)
                    mm = meta[m][own]
                    mesh.add(_frame_to_world(V, o, eu, en), T, mm[:, 0], mm[:, 1], inst, mm[:, 2])
        if self.quads:
            Q = np.concatenate(self.quads)
            meta = np.concatenate(self.qmeta)
            V, T, own = _quads_to_tris(Q)
            mm = meta[own]
            mesh.add(_frame_to_world(V, o, eu, en), T, mm[:, 0], mm[:, 1], inst, mm[:, 2])


def _wall_with_holes(parts, W, v_lo, v_hi, holes, mat):
    """The wall plane (d = 0) from u = 0..W, v = v_lo..v_hi with rectangular holes (u0, u1, v0, v1)."""
    holes = np.asarray(holes, float).reshape(-1, 4)
    ub = np.unique(np.clip(np.r_[0.0, W, holes[:, 0], holes[:, 1]], 0.0, W))
    vb = np.unique(np.clip(np.r_[v_lo, v_hi, holes[:, 2], holes[:, 3]], v_lo, v_hi))
    cu = (ub[:-1] + ub[1:]) / 2
    cv = (vb[:-1] + vb[1:]) / 2
    if len(holes):
        inside = ((cu[None, :, None] > holes[:, 0, None, None]) & (cu[None, :, None] < holes[:, 1, None, None])
                  & (cv[None, None, :] > holes[:, 2, None, None]) & (cv[None, None, :] < holes[:, 3, None, None]))
        solid = ~inside.any(0)          # (nu, nv)
    else:
        solid = np.ones((len(cu), len(cv)), bool)
    # merge runs of solid cells along u, row by row
    S = np.pad(solid.T, ((0, 0), (1, 1)))               # (nv, nu + 2)
    dS = np.diff(S.astype(np.int8), axis=1)
    rs, cs = np.nonzero(dS == 1)
    re, ce = np.nonzero(dS == -1)
    u0, u1 = ub[cs], ub[ce]
    v0, v1 = vb[rs], vb[rs + 1]
    z = np.zeros_like(u0)
    Q = np.stack([np.c_[u0, v0, z], np.c_[u1, v0, z], np.c_[u1, v1, z], np.c_[u0, v1, z]], 1)
    parts.quad(Q, C["wall"], mat)


def _opening(parts, h, depth, back_cls, back_mat, reveal_mat, var, bottom_reveal=True):
    """Reveals of rectangular openings h (n, 4) recessed to ``depth`` and the panel closing them."""
    u0, u1, v0, v1 = h.T
    d = np.full(len(h), -depth) if np.isscalar(depth) else -np.asarray(depth)
    z = np.zeros(len(h))
    left = np.stack([np.c_[u0, v0, z], np.c_[u0, v1, z], np.c_[u0, v1, d], np.c_[u0, v0, d]], 1)
    right = np.stack([np.c_[u1, v0, d], np.c_[u1, v1, d], np.c_[u1, v1, z], np.c_[u1, v0, z]], 1)
    top = np.stack([np.c_[u0, v1, z], np.c_[u1, v1, z], np.c_[u1, v1, d], np.c_[u0, v1, d]], 1)
    bot = np.stack([np.c_[u0, v0, d], np.c_[u1, v0, d], np.c_[u1, v0, z], np.c_[u0, v0, z]], 1)
    parts.quad(np.concatenate([left, right, top]), C["wall"], reveal_mat, np.tile(var, 3))
    if bottom_reveal:
        parts.quad(bot, C["ledge"], M["ledge"], var)
    back = np.stack([np.c_[u0, v0, d], np.c_[u1, v0, d], np.c_[u1, v1, d], np.c_[u0, v1, d]], 1)
    parts.quad(back, back_cls, back_mat, var)


def _cols(*cols):
    """Stack scalars and (n,) arrays as columns of an (n, k) array."""
    return np.stack(np.broadcast_arrays(*[np.asarray(c, float) for c in cols]), 1)


def _ring(parts, h, width, d0, thick, cls_, mat, var=0, bottom=True, outside=True):
    """Frames around openings h (n, 4): four bars of ``width``, from d0 to d0 + thick.

    ``outside``: bars surround the opening (architraves); otherwise they sit just inside it.
    """
    u0, u1, v0, v1 = h.T
    w = width
    if outside:
        a0, a1, b0, b1 = u0 - w, u1 + w, v0 - w, v1 + w
    else:
        a0, a1, b0, b1 = u0, u1, v0, v1
    e = 0.001
    side_lo = b0 if not bottom else b0 + w
    lo = [_cols(a0, b1 - w, d0 + e), _cols(a0, side_lo, d0), _cols(a1 - w, side_lo, d0)]
    hi = [_cols(a1, b1, d0 + thick), _cols(a0 + w, b1 - w, d0 + thick), _cols(a1, b1 - w, d0 + thick)]
    if bottom:
        lo.append(_cols(a0, b0, d0 + e))
        hi.append(_cols(a1, b0 + w, d0 + thick))
    parts.box(np.concatenate(lo), np.concatenate(hi), cls_, mat, np.tile(np.broadcast_to(var, len(h)), len(lo)))


def _windows(parts, win, s, wvar, wall_m):
    """Windows in openings win (n, 4): reveals, dark glass, a frame just inside the reveal,
    glazing bars, and (per style) sills, architraves and lintels on the wall."""
    _opening(parts, win, s.recess, C["window"], M["glass"], wall_m, wvar, bottom_reveal=True)
    fw = s.frame_w
    _ring(parts, win, fw, -s.recess, 0.05, C["window_frame"], M["frame"], wvar, outside=False)
    cu = (win[:, 0] + win[:, 1]) / 2
    cv = win[:, 2] + (win[:, 3] - win[:, 2]) * 0.62
    d0 = -s.recess
    if s.mullion in (1, 2):
        parts.box(_cols(cu - 0.025, win[:, 2] + fw, d0), _cols(cu + 0.025, win[:, 3] - fw, d0 + 0.04),
                  C["window_frame"], M["frame"], wvar)
    if s.mullion in (2, 3):
        parts.box(_cols(win[:, 0] + fw, cv - 0.03, d0 + 0.001), _cols(win[:, 1] - fw, cv + 0.03, d0 + 0.045),
                  C["window_frame"], M["frame"], wvar)
    if s.architrave:
        _ring(parts, win, s.arch_w, 0.0, s.arch_p, C["window_frame"], M["frame"], wvar, bottom=not s.sills)
    if s.sills:
        ext = (s.arch_w if s.architrave else 0.0) + 0.06
        parts.box(_cols(win[:, 0] - ext, win[:, 2] - 0.07, 0.0),
                  _cols(win[:, 1] + ext, win[:, 2] - 0.002, s.sill_p), C["ledge"], M["ledge"])
    if s.lintel:
        ext = (s.arch_w if s.architrave else 0.0) + 0.08
        top = win[:, 3] + (s.arch_w if s.architrave else 0.0)
        parts.box(_cols(win[:, 0] - ext, top + 0.002, 0.0), _cols(win[:, 1] + ext, top + 0.16, 0.04),
                  C["ledge"], M["ledge"])


def _balconies(parts, spans, s, g):
    """Balconies: slabs (u0, u1, v) protruding from the wall with a railing of bars or panels."""
    spans = np.asarray(spans, float).reshape(-1, 3)
    if len(spans) == 0:
        return
    u0, u1, v = spans.T
    bd = s.balcony_depth
    top = v + 0.13
    parts.box(_cols(u0, v - 0.05, 0.0), _cols(u1, top, bd), C["ledge"], M["ledge"])
    h = 0.95
    rail = 0.045
    # top rail along the front and both sides
    parts.box(np.concatenate([_cols(u0, top + h - rail, bd - rail), _cols(u0, top + h - rail, 0.0),
                              _cols(u1 - rail, top + h - rail, 0.0)]),
              np.concatenate([_cols(u1, top + h, bd), _cols(u0 + rail, top + h, bd - rail),
                              _cols(u1, top + h, bd - rail)]), C["ledge"], M["pipe"])
    if not s.balcony_bars:
        # solid panels below the rail (render or frosted glass look: frame material)
        parts.box(np.concatenate([_cols(u0, top, bd - 0.04), _cols(u0, top, 0.0), _cols(u1 - 0.04, top, 0.0)]),
                  np.concatenate([_cols(u1, top + h - rail, bd), _cols(u0 + 0.04, top + h - rail, bd - 0.04),
                                  _cols(u1, top + h - rail, bd - 0.04)]), C["ledge"], M["frame"])
        return
    lo, hi = [], []
    for a, b, vv in zip(u0, u1, top):
        xs = np.arange(a + 0.06, b - 0.03, 0.13)
        lo.append(_cols(xs - 0.012, vv, bd - 0.035))
        hi.append(_cols(xs + 0.012, vv + h - rail, bd - 0.01))
        ds = np.arange(0.1, bd - 0.06, 0.13)
        for x in (a + 0.01, b - 0.035):
            lo.append(_cols(x, vv, ds - 0.012))
            hi.append(_cols(x + 0.025, vv + h - rail, ds + 0.012))
    parts.box(np.concatenate(lo), np.concatenate(hi), C["ledge"], M["pipe"], skip_back=False)


def _facade(mesh, inst, o, eu, en, W, v_bottom, style, g, kind, exposed, ground_rel):
    """One face of a building: detailed (windows, doors, ledges...) if it faces a street."""
    s = style
    parts = _Parts()
    wall_m = M[s.wall_mat]
    v_top = s.H + s.parapet
    if not exposed or W < 2.6:
        _wall_with_holes(parts, W, v_bottom, v_top, np.zeros((0, 4)), wall_m)
        if s.pitched:
            _gable(parts, W, s, wall_m, kind)
        parts.emit(mesh, inst, o, eu, en)
        return
    floors = np.r_[0.0, s.gf_h + np.arange(s.storeys - 1) * s.up_h]
    ncol = max(1, int((W - 0.8) // s.bay))
    centres = (np.arange(ncol) + 0.5) * (W / ncol)
    ww = min(s.win_w, W / ncol - 0.6)
    win = []
    # bay windows: boxes protruding over one or two columns on the upper storeys of the front
    bay_cols = np.zeros(0, int)
    if kind == "front" and s.bay_window and ncol >= 3 and W / ncol >= 2.0:
        bay_cols = g.choice(ncol, size=1 if ncol < 6 else 2, replace=False)
    k_bay = range(1, min(1 + s.bay_storeys, s.storeys))
    balcony_spans = []
    for k in range(1, s.storeys):
        v0 = floors[k] + s.sill_h
        wh = s.win_h * (0.7 if (s.top_small and k == s.storeys - 1 and s.storeys > 2) else 1.0)
        v1 = min(v0 + wh, floors[k] + s.up_h - 0.4)
        cols = np.arange(ncol)
        if k in k_bay:
            cols = np.setdiff1d(cols, bay_cols)
        if s.balcony and kind == "front" and k < s.storeys - (1 if s.top_small else 0):
            bal = cols if s.balcony == 2 else cols[(cols % 2) == (k % 2)]
            bal = np.setdiff1d(bal, bay_cols)
            if len(bal):
                bw = min(ww + g.uniform(0.6, 1.2), W / ncol - 0.25)
                vb0 = floors[k] + max(0.15, s.course_h / 2 + 0.02)
                balcony_spans.append(np.c_[centres[bal] - bw / 2, centres[bal] + bw / 2, np.full(len(bal), floors[k])])
                win.append(np.c_[centres[bal] - ww / 2, centres[bal] + ww / 2, np.full(len(bal), vb0),
                                 np.full(len(bal), min(vb0 + max(wh, 2.1), floors[k] + s.up_h - 0.35))])
                cols = np.setdiff1d(cols, bal)
        win.append(np.c_[centres[cols] - ww / 2, centres[cols] + ww / 2, np.full(len(cols), v0),
                         np.full(len(cols), v1)])
    doors = np.zeros((0, 4))
    shop_win = np.zeros((0, 4))
    shop_doors = np.zeros((0, 4))
    pilasters = []
    fascia = None
    if kind == "front" and s.shop:
        units = s.shop_units
        pw = s.pilaster_w
        edges = np.linspace(0, W, units + 1)
        top = s.shop_top
        riser = s.shop_riser
        sw, sd = [], []
        for a, b in zip(edges[:-1], edges[1:]):
            a0, b0 = a + pw, b - pw
            pilasters.append((a, a + pw))
            dw = min(1.0, (b0 - a0) * 0.3)
            if g.random() < 0.5:
                sd.append((a0, a0 + dw, 0.0, top - 0.05))
                sw.append((a0 + dw + 0.15, b0, riser, top))
            else:
                sd.append((b0 - dw, b0, 0.0, top - 0.05))
                sw.append((a0, b0 - dw - 0.15, riser, top))
        pilasters.append((W - pw, W))
        shop_win, shop_doors = np.array(sw), np.array(sd)
        fascia = (top + 0.12, s.gf_h - 0.15)
    else:
        v0 = min(s.sill_h, s.gf_h - 1.4)
        v1 = min(v0 + s.win_h, s.gf_h - 0.4)
        gfw = np.c_[centres - ww / 2, centres + ww / 2, np.full(ncol, v0), np.full(ncol, v1)]
        if kind == "front":
            nd = 1 if ncol < 5 else 2
            cols = g.choice(ncol, size=min(nd, ncol), replace=False)
            dw = min(s.door_w, W / ncol - 0.5)
            doors = np.c_[centres[cols] - dw / 2, centres[cols] + dw / 2, np.zeros(len(cols)),
                          np.full(len(cols), s.door_h)]
            gfw = np.delete(gfw, cols, axis=0)
        win.append(gfw)
    win = np.concatenate(win) if win else np.zeros((0, 4))
    win = win[(win[:, 1] - win[:, 0] > 0.3) & (win[:, 3] - win[:, 2] > 0.4)]
    nw = len(win)
    wvar = g.integers(0, 256, nw)
    holes = np.concatenate([win, doors, shop_win, shop_doors])
    _wall_with_holes(parts, W, v_bottom, v_top, holes, wall_m)
    if nw:
        _windows(parts, win, s, wvar, wall_m)
    if len(doors):
        nd = len(doors)
        dvar = g.integers(0, 256, nd)
        _opening(parts, doors, s.door_recess, C["door"], M["door"], wall_m, dvar, bottom_reveal=False)
        u0, u1, v0, v1 = doors.T
        d = np.full(nd, -s.door_recess)
        thr = np.stack([np.c_[u0, v0, d], np.c_[u1, v0, d], np.c_[u1, v0, 0 * d], np.c_[u0, v0, 0 * d]], 1)
        parts.quad(thr, C["ledge"], M["ledge"])
        # raised panels on the door leaf
        pw = (u1 - u0)
        for a, b in ((0.12, 0.45), (0.55, 0.9)):
            parts.box(np.c_[u0 + 0.1 * pw, v0 + a * (v1 - v0), d], np.c_[u1 - 0.1 * pw, v0 + b * (v1 - v0), d + 0.02],
                      C["door"], M["door"], dvar)
        _ring(parts, doors, 0.08, -s.door_recess, 0.05, C["door"], M["frame"], dvar, bottom=False,
              outside=False)
        _ring(parts, doors, s.arch_w, 0.0, max(s.arch_p, 0.03), C["window_frame"], M["frame"], dvar,
              bottom=False)
        # steps up to the door where the sidewalk falls away
        cen = (u0 + u1) / 2
        pts = (o + cen[:, None] * eu + 0.5 * en)[:, :2]
        drop = -ground_rel(pts)
        for i in np.flatnonzero(drop > 0.04):
            parts.box([u0[i] - 0.15, -drop[i] - 0.3, 0.0], [u1[i] + 0.15, -0.002, 0.35], C["ledge"],
                      M["ledge"], skip_back=True)
    if len(shop_win):
        n = len(shop_win)
        svar = g.integers(0, 256, n)
        _opening(parts, shop_win, 0.18, C["window"], M["glass"], M["frame"], svar)
        _ring(parts, shop_win, 0.06, -0.18, 0.05, C["window_frame"], M["frame"], svar, outside=False)
        u0, u1, v0, v1 = shop_win.T
        tv = v1 - 0.45
        parts.box(np.c_[u0, tv - 0.03, np.full(n, -0.18)], np.c_[u1, tv + 0.03, np.full(n, -0.13)],
                  C["window_frame"], M["frame"], svar)
        for i in range(n):
            nm = int((u1[i] - u0[i]) // 1.6)
            for k in range(1, nm + 1):
                x = u0[i] + k * (u1[i] - u0[i]) / (nm + 1)
                parts.box([x - 0.03, v0[i], -0.18], [x + 0.03, v1[i], -0.13], C["window_frame"], M["frame"])
        nd = len(shop_doors)
        _opening(parts, shop_doors, 0.25, C["door"], M["glass"], M["frame"], svar[:nd],
                 bottom_reveal=False)
        _ring(parts, shop_doors, 0.07, -0.25, 0.05, C["door"], M["frame"], svar[:nd], bottom=False,
              outside=False)
        a, b = fascia
        parts.box([0.0, a, 0.0], [W, b, 0.14], C["ledge"], M["fascia"], int(g.integers(0, 256)))
        pil = np.array(pilasters)
        parts.box(np.c_[pil[:, 0], np.full(len(pil), v_bottom), np.zeros(len(pil))],
                  np.c_[pil[:, 1], np.full(len(pil), a - 0.002), np.full(len(pil), 0.1)],
                  C["wall"], M["ledge"])
    # horizontal bands
    if s.courses:
        ks = range(1, 2) if s.courses == 1 else range(1, s.storeys)
        for k in ks:
            if k >= s.storeys:
                break
            v = floors[k]
            parts.box([-0.0, v - s.course_h * 0.5, 0.0], [W, v + s.course_h * 0.5, s.course_p],
                      C["ledge"], M["ledge"])
    if s.cornice:
        parts.box([0.0, s.H - s.cornice_h, 0.0], [W, s.H, s.cornice_p], C["ledge"], M["ledge"])
        parts.box([0.0, s.H - s.cornice_h - 0.12, 0.0], [W, s.H - s.cornice_h, s.cornice_p * 0.5],
                  C["ledge"], M["ledge"])
    if s.parapet > 0:
        parts.box([0.0, v_top, -0.1], [W, v_top + 0.08, 0.06], C["roof"], M["ledge"], skip_back=False)
    if s.plinth and not s.shop or (s.plinth and kind != "front"):
        spans = _spans(W, doors)
        for a, b in spans:
            parts.box([a, v_bottom, 0.0], [b, s.plinth_h, 0.05], C["wall"], M["ledge"])
    if s.quoins:
        qw = 0.45
        parts.box([[0.0, 0.0, 0.0], [W - qw, 0.0, 0.0]], [[qw, s.H, 0.04], [W, s.H, 0.04]],
                  C["wall"], M["ledge"])
    if balcony_spans:
        _balconies(parts, np.concatenate(balcony_spans), s, g)
    if s.downpipe and kind == "front":
        x = W - 0.2 if g.random() < 0.5 else 0.2
        parts.box([x - 0.045, v_bottom + 0.2, 0.03], [x + 0.045, s.H - 0.05, 0.12], C["wall"], M["pipe"])
    if s.pitched:
        _gable(parts, W, s, wall_m, kind)
    parts.emit(mesh, inst, o, eu, en)
    for col in bay_cols:
        _bay_window(mesh, inst, o, eu, en, centres[col], W / ncol, ww, floors, k_bay, s, g, wall_m)


def _bay_window(mesh, inst, o, eu, en, cu, bay, ww, floors, storeys, s, g, wall_m):
    """A box protruding from the facade over some storeys, windows on its front, a roof on top."""
    bw = min(bay - 0.3, ww + g.uniform(0.9, 1.4))
    bd = s.bay_depth
    ks = list(storeys)
    v0 = floors[ks[0]] - 0.35
    v1 = floors[ks[-1]] + s.up_h - 0.25
    parts = _Parts()
    win = np.array([[bw / 2 - ww / 2, bw / 2 + ww / 2, floors[k] + s.sill_h,
                     min(floors[k] + s.sill_h + s.win_h, floors[k] + s.up_h - 0.4)] for k in ks])
    _wall_with_holes(parts, bw, v0, v1, win, wall_m)
    _windows(parts, win, s, g.integers(0, 256, len(win)), wall_m)
    # the sides, the corbelled bottom and the roof of the box (local d: 0 = bay front, -bd = wall)
    z = -bd
    side = np.array([[[0, v0, z], [0, v0, 0], [0, v1, 0], [0, v1, z]],
                     [[bw, v0, 0], [bw, v0, z], [bw, v1, z], [bw, v1, 0]]], float)
    parts.quad(side, C["wall"], wall_m)
    parts.quad(np.array([[[0, v0, z], [bw, v0, z], [bw, v0, 0], [0, v0, 0]]], float), C["ledge"], M["ledge"])
    parts.box([-0.06, v1, z], [bw + 0.06, v1 + 0.2, 0.08], C["roof"], M["ledge"], skip_back=False)
    parts.emit(mesh, inst, o + (cu - bw / 2) * eu + bd * en, eu, en)


def _spans(W, doors):
    """[0, W] minus the door intervals."""
    cuts = sorted((float(a), float(b)) for a, b, _, _ in doors)
    out, x = [], 0.0
    for a, b in cuts:
        if a > x + 0.05:
            out.append((x, a))
        x = max(x, b)
    if W > x + 0.05:
        out.append((x, W))
    return out


def _gable(parts, W, s, wall_m, kind):
    """Gable triangle on top of a side wall under a pitched roof (ridge parallel to the front)."""
    if kind != "side":
        return
    rh = W / 2 * math.tan(math.radians(s.pitch))
    Q = np.array([[[0.0, s.H, 0.0], [W, s.H, 0.0], [W / 2, s.H + rh, 0.0], [W / 2, s.H + rh, 0.0]]])
    parts.quad(Q, C["wall"], wall_m)


def _roof(mesh, inst, o, eu, en, W, D, s, v_bottom):
    """The roof (pitched or flat with a parapet) and a floor at the bottom of the walls, so that
    every building is a closed box (the ground is not built under buildings)."""
    parts = _Parts()
    parts.quad(np.array([[[0.0, v_bottom, 0.0], [0.0, v_bottom, -D], [W, v_bottom, -D], [W, v_bottom, 0.0]]]),
               C["wall"], M["render"])
    if s.pitched:
        rh = D / 2 * math.tan(math.radians(s.pitch))
        ov = 0.3
        # local frame of the front face: d out of the front, the back at d = -D
        front = np.array([[[-0.05, s.H - ov * rh / (D / 2), ov], [W + 0.05, s.H - ov * rh / (D / 2), ov],
                           [W + 0.05, s.H + rh, -D / 2], [-0.05, s.H + rh, -D / 2]]])
        back = front.copy()
        back[..., 2] = -D - back[..., 2]
        parts.quad(np.concatenate([front, back]), C["roof"], M["tiles"])
        # soffit closing the eaves overhang
        ve = s.H - ov * rh / (D / 2)
        soff = np.array([[[-0.05, ve, ov], [W + 0.05, ve, ov], [W + 0.05, ve, 0.0], [-0.05, ve, 0.0]],
                         [[-0.05, ve, -D - ov], [W + 0.05, ve, -D - ov], [W + 0.05, ve, -D], [-0.05, ve, -D]]])
        parts.quad(soff, C["roof"], M["roof"])
        for k in range(s.chimneys):
            x = 0.25 + 0.6 * k if k == 0 else W - 0.95
            if W < 3.0:
                break
            parts.box([x, s.H + rh * 0.6, -D / 2 - 0.35], [x + 0.7, s.H + rh + 0.9, -D / 2 + 0.35],
                      C["roof"], M[s.wall_mat], skip_back=False)
    else:
        top = s.H + s.parapet
        Q = np.array([[[0.0, top, 0.0], [W, top, 0.0], [W, top, -D], [0.0, top, -D]]])
        parts.quad(Q, C["roof"], M["roof"])
    parts.emit(mesh, inst, o, eu, en)


# ============================================================================================= scene
# Saved scenes hold positions to the micrometre: finer digits are the CPU's rounding, not geometry.
SAVED_POSITION_DECIMALS = 6


class Scene:
    """One traversal's world as a single triangle mesh with classes, materials and textures.

    Arrays: ``vertices`` (V, 3) float64 local NED, ``triangles`` (T, 3) int32, ``tri_class`` (T,)
    uint8 (:mod:`mmn.classes`), ``tri_material`` (T,) uint8 (:data:`MATERIALS`), ``tri_instance``
    (T,) int32 (texture instance: frame + parameters), ``tri_variant`` (T,) uint8 (per-part random
    value: one window's glass, one leaf cluster...), ``inst_origin`` (K, 3), ``inst_axes`` (K, 3, 3),
    ``inst_params`` (K, 32); ``season``; ``origin_ned`` (the world position of the local origin).
    ``tri_normal`` (T, 3) float32 are the unit geometric normals (not consistently oriented: flip them
    to face the viewer).
    """

    ARRAYS = ("vertices", "triangles", "tri_class", "tri_material", "tri_instance", "tri_variant",
              "inst_origin", "inst_axes", "inst_params")

    def __init__(self, vertices, triangles, tri_class, tri_material, tri_instance, tri_variant,
                 inst_origin, inst_axes, inst_params, season=0.0, origin_ned=(0.0, 0.0, 0.0),
                 tri_normal=None, uvmode=None):
        self.vertices = np.ascontiguousarray(vertices, np.float64)
        self.triangles = np.ascontiguousarray(triangles, np.int32)
        self.tri_class = np.ascontiguousarray(tri_class, np.uint8)
        self.tri_material = np.ascontiguousarray(tri_material, np.uint8)
        self.tri_instance = np.ascontiguousarray(tri_instance, np.int32)
        self.tri_variant = np.ascontiguousarray(tri_variant, np.uint8)
        self.inst_origin = np.ascontiguousarray(inst_origin, np.float64).reshape(-1, 3)
        self.inst_axes = np.ascontiguousarray(inst_axes, np.float32).reshape(-1, 3, 3)
        self.inst_params = np.ascontiguousarray(inst_params, np.float32).reshape(-1, N_PARAMS)
        self.season = float(season)
        self.origin_ned = np.asarray(origin_ned, np.float64).reshape(3)
        self.info: dict = {}
        self._check()
        self.tri_normal = (_normals(self.vertices, self.triangles) if tri_normal is None
                           else np.ascontiguousarray(tri_normal, np.float32))
        self._leaf_lut = _leaf_colours(self.season)
        self.threads = int(os.environ.get("MMN_THREADS", "2"))
        # shader tables: parameters and axes as contiguous per-component arrays
        self._paramsT = np.ascontiguousarray(self.inst_params.T)
        self._origin32 = np.ascontiguousarray(self.inst_origin.T.astype(np.float32))
        self._rgbT = [np.ascontiguousarray(self.inst_params[:, k:k + 3]) for k in range(N_PARAMS - 2)]
        self._axesT = np.ascontiguousarray(self.inst_axes.reshape(-1, 9).T)
        self._uvmode = (_uv_modes(self.tri_normal, self.inst_axes[self.tri_instance]) if uvmode is None
                        else np.ascontiguousarray(uvmode, np.uint8))

    def _check(self):
        T = len(self.triangles)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise DataFormatError(f"scene vertices must be (V, 3), got {self.vertices.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise DataFormatError(f"scene triangles must be (T, 3), got {self.triangles.shape}")
        for name in ("tri_class", "tri_material", "tri_instance", "tri_variant"):
            if getattr(self, name).shape != (T,):
                raise DataFormatError(f"scene {name} must have shape ({T},)")
        if T and (self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices)):
            raise DataFormatError("scene triangles index missing vertices")
        if T and self.tri_instance.max() >= len(self.inst_origin):
            raise DataFormatError("scene tri_instance indexes missing instances")
        if not np.isfinite(self.vertices).all():
            raise DataFormatError("scene vertices contain NaN or inf")

    def __len__(self):
        return len(self.triangles)

    def __repr__(self):
        return (f"Scene({len(self.vertices)} vertices, {len(self.triangles)} triangles, "
                f"season={self.season:.2f})")

    # ------------------------------------------------------------------------------- appearance
    def albedo(self, points: np.ndarray, tri: np.ndarray, normals: np.ndarray | None = None,
               footprint: np.ndarray | None = None) -> np.ndarray:
        """Linear RGB albedo (N, 3) float32 in [0, 1] at surface points (N, 3) of triangles (N,).

        A pure function of the point and its triangle (``normals`` is accepted for symmetry with the
        renderer but not used: the triangle's own normal orients textures). ``footprint`` (N,), the
        pixel size in metres at each point, optionally fades patterns finer than ~2 pixels (mortar
        joints, grain) to their mean, which avoids aliasing without supersampling.
        """
        points = np.asarray(points)
        tri = np.asarray(tri)
        if points.ndim != 2 or points.shape[1] != 3 or tri.shape != (len(points),):
            raise ConfigError(f"albedo expects points (N, 3) and tri (N,), got {points.shape}, {tri.shape}")
        n = len(points)
        out = np.empty((n, 3), np.float32)
        if n == 0:
            return out
        if tri.min() < 0 or tri.max() >= len(self.triangles):
            raise ConfigError("albedo: triangle ids out of range (rays that hit nothing must be masked)")
        fp = None if footprint is None else np.asarray(footprint, np.float32)
        chunk = _CHUNK
        spans = [(a, min(a + chunk, n)) for a in range(0, n, chunk)]

        def work(span):
            a, b = span
            out[a:b] = self._albedo_chunk(points[a:b], tri[a:b], None if fp is None else fp[a:b])

        if self.threads > 1 and len(spans) > 1:
            with ThreadPoolExecutor(self.threads) as ex:
                list(ex.map(work, spans))
        else:
            for sp in spans:
                work(sp)
        return out

    def _albedo_chunk(self, p, tri, fp):
        mat = self.tri_material.take(tri)
        counts = np.bincount(mat, minlength=N_MAT)
        present = np.flatnonzero(counts)
        if len(present) == 1:
            out = _SHADERS[MATERIALS[present[0]]](_Ctx.at(self, p, tri, fp))
        else:
            # group the points by material once (a stable counting sort), shade contiguous runs
            order = np.argsort(mat, kind="stable")
            ctx = _Ctx.at(self, np.asarray(p, np.float32).take(order, axis=0), tri.take(order),
                          None if fp is None else fp.take(order))
            res = np.empty((len(p), 3), np.float32)
            start = 0
            for m in present:
                end = start + counts[m]
                res[start:end] = _SHADERS[MATERIALS[m]](ctx.slice(start, end))
                start = end
            inv = np.empty_like(order)
            inv[order] = np.arange(len(order), dtype=order.dtype)
            out = res.take(inv, axis=0)
        np.clip(out, 0.0, 1.0, out=out)
        return out

    def glossiness(self, tri: np.ndarray) -> np.ndarray:
        """Specular (sky reflection) weight in [0, 1] per triangle id."""
        return _GLOSS[self.tri_material[np.asarray(tri)]]

    def lidar_reflectance(self, points: np.ndarray, tri: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
        """Lidar return intensity in [0, 1]: material reflectance (road paint high, glass low) times
        a Lambert-like falloff with the incidence angle."""
        tri = np.asarray(tri)
        mat = self.tri_material[tri]
        base = _REFL[mat].copy()
        road = np.flatnonzero(mat == M["asphalt"])
        if len(road):
            ctx = _Ctx.at(self, np.asarray(points)[road], tri[road])
            s, tt = _street_st(ctx)
            base[road] = np.where(_marking(ctx, s, tt) > 0.5, MARKING_REFLECTANCE, base[road])
        c = np.abs(np.asarray(cos_incidence, np.float32))
        return np.clip(base * (0.3 + 0.7 * c), 0.0, 1.0).astype(np.float32)

    def lidar_dropout(self, tri: np.ndarray) -> np.ndarray:
        """Probability that a Lidar return from this triangle is lost (glass high, asphalt low)."""
        return _DROP[self.tri_material[np.asarray(tri)]]

    # ------------------------------------------------------------------------------------ open3d
    def to_tensor_mesh(self):
        """An ``open3d.t.geometry.TriangleMesh`` (float32 positions, int32 triangles)."""
        o3d = import_open3d()
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))
        m.triangle.indices = o3d.core.Tensor(self.triangles)
        return m

    def to_legacy_mesh(self):
        """An ``open3d.geometry.TriangleMesh``."""
        o3d = import_open3d()
        return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles))

    def raycasting_scene(self):
        """An ``open3d.t.geometry.RaycastingScene`` holding only this mesh (geometry id 0), so that
        its ``primitive_ids`` index :attr:`triangles`."""
        o3d = import_open3d()
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(self.to_tensor_mesh())
        return rs

    # ------------------------------------------------------------------------------------- files
    def save(self, path, origin_ned=(0.0, 0.0, 0.0)) -> None:
        """Write an ``.npz`` (atomic, byte-identical for identical scenes).

        ``vertices`` and ``inst_origin`` are stored in the world frame (local + ``origin_ned``),
        rounded to micrometres (:data:`SAVED_POSITION_DECIMALS`: the same file on every CPU);
        ``origin`` records ``origin_ned`` so that :meth:`load` returns the local frame.
        """
        origin = np.asarray(origin_ned, np.float64).reshape(3)
        arrays = {name: getattr(self, name) for name in self.ARRAYS}
        arrays["vertices"] = np.round(self.vertices + origin, SAVED_POSITION_DECIMALS)
        arrays["inst_origin"] = np.round(self.inst_origin + origin, SAVED_POSITION_DECIMALS)
        arrays["origin"] = origin
        arrays["season"] = np.array(self.season)
        arrays["format"] = np.array("mmn-scene/1")
        with atomic_path(path, suffix=".npz") as tmp:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
                for name, arr in arrays.items():
                    buf = io.BytesIO()
                    np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
                    info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                    info.external_attr = 0o644 << 16
                    zf.writestr(info, buf.getvalue())

    @classmethod
    def load(cls, path) -> "Scene":
        """Read a file written by :meth:`save`; vertices come back in the local frame."""
        path = Path(path)
        if not path.exists():
            raise MissingFileError("scene file not found", path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (ValueError, OSError, zipfile.BadZipFile) as e:
            raise DataFormatError(f"not a readable scene .npz ({e})", path) from e
        missing = [k for k in cls.ARRAYS + ("origin",) if k not in data]
        if missing:
            raise DataFormatError(f"scene file lacks arrays {missing}", path)
        origin = data["origin"].astype(np.float64).reshape(3)
        try:
            s = cls(data["vertices"] - origin, data["triangles"], data["tri_class"], data["tri_material"],
                    data["tri_instance"], data["tri_variant"], data["inst_origin"] - origin,
                    data["inst_axes"], data["inst_params"],
                    season=float(data["season"]) if "season" in data else 0.0, origin_ned=origin)
        except DataFormatError as e:
            raise DataFormatError(str(e), path) from e
        return s


def _normals(V, T):
    """Unit geometric normals (float32) of triangles T of vertices V (zero for degenerate ones)."""
    if len(T) == 0:
        return np.zeros((0, 3), np.float32)
    p0 = V[T[:, 0]]
    a = V[T[:, 1]] - p0
    b = V[T[:, 2]] - p0
    n = np.empty((len(T), 3))
    n[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    n[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    n[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    n /= np.maximum(np.sqrt((n * n).sum(1)), 1e-12)[:, None]
    return n.astype(np.float32)


def _uv_modes(normals, axes):
    """Per triangle, which instance axis its texture runs along: 0 along axis 0 (facade fronts),
    1 along axis 1 (side walls), 2 plan coordinates (horizontal faces)."""
    nu = np.abs((normals * axes[:, 0]).sum(1))
    return np.where(np.abs(normals[:, 2]) > 0.7, 2, np.where(nu > 0.7, 1, 0)).astype(np.uint8)


# ========================================================================================== shaders
F32 = np.float32


class _Ctx:
    """What a material shader sees: points relative to their instance origin (float32 columns),
    per-point instance parameters on demand, the pixel footprint (or None)."""

    __slots__ = ("sc", "t", "inst", "x", "y", "z", "fp", "n")

    def __init__(self, sc, t, inst, x, y, z, fp):
        self.sc, self.t, self.inst, self.fp = sc, t, inst, fp
        self.x, self.y, self.z = x, y, z
        self.n = len(t)

    @classmethod
    def at(cls, sc, points, tri, fp=None):
        """Context for points (N, 3) on triangles tri: float32 coordinates relative to the
        instance origin (local frames are within a few km: float32 keeps them to < 0.3 mm)."""
        p = np.asarray(points, np.float32)
        inst = sc.tri_instance.take(tri)
        x = p[:, 0] - sc._origin32[0].take(inst)
        y = p[:, 1] - sc._origin32[1].take(inst)
        z = p[:, 2] - sc._origin32[2].take(inst)
        return cls(sc, tri, inst, x, y, z, fp)

    def slice(self, a, b):
        return _Ctx(self.sc, self.t[a:b], self.inst[a:b], self.x[a:b], self.y[a:b], self.z[a:b],
                    None if self.fp is None else self.fp[a:b])

    def subset(self, idx):
        return _Ctx(self.sc, self.t.take(idx), self.inst.take(idx), self.x.take(idx),
                    self.y.take(idx), self.z.take(idx), None if self.fp is None else self.fp.take(idx))

    def p(self, k):
        """Instance parameter k per point."""
        return self.sc._paramsT[k].take(self.inst)

    def rgb(self, k):
        """Instance parameters k..k+2 per point, (n, 3)."""
        return self.sc._rgbT[k].take(self.inst, axis=0)

    def ax(self, a, c):
        """Component c of instance axis a per point."""
        return self.sc._axesT[3 * a + c].take(self.inst)

    def hdot(self, a):
        """Coordinate along a horizontal instance axis a (its z component is zero)."""
        return self.x * self.ax(a, 0) + self.y * self.ax(a, 1)

    def dot(self, a):
        return self.x * self.ax(a, 0) + self.y * self.ax(a, 1) + self.z * self.ax(a, 2)

    def fade(self, period):
        return _fade(period, self.fp)


def _scale(rgb, k):
    rgb *= k[:, None]
    return rgb


def _mix(a, b, w):
    return a + (b - a) * w[:, None]


def _wall_uv(c):
    """Texture coordinates on building surfaces: (along the face, height); plan coordinates on
    horizontal faces. The per-triangle mode was fixed from the triangle's normal."""
    mode = c.sc._uvmode.take(c.t)
    cu = c.hdot(0)
    cd = c.hdot(1)
    v = -c.z                         # the building axis 2 is up: height above the building base
    u = np.where(mode == 1, cd, cu)
    v = np.where(mode == 2, cd, v)
    return u, v


def _street_st(c):
    """(s, t): arc length along the street and signed lateral offset (left > 0)."""
    return c.p(0) + c.hdot(0), c.hdot(1)


def _fmod(x, period):
    """x mod period (>= 0) for positive periods; much faster than np.mod."""
    return x - np.floor(x / period) * period


def _marking(c, s, tt):
    """1 where road paint is (centre dashes, edge lines), in the street piece's frame."""
    at = np.abs(tt)
    lw = F32(0.06)
    ph = _fmod(s + c.p(5), c.p(4))
    centre = (at < lw) & (ph < c.p(3))
    centre &= c.p(2) > 0.5
    edge = np.abs(at - (c.p(1) - F32(0.35))) < lw
    edge &= c.p(14) > 0.5
    return (centre | edge).astype(F32)


def _sh_road(c):
    s, tt = _street_st(c)
    n1 = _tex(_SMOOTH, s, tt, 6.0)
    n3 = _tex(_SMOOTH, s, tt, 0.6)
    k = 1 + F32(0.12) * n1 + F32(0.12) * n3
    k += F32(0.10) * c.fade(0.03) * _tex(_FINE, s, tt, 120.0)
    g = F32(0.085) * c.p(9) * k
    mark = _marking(c, s, tt)
    g += (F32(0.62) * (1 + F32(0.1) * n1) - g) * mark
    out = np.empty((c.n, 3), F32)
    out[:, 0] = g
    out[:, 1] = g
    out[:, 2] = g * F32(1.03)
    return out


def _sh_paving(c):
    s, tt = _street_st(c)
    across = np.abs(tt) - c.p(1)
    a, b = c.p(6), c.p(7)
    x, y = s / a, across / b
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    ja, jb = F32(0.008) / a, F32(0.008) / b
    joint = ((fx < ja) | (fx > 1 - ja) | (fy < jb) | (fy > 1 - jb)).astype(F32) * c.fade(a)
    h = _hash01(ix.astype(np.int32), iy.astype(np.int32), c.p(13).astype(np.uint32))
    k = (1 + F32(0.10) * (h - F32(0.5)) + F32(0.08) * _tex(_SMOOTH, s, tt, 5.0)
         + F32(0.06) * c.fade(0.03) * _tex(_FINE, s, tt, 90.0)) * (1 - F32(0.35) * joint)
    return _scale(c.rgb(10), k)


def _sh_kerb(c):
    s, tt = _street_st(c)
    x = s / c.p(8)
    ix = np.floor(x)
    joint = ((x - ix) < F32(0.012)).astype(F32) * c.fade(0.9)
    h = _hash01(ix.astype(np.int32), np.zeros(c.n, np.int32), c.p(13).astype(np.uint32))
    g = F32(0.30) * (1 + F32(0.12) * (h - F32(0.5)) + F32(0.08) * c.fade(0.03) *
                     _tex(_FINE, s, tt - c.z, 100.0)) * (1 - F32(0.3) * joint)
    out = np.empty((c.n, 3), F32)
    out[:, 0] = g
    out[:, 1] = g * F32(0.98)
    out[:, 2] = g * F32(0.95)
    return out


def _sh_brick(c):
    u, v = _wall_uv(c)
    ch, ul = c.p(_BP_COURSE), c.p(_BP_UNIT)
    yv = v / ch
    row = np.floor(yv)
    irow = row.astype(np.int32)
    x = u / ul + F32(0.5) * (irow & 1)
    col = np.floor(x)
    mort = (((x - col) * ul < F32(0.01)) | ((yv - row) * ch < F32(0.01))).astype(F32) * c.fade(ch)
    h = _hash01(col.astype(np.int32), irow, c.p(_BP_SEED).astype(np.uint32))
    k = 1 + c.p(_BP_VAR) * 2 * (h - F32(0.5)) + F32(0.06) * _tex(_SMOOTH, u, v, 3.0) \
        + F32(0.05) * c.fade(0.03) * _tex(_FINE, u, v, 110.0)
    brick = _scale(c.rgb(_BP_WALL), k)
    brick[:, 0] *= 1 + F32(0.1) * (h * F32(7.0) % 1 - F32(0.5))     # some bricks redder
    return _mix(brick, c.rgb(_BP_JOINT), mort * F32(0.55))


def _sh_stone(c):
    u, v = _wall_uv(c)
    ch, ul = c.p(_BP_COURSE), c.p(_BP_UNIT)
    seed = c.p(_BP_SEED).astype(np.uint32)
    yv = v / ch
    row = np.floor(yv)
    irow = row.astype(np.int32)
    x = u / ul + _hash01(irow, np.zeros(c.n, np.int32), seed)
    col = np.floor(x)
    joint = (((x - col) * ul < F32(0.008)) | ((yv - row) * ch < F32(0.008))).astype(F32) \
        * c.fade(ch * 0.5)
    h = _hash01(col.astype(np.int32), irow, seed)
    k = (1 + F32(0.12) * (h - F32(0.5)) + F32(0.07) * _tex(_SMOOTH, u, v, 4.0)
         + F32(0.05) * c.fade(0.03) * _tex(_FINE, u, v, 100.0)) * (1 - F32(0.3) * joint)
    return _scale(c.rgb(_BP_WALL), k)


def _sh_render(c):
    u, v = _wall_uv(c)
    k = (1 + F32(0.05) * _tex(_SMOOTH, u, v, 2.5) + F32(0.04) * _tex(_SMOOTH, u, v, 12.0)
         + F32(0.04) * c.fade(0.03) * _tex(_FINE, u, v, 100.0)
         - F32(0.06) * np.clip(1 - v, 0, 1))          # splash darkening at the foot of the wall
    return _scale(c.rgb(_BP_WALL), k)


def _sh_glass(c):
    var = c.sc.tri_variant.take(c.t).astype(F32) * F32(1 / 255)
    u, v = _wall_uv(c)
    # most panes are dark; a few show curtains or blinds behind the glass (lighter)
    light = np.where(var > 0.85, 3 + 2 * (var - F32(0.85)) / F32(0.15), 1 + F32(0.6) * var)
    g = F32(0.035) * light * (1 + F32(0.15) * _tex(_SMOOTH, u, v, 8.0))
    blinds = (var > 0.93) & (_fmod(v, F32(0.06)) < F32(0.03))
    g = np.where(blinds, g * F32(1.6), g)
    out = np.empty((c.n, 3), F32)
    out[:, 0] = g * F32(0.92)
    out[:, 1] = g
    out[:, 2] = g * F32(1.08)
    return out


def _sh_frame(c):
    u, v = _wall_uv(c)
    return _scale(c.rgb(_BP_FRAME), 1 + F32(0.04) * c.fade(0.03) * _tex(_FINE, u, v, 80.0))


def _sh_door(c):
    u, v = _wall_uv(c)
    var = c.sc.tri_variant.take(c.t).astype(F32) * F32(1 / 255)
    grain = _tex(_FINE, u * 8, v * F32(0.5), 60.0) * c.fade(0.02)
    return _scale(c.rgb(_BP_DOOR), (F32(0.85) + F32(0.3) * var) * (1 + F32(0.08) * grain))


def _sh_ledge(c):
    u, v = _wall_uv(c)
    k = 1 + F32(0.06) * _tex(_SMOOTH, u, v, 4.0) + F32(0.05) * c.fade(0.03) * _tex(_FINE, u, v, 90.0)
    return _scale(c.rgb(_BP_LEDGE), k)


def _sh_roof(c):
    u, v = _wall_uv(c)
    return _scale(c.rgb(_BP_ROOF), 1 + F32(0.1) * _tex(_SMOOTH, u, v, 3.0))


def _sh_tiles(c):
    u, v = c.hdot(0), -c.z
    yv = v / F32(0.12)
    row = np.floor(yv)
    irow = row.astype(np.int32)
    x = u / F32(0.3) + F32(0.5) * (irow & 1)
    col = np.floor(x)
    edge = ((yv - row) < F32(0.18)).astype(F32) * c.fade(0.12)
    h = _hash01(col.astype(np.int32), irow, c.p(_BP_SEED).astype(np.uint32))
    return _scale(c.rgb(_BP_ROOF), (1 + F32(0.18) * (h - F32(0.5))) * (1 - F32(0.3) * edge))


def _sh_fascia(c):
    """Shop sign boards: a painted board with a line of blocky lettering in a contrasting ink."""
    u, v = _wall_uv(c)
    base = c.rgb(_BP_FASCIA)
    va, vb = c.p(_BP_FASCIA_V0), c.p(_BP_FASCIA_V1)
    bh = (vb - va) * F32(0.5)                       # letter height: half the board
    y = (v - va - bh * F32(0.5)) / bh               # 0..1 inside the lettering line
    cw = bh * F32(0.62)                             # character cell width
    x = (u - c.p(_BP_WIDTH) * F32(0.15)) / cw
    ci = np.floor(x)
    fx = x - ci
    seed = c.p(_BP_SEED).astype(np.uint32) + c.sc.tri_variant.take(c.t).astype(np.uint32) * np.uint32(7919)
    ici = ci.astype(np.int32)
    glyph_cell = (np.floor(fx * F32(4.0)) * 5 + np.floor(np.clip(y, 0, 0.999) * F32(5.0))).astype(np.int32)
    on = _hash01(ici, glyph_cell, seed) > 0.42
    space = _hash01(ici, np.full(c.n, 99, np.int32), seed) < 0.15
    inside = (y >= 0) & (y < 1) & (fx < 0.75) & (x >= 0) & (u < c.p(_BP_WIDTH) * F32(0.85))
    letters = (on & inside & ~space).astype(F32) * c.fade(bh * F32(0.25)) * F32(0.85)
    ink = np.where(base.mean(1, keepdims=True) > 0.3, F32(0.04), F32(0.7))
    return _mix(base, np.broadcast_to(ink, base.shape), letters)


def _sh_pipe(c):
    g = F32(0.035) * (1 + F32(0.1) * _tex(_SMOOTH, c.x + c.y, c.z, 5.0))
    return np.repeat(g[:, None], 3, axis=1)


def _sh_metal(c):
    return _scale(c.rgb(0), 1 + F32(0.08) * _tex(_SMOOTH, c.x + c.y, c.z, 6.0))


def _sh_lamp(c):
    # the lamp head: dark housing, light diffuser on its horizontal faces
    nz = np.abs(c.sc.tri_normal[c.t, 2])
    return np.where((nz > 0.7)[:, None], F32(0.6), c.rgb(0)).astype(F32)


def _sh_sign(c):
    x, y = c.dot(0), c.dot(1)
    kind = c.p(0).astype(np.int32)
    size = c.p(1)
    c1, c2 = c.rgb(2), c.rgb(5)
    r = np.sqrt(x * x + y * y) / size
    rect_r = np.maximum(np.abs(x) / size, np.abs(y) / (size * F32(0.75)))
    # triangle (pointing up, circumradius 1.1 size): distance to the edges relative to the inradius
    tri_r = np.maximum(np.maximum(-y, F32(0.866) * x + F32(0.5) * y), F32(-0.866) * x + F32(0.5) * y) \
        / (F32(0.55) * size)
    rr = np.where(kind <= 1, r, np.where(kind == 2, rect_r, tri_r))
    border = (rr > 0.78)[:, None]
    bar = ((np.abs(y) < 0.12 * size) & (np.abs(x) < 0.55 * size))[:, None]
    arrow = ((np.abs(x) < 0.1 * size) & (np.abs(y) < 0.5 * size))[:, None]
    k = kind[:, None]
    col = np.where(k == 0, np.where(border, c1, np.where(bar, F32(0.03), c2)),
                   np.where(k == 1, np.where(arrow, c2, c1),
                            np.where(k == 2, np.where(border | bar, c2, c1),
                                     np.where(border, c1, c2))))
    return col.astype(F32)


def _sh_bollard(c):
    band = (c.p(4) > 0.5) & (np.abs(-c.z - (c.p(3) - F32(0.15))) < F32(0.04))
    return np.where(band[:, None], F32(0.7), c.rgb(0)).astype(F32)


def _car_local(c):
    return c.dot(0), c.dot(1), c.dot(2)


def _sh_car_paint(c):
    x, y, z = _car_local(c)
    L, W = c.p(3), c.p(4)
    col = c.rgb(0)
    ay = np.abs(y)
    front = x > L / 2 - F32(0.03)
    back = x < -L / 2 + F32(0.03)
    sel = [(z < 0.42, F32(0.04)),
           (front & (z > 0.5) & (z < 0.66) & (ay > W / 2 - 0.5) & (ay < W / 2 - 0.08), F32(0.7)),
           (front & (z > 0.45) & (z < 0.6) & (ay < W / 2 - 0.6), F32(0.03)),
           (back & (z > 0.62) & (z < 0.8) & (ay > W / 2 - 0.45) & (ay < W / 2 - 0.06),
            np.array([0.45, 0.02, 0.02], F32)),
           (front & (z > 0.3) & (z < 0.42) & (ay < 0.26), F32(0.75)),
           (back & (z > 0.3) & (z < 0.42) & (ay < 0.26), np.array([0.75, 0.6, 0.03], F32))]
    for m, value in sel:
        col = np.where(m[:, None], value, col)
    return _scale(col.astype(F32), 1 + F32(0.03) * _tex(_SMOOTH, x, z, 4.0))


def _sh_car_cabin(c):
    x, y, z = _car_local(c)
    belt, roof, cb0, cb1, ct0, ct1 = (c.p(k) for k in range(5, 11))
    f = np.clip((z - belt) / (roof - belt), 0, 1)
    xf = cb1 + (ct1 - cb1) * f
    xb = cb0 + (ct0 - cb0) * f
    n = c.sc.tri_normal[c.t]
    ny = np.abs(n[:, 0] * c.ax(1, 0) + n[:, 1] * c.ax(1, 1) + n[:, 2] * c.ax(1, 2))
    nz = np.abs(n[:, 0] * c.ax(2, 0) + n[:, 1] * c.ax(2, 1) + n[:, 2] * c.ax(2, 2))
    in_z = (z > belt + 0.05) & (z < roof - 0.06)
    side_glass = in_z & (x > xb + 0.12) & (x < xf - 0.1) & (np.abs(x - (xf + xb) / 2) > 0.05)
    end_glass = in_z & (np.abs(y) < c.p(4) / 2 - F32(0.14) - F32(0.16) * f)
    glass = np.where(ny > 0.6, side_glass, end_glass) & (nz < 0.8)
    return np.where(glass[:, None], F32(0.025), c.rgb(0)).astype(F32)


def _sh_tyre(c):
    x, y, z = _car_local(c)
    wr = c.p(12)
    dx = np.abs(x) - c.p(11)
    r2 = dx * dx + (z - wr) ** 2
    hub = (np.abs(y) > c.p(4) / 2 - F32(0.02)) & (r2 < (F32(0.6) * wr) ** 2)
    g = np.where(hub, F32(0.25), F32(0.025))
    return np.repeat(g[:, None], 3, axis=1)


def _sh_bark(c):
    ang = np.arctan2(c.y, c.x) * F32(0.25)
    k = 1 + F32(0.2) * c.fade(0.03) * _tex(_FINE, ang * 3, c.z * F32(0.15), 40.0) \
        + F32(0.1) * _tex(_SMOOTH, ang, c.z, 3.0)
    return _scale(c.rgb(0), k)


def _sh_leaf(c):
    var = c.sc.tri_variant.take(c.t)
    ever = c.p(6) > 0.5
    lut = c.sc._leaf_lut
    col = np.where(ever[:, None], lut[1].take(var, axis=0), lut[0].take(var, axis=0)) * c.rgb(3)
    k = 1 + F32(0.18) * _tex(_SMOOTH, c.x + c.z * F32(0.7), c.y - c.z * F32(0.5), 12.0) \
        + F32(0.12) * c.fade(0.03) * _tex(_FINE, c.x - c.z * F32(0.4), c.y + c.z * F32(0.6), 60.0)
    return _scale(col, k)


def _leaf_colours(season):
    """Per-variant leaf colour LUTs (deciduous, evergreen) at this season, (2, 256, 3)."""
    g = np.random.default_rng(424242)
    green = np.array([0.055, 0.10, 0.025]) * g.uniform(0.7, 1.3, (256, 1)) * g.uniform(0.85, 1.15, (256, 3))
    autumn_choices = np.array([[0.33, 0.22, 0.02], [0.32, 0.10, 0.015], [0.14, 0.07, 0.025],
                               [0.22, 0.16, 0.03]])
    autumn = autumn_choices[g.integers(0, 4, 256)] * g.uniform(0.75, 1.25, (256, 1))
    turn = g.uniform(0.3, 0.75, 256)
    w = np.clip((season - turn + 0.15) / 0.3, 0, 1)[:, None]
    dec = green + (autumn - green) * (w * w * (3 - 2 * w))
    brown = np.array([0.10, 0.06, 0.03])
    late = np.clip((season - 0.85) / 0.15, 0, 1)
    dec = dec + (brown - dec) * late * 0.6
    ever = np.array([0.035, 0.07, 0.03]) * g.uniform(0.75, 1.25, (256, 1)) * (1 - 0.15 * season)
    return np.stack([dec, ever]).astype(np.float32)


_SHADERS = {
    "asphalt": _sh_road, "paving": _sh_paving, "kerb": _sh_kerb, "brick": _sh_brick,
    "stone": _sh_stone, "render": _sh_render, "glass": _sh_glass, "frame": _sh_frame,
    "door": _sh_door, "ledge": _sh_ledge, "roof": _sh_roof, "tiles": _sh_tiles, "metal": _sh_metal,
    "sign": _sh_sign, "bollard": _sh_bollard, "car_paint": _sh_car_paint, "car_cabin": _sh_car_cabin,
    "tyre": _sh_tyre, "bark": _sh_bark, "leaf": _sh_leaf, "fascia": _sh_fascia, "lamp": _sh_lamp,
    "pipe": _sh_pipe,
}
assert set(_SHADERS) == set(MATERIALS)


# ============================================================================================== API
def build_city(config: CityConfig, seed: int) -> City:
    """Lay out and build the static city for ``config`` (deterministic per ``seed``)."""
    if not isinstance(config, CityConfig):
        raise ConfigError(f"build_city expects a CityConfig, got {type(config).__name__}")
    return City(config, seed)


def _street_view_hits(city, scene, n_views=8, size=512, focal=200.0):
    """Surface points seen by side-looking pinhole cameras along the lane (for benchmarks)."""
    o3d = import_open3d()
    rs = scene.raycasting_scene()
    lane = city.lane_xy()
    u, v = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    u, v = (u.ravel() - size / 2) / focal, (v.ravel() - size / 2) / focal
    pts, tris, fps = [], [], []
    for frac in np.linspace(0.05, 0.95, n_views):
        i = int(frac * (len(lane) - 1))
        pos = np.r_[lane[i], city.ground_down(lane[i][None])[0] - 1.8]
        for turn in (-np.pi / 2, np.pi / 2):
            yaw = city.route_heading[i] + turn
            fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
            d = fwd + u[:, None] * right + v[:, None] * np.cross(fwd, right)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            ans = rs.cast_rays(o3d.core.Tensor(np.c_[np.tile(pos, (len(d), 1)), d].astype(np.float32)))
            t = ans["t_hit"].numpy()
            hit = np.isfinite(t)
            pts.append(pos + d[hit] * t[hit, None])
            tris.append(ans["primitive_ids"].numpy()[hit].astype(np.int64))
            fps.append((t[hit] / focal).astype(np.float32))
    return np.concatenate(pts), np.concatenate(tris), np.concatenate(fps)


def _bench(city, scene):
    """Throughput of albedo (1 and 2 threads), ground_down and the Lidar properties."""
    p, t, fp = _street_view_hits(city, scene)
    out = {"albedo_points": int(len(p))}
    for threads in (1, 2):
        scene.threads = threads
        best = None
        for _ in range(3):
            w, c = time.perf_counter(), time.process_time()
            scene.albedo(p, t, footprint=fp)
            w, c = time.perf_counter() - w, time.process_time() - c
            best = (w, c) if best is None or w < best[0] else best
        out[f"albedo_{threads}_threads_Mpts_per_s"] = round(len(p) / best[0] / 1e6, 2)
        out[f"albedo_{threads}_threads_Mpts_per_cpu_s"] = round(len(p) / best[1] / 1e6, 2)
    w = time.perf_counter()
    scene.lidar_reflectance(p, t, np.ones(len(t), np.float32))
    scene.lidar_dropout(t)
    out["lidar_properties_Mpts_per_s"] = round(len(p) / (time.perf_counter() - w) / 1e6, 2)
    xy = p[:200_000, :2]
    w = time.perf_counter()
    city.ground_down(xy)
    out["ground_down_Mpts_per_s"] = round(len(xy) / (time.perf_counter() - w) / 1e6, 2)
    return out


def main(argv=None, prog=None) -> int:
    """``python -m mmn.scene``: build a city, print its statistics and timings (JSON)."""
    ap = argparse.ArgumentParser(prog=prog or "python -m mmn.scene", description=main.__doc__)
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small", "full"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--season", type=float, default=0.0)
    ap.add_argument("--save", default=None, help="write the traversal-0 scene to this .npz")
    ap.add_argument("--bench", action="store_true",
                    help="also time albedo / ground_down on the hits of 16 street views")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    city = build_city(CityConfig.preset(args.preset), args.seed)
    t1 = time.perf_counter()
    scene = city.scene(0, args.season, 0)
    t2 = time.perf_counter()
    counts = np.bincount(scene.tri_class, minlength=len(classes.NAMES))
    report = {"preset": args.preset, "seed": args.seed, "build_city_s": round(t1 - t0, 3),
              "scene_s": round(t2 - t1, 3),
              **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in city.stats.items()},
              "scene_triangles": len(scene), "parked_cars": scene.info["parked_cars"],
              "triangles_per_class": {classes.NAMES[i]: int(c) for i, c in enumerate(counts) if c}}
    if args.bench:
        report["bench"] = _bench(city, scene)
    print(json.dumps(report, indent=1))
    if args.save:
        scene.save(args.save)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
