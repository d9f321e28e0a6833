"""The simulated RobotCar rig: traversals of the procedural city written as Oxford RobotCar runs.

The Oxford RobotCar data cannot be downloaded here, so the kit drives a simulated copy of the RobotCar
rig (the SDK's extrinsics, the front SICK LMS-151 push-broom lidar, the two side Grasshopper cameras
and the INS) through the procedural city of :mod:`mmn.scene`, several times under different
conditions, and writes what the sensors saw in the exact RobotCar formats with the writers of
:mod:`mmn.robotcar`. The same loaders then read real RobotCar runs.

What one traversal simulates
----------------------------
* **Trajectory** -- the vehicle follows the city's route in its lane with a per-traversal lateral
  offset and a slow wander, a smooth speed profile (slower in turns and in traffic), yaw from the
  path, pitch and roll from the road's slope plus a little body roll/squat; the pose is a C2 function
  of time (cubic splines of arc length, arc length a cubic spline of time).
* **INS** (50 Hz) -- the true pose of the INS frame; ``gps/ins.csv`` adds the traversal's INS error
  (first-order Gauss-Markov drift of position and attitude plus white noise; :class:`InsErrorConfig`),
  ``ground_truth/<run>/ins_true.csv`` keeps the true poses at the same timestamps.
* **Lidar** (50 Hz) -- 541 beams over 270 deg in the laser's x-y plane, one instant per scan, range
  noise, random and material-dependent dropouts (dropped beams are omitted from the ``.bin``), a
  reflectance value; the class of every return goes to ``lms_front_labels.npz``.
* **Cameras** -- mono_left and mono_right with the RobotCar intrinsics (scaled with the resolution),
  a mild radial distortion (or, with ``lens="equidistant"``, a ~180 deg fisheye like the real
  cameras') written as the RobotCar LUT and rendered exactly (rays through the distorted pixels), ray-cast shading: Lambert sun with cast shadows, sky and ground ambient with a
  short-range occlusion term, gloss with ray-traced reflections on glass and car paint, a sky coloured
  by ray direction only (never by position), auto-exposure, white balance, vignetting, optical blur,
  shot and read noise in the raw Bayer domain, a tone curve and 8-bit rggb PNGs. Per image a class and
  a depth map are ray cast at the pixel centres of the *undistorted* image.

Output (``python -m mmn world --preset P --seed N --out DIR``)::

    DIR/world.json, DIR/models/, DIR/extrinsics/, DIR/<run>/ (RobotCar layout),
    DIR/ground_truth/<run>/ (ins_true.csv, conditions.json, scene.npz, lms_front_labels.npz,
                             <camera>/<ts>_class.png, <camera>/<ts>_depth.png, complete.json)

Precision of what is written (fixed, so that the last bits of a CPU's vectorised math do not reach
the files; :mod:`mmn.world_comparison` checks two generations against these)::

    gps/ins.csv, ins_true.csv    positions and altitude 1e-6 m, roll/pitch/yaw 1e-6 rad, velocities
                                 1e-6 m/s, latitude/longitude 1e-10 deg (fixed decimals, as RobotCar)
    lms_front/<ts>.bin           range quantised to 1 mm (the LMS-151's step), x and y rounded to
                                 1e-6 m, reflectance to whole counts; float64 as the SDK reads it
    <camera>/<ts>.png            8-bit raw Bayer levels
    <ts>_depth.png, _class.png   depth in whole millimetres (uint16), class ids (uint8)
    scene.npz                    vertex and instance positions 1e-6 m (float64), the rest exact
    *.json                       derived floats (lengths, durations, RMS errors) 9 significant digits
    models/, extrinsics/         exact (``repr``): computed by scalar arithmetic, the same everywhere

Generation is deterministic per seed: on one machine, bitwise identical files whatever the number
of workers; on another CPU (other SIMD paths in numpy and in Embree's ray casting) the
fixed-precision files above are identical in practice, and the sensor data differ in a few lidar
returns and pixels, within :class:`mmn.world_comparison.WorldTolerances`. It is
resumable per traversal (``complete.json`` is written last; a traversal without it is redone, frames
already complete are kept) and parallel over frames and scans with up to two worker processes.
Python access: :class:`World`, :class:`GroundTruth`, :func:`generate_world`, :func:`ensure_world`.

Parts
-----
* :mod:`.config` -- the rig's constants, the sensor/drive configurations, :class:`WorldConfig`, the
  presets and the named traversal conditions.
* :mod:`.conditions` -- each traversal's :class:`Conditions` (date, sun, sky, season, camera).
* :mod:`.trajectory` -- the vehicle's true :class:`Trajectory` and the INS error.
* :mod:`.camera` -- the camera models (intrinsics, distortion LUT) and the renderer's ray tables.
* :mod:`.lighting` -- :class:`Lighting` from the conditions and the sky's radiance.
* :mod:`.raycast` -- ray casting and occlusion tests, with the counters the benchmarks read.
* :mod:`.lidar` -- the LMS-151's beams and the simulated scans.
* :mod:`.render` -- the camera renderer: shading, reflections, the sensor model.
* :mod:`.workers` -- the work units and the worker processes that run them.
* :mod:`.generation` -- planning and writing the traversals: :func:`generate_world`,
  :func:`ensure_world`.
* :mod:`.reader` -- :class:`World` and :class:`GroundTruth`, the reader later stages import.
* :mod:`.cli` -- ``python -m mmn world`` (also ``python -m mmn.world``).
"""

