"""``python -m mmn failures`` / ``python -m mmn.failures``: analyse a dataset's held-out traversal
and write the report (:func:`main`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import configs
from ..dataset import dataset_from_args
from ..inputs import add_input_arguments
from ..localize import ESTIMATORS
from .rules import DEFAULT_ESTIMATOR, DEFAULT_FRAME_STRIDE
from .analysis import analyze
from .report import write_report


def main(argv=None, prog=None) -> int:
    p = argparse.ArgumentParser(
        prog=prog or "python -m mmn.failures",
        description="Failure analysis of 2D-3D localisation on the held-out traversal (honest protocol, "
                    "explained with the synthetic world's ground truth): per-class match precision "
                    "and inlier shares, failed frames grouped by cause, Fig. 9-style examples. "
                    "Writes OUT/failures.md, OUT/failures.json and figures.")
    add_input_arguments(p, default_world_preset="small")
    p.add_argument("--traversal", default=None,
                   help="test traversal: a run name, 'all' or 'mapping' (default: the world's test run)")
    p.add_argument("--frame-stride", type=int, default=DEFAULT_FRAME_STRIDE,
                   help=f"analyse every n-th query image of each submap ({DEFAULT_FRAME_STRIDE})")
    p.add_argument("--localization-preset", dest="settings", default="default",
                   choices=["default", "none", *configs.names("localization")],
                   help="named localisation settings (default: the evaluation's default); 'none' for "
                        "plain top-K with the estimator's options")
    p.add_argument("--settings", dest="settings", help=argparse.SUPPRESS)   # the name before
    p.add_argument("--k", type=int, default=None,
                   help="top-K candidates per patch for every estimator (default: the settings' k, "
                        "and their vote_k for vote)")
    p.add_argument("--estimator", default=DEFAULT_ESTIMATOR, choices=tuple(ESTIMATORS),
                   help=f"pose estimator ({DEFAULT_ESTIMATOR}: gravity-aware pose voting, the demo's; "
                        "magsac/epnp: PnP + RANSAC)")
    p.add_argument("--cache-dir", default="default",
                   help="descriptor cache (default DATASET/cache/descriptors; 'none' for no cache)")
    p.add_argument("--examples", type=int, default=2, help="example figures per cause (2)")
    p.add_argument("--out", type=Path, default=Path("failures"), help="report folder (./failures)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    dataset = dataset_from_args(a).root
    cache = None if str(a.cache_dir).lower() == "none" else a.cache_dir
    settings = None if str(a.settings).lower() == "none" else a.settings
    res = analyze(dataset, a.checkpoint, traversal=a.traversal, frame_stride=a.frame_stride,
                  settings=settings, k=a.k,
                  estimator=a.estimator, cache_dir=cache, show_progress=False if a.no_progress else None)
    path = write_report(res, a.out, examples=a.examples)
    print(res.table("3d"))
    print(res.cause_table())
    print(f"-> {path}")
    return 0
