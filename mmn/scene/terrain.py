"""The terrain and the ground surface on it.

:class:`Terrain` is a smooth height field (a sum of three long-wavelength sine waves, zero at the
route start, grade below ``CityConfig.max_grade``). :class:`GroundSurface` adds the streets to it:
the road surface with its camber on the road, the kerb top (sidewalk level) everywhere else;
:meth:`GroundSurface.ground_down` is the city's ground height query.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..utils import rng as make_rng
from .streets import _fwd


class Terrain:
    """The terrain height (up, m) as a sum of sine waves along random directions."""

    def __init__(self, direction, wavelength, amplitude, phase):
        self.direction = direction        # (n, 2) unit directions
        self.wavelength = wavelength      # (n,) m
        self.amplitude = amplitude        # (n,) m
        self.phase = phase                # (n,) rad

    def up(self, xy):
        """Terrain height (up, m) at points (N, 2), zero at the route start (the origin)."""
        xy = np.atleast_2d(xy)
        arg = (xy @ self.direction.T) * (2 * np.pi / self.wavelength) + self.phase
        h = (np.sin(arg) * self.amplitude).sum(1)
        h0 = (np.sin(self.phase) * self.amplitude).sum()
        return h - h0          # zero at the route start


def plan_terrain(config, seed: int) -> Terrain:
    """Draw the terrain (random stream ``("city", "terrain")``) with grades below ``max_grade``."""
    g = make_rng(seed, "city", "terrain")
    cfg = config
    n = 3
    direction = np.array([_fwd(a) for a in g.uniform(0, 2 * np.pi, n)])
    lam = g.uniform(180.0, 480.0, n)
    share = g.uniform(0.6, 1.0, n)
    share = share / share.sum() * cfg.max_grade * 0.95
    amp = share * lam / (2 * np.pi)   # grade of A sin(2 pi x / lam)
    phase = g.uniform(0, 2 * np.pi, n)
    return Terrain(direction, lam, amp, phase)


class GroundSurface:
    """The ground surface: terrain plus road camber on the road, plus the kerb height elsewhere.

    Args:
        network: the :class:`~mmn.scene.streets.StreetNetwork` (its :meth:`fields` tell road from
            sidewalk).
        terrain: the :class:`Terrain`.
        kerb_height: kerb height (m), the sidewalk's level above the terrain.
        crossfall: road camber at the kerb (``CityConfig.crossfall``).
    """

    def __init__(self, network, terrain, kerb_height, crossfall):
        self.network = network
        self.terrain = terrain
        self.kerb_height = kerb_height
        self.crossfall = crossfall

    def camber(self, road, hw):
        """Road surface height above the terrain at road distance ``road`` (< 0 on the road) on a
        street of half width ``hw``: zero on the centreline, rising towards the kerb."""
        x = np.clip(-road, 0.0, hw)
        return self.crossfall * x * (1.0 - x / (2.0 * hw))

    def height_up(self, xy, f=None, on_road=None):
        """Ground height (up, m) at points (N, 2).

        Args:
            xy: the points.
            f: their :meth:`~mmn.scene.streets.StreetNetwork.fields`, if already known.
            on_road: (N,) bool, whether each point takes the road surface (default: where the
                road distance is negative).
        """
        f = self.network.fields(xy) if f is None else f
        T = self.terrain.up(xy)
        road = f["road"] < 0 if on_road is None else on_road
        return T + np.where(road, self.camber(f["road"], f["hw"]), self.kerb_height)

    def ground_down(self, xy: np.ndarray) -> np.ndarray:
        """Ground surface height (NED down, m) at points (N, 2): the road surface on the road, the
        sidewalk (kerb top) level elsewhere. Buildings and objects are not part of it."""
        xy = np.asarray(xy, float)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ConfigError(f"ground_down expects (N, 2) points, got shape {xy.shape}")
        return -self.height_up(xy)
