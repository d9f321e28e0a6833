"""The city's configuration: :class:`CityConfig`, every knob of the procedural city, and its presets
(``mmn.configs.get("city", name)``: tiny, small, full, large)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from .. import configs
from ..configs import Config
from ..errors import ConfigError


@dataclass
class CityConfig(Config):
    """All the knobs of the city; defaults are the ``small`` preset (a route of about 1 km).

    Ranges are ``(low, high)`` tuples sampled per street, building or object.
    """

    route_length_m: float = 1000.0
    street_length_m: tuple = (120.0, 260.0)      # route length per street between two turns
    route_clearance_m: float = 80.0              # min distance between non-adjacent route parts
    meander: bool = False                        # turns keep the heading within 90 deg of the start
                                                 # (long routes that never run into themselves)
    curved_street: bool = True                   # one longer, gently curving street
    curve_radius_m: tuple = (180.0, 320.0)
    curve_angle_deg: tuple = (18.0, 35.0)
    kerb_radius_m: tuple = (4.5, 6.5)            # kerb fillet at junctions (turn arc = this + w/2)
    road_width_m: tuple = (7.0, 10.0)
    cross_road_width_m: tuple = (6.5, 8.5)
    sidewalk_width_m: tuple = (2.0, 5.0)
    kerb_height_m: tuple = (0.10, 0.15)
    kerb_width_m: float = 0.25
    lane_offset_m: float = 1.8                   # driving lane centre, left of the centreline (UK)
    max_grade: float = 0.045
    crossfall: float = 0.025                     # road camber at the kerb
    build_radius_m: float = 45.0                 # only build what is this close to the route
    stub_length_m: float = 57.0                  # streets continue this far past junctions
    block_length_m: tuple = (70.0, 160.0)        # spacing of cross streets along a route street
    t_junction_probability: float = 0.3
    ground_cell_m: float = 1.0
    # buildings
    storeys: tuple = (3, 6)
    storey_height_m: tuple = (2.8, 3.6)
    ground_floor_height_m: tuple = (3.2, 4.2)
    lot_width_m: tuple = (7.0, 22.0)
    building_depth_m: tuple = (10.0, 18.0)
    gap_probability: float = 0.07
    gap_width_m: tuple = (2.0, 5.0)
    setback_probability: float = 0.12
    setback_m: tuple = (1.0, 4.0)
    shop_probability: float = 0.35
    pitched_roof_probability: float = 0.35
    # street furniture (per 100 m of sidewalk)
    lamp_spacing_m: tuple = (24.0, 34.0)
    signs_per_100m: float = 1.6
    bollard_groups_per_100m: float = 0.5
    tree_street_fraction: float = 0.6
    tree_spacing_m: tuple = (8.0, 14.0)
    leaf_clusters: tuple = (1800, 2800)          # per tree in full foliage (3 triangles each)
    evergreen_fraction: float = 0.15
    # parked cars
    parking_side_fraction: float = 0.7
    parking_occupancy: float = 0.65

    def validate(self) -> None:
        """Check that the values are usable (raises :class:`ConfigError`)."""
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                if len(v) != 2 or not (np.isfinite(v).all() and v[0] <= v[1]):
                    raise ConfigError(f"city config {f.name}={v!r}: expected a (low, high) range")
            elif isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"city config {f.name}={v!r} is not finite")
        if self.route_length_m < 50:
            raise ConfigError(f"route_length_m={self.route_length_m} is too short (>= 50 m)")
        if self.street_length_m[0] < 40:
            raise ConfigError("street_length_m must be >= 40 m (turn arcs need room)")
        if self.road_width_m[0] / 2 <= self.lane_offset_m + 1.0:
            raise ConfigError("road_width_m too narrow for the driving lane")
        if not 0 <= self.parking_occupancy <= 1:
            raise ConfigError("parking_occupancy must lie in [0, 1]")
        if self.ground_cell_m <= 0.1 or self.ground_cell_m > 3:
            raise ConfigError("ground_cell_m must lie in (0.1, 3]")


configs.register("city", "tiny", CityConfig(route_length_m=300.0, street_length_m=(110.0, 180.0),
                                            curved_street=False, leaf_clusters=(1400, 2000),
                                            block_length_m=(60.0, 120.0)), "about 300 m of route (CI)")
configs.register("city", "small", CityConfig(), "about 1 km of route (the default)")
configs.register("city", "full", CityConfig(route_length_m=5000.0, street_length_m=(140.0, 320.0),
                                            leaf_clusters=(1000, 1600)), "about 5 km of route")
configs.register("city", "large", CityConfig(route_length_m=11500.0, street_length_m=(140.0, 320.0),
                                             leaf_clusters=(1000, 1600), meander=True),
                 "about 11.5 km of distinct streets (training at scale)")
