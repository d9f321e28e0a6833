"""The procedural city: street geometry, semantic classes and surface appearance.

The synthetic world (``mmn.world``) drives a simulated RobotCar rig through a city built here.
:func:`build_city` lays out a driving route through a street grid (straight streets joined by 90 degree
turns with a smooth arc, one gently curving street in the larger presets), then builds only what lies
near the route: a height field ground with mild slopes and road camber, kerbs, paved sidewalks, terraces
of buildings with recessed windows and doors, ledges, cornices and shop fronts, street furniture, trees
with porous crowns, and parking slots. :meth:`City.scene` adds what changes between traversals (parked
cars and the season's foliage) and returns a :class:`Scene`: one triangle mesh with a semantic class
(:mod:`mmn.classes`), a material and a texture frame per triangle.

Appearance is a pure function of the surface point and its triangle, defined in world coordinates
(:meth:`Scene.albedo`), so every view of a point sees the same texture. It follows geometry the way it
does in real streets: a recessed window is dark glass inside a lighter frame, a ledge a lighter band, a
door a darker recessed panel, a tree crown an irregular mottled blob. Wall textures (brick courses,
stone blocks, render) have moderate contrast so that strong image features mostly sit on geometric
structure, which is what the 2D-3D network must learn. No colour depends on absolute position.

Frames: everything is in a local NED frame (x north, y east, z down, metres); the route starts at the
origin. :meth:`Scene.save` adds a world origin (the ``scene.npz`` ground-truth file).

The parts, in build order:

* ``config`` :class:`CityConfig`, the city's knobs and presets.
* ``materials`` the material table (names, ids, glossiness, Lidar reflectance and dropout), the
  class ids, and the texture noise tables and lookups the shaders use.
* ``mesh`` the mesh and texture-instance accumulators, boxes, tubes, extrusions and quads, the
  facade frame, triangle normals and the building occupancy raster.
* ``streets`` :class:`Street`, route sampling and :func:`plan_route`, whose
  :class:`StreetNetwork` holds the route, streets, junctions and the street-field queries.
* ``terrain`` the terrain height field and the ground surface (camber, kerb height, ``ground_down``).
* ``ground`` the road pieces' texture instances and the ground mesh (road, kerbs, sidewalks).
* ``buildings`` building lots along the streets; ``facades`` each building's style, faces and roof.
* ``furniture`` lamps, signs, bollards and trees, and the trees' :class:`Foliage`.
* ``cars`` parking slots, car models and colours, one traversal's parked cars.
* ``city`` :class:`City`, assembled once from the parts, with its per-traversal :meth:`City.scene`;
  :func:`build_city`.
* ``scene_mesh`` :class:`Scene`, one traversal's mesh with its appearance and its ``scene.npz`` file.
* ``shaders`` the material shaders behind :meth:`Scene.albedo`.
* ``cli`` ``python -m mmn.scene`` (statistics, timings, ``--save``, ``--bench``).
"""

from __future__ import annotations

from .city import City, build_city
from .cli import main
from .config import CityConfig
from .furniture import Foliage
from .materials import MATERIALS
from .scene_mesh import SAVED_POSITION_DECIMALS, Scene
from .streets import Street, StreetNetwork, plan_route

__all__ = ["MATERIALS", "SAVED_POSITION_DECIMALS", "City", "CityConfig", "Foliage", "Scene", "Street",
           "StreetNetwork", "build_city", "main", "plan_route"]
