"""Building lots: where the terraces along the streets stand, and each building's placement.

:func:`place_buildings` walks the building line of every street near the route and fits lots
onto it (:func:`_try_lot`); :func:`_add_building` gives a lot its footprint, texture instance,
faces and roof (the architecture is :mod:`mmn.scene.facades`).
"""

from __future__ import annotations

import numpy as np

from ..utils import rng as make_rng
from .facades import _building_style, _facade, _roof
from .mesh import UP, _Raster


def place_buildings(config, seed: int, network, surface, mesh, inst):
    """Terraces of buildings along both sides of every street, near the route.

    Lots of random width, depth and setback follow each other along the building line, with
    occasional gaps; a lot is shortened where it would run onto another street's sidewalk or into
    another building, skipped where it cannot start.

    Args:
        config: the :class:`CityConfig`.
        seed: the city seed (random stream ``("city", "buildings")``; each building then draws
            its style from its own seed).
        network: the :class:`~mmn.scene.streets.StreetNetwork`.
        surface: the :class:`~mmn.scene.terrain.GroundSurface` (buildings stand on it).
        mesh, inst: the city's :class:`~mmn.scene.mesh._Mesh` and
            :class:`~mmn.scene.mesh._Instances`; the buildings are appended to them.

    Returns:
        (occupancy, n_buildings): the building footprints (:class:`~mmn.scene.mesh._Raster`, the
        ground is not built under them) and the number of buildings.
    """
    cfg = config
    site = _Site(config, network, surface, _Raster(network.bbox(), 0.5), mesh, inst)
    g = make_rng(seed, "city", "buildings")
    n_buildings = 0
    for si, st in enumerate(network.streets):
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
                placed, s_next = _try_lot(site, st, side, s, width, depth, setback, style_seed)
                s = s_next
                n_buildings += int(placed)
    return site.occupancy, n_buildings


class _Site:
    """What the buildings are placed into: the street network and ground they stand on, the
    footprints placed so far and the city's mesh and texture instances."""

    def __init__(self, config, network, surface, occupancy, mesh, inst):
        self.config, self.network, self.surface = config, network, surface
        self.occupancy, self.mesh, self.inst = occupancy, mesh, inst


def _try_lot(site, st, side, s, width, depth, setback, style_seed):
    """Fit a building lot starting near arc length s.

    Returns (placed, next s): the lot may be shortened where it would run onto another street's
    sidewalk or into another building; where it cannot start, s moves to the next free spot.
    """
    cfg = site.config
    off = st.hw + st.sidewalk[side] + setback
    ss = s + np.arange(0.25, width + 0.01, 0.5)
    p, tg, nl = st.at(ss)
    front = p + side * off * nl
    inward = side * nl                   # from the street towards the building's back
    depths = np.array([0.35, 0.5 * depth, depth - 0.35])
    samples = (front[:, None, :] + depths[None, :, None] * inward[:, None, :]).reshape(-1, 2)
    f = site.network.fields(samples)["frontage"].reshape(len(ss), 3)
    occ = site.occupancy.test(samples).reshape(len(ss), 3)
    near = site.network.near_route(front, cfg.build_radius_m)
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
    _add_building(site, st, side, A, B, d, style_seed)
    return True, s1


def _add_building(site, st, side, A, B, depth, style_seed):
    """One building on the lot A..B (its front along the building line), ``depth`` deep: its
    footprint, texture instance, four faces and roof."""
    g = np.random.default_rng(style_seed)
    eu2 = (B - A) / np.linalg.norm(B - A)
    en2 = -side * np.array([eu2[1], -eu2[0]])       # outward: towards the street
    W = float(np.linalg.norm(B - A))
    corners = np.array([A, B, B - depth * en2, A - depth * en2])
    site.occupancy.mark_quad(corners, shrink=0.6)
    ground = site.surface.height_up(corners)
    base = float(max(ground[0], ground[1]))          # ground floor level: the higher front corner
    bottom = float(ground.min()) - base - 0.4          # walls go below the ground everywhere
    style = _building_style(g, site.config, W)
    eu = np.array([eu2[0], eu2[1], 0.0])
    en = np.array([en2[0], en2[1], 0.0])
    o = np.array([A[0], A[1], -base])
    inst = site.inst.add(o, np.stack([eu, en, UP]), style.params)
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
            exposed = bool(site.network.fields(probe[None])["frontage"][0] < -0.5)
        _facade(site.mesh, inst, fo, fu, fn, fw, bottom, style, g, kind, exposed,
                lambda xy: site.surface.height_up(xy) - base)
    # roof
    _roof(site.mesh, inst, o, eu, en, W, depth, style, bottom)
