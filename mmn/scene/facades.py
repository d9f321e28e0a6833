"""Building architecture: per-building styles, facades, bay windows and roofs.

:func:`_building_style` draws a building's random architecture and materials (its ``params``
feed the building's texture instance; the ``_BP_*`` constants index them, and the shaders read
them). :func:`_facade` builds one face of a building (windows, doors, shop fronts, ledges,
balconies... where it faces a street, a plain wall otherwise) and :func:`_roof` its roof and
floor, all in the face's local frame (u along the face, v up, d out of it) through :class:`_Parts`.
"""

from __future__ import annotations

import math

import numpy as np

from .materials import C, M
from .mesh import _boxes, _frame_to_world, _quads_to_tris


class _Style:
    """A building's drawn architecture (attributes set by :func:`_building_style`)."""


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
    """One value of a list of (value, weight) pairs, drawn by weight."""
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
