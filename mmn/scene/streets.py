"""The route and the street network: :class:`Street`, route sampling and :func:`plan_route`.

:func:`plan_route` lays out the driving route (straight streets joined by 90 degree turns with a
smooth arc, one gently curving street in the larger presets, no part of it near another), extends
the route streets past their junctions and adds cross streets at block spacing. Its product, the
:class:`StreetNetwork`, holds the route (centreline, arc length, heading, driving lane), the streets
and junctions, and the indexes behind the queries that need only them: :meth:`StreetNetwork.fields`
(signed distances to the kerb and the building line, the nearest street's frame),
:meth:`StreetNetwork.near_route` and :meth:`StreetNetwork.bbox`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ConfigError
from ..utils import rng as make_rng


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
        self.trees = False

    def near_mask(self, q, margin):
        """True for points q (N, 2) inside the street's bounding box grown by ``margin``."""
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
    """Unit vector of heading psi (NED yaw)."""
    return np.array([math.cos(psi), math.sin(psi)])


def _right(psi):
    """Unit vector to the right of heading psi."""
    return np.array([-math.sin(psi), math.cos(psi)])


def _sample_straight(p0, psi, length, step):
    """Points and headings every ``step`` (or less) along a straight of ``length`` from p0."""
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


class StreetNetwork:
    """The route and the street network around it, with the indexes that answer street queries.

    Attributes: ``route_xy`` (M, 2) dense route centreline (north, east) in driving order,
    ``route_s`` (M,) its arc length, ``route_heading`` (M,) yaw (rad, NED), ``lane_xy`` (M, 2) the
    driving lane's centre, ``junctions`` (turns, then crossings of cross streets), ``streets``
    (list of :class:`Street`), ``kerb_radius`` (kerb fillet radius at junctions), the KD-trees of
    the route and the lane, and the street cell map and junction index behind :meth:`fields`.
    Built by :func:`plan_route`; not changed afterwards.
    """

    def __init__(self, config, route_xy, route_s, route_heading, route_tree, junctions, streets,
                 corners, kerb_radius):
        self.config = config
        self.kerb_radius = kerb_radius
        self.route_xy = route_xy
        self.route_s = route_s
        self.route_heading = route_heading
        self.route_tree = route_tree
        self.lane_xy = self.route_xy + float(config.lane_offset_m) * np.stack(
            [np.sin(self.route_heading), -np.cos(self.route_heading)], 1)
        self.lane_tree = cKDTree(self.lane_xy)
        self.junctions = junctions
        self.streets = streets
        self._index_streets(streets, corners)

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

    def near_route(self, xy, radius):
        """True where points (N, 2) lie within ``radius`` (m) of the route centreline."""
        d, _ = self.route_tree.query(np.atleast_2d(xy), k=1, distance_upper_bound=radius + 1)
        return d <= radius

    def bbox(self):
        """(lo, hi) corners of the area the city is built in: the streets and the route plus a margin."""
        m = self.config.stub_length_m + self.config.build_radius_m + 30
        lo = np.min([st.bbox[:2] for st in self.streets], axis=0)
        hi = np.max([st.bbox[2:] for st in self.streets], axis=0)
        lo = np.minimum(lo, self.route_xy.min(0)) - m * 0.5
        hi = np.maximum(hi, self.route_xy.max(0)) + m * 0.5
        return lo, hi


def plan_route(config, seed: int, kerb_radius: float) -> StreetNetwork:
    """Lay out the route through a street grid and the streets along and across it.

    Args:
        config: the (validated) :class:`CityConfig`.
        seed: the city seed (random streams ``("city", "route", attempt)`` and ``("city", "streets")``).
        kerb_radius: the kerb fillet radius at junctions (m); turn arcs are this plus half the road.

    Returns:
        The :class:`StreetNetwork`.
    """
    step = 0.25
    for attempt in range(200):
        g = make_rng(seed, "city", "route", attempt)
        ok = _try_route(config, kerb_radius, g, step)
        if ok:
            break
    else:  # pragma: no cover - the search always succeeds for sane configs
        raise ConfigError("could not lay out a non-overlapping route; lower route_clearance_m")
    route_xy = ok["xy"]
    route_heading = ok["psi"]
    route_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route_xy, axis=0), axis=1))])
    route_tree = cKDTree(route_xy)
    streets, corners, junctions = _make_streets(config, ok, route_xy, route_heading, route_s, route_tree,
                                                make_rng(seed, "city", "streets"))
    return StreetNetwork(config, route_xy, route_s, route_heading, route_tree, junctions, streets, corners,
                         kerb_radius)


