"""Mesh construction: the accumulators and the primitive shapes every part of the city is made of.

:class:`_Mesh` gathers triangle soup with a class, material, texture instance and variant per
triangle; :class:`_Instances` gathers texture instances (a frame and float parameters). The shape
helpers return vertices, triangles and the owner of each triangle: boxes, tubes (truncated cones),
extruded profiles and quads. :func:`_frame_to_world` maps facade-local coordinates to the world,
:func:`_normals` gives triangle normals and :class:`_Raster` is the occupancy raster of building
footprints.
"""

from __future__ import annotations

import numpy as np

from .materials import N_PARAMS


UP = np.array([0.0, 0.0, -1.0])  # NED: up is -z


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
        """True where points (N, 2) fall in an occupied cell (False outside the raster)."""
        ij, inside = self._ij(xy)
        out = np.zeros(len(ij), bool)
        out[inside] = self.grid[ij[inside, 0], ij[inside, 1]]
        return out

    def mark_quad(self, corners, shrink):
        """Mark the cells of the parallelogram A, B, C, D (corners), shrunk by ``shrink`` (m) on
        every side."""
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
