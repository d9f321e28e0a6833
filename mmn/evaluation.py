"""The evaluation driver (notebook 06, ``python -m mmn evaluate``): every protocol and estimator on
the same query images of a dataset's test traversal.

:func:`evaluate` embeds each submap's volumes and each query's patches once (optionally cached),
localises every evaluated query image under every protocol (:mod:`mmn.localize`) and returns an
:class:`Evaluation`: the frame records, the recall of the same frames, a per-traversal Table I
(:meth:`Evaluation.table`), Fig. 8 curves and the demo's ``results.json``
(:meth:`Evaluation.results`); :func:`write_outputs` writes them. :func:`count_test_frames` and
:func:`choose_stride` pick every n-th query image; :func:`compare_dimensions` is the paper's
Table II (one checkpoint per descriptor dimension on the same frames).

Example:
    >>> from mmn.checkpoint import load_checkpoint, default_checkpoint
    >>> from mmn.evaluation import evaluate
    >>> model, _ = load_checkpoint(default_checkpoint())                 # doctest: +SKIP
    >>> ev = evaluate(dataset_root, model, estimators=("vote",))         # doctest: +SKIP
    >>> print(ev.table("vote"))                                          # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .checkpoint import load_checkpoint, resolve_checkpoint
from . import configs
from .dataset import dataset_from_args, DatasetInfo
from .errors import ConfigError
from .inputs import add_input_arguments, limit_threads
from .localize import (ALL_PROTOCOLS, build_sift_map, CROSS_PROTOCOLS, CrossTraversal, CrossTraversalConfig,
                       DEFAULT_IMU_TILT_SIGMA_DEG, estimator_config, format_table, FrameRecord,
                       get_settings, group_records, LocalizationSettings, localize_cross_plan, localize_test_query,
                       plot_success_curves, PRIOR_ESTIMATORS, mapping_camera_height,
                       SiftMapConfig, submap_ground, summarize, VoteContext)
from .localize.sift_map import find_sift_map_likelihood
from .pose_voting import checkpoint_likelihood, MatchLikelihood
from .precision import PRECISIONS, resolve_precision
from .retrieval import (embed_test_data, embed_volumes, evaluation_submaps, frames_per_submap, plot_recall_curves,
                        recall_curve)
from .pools import add_scheduler_argument, local_workers, process_pool, scheduler_address
from .utils import (atomic_path, format_percent, json_default, progress, run_stage, write_json_atomic,
                    write_text_atomic)
from .sources import open_source


@dataclass
class Evaluation:
    """Every frame record of one evaluation run (all protocols and estimators on the same frames),
    the retrieval recall of the same frames, and what was run (``info``)."""

    records: list
    recall: dict
    info: dict

    def select(self, protocol: str | None = None, estimator: str | None = None) -> list:
        return [r for r in self.records if (protocol is None or r.protocol == protocol)
                and (estimator is None or r.estimator == estimator)]

    @property
    def estimators(self) -> list[str]:
        return list(self.info["estimators"])

    @property
    def protocols(self) -> list[str]:
        return list(self.info["protocols"])

    def summary(self, protocol: str, estimator: str | None = None) -> dict:
        return summarize(self.select(protocol, estimator or self.estimators[0]))

    def protocols_of(self, estimator: str) -> list[str]:
        """The protocols ``estimator`` ran: all, but the cross rows only for the cross rows' estimators."""
        cross = self.info.get("cross_estimators")
        return [p for p in self.protocols
                if not (p in CROSS_PROTOCOLS and cross is not None and estimator not in cross)]

    def k_of(self, estimator: str | None = None) -> int:
        """The candidates per patch ``estimator`` took (default: the first estimator's)."""
        est = estimator or self.estimators[0]
        return int(self.info.get("k_by_estimator", {}).get(est, self.info["settings"]["k"]))

    def summaries(self, estimator: str | None = None) -> dict[str, dict]:
        """``{protocol: summary}`` for one estimator (default: the first)."""
        est = estimator or self.estimators[0]
        return {p: self.summary(p, est) for p in self.protocols_of(est)}

    def table(self, estimator: str | None = None, markdown: bool = True, by_traversal: bool = True) -> str:
        """A Table I-style table: one row per (traversal, protocol), then the totals."""
        est = estimator or self.estimators[0]
        rows = {}
        recs = self.select(estimator=est)
        trav = sorted({r.frame.get("traversal") for r in recs})
        if by_traversal and len(trav) > 1:
            for (t, p), g in group_records(recs, ("traversal", "protocol")).items():
                rows[(t, PROTOCOL_SHORT.get(p, p))] = summarize(g)
        for p in self.protocols_of(est):
            rows[("all" if len(trav) > 1 else (trav[0] if trav else "-"), PROTOCOL_SHORT.get(p, p))] = \
                self.summary(p, est)
        return format_table(rows, markdown=markdown)

    def plot_curves(self, estimator: str | None = None, **kwargs):
        est = estimator or self.estimators[0]
        return plot_success_curves({PROTOCOL_SHORT.get(p, p): self.select(p, est) for p in self.protocols},
                                   title=kwargs.pop("title", f"{est}: ratio of localised frames"), **kwargs)

    def results(self, estimator: str | None = None) -> dict:
        """The demo's ``results.json`` content: ``{"protocols": {protocol: summary}, ...}``."""
        est = estimator or self.estimators[0]
        out = {"protocols": self.summaries(est), "estimator": est,
               "by_estimator": {e: self.summaries(e) for e in self.estimators},
               "assumptions": {e: self.assumptions(e) for e in self.estimators},
               "recall": self.recall, "info": self.info}
        if self.info.get("paper_exact"):
            out["paper_exact"] = paper_exact_summary(self)
        return _finite(json.loads(json.dumps(out, default=lambda o: json_default(o, strict=False))))

    def assumptions(self, estimator: str | None = None) -> dict[str, str]:
        """What every row of ``estimator`` assumes beside its numbers: the submap, the map, the priors."""
        est = estimator or self.estimators[0]
        vote = self.info.get("vote") or {}
        out = {
            "submap": "known: the submap whose time range holds the query's timestamp (the query's own "
                      "drive, about 60 m of road), as in the paper",
            "map": "same-drive: the submap is built from the query traversal's own Lidar scans and INS "
                   "(the paper's protocol)",
            "reference pose": self.info.get("reference_pose", ""),
        }
        if est in PRIOR_ESTIMATORS:
            noise = float(vote.get("imu_tilt_sigma_deg") or 0.0)
            out["gravity"] = (f"a simulated IMU: the query's INS roll and pitch with a {noise:g} deg "
                              f"(1 sigma) error on each" if noise else
                              "the query's INS roll and pitch, no added error")
            if "camera_height_m" in vote:
                out["camera height"] = (f"{vote['camera_height_m']:.2f} m above the mapped ground, measured "
                                        f"on {', '.join(vote.get('camera_height_from', []))}")
            out["prior row"] = ("heading uniform, camera centre uniform on the submap's mapped ground at "
                                "that height, the measured up direction; no descriptor")
        else:
            out["gravity"] = "not used"
            out["camera height"] = "not used"
            out["prior row"] = ("camera centre uniform in the box of the submap's 3D keypoints, orientation "
                                "uniform; no descriptor")
        out["oracle rows"] = "paper and oracle choose correspondences with ground truth (upper bounds)"
        cross = self.info.get("cross_traversal")
        if cross:
            out["cross rows"] = (f"the map of another drive ({cross['map_run']}); its submap chosen by the "
                                 f"query's INS/GPS position with a {cross['position_sigma_m']:g} m (1 sigma "
                                 f"per axis) horizontal error; the same priors otherwise")
            refs = {r.frame.get("reference") for r in self.records if r.protocol.startswith("cross_")}
            out["cross reference pose"] = "; ".join(sorted(
                {"truth": "the query's true pose in the map submap's true frame (the synthetic world's truth)",
                 "ins": "the query's INS pose in the map submap's INS frame (no ground truth: the two "
                        "drives' INS errors are part of the error)"}.get(x, str(x)) for x in refs if x))
        return out

    def records_json(self) -> list[dict]:
        return [r.to_dict() for r in self.records]