def _try_route(cfg, kerb_radius, g, step):
    """One random attempt at a route: streets joined by 90 degree turns, no self-overlap.

    Returns None when the attempt runs into itself (the caller retries with another stream).
    """
    total = float(cfg.route_length_m)
    psi = float(g.uniform(0, 2 * np.pi))
    psi0 = psi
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
        if pts and not _clear(P, pts, cfg.route_clearance_m, 60.0):
            return None
        a_idx = max(n_pts - 1, 0)
        append(P, S)
        streets.append(dict(a=a_idx, b=n_pts, width=w, curve=curve is not None))
        done += length
        psi, pos = float(S[-1]), P[-1]
        if last:
            break
        w_next = float(g.uniform(*cfg.road_width_m))
        radius = float(np.clip(kerb_radius + max(w, w_next) / 2, 8.0, 12.0))
        turn = float(g.choice([-1.0, 1.0]))
        if cfg.meander and abs(_wrap_angle(psi + turn * np.pi / 2 - psi0)) > np.pi / 2 + 0.7:
            turn = -turn   # back towards the start heading: a staircase never runs into itself
        for _ in range(2):
            Pa, Sa = _sample_arc(pos, psi, radius, turn * np.pi / 2, step)
            if _clear(Pa, pts, cfg.route_clearance_m, 60.0):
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


def _wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _clear(P, previous, clearance, skip_recent):
    """True when no point of P comes within ``clearance`` of the route laid so far, leaving out
    its last ``skip_recent + clearance`` metres (where P joins it)."""
    prev = np.concatenate(previous)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(prev, axis=0), axis=1))])
    old = prev[s < s[-1] - skip_recent - clearance]
    if len(old) == 0:
        return True
    d, _ = cKDTree(old).query(P, k=1)
    return bool(d.min() >= clearance)


def _make_streets(cfg, plan, xy, psi, route_s, route_tree, g):
    """Route streets extended past the junctions, plus cross streets along them.

    Returns:
        (streets, corners, junctions): the :class:`Street` list, the kerb fillet corners
        (junction centre, axes, half widths, corner signs) and the junctions (the turns of
        ``plan``, then one per cross street crossing).
    """
    stub = cfg.stub_length_m
    juncs = plan["junctions"]
    crossings = []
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
        s_route = route_s[a:b]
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
                    L = _arm_length(c, direction, stub, route_tree, route_s)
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
                    crossings.append(dict(xy=c, radius=0.0, turn=0.0, street_in=-1,
                                          street_out=-1))
            pos += g.uniform(*cfg.block_length_m)
    return streets, corners, juncs + crossings


def _arm_length(c, direction, stub, route_tree, route_s):
    """How far a cross street can run from c before it comes near another part of the route."""
    s = np.arange(0.0, stub + 1.0, 1.0)
    pts = c[None] + s[:, None] * direction[None]
    d_route, idx = route_tree.query(pts)
    # distance along the route from the crossing point: ignore the part of the route at c
    s_c = route_s[route_tree.query(c)[1]]
    far = np.abs(route_s[idx] - s_c) > 60.0
    bad = far & (d_route < 30.0)
    if bad.any():
        return float(max(s[np.argmax(bad)] - 10.0, 0.0))
    return float(stub)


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
    """Drop polyline vertices within ``eps`` of the previous one."""
    keep = np.r_[True, np.linalg.norm(np.diff(P, axis=0), axis=1) > eps]
    return P[keep]
