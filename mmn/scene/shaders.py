"""Material shaders: the albedo of a surface point, one function per material.

A shader takes a :class:`_Ctx` (points relative to their texture instance's origin, the instance
parameters on demand, the pixel footprint) and returns linear RGB (n, 3) float32; ``_sh_<name>``
shades material ``<name>`` and ``_SHADERS`` maps every material of :data:`MATERIALS` to its
shader. :func:`_leaf_colours` gives the season's leaf colour tables, :func:`_street_st` and
:func:`_marking` the street frame and road paint (the Lidar reflectance reads them too).
"""

from __future__ import annotations

import numpy as np

from .facades import (_BP_COURSE, _BP_DOOR, _BP_FASCIA, _BP_FASCIA_V0, _BP_FASCIA_V1, _BP_FRAME,
                      _BP_JOINT, _BP_LEDGE, _BP_ROOF, _BP_SEED, _BP_UNIT, _BP_VAR, _BP_WALL,
                      _BP_WIDTH)
from .materials import _FINE, _SMOOTH, MATERIALS, _fade, _hash01, _tex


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
    """rgb (n, 3) times k (n,), in place."""
    rgb *= k[:, None]
    return rgb


def _mix(a, b, w):
    """a + (b - a) w per row."""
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
    """Coordinates in the car frame (x forward, y left, z up)."""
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