PROTOCOL_SHORT = {"honest": "honest", "paper": "paper (oracle-filtered)", "oracle": "oracle (GT pairs)",
                  "random": "random descriptors", "prior": "priors only (floor)", "sift_map": "SIFT map",
                  "cross_honest": "honest, other drive's map", "cross_random": "random, other drive's map",
                  "cross_prior": "priors only, other drive's map"}


def _finite(o):
    """NaN and infinities -> None, recursively (strict JSON)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_finite(v) for v in o]
    return o


def evaluate(dataset_root, model, *, traversal: str | None = None,
             protocols: Sequence[str] = ALL_PROTOCOLS, estimators: Sequence[str] = ("magsac",),
             settings: str | LocalizationSettings | Mapping | None = None, k: int | None = None,
             frame_stride: int = 1, seed: int = 0, cache_dir=None, sift_map: SiftMapConfig | None = None,
             show_progress: bool | None = None, on_frame=None, likelihood=None,
             imu_tilt_sigma_deg: float = DEFAULT_IMU_TILT_SIGMA_DEG,
             cross_traversal: CrossTraversalConfig | None = None, sift_likelihood: Any = "auto",
             workers: int | None = None, precision: str = "fp32", scheduler: str | None = None) -> Evaluation:
    """Localise every evaluated query image of the test data under every protocol and estimator.

    ``dataset_root``: a built dataset (:func:`mmn.dataset.ensure_dataset`); ``model``: a loaded
    MatchNet (:func:`mmn.checkpoint.load_checkpoint`). ``traversal`` None evaluates the world's held-out
    traversal (see :func:`mmn.retrieval.evaluation_submaps`); ``frame_stride`` every n-th query image
    of each submap (1: all; the choice is recorded in ``info``). Per submap the volumes are embedded
    once (``cache_dir`` keeps descriptors on disk), each query's patches once; the same top-K serves
    honest, paper and the recall; ``random`` draws random descriptors per frame; ``sift_map`` builds
    the SIFT map of the submap (:func:`build_sift_map`). Errors are measured against the query's
    INS pose in the submap frame (the paper's reference; the submap is built from the same INS).

    Degenerate frames never raise: an image without keypoints or a submap without volumes gives
    recorded failures (``too_few_correspondences``) for every protocol. ``on_frame(records)`` is
    called after each frame (for live displays).

    The ``vote`` estimator (:mod:`mmn.pose_voting`) also reads each submap's ground from the world's
    maps and the rig's camera height from the mapping traversals' maps; ``likelihood`` (a
    :class:`mmn.pose_voting.MatchLikelihood` or its JSON file, e.g. the checkpoint's
    :func:`mmn.pose_voting.checkpoint_likelihood`) verifies its honest and random poses with every
    descriptor rank (None: by inlier count); ``imu_tilt_sigma_deg`` is the simulated IMU's roll and
    pitch error that the up direction carries (:class:`VoteContext`). ``sift_likelihood`` verifies the
    ``sift_map`` protocol's vote poses the same way with the SIFT map's own likelihood, fitted on
    the validation slice: ``"auto"`` the dataset's or the shipped one
    (:func:`mmn.localize.sift_map.find_sift_map_likelihood`), a likelihood or its file, or None
    (inlier count).

    ``workers`` processes localise the frames (:func:`resolve_workers`; None: one per core, at most
    2), a submap at a time, while this process embeds the next submap, or the workers of a Dask
    cluster (``scheduler``, default ``$MMN_SCHEDULER``: :mod:`mmn.pools`); the records are the same
    for any number of workers (every random draw is seeded per image). ``precision`` of the
    embedding (:mod:`mmn.precision`): "fp32" (default, the same descriptors on every machine),
    "bf16" or "auto".

    ``cross_traversal`` (a :class:`mmn.localize.CrossTraversalConfig`) also localises every evaluated
    query in another drive's Lidar map, its submap chosen by a coarse position prior
    (:mod:`mmn.localize.cross`): the ``cross_honest``, ``cross_random`` and ``cross_prior`` rows, on the
    same frames.
    """
    import time as _time

    cfg = get_settings(settings, k=k)
    protocols = tuple(protocols)
    for p in protocols:
        if p not in ALL_PROTOCOLS:
            raise ConfigError(f"unknown protocol {p!r}; choose from {ALL_PROTOCOLS}")
    estimators = tuple(estimators)
    for e in estimators:
        estimator_config(e)
    info_ds = DatasetInfo(dataset_root)
    units = evaluation_submaps(dataset_root, traversal)
    use_vote = any(e in PRIOR_ESTIMATORS for e in estimators)
    vote_info = None
    camera_height = None
    if likelihood is not None and not hasattr(likelihood, "log_lr"):
        likelihood = MatchLikelihood.load(likelihood)
    if sift_likelihood == "auto":
        sift_likelihood = (find_sift_map_likelihood(info_ds.root, sift_map)
                           if use_vote and "sift_map" in protocols else None)
    elif sift_likelihood is not None and not hasattr(sift_likelihood, "log_lr"):
        sift_likelihood = MatchLikelihood.load(sift_likelihood)
    if use_vote:
        camera_height, mapping_runs = mapping_camera_height(info_ds.world_path, info_ds.meta["world"],
                                                            [u[0] for u in units])
        vote_info = {"camera_height_m": camera_height, "camera_height_from": mapping_runs[:1],
                     "gravity": "the query's INS roll and pitch (no heading, no position)",
                     "verification": _verification(likelihood, sift_likelihood),
                     "likelihood": None if likelihood is None else likelihood.source,
                     "sift_map_likelihood": None if sift_likelihood is None else sift_likelihood.source,
                     "imu_tilt_sigma_deg": float(imu_tilt_sigma_deg)}
    cross = None
    if cross_traversal is not None:
        mapping = [r for r in info_ds.meta["world"]["runs"] if r != info_ds.meta["world"].get("test_run")]
        map_run = cross_traversal.map_run or mapping[0]
        if map_run in {u[0] for u in units}:
            raise ConfigError(f"the map traversal {map_run} is one of the evaluated traversals; "
                              "localise in another drive's map")
        cross = CrossTraversal(info_ds.world_path, cross_traversal, map_run, info_ds.config,
                               model.config.num_points,
                               lambda vols: embed_volumes(model, vols, precision=precision),
                               camera_height_m=camera_height,
                               likelihood=likelihood, imu_tilt_sigma_deg=imu_tilt_sigma_deg, seed=seed)
    wanted = None if cross_traversal is None else cross_traversal.estimators
    cross_estimators = tuple(e for e in estimators if wanted is None or e in wanted)
    if cross is not None and not cross_estimators:
        raise ConfigError(f"none of the cross rows' estimators {cross_traversal.estimators} is evaluated "
                          f"({estimators})")
    t_start = _time.perf_counter()
    records: list[FrameRecord] = []
    done_submaps = []
    timing = {"embed_s": 0.0, "sift_map_s": 0.0, "pnp_s": 0.0, "cross_traversal_s": 0.0,
              "cross_embed_s": 0.0}
    frames_total = 0
    quiet = True if show_progress is False else None
    bar = progress(total=sum(len(range(0, n, int(frame_stride)))
                             for n in frames_per_submap(dataset_root, units)),
                   desc="localising query images", unit="image", disable=quiet)
    n_workers = resolve_workers(workers, len(units))

    def finished(result: dict) -> None:
        for key in ("sift_map_s", "pnp_s", "cross_traversal_s"):
            timing[key] += result[key]
        for frame_recs in result["records"]:
            records.extend(frame_recs)
            bar.update(1)
            if on_frame is not None:
                on_frame(frame_recs)

    with process_pool(n_workers, _frame_worker_init, scheduler=scheduler) as pool:
        pending: list = []                      # in submission order, so records keep the serial order
        t_embed = _time.perf_counter()
        for sd in embed_test_data(model, dataset_root, submaps=units, frame_stride=frame_stride,
                                  cache_dir=cache_dir, seed=seed, show_progress=False, precision=precision):
            timing["embed_s"] += _time.perf_counter() - t_embed
            done_submaps.append(sd)
            frames_total += sd.frames_total
            t0 = _time.perf_counter()
            plans = [cross.plan(q) for q in sd.queries] if cross is not None else None
            timing["cross_embed_s"] += _time.perf_counter() - t0
            first = sd.queries[0]
            task = {"queries": [dataclasses.replace(q, volumes=None) for q in sd.queries],
                    "patch_desc": sd.patch_desc, "volume_desc": sd.volume_desc, "protocols": protocols,
                    "estimators": estimators, "settings": cfg, "seed": seed, "cross_plans": plans,
                    "cross_estimators": cross_estimators,
                    "vote": (VoteContext(submap_ground(info_ds.world_path, sd.run, sd.submap), camera_height,
                                         likelihood, imu_tilt_sigma_deg, sift_likelihood=sift_likelihood)
                             if use_vote else None),
                    "sift_map": None if "sift_map" not in protocols else {
                        "world": str(info_ds.world_path), "run": sd.run, "submap": sd.submap,
                        "points3d": sd.points3d, "image_size": first.image_size,
                        "points3d_true": first.points3d_true, "config": sift_map or SiftMapConfig()}}
            if pool is None:
                finished(localize_submap_frames(task))
            else:
                pending.append(pool.submit(localize_submap_frames, task))
                while pending and pending[0].done():
                    finished(pending.pop(0).result())
            t_embed = _time.perf_counter()
        for fut in pending:
            finished(fut.result())
    bar.close()
    recall = recall_curve(done_submaps)
    evaluated = sum(len(sd.queries) for sd in done_submaps)
    info = {"dataset": str(info_ds.root), "world": str(info_ds.world_path),
            "traversal": traversal or info_ds.meta["world"].get("test_run"),
            "submaps": [[sd.run, sd.submap] for sd in done_submaps],
            "frames_total": frames_total, "frames_evaluated": evaluated, "frame_stride": int(frame_stride),
            "protocols": list(protocols) + (list(CROSS_PROTOCOLS) if cross is not None else []),
            "estimators": list(estimators), "settings": cfg.to_dict(),
            "k_by_estimator": {e: cfg.k_for(e) for e in estimators},
            "cross_traversal": None if cross is None else cross.info(),
            "cross_estimators": None if cross is None else list(cross_estimators),
            "reference_pose": "INS pose of the query in the submap frame (as the paper)",
            "sift_map": asdict(sift_map or SiftMapConfig()) if "sift_map" in protocols else None,
            "vote": vote_info,
            "model": {"descriptor_dim": int(model.config.descriptor_dim), "preset": model.config.preset},
            "seed": int(seed), "workers": n_workers, "scheduler": scheduler_address(scheduler), "precision": resolve_precision(precision, model.device),
            "time_s": _time.perf_counter() - t_start,
            "timing_s": timing}
    return Evaluation(records=records, recall=recall, info=info)


def resolve_workers(workers: int | None, num_submaps: int) -> int:
    """Worker processes for the per-frame localisation: ``workers`` (None: one per CPU core, at most
    2), never more than the cores or the submaps; 1 localises in this process."""
    return local_workers(workers, num_submaps, default=min(2, os.cpu_count() or 1))


def _frame_worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)


def localize_submap_frames(task: dict) -> dict:
    """One test submap's evaluated frames through every protocol and estimator, in a worker process
    of :func:`evaluate` or inline (the same code either way, so the records are the same): its SIFT
    map is built first when the ``sift_map`` protocol runs, then each query is localised in its own
    submap and, with a cross-traversal plan, in the map traversal's.

    Returns:
        ``{"records": [[FrameRecord, ...] per query], "sift_map_s", "pnp_s", "cross_traversal_s"}``.
    """
    import time as _time

    smap, sift_s = None, 0.0
    if task["sift_map"] is not None:
        c = task["sift_map"]
        t0 = _time.perf_counter()
        smap = build_sift_map(open_source(c["world"]), c["run"], c["submap"], c["points3d"], c["image_size"],
                              c["points3d_true"], config=c["config"])
        sift_s = _time.perf_counter() - t0
    out, pnp_s, cross_s = [], 0.0, 0.0
    plans = task["cross_plans"] or [None] * len(task["queries"])
    for q, pd, plan in zip(task["queries"], task["patch_desc"], plans):
        frame_recs = localize_test_query(q, pd, task["volume_desc"], protocols=task["protocols"],
                                         estimators=task["estimators"], settings=task["settings"],
                                         seed=task["seed"], sift_map=smap, vote=task["vote"])
        pnp_s += sum(r.time_s for r in frame_recs)
        if plan is not None:
            t0 = _time.perf_counter()
            frame_recs = frame_recs + localize_cross_plan(plan, pd, estimators=task["cross_estimators"],
                                                          settings=task["settings"])
            cross_s += _time.perf_counter() - t0
        out.append(frame_recs)
    return {"records": out, "sift_map_s": sift_s, "pnp_s": pnp_s, "cross_traversal_s": cross_s}


def _verification(likelihood, sift_likelihood) -> str:
    """How the vote estimator verifies each protocol's poses, in words (``info.vote.verification``)."""
    by_rank = [p for p, lik in (("honest, random", likelihood), ("sift_map", sift_likelihood)) if lik is not None]
    by_count = ["paper, oracle"] + (["honest, random"] if likelihood is None else []) + \
        (["sift_map"] if sift_likelihood is None else [])
    text = f"inlier count among the candidates ({', '.join(by_count)})"
    if by_rank:
        text = (f"match likelihood of every descriptor rank, each descriptor's own, fitted on the validation "
                f"slice ({'; '.join(by_rank)}); " + text)
    return text


#: The authors' evaluation, as their released code ran it (``--paper-exact``), in words.
PAPER_EXACT = ("paper-exact: the authors' evaluation -- top-5 by squared L2; only the ground-truth pairs "
               "found in the top-5 go to PnP (the oracle filter), images with fewer than 4 skipped; "
               "cv2.solvePnPRansac EPnP, 5,000 iterations, 8 px, confidence 0.99; ground truth by the "
               "authors' code's 10 px / 4-view rule (a dataset mined with --mining-preset authors-code); "
               "success at 10 m and 0.8 rad on the norm of the Euler angles; averages over the successes")
PAPER_EXACT_PROTOCOLS = ("paper", "honest", "oracle", "random", "prior")


def check_paper_exact_dataset(info: DatasetInfo) -> None:
    """Refuse a dataset whose test ground truth is not the authors' (10 px radius, >= 4 views)."""
    cfg = info.config
    if float(cfg.test_match_radius_px) != 10.0 or int(cfg.min_views) != 4:
        raise ConfigError(f"{info.root}: --paper-exact needs the authors' ground truth (10 px, 4 views); this "
                          f"dataset was mined with {cfg.name!r} ({cfg.test_match_radius_px:g} px, "
                          f"{cfg.min_views} views). Build one: python -m mmn dataset --world "
                          f"{info.world_path} --mining-preset authors-code")


def paper_exact_summary(ev: Evaluation) -> dict:
    """The ``paper_exact`` block of results.json: the ``paper`` protocol of ``epnp`` under the
    authors' gate, over the frames it evaluated (their denominator) and over all frames, with
    the honest, oracle and floor rows' rates under the same gate beside it."""
    s = ev.summaries("epnp")
    main = s["paper"]
    return {"description": PAPER_EXACT, "frames": main["frames"], "evaluated": main["evaluated"],
            "successes": main["successes_authors"],
            "success_rate_evaluated": main["success_rate_authors_evaluated"],
            "success_rate": main["success_rate_authors"],
            "mean_t_m_success": main["mean_t_m_success_authors"],
            "mean_r_euler_deg_success": main["mean_r_euler_deg_success_authors"],
            # the same gate for every row; the priors' floor has its expected rate at (10 m, 45 deg)
            "beside": {**{p: s[p]["success_rate_authors"] for p in ("honest", "oracle", "random") if p in s},
                       **({"prior at (10 m, 45 deg)": s["prior"]["success_rate"]} if "prior" in s else {})}}


def add_cross_traversal_arguments(ap, default_on: bool, default_estimators: str = "all") -> None:
    """``--cross-traversal`` (or ``--no-cross-traversal``), ``--map-run``, ``--position-sigma-m``,
    ``--cross-estimators`` (``default_estimators``: comma-separated, or ``all``)."""
    g = ap.add_argument_group("cross-traversal localisation (the same queries in another drive's map)")
    if default_on:
        g.add_argument("--no-cross-traversal", action="store_true",
                       help="only the paper's same-drive protocol")
    else:
        g.add_argument("--cross-traversal", action="store_true",
                       help="also localise every query in another drive's Lidar map")
    defaults = CrossTraversalConfig()
    g.add_argument("--map-run", default=defaults.map_run,
                   help="the map traversal (default: the first mapping traversal)")
    g.add_argument("--position-sigma-m", type=float, default=defaults.position_sigma_m,
                   help="the coarse position prior's horizontal error, 1 sigma per axis "
                        f"(default {defaults.position_sigma_m:g} m)")
    g.add_argument("--cross-estimators", default=default_estimators,
                   help="the cross rows' estimators: comma-separated, 'all' (every one evaluated) or "
                        f"'first' (the first of --estimator) (default {default_estimators})")


def cross_traversal_config(args, estimators: Sequence[str] = ()) -> CrossTraversalConfig | None:
    """The :class:`CrossTraversalConfig` of parsed arguments, or None when it is off.

    ``--cross-estimators``: ``all`` (every evaluated estimator), ``first`` (the first of
    ``estimators``, the one results.json's ``protocols`` report) or a comma-separated list.
    """
    on = getattr(args, "cross_traversal", False) or not getattr(args, "no_cross_traversal", True)
    chosen = (getattr(args, "cross_estimators", None) or "all").strip()
    if chosen == "all":
        cross = None
    elif chosen == "first":
        if not estimators:
            raise ConfigError("--cross-estimators first: no estimator is evaluated")
        cross = (estimators[0],)
    else:
        cross = tuple(e.strip() for e in chosen.split(",") if e.strip())
    return CrossTraversalConfig(map_run=args.map_run, position_sigma_m=args.position_sigma_m,
                                estimators=cross) if on else None


def build_parser(prog: str | None = None):
    ap = argparse.ArgumentParser(
        prog=prog, description="Top-K recall and camera localisation on the held-out test data "
        "(honest and paper protocols, oracle / random / SIFT-map baselines).")
    add_input_arguments(ap)
    ap.add_argument("--k", type=int, default=None,
                    help="top-K candidates per patch for every estimator (default: the settings' k, "
                         "and their vote_k for vote)")
    ap.add_argument("--ratio", type=float, default=None,
                    help="Lowe's ratio test on each patch's first two candidate distances (default: the "
                         "settings', off in kit and paper)")
    ap.add_argument("--mutual-k", type=int, default=None,
                    help="keep a candidate only when the patch is among its volume's N nearest patches "
                         "(1: mutual nearest neighbours; default: the settings', off)")
    ap.add_argument("--sampler", default=None, choices=("uniform", "prosac"),
                    help="magsac's sampling: prosac (best descriptor distance first; the kit's) or "
                         "uniform (the paper's)")
    ap.add_argument("--estimator", default="magsac",
                    help="comma-separated: magsac, epnp, vote (gravity-aware pose voting; default magsac)")
    ap.add_argument("--likelihood", default=None,
                    help="vote's match likelihood file (default: the one beside the checkpoint, if any)")
    ap.add_argument("--paper-exact", action="store_true",
                    help="the authors' evaluation: EPnP-RANSAC (5,000 iterations, 8 px), the oracle-filtered "
                         "paper protocol beside honest, oracle, random and prior, the Euler-norm 0.8 rad gate; "
                         "needs a dataset mined with --mining-preset authors-code (10 px / 4-view ground truth)")
    ap.add_argument("--precision", default="fp32", choices=PRECISIONS,
                    help="embedding precision: fp32 (default: the same descriptors on every machine), bf16 "
                         "autocast, or auto (bf16 where the CPU has bf16 units)")
    ap.add_argument("--workers", type=int, default=None,
                    help="processes that localise the frames (default: one per core, at most 2)")
    add_scheduler_argument(ap)
    ap.add_argument("--sift-likelihood", default="auto",
                    help="vote's SIFT map likelihood file (default: the dataset's, else the shipped one; "
                         "'none': verify the SIFT map's poses by inlier count)")
    ap.add_argument("--imu-tilt-sigma-deg", type=float, default=DEFAULT_IMU_TILT_SIGMA_DEG,
                    help="vote: the simulated IMU's roll and pitch error, 1 sigma each (default "
                         f"{DEFAULT_IMU_TILT_SIGMA_DEG:g}, a consumer-grade IMU; 0: the INS attitude as it is)")
    ap.add_argument("--protocols", default=",".join(ALL_PROTOCOLS),
                    help=f"comma-separated subset of {','.join(ALL_PROTOCOLS)} (default all)")
    ap.add_argument("--localization-preset", dest="settings", default=None,
                    choices=configs.names("localization"), help="named localisation settings (default kit)")
    ap.add_argument("--settings", dest="settings", help=argparse.SUPPRESS)   # the name before
    ap.add_argument("--vote-refine-tilt", action=argparse.BooleanOptionalAction, default=None,
                    help="vote: correct each pose's tilt within the IMU's stated accuracy (default: the "
                         "settings')")
    ap.add_argument("--vote-tilt-hypotheses", type=int, default=None,
                    help="vote, with --vote-refine-tilt: also vote for this many up directions around the "
                         "measured one (default: the settings')")
    ap.add_argument("--vote-coarse-factor", type=float, default=None,
                    help="vote: refine each peak from the candidates within this many times the pixel "
                         "threshold of its pose, halving down to it (default: the settings', else 6; 4 before)")
    ap.add_argument("--vote-peaks", type=int, default=None,
                    help="vote: how many peaks of the vote are verified (default: the settings', else 50)")
    add_cross_traversal_arguments(ap, default_on=False)
    ap.add_argument("--traversal", default=None,
                    help="test traversal: default the held-out one; 'all', 'mapping' or a run name")
    ap.add_argument("--frame-stride", type=int, default=1, help="evaluate every n-th query image (default 1)")
    ap.add_argument("--out", default=None, help="output folder (default runs/evaluate-<dataset name>)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


def settings_from_args(args) -> LocalizationSettings:
    """The :class:`mmn.localize.LocalizationSettings` of ``evaluate``'s parsed arguments: the named
    preset (``--localization-preset``, default kit) with every option given on the command line.

    Example:
        >>> s = settings_from_args(build_parser().parse_args(["--vote-peaks", "100", "--sampler", "uniform"]))
        >>> s.k, s.vote_k, s.sampler, s.vote_peaks
        (5, 15, 'uniform', 100)
    """
    return get_settings(args.settings, vote_refine_tilt=args.vote_refine_tilt,
                        vote_tilt_hypotheses=args.vote_tilt_hypotheses,
                        vote_coarse_factor=args.vote_coarse_factor, vote_peaks=args.vote_peaks,
                        ratio=args.ratio, mutual_k=args.mutual_k, sampler=args.sampler)


def main(argv=None, prog: str | None = None) -> int:
    """``python -m mmn evaluate``: writes results.json (+ records, table, figures) into --out."""
    args = build_parser(prog).parse_args(argv)
    if args.no_progress:
        os.environ["MMN_PROGRESS"] = "0"
    protocols = tuple(p.strip() for p in args.protocols.split(",") if p.strip())
    estimators = tuple(e.strip() for e in args.estimator.split(",") if e.strip())
    info = dataset_from_args(args)
    if args.paper_exact:
        check_paper_exact_dataset(info)
        protocols, estimators, args.settings, args.k = PAPER_EXACT_PROTOCOLS, ("epnp",), "paper", 5
    settings = settings_from_args(args)
    ckpt = resolve_checkpoint(args.checkpoint)
    model, _ = load_checkpoint(ckpt)
    limit_threads()
    likelihood = args.likelihood
    if likelihood is None and any(e in PRIOR_ESTIMATORS for e in estimators):
        likelihood = checkpoint_likelihood(ckpt, model)
    out = Path(args.out) if args.out else Path("runs") / f"evaluate-{info.world_path.name}"
    ev = evaluate(info.root, model, traversal=args.traversal, protocols=protocols, estimators=estimators,
                  settings=settings, k=args.k, frame_stride=args.frame_stride,
                  cache_dir=out / "descriptors", show_progress=False if args.no_progress else None,
                  likelihood=likelihood, imu_tilt_sigma_deg=args.imu_tilt_sigma_deg,
                  cross_traversal=cross_traversal_config(args, estimators),
                  sift_likelihood=None if args.sift_likelihood == "none" else args.sift_likelihood,
                  workers=args.workers, precision=args.precision, scheduler=args.scheduler)
    if args.paper_exact:
        ev.info["paper_exact"] = True
    results = write_outputs(ev, out)
    for e in ev.estimators:
        print(f"\n{e}, top-{ev.k_of(e)}, {ev.info['frames_evaluated']} of "
              f"{ev.info['frames_total']} frames:\n")
        print(ev.table(e, markdown=False))
    if args.paper_exact:
        pe = results["paper_exact"]
        print(f"\n{PAPER_EXACT}\n  {pe['successes']} of {pe['evaluated']} evaluated images "
              f"({format_percent(pe['success_rate_evaluated'])}; {format_percent(pe['success_rate'])} of all {pe['frames']}), mean "
              f"error over the successes {_num(pe['mean_t_m_success'], ' m')} / "
              f"{_num(pe['mean_r_euler_deg_success'], ' deg')}; under the same gate: "
              + ", ".join(f"{p} {format_percent(v)}" for p, v in pe["beside"].items()))
    print(f"\nwrote {out / 'results.json'}")
    return 0




def _num(x, unit: str) -> str:
    return "n/a" if x is None else f"{x:.2f}{unit}"


def count_test_frames(dataset_root, traversal: str | None = None) -> int:
    """Query images of the evaluated test submaps (without loading them)."""
    return int(sum(frames_per_test_submap(dataset_root, traversal)))


def choose_stride(total_frames: int, max_frames: int | None) -> int:
    """The smallest stride that evaluates at most ``max_frames`` of ``total_frames`` (None: 1)."""
    if max_frames is None or total_frames <= max_frames:
        return 1
    if max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1, got {max_frames}")
    return int(math.ceil(total_frames / max_frames))


def write_outputs(ev, out: Path, estimator: str | None = None) -> dict:
    """results.json, records.json, table.md and the figures, each written atomically."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:  # a script: no display; Jupyter keeps its backend
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    results = ev.results(estimator)
    write_json_atomic(out / "records.json", ev.records_json())
    tables = "\n".join(f"## {e}\n\n{ev.table(e)}\n" + "\n".join(
        ["| assumption | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in ev.assumptions(e).items()]) + "\n"
        for e in ev.estimators)
    write_text_atomic(out / "table.md", tables)
    fig = ev.plot_curves(estimator)
    with atomic_path(out / "success_curves.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    fig = plot_recall_curves({"MatchNet": ev.recall}, title="top-K recall (held-out traversal)")
    with atomic_path(out / "recall.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    results["files"] = {k: str(out / k) for k in ("records.json", "table.md", "success_curves.png",
                                                  "recall.png")}
    write_json_atomic(out / "results.json", results)   # last: marks the run complete
    return results


def frames_per_test_submap(dataset_root, traversal: str | None = None) -> list[int]:
    """Query images per evaluated test submap (without loading them)."""
    return frames_per_submap(dataset_root, evaluation_submaps(dataset_root, traversal))


def compare_dimensions(checkpoints: Mapping[int, Any], dataset_root, *, traversal: str | None = None,
                       frame_stride: int = 1, k: int = 5, estimator: str = "magsac",
                       protocols: Sequence[str] = ("honest", "paper"), cache_dir=None,
                       show_progress: bool | None = None) -> dict[int, dict]:
    """The paper's Table II: for each descriptor dimension D, a checkpoint (path or loaded model)
    evaluated on the same test frames: recall@1/5/10 and, per protocol, the localisation summary
    (:func:`mmn.localize.summarize`). Returns ``{D: {"recall": recall_curve(...),
    "protocols": {protocol: summary}, "checkpoint": str}}``; :func:`format_dimension_table`
    prints it. Training the checkpoints is not this function's job.
    """
    rows = {}
    for D, ckpt in sorted(checkpoints.items()):
        model = ckpt if hasattr(ckpt, "embed_patches") else load_checkpoint(ckpt)[0]
        if int(model.config.descriptor_dim) != int(D):
            raise ConfigError(f"checkpoint for D={D} has descriptor_dim {model.config.descriptor_dim}")
        ev = evaluate(dataset_root, model, traversal=traversal, frame_stride=frame_stride,
                      k=k, estimators=(estimator,), protocols=tuple(protocols),
                      cache_dir=cache_dir, show_progress=show_progress)
        rows[int(D)] = {"recall": ev.recall, "checkpoint": str(ckpt) if not hasattr(ckpt, "embed_patches")
                        else "(model)", "protocols": {p: ev.summary(p, estimator) for p in protocols}}
    return rows


def format_dimension_table(rows: Mapping[int, dict], protocol: str = "honest") -> str:
    """Markdown table like the paper's Table II for one protocol, recall beside it."""
    lines = ["| D | Test frames | Success frames | Success | Avg inliers | Avg T err (m) | "
             "Avg R err (deg) | recall@1 | recall@5 | recall@10 |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    f = lambda v, fmt: "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)  # noqa: E731
    for D, row in rows.items():
        s = row["protocols"][protocol]
        rec = dict(zip(row["recall"]["ks"], row["recall"]["recall"]))
        lines.append(f"| {D} | {s['frames']} | {s['successes']} | "
                     f"{f(None if s['success_rate'] is None else 100 * s['success_rate'], '.1f')} % | "
                     f"{f(s['mean_inliers_success'], '.1f')} | {f(s['mean_t_m_success'], '.2f')} | "
                     f"{f(s['mean_r_deg_success'], '.2f')} | {f(rec.get(1), '.3f')} | "
                     f"{f(rec.get(5), '.3f')} | {f(rec.get(10), '.3f')} |")
    return "\n".join(lines) + f"\n\nprotocol: {protocol}; averages over successes at (10 m, 45 deg).\n"


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "evaluate"))
