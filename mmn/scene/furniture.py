"""Street furniture and trees: lamp posts, sign posts, bollards, and trees with their foliage.

:func:`place_furniture_and_trees` places them along the sidewalks near the route, builds lamps,
signs, bollards, trunks and branches into the static mesh, and gathers the trees' leaf clusters
into a :class:`Foliage`, kept apart because which clusters are present depends on the season
(:func:`_leaf_drop`).
"""

from __future__ import annotations

import math

import numpy as np

from ..utils import rng as make_rng
from .materials import C, M
from .mesh import UP, _boxes, _normals, _quads_to_tris, _tubes


def place_furniture_and_trees(config, seed: int, network, surface, mesh, inst):
    """Trees, lamp posts, sign posts and bollard groups on the sidewalks near the route.

    Objects keep clear of the kerb, the building line and each other.

    Args:
        config: the :class:`CityConfig`.
        seed: the city seed (random stream ``("city", "furniture")``).
        network: the :class:`~mmn.scene.streets.StreetNetwork`.
        surface: the :class:`~mmn.scene.terrain.GroundSurface` (objects stand on it).
        mesh, inst: the city's :class:`~mmn.scene.mesh._Mesh` and
            :class:`~mmn.scene.mesh._Instances`; trunks, branches and the furniture are appended
            to them.

    Returns:
        (foliage, counts): the trees' :class:`Foliage` and the numbers of trees, lamps, signs,
        bollards and leaf clusters.
    """
    cfg = config
    g = make_rng(seed, "city", "furniture")
    site = _Site(config, network, surface, mesh, inst, dict(V=[], tree=[], persist=[], variant=[]))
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

    for st in network.streets:
        for side in (1, -1):
            sw = st.sidewalk[side]
            # trees
            if st.trees and sw >= 2.8:
                s = g.uniform(2, 10)
                while s < st.length:
                    p, tg, nl = st.at(np.array([s]))
                    pos = p[0] + side * nl[0] * (st.hw + min(1.4, sw / 2))
                    if _sidewalk_ok(site, pos, 0.6) and free(pos, 2.0):
                        _add_tree(site, pos, side * nl[0], g)
                        taken.append((pos[0], pos[1], 2.0))
                        n_trees += 1
                    s += g.uniform(*cfg.tree_spacing_m)
            # lamp posts near the kerb, arm over the road
            s = g.uniform(0, cfg.lamp_spacing_m[1])
            while s < st.length:
                p, tg, nl = st.at(np.array([s]))
                pos = p[0] + side * nl[0] * (st.hw + 0.55)
                if _sidewalk_ok(site, pos, 0.35) and free(pos, 1.0):
                    _add_lamp(site, pos, -side * nl[0], g)
                    taken.append((pos[0], pos[1], 1.0))
                    n_lamps += 1
                s += g.uniform(*cfg.lamp_spacing_m)
            # sign posts
            n = g.poisson(cfg.signs_per_100m * st.length / 100)
            for s in np.sort(g.uniform(0, st.length, n)):
                p, tg, nl = st.at(np.array([s]))
                pos = p[0] + side * nl[0] * (st.hw + g.uniform(0.4, 0.8))
                if _sidewalk_ok(site, pos, 0.3) and free(pos, 0.8):
                    _add_sign(site, pos, tg[0], -side * nl[0], g)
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
                ok = [_sidewalk_ok(site, q, 0.2) and free(q, 0.4) for q in pos]
                if all(ok):
                    _add_bollards(site, pos, g)
                    taken.extend((q[0], q[1], 0.4) for q in pos)
                    n_bollards += k
    leaf = site.leaf
    for key in ("V", "tree", "persist", "variant"):
        leaf[key] = (np.concatenate(leaf[key]) if leaf[key]
                     else np.zeros((0, 7, 3) if key == "V" else (0,)))
    counts = dict(trees=n_trees, lamps=n_lamps, signs=n_signs, bollards=n_bollards,
                  leaf_clusters=len(leaf["tree"]))
    return Foliage(leaf["V"], leaf["tree"], leaf["persist"], leaf["variant"]), counts


class _Site:
    """What the furniture is placed into: the street network and ground it stands on, the city's
    mesh and texture instances, and the leaf clusters gathered so far (lists per key)."""

    def __init__(self, config, network, surface, mesh, inst, leaf):
        self.config, self.network, self.surface = config, network, surface
        self.mesh, self.inst, self.leaf = mesh, inst, leaf


