"""The ground mesh: road pieces, the road / kerb / sidewalk height field and the kerb faces.

:func:`make_road_pieces` adds the texture instances of the streets (4 m pieces carrying lane
markings, slab joints and kerb blocks) and returns the :class:`RoadPieces` that map a ground point
to its piece. :func:`build_ground` builds the ground near the route as one grid cut along the
kerb line (:func:`_split_by_level`) into road, kerb stones and sidewalk, with the vertical kerb
faces between road and sidewalk.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import distance_transform_edt

from ..utils import rng as make_rng
from .materials import C, M
from .mesh import UP, _quads_to_tris


class RoadPieces:
    """The road pieces' texture instances: street i's pieces are instances ``offsets[i]`` on, one
    per ``length`` metres of its centreline."""

    def __init__(self, offsets, length):
        self.offsets = offsets        # first texture instance of each street
        self.length = length          # m of street per piece

    def of(self, network, xy):
        """The texture instance (road piece) of the nearest street at points (N, 2), int32."""
        f = network.fields(xy)
        st_idx = np.maximum(f["street"], 0)
        offs = np.array(self.offsets)
        npieces = np.array([int(math.ceil(st.length / self.length)) for st in network.streets])
        k = np.clip((f["s"] // self.length).astype(int), 0, npieces[st_idx] - 1)
        return (offs[st_idx] + k).astype(np.int32)


def make_road_pieces(network, seed: int, inst) -> RoadPieces:
    """Texture instances of roads, kerbs and sidewalks: 4 m pieces of each street (frames for
    lane markings, slab joints and kerb blocks).

    Args:
        network: the :class:`~mmn.scene.streets.StreetNetwork`.
        seed: the city seed (random stream ``("city", "road_pieces")``).
        inst: the city's :class:`~mmn.scene.mesh._Instances`; the pieces are appended to it.

    Returns:
        The :class:`RoadPieces` (which instance each street's pieces start at).
    """
    g = make_rng(seed, "city", "road_pieces")
    piece_len = 4.0
    offsets = []
    for i, st in enumerate(network.streets):
        offsets.append(len(inst.origin))
        n = int(math.ceil(st.length / piece_len))
        s0 = np.arange(n) * piece_len
        p0, _, _ = st.at(s0)
        p1, _, _ = st.at(np.minimum(s0 + piece_len, st.length))
        mid, _, _ = st.at(s0 + piece_len / 2)
        chord = p1 - p0
        chord /= np.maximum(np.linalg.norm(chord, axis=1, keepdims=True), 1e-9)
        # markings stop where another street's corridor (and kerb fillet) begins
        junction = np.zeros(n, bool)
        for j, other in enumerate(network.streets):
            if j == i:
                continue
            m = other.near_mask(mid, other.hw + network.kerb_radius + 3)
            if m.any():
                d, _, _ = other.project(mid[m])
                junction[np.flatnonzero(m)[d < other.hw + network.kerb_radius + 1.0]] = True
        centre = st.width >= 6.0 and g.random() < 0.9
        edge = g.random() < 0.75
        dash, gap = (3.0, 6.0) if g.random() < 0.6 else (2.0, 4.0)
        phase = g.uniform(0, dash + gap)
        slab = g.choice([0.45, 0.6, 0.75, 0.9])
        slab_b = slab if g.random() < 0.5 else slab * 0.75
        kerb_block = g.choice([0.9, 1.0, 1.2])
        tone = g.uniform(0.85, 1.15)
        pave = np.array([0.30, 0.28, 0.25]) * g.uniform(0.75, 1.25) * g.uniform(0.9, 1.1, 3)
        piece_seed = g.integers(0, 2 ** 20)
        for k in range(n):
            on = not junction[k]
            ax = np.array([[chord[k, 0], chord[k, 1], 0.0], [chord[k, 1], -chord[k, 0], 0.0], UP])
            inst.add([p0[k, 0], p0[k, 1], 0.0], ax,
                     [s0[k], st.hw, float(on and centre), dash, dash + gap, phase, slab,
                      slab_b, kerb_block, tone, pave[0], pave[1], pave[2], piece_seed,
                      float(on and edge)])
    return RoadPieces(offsets, piece_len)


def build_ground(config, network, surface, occupancy, pieces, mesh) -> int:
    """The ground as one height field: a grid cut exactly along the kerb line (level 0 of the
    road distance field) into road and raised sidewalk, with vertical kerb faces between them
    and a kerb-stone strip on the sidewalk side.

    Only cells near the route and not hidden under buildings are built.

    Args:
        config: the :class:`CityConfig`.
        network: the :class:`~mmn.scene.streets.StreetNetwork`.
        surface: the :class:`~mmn.scene.terrain.GroundSurface`.
        occupancy: the building footprints (:class:`~mmn.scene.mesh._Raster`).
        pieces: the :class:`RoadPieces` (each ground triangle's texture instance).
        mesh: the city's :class:`~mmn.scene.mesh._Mesh`; the ground is appended to it.

    Returns:
        The number of ground cells built.
    """
    cfg = config
    h = cfg.ground_cell_m
    lo, hi = network.bbox()
    nx = int(math.ceil((hi[0] - lo[0]) / h)) + 1
    ny = int(math.ceil((hi[1] - lo[1]) / h)) + 1
    # distance to the route on the grid (EDT of the rasterised route)
    mask = np.ones((nx, ny), bool)
    ij = np.round((network.route_xy - lo) / h).astype(int)
    mask[ij[:, 0], ij[:, 1]] = False
    dist = distance_transform_edt(mask) * h
    keep_v = dist <= cfg.build_radius_m + 8.0
    cell = keep_v[:-1, :-1] & keep_v[1:, :-1] & keep_v[:-1, 1:] & keep_v[1:, 1:]
    ci, cj = np.nonzero(cell)
    # drop cells hidden under buildings
    c00 = lo + np.stack([ci, cj], 1) * h
    hidden = np.ones(len(ci), bool)
    for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
        hidden &= occupancy.test(c00 + np.array([di, dj]) * h)
    ci, cj = ci[~hidden], cj[~hidden]
    used = np.zeros((nx, ny), bool)
    for di, dj in ((0, 0), (1, 0), (0, 1), (1, 1)):
        used[ci + di, cj + dj] = True
    ui, uj = np.nonzero(used)
    vid = np.full((nx, ny), -1, np.int64)
    vid[ui, uj] = np.arange(len(ui))
    P = lo + np.stack([ui, uj], 1) * h
    f = network.fields(P)
    road = np.minimum(f["road"], 1e3)
    attrs = np.c_[P, road, f["hw"]]                    # x, y, road distance, half width
    v00, v10 = vid[ci, cj], vid[ci + 1, cj]
    v01, v11 = vid[ci, cj + 1], vid[ci + 1, cj + 1]
    tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    cell_piece = pieces.of(network, lo + (np.stack([ci, cj], 1) + 0.5) * h)
    parent = np.concatenate([np.arange(len(ci))] * 2)
    road_t, side_t, seg, road_p, side_p, seg_p = _split_by_level(attrs[tris], 2, 0.0, parent)
    kerb_t, walk_t, _, kerb_p, walk_p, _ = _split_by_level(side_t, 2, cfg.kerb_width_m, side_p)
    for tri_a, par, on_road, cls_, mat in ((road_t, road_p, True, C["road"], M["asphalt"]),
                                          (kerb_t, kerb_p, False, C["kerb"], M["kerb"]),
                                          (walk_t, walk_p, False, C["sidewalk"], M["paving"])):
        if len(tri_a) == 0:
            continue
        flat = tri_a.reshape(-1, 4)
        up = surface.terrain.up(flat[:, :2])
        if on_road:
            up = up + surface.camber(flat[:, 2], flat[:, 3])
        else:
            up = up + surface.kerb_height
        V = np.c_[flat[:, :2], -up]
        mesh.add(V, np.arange(len(flat)).reshape(-1, 3), cls_, mat, cell_piece[par])
    # vertical kerb faces along the kerb line
    if len(seg):
        a, b = seg[:, 0, :2], seg[:, 1, :2]
        ta, tb = surface.terrain.up(a), surface.terrain.up(b)
        kh = surface.kerb_height
        Q = np.stack([np.c_[a, -ta], np.c_[b, -tb], np.c_[b, -tb - kh], np.c_[a, -ta - kh]], 1)
        V, T, own = _quads_to_tris(Q)
        mesh.add(V, T, C["kerb"], M["kerb"], cell_piece[seg_p][own])
    return int(len(ci))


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
