"""``python -m mmn <stage> [options]``: one sub-command per pipeline stage.

Each stage lives in its own module and is also runnable as ``python -m mmn.<module>``; this
dispatcher only maps names to modules, so ``--help`` of every stage comes from its own parser.
"""

from __future__ import annotations

import importlib
import sys

from . import __version__
from .utils import run_stage

# stage name -> (module, one-line description)
STAGES = {
    "world": ("mmn.world", "generate a synthetic RobotCar-format world (runs + ground truth)"),
    "compare": ("mmn.world_comparison", "do two world folders agree within the stated tolerances"),
    "map": ("mmn.lidar_map", "build 60 m Lidar submaps (ground removed) from run folders"),
    "dataset": ("mmn.dataset", "mine 2D-3D correspondences and write the patch dataset"),
    "train": ("mmn.train", "train 2D3D-MatchNet (single process or torchrun)"),
    "evaluate": ("mmn.evaluation", "top-K recall and camera localisation on the held-out data"),
    "calibrate": ("mmn.calibration", "fit a match likelihood (a checkpoint's, or --sift-map the SIFT map's) for the vote estimator"),
    "demo": ("mmn.demo", "the whole pipeline on one world, end to end"),
    "failures": ("mmn.failures", "failure analysis of the localisation (per class, per cause, Fig. 9)"),
    "exercises": ("mmn.exercises", "student copies of the notebooks, grading a notebook or a class"),
}


def _usage() -> str:
    lines = ["usage: python -m mmn <stage> [options]   (python -m mmn <stage> --help for details)",
             "", "stages:"]
    for name, (_, desc) in STAGES.items():
        lines.append(f"  {name:<10} {desc}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(__version__)
        return 0
    stage, rest = argv[0], argv[1:]
    if stage not in STAGES:
        print(f"mmn: unknown stage {stage!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(STAGES[stage][0])     # only the stage asked for is imported
    return run_stage(module.main, stage, rest)