def _sidewalk_ok(site, pos, clearance):
    """True where an object of this clearance (m) fits on the sidewalk near the route: off the
    road, inside the building line."""
    f = site.network.fields(pos[None])
    return bool(f["road"][0] >= clearance and f["frontage"][0] <= -clearance
                and site.network.near_route(pos, site.config.build_radius_m)[0])


def _ground3(site, xy):
    """Points (N, 2) -> (N, 3) on the ground surface."""
    xy = np.atleast_2d(xy)
    return np.c_[xy, -site.surface.height_up(xy)]


def _add_lamp(site, pos, to_road, g):
    """A lamp post at pos with its arm and lamp head over the road (direction ``to_road``)."""
    base = _ground3(site, pos)[0]
    h = g.uniform(5.0, 8.0)
    r = g.uniform(0.09, 0.15)
    colour = [(0.03, 0.03, 0.035), (0.02, 0.05, 0.03), (0.12, 0.12, 0.12)][g.integers(0, 3)]
    inst = site.inst.add(base, np.stack([np.r_[to_road, 0], np.r_[to_road[1], -to_road[0], 0], UP]),
                         list(colour) + [int(g.integers(0, 2 ** 20))])
    top = base + UP * h
    V, T, _ = _tubes(base[None] - UP * 0.2, top[None], r, r * 0.6, 8)
    site.mesh.add(V, T, C["pole"], M["metal"], inst)
    arm_end = top + np.r_[to_road, 0] * g.uniform(0.8, 1.6) + UP * 0.1
    V, T, _ = _tubes(top[None] - UP * 0.3, arm_end[None], 0.045, 0.035, 6)
    site.mesh.add(V, T, C["pole"], M["metal"], inst)
    lo = np.array([-0.3, -0.13, -0.08])
    hi = np.array([0.3, 0.13, 0.08])
    V, T, _ = _boxes(lo, hi)
    d = np.r_[to_road, 0]
    e = np.r_[to_road[1], -to_road[0], 0]
    V = arm_end + V[:, :1] * d + V[:, 1:2] * e + V[:, 2:3] * UP
    site.mesh.add(V, T, C["pole"], M["lamp"], inst)


def _add_sign(site, pos, along, to_road, g):
    """A sign post at pos: a pole and a round, rectangular or triangular plate facing the road or
    along the street."""
    base = _ground3(site, pos)[0]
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
    inst_plate = site.inst.add(centre, np.stack([right, UP, facing]),
                               [kind, size, *colours[kind], int(g.integers(0, 2 ** 20))])
    inst_post = site.inst.add(base, np.stack([right, facing, UP]), [0.35, 0.35, 0.36, 1])
    V, T, _ = _tubes(base[None] - UP * 0.2, top[None], 0.04, 0.04, 6)
    site.mesh.add(V, T, C["pole"], M["metal"], inst_post)
    # the plate: a thin prism, front face material "sign", edge and back "metal"
    if kind in (0, 1):
        ang = np.arange(16) * (2 * np.pi / 16)
        poly = np.stack([np.cos(ang), np.sin(ang)], 1) * size
    elif kind == 2:
        poly = np.array([[-1, -0.75], [1, -0.75], [1, 0.75], [-1, 0.75]]) * size
    else:
        ang = np.pi / 2 + np.arange(3) * 2 * np.pi / 3
        poly = np.stack([np.cos(ang), np.sin(ang)], 1) * size * 1.1
    _add_plate(site, centre, right, facing, poly, 0.02, inst_plate, inst_post)


def _add_plate(site, centre, right, facing, poly, thick, inst, inst_back):
    """A thin prism: the front face painted (material "sign"), edges and back bare metal."""
    up = UP
    n = len(poly)
    front = centre + poly[:, :1] * right + poly[:, 1:2] * up
    back = front - facing * thick
    Vf = np.concatenate([centre[None], front])
    Tf = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], 1)
    site.mesh.add(Vf, Tf, C["sign"], M["sign"], inst)
    Vb = np.concatenate([(centre - facing * thick)[None], back])
    site.mesh.add(Vb, Tf[:, [0, 2, 1]], C["sign"], M["metal"], inst_back)
    k = np.arange(n)
    Q = np.stack([front[k], front[(k + 1) % n], back[(k + 1) % n], back[k]], 1)
    V, T, _ = _quads_to_tris(Q)
    site.mesh.add(V, T, C["sign"], M["metal"], inst_back)


