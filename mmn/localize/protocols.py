"""The evaluation protocols and the frame records: :func:`build_correspondences` turns a query's
retrieval result into labelled putative correspondences, :func:`localize_frame` /
:func:`localize_query` take them through an estimator into a JSON-serialisable :class:`FrameRecord`.

- ``honest``: every top-K candidate of every patch (N·K putative matches), no ground truth used;
  what a user localising a new image gets.
- ``paper``: the authors' oracle filter — only the ground-truth pairs whose true volume is among
  the patch's top-K; frames with fewer than 4 such pairs are *skipped* (not failed).
- ``oracle``: every ground-truth pair (the pipeline's upper bound).
- ``random``: the top-K of random descriptors through the same estimator.
- ``prior``: no correspondences at all, a pose drawn from the estimator's priors
  (:mod:`mmn.localize.prior`): the true floor of every row.

Also :func:`mutual_mask`, a no-ground-truth filter (mutual nearest neighbours).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ConfigError
from ..retrieval import pairwise_sq_distances, top_k
from ..robotcar import G_CAMERA_IMAGE
from ..utils import derive_seed, rng
from .accuracy import PAPER_GATE, pose_errors, within_gate
from .estimators import estimate_pose, ESTIMATORS, MIN_CORRESPONDENCES, PRIOR_ESTIMATORS


PROTOCOLS = ("honest", "paper", "oracle", "random")
#: Every protocol the evaluation driver runs: the four above and the traditional SIFT map baseline
#: (its candidates come from SIFT descriptors, :func:`sift_map_topk`; otherwise as ``honest``).
ALL_PROTOCOLS = PROTOCOLS + ("prior", "sift_map")
#: The same query images localised in another drive's map (:mod:`mmn.localize.cross`).
CROSS_PROTOCOLS = ("cross_honest", "cross_random", "cross_prior")
#: Protocols that never use ground truth (the filters of :class:`LocalizationSettings` apply).
HONEST_PROTOCOLS = ("honest", "random", "prior", "sift_map") + CROSS_PROTOCOLS
#: Protocols that use ground truth to choose correspondences (labelled as such in every table).
ORACLE_PROTOCOLS = ("paper", "oracle")
PROTOCOL_LABELS = {
    "honest": "honest (all top-K candidates, no ground truth)",
    "paper": "paper protocol (oracle-filtered: true pairs within top-K)",
    "oracle": "oracle (all ground-truth pairs; upper bound)",
    "random": "random descriptors (the same estimator, no descriptor information)",
    "prior": "priors only (a pose drawn from what the estimator is told: the floor)",
    "sift_map": "SIFT map (traditional baseline: mapping images at their INS poses, Lidar visibility)",
    "cross_honest": "honest, in another drive's map (submap from a coarse position prior)",
    "cross_random": "random descriptors, in another drive's map",
    "cross_prior": "priors only, in another drive's map (the floor)",
}

#: One colour per protocol in every figure of the kit (the notebooks and the demo), and one line
#: style per estimator, so a protocol keeps its colour from figure to figure.
PROTOCOL_COLORS = {"honest": "tab:blue", "paper": "tab:orange", "oracle": "tab:green",
                   "random": "0.55", "prior": "black", "sift_map": "tab:purple",
                   "cross_honest": "tab:cyan", "cross_random": "0.75", "cross_prior": "0.35"}
ESTIMATOR_LINESTYLES = {"vote": "-", "magsac": "--", "epnp": ":"}


@dataclass
class Correspondences:
    """Putative 2D-3D matches of one query image under one protocol.

    Row i pairs ``points2d[i]`` (patch ``patch_idx[i]``) with ``points3d[i]`` (volume
    ``volume_idx[i]``); ``rank`` is the volume's rank among the patch's candidates and ``distance``
    its descriptor distance (NaN when unknown). ``order`` sorts the rows best first (by distance,
    then rank) for PROSAC. ``correct`` (bool per row) is known when ground-truth pairs were given;
    it is used for analysis only, never by the honest protocol. ``skipped`` frames (the paper
    protocol with fewer than 4 oracle pairs) are not localised and are counted apart from failures.
    """

    protocol: str
    points2d: np.ndarray
    points3d: np.ndarray
    patch_idx: np.ndarray
    volume_idx: np.ndarray
    rank: np.ndarray
    distance: np.ndarray
    order: np.ndarray
    correct: np.ndarray | None = None
    skipped: bool = False
    skip_reason: str = ""

    def __len__(self) -> int:
        return len(self.points2d)

    @property
    def num_correct(self) -> int | None:
        return None if self.correct is None else int(self.correct.sum())


def random_descriptors(num_patches: int, num_volumes: int, seed: int = 0, dim: int = 128, key: Any = 0):
    """(patch, volume) random unit descriptors of the ``random`` baseline (``rng(seed, "random-descriptors", key)``)."""
    g = rng(seed, "random-descriptors", key)
    q = g.standard_normal((int(num_patches), int(dim)))
    d = g.standard_normal((int(num_volumes), int(dim)))
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return q, d


def random_topk(num_patches: int, num_volumes: int, k: int, seed: int = 0, dim: int = 128,
                key: Any = 0):
    """Top-``k`` (indices, squared distances) of random unit descriptors: the lower-bound baseline.

    Descriptors are drawn i.i.d. on the ``dim``-sphere for patches and volumes from
    ``rng(seed, "random-descriptors", key)``; ``key`` (e.g. the frame index) makes frames differ.
    """
    q, d = random_descriptors(num_patches, num_volumes, seed, dim, key)
    if num_patches == 0 or num_volumes == 0:
        kk = 0 if num_volumes == 0 else min(int(k), int(num_volumes))
        return np.zeros((int(num_patches), kk), np.int64), np.zeros((int(num_patches), kk))
    return top_k(q, d, k)


def build_correspondences(protocol: str, topk_idx: np.ndarray | None, topk_dist: np.ndarray | None,
                          kp2d: np.ndarray, kp3d: np.ndarray, gt_pairs: np.ndarray | None = None, *,
                          k: int | None = None, ratio: float | None = None, seed: int = 0,
                          key: Any = 0, min_pairs: int = MIN_CORRESPONDENCES,
                          mask: np.ndarray | None = None) -> Correspondences:
    """Putative correspondences of one query image under ``protocol`` (see the module docstring).

    ``topk_idx`` (P, K') volume indices and ``topk_dist`` (P, K') squared descriptor distances of
    each patch's nearest volumes (as :func:`mmn.retrieval.top_k` returns them), ``kp2d`` (P, 2)
    undistorted patch keypoints, ``kp3d`` (M, 3) volume keypoints (the database), ``gt_pairs``
    (G, 2) ground-truth ``[patch, volume]`` pairs (needed by ``paper`` and ``oracle``; when given
    to the others it only labels rows ``correct``). ``k`` uses the first ``k`` columns (default
    all; for ``random``, the number of random candidates, default K'). ``ratio`` is an optional
    no-ground-truth filter for ``honest``/``random``: keep a patch only when its best distance is
    below ``ratio`` times its second (Lowe's test on L2 distances); off by default. ``mask``
    (P, K') bool keeps only some candidates (another no-ground-truth filter, e.g.
    :func:`mutual_mask`; ``honest``/``sift_map``). ``seed`` and ``key`` seed the ``random``
    descriptors. ``sift_map`` works as ``honest`` on the candidates of the SIFT map
    (:func:`sift_map_topk`).
    """
    if protocol not in ALL_PROTOCOLS:
        raise ConfigError(f"unknown protocol {protocol!r}; choose one of {ALL_PROTOCOLS}")
    kp2d = _points(kp2d, 2, "kp2d")
    kp3d = _points(kp3d, 3, "kp3d")
    P, M = len(kp2d), len(kp3d)
    gt = None
    if gt_pairs is not None:
        gt = np.asarray(gt_pairs, np.int64).reshape(-1, 2)
        if len(gt) and (gt[:, 0].min() < 0 or gt[:, 0].max() >= P or gt[:, 1].min() < 0
                        or gt[:, 1].max() >= M):
            raise ConfigError(f"gt_pairs index outside the {P} patches / {M} volumes")
    if protocol in ORACLE_PROTOCOLS and gt is None:
        raise ConfigError(f"protocol {protocol!r} needs gt_pairs (it is an oracle)")

    if protocol == "random":
        kk = int(k if k is not None else (np.shape(topk_idx)[1] if topk_idx is not None else 5))
        topk_idx, topk_dist = random_topk(P, M, kk, seed=seed, key=key)
    elif protocol != "oracle" or topk_idx is not None:
        topk_idx, topk_dist = _topk_arrays(topk_idx, topk_dist, P, M)
        if k is not None:
            topk_idx, topk_dist = topk_idx[:, :int(k)], topk_dist[:, :int(k)]

    if protocol in HONEST_PROTOCOLS:
        keep_patch = np.ones(P, bool)
        if ratio is not None:
            if topk_dist.shape[1] < 2:
                raise ConfigError("the ratio filter needs at least 2 candidates per patch")
            d = np.sqrt(np.maximum(topk_dist[:, :2], 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                keep_patch = d[:, 0] < ratio * d[:, 1]
        Kc = topk_idx.shape[1]
        patch = np.repeat(np.arange(P), Kc)
        volume = topk_idx.ravel()
        rank = np.tile(np.arange(Kc), P)
        dist = topk_dist.ravel().astype(np.float64)
        sel = np.repeat(keep_patch, Kc)
        if mask is not None and protocol != "random":
            mask = np.asarray(mask, bool)
            if mask.shape[0] != P or mask.shape[1] < Kc:
                raise ConfigError(f"mask must have shape ({P}, >= {Kc}), got {mask.shape}")
            sel &= mask[:, :Kc].ravel()
        patch, volume, rank, dist = patch[sel], volume[sel], rank[sel], dist[sel]
        corr = _make(protocol, kp2d, kp3d, patch, volume, rank, dist, gt, M)
        return corr

    # paper and oracle
    patch, volume = gt[:, 0], gt[:, 1]
    if topk_idx is not None and topk_idx.shape[1]:
        hit = topk_idx[patch] == volume[:, None]  # (G, K)
        in_topk = hit.any(1)
        rank = np.where(in_topk, hit.argmax(1), -1)
        dist = np.where(in_topk, np.take_along_axis(topk_dist[patch], rank.clip(0)[:, None], 1)[:, 0],
                        np.nan)
    else:
        in_topk = np.zeros(len(gt), bool)
        rank = np.full(len(gt), -1)
        dist = np.full(len(gt), np.nan)
    if protocol == "paper":
        patch, volume, rank, dist = patch[in_topk], volume[in_topk], rank[in_topk], dist[in_topk]
    corr = _make(protocol, kp2d, kp3d, patch, volume, rank, dist, gt, M)
    if protocol == "paper" and len(corr) < min_pairs:
        corr.skipped = True
        corr.skip_reason = (f"{len(corr)} ground-truth pairs within the top-{topk_idx.shape[1]} "
                            f"(the paper skips frames with fewer than {min_pairs})")
    return corr


def _points(a, dim: int, name: str) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.size == 0:
        return np.zeros((0, dim))
    if a.ndim != 2 or a.shape[1] != dim:
        raise ConfigError(f"{name} must have shape (N, {dim}), got {a.shape}")
    return a


def _topk_arrays(topk_idx, topk_dist, P: int, M: int):
    if topk_idx is None:
        raise ConfigError("this protocol needs topk_idx (the retrieval result)")
    idx = np.asarray(topk_idx, np.int64)
    if idx.size == 0:
        idx = idx.reshape(P, 0) if P else np.zeros((0, idx.shape[1] if idx.ndim == 2 else 0), np.int64)
    if idx.ndim != 2 or len(idx) != P:
        raise ConfigError(f"topk_idx must have shape ({P}, K) for {P} patches, got {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= M):
        raise ConfigError(f"topk_idx refers to volumes outside the database of {M}")
    if topk_dist is None:
        dist = np.full(idx.shape, np.nan)
    else:
        dist = np.asarray(topk_dist, np.float64).reshape(idx.shape)
    return idx, dist


def _make(protocol, kp2d, kp3d, patch, volume, rank, dist, gt, M) -> Correspondences:
    patch = np.asarray(patch, np.int64)
    volume = np.asarray(volume, np.int64)
    rank = np.asarray(rank, np.int64)
    dist = np.asarray(dist, np.float64)
    # Best first: smaller distance, then smaller rank; rows without a distance go last (stable).
    order = np.lexsort((np.arange(len(patch)), rank, np.where(np.isnan(dist), np.inf, dist)))
    correct = None
    if gt is not None:
        correct = np.isin(patch * M + volume, gt[:, 0] * M + gt[:, 1])
    return Correspondences(protocol=protocol, points2d=kp2d[patch].reshape(-1, 2),
                           points3d=kp3d[volume].reshape(-1, 3), patch_idx=patch, volume_idx=volume,
                           rank=rank, distance=dist, order=order.astype(np.int64), correct=correct)


# =============================================================================== frame records
@dataclass
class FrameRecord:
    """The outcome of one query frame under one protocol and estimator (JSON-serialisable).

    ``status`` is ``"localised"`` (a pose passed the estimator's checks), ``"failed"`` (no pose or
    rejected; see ``failure``/``reason``) or ``"skipped"`` (the paper protocol's < 4 pairs rule).
    Errors are None without a pose or without ground truth; a pose rejected for too few inliers
    keeps its pose and errors (for the failure analysis) but never counts as a success.
    ``time_s`` is the estimator's time (PnP + RANSAC + refinement). ``num_correct`` counts
    ground-truth-correct correspondences, ``num_correct_inliers`` correct ones among the inliers.
    ``frame`` holds free metadata (traversal, submap, camera, timestamp...). ``gate_shares``
    (``prior`` records only): the share of the priors' draws inside each of :data:`GATES`.
    """

    protocol: str
    estimator: str
    status: str
    frame: dict = field(default_factory=dict)
    failure: str | None = None
    reason: str = ""
    num_correspondences: int = 0
    num_correct: int | None = None
    num_inliers: int = 0
    num_correct_inliers: int | None = None
    t_m: float | None = None
    r_deg: float | None = None
    r_euler_rad: float | None = None
    time_s: float = 0.0
    T_world_camera: list | None = None
    gate_shares: list | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "FrameRecord":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    def success(self, gate: tuple[float, float] = PAPER_GATE) -> bool:
        return bool(self.status == "localised" and within_gate(self.t_m, self.r_deg, gate))


def localize_frame(corr: Correspondences, K: np.ndarray, estimator: str = "magsac", *,
                   T_world_camera_true: np.ndarray | None = None,
                   G_camera_image: np.ndarray = G_CAMERA_IMAGE, use_order: bool | None = None,
                   seed: int = 0, frame: Mapping[str, Any] | None = None, prior=None,
                   **estimator_options) -> FrameRecord:
    """Localise one query from its correspondences and measure the result against the truth.

    ``use_order`` passes ``corr.order`` to the estimator (needed for ``sampler="prosac"``; the
    default uses it exactly then). ``estimator_options`` override ``ESTIMATORS[estimator]``.
    ``prior`` (a :class:`mmn.pose_voting.VotePrior`) is what ``estimator="vote"`` needs.
    """
    meta = dict(frame or {})
    if corr.skipped:
        return FrameRecord(corr.protocol, estimator, "skipped", meta, failure="skipped",
                           reason=corr.skip_reason, num_correspondences=len(corr),
                           num_correct=corr.num_correct)
    sampler = estimator_options.get("sampler") or ESTIMATORS.get(estimator, {}).get("sampler")
    if use_order is None:
        use_order = sampler == "prosac"
    if estimator in PRIOR_ESTIMATORS:
        estimator_options = dict(estimator_options, prior=prior, patch_ids=corr.patch_idx,
                                 point_ids=corr.volume_idx)
    res = estimate_pose(corr.points2d, corr.points3d, K, estimator,
                        order=corr.order if use_order else None, seed=seed, **estimator_options)
    rec = FrameRecord(corr.protocol, estimator, "localised" if res.success else "failed", meta,
                      failure=res.failure, reason=res.reason, num_correspondences=len(corr),
                      num_correct=corr.num_correct, num_inliers=res.num_inliers,
                      time_s=res.time_s)
    if corr.correct is not None and res.T_image_world is not None:
        rec.num_correct_inliers = int(corr.correct[res.inliers].sum())
    T_est = res.T_world_camera(G_camera_image)
    if T_est is not None:  # also for rejected poses (too few inliers): was the rejection right?
        rec.T_world_camera = T_est.tolist()
        if T_world_camera_true is not None:
            err = pose_errors(T_est, T_world_camera_true)
            rec.t_m, rec.r_deg = float(err["t_m"]), float(err["r_deg"])
            rec.r_euler_rad = float(err["r_euler_rad"])
    return rec


def localize_query(topk_idx: np.ndarray, topk_dist: np.ndarray, kp2d: np.ndarray, kp3d: np.ndarray,
                   K: np.ndarray, gt_pairs: np.ndarray | None = None,
                   T_world_camera_true: np.ndarray | None = None, *,
                   protocols: Sequence[str] = PROTOCOLS, estimator: str = "magsac",
                   k: int | None = None, ratio: float | None = None, seed: int = 0, key: Any = 0,
                   frame: Mapping[str, Any] | None = None,
                   G_camera_image: np.ndarray = G_CAMERA_IMAGE,
                   **estimator_options) -> dict[str, FrameRecord]:
    """One query image through several protocols with one estimator: ``{protocol: FrameRecord}``.

    Protocols needing ground truth are left out when ``gt_pairs`` is None. ``key`` (e.g. the frame
    index) varies the random baseline and RANSAC seeds between frames.
    """
    out = {}
    for protocol in protocols:
        if protocol in ORACLE_PROTOCOLS and gt_pairs is None:
            continue
        corr = build_correspondences(protocol, topk_idx, topk_dist, kp2d, kp3d, gt_pairs, k=k,
                                     ratio=ratio if protocol in ("honest", "random") else None,
                                     seed=seed, key=key)
        out[protocol] = localize_frame(corr, K, estimator, T_world_camera_true=T_world_camera_true,
                                       G_camera_image=G_camera_image,
                                       seed=derive_seed(seed, "pnp", protocol, key) % (2**31),
                                       frame=frame, **estimator_options)
    return out


# ==================================================================== no-ground-truth filters
def mutual_mask(patch_desc: np.ndarray, volume_desc: np.ndarray, topk_idx: np.ndarray,
                k_back: int = 1) -> np.ndarray:
    """(P, K) bool: candidate (patch p, volume v) is kept when p is among the ``k_back`` nearest
    patches of v as well (mutual nearest neighbours; uses descriptors only, no ground truth)."""
    idx = np.asarray(topk_idx, np.int64)
    P = len(idx)
    if P == 0 or idx.shape[1] == 0 or len(volume_desc) == 0:
        return np.zeros(idx.shape, bool)
    d = pairwise_sq_distances(patch_desc, volume_desc)                    # (P, M)
    kb = min(int(k_back), P)
    # the kb-th smallest distance of every volume column: p is within v's kb nearest patches
    kth = np.partition(d, kb - 1, axis=0)[kb - 1]                          # (M,)
    return np.take_along_axis(d, idx, 1) <= kth[idx]
