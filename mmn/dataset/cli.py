"""``python -m mmn dataset`` / ``python -m mmn.dataset``: build a world's dataset (:func:`main`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import configs
from ..inputs import add_input_arguments, world_from_args
from ..pools import add_scheduler_argument
from .build import build_dataset


# ========================================================================================== CLI
def main(argv=None, prog=None) -> int:
    p = argparse.ArgumentParser(prog=prog or "python -m mmn.dataset",
                                description="Mine 2D-3D correspondences of a synthetic world and write "
                                            "the 2D-3D patch dataset (resumable).")
    add_input_arguments(p, dataset=False, checkpoint=False, seed_means_world=False)
    p.add_argument("--mining-preset", default="paper", choices=configs.names("mining"),
                   help="named mining configuration: 'paper' (default) or 'authors-code'")
    p.add_argument("--conf", dest="mining_preset", help=argparse.SUPPRESS)   # the name before --mining-preset
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default WORLD/dataset, WORLD/dataset-<preset> for other mining presets)")
    p.add_argument("--workers", type=int, default=2, help="local processes (at most the cores; default 2)")
    add_scheduler_argument(p)
    occ = p.add_mutually_exclusive_group()
    occ.add_argument("--no-occlusion", dest="occlusion", action="store_false", default=None,
                     help="mine without the occlusion test")
    occ.add_argument("--occlusion", dest="occlusion", action="store_true",
                     help="mine with the occlusion test (default of the paper conf)")
    p.add_argument("--seed", type=int, default=None, help="seed of the volume subsampling (0)")
    p.add_argument("--suppression-3d", type=float, default=None, metavar="M",
                   help="3D keypoint suppression radius in metres (paper 4; 0 = off, as in some of "
                        "the authors' later runs: ~5x more training volumes)")
    p.add_argument("--overwrite", action="store_true", help="delete an existing dataset in --out first")
    p.add_argument("--held-out-only", action="store_true",
                   help="mine only the held-out traversal (enough to evaluate a trained checkpoint; "
                        "run again without it to finish the dataset)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    overrides = {}
    if a.occlusion is not None:
        overrides["occlusion"] = a.occlusion
    if a.seed is not None:
        overrides["seed"] = a.seed
    if a.suppression_3d is not None:
        if a.suppression_3d < 0:
            p.error("--suppression-3d must be >= 0")
        overrides["suppression_3d_m"] = a.suppression_3d or None
    world = world_from_args(a, show_progress=False if a.no_progress else None)   # a world made here too
    res = build_dataset(world.path, a.out, conf=a.mining_preset, workers=a.workers, overwrite=a.overwrite,
                        show_progress=False if a.no_progress else None, held_out_only=a.held_out_only,
                        scheduler=a.scheduler, **overrides)
    print(res.table())
    print(f"-> {res.path}")
    return 0
