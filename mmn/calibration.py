"""Fitting a match likelihood (``python -m mmn calibrate``), the vote estimator's verification, on
the validation slice: the test submaps of the mapping traversals, never the held-out one. Two
descriptors are calibrated the same way: a checkpoint's (:func:`fit_match_likelihood`) and the
SIFT map baseline's (:func:`fit_sift_map_likelihood`, ``--sift-map``), so both are verified alike.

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
from .dataset import dataset_from_args, DatasetInfo, load_test_queries
from .errors import ConfigError
from .inputs import add_input_arguments, limit_threads
from .localize import build_sift_map, query_sift_descriptors, SiftMapConfig
from .localize.sift_map import SIFT_LIKELIHOOD_NAME, sift_map_distances, sift_map_quantiles
from .pose_voting import likelihood_path, MatchLikelihood, rank_quantiles
from .retrieval import embed_test_data, evaluation_submaps, pairwise_sq_distances, stride_indices
from .utils import progress, run_stage
from .sources import open_source


def fit_match_likelihood(model, dataset_root, *, traversal: str = "mapping", frame_stride: int = 3,
                         cache_dir=None, show_progress: bool | None = None) -> MatchLikelihood:
    """Fit a checkpoint's :class:`MatchLikelihood` on the ground-truth pairs of the validation slice.

    ``traversal`` "mapping" (default): the test submaps of the mapping traversals -- the slice the
    kit chooses its localisation settings on, disjoint from the held-out traversal (refused).
    Every ``frame_stride``-th query image; the rank of each ground-truth volume among all volumes of
    its submap, by descriptor distance, becomes a quantile. Only the paired keypoints' patches are
    embedded (``patches="paired"``), or read from ``cache_dir`` when an evaluation cached them all.
    """
    info = DatasetInfo(dataset_root)
    units = _validation_units(dataset_root, info, traversal)
    quantiles, frames = [], 0
    for sd in embed_test_data(model, dataset_root, submaps=units, frame_stride=frame_stride,
                              cache_dir=cache_dir, show_progress=show_progress, patches="paired"):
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


def _validation_units(dataset_root, info: DatasetInfo, traversal: str) -> list:
    units = evaluation_submaps(dataset_root, traversal)
    test_run = info.meta["world"].get("test_run")
    if any(u[0] == test_run for u in units):
        raise ConfigError(f"a match likelihood must not be fitted on the held-out traversal {test_run} "
                          "(use traversal='mapping')")
    if not units:
        raise ConfigError(f"{info.root}: no validation slice (the mapping traversals' test submaps); build "
                          "the whole dataset (python -m mmn dataset), not only the held-out traversal")
    return units


def fit_sift_map_likelihood(dataset_root, config: SiftMapConfig | None = None, *, frame_stride: int = 3,
                            show_progress: bool | None = None) -> MatchLikelihood:
    """Fit the SIFT map baseline's :class:`MatchLikelihood` on the validation slice, as
    :func:`fit_match_likelihood` fits a checkpoint's.

    For each test submap of a mapping traversal, its SIFT map is built (:func:`build_sift_map`,
    ``config``) from the *other mapping* traversals only -- never the submap's own drive, never the
    held-out traversal -- and every ``frame_stride``-th query image's SIFT descriptors are ranked
    against it (:func:`mmn.localize.sift_map.sift_map_quantiles`); the rank quantile of each
    ground-truth pair becomes a sample.
    """
    cfg = config or SiftMapConfig()
    info = DatasetInfo(dataset_root)
    units = _validation_units(dataset_root, info, "mapping")
    test_run = info.meta["world"].get("test_run")
    mapping_runs = [r for r in info.meta["world"]["runs"] if r != test_run]
    world = open_source(info.world_path)
    quantiles, frames, views = [], 0, 0
    quiet = True if show_progress is False else None
    for run, submap in progress(units, desc="validation submaps (SIFT map)", disable=quiet):
        queries = list(load_test_queries(dataset_root, num_points=1, submaps=[(run, submap)]))
        if not queries:
            continue
        first = queries[0]
        smap = build_sift_map(world, run, submap, first.points3d, first.image_size, first.points3d_true,
                              config=cfg, mapping_runs=mapping_runs)
        views += smap.views
        for i in stride_indices(len(queries), frame_stride):
            q = queries[i]
            frames += 1
            gt = np.asarray(q.gt_pairs, np.int64).reshape(-1, 2)
            if not len(gt) or not len(q.keypoints):
                continue
            rows = np.unique(gt[:, 0])
            qd = query_sift_descriptors(q)[rows]
            qm = sift_map_quantiles(sift_map_distances(qd, smap, len(q.points3d)))
            quantiles.append(qm[np.searchsorted(rows, gt[:, 0]), gt[:, 1]])
    q = np.concatenate(quantiles) if quantiles else np.zeros(0)
    source = {"descriptor": "sift_map", "sift_map": cfg.to_dict(), "dataset": str(info.root),
              "world": str(info.world_path), "traversal": "mapping", "mapping_runs": mapping_runs,
              "submaps": [list(u) for u in units], "frames": frames, "frame_stride": int(frame_stride),
              "mapping_views": int(views)}
    return MatchLikelihood.fit(q, source=source)


def build_parser(prog: str | None = None):
    ap = argparse.ArgumentParser(
        prog=prog, description="Fit a checkpoint's match likelihood (the vote estimator's verification) "
        "on the validation slice: the test submaps of the mapping traversals, never the held-out one.")
    add_input_arguments(ap)
    ap.add_argument("--frame-stride", type=int, default=3, help="every n-th query image (default 3)")
    ap.add_argument("--sift-map", action="store_true",
                    help="fit the SIFT map baseline's likelihood instead (no checkpoint needed); default "
                    f"output <dataset>/{SIFT_LIKELIHOOD_NAME}, which evaluate and the demo then use")
    ap.add_argument("--out", default=None, help="output file (default: beside the checkpoint)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


def main(argv=None, prog: str | None = None) -> int:
    """``python -m mmn calibrate``: writes ``<checkpoint>.likelihood.json`` (or --out)."""
    args = build_parser(prog).parse_args(argv)
    info = dataset_from_args(args)
    command = " ".join(["python -m mmn calibrate", *(sys.argv[1:] if argv is None else argv)])
    if args.sift_map:
        limit_threads()
        lik = fit_sift_map_likelihood(info.root, frame_stride=args.frame_stride,
                                      show_progress=False if args.no_progress else None)
        lik.source["command"] = command
        out = lik.save(args.out or info.root / SIFT_LIKELIHOOD_NAME)
        _print_likelihood(lik, f"SIFT map ({lik.source['mapping_views']} mapping images)")
        print(f"wrote {out}")
        return 0
    ckpt = resolve_checkpoint(args.checkpoint)
    model, _ = load_checkpoint(ckpt)
    limit_threads()
    lik = fit_match_likelihood(model, info.root, frame_stride=args.frame_stride,
                               cache_dir=info.root / "cache" / "descriptors",
                               show_progress=False if args.no_progress else None)
    lik.source["checkpoint"] = str(ckpt)
    lik.source["command"] = command
    out = lik.save(args.out or likelihood_path(ckpt))
    _print_likelihood(lik, str(ckpt))
    print(f"wrote {out}")
    return 0


def _print_likelihood(lik: MatchLikelihood, what: str) -> None:
    print(f"{what}: {lik.pairs} ground-truth pairs of {lik.source['frames']} validation images "
          f"({len(lik.source['submaps'])} submaps); log likelihood ratio per rank-quantile bin:")
    for e, v in zip(lik.edges, lik.log_lr):
        print(f"  q >= {e:<6g} {v:+.2f}")
    print(f"chance pairing: {lik.expected_chance_score():+.2f} per patch hit")


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "calibrate"))
