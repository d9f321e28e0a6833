"""Parked cars: the city's parking slots and, per traversal, the cars in them.

:func:`plan_parking` finds the static slots along the kerbs (clear of the driving lane and of
junctions); :func:`park_cars` fills some of them for one traversal with cars of a few models
(hatchback, saloon, estate, SUV) and a weighted colour palette.
"""

from __future__ import annotations

import math

import numpy as np

from ..utils import rng as make_rng
from .materials import C, M
from .mesh import _extrude, _Instances, _Mesh, _tubes


def plan_parking(config, seed: int, network) -> np.ndarray:
    """Static parking slots along kerbs where a parked car leaves the driving lane free.

    Args:
        config: the :class:`CityConfig`.
        seed: the city seed (random stream ``("city", "parking")``).
        network: the :class:`~mmn.scene.streets.StreetNetwork`.

    Returns:
        (S, 5) slots: centre (x, y), street direction (tx, ty), slot length (m).
    """
    cfg = config
    g = make_rng(seed, "city", "parking")
    slots = []
    for si, st in enumerate(network.streets):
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
                    f = network.fields(q)
                    ok &= f["road"] < -0.02
                    ok &= f["street"] == si
                    d_lane, _ = network.lane_tree.query(q)
                    ok &= d_lane > 1.35
            # not in a junction: far from other streets' corridors
            for j, other in enumerate(network.streets):
                if j == si:
                    continue
                m = other.near_mask(centre, other.hw + network.kerb_radius + 8)
                if m.any():
                    d, _, _ = other.project(centre[m])
                    bad = d < other.hw + network.kerb_radius + 4.0
                    ok[np.flatnonzero(m)[bad]] = False
            ok &= network.near_route(centre, cfg.build_radius_m)
            for k in np.flatnonzero(ok):
                slots.append((centre[k, 0], centre[k, 1], tg[k, 0], tg[k, 1], slot_len))
    return np.array(slots, float).reshape(-1, 5)


def park_cars(slots, occupancy, seed: int, traversal_index: int, traversal_seed: int, base_inst: int,
              surface):
    """One traversal's parked cars: which slots are taken, and by what cars.

    Args:
        slots: the city's parking slots (:func:`plan_parking`).
        occupancy: the probability that a slot is taken (``CityConfig.parking_occupancy``).
        seed: the city seed; with ``traversal_index`` and ``traversal_seed`` it names the random
            stream ``("traversal", index, traversal seed, "cars")``.
        base_inst: the number of static texture instances (the cars' instances come after them).
        surface: the :class:`~mmn.scene.terrain.GroundSurface` (cars sit on the road).

    Returns:
        (cars, extra, n_cars): the cars' :class:`~mmn.scene.mesh._Mesh`, their
        :class:`~mmn.scene.mesh._Instances` and how many there are.
    """
    g = make_rng(seed, "traversal", int(traversal_index), int(traversal_seed), "cars")
    extra = _Instances()
    cars = _Mesh()
    n_cars = 0
    for slot in slots:
        if g.random() >= occupancy:
            g.random(8)  # keep the stream aligned whatever happens
            continue
        _add_car(cars, extra, base_inst, slot, g.random(8), surface)
        n_cars += 1
    return cars, extra, n_cars


def _add_car(mesh, extra, base_inst, slot, r, surface):
    """A parked car in ``slot`` (model, direction, position in the slot and colour from the 8
    random numbers ``r``), sitting on the road through its wheel contact points."""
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
    zc = surface.height_up(contacts, on_road=np.ones(4, bool))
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
    """A car colour from the weighted palette (r1 picks it, r2 varies its brightness)."""
    cdf = np.cumsum(_CAR_WEIGHTS) / _CAR_WEIGHTS.sum()
    k = int(np.searchsorted(cdf, r1))
    return _CAR_PALETTE[min(k, len(_CAR_PALETTE) - 1)] * (0.9 + 0.2 * r2)