from __future__ import annotations

# derive_seed: the tests rebuild the generation's per-scan and per-frame seeds as world.derive_seed
from ..utils import derive_seed
from .camera import _CameraOptics, _undistort_normalised, _unit, camera_model
from .cli import main
from .conditions import Conditions, plan_conditions, SEASONS, sun_position
from .config import (CAMERAS, CameraConfig, CONDITION_LIBRARY, DriveConfig, FORMAT, InsErrorConfig, LIDAR,
                     LidarConfig, ORIGIN_NED, OXFORD_LAT_LON, preset, SDK_IMAGE_SIZE, SDK_INTRINSICS,
                     UTM_ZONE, WorldConfig)
from .generation import (_build_city, crop_scene, ensure_world, generate_world, plan_run, RunPlan,
                         world_folder_name)
from .lidar import beam_angles, LIDAR_RANGE_STEP_M, SCAN_XY_DECIMALS, simulate_scans
from .lighting import Lighting, sky_radiance
from .raycast import _cast, _RAYS_CAST, STAGE_CPU_S
from .reader import GenerationReport, GroundTruth, load_scene, World
from .real_like import export_real_like
from .render import render_image
from .trajectory import ins_error, plan_trajectory, Trajectory, wrap_angle
from .workers import _rig_local

# everything code outside the package uses as mmn.world.X (private names: the tests, benchmarks)
__all__ = ["beam_angles", "_build_city", "camera_model", "CameraConfig", "_CameraOptics", "CAMERAS",
           "_cast", "CONDITION_LIBRARY", "Conditions", "crop_scene", "derive_seed", "DriveConfig",
           "ensure_world", "export_real_like", "FORMAT", "generate_world", "GenerationReport", "GroundTruth", "ins_error",
           "InsErrorConfig", "LIDAR", "LIDAR_RANGE_STEP_M", "LidarConfig", "Lighting", "load_scene",
           "main", "ORIGIN_NED", "OXFORD_LAT_LON", "plan_conditions", "plan_run", "plan_trajectory",
           "preset", "_RAYS_CAST", "render_image", "_rig_local", "RunPlan", "SCAN_XY_DECIMALS",
           "SDK_IMAGE_SIZE", "SDK_INTRINSICS", "SEASONS", "simulate_scans", "sky_radiance",
           "STAGE_CPU_S", "sun_position", "Trajectory", "_undistort_normalised", "_unit", "UTM_ZONE",
           "World", "world_folder_name", "WorldConfig", "wrap_angle"]
