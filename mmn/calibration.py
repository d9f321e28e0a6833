"""Fitting a checkpoint's match likelihood (``python -m mmn calibrate``), the vote estimator's
verification, on the validation slice: the test submaps of the mapping traversals, never the
held-out one.

Example:
    >>> from mmn.calibration import fit_match_likelihood
    >>> from mmn.pose_voting import likelihood_path
    >>> lik = fit_match_likelihood(model, dataset_root)          # doctest: +SKIP
    >>> lik.save(likelihood_path(checkpoint))                    # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .checkpoint import load_checkpoint, model_digest, resolve_checkpoint
from .dataset import dataset_from_args, DatasetInfo
from .errors import ConfigError
from .inputs import add_input_arguments, limit_threads
from .pose_voting import likelihood_path, MatchLikelihood, rank_quantiles
from .retrieval import embed_test_data, evaluation_submaps, pairwise_sq_distances
from .utils import run_stage


def fit_match_likelihood(model, dataset_root, *, traversal: str = "mapping", frame_stride: int = 3,
                         cache_dir=None, show_progress: bool | None = None) -> MatchLikelihood:
    """Fit a checkpoint's :class:`MatchLikelihood` on the ground-truth pairs of the validation slice.

    ``traversal`` "mapping" (default): the test submaps of the mapping traversals -- the slice the
    kit chooses its localisation settings on, disjoint from the held-out traversal (refused).
    Every ``frame_stride``-th query image; the rank of each ground-truth volume among all volumes of
    its submap, by descriptor distance, becomes a quantile.
    """
    info = DatasetInfo(dataset_root)
    test_run = info.meta["world"].get("test_run")
    units = evaluation_submaps(dataset_root, traversal)
    if any(u[0] == test_run for u in units):
        raise ConfigError(f"the match likelihood must not be fitted on the held-out traversal {test_run} "
                          "(use traversal='mapping')")
    quantiles, frames = [], 0
    for sd in embed_test_data(model, dataset_root, submaps=units, frame_stride=frame_stride,
                              cache_dir=cache_dir, show_progress=show_progress):
        for q, pd in zip(sd.queries, sd.patch_desc):
            frames += 1
            gt = np.asarray(q.gt_pairs, np.int64).reshape(-1, 2)
            if not len(gt) or not len(pd):
                continue
            qm = rank_quantiles(pairwise_sq_distances(pd[np.unique(gt[:, 0])], sd.volume_desc))
            row = np.searchsorted(np.unique(gt[:, 0]), gt[:, 0])
            quantiles.append(qm[row, gt[:, 1]])
    q = np.concatenate(quantiles) if quantiles else np.zeros(0)
    source = {"checkpoint_digest": model_digest(model), "dataset": str(info.root), "traversal": traversal,
              "submaps": [list(u) for u in units], "frames": frames, "frame_stride": int(frame_stride)}
    return MatchLikelihood.fit(q, source=source)


def build_parser(prog: str | None = None):
    ap = argparse.ArgumentParser(
        prog=prog, description="Fit a checkpoint's match likelihood (the vote estimator's verification) "
        "on the validation slice: the test submaps of the mapping traversals, never the held-out one.")
    add_input_arguments(ap)
    ap.add_argument("--frame-stride", type=int, default=3, help="every n-th query image (default 3)")
    ap.add_argument("--out", default=None, help="output file (default: beside the checkpoint)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


def main(argv=None, prog: str | None = None) -> int:
    """``python -m mmn calibrate``: writes ``<checkpoint>.likelihood.json`` (or --out)."""
    args = build_parser(prog).parse_args(argv)
    info = dataset_from_args(args)
    ckpt = resolve_checkpoint(args.checkpoint)
    model, _ = load_checkpoint(ckpt)
    limit_threads()
    lik = fit_match_likelihood(model, info.root, frame_stride=args.frame_stride,
                               cache_dir=info.root / "cache" / "descriptors",
                               show_progress=False if args.no_progress else None)
    lik.source["checkpoint"] = str(ckpt)
    lik.source["command"] = " ".join(["python -m mmn calibrate", *(sys.argv[1:] if argv is None else argv)])
    out = lik.save(args.out or likelihood_path(ckpt))
    print(f"{lik.pairs} ground-truth pairs of {lik.source['frames']} validation images "
          f"({len(lik.source['submaps'])} submaps); log likelihood ratio per rank-quantile bin:")
    for e, v in zip(lik.edges, lik.log_lr):
        print(f"  q >= {e:<6g} {v:+.2f}")
    print(f"chance pairing: {lik.expected_chance_score():+.2f} per patch hit; wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "calibrate"))
