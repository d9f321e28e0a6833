"""``python -m mmn world``: generate a world from the command line."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import configs
from .config import LENSES
from ..pools import add_scheduler_argument
from ..utils import data_root
from .generation import generate_world, world_folder_name
from .real_like import export_real_like


def main(argv=None, prog=None) -> int:
    p = argparse.ArgumentParser(
        prog=prog or "python -m mmn.world",
        description="Generate a synthetic Oxford-RobotCar world: traversals of a procedural city "
                    "in the RobotCar layout, plus ground truth (true poses, scene, classes, depth).")
    p.add_argument("--world-preset", default="small", choices=configs.names("world"),
                   help="tiny (CI), small (default, students), large (training at scale), full (paper scale), fixture")
    p.add_argument("--preset", dest="world_preset", help=argparse.SUPPRESS)   # the name before --world-preset
    p.add_argument("--seed", type=int, default=0, help="world seed (same seed -> identical files)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: $MMN_DATA_ROOT/worlds/<world preset>-seed<seed>)")
    p.add_argument("--runs", type=int, default=None, help="number of traversals (last = test run)")
    p.add_argument("--no-ins-error", action="store_true",
                   help="write the true poses into gps/ins.csv (no INS drift or noise)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--overwrite", action="store_true", help="delete an existing world in --out first")
    p.add_argument("--camera-size", type=int, default=None, help="image side in pixels")
    p.add_argument("--camera-rate", type=float, default=None, help="camera frame rate (Hz)")
    p.add_argument("--camera-lens", choices=LENSES, default=None,
                   help="radial (the presets': mild distortion) or equidistant (a ~180 deg fisheye with "
                        "the real mono cameras' far-from-identity LUT; with --camera-size 1024 their geometry)")
    p.add_argument("--route-start", type=float, default=None, help="start this far along the route (m)")
    p.add_argument("--route-length", type=float, default=None, help="drive only this far (m)")
    p.add_argument("--export-real-like", nargs=2, type=Path, default=None, metavar=("RUNS", "SDK"),
                   help="also write the runs as a RobotCar user has them: run folders in RUNS (no "
                        "world.json, no ground truth, gps/gps.csv, timestamps in chunks) and the "
                        "models/ and extrinsics/ in SDK (mmn.world.real_like)")
    p.add_argument("--chunks", type=int, default=3, help="with --export-real-like: timestamp chunks (3)")
    add_scheduler_argument(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    overrides = {}
    if a.camera_size is not None:
        overrides["camera_size"] = a.camera_size
    if a.camera_rate is not None:
        overrides["camera_rate_hz"] = a.camera_rate
    if a.camera_lens is not None:
        overrides["camera_lens"] = a.camera_lens
    if a.route_start is not None:
        overrides["drive_route_start_m"] = a.route_start
    if a.route_length is not None:
        overrides["drive_route_length_m"] = a.route_length
    out = a.out or data_root() / "worlds" / world_folder_name(a.world_preset, a.seed, a.runs,
                                                               not a.no_ins_error)
    world = generate_world(out, preset=a.world_preset, seed=a.seed, runs=a.runs,
                           ins_error=not a.no_ins_error, workers=a.workers, overwrite=a.overwrite,
                           show_progress=False if a.no_progress else None, scheduler=a.scheduler,
                           **overrides)
    r = world.report
    print(r.summary())
    for t in world.meta["traversals"]:
        frames = sum(t["frames"].values())
        test = "  (test run)" if t["name"] == world.test_run else ""
        print(f"  {t['name']}  {t['conditions']:<16} {t['season']:<7} {t['length_m']:7.1f} m "
              f"{t['duration_s']:6.1f} s  {t['scans']:5d} scans  {frames:5d} images{test}")
    if r.generated and r.seconds > 0:
        print(f"  lidar rays {r.lidar_rays:,}  camera rays {r.camera_rays:,}  "
              f"({(r.lidar_rays + r.camera_rays) / r.seconds / 1e6:.2f} M rays/s overall)")
    if a.export_real_like:
        runs_out, sdk_out = a.export_real_like
        dirs = export_real_like(world, runs_out, sdk_out, chunks=a.chunks,
                                show_progress=False if a.no_progress else None)
        print(f"RobotCar-like runs (no ground truth): {len(dirs)} in {runs_out}, SDK folders in {sdk_out}; "
              f"the held-out traversal is {world.test_run} (--test-run)")
    return 0
