"""Failure analysis: where and why 2D-3D localisation fails (the paper's Sec. V-D and Fig. 9).

The paper names two failure cases: (1) scenes with many trees -- ISS fires on irregular crowns but
the SIFT patches there are not discriminative, so the matches are wrong; (2) scenes dominated by
flat walls -- texture gives many patches but smooth walls give few 3D keypoints. This stage measures
both on the synthetic world, whose ground truth knows the class of every pixel and map point, the
true poses and what is visible. It is an *analysis*: localisation runs under the **honest**
protocol (every top-K candidate into RANSAC, no ground truth), then the truth is used to explain
the outcome.

:func:`analyze` (one entry point; also ``python -m mmn.failures``) embeds each test submap's ISS
volumes once and the SIFT patches of every ``frame_stride``-th query image
(:func:`mmn.retrieval.embed_test_data`, descriptors cached on disk), retrieves the top-K volumes per
patch, localises with PnP + RANSAC (:func:`mmn.localize.estimate_pose`) and returns a
:class:`FailureAnalysis`:

* **per class** (:data:`mmn.classes.GROUPS`: ground, facade, window, pole, car, tree; ``other``
  for unknown labels) of the candidate's 3D keypoint -- and, in a second table, of its SIFT
  keypoint's pixel -- the number of candidates, the **match precision** (share of candidates that
  are correct), recall@K of the ground-truth pairs, and the **share of RANSAC inliers** (in all
  frames with a pose and in the successful ones) beside the share of candidates;
* **failed frames grouped by cause**, by explicit rules (:class:`CauseRules`, :data:`CAUSES`);
* per frame a :class:`FrameAnalysis` (JSON-serialisable with :meth:`FrameAnalysis.to_dict`, arrays
  kept for drawing).

**Correct candidate (truth).** A candidate (SIFT keypoint, 3D keypoint) is correct when the 3D
keypoint's true position is visible in the image (the true depth map shows no surface in front of
it, :func:`mmn.mining.visible_in_depth_map`) and its true projection with the true camera pose lies
within ``truth_radius_px`` (3 px, the dataset's mining rule) of the SIFT keypoint. Unlike the
dataset's ground-truth pairs (which also need the 3D keypoint matched in >= 3 frames) this counts
every physically right match; the pair-based count (what :class:`mmn.localize.FrameRecord`
calls ``num_correct``) is kept as ``num_correct_gt``.

**Cause rules** (a failed frame: no pose within the paper's gate of 10 m / 45 deg; the first rule
that applies names the cause; every rule is also evaluated on its own as a *flag*, so that the
prevalence of e.g. tree-dominated views among failed and successful frames can be compared):

1. ``empty_database`` -- the submap has no 3D keypoints;
2. ``few_patches`` -- fewer than ``min_patches`` SIFT patches in the image;
3. ``flat_walls`` -- fewer than ``min_visible_3d`` 3D keypoints visible in the view (truth) and at
   least ``flat_wall_share`` of the image's SIFT keypoints on facades or windows (the paper's case 2);
   ``few_3d_keypoints`` -- the same shortage without the wall-dominated view;
4. when the candidates hold too few correct matches for RANSAC -- fewer than ``min_correct``, or a
   correct share below what the estimator's budget can find (``w_min`` with
   ``log(1 - confidence) / log(1 - w_min**s) = iterations``, ``s`` the sample size: 3.6 % for the
   MAGSAC/P3P preset, 25 % for the paper's EPnP with 5000 iterations): ``tree_dominated`` when at
   least ``tree_share`` of the SIFT keypoints or of the visible 3D keypoints lie on trees (the
   paper's case 1), else ``descriptor_failure``;
5. ``ransac_failure`` -- enough correct candidates, yet no pose within the gate.

Figures: :func:`plot_class_metrics`, :func:`plot_causes`, :func:`plot_query` (the paper's Fig. 9:
estimated and true camera over the submap, seen from above, beside the image with its
correspondences) and :func:`browse`, an ipywidgets browser over the analysed frames (falls back to
a static view without ipywidgets). :func:`write_report` writes a Markdown report with figures.
"""

from __future__ import annotations

import argparse
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from . import classes, mining
from .checkpoint import default_checkpoint as shipped_checkpoint, load_checkpoint, SHIPPED_CHECKPOINT
from .dataset import DatasetInfo, ensure_dataset
from .errors import ConfigError, MissingFileError, MMNWarning
from .geometry import project_pinhole
from .lidar_map import load_map
from .localize import (build_correspondences, DEFAULT_SETTINGS, estimate_pose, estimator_config,
                       FrameRecord, get_settings, mutual_mask, PAPER_GATE, pnp_pose_from_camera,
                       pose_errors, summarize)
from .retrieval import embed_test_data, top_k
from .robotcar import RobotCarRun
from .utils import derive_seed, progress, run_stage, write_json_atomic, write_text_atomic
from .world import ensure_world, World


#: Every ``DEFAULT_FRAME_STRIDE``-th query image of each test submap (consecutive frames are
#: 0.3-1 m apart; embedding every SIFT patch is the expensive step on a CPU).
DEFAULT_FRAME_STRIDE = 10
DEFAULT_K = 5
DEFAULT_ESTIMATOR = "magsac"

#: Class groups of the report, in order; ``other`` collects sky/unknown labels.
GROUP_NAMES = tuple(classes.GROUPS) + ("other",)
_GROUP_OF_LABEL = np.full(256, len(GROUP_NAMES) - 1, np.int8)
for _g, _ids in enumerate(classes.GROUPS.values()):
    _GROUP_OF_LABEL[list(_ids)] = _g
GROUP_COLORS = {"ground": (0.45, 0.45, 0.45), "facade": (0.80, 0.45, 0.35),
                "window": (0.15, 0.35, 0.60), "pole": (0.90, 0.60, 0.00), "car": (0.20, 0.60, 0.90),
                "tree": (0.20, 0.65, 0.25), "other": (0.70, 0.70, 0.70)}

CAUSES = {
    "empty_database": "the submap has no 3D keypoints: nothing to match",
    "few_patches": "fewer than min_patches SIFT patches in the image",
    "flat_walls": "fewer than min_visible_3d 3D keypoints in view and >= flat_wall_share of the "
                  "SIFT keypoints on facades/windows (the paper's case 2)",
    "few_3d_keypoints": "fewer than min_visible_3d 3D keypoints in view (not wall-dominated)",
    "tree_dominated": "too few correct candidates for RANSAC and >= tree_share of the SIFT or of "
                      "the visible 3D keypoints on trees (the paper's case 1)",
    "descriptor_failure": "enough keypoints, but too few correct candidates in the top-K for RANSAC",
    "ransac_failure": "enough correct candidates (count and share), yet no pose within the gate",
}
#: Flags evaluated on every frame (failed or not).
FLAGS = ("empty_database", "few_patches", "few_3d_keypoints", "wall_dominated", "tree_dominated",
         "few_correct")