def _add_bollards(site, pos, g):
    """A group of bollards at positions pos (k, 2), one style for the group."""
    base = _ground3(site, pos)
    h = g.uniform(0.85, 1.1)
    r = g.uniform(0.07, 0.11)
    colour = [(0.03, 0.03, 0.03), (0.25, 0.25, 0.25), (0.02, 0.06, 0.03)][g.integers(0, 3)]
    inst = site.inst.add(base[0], np.eye(3), list(colour) + [h, float(g.random() < 0.7)])
    V, T, _ = _tubes(base - UP * 0.1, base + UP * h, r, r * 0.9, 8)
    site.mesh.add(V, T, C["bollard"], M["bollard"], inst)


def _add_tree(site, pos, outward, g):
    """Trunk and branches (static) and the crown's leaf clusters (filtered by season later)."""
    cfg = site.config
    base = _ground3(site, pos)[0]
    f = site.network.fields(pos[None])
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
    inst = site.inst.add(base, np.stack([np.r_[outward, 0], np.r_[outward[1], -outward[0], 0], UP]),
                         [*bark, *tint, float(evergreen), int(g.integers(0, 2 ** 20))])
    lean = np.r_[g.normal(0, 0.05, 2), 0]
    top = base + UP * (trunk_h + rv * 0.6) + lean * trunk_h
    V, T, _ = _tubes(base[None] - UP * 0.15, top[None], r_trunk, r_trunk * 0.6, 8)
    site.mesh.add(V, T, C["tree_trunk"], M["bark"], inst)
    # branches from the trunk top into the crown
    nb = int(g.integers(4, 8))
    start = top[None] - UP * g.uniform(0.0, rv * 0.5, nb)[:, None]
    az = g.uniform(0, 2 * np.pi, nb)
    el = g.uniform(0.3, 1.1, nb)
    dirs = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), -np.sin(el)], 1)
    length = g.uniform(0.6, 0.95, nb) * r_crown
    V, T, _ = _tubes(start, start + dirs * length[:, None], r_trunk * 0.35, 0.02, 5, cap_top=False)
    site.mesh.add(V, T, C["tree_trunk"], M["bark"], inst)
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
    site.leaf["V"].append(Vc)
    site.leaf["tree"].append(np.full(n, inst, np.int32))
    site.leaf["persist"].append(np.ones(n, np.float32) * 2.0 if evergreen
                                else g.random(n).astype(np.float32))
    site.leaf["variant"].append(g.integers(0, 256, n).astype(np.uint8))


class Foliage:
    """The leaf clusters of every tree, kept apart from the static mesh: which are present
    depends on the season (:meth:`at_season`).

    Arrays per cluster: ``V`` (n, 7, 3) vertices (a centre and three leaves fanning out from it),
    ``tree`` (n,) int32 the tree's texture instance, ``persist`` (n,) float32 (a cluster is present
    while it is at least :func:`_leaf_drop` of the season; 2 for evergreens), ``variant`` (n,)
    uint8, ``normal`` (n, 3, 3) float32 the leaves' normals.
    """

    # the three leaf triangles of a cluster, as indices into its 7 vertices
    FAN = np.array([[0, 1, 2], [0, 3, 4], [0, 5, 6]])

    def __init__(self, V, tree, persist, variant):
        self.V, self.tree, self.persist, self.variant = V, tree, persist, variant
        fan = self.FAN
        self.normal = _normals(V.reshape(-1, 3), (np.arange(len(V))[:, None, None] * 7
                                                  + fan[None]).reshape(-1, 3)).reshape(-1, 3, 3)

    def at_season(self, season):
        """The clusters present at ``season`` (0 summer ... 1 winter).

        Returns:
            (keep, V, T): the (n,) mask of present clusters, their vertices (7 per cluster,
            flattened) and their triangles (3 per cluster) indexing those vertices.
        """
        keep = self.persist >= _leaf_drop(season)
        nc = int(keep.sum())
        fan = self.FAN
        leaf_V = self.V[keep].reshape(-1, 3)
        leaf_T = (np.arange(nc)[:, None, None] * 7 + fan[None]).reshape(-1, 3)
        return keep, leaf_V, leaf_T


def _leaf_drop(season):
    """Clusters with persistence below this are gone: 0 in summer, 0.93 in winter (monotone)."""
    x = np.clip((season - 0.3) / 0.7, 0.0, 1.0)
    return 0.93 * x * x * (3 - 2 * x)
