"""The :class:`City`: the static city around one route, assembled once from its parts, and the
per-traversal dressing (:meth:`City.scene`: parked cars and the season's foliage).

The city is built in phases, each a function of explicit inputs that returns its product (the
street network, the terrain and ground surface, the road pieces, the buildings' footprints, the
ground, the furniture and foliage, the parking slots); the phases that add geometry append it to
one mesh and one list of texture instances, in a fixed order. :class:`City` keeps the products and
is not changed after construction.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import ConfigError
from ..utils import rng as make_rng
from .buildings import place_buildings
from .cars import park_cars, plan_parking
from .config import CityConfig
from .furniture import place_furniture_and_trees
from .ground import build_ground, make_road_pieces
from .materials import C, M
from .mesh import _Instances, _Mesh, _normals
from .scene_mesh import Scene, _uv_modes
from .streets import plan_route
from .terrain import GroundSurface, plan_terrain


class City:
    """The static city around one route; :meth:`scene` adds a traversal's cars and foliage.

    Attributes: ``config``, ``seed``, ``route_xy`` (M, 2) dense centreline (north, east) in driving
    order, ``route_s`` (M,) arc length, ``route_heading`` (M,) yaw (rad, NED), ``drive_side`` ("left"),
    ``lane_offset_m``, ``streets`` (list of :class:`~mmn.scene.streets.Street`), ``junctions``,
    ``parking_slots`` (S, 5), ``kerb_height``, ``kerb_radius``, ``stats`` (counts and build timings).

    A City is frozen: assigning an attribute after construction raises ``AttributeError``.
    """

    drive_side = "left"

    def __init__(self, config: CityConfig, seed: int):
        t0 = time.perf_counter()
        config.validate()
        g = make_rng(seed, "city", "layout")
        kerb_height = float(g.uniform(*config.kerb_height_m))
        kerb_radius = float(g.uniform(*config.kerb_radius_m))
        seed = int(seed)
        network = plan_route(config, seed, kerb_radius)
        stats: dict = dict(route_length_m=float(network.route_s[-1]), streets=len(network.streets),
                           turns=sum(1 for j in network.junctions if j["radius"] > 0))
        surface = GroundSurface(network, plan_terrain(config, seed), kerb_height, config.crossfall)
        t1 = time.perf_counter()
        # the static mesh and texture instances: the phases below append to them in this order
        inst = _Instances()
        mesh = _Mesh()
        pieces = make_road_pieces(network, seed, inst)
        occupancy, stats["buildings"] = place_buildings(config, seed, network, surface, mesh, inst)
        t2 = time.perf_counter()
        stats["ground_cells"] = build_ground(config, network, surface, occupancy, pieces, mesh)
        t3 = time.perf_counter()
        foliage, counts = place_furniture_and_trees(config, seed, network, surface, mesh, inst)
        stats.update(counts)
        parking_slots = plan_parking(config, seed, network)
        stats["parking_slots"] = len(parking_slots)
        t4 = time.perf_counter()
        V, T, cls_, mat, tri_inst, var = mesh.arrays()
        static = dict(vertices=V, triangles=T, tri_class=cls_, tri_material=mat,
                      tri_instance=tri_inst, tri_variant=var)
        static_instances = inst.arrays()
        # derived per-triangle data of the static part, computed once for all traversals
        static["tri_normal"] = _normals(V, T)
        static["uvmode"] = _uv_modes(static["tri_normal"], static_instances[1][tri_inst])
        stats.update(static_triangles=len(T), time_route_s=t1 - t0, time_buildings_s=t2 - t1,
                     time_ground_s=t3 - t2, time_objects_s=t4 - t3,
                     time_build_s=time.perf_counter() - t0)
        self.config = config
        self.seed = seed
        self.lane_offset_m = float(config.lane_offset_m)
        self.kerb_height = kerb_height
        self.kerb_radius = kerb_radius
        self.route_xy = network.route_xy
        self.route_s = network.route_s
        self.route_heading = network.route_heading
        self.junctions = network.junctions
        self.streets = network.streets
        self.parking_slots = parking_slots
        self.stats = stats
        self._network = network
        self._surface = surface
        self._foliage = foliage
        self._static = static
        self._static_instances = static_instances
        self._frozen = True

    def __setattr__(self, name, value):
        if getattr(self, "_frozen", False):
            raise AttributeError(f"City is frozen: cannot set {name!r}")
        object.__setattr__(self, name, value)

    def __delattr__(self, name):
        raise AttributeError(f"City is frozen: cannot delete {name!r}")

    # ----------------------------------------------------------------------------------- queries
    def fields(self, xy):
        """Street fields at points (N, 2): a dict of arrays.

        ``road`` signed distance to the road area (< 0 on the road, kerb at 0, filleted corners),
        ``frontage`` signed distance to the building line (< 0 on roads and sidewalks),
        ``street`` index of the nearest street, ``s`` and ``t`` (arc length, signed lateral offset
        with left > 0) along it and ``hw`` its half width.
        """
        return self._network.fields(xy)

    def ground_down(self, xy: np.ndarray) -> np.ndarray:
        """Ground surface height (NED down, m) at points (N, 2): the road surface on the road, the
        sidewalk (kerb top) level elsewhere. Buildings and objects are not part of it."""
        return self._surface.ground_down(xy)

    def lane_xy(self) -> np.ndarray:
        """(M, 2) centre of the driving lane, aligned with ``route_xy``."""
        return self._network.lane_xy.copy()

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
        leaf = self._foliage
        keep, leaf_V, leaf_T = leaf.at_season(season)
        nc = int(keep.sum())
        # parked cars of this traversal
        cars, extra, n_cars = park_cars(self.parking_slots, self.config.parking_occupancy, self.seed,
                                        traversal_index, traversal_seed, len(origin), self._surface)
        cV, cT, c_cls, c_mat, c_inst, c_var = cars.arrays()
        o2, a2, p2 = extra.arrays()
        nv0, nv1 = len(st["vertices"]), len(st["vertices"]) + len(leaf_V)
        c_norm = _normals(cV, cT)
        scene = Scene(
            np.concatenate([st["vertices"], leaf_V, cV]),
            np.concatenate([st["triangles"], leaf_T + nv0, cT + nv1]).astype(np.int32),
            np.concatenate([st["tri_class"], np.full(len(leaf_T), C["tree_crown"], np.uint8), c_cls]),
            np.concatenate([st["tri_material"], np.full(len(leaf_T), M["leaf"], np.uint8), c_mat]),
            np.concatenate([st["tri_instance"], np.repeat(leaf.tree[keep], 3), c_inst]),
            np.concatenate([st["tri_variant"], np.repeat(leaf.variant[keep], 3), c_var]),
            np.concatenate([origin, o2]), np.concatenate([axes, a2]), np.concatenate([params, p2]),
            season=season,
            tri_normal=np.concatenate([st["tri_normal"], leaf.normal[keep].reshape(-1, 3), c_norm]),
            uvmode=np.concatenate([st["uvmode"], np.zeros(len(leaf_T) + len(cT), np.uint8)]))
        scene.info = dict(traversal_index=int(traversal_index), traversal_seed=int(traversal_seed),
                          season=season, parked_cars=n_cars, leaf_clusters=nc,
                          triangles=len(scene), time_s=time.perf_counter() - t0)
        return scene


def build_city(config: CityConfig, seed: int) -> City:
    """Lay out and build the static city for ``config`` (deterministic per ``seed``)."""
    if not isinstance(config, CityConfig):
        raise ConfigError(f"build_city expects a CityConfig, got {type(config).__name__}")
    return City(config, seed)