def group_index(labels) -> np.ndarray:
    """Index into :data:`GROUP_NAMES` of each class label (uint8 ids of :mod:`mmn.classes`)."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return np.zeros(labels.shape, np.int8)
    return _GROUP_OF_LABEL[np.clip(labels.astype(np.int64), 0, 255)]


@dataclass(frozen=True)
class CauseRules:
    """Thresholds of the cause rules (see the module docstring). Counts are absolute: with images
    of another resolution (the presets render 256-1024 px) adjust ``min_patches``."""

    min_patches: int = 30
    min_visible_3d: int = 20
    flat_wall_share: float = 0.5
    tree_share: float = 0.4
    min_correct: int = 6
    use_ransac_budget: bool = True   # also require the correct share RANSAC's budget can find

    def to_dict(self) -> dict:
        return asdict(self)


def min_inlier_ratio(estimator: str = DEFAULT_ESTIMATOR, **estimator_options) -> float:
    """The smallest inlier share at which the estimator's iteration budget still draws one
    all-inlier sample with its confidence: ``1 - (1 - c) ** (1 / iterations)`` to the power 1/s."""
    conf = estimator_config(estimator, **estimator_options)
    sample = 3 if estimator == "magsac" else 5
    p = -math.expm1(math.log(1.0 - conf["confidence"]) / float(conf["iterations"]))
    return float(p ** (1.0 / sample))


# ===================================================================================== per frame
@dataclass
class FrameInputs:
    """One query frame with the ground truth the analysis needs (see :func:`frame_inputs`).

    ``gt_pairs`` (G, 2) [patch, volume] are the dataset's ground-truth pairs (None: unknown).
    ``points3d`` are the database keypoints in the (INS) submap frame PnP works in and
    ``T_submap_camera`` the reference pose in that frame (errors are measured against it, as in
    the evaluation). Truth: ``labels2d`` the class at each SIFT keypoint's pixel, ``visible3d``
    whether each 3D keypoint is in view and unoccluded, ``uv3d_true`` its true projection; None
    where the world has no truth (then the truth-based columns are left empty).
    """

    image_id: str
    run: str
    submap: int
    camera: str
    timestamp: int
    K: np.ndarray
    image_size: tuple
    kp2d: np.ndarray
    points3d: np.ndarray
    labels3d: np.ndarray
    gt_pairs: np.ndarray | None
    T_submap_camera: np.ndarray
    labels2d: np.ndarray | None = None
    visible3d: np.ndarray | None = None
    uv3d_true: np.ndarray | None = None
    truth_radius_px: float = 3.0

    @property
    def has_truth(self) -> bool:
        return self.labels2d is not None and self.visible3d is not None and self.uv3d_true is not None


def project_true(points3d_true: np.ndarray, T_submap_camera_true: np.ndarray, K: np.ndarray):
    """True projections ``(uv (M, 2), depth (M,))`` of 3D keypoints (true submap frame) with the
    true camera pose (pinhole ``K`` of the undistorted image); NaN behind the camera."""
    X = np.asarray(points3d_true, np.float64).reshape(-1, 3)
    T = pnp_pose_from_camera(np.asarray(T_submap_camera_true, np.float64))
    q = X @ T[:3, :3].T + T[:3, 3]
    uv, z = project_pinhole(q, K)
    uv[~(z > 0)] = np.nan
    return uv, z


def frame_inputs(query, truth=None, mining_config=None) -> FrameInputs:
    """A :class:`FrameInputs` from a :class:`mmn.dataset.TestQuery` and the run's
    :class:`mmn.world.GroundTruth` (None: no truth columns). ``mining_config`` (the dataset's
    :class:`mmn.mining.MiningConfig`) gives the truth tolerances (3 px, depth tolerance)."""

    cfg = mining_config or mining.MiningConfig()
    kp2d = np.asarray(query.keypoints, np.float64)[:, :2].reshape(-1, 2)
    fi = FrameInputs(image_id=query.image_id, run=query.run, submap=int(query.submap),
                     camera=query.camera, timestamp=int(query.timestamp), K=np.asarray(query.K),
                     image_size=tuple(int(s) for s in query.image_size), kp2d=kp2d,
                     points3d=np.asarray(query.points3d, np.float64).reshape(-1, 3),
                     labels3d=np.asarray(query.labels3d), gt_pairs=np.asarray(query.gt_pairs).reshape(-1, 2),
                     T_submap_camera=np.asarray(query.T_submap_camera, np.float64),
                     truth_radius_px=float(cfg.truth_radius_px))
    T_true = np.asarray(query.T_submap_camera_true, np.float64)
    if truth is None or not np.isfinite(T_true).all():
        return fi
    try:
        class_map = truth.image_class(query.camera, query.timestamp)
        depth_map = truth.image_depth(query.camera, query.timestamp)
    except MissingFileError as e:
        warnings.warn(f"{query.image_id}: no ground-truth images ({e}); truth columns left empty",
                      MMNWarning, stacklevel=2)
        return fi
    h, w = class_map.shape[:2]
    u = np.clip(np.rint(kp2d[:, 0]).astype(np.int64), 0, w - 1)  # pixel centres at integers
    v = np.clip(np.rint(kp2d[:, 1]).astype(np.int64), 0, h - 1)
    fi.labels2d = class_map[v, u].astype(np.uint8)
    uv, z = project_true(query.points3d_true, T_true, query.K)
    finite = np.isfinite(uv).all(1) & np.isfinite(z)
    vis = np.zeros(len(uv), bool)
    if finite.any():
        vis[finite] = mining.visible_in_depth_map(depth_map, uv[finite], z[finite],
                                                  cfg.truth_depth_tol_m, cfg.truth_depth_tol_rel)
    fi.visible3d = vis
    fi.uv3d_true = uv
    return fi


@dataclass
class FrameAnalysis:
    """What happened to one query frame (honest protocol) and why.

    JSON fields (:meth:`to_dict`): identity, counts, class shares of the image's SIFT keypoints
    (``share_2d``) and of the visible 3D keypoints (``share_3d``), ``num_correct`` (truth) and
    ``num_correct_gt`` (dataset pairs) among the ``num_candidates``, ``gt_in_topk`` (ground-truth
    pairs whose volume is in the patch's top-K: what the paper protocol would keep),
    ``record`` (the :class:`mmn.localize.FrameRecord`), ``success`` at the paper's gate, ``cause``
    (None for a success) and ``flags``. Arrays per candidate row (for figures and the class
    tables): ``patch_idx``, ``volume_idx``, ``correct``, ``inlier``; ``T_est`` the estimated pose.
    """

    index: int
    image_id: str
    run: str
    submap: int
    camera: str
    timestamp: int
    num_patches: int
    num_volumes: int
    num_visible_3d: int | None
    share_2d: dict | None
    share_3d: dict | None
    num_candidates: int
    num_correct: int | None
    num_correct_gt: int | None
    num_gt_pairs: int
    gt_in_topk: int
    correct_ratio: float | None
    record: FrameRecord
    success: bool
    cause: str | None
    flags: dict
    # arrays (not serialised)
    patch_idx: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    volume_idx: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    correct: np.ndarray | None = field(default=None, repr=False)
    inlier: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)
    cand_group3d: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8), repr=False)
    cand_group2d: np.ndarray | None = field(default=None, repr=False)
    gt_group3d: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8), repr=False)
    gt_group2d: np.ndarray | None = field(default=None, repr=False)
    gt_hit: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)
    visible_groups: np.ndarray | None = field(default=None, repr=False)
    chance: dict | None = field(default=None, repr=False)
    T_est: np.ndarray | None = field(default=None, repr=False)

    @property
    def has_pose(self) -> bool:
        return self.T_est is not None

    def to_dict(self) -> dict[str, Any]:
        keys = ("index", "image_id", "run", "submap", "camera", "timestamp", "num_patches",
                "num_volumes", "num_visible_3d", "share_2d", "share_3d", "num_candidates",
                "num_correct", "num_correct_gt", "num_gt_pairs", "gt_in_topk", "correct_ratio",
                "success", "cause", "flags")
        d = {k: getattr(self, k) for k in keys}
        d["record"] = self.record.to_dict()
        d["num_inliers"] = int(self.inlier.sum())
        d["num_correct_inliers"] = None if self.correct is None else int((self.inlier & self.correct).sum())
        return d

    def describe(self) -> str:
        """A few readable lines (the browser prints them)."""
        r = self.record
        err = ("no pose" if r.t_m is None else f"error {r.t_m:.2f} m / {r.r_deg:.1f} deg")
        lines = [f"[{self.index}] {self.image_id}  (submap {self.submap})",
                 f"  {'SUCCESS' if self.success else 'FAILED'} ({r.status}{', ' + r.failure if r.failure else ''}): "
                 f"{err}, {r.num_inliers} inliers"
                 + ("" if self.correct is None else f" ({int((self.inlier & self.correct).sum())} correct)"),
                 f"  cause: {self.cause or '-'}"
                 + (f" -- {CAUSES[self.cause]}" if self.cause in CAUSES else ""),
                 f"  {self.num_patches} SIFT patches, {self.num_volumes} 3D keypoints in the submap, "
                 f"{'?' if self.num_visible_3d is None else self.num_visible_3d} visible",
                 f"  {self.num_candidates} candidates (top-K), "
                 f"{'?' if self.num_correct is None else self.num_correct} correct (truth), "
                 f"{self.num_correct_gt} ground-truth pairs, {self.gt_in_topk} of "
                 f"{self.num_gt_pairs} ground-truth pairs in the top-K"]
        if self.share_2d:
            top = sorted(self.share_2d.items(), key=lambda kv: -kv[1])[:3]
            lines.append("  SIFT keypoints on: " + ", ".join(f"{g} {100 * s:.0f} %" for g, s in top))
        if self.share_3d:
            top = sorted(self.share_3d.items(), key=lambda kv: -kv[1])[:3]
            lines.append("  visible 3D keypoints on: " + ", ".join(f"{g} {100 * s:.0f} %" for g, s in top))
        on = [f for f, v in self.flags.items() if v]
        lines.append("  flags: " + (", ".join(on) if on else "none"))
        return "\n".join(lines)


def _shares(groups: np.ndarray) -> dict[str, float] | None:
    if groups is None or len(groups) == 0:
        return None if groups is None else {}
    c = np.bincount(groups.astype(np.int64), minlength=len(GROUP_NAMES)) / len(groups)
    return {g: float(c[i]) for i, g in enumerate(GROUP_NAMES) if c[i] > 0}


def _descriptor_array(desc, n: int, what: str, image_id: str) -> np.ndarray:
    a = np.asarray(desc, np.float32)
    if n == 0:
        return a.reshape(0, a.shape[-1] if a.ndim == 2 else 0)
    if a.ndim != 2 or len(a) != n:
        raise ConfigError(f"{image_id}: expected {n} {what} descriptors (n, D), got shape {a.shape}")
    return a


def analyze_frame(fi: FrameInputs, patch_desc: np.ndarray, volume_desc: np.ndarray, *,
                  index: int = 0, k: int | None = None, estimator: str = DEFAULT_ESTIMATOR,
                  settings=None, rules: CauseRules = CauseRules(), seed: int = 0,
                  gate: tuple[float, float] = PAPER_GATE, **estimator_options) -> FrameAnalysis:
    """Localise one frame under the honest protocol and explain the outcome with the truth.

    ``patch_desc`` (P, D) and ``volume_desc`` (M, D) are the descriptors of ``fi.kp2d`` and
    ``fi.points3d``. ``settings`` (a :class:`mmn.localize.LocalizationSettings` or its name) makes
    the localisation exactly the evaluation's honest protocol (its K, filters, sampler and
    threshold, and the same RANSAC seed, so the poses are those :func:`mmn.evaluation.evaluate`
    reports); None: plain top-``k`` (default 5) with the estimator's own options.
    ``estimator_options`` override both. Never raises on degenerate frames (no patches, empty
    database): they come back failed, with their cause.
    """

    cfg = None
    if settings is not None:

        cfg = get_settings(settings, k=k)
        k = cfg.k
    k = DEFAULT_K if k is None else int(k)

    P, M = len(fi.kp2d), len(fi.points3d)
    patch_desc = _descriptor_array(patch_desc, P, "patch", fi.image_id)
    volume_desc = _descriptor_array(volume_desc, M, "volume", fi.image_id)
    if P and M and patch_desc.shape[1] != volume_desc.shape[1]:
        raise ConfigError(f"{fi.image_id}: patch descriptors have D={patch_desc.shape[1]} but "
                          f"volume descriptors D={volume_desc.shape[1]}")
    if P == 0 or M == 0:
        idx = np.zeros((P, 0), np.int64)
        dist = np.zeros((P, 0))
    else:
        idx, dist = top_k(patch_desc, volume_desc, k)
    gt = np.zeros((0, 2), np.int64) if fi.gt_pairs is None else np.asarray(fi.gt_pairs, np.int64).reshape(-1, 2)
    # the evaluation's no-ground-truth filters (ratio test, mutual nearest neighbours)
    ratio = cfg.ratio if cfg is not None and min(k, M) >= 2 else None
    mask = mutual_mask(patch_desc, volume_desc, idx, cfg.mutual_k) \
        if cfg is not None and cfg.mutual_k and idx.shape[1] else None
    # empty ground truth still labels every row (all wrong); None leaves the pair count unknown
    corr = build_correspondences("honest", idx, dist, fi.kp2d, fi.points3d,
                                 None if fi.gt_pairs is None else gt, k=k, ratio=ratio, mask=mask)
    n = len(corr)
    options = dict(cfg.estimator_options(estimator, fi.K)) if cfg is not None else {}
    options.update(estimator_options)

    # ---- truth
    correct = None
    cand_g2 = gt_g2 = vis_groups = chance = None
    num_visible = share_2d = share_3d = None
    g3_all = group_index(fi.labels3d)
    if fi.has_truth:
        err = np.linalg.norm(fi.uv3d_true[corr.volume_idx] - fi.kp2d[corr.patch_idx], axis=1) \
            if n else np.zeros(0)
        with np.errstate(invalid="ignore"):
            correct = fi.visible3d[corr.volume_idx] & (err <= fi.truth_radius_px) if n else np.zeros(0, bool)
        g2_all = group_index(fi.labels2d)
        cand_g2 = g2_all[corr.patch_idx] if n else np.zeros(0, np.int8)
        gt_g2 = g2_all[gt[:, 0]] if len(gt) else np.zeros(0, np.int8)
        vis = np.asarray(fi.visible3d, bool)
        chance = _chance_terms(fi, g2_all, g3_all)
        num_visible = int(vis.sum())
        vis_groups = np.bincount(g3_all[vis].astype(np.int64), minlength=len(GROUP_NAMES))
        share_2d = _shares(g2_all)
        share_3d = _shares(g3_all[vis])
    gt_hit = (idx[gt[:, 0]] == gt[:, 1][:, None]).any(1) if len(gt) and idx.shape[1] else \
        np.zeros(len(gt), bool)

    # ---- localisation (the evaluation's honest protocol)
    sampler = options.get("sampler") or estimator_config(estimator)["sampler"]
    res = estimate_pose(corr.points2d, corr.points3d, fi.K, estimator,
                        order=corr.order if sampler == "prosac" else None,
                        seed=derive_seed(seed, "pnp", "honest", fi.image_id) % (2**31), **options)
    meta = {"traversal": fi.run, "submap": fi.submap, "camera": fi.camera,
            "timestamp": fi.timestamp, "image_id": fi.image_id}
    rec = FrameRecord("honest", estimator, "localised" if res.success else "failed", meta,
                      failure=res.failure, reason=res.reason, num_correspondences=n,
                      num_correct=corr.num_correct, num_inliers=res.num_inliers, time_s=res.time_s)
    inlier = np.zeros(n, bool)
    T_est = res.T_world_camera()
    if res.T_image_world is not None:
        inlier[res.inliers] = True
        if corr.correct is not None:
            rec.num_correct_inliers = int(corr.correct[res.inliers].sum())
        e = pose_errors(T_est, fi.T_submap_camera)
        rec.T_world_camera = T_est.tolist()
        rec.t_m, rec.r_deg, rec.r_euler_rad = float(e["t_m"]), float(e["r_deg"]), float(e["r_euler_rad"])
    success = rec.success(gate)

    # ---- cause
    num_correct = None if correct is None else int(correct.sum())
    share = None if correct is None or n == 0 else num_correct / n
    w_min = min_inlier_ratio(estimator, **{k_: v for k_, v in options.items()
                                           if k_ in ("iterations", "confidence")})
    few_correct = None
    if num_correct is not None:
        few_correct = num_correct < rules.min_correct or (
            rules.use_ransac_budget and (share or 0.0) < w_min)
    wall = share_2d is not None and (share_2d.get("facade", 0) + share_2d.get("window", 0)
                                     >= rules.flat_wall_share)
    tree = (share_2d is not None and share_2d.get("tree", 0) >= rules.tree_share) or \
        (share_3d is not None and share_3d.get("tree", 0) >= rules.tree_share)
    flags = {"empty_database": M == 0, "few_patches": P < rules.min_patches,
             "few_3d_keypoints": None if num_visible is None else num_visible < rules.min_visible_3d,
             "wall_dominated": None if share_2d is None else bool(wall),
             "tree_dominated": None if share_2d is None else bool(tree),
             "few_correct": few_correct}
    cause = None
    if not success:
        if M == 0:
            cause = "empty_database"
        elif P < rules.min_patches:
            cause = "few_patches"
        elif num_visible is None:
            cause = "unknown"  # no truth: nothing more can be said
        elif num_visible < rules.min_visible_3d:
            cause = "flat_walls" if wall else "few_3d_keypoints"
        elif few_correct:
            cause = "tree_dominated" if tree else "descriptor_failure"
        else:
            cause = "ransac_failure"

    return FrameAnalysis(
        index=int(index), image_id=fi.image_id, run=fi.run, submap=fi.submap, camera=fi.camera,
        timestamp=fi.timestamp, num_patches=P, num_volumes=M, num_visible_3d=num_visible,
        share_2d=share_2d, share_3d=share_3d, num_candidates=n, num_correct=num_correct,
        num_correct_gt=corr.num_correct, num_gt_pairs=int(len(gt)), gt_in_topk=int(gt_hit.sum()),
        correct_ratio=share, record=rec, success=bool(success), cause=cause, flags=flags,
        patch_idx=corr.patch_idx, volume_idx=corr.volume_idx, correct=correct, inlier=inlier,
        cand_group3d=g3_all[corr.volume_idx] if n else np.zeros(0, np.int8), cand_group2d=cand_g2,
        gt_group3d=g3_all[gt[:, 1]] if len(gt) else np.zeros(0, np.int8), gt_group2d=gt_g2,
        gt_hit=gt_hit, visible_groups=vis_groups, chance=chance, T_est=T_est)


def _chance_terms(fi: FrameInputs, g2: np.ndarray, g3: np.ndarray) -> dict:
    """What random retrieval would give (the precision's reference): with top-K drawn uniformly
    from the M volumes, a patch's expected correct candidates of class g are K/M times the number
    of correct volumes of class g for it. Per class (the K factor cancels in every ratio):
    ``corr3d``/``cand3d`` (by the volume's class) and ``corr2d``/``cand2d`` (by the patch's)."""
    G = len(GROUP_NAMES)
    P, M = len(fi.kp2d), len(fi.points3d)
    if P == 0 or M == 0:
        return {k: np.zeros(G) for k in ("corr3d", "cand3d", "corr2d", "cand2d")}
    d = np.linalg.norm(fi.kp2d[:, None, :] - fi.uv3d_true[None, :, :], axis=2)   # (P, M)
    with np.errstate(invalid="ignore"):
        ok = (d <= fi.truth_radius_px) & np.asarray(fi.visible3d, bool)[None, :]
    g3 = g3.astype(np.int64)
    g2 = g2.astype(np.int64)
    per_volume = ok.sum(0)
    per_patch = ok.sum(1)
    return {"corr3d": np.bincount(g3, weights=per_volume, minlength=G) / M,
            "cand3d": P * np.bincount(g3, minlength=G) / M,
            "corr2d": np.bincount(g2, weights=per_patch, minlength=G) / M,
            "cand2d": np.bincount(g2, minlength=G).astype(np.float64)}


# ================================================================================ aggregation
def class_metrics(frames: Sequence[FrameAnalysis], by: str = "3d") -> dict[str, dict]:
    """Per class group (of the candidate's 3D keypoint, ``by="3d"``, or of its SIFT keypoint's
    pixel, ``by="2d"``) over all frames, plus ``"all"``:

    ``candidates``, ``candidate_share``; ``correct`` and ``precision`` (correct / candidates, truth),
    ``chance_precision`` (the precision random descriptors would reach, see :func:`_chance_terms`);
    ``gt_pairs`` and ``recall_at_k`` (share of ground-truth pairs of the class whose volume is in the
    patch's top-K); ``inliers``/``inlier_share`` (share of all RANSAC inliers, frames with a pose),
    ``inlier_rate`` (inliers / candidates), ``correct_inliers``, and ``inliers_success``/
    ``inlier_share_success`` (successful frames only); for ``3d`` also ``visible`` (3D keypoints in
    view, summed over frames) and ``visible_share``. Rates are None where undefined.
    """
    if by not in ("3d", "2d"):
        raise ConfigError(f"by must be '3d' or '2d', got {by!r}")
    G = len(GROUP_NAMES)
    z = lambda: np.zeros(G, np.int64)  # noqa: E731
    cand, corr, known, inl, cinl, inl_s, gtp, gth, vis = z(), z(), z(), z(), z(), z(), z(), z(), z()
    ch_corr, ch_cand = np.zeros(G), np.zeros(G)
    for f in frames:
        if f.chance is not None:
            ch_corr += f.chance["corr" + by]
            ch_cand += f.chance["cand" + by]
        g = f.cand_group3d if by == "3d" else f.cand_group2d
        if g is None:  # no truth labels for the 2D side
            continue
        g = g.astype(np.int64)
        cand += np.bincount(g, minlength=G)
        if f.correct is not None:
            known += np.bincount(g, minlength=G)
            corr += np.bincount(g[f.correct], minlength=G)
            cinl += np.bincount(g[f.inlier & f.correct], minlength=G)
        if f.has_pose:
            inl += np.bincount(g[f.inlier], minlength=G)
            if f.success:
                inl_s += np.bincount(g[f.inlier], minlength=G)
        gg = f.gt_group3d if by == "3d" else f.gt_group2d
        if gg is not None and len(gg):
            gtp += np.bincount(gg.astype(np.int64), minlength=G)
            gth += np.bincount(gg[f.gt_hit].astype(np.int64), minlength=G)
        if by == "3d" and f.visible_groups is not None:
            vis += f.visible_groups

    def rate(a, b):
        return float(a) / float(b) if b else None

    out = {}
    names = list(GROUP_NAMES) + ["all"]
    for i, name in enumerate(names):
        sl = slice(None) if name == "all" else slice(i, i + 1)
        c, ok, kn = int(cand[sl].sum()), int(corr[sl].sum()), int(known[sl].sum())
        row = {"candidates": c, "candidate_share": rate(c, cand.sum()), "correct": ok,
               "precision": rate(ok, kn),
               "chance_precision": rate(ch_corr[sl].sum(), ch_cand[sl].sum()),
               "gt_pairs": int(gtp[sl].sum()),
               "recall_at_k": rate(gth[sl].sum(), gtp[sl].sum()),
               "inliers": int(inl[sl].sum()), "inlier_share": rate(inl[sl].sum(), inl.sum()),
               "inlier_rate": rate(inl[sl].sum(), c), "correct_inliers": int(cinl[sl].sum()),
               "inliers_success": int(inl_s[sl].sum()),
               "inlier_share_success": rate(inl_s[sl].sum(), inl_s.sum())}
        if by == "3d":
            row["visible"] = int(vis[sl].sum())
            row["visible_share"] = rate(vis[sl].sum(), vis.sum())
        if name == "all" or c or row["gt_pairs"] or row.get("visible"):
            out[name] = row
    return out


def cause_counts(frames: Sequence[FrameAnalysis]) -> dict[str, int]:
    """Failed frames per cause (in the order of :data:`CAUSES`; ``unknown`` without truth)."""
    counts = {c: 0 for c in CAUSES}
    for f in frames:
        if f.cause is not None:
            counts[f.cause] = counts.get(f.cause, 0) + 1
    return counts


def flag_prevalence(frames: Sequence[FrameAnalysis]) -> dict[str, dict]:
    """For each flag, its share among failed and among successful frames (None where no frame)."""
    out = {}
    for flag in FLAGS:
        row = {}
        for name, sel in (("failed", False), ("successful", True)):
            vals = [f.flags.get(flag) for f in frames if f.success == sel and f.flags.get(flag) is not None]
            row[name] = float(np.mean(vals)) if vals else None
            row[f"{name}_frames"] = len(vals)
        out[flag] = row
    return out


@dataclass
class FailureAnalysis:
    """The result of :func:`analyze`: frames, per-class metrics, causes, the localisation summary."""

    frames: list[FrameAnalysis]
    config: dict
    world_path: Path | None = None
    timings: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict, repr=False)   # frame index -> FrameInputs
    _submaps: dict = field(default_factory=dict, repr=False)

    @property
    def records(self) -> list[FrameRecord]:
        return [f.record for f in self.frames]

    @property
    def per_class(self) -> dict:
        return class_metrics(self.frames, "3d")

    @property
    def per_class_2d(self) -> dict:
        return class_metrics(self.frames, "2d")

    @property
    def causes(self) -> dict:
        return cause_counts(self.frames)

    @property
    def flags(self) -> dict:
        return flag_prevalence(self.frames)

    @property
    def summary(self) -> dict:
        return summarize(self.records)

    @property
    def failed(self) -> list[FrameAnalysis]:
        return [f for f in self.frames if not f.success]

    def examples(self, cause: str | None = None, n: int = 3) -> list[FrameAnalysis]:
        """Up to ``n`` frames of a cause (``"success"`` for successes, None: any failure), the ones
        with the most patches first (the most telling)."""
        if cause == "success":
            sel = [f for f in self.frames if f.success]
        else:
            sel = [f for f in self.frames if not f.success and (cause is None or f.cause == cause)]
        return sorted(sel, key=lambda f: (-f.num_patches, f.index))[:n]

    def table(self, by: str = "3d") -> str:
        return format_class_table(class_metrics(self.frames, by), by=by)

    def cause_table(self) -> str:
        return format_cause_table(self)

    def to_dict(self, frames: bool = True) -> dict[str, Any]:
        d = {"format": "mmn-failures/1", "config": self.config, "timings": self.timings,
             "summary": self.summary, "per_class": self.per_class, "per_class_2d": self.per_class_2d,
             "causes": self.causes, "flags": self.flags,
             "cause_rules": {c: CAUSES.get(c, "") for c in self.causes}}
        if frames:
            d["frames"] = [f.to_dict() for f in self.frames]
        return d

    def submap(self, run: str, submap: int):
        """The Lidar submap (for the bird's-eye view), loaded once; None without a world."""
        key = (run, int(submap))
        if key not in self._submaps:
            sm = None
            if self.world_path is not None and (Path(self.world_path) / "maps" / run).exists():

                sm = load_map(Path(self.world_path) / "maps" / run).load_submap(int(submap), ground=False)
            self._submaps[key] = sm
        return self._submaps[key]

    def frame_inputs(self, i: int) -> FrameInputs | None:
        return self.inputs.get(int(i))


# ================================================================================== entry point
def default_checkpoint(fallback=None) -> Path:
    """The shipped checkpoint (:func:`mmn.checkpoint.default_checkpoint`), else ``fallback`` when it
    exists; raises :class:`MissingFileError` when neither is there."""
    found = shipped_checkpoint()
    if found is not None:
        return found
    if fallback is not None and Path(fallback).is_file():
        return Path(fallback)
    raise MissingFileError("no checkpoint: the shipped one is missing (train one with "
                           "'python -m mmn train' and pass --checkpoint)", SHIPPED_CHECKPOINT)


def analyze(dataset, checkpoint=None, *, model=None, descriptors: Iterable | None = None,
            traversal: str | None = None, frame_stride: int = DEFAULT_FRAME_STRIDE,
            settings="default", k: int | None = None, estimator: str = DEFAULT_ESTIMATOR,
            rules: CauseRules | None = None, cache_dir="default", seed: int = 0,
            show_progress: bool | None = None, **estimator_options) -> FailureAnalysis:
    """Run the failure analysis on a dataset's held-out traversal (see the module docstring).

    ``dataset``: a dataset folder or :class:`mmn.dataset.DatasetInfo`; the descriptors come from
    ``descriptors`` (an iterable of :class:`mmn.retrieval.SubmapDescriptors`, e.g. those the
    evaluation already computed) or from ``model`` / ``checkpoint`` (default: the shipped one) via
    :func:`mmn.retrieval.embed_test_data` on ``traversal`` (None: the world's test run; ``"all"``:
    the whole test split) with every ``frame_stride``-th frame; ``cache_dir`` keeps those
    descriptors (``"default"``: ``DATASET/cache/descriptors``; None: no cache), so a second run
    (or one after ``mmn evaluate`` with the same cache and stride) only localises; pass the
    stride the descriptors were made with, it is recorded in the report. ``settings``: the
    evaluation's localisation settings (``"default"``: :data:`mmn.localize.DEFAULT_SETTINGS`; a
    name of :data:`mmn.localize.SETTINGS`; None: plain top-``k``), so the analysed poses are the
    ones the evaluation reports; ``k`` overrides its K. ``estimator_options`` override
    :data:`mmn.localize.ESTIMATORS` ``[estimator]``.

    Cost: embedding the patches the first time dominates; from the descriptor cache it is RANSAC
    alone (MAGSAC++ runs all its iterations on frames with few correct candidates).
    """

    t0 = time.perf_counter()
    info = dataset if isinstance(dataset, DatasetInfo) else DatasetInfo(dataset)
    rules = rules or CauseRules()
    estimator_config(estimator, **estimator_options)  # fail early on bad options
    if settings == "default":

        settings = DEFAULT_SETTINGS
    cfg_settings = None
    if settings is not None:

        cfg_settings = get_settings(settings, k=k)
    ckpt_name = None
    if descriptors is None:

        if model is None:

            checkpoint = Path(checkpoint) if checkpoint is not None else default_checkpoint()
            model, _ = load_checkpoint(checkpoint)
            ckpt_name = str(checkpoint)
        if cache_dir == "default":
            cache_dir = info.root / "cache" / "descriptors"
        descriptors = embed_test_data(model, info.root, traversal=traversal, frame_stride=frame_stride,
                                      cache_dir=cache_dir, seed=seed, show_progress=show_progress)
    submaps = list(descriptors)
    t_embed = time.perf_counter() - t0

    world = None
    try:
        world = World(info.world_path)
    except MissingFileError:
        warnings.warn(f"{info.world_path}: no synthetic world behind this dataset; the analysis "
                      "has no ground truth (classes, visibility)", MMNWarning, stacklevel=2)
    truths: dict[str, Any] = {}
    cfg = info.config
    jobs = [(sd, q, pd) for sd in submaps for q, pd in zip(sd.queries, sd.patch_desc)]
    frames: list[FrameAnalysis] = []
    inputs: dict[int, FrameInputs] = {}
    quiet = True if show_progress is False else None
    for i, (sd, q, pd) in enumerate(progress(jobs, desc="failure analysis", disable=quiet)):
        truth = None
        if world is not None:
            if q.run not in truths:
                truths[q.run] = world.truth(q.run) if (world.path / "ground_truth" / q.run).is_dir() else None
            truth = truths[q.run]
        fi = frame_inputs(q, truth, cfg)
        inputs[i] = fi
        frames.append(analyze_frame(fi, pd, sd.volume_desc, index=i, k=k, estimator=estimator,
                                    settings=cfg_settings, rules=rules, seed=seed, **estimator_options))
    config = {"dataset": str(info.root), "world": str(info.world_path), "checkpoint": ckpt_name,
              "traversal": traversal or info.meta["world"].get("test_run"),
              "frame_stride": int(frame_stride),
              "k": int(cfg_settings.k if cfg_settings is not None else (k or DEFAULT_K)),
              "settings": None if cfg_settings is None else cfg_settings.to_dict(),
              "estimator": estimator,
              "estimator_options": estimator_options, "protocol": "honest", "gate": list(PAPER_GATE),
              "rules": rules.to_dict(), "min_inlier_ratio": min_inlier_ratio(
                  estimator, **{k_: v for k_, v in estimator_options.items()
                                if k_ in ("iterations", "confidence")}),
              "seed": int(seed), "submaps": [[sd.run, sd.submap] for sd in submaps],
              "descriptors_from_cache": all(getattr(sd, "from_cache", False) for sd in submaps)}
    res = FailureAnalysis(frames=frames, config=config,
                          world_path=None if world is None else Path(world.path),
                          timings={"descriptors_s": t_embed,
                                   "analysis_s": time.perf_counter() - t0 - t_embed},
                          inputs=inputs)
    return res


# ==================================================================================== tables
def _fmt(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if fmt == "%":
        return f"{100 * v:.2f} %" if 0 < abs(v) < 0.01 else f"{100 * v:.1f} %"
    return format(v, fmt)


def format_class_table(per_class: Mapping[str, dict], by: str = "3d") -> str:
    """Markdown table of :func:`class_metrics`."""
    cols = [("candidates", "Candidates", "d"), ("candidate_share", "Share of candidates", "%"),
            ("precision", "Precision", "%"), ("chance_precision", "Chance precision", "%"),
            ("recall_at_k", "Recall@K (GT pairs)", "%"),
            ("inlier_share", "Share of inliers", "%"), ("inlier_rate", "Inlier rate", "%"),
            ("inlier_share_success", "Share of inliers (successes)", "%")]
    if by == "3d":
        cols.insert(0, ("visible_share", "Share of visible 3D kp", "%"))
    what = "3D keypoint" if by == "3d" else "SIFT keypoint (pixel)"
    lines = [f"| Class of the {what} | " + " | ".join(c[1] for c in cols) + " |",
             "|---|" + "---:|" * len(cols)]
    for name, row in per_class.items():
        label = f"**{name}**" if name == "all" else name
        lines.append(f"| {label} | " + " | ".join(_fmt(row.get(c[0]), c[2]) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def format_cause_table(result: FailureAnalysis) -> str:
    """Markdown table: failed frames per cause, its rule and an example frame."""
    counts = result.causes
    failed = max(sum(counts.values()), 1)
    lines = ["| Cause | Failed frames | Share of failures | Rule | Example |", "|---|---:|---:|---|---|"]
    for cause, n in counts.items():
        ex = result.examples(cause, 1)
        lines.append(f"| {cause} | {n} | {100 * n / failed:.1f} % | {CAUSES.get(cause, 'no ground truth')} | "
                     f"{ex[0].image_id + ' [' + str(ex[0].index) + ']' if ex else '–'} |")
    n_ok = sum(f.success for f in result.frames)
    lines.append(f"| *(localised within {PAPER_GATE[0]:g} m / {PAPER_GATE[1]:g} deg)* | {n_ok} | – | – | "
                 f"{result.examples('success', 1)[0].image_id if n_ok else '–'} |")
    return "\n".join(lines) + "\n"


def format_flag_table(result: FailureAnalysis) -> str:
    lines = ["| Flag | Among failed frames | Among successful frames |", "|---|---:|---:|"]
    for flag, row in result.flags.items():
        lines.append(f"| {flag} | {_fmt(row['failed'], '%')} of {row['failed_frames']} | "
                     f"{_fmt(row['successful'], '%')} of {row['successful_frames']} |")
    return "\n".join(lines) + "\n"


# =================================================================================== figures
def plot_class_metrics(result_or_frames, by: str = "3d", axes=None, title: str | None = None):
    """Per class: match precision beside chance (left); recall@K of the ground-truth pairs
    (middle); share of the visible 3D keypoints, of the candidates and of the RANSAC inliers
    (right) -- a class over-represented among candidates but under-represented among inliers is
    one whose matches are wrong. Returns the figure."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    frames = result_or_frames.frames if isinstance(result_or_frames, FailureAnalysis) else result_or_frames
    pc = class_metrics(frames, by)
    names = [n for n in pc if n != "all"]
    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(15, 3.8), gridspec_kw={"width_ratios": [1, 0.8, 1.2]})
    else:
        fig = axes[0].figure
    x = np.arange(len(names))
    val = lambda key: np.array([np.nan if pc[n].get(key) is None else pc[n][key] for n in names])  # noqa: E731
    colours = [GROUP_COLORS[n] for n in names]
    ax = axes[0]
    ax.bar(x - 0.2, val("precision"), 0.4, color=colours, label="precision")
    ax.bar(x + 0.2, val("chance_precision"), 0.4, color=colours, alpha=0.35, hatch="//",
           label="chance (random descriptors)")
    allp = pc["all"]["precision"]
    if allp is not None:
        ax.axhline(allp, color="k", lw=0.8, ls="--", label=f"precision, all classes ({_fmt(allp, '%')})")
    for xi, n in zip(x, names):
        ax.text(xi - 0.2, 0, f"{pc[n]['candidates']}", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(x, names)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_ylabel("correct share of the candidates")
    ax.set_title(f"match precision per class of the {'3D' if by == '3d' else 'SIFT'} keypoint\n"
                 "(top-K candidates, honest protocol; bar label: candidates)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    ax = axes[1]
    ax.bar(x, val("recall_at_k"), 0.6, color=colours)
    for xi, n in zip(x, names):
        ax.text(xi, 0, f"{pc[n]['gt_pairs']}", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_title("recall@K of the ground-truth pairs\n(bar label: pairs)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax = axes[2]
    series = [("candidate_share", "candidates"), ("inlier_share", "RANSAC inliers (all poses)"),
              ("inlier_share_success", "inliers of successful frames")]
    if by == "3d":
        series.insert(0, ("visible_share", "visible 3D keypoints"))
    w = 0.8 / len(series)
    for j, (key, label) in enumerate(series):
        ax.bar(x - 0.4 + w * (j + 0.5), val(key), w, label=label,
               color=plt.cm.Greys(0.3 + 0.6 * j / max(len(series) - 1, 1)))
    ax.set_xticks(x, names)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_ylabel("share of all classes")
    ax.set_title("where candidates and inliers come from", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_causes(result: FailureAnalysis, axes=None):
    """Failed frames per cause (left) and each flag's prevalence among failed vs successful frames
    (right). Returns the figure."""
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.4), gridspec_kw={"width_ratios": [1.1, 1]})
    else:
        fig = axes[0].figure
    counts = result.causes
    names = list(counts)
    y = np.arange(len(names))
    axes[0].barh(y, [counts[c] for c in names], color="tab:red")
    for yi, c in zip(y, names):
        axes[0].text(counts[c], yi, f" {counts[c]}", va="center", fontsize=8)
    axes[0].set_yticks(y, names)
    axes[0].invert_yaxis()
    n_ok = sum(f.success for f in result.frames)
    axes[0].set_xlabel(f"failed frames (of {len(result.frames)}; {n_ok} localised)")
    axes[0].set_title("failed frames by cause (first rule that applies)", fontsize=9)
    fl = result.flags
    fnames = list(fl)
    y = np.arange(len(fnames))
    f_ = [np.nan if fl[f]["failed"] is None else fl[f]["failed"] for f in fnames]
    s_ = [np.nan if fl[f]["successful"] is None else fl[f]["successful"] for f in fnames]
    axes[1].barh(y - 0.2, f_, 0.4, color="tab:red", label="failed frames")
    axes[1].barh(y + 0.2, s_, 0.4, color="tab:green", label="successful frames")
    axes[1].set_yticks(y, fnames)
    axes[1].invert_yaxis()
    axes[1].set_xlim(0, 1)
    axes[1].set_xlabel("share of frames with the flag")
    axes[1].set_title("how common each condition is", fontsize=9)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def _birdseye_basis(sm) -> np.ndarray:
    """(2, 3) rows: the east and north directions (the INS's NED frame) in the submap frame, so
    that submap points ``p @ B.T`` are map coordinates seen from above (x east, y north)."""
    R = np.asarray(sm.origin, np.float64)[:3, :3] if sm is not None else np.eye(3)
    return np.stack([R[1], R[0]])


def _draw_camera(ax, T, B, K, image_size, color, label, length=8.0):
    c = B @ T[:3, 3]
    f = B @ T[:3, 0]
    f /= max(np.linalg.norm(f), 1e-9)
    half = math.atan(image_size[1] / 2 / K[0, 0])   # horizontal half field of view
    rot = lambda a: np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])  # noqa: E731
    l, r = c + length * rot(half) @ f, c + length * rot(-half) @ f
    ax.fill([c[0], l[0], r[0]], [c[1], l[1], r[1]], color=color, alpha=0.35, lw=0)
    ax.plot([l[0], c[0], r[0]], [l[1], c[1], r[1]], color=color, lw=1.5, label=label)
    ax.plot(*c, "o", color=color, ms=5, mec="k", mew=0.5)


def plot_query(result: FailureAnalysis, index: int, fig=None, max_map_points: int = 60_000):
    """A query like the paper's Fig. 9: the submap from above with the true (yellow) and estimated
    (red) cameras and lines to the RANSAC inliers (purple); the image with its correspondences
    (inliers green when correct, red when wrong; correct candidates RANSAC did not keep in blue;
    each inlier's line goes to the true projection of its 3D keypoint, so a wrong match shows as a
    long line); the true class map with the SIFT keypoints. Returns the figure."""
    import matplotlib.pyplot as plt

    f = result.frames[index]
    fi = result.frame_inputs(index)
    if fig is None:
        fig = plt.figure(figsize=(15, 5.2))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.25, 1, 1]})
    sm = result.submap(f.run, f.submap)
    B = _birdseye_basis(sm)
    ax = axes[0]
    if sm is not None and len(sm.points):
        step = max(1, len(sm.points) // max_map_points)
        pts = sm.points[::step] @ B.T
        ax.scatter(pts[:, 0], pts[:, 1], s=1.0, c=classes.color_of(sm.labels[::step]), alpha=0.6,
                   rasterized=True, lw=0)
    if fi is not None and len(fi.points3d):
        p3 = fi.points3d @ B.T
        ax.scatter(p3[:, 0], p3[:, 1], s=3, c="k", alpha=0.35, lw=0, label="3D keypoints (database)")
        if fi.visible3d is not None and fi.visible3d.any():
            v = p3[fi.visible3d]
            ax.scatter(v[:, 0], v[:, 1], s=8, facecolors="none", edgecolors="gold", linewidths=0.6,
                       label=f"in view (truth, {len(v)})")
        K, size = fi.K, fi.image_size
    else:
        K, size = np.array([[400.0, 0, 512], [0, 400.0, 512], [0, 0, 1]]), (1024, 1024)
    T_true = np.asarray(fi.T_submap_camera) if fi is not None else None
    if f.T_est is not None and fi is not None and f.inlier.any():
        c = B @ f.T_est[:3, 3]
        ends = fi.points3d[f.volume_idx[f.inlier]] @ B.T
        ok = f.correct[f.inlier] if f.correct is not None else np.zeros(len(ends), bool)
        for e in ends:
            ax.plot([c[0], e[0]], [c[1], e[1]], color="purple", lw=0.5, alpha=0.5)
        ax.scatter(ends[:, 0], ends[:, 1], s=14, c=np.where(ok, "tab:green", "tab:red"), zorder=4,
                   edgecolors="k", linewidths=0.3)
    lo = hi = None
    if T_true is not None:  # keep the view on the submap even for a wildly wrong estimate
        c = B @ T_true[:3, 3]
        if sm is not None and len(sm.points):
            lo, hi = np.percentile(sm.points @ B.T, [1, 99], axis=0)
            lo, hi = np.minimum(lo, c - 10), np.maximum(hi, c + 10)
        else:
            lo, hi = c - 40, c + 40
        if f.T_est is not None:  # show the estimate too when it is near the submap
            e = B @ f.T_est[:3, 3]
            if np.all(e > lo - 30) and np.all(e < hi + 30):
                lo, hi = np.minimum(lo, e - 5), np.maximum(hi, e + 5)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    length = 8.0 if lo is None else max(8.0, 0.12 * float(np.max(hi - lo)))
    if T_true is not None:
        _draw_camera(ax, T_true, B, K, size, "gold", "true camera", length)
    if f.T_est is not None:
        _draw_camera(ax, f.T_est, B, K, size, "red", "estimated camera", length)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m, submap origin)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=7, loc="upper right")
    r = f.record
    ax.set_title(f"submap {f.run[:10]}/{f.submap} from above\n" +
                 ("no pose" if r.t_m is None else f"estimate: {r.t_m:.1f} m, {r.r_deg:.1f} deg off"),
                 fontsize=9)

    # ---- the image with its correspondences
    ax = axes[1]
    image = None
    if result.world_path is not None:
        try:

            image = RobotCarRun(Path(result.world_path) / f.run).image(f.camera, f.timestamp)
        except Exception as e:  # noqa: BLE001 - a figure must not fail for a missing image
            warnings.warn(f"{f.image_id}: cannot read the image ({e})", MMNWarning, stacklevel=2)
    if image is not None:
        ax.imshow(image)
    elif fi is not None:
        ax.set_xlim(0, fi.image_size[1])
        ax.set_ylim(fi.image_size[0], 0)
    if fi is not None and len(fi.kp2d):
        ax.scatter(fi.kp2d[:, 0], fi.kp2d[:, 1], s=4, c="w", alpha=0.6, lw=0)
        if len(f.patch_idx):
            inl = f.inlier
            ok = f.correct if f.correct is not None else np.zeros(len(inl), bool)
            miss = ok & ~inl
            if miss.any():
                q = fi.kp2d[f.patch_idx[miss]]
                ax.scatter(q[:, 0], q[:, 1], s=30, facecolors="none", edgecolors="deepskyblue",
                           linewidths=1.0, label=f"correct, not inlier ({int(miss.sum())})")
            for sel, colour, lab in ((inl & ok, "lime", "inlier, correct"), (inl & ~ok, "red", "inlier, wrong")):
                if not sel.any():
                    continue
                q = fi.kp2d[f.patch_idx[sel]]
                if fi.uv3d_true is not None:
                    t = fi.uv3d_true[f.volume_idx[sel]]
                    for a, b in zip(q, t):
                        if np.isfinite(b).all():
                            ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=0.7, alpha=0.8)
                ax.scatter(q[:, 0], q[:, 1], s=18, c=colour, edgecolors="k", linewidths=0.3,
                           label=f"{lab} ({int(sel.sum())})", zorder=3)
        h, w = fi.image_size
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.legend(fontsize=6, loc="lower left", framealpha=0.7)
    ax.set_axis_off()
    ax.set_title(f"{f.camera} {f.timestamp}: {'SUCCESS' if f.success else 'FAILED'}"
                 f"{'' if f.success else ' (' + str(f.cause) + ')'}\n{f.num_candidates} candidates, "
                 f"{'?' if f.num_correct is None else f.num_correct} correct, {int(f.inlier.sum())} inliers",
                 fontsize=9)

    # ---- the true classes
    ax = axes[2]
    cmap = None
    if result.world_path is not None:
        try:

            cmap = World(result.world_path).truth(f.run).image_class(f.camera, f.timestamp)
        except Exception:  # noqa: BLE001
            cmap = None
    if cmap is not None:
        ax.imshow(classes.color_of(cmap))
    if fi is not None and len(fi.kp2d) and fi.labels2d is not None:
        ax.scatter(fi.kp2d[:, 0], fi.kp2d[:, 1], s=6, c="w", edgecolors="k", linewidths=0.3)
    ax.set_axis_off()
    share = ", ".join(f"{g} {100 * s:.0f}%" for g, s in sorted((f.share_2d or {}).items(),
                                                                 key=lambda kv: -kv[1])[:3])
    ax.set_title(f"true classes; SIFT keypoints on:\n{share or '?'}", fontsize=9)
    fig.tight_layout()
    return fig


# =================================================================================== browser
def browse(result: FailureAnalysis, start: int = 0, show: bool = True):
    """An ipywidgets browser over the analysed frames: a cause filter, a slider and a dropdown
    redraw the Fig. 9-style view and print the frame's record. Returns the widget (None, after
    drawing frame ``start`` statically, when ipywidgets is missing). Works headless: building it
    renders the first frame into its output area."""
    import matplotlib.pyplot as plt

    if not result.frames:
        print("no frames were analysed")
        return None
    try:
        import ipywidgets as W
    except ImportError:
        warnings.warn("ipywidgets is not installed: showing one frame without the browser "
                      "('pip install ipywidgets')", MMNWarning, stacklevel=2)
        print(result.frames[start].describe())
        fig = plot_query(result, start)
        if show:
            plt.show()
        return None

    cause_options = [("all frames", "all"), ("failed frames", "failed"), ("successful", "success")]
    cause_options += [(f"{c} ({n})", c) for c, n in result.causes.items() if n]

    def selection(key):
        if key == "all":
            return list(range(len(result.frames)))
        if key == "failed":
            return [f.index for f in result.frames if not f.success]
        if key == "success":
            return [f.index for f in result.frames if f.success]
        return [f.index for f in result.frames if f.cause == key]

    def label(i):
        f = result.frames[i]
        return f"{i}: {f.camera} {f.timestamp} — {'ok' if f.success else f.cause}"

    filt = W.Dropdown(options=cause_options, value="all", description="show")
    slider = W.IntSlider(min=0, max=len(result.frames) - 1, value=start, description="frame",
                         continuous_update=False)
    pick = W.Dropdown(options=[(label(i), i) for i in range(len(result.frames))], value=start,
                      description="query", layout=W.Layout(width="420px"))
    out = W.Output()
    state = {"busy": False}

    def draw(i):
        out.clear_output(wait=True)
        with out:
            print(result.frames[i].describe())
            fig = plot_query(result, i)
            if show:
                from IPython.display import display

                display(fig)
            plt.close(fig)

    def set_frames(key):
        idx = selection(key) or [start]
        state["busy"] = True
        pick.options = [(label(i), i) for i in idx]
        slider.max = max(len(idx) - 1, 0)
        slider.value = 0
        pick.value = idx[0]
        state["busy"] = False
        draw(idx[0])

    def on_slider(change):
        if state["busy"]:
            return
        state["busy"] = True
        pick.value = pick.options[change["new"]][1]
        state["busy"] = False
        draw(pick.value)

    def on_pick(change):
        if state["busy"] or change["new"] is None:
            return
        state["busy"] = True
        slider.value = [v for _, v in pick.options].index(change["new"])
        state["busy"] = False
        draw(change["new"])

    filt.observe(lambda ch: set_frames(ch["new"]), names="value")
    slider.observe(on_slider, names="value")
    pick.observe(on_pick, names="value")
    box = W.VBox([W.HBox([filt, slider]), pick, out])
    box.draw = draw                # for tests and scripted use
    box.controls = {"filter": filt, "slider": slider, "pick": pick, "output": out}
    draw(start)
    return box


# ==================================================================================== report
def write_report(result: FailureAnalysis, out, examples: int = 2) -> Path:
    """Write the report folder ``out`` atomically: ``failures.md``, ``failures.json`` and the
    figures (``per_class.png``, ``per_class_2d.png``, ``causes.png``, ``examples/<cause>_<n>.png``)
    are written into a temporary folder beside it, which then replaces ``out`` (a previous report
    there is replaced whole; a non-empty folder without ``failures.md`` is refused). Returns the
    Markdown path."""
    import shutil
    import tempfile

    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "failures.md").exists())):
        raise ConfigError("refusing to replace a folder that is not a failure report "
                          "(no failures.md); choose another --out", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        _write_report_files(result, tmp, examples)
        os.chmod(tmp, 0o755)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
            os.replace(out, old / "report")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out / "failures.md"


def _write_report_files(result: FailureAnalysis, out: Path, examples: int) -> None:
    import matplotlib.pyplot as plt

    (out / "examples").mkdir(parents=True, exist_ok=True)

    def save(fig, name):
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        return name

    figs = {"per_class": save(plot_class_metrics(result, "3d"), "per_class.png"),
            "per_class_2d": save(plot_class_metrics(result, "2d"), "per_class_2d.png"),
            "causes": save(plot_causes(result), "causes.png")}
    ex_files = []
    for cause in list(result.causes) + ["success"]:
        for j, f in enumerate(result.examples(cause, examples)):
            name = f"examples/{cause}_{j}.png"
            ex_files.append((cause, f, save(plot_query(result, f.index), name)))
    write_json_atomic(out / "failures.json", result.to_dict())
    s = result.summary
    c = result.config
    md = [f"# Failure analysis ({c['protocol']} protocol)", "",
          f"Dataset `{c['dataset']}`, traversal `{c['traversal']}`, every {c['frame_stride']}th frame "
          f"({len(result.frames)} frames), checkpoint `{c['checkpoint']}`, top-{c['k']}, estimator "
          f"`{c['estimator']}`. Success at {PAPER_GATE[0]:g} m / {PAPER_GATE[1]:g} deg: "
          f"{s['successes']} of {s['frames']} frames"
          + (f" ({100 * s['success_rate']:.1f} %)." if s["success_rate"] is not None else "."), "",
          "## Per class of the 3D keypoint", "", result.table("3d"), f"![per class]({figs['per_class']})", "",
          "## Per class of the SIFT keypoint's pixel", "", result.table("2d"),
          f"![per class 2d]({figs['per_class_2d']})", "",
          "## Failed frames by cause", "",
          "Rules (first that applies; thresholds: " + ", ".join(f"{k_}={v}" for k_, v in c["rules"].items())
          + f"; RANSAC's budget needs a correct share >= {100 * c['min_inlier_ratio']:.1f} %):", "",
          result.cause_table(), "", "Each condition among failed and successful frames:", "",
          format_flag_table(result), f"![causes]({figs['causes']})", "", "## Examples", ""]
    for cause, f, name in ex_files:
        md += [f"### {cause}: `{f.image_id}`", "", "```", f.describe(), "```", f"![{cause}]({name})", ""]
    md += [f"Descriptors {result.timings.get('descriptors_s', 0):.1f} s "
           f"({'cache' if c.get('descriptors_from_cache') else 'computed'}), analysis "
           f"{result.timings.get('analysis_s', 0):.1f} s."]
    write_text_atomic(out / "failures.md", "\n".join(md) + "\n")


# ======================================================================================= CLI
def main(argv=None, prog=None) -> int:
    p = argparse.ArgumentParser(
        prog=prog or "python -m mmn.failures",
        description="Failure analysis of 2D-3D localisation on the held-out traversal (honest protocol, "
                    "explained with the synthetic world's ground truth): per-class match precision "
                    "and inlier shares, failed frames grouped by cause, Fig. 9-style examples. "
                    "Writes OUT/failures.md, OUT/failures.json and figures.")
    p.add_argument("dataset", nargs="?", type=Path, default=None,
                   help="dataset folder (default: the dataset of --preset/--seed, built if missing)")
    p.add_argument("--preset", default="small", help="world preset when no dataset is given (small)")
    p.add_argument("--seed", type=int, default=0, help="world seed when no dataset is given (0)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="model checkpoint (default: the shipped data/checkpoints/matchnet_small.pt)")
    p.add_argument("--traversal", default=None,
                   help="test traversal: a run name, 'all' or 'mapping' (default: the world's test run)")
    p.add_argument("--frame-stride", type=int, default=DEFAULT_FRAME_STRIDE,
                   help=f"analyse every n-th query image of each submap ({DEFAULT_FRAME_STRIDE})")
    p.add_argument("--settings", default="default",
                   help="localisation settings of mmn.localize.SETTINGS (default: the evaluation's "
                        "default); 'none' for plain top-K with the estimator's options")
    p.add_argument("--k", type=int, default=None, help="candidates per patch (default: the settings')")
    p.add_argument("--estimator", default=DEFAULT_ESTIMATOR, choices=("epnp", "magsac"),
                   help=f"PnP + RANSAC estimator ({DEFAULT_ESTIMATOR})")
    p.add_argument("--cache-dir", default="default",
                   help="descriptor cache (default DATASET/cache/descriptors; 'none' for no cache)")
    p.add_argument("--examples", type=int, default=2, help="example figures per cause (2)")
    p.add_argument("--out", type=Path, default=Path("failures"), help="report folder (./failures)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    if a.dataset is None:

        info = ensure_dataset(ensure_world(a.preset, seed=a.seed))
        dataset = info.root
    else:
        dataset = a.dataset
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


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "failures"))
