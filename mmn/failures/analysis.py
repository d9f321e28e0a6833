"""The failure analysis itself: per frame (:func:`frame_inputs`, :func:`analyze_frame` ->
:class:`FrameAnalysis`), aggregated (:func:`class_metrics`, :func:`cause_counts`,
:func:`flag_prevalence`) and over a dataset (:func:`analyze` -> :class:`FailureAnalysis`).

It is an *analysis*: localisation runs under the **honest** protocol (every top-K candidate into
RANSAC or the vote, no ground truth), then the synthetic world's truth is used to explain the outcome.
:func:`analyze` (one entry point; also ``python -m mmn.failures``) embeds each test submap's ISS
volumes once and the SIFT patches of every ``frame_stride``-th query image
(:func:`mmn.retrieval.embed_test_data`, descriptors cached on disk), retrieves the top-K volumes per
patch, localises with the estimator the demo headlines, gravity-aware pose voting (or PnP + RANSAC:
``estimator="magsac"``/``"epnp"``; :func:`mmn.localize.estimate_pose`), and returns a
:class:`FailureAnalysis`:

* **per class** (:data:`mmn.classes.GROUPS`: ground, facade, window, pole, car, tree; ``other``
  for unknown labels) of the candidate's 3D keypoint -- and, in a second table, of its SIFT
  keypoint's pixel -- the number of candidates, the **match precision** (share of candidates that
  are correct), recall@K of the ground-truth pairs, and the **share of RANSAC inliers** (in all
  frames with a pose and in the successful ones) beside the share of candidates;
* **failed frames grouped by cause**, by explicit rules (:mod:`mmn.failures.rules`), and
  **successes judged by their evidence** -- the correct and near pairs behind the pose; a success
  that none explains is a *chance pass*;
* per frame a :class:`FrameAnalysis` (JSON-serialisable with :meth:`FrameAnalysis.to_dict`, arrays
  kept for drawing).

**Correct candidate (truth).** A candidate (SIFT keypoint, 3D keypoint) is correct when the 3D
keypoint's true position is visible in the image (the true depth map shows no surface in front of
it, :func:`mmn.mining.visible_in_depth_map`) and its true projection with the true camera pose lies
within ``truth_radius_px`` (3 px, the dataset's mining rule) of the SIFT keypoint. Unlike the
dataset's ground-truth pairs (which also need the 3D keypoint matched in >= 3 frames) this counts
every physically right match; the pair-based count (what :class:`mmn.localize.FrameRecord`
calls ``num_correct``) is kept as ``num_correct_gt``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .. import mining
from ..checkpoint import (default_checkpoint as shipped_checkpoint, load_checkpoint,
                          SHIPPED_CHECKPOINT)
from ..dataset import DatasetInfo
from ..errors import ConfigError, MissingFileError, MMNWarning
from ..geometry import project_pinhole
from ..lidar_map import load_map
from ..localize import (build_correspondences, DEFAULT_IMU_TILT_SIGMA_DEG, DEFAULT_SETTINGS,
                        estimate_pose, estimator_config, FrameRecord, G_CAMERA_IMAGE, get_settings,
                        mutual_mask, vote_config, ESTIMATORS,
                        PAPER_GATE, pnp_pose_from_camera, pose_errors, PRIOR_ESTIMATORS,
                        mapping_camera_height, submap_ground, summarize, VoteContext)
from ..pose_voting import checkpoint_likelihood, MatchLikelihood
from ..retrieval import embed_test_data, top_k
from ..utils import derive_seed, progress
from ..sources import open_source
from .rules import (CauseRules, CAUSES, DEFAULT_ESTIMATOR, DEFAULT_FRAME_STRIDE, DEFAULT_K, FLAGS,
                    group_index, GROUP_NAMES, min_inlier_ratio, SUCCESS_FLAGS, VOTE_MISSES)
from .tables import format_cause_table, format_class_table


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
    #: the vote estimator's verified support: (patch, volume) pairs (None for RANSAC)
    support_pairs: np.ndarray | None = field(default=None, repr=False)
    #: the pose's evidence (its inliers and, for the vote, its support), judged with the truth:
    #: pairs within the truth radius (exact), within ``CauseRules.near_px`` (near), and whether the
    #: success is a chance pass (fewer than ``CauseRules.min_explaining`` near pairs); None
    #: without truth or pose
    evidence: int | None = None
    evidence_exact: int | None = None
    evidence_near: int | None = None
    chance_pass: bool | None = None
    #: the vote's estimator failures split (:data:`~mmn.failures.rules.VOTE_MISSES`): the kind and
    #: the verifier's score of the chosen pose (None: no pose) and of the reference pose
    vote_miss: str | None = None
    vote_score_chosen: float | None = None
    vote_score_reference: float | None = None

    @property
    def has_pose(self) -> bool:
        return self.T_est is not None

    @property
    def num_correct_inliers(self) -> int | None:
        return None if self.correct is None else int((self.inlier & self.correct).sum())

    def to_dict(self) -> dict[str, Any]:
        keys = ("index", "image_id", "run", "submap", "camera", "timestamp", "num_patches",
                "num_volumes", "num_visible_3d", "share_2d", "share_3d", "num_candidates",
                "num_correct", "num_correct_gt", "num_gt_pairs", "gt_in_topk", "correct_ratio",
                "success", "cause", "flags")
        d = {k: getattr(self, k) for k in keys}
        d["record"] = self.record.to_dict()
        d["num_inliers"] = int(self.inlier.sum())
        d["num_correct_inliers"] = self.num_correct_inliers
        d["num_support"] = None if self.support_pairs is None else int(len(self.support_pairs))
        for k_ in ("evidence", "evidence_exact", "evidence_near", "chance_pass", "vote_miss",
                   "vote_score_chosen", "vote_score_reference"):
            d[k_] = getattr(self, k_)
        return d

    def describe(self) -> str:
        """A few readable lines (the browser prints them)."""
        r = self.record
        err = ("no pose" if r.t_m is None else f"error {r.t_m:.2f} m / {r.r_deg:.1f} deg")
        lines = [f"[{self.index}] {self.image_id}  (submap {self.submap})",
                 f"  {'SUCCESS' if self.success else 'FAILED'} ({r.status}{', ' + r.failure if r.failure else ''}): "
                 f"{err}, {r.num_inliers} inliers"
                 + ("" if self.num_correct_inliers is None else f" ({self.num_correct_inliers} correct)")
                 + ("" if self.support_pairs is None else f", verified on {len(self.support_pairs)} patches")
                 + ("" if self.evidence_near is None else
                    f"; evidence {self.evidence} pairs: {self.evidence_exact} correct (3 px), "
                    f"{self.evidence_near} near (truth)"),
                 f"  cause: {self.cause or ('CHANCE PASS -- ' + SUCCESS_FLAGS['chance_pass'] if self.chance_pass else '-')}"
                 + (f" -- {CAUSES[self.cause]}" if self.cause in CAUSES else "")
                 + ("" if self.vote_miss is None else
                    f"\n  the vote's {self.vote_miss}: verifier score {_score(self.vote_score_chosen)} at its "
                    f"pose, {_score(self.vote_score_reference)} at the reference pose"),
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


def _score(v: float | None) -> str:
    return "– (no pose)" if v is None else f"{v:.1f}"


def split_vote_failure(verifier, T_image_world, T_submap_camera_ref, K, options: dict):
    """Which kind of the vote's failure (:data:`~mmn.failures.rules.VOTE_MISSES`) a frame is.

    Both poses are scored by the frame's verifier as the vote scores its hypotheses (its pixel
    threshold and depth range, from ``options``, the estimator's options).

    Args:
        verifier: the frame's :class:`mmn.pose_voting.RankVerifier`.
        T_image_world: (4, 4) the vote's pose (None: it returned none).
        T_submap_camera_ref: (4, 4) the reference camera pose in the submap.
        K: (3, 3) the undistorted pinhole matrix.

    Returns:
        (kind, score of the vote's pose or None, score of the reference pose).
    """
    conf = vote_config(estimator_config("vote", **{k: v for k, v in options.items()
                                                   if k in ESTIMATORS["vote"]}))
    T_ref = np.asarray(T_submap_camera_ref, np.float64) @ G_CAMERA_IMAGE      # submap <- image
    ref, _ = verifier.score(T_ref[:3, :3], T_ref[:3, 3], K, conf.reproj_px, conf.max_depth_m)
    chosen = None
    if T_image_world is not None:
        T = np.linalg.inv(np.asarray(T_image_world, np.float64))
        chosen, _ = verifier.score(T[:3, :3], T[:3, 3], K, conf.reproj_px, conf.max_depth_m)
    kind = "search_miss" if chosen is None or ref > chosen else "verification_loss"
    return kind, chosen, float(ref)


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
                  index: int = 0, k: int | None = None, estimator: str = "magsac",
                  settings=None, rules: CauseRules = CauseRules(), seed: int = 0,
                  gate: tuple[float, float] = PAPER_GATE, prior=None, **estimator_options) -> FrameAnalysis:
    """Localise one frame under the honest protocol and explain the outcome with the truth.

    ``patch_desc`` (P, D) and ``volume_desc`` (M, D) are the descriptors of ``fi.kp2d`` and
    ``fi.points3d``. ``settings`` (a :class:`mmn.localize.LocalizationSettings` or its name) makes
    the localisation exactly the evaluation's honest protocol (its K, filters, sampler and
    threshold, and the same RANSAC seed, so the poses are those :func:`mmn.evaluation.evaluate`
    reports); None: plain top-``k`` (default 5) with the estimator's own options.
    ``estimator_options`` override both. ``prior`` (a :class:`mmn.pose_voting.VotePrior`, what
    :meth:`mmn.localize.VoteContext.prior` gives for the query) is what ``estimator="vote"`` needs.
    Never raises on degenerate frames (no patches, empty database): they come back failed, with
    their cause.
    """
    cfg = None
    if settings is not None:
        cfg = get_settings(settings, k=k)
        k = cfg.k_for(estimator)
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
    sampler = options.get("sampler") or estimator_config(estimator).get("sampler")
    if estimator in PRIOR_ESTIMATORS:
        options.update(prior=prior, patch_ids=corr.patch_idx, point_ids=corr.volume_idx)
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

    # ---- the pose's evidence, judged with the truth: its inliers and the vote's support pairs
    support = None if res.support_pairs is None or res.T_image_world is None else \
        np.asarray(res.support_pairs, np.int64).reshape(-1, 2)
    evidence = exact = near = chance_pass = None
    if res.T_image_world is not None:
        pairs = np.stack([corr.patch_idx[inlier], corr.volume_idx[inlier]], 1).reshape(-1, 2)
        if support is not None:
            pairs = np.concatenate([pairs, support])
        pairs = np.unique(pairs, axis=0) if len(pairs) else pairs.astype(np.int64)
        evidence = int(len(pairs))
        if fi.has_truth:
            err_e = np.linalg.norm(fi.uv3d_true[pairs[:, 1]] - fi.kp2d[pairs[:, 0]], axis=1)
            seen = np.asarray(fi.visible3d, bool)[pairs[:, 1]]
            with np.errstate(invalid="ignore"):
                exact = int((seen & (err_e <= fi.truth_radius_px)).sum())
                near = int((seen & (err_e <= rules.near_px)).sum())
    if near is not None:
        chance_pass = bool(success) and near < rules.min_explaining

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
            cause = "estimator_failure"
    vote_miss = score_chosen = score_ref = None
    verifier = getattr(prior, "verifier", None)
    if cause == "estimator_failure" and estimator in PRIOR_ESTIMATORS and verifier is not None \
            and fi.T_submap_camera is not None:
        vote_miss, score_chosen, score_ref = split_vote_failure(verifier, res.T_image_world,
                                                                fi.T_submap_camera, fi.K, options)

    return FrameAnalysis(
        index=int(index), image_id=fi.image_id, run=fi.run, submap=fi.submap, camera=fi.camera,
        timestamp=fi.timestamp, num_patches=P, num_volumes=M, num_visible_3d=num_visible,
        share_2d=share_2d, share_3d=share_3d, num_candidates=n, num_correct=num_correct,
        num_correct_gt=corr.num_correct, num_gt_pairs=int(len(gt)), gt_in_topk=int(gt_hit.sum()),
        correct_ratio=share, record=rec, success=bool(success), cause=cause, flags=flags,
        patch_idx=corr.patch_idx, volume_idx=corr.volume_idx, correct=correct, inlier=inlier,
        cand_group3d=g3_all[corr.volume_idx] if n else np.zeros(0, np.int8), cand_group2d=cand_g2,
        gt_group3d=g3_all[gt[:, 1]] if len(gt) else np.zeros(0, np.int8), gt_group2d=gt_g2,
        gt_hit=gt_hit, visible_groups=vis_groups, chance=chance, T_est=T_est,
        support_pairs=support, evidence=evidence, evidence_exact=exact, evidence_near=near,
        chance_pass=chance_pass, vote_miss=vote_miss, vote_score_chosen=score_chosen,
        vote_score_reference=score_ref)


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
        """The localisation summary (:func:`mmn.localize.summarize`) with ``chance_passes``: the
        successes that fewer than ``CauseRules.min_explaining`` near-correct pairs explain (None
        without truth)."""
        s = summarize(self.records)
        flags = [f.chance_pass for f in self.frames if f.success]
        s["chance_passes"] = None if any(v is None for v in flags) else int(sum(flags))
        s["vote_misses"] = self.vote_misses
        return s

    @property
    def vote_misses(self) -> dict | None:
        """The vote's estimator failures per kind (:data:`~mmn.failures.rules.VOTE_MISSES`); None
        when no frame was split (RANSAC, or a vote without a verifier)."""
        kinds = [f.vote_miss for f in self.frames if f.vote_miss is not None]
        return {k: kinds.count(k) for k in VOTE_MISSES} if kinds else None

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
            show_progress: bool | None = None, likelihood="auto",
            imu_tilt_sigma_deg: float = DEFAULT_IMU_TILT_SIGMA_DEG, **estimator_options) -> FailureAnalysis:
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
    registered name (``mmn.configs.names("localization")``); None: plain top-``k``), so the analysed poses are the
    ones the evaluation reports; ``k`` overrides its K. ``estimator_options`` override
    :data:`mmn.localize.ESTIMATORS` ``[estimator]``.

    ``estimator`` (default ``"vote"``, the one the demo headlines; ``"magsac"``/``"epnp"`` for PnP +
    RANSAC): the vote estimator gets what the evaluation gives it -- each submap's mapped ground,
    the rig's camera height measured on the other traversals' maps, the query's up direction with
    a simulated IMU error of ``imu_tilt_sigma_deg``, and the match ``likelihood`` (``"auto"``: the
    one stored beside the checkpoint, if any; a :class:`mmn.pose_voting.MatchLikelihood`, its file,
    or None: inlier count) -- so its poses are the evaluation's ``honest``/``vote`` poses.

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
        world = open_source(info.world_path)
    except MissingFileError:
        warnings.warn(f"{info.world_path}: no run source behind this dataset; the analysis "
                      "has no ground truth (classes, visibility) and no images", MMNWarning, stacklevel=2)
    if world is not None and not world.has_truth:
        warnings.warn(f"{info.world_path}: RobotCar runs have no ground truth; the analysis has no "
                      "classes or visibility (not available)", MMNWarning, stacklevel=2)
    truths: dict[str, Any] = {}
    cfg = info.config
    vote_contexts: dict[tuple, VoteContext] = {}
    vote_info = None
    if estimator in PRIOR_ESTIMATORS:
        if likelihood == "auto":
            likelihood = checkpoint_likelihood(checkpoint, model) if checkpoint is not None else None
        elif likelihood is not None and not hasattr(likelihood, "log_lr"):
            likelihood = MatchLikelihood.load(likelihood)
        camera_height, mapping_runs = mapping_camera_height(info.world_path, info.meta["world"],
                                                            [sd.run for sd in submaps])
        vote_info = {"camera_height_m": camera_height, "camera_height_from": mapping_runs[:1],
                     "imu_tilt_sigma_deg": float(imu_tilt_sigma_deg),
                     "likelihood": None if likelihood is None else likelihood.source,
                     "verification": "match likelihood" if likelihood is not None else "inlier count"}
    jobs = [(sd, q, pd) for sd in submaps for q, pd in zip(sd.queries, sd.patch_desc)]
    frames: list[FrameAnalysis] = []
    inputs: dict[int, FrameInputs] = {}
    quiet = True if show_progress is False else None
    for i, (sd, q, pd) in enumerate(progress(jobs, desc="failure analysis", disable=quiet)):
        truth = None
        if world is not None:
            if q.run not in truths:
                truths[q.run] = world.truth(q.run) if world.has_truth and \
                    (world.path / "ground_truth" / q.run).is_dir() else None
            truth = truths[q.run]
        fi = frame_inputs(q, truth, cfg)
        inputs[i] = fi
        prior = None
        if vote_info is not None and len(sd.points3d):
            key = (sd.run, int(sd.submap))
            if key not in vote_contexts:
                vote_contexts[key] = VoteContext(submap_ground(info.world_path, sd.run, sd.submap),
                                                 vote_info["camera_height_m"], likelihood=likelihood,
                                                 imu_tilt_sigma_deg=imu_tilt_sigma_deg)
            prior = vote_contexts[key].prior(q, pd, sd.volume_desc, seed=seed)
        frames.append(analyze_frame(fi, pd, sd.volume_desc, index=i, k=k, estimator=estimator,
                                    settings=cfg_settings, rules=rules, seed=seed, prior=prior,
                                    **estimator_options))
    config = {"dataset": str(info.root), "world": str(info.world_path), "checkpoint": ckpt_name,
              "traversal": traversal or info.meta["world"].get("test_run"),
              "frame_stride": int(frame_stride),
              "k": int(cfg_settings.k_for(estimator) if cfg_settings is not None else (k or DEFAULT_K)),
              "settings": None if cfg_settings is None else cfg_settings.to_dict(),
              "estimator": estimator,
              "estimator_options": estimator_options, "vote": vote_info,
              "protocol": "honest", "gate": list(PAPER_GATE),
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
