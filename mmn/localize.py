"""Camera localisation from 2D-3D matches: PnP inside RANSAC, evaluation protocols, pose errors, metrics.

The paper's last stage (Sec. III-D and V): every SIFT patch of a query image is matched to its top-K
nearest ISS volumes of the submap, and the camera pose is solved from these putative 2D-3D
correspondences by PnP inside RANSAC. This module holds the pure, data-free core of that stage:

* :func:`estimate_pose` — three robust estimators behind one call, returning a :class:`PoseResult`:

  - ``"epnp"``, the paper's: ``cv2.solvePnPRansac`` with ``SOLVEPNP_EPNP``, 5000 iterations, 8 px,
    confidence 0.99, no distortion (the authors' settings). It draws 5-point samples, so it needs
    about ``log(0.01) / log(1 - w**5)`` iterations at inlier ratio ``w``: ~4.6e5 at 10 % inliers.
  - ``"magsac"``, a modern one: OpenCV's USAC with MAGSAC++ scoring, a P3P minimal solver (3-point
    samples), SPRT verification and sigma-consensus local optimisation, then Levenberg-Marquardt
    refinement on the inliers (``cv2.solvePnPRefineLM``). Optionally a PROSAC sampler that tries
    the best-ranked matches first (``sampler="prosac"`` with an ``order``).

  - ``"vote"``, gravity-aware pose voting (:mod:`mmn.pose_voting`): with the query's up direction
    (its INS roll and pitch) and the camera's height above the map's ground, every candidate votes
    for (heading, x, y); the peaks are verified with the checkpoint's match likelihood over every
    descriptor rank. It needs a :class:`mmn.pose_voting.VotePrior`; :func:`evaluate` builds one
    per query (:class:`VoteContext`).

  Degenerate input (fewer than 4 correspondences, coincident or collinear points, NaNs, an empty
  database) and solutions with too few inliers come back as a failed :class:`PoseResult` with a
  ``failure`` code and a readable ``reason``: a recorded failure for that frame, never an exception.
* :func:`build_correspondences` — the evaluation protocols, always labelled:

  - ``honest``: every top-K candidate of every patch (N·K putative matches), no ground truth used;
    what a user localising a new image gets.
  - ``paper``: the authors' oracle filter — only the ground-truth pairs whose true volume is among
    the patch's top-K; frames with fewer than 4 such pairs are *skipped* (not failed).
  - ``oracle``: every ground-truth pair (the pipeline's upper bound).
  - ``random``: the top-K of random descriptors (the lower bound).
* :func:`pose_errors` — translation error (m), geodesic rotation error (degrees) and the authors'
  Euler-angle-norm measure (for comparison with their numbers).
* :func:`localize_frame` / :func:`localize_query` — one query through a protocol and an estimator into
  a JSON-serialisable :class:`FrameRecord`; :func:`summarize`, :func:`success_curve`,
  :func:`plot_success_curves` and :func:`format_table` turn records into the paper's metrics, its
  Fig. 8 curves and a Table I-style table.

* The evaluation driver (notebook 06, ``python -m mmn evaluate``): :func:`evaluate` runs every
  protocol and estimator on the same query images of a dataset's held-out traversal (descriptors
  embedded once per submap, optionally cached), returning an :class:`Evaluation` with the frame
  records, the recall of the same frames, a per-traversal Table I (:meth:`Evaluation.table`),
  Fig. 8 curves and the demo's ``results.json`` (:meth:`Evaluation.results`).
  :class:`LocalizationSettings` (named in :data:`SETTINGS`) holds the choices that use no ground
  truth: K, PROSAC ordering, Lowe's ratio test, mutual nearest neighbours, the inlier threshold.
* ``sift_map``, the traditional baseline: :func:`build_sift_map` attaches SIFT descriptors from
  the *mapping* traversals' images to the submap's 3D keypoints; the query's SIFT descriptors are
  matched to them with top-K (:func:`sift_map_topk`) and localised like ``honest``.

Frames: PnP works in OpenCV's camera frame, which is the kit's *image frame* (x right, y down,
z forward); the kit's *camera frame* is x forward, y right, z down, and ``G_camera_image`` maps the
former into the latter. :func:`camera_pose_from_pnp` converts a PnP result into ``T_world_camera``.
"world" here is whatever frame the 3D keypoints are in (the submap frame during evaluation).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .errors import ConfigError, DataFormatError
from .geometry import (invert_se3, make_se3, project_pinhole, ROBOTCAR_MONO_K, ROBOTCAR_MONO_SIZE,
                       rotation_angle, rotation_from_axis_angle, rpy_from_rotation, se3_from_xyzrpy)
from .keypoints import SIFT_BASE_SIGMA, SiftConfig, to_grey, valid_pixel_mask
from .lidar_map import load_map
from .mining import depth_buffer, is_occluded, nearest_within, visible_in_depth_map, zbuffer_depth_at
from .pose_voting import (camera_height_above_ground, gravity_in_image, GroundModel, RankVerifier,
                          vote_pose, VoteConfig, VotePrior)
from .retrieval import pairwise_sq_distances, top_k
from .robotcar import G_CAMERA_IMAGE
from .utils import derive_seed, rng


# ------------------------------------------------------------------------------- configuration
#: Success gates (translation m, rotation degrees); the first is the paper's (Sattler et al.).
PAPER_GATE = (10.0, 45.0)
GATES = (PAPER_GATE, (5.0, 10.0), (2.0, 5.0), (0.5, 2.0))
#: The authors' rotation gate: 0.8 rad on the norm of the Euler angles of R_pred^T R_gt.
AUTHORS_EULER_GATE_RAD = 0.8

PROTOCOLS = ("honest", "paper", "oracle", "random")
#: Every protocol the evaluation driver runs: the four above and the traditional SIFT map baseline
#: (its candidates come from SIFT descriptors, :func:`sift_map_topk`; otherwise as ``honest``).
ALL_PROTOCOLS = PROTOCOLS + ("sift_map",)
#: Protocols that never use ground truth (the filters of :class:`LocalizationSettings` apply).
HONEST_PROTOCOLS = ("honest", "random", "sift_map")
#: Protocols that use ground truth to choose correspondences (labelled as such in every table).
ORACLE_PROTOCOLS = ("paper", "oracle")
PROTOCOL_LABELS = {
    "honest": "honest (all top-K candidates, no ground truth)",
    "paper": "paper protocol (oracle-filtered: true pairs within top-K)",
    "oracle": "oracle (all ground-truth pairs; upper bound)",
    "random": "random descriptors (lower bound)",
    "sift_map": "SIFT map (traditional baseline, honest)",
}

#: Named estimator configurations (hloc style); keyword arguments of :func:`estimate_pose`
#: override them. ``min_inliers`` 4 accepts what OpenCV accepts (the authors counted any pose).
ESTIMATORS: dict[str, dict[str, Any]] = {
    "epnp": {"iterations": 5000, "reproj_px": 8.0, "confidence": 0.99, "min_inliers": 4,
             "sampler": "uniform"},
    "magsac": {"iterations": 100_000, "reproj_px": 8.0, "confidence": 0.99, "min_inliers": 4,
               "sampler": "uniform", "refine_rounds": 3},
    # gravity-aware pose voting (mmn.pose_voting): needs the query's up direction and the map's
    # ground; 3 px is the kit's ground-truth rule, so a correct match is an inlier by definition
    "vote": {"reproj_px": 3.0, "min_inliers": 4, "peaks": 50, "yaw_bins": 120, "cell_m": 1.5},
}
#: Estimators that need a :class:`mmn.pose_voting.VotePrior` (gravity, ground, camera height).
PRIOR_ESTIMATORS = ("vote",)
MIN_CORRESPONDENCES = 4  # PnP with a unique solution; also the paper's skip rule (< 4 pairs)

# Failure codes of PoseResult.failure (grouped by the failure analysis).
FAILURES = ("too_few_correspondences", "non_finite", "degenerate_3d", "degenerate_2d",
            "no_solution", "too_few_inliers", "opencv_error", "no_prior")


# ================================================================================== pose errors
def translation_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Distance (m) between the translations of poses (..., 4, 4) (camera centres for T_world_camera)."""
    T_est, T_true = np.asarray(T_est, np.float64), np.asarray(T_true, np.float64)
    return np.linalg.norm(T_est[..., :3, 3] - T_true[..., :3, 3], axis=-1)


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) of ``R_est^T R_true`` for rotations (..., 3, 3) (or poses (..., 4, 4)).

    The geodesic angle does not depend on the frame the rotations are expressed in.
    """
    R_est, R_true = _rot(R_est), _rot(R_true)
    return np.degrees(rotation_angle(np.swapaxes(R_est, -1, -2) @ R_true))


def euler_norm_error(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """The authors' rotation error (radians): the norm of the roll-pitch-yaw of ``R_est^T R_true``.

    Kept for comparison with their numbers only: unlike the geodesic angle it depends on the frame
    convention and is not a metric (about one axis it equals the angle; about an oblique axis it
    does not).
    """
    R_est, R_true = _rot(R_est), _rot(R_true)
    return np.linalg.norm(rpy_from_rotation(np.swapaxes(R_est, -1, -2) @ R_true), axis=-1)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> dict[str, np.ndarray]:
    """All pose errors between poses (..., 4, 4): ``t_m``, ``r_deg`` (geodesic), ``r_euler_rad``,
    ``r_euler_deg`` (the authors' measure). Non-finite estimates give NaN errors."""
    T_est, T_true = np.asarray(T_est, np.float64), np.asarray(T_true, np.float64)
    with np.errstate(invalid="ignore"):
        euler = euler_norm_error(T_est, T_true)
        return {"t_m": translation_error(T_est, T_true), "r_deg": rotation_error_deg(T_est, T_true),
                "r_euler_rad": euler, "r_euler_deg": np.degrees(euler)}


def within_gate(t_m, r_deg, gate: tuple[float, float] = PAPER_GATE) -> np.ndarray:
    """True where ``t_m <= gate[0]`` and ``r_deg <= gate[1]``; NaN/None (no pose) is never inside."""
    t = _as_float_array(t_m)
    r = _as_float_array(r_deg)
    with np.errstate(invalid="ignore"):
        return (t <= gate[0]) & (r <= gate[1])


def _rot(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, np.float64)
    return R[..., :3, :3]


def _as_float_array(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in np.ravel(np.asarray(values, dtype=object))],
                    dtype=np.float64).reshape(np.shape(values))


# ================================================================================ frame helpers
def camera_pose_from_pnp(T_image_world: np.ndarray,
                         G_camera_image: np.ndarray = G_CAMERA_IMAGE) -> np.ndarray:
    """``T_world_camera`` (kit camera frame: x forward, y right, z down) from a PnP pose.

    ``T_image_world`` maps world points into OpenCV's camera frame (the kit's image frame), as
    ``[R | t]`` from ``solvePnP``; ``G_camera_image`` maps image-frame points into the camera frame.
    """
    return invert_se3(T_image_world) @ invert_se3(G_camera_image)


def pnp_pose_from_camera(T_world_camera: np.ndarray,
                         G_camera_image: np.ndarray = G_CAMERA_IMAGE) -> np.ndarray:
    """Inverse of :func:`camera_pose_from_pnp`: ``T_image_world`` (OpenCV's ``[R | t]``)."""
    return invert_se3(np.asarray(T_world_camera, np.float64) @ np.asarray(G_camera_image, np.float64))


def reprojection_residuals(T_image_world: np.ndarray, points2d: np.ndarray, points3d: np.ndarray,
                           K: np.ndarray) -> np.ndarray:
    """Pixel distance between ``points2d`` and the projection of ``points3d``; inf behind the camera."""
    T = np.asarray(T_image_world, np.float64)
    q = np.asarray(points3d, np.float64) @ T[:3, :3].T + T[:3, 3]
    res = np.full(len(q), np.inf)
    front = q[:, 2] > 1e-9
    uv, _ = project_pinhole(q[front], K)
    res[front] = np.linalg.norm(uv - np.asarray(points2d, np.float64)[front], axis=1)
    return res


def ransac_iterations_needed(inlier_ratio: float, sample_size: int, confidence: float = 0.99) -> float:
    """Iterations for ``confidence`` of drawing one all-inlier sample: log(1-c) / log(1 - w^s)."""
    p = float(inlier_ratio) ** int(sample_size)
    if p <= 0.0:
        return math.inf
    if p >= 1.0:
        return 1.0
    return math.log(1.0 - confidence) / math.log1p(-p)


# ================================================================================== pose solver
@dataclass
class PoseResult:
    """What :func:`estimate_pose` found for one frame.

    ``T_image_world`` is OpenCV's pose (world -> image frame, x right, y down, z forward), None when
    no pose was found. ``inliers`` index the input correspondences; ``residuals_px`` (N,) are the
    reprojection errors of all input correspondences under that pose (empty when there is none).
    A pose rejected for too few inliers is kept (``success=False``, ``failure="too_few_inliers"``).
    ``iterations_bound`` is the adaptive RANSAC bound implied by the final inlier ratio, capped at
    the budget (OpenCV does not report how many iterations it ran).
    """

    success: bool
    estimator: str
    num_correspondences: int
    failure: str | None = None
    reason: str = ""
    T_image_world: np.ndarray | None = None
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    time_s: float = 0.0
    iterations_bound: float | None = None

    @property
    def num_inliers(self) -> int:
        return int(len(self.inliers))

    def T_world_camera(self, G_camera_image: np.ndarray = G_CAMERA_IMAGE) -> np.ndarray | None:
        """The pose in the kit's convention (see :func:`camera_pose_from_pnp`); None on failure."""
        if self.T_image_world is None:
            return None
        return camera_pose_from_pnp(self.T_image_world, G_camera_image)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (no per-correspondence arrays except the inlier indices)."""
        return {"success": self.success, "estimator": self.estimator,
                "num_correspondences": self.num_correspondences, "failure": self.failure,
                "reason": self.reason, "num_inliers": self.num_inliers,
                "inliers": self.inliers.tolist(),
                "T_image_world": None if self.T_image_world is None else self.T_image_world.tolist(),
                "time_s": self.time_s, "iterations_bound": _json_float(self.iterations_bound)}


def estimator_config(estimator: str, **overrides) -> dict[str, Any]:
    """The named configuration ``estimator`` with non-None ``overrides`` applied."""
    if estimator not in ESTIMATORS:
        raise ConfigError(f"unknown PnP estimator {estimator!r}; choose one of {sorted(ESTIMATORS)}")
    conf = dict(ESTIMATORS[estimator])
    for k, v in overrides.items():
        if k not in conf:
            if v is None:
                continue
            raise ConfigError(f"estimator {estimator!r} has no option {k!r} (options: {sorted(conf)})")
        if v is not None:
            conf[k] = v
    if estimator == "vote":
        vote_config(conf)
        return conf
    if conf["sampler"] not in ("uniform", "prosac"):
        raise ConfigError(f"sampler must be 'uniform' or 'prosac', got {conf['sampler']!r}")
    if estimator == "epnp" and conf["sampler"] != "uniform":
        raise ConfigError("the paper's EPnP-RANSAC (cv2.solvePnPRansac) only samples uniformly; "
                          "use estimator='magsac' for sampler='prosac'")
    if not (conf["reproj_px"] > 0 and 0 < conf["confidence"] < 1 and conf["iterations"] >= 1):
        raise ConfigError(f"bad estimator options {conf}: need reproj_px > 0, 0 < confidence < 1, "
                          "iterations >= 1")
    return conf


def vote_config(conf: Mapping[str, Any]):
    """The :class:`mmn.pose_voting.VoteConfig` of an ``ESTIMATORS["vote"]``-style dict (checked)."""

    extra = {k: conf[k] for k in ("peaks", "yaw_bins", "cell_m") if k in conf}
    return VoteConfig(reproj_px=float(conf["reproj_px"]), min_support=int(conf["min_inliers"]),
                      **extra).check()


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray,
                  estimator: str = "magsac", *, reproj_px: float | None = None,
                  iterations: int | None = None, confidence: float | None = None,
                  min_inliers: int | None = None, sampler: str | None = None,
                  order: np.ndarray | None = None, refine_rounds: int | None = None,
                  seed: int = 0, prior=None, patch_ids: np.ndarray | None = None,
                  point_ids: np.ndarray | None = None, peaks: int | None = None,
                  yaw_bins: int | None = None, cell_m: float | None = None) -> PoseResult:
    """Camera pose from putative 2D-3D correspondences by PnP inside RANSAC.

    ``points2d`` (N, 2) are undistorted pixels, ``points3d`` (N, 3) world (submap) points, ``K`` the
    3x3 pinhole matrix of the undistorted image. ``estimator`` is ``"epnp"`` (the paper's),
    ``"magsac"`` (see the module docstring) or ``"vote"`` (gravity-aware pose voting,
    :mod:`mmn.pose_voting`: needs ``prior``, a :class:`mmn.pose_voting.VotePrior`, and uses
    ``patch_ids``/``point_ids`` to count one vote per patch and 3D point; RANSAC's
    ``iterations``/``confidence``/``sampler`` do not apply to it). Options left None take the values of
    ``ESTIMATORS[estimator]``. ``order`` (indices, best match first, e.g. by descriptor distance)
    is used by ``sampler="prosac"`` (magsac only). ``seed`` makes the run reproducible: it seeds
    USAC's generator, and for EPnP (whose OpenCV RNG is fixed internally, ``cv2.setRNGSeed`` has no
    effect on it) it permutes the input order.

    Never raises on bad correspondences: degenerate input gives ``success=False`` with a ``failure``
    code (one of ``FAILURES``) and a ``reason``. Raises :class:`ConfigError` for bad options or K.
    """
    extra = ({"refine_rounds": refine_rounds} if estimator == "magsac" else
             {"peaks": peaks, "yaw_bins": yaw_bins, "cell_m": cell_m} if estimator == "vote" else {})
    conf = estimator_config(estimator, reproj_px=reproj_px, min_inliers=min_inliers,
                            **({} if estimator == "vote" else
                               {"iterations": iterations, "confidence": confidence, "sampler": sampler}),
                            **extra)
    K = _check_K(K)
    t0 = time.perf_counter()
    p2, p3, bad = _prepare_points(points2d, points3d)
    n = len(p2)

    def fail(code: str, reason: str) -> PoseResult:
        return PoseResult(False, estimator, n, failure=code, reason=reason,
                          time_s=time.perf_counter() - t0)

    if bad:
        return fail(*bad)
    if estimator == "vote":
        return _estimate_vote(p2, p3, K, conf, prior, patch_ids, point_ids, t0, fail)
    if order is not None:
        order = np.asarray(order, np.int64).ravel()
        if len(order) != n or (n and not np.array_equal(np.sort(order), np.arange(n))):
            raise ConfigError(f"order must be a permutation of the {n} correspondences")
    elif conf["sampler"] == "prosac":
        raise ConfigError("sampler='prosac' needs an order (best correspondence first)")
    degenerate = _degeneracy(p2, p3)
    if degenerate:
        return fail(*degenerate)

    import cv2

    try:
        if estimator == "epnp":
            rvec, tvec, inliers = _solve_epnp(cv2, p2, p3, K, conf, seed)
        else:
            rvec, tvec, inliers = _solve_magsac(cv2, p2, p3, K, conf, order, seed)
    except cv2.error as e:  # OpenCV's own checks (e.g. a degenerate minimal configuration)
        msg = str(e).strip().splitlines()
        return fail("opencv_error", f"OpenCV failed: {msg[-1] if msg else e}")
    if rvec is None or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return fail("no_solution", f"RANSAC found no pose consistent with {MIN_CORRESPONDENCES} "
                    f"or more of the {n} correspondences at {conf['reproj_px']:g} px")
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    T = make_se3(R, np.asarray(tvec, np.float64).ravel())
    residuals = reprojection_residuals(T, p2, p3, K)
    if estimator == "magsac":  # inliers of the refined pose, same threshold as RANSAC
        inliers = np.flatnonzero(residuals < conf["reproj_px"])
    inliers = np.asarray(inliers, np.int64).ravel()
    sample = 3 if estimator == "magsac" else (4 if n == 4 else 5)
    bound = min(float(conf["iterations"]),
                ransac_iterations_needed(len(inliers) / n, sample, conf["confidence"]))
    result = PoseResult(True, estimator, n, T_image_world=T, inliers=inliers, residuals_px=residuals,
                        iterations_bound=bound)
    if len(inliers) < conf["min_inliers"]:
        result.success, result.failure = False, "too_few_inliers"
        result.reason = (f"best pose has {len(inliers)} inliers at {conf['reproj_px']:g} px, "
                         f"fewer than min_inliers={conf['min_inliers']}")
    result.time_s = time.perf_counter() - t0
    return result


def _estimate_vote(p2, p3, K, conf, prior, patch_ids, point_ids, t0, fail) -> PoseResult:

    n = len(p2)
    if prior is None:
        return fail("no_prior", "the vote estimator needs the query's up direction and the submap's "
                    "ground (a mmn.pose_voting.VotePrior)")
    degenerate = _degeneracy(p2, p3)
    if degenerate:
        return fail(*degenerate)
    ids = []
    for name, a in (("patch_ids", patch_ids), ("point_ids", point_ids)):
        a = np.arange(n) if a is None else np.asarray(a, np.int64).ravel()
        if len(a) != n:
            raise ConfigError(f"{name} must have one entry per correspondence ({n}), got {len(a)}")
        ids.append(a)
    r = vote_pose(p2, p3, K, prior.gravity_image, prior.ground, prior.camera_height_m,
                  patch_ids=ids[0], point_ids=ids[1], verifier=prior.verifier, config=vote_config(conf))
    if r.T_image_world is None:
        return fail(r.failure or "no_solution", r.reason)
    T = r.T_image_world
    result = PoseResult(r.failure is None, "vote", n, failure=r.failure, reason=r.reason, T_image_world=T,
                        inliers=r.inliers, residuals_px=reprojection_residuals(T, p2, p3, K),
                        iterations_bound=float(r.hypotheses))
    result.time_s = time.perf_counter() - t0
    return result


def _check_K(K) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"K must be a finite 3x3 pinhole matrix with fx, fy > 0, got {K.tolist()}")
    return K


def _prepare_points(points2d, points3d):
    """Float64 (N, 2) and (N, 3) arrays and an optional (failure code, reason)."""
    p2 = np.asarray(points2d, np.float64)
    p3 = np.asarray(points3d, np.float64)
    if p2.size == 0 and p3.size == 0:  # an empty database or no patches: no correspondences
        return np.zeros((0, 2)), np.zeros((0, 3)), (
            "too_few_correspondences", f"0 correspondences (need at least {MIN_CORRESPONDENCES})")
    if p2.ndim != 2 or p2.shape[1] != 2 or p3.ndim != 2 or p3.shape[1] != 3 or len(p2) != len(p3):
        raise ConfigError(f"expected points2d (N, 2) and points3d (N, 3), got {p2.shape} and {p3.shape}")
    n = len(p2)
    finite = np.isfinite(p2).all(1) & np.isfinite(p3).all(1)
    if not finite.all():
        return p2, p3, ("non_finite", f"{int((~finite).sum())} of {n} correspondences contain NaN or "
                        "inf (an upstream bug: keypoints must be finite)")
    if n < MIN_CORRESPONDENCES:
        return p2, p3, ("too_few_correspondences",
                        f"{n} correspondences (need at least {MIN_CORRESPONDENCES})")
    return p2, p3, None


def _rank_tolerance(points: np.ndarray):
    centred = points - points.mean(0)
    s = np.linalg.svd(centred, compute_uv=False)
    return s, 1e-9 * max(1.0, float(np.abs(points).max()))


def _degeneracy(p2: np.ndarray, p3: np.ndarray):
    """(failure code, reason) when no unique pose can come out of these correspondences, else None."""
    n2 = len(np.unique(p2, axis=0))
    n3 = len(np.unique(p3, axis=0))
    if n2 < MIN_CORRESPONDENCES or n3 < MIN_CORRESPONDENCES:
        return ("too_few_correspondences", f"only {n2} distinct 2D and {n3} distinct 3D points among "
                f"{len(p2)} correspondences (need {MIN_CORRESPONDENCES} of each)")
    s3, tol3 = _rank_tolerance(p3)
    if s3[1] <= max(tol3, 1e-7 * s3[0]):
        return ("degenerate_3d", "the 3D points are collinear: the rotation about their line "
                "is undetermined")
    s2, tol2 = _rank_tolerance(p2)
    if s2[1] <= max(tol2, 1e-7 * s2[0]):
        return ("degenerate_2d", "the 2D points are collinear (the 3D points lie in a plane through "
                "the camera centre): the pose is undetermined")
    return None


def _solve_epnp(cv2, p2, p3, K, conf, seed):
    """The authors' call. OpenCV's classic RANSAC uses a fixed internal RNG state, so the seed
    permutes the input order instead (a different but reproducible sample sequence)."""
    perm = rng(seed, "epnp-order").permutation(len(p2))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        np.ascontiguousarray(p3[perm]), np.ascontiguousarray(p2[perm]), K, None,
        iterationsCount=int(conf["iterations"]), reprojectionError=float(conf["reproj_px"]),
        confidence=float(conf["confidence"]), flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None:
        return None, None, None
    return rvec, tvec, np.sort(perm[np.asarray(inl).ravel()])


def _solve_magsac(cv2, p2, p3, K, conf, order, seed):
    """USAC (MAGSAC++ score, sigma-consensus LO, P3P samples), then LM refinement on the inliers."""
    params = cv2.UsacParams()
    params.threshold = float(conf["reproj_px"])
    params.confidence = float(conf["confidence"])
    params.maxIterations = int(conf["iterations"])
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.loSampleSize = 50  # OpenCV's USAC_MAGSAC preset for non-homography models
    params.loIterations = 10
    params.randomGeneratorState = derive_seed(seed, "usac") % (2**31 - 1)
    perm = np.arange(len(p2))
    if conf["sampler"] == "prosac":
        params.sampler = cv2.SAMPLING_PROSAC
        perm = order  # PROSAC expects the input sorted best first
    else:
        params.sampler = cv2.SAMPLING_UNIFORM
    ok, _, rvec, tvec, inl = cv2.solvePnPRansac(np.ascontiguousarray(p3[perm]),
                                                np.ascontiguousarray(p2[perm]), K.copy(), None,
                                                params=params)
    if not ok or inl is None or len(inl) == 0:
        return None, None, None
    rvec = np.asarray(rvec, np.float64).reshape(3, 1)
    tvec = np.asarray(tvec, np.float64).reshape(3, 1)
    inliers = np.sort(perm[np.asarray(inl).ravel()])
    # Refine on the inliers, re-select them, repeat until the set is stable.
    for _ in range(int(conf["refine_rounds"])):
        if len(inliers) < MIN_CORRESPONDENCES:
            break
        rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(p3[inliers]),
                                          np.ascontiguousarray(p2[inliers]), K, None,
                                          rvec.copy(), tvec.copy())
        R, _ = cv2.Rodrigues(rvec)
        res = reprojection_residuals(make_se3(R, tvec.ravel()), p2, p3, K)
        new = np.flatnonzero(res < conf["reproj_px"])
        if np.array_equal(new, inliers):
            break
        inliers = new
    return rvec, tvec, inliers


# ==================================================================================== protocols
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
    ``frame`` holds free metadata (traversal, submap, camera, timestamp...).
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


# ================================================================================== aggregation
def _records(records: Iterable) -> list[FrameRecord]:
    return [r if isinstance(r, FrameRecord) else FrameRecord.from_dict(r) for r in records]


def _errors(recs: list[FrameRecord], attr: str) -> np.ndarray:
    """Per-frame errors with inf where no pose (failed, skipped, rejected, or no ground truth)."""
    v = np.array([np.inf if (r.status != "localised" or getattr(r, attr) is None)
                  else getattr(r, attr) for r in recs], np.float64)
    return v


def summarize(records: Iterable, gates: Sequence[tuple[float, float]] = GATES) -> dict[str, Any]:
    """Metrics of a set of frame records (one protocol and estimator), JSON-serialisable.

    Rates are over *all* frames (skipped and failed frames count as not localised), so protocols
    evaluated on the same frames compare directly; ``success_rate_evaluated`` excludes skipped
    frames (the paper's denominator is not documented). ``median_*`` are over frames with a pose
    (``localised``); ``mean_*_success``/``median_*_success`` over successful frames at the paper's
    gate, as the paper averages. ``success_rate_authors`` uses their Euler-norm gate (10 m, 0.8 rad).
    ``frames_with_4_correct(_rate)``: frames whose candidates hold at least 4 ground-truth-correct
    matches -- the most that any outlier filter or RANSAC could localise from these candidates
    (a diagnostic; the protocol itself never looks at ground truth).
    """
    recs = _records(records)
    n = len(recs)
    t = _errors(recs, "t_m")
    r = _errors(recs, "r_deg")
    e = _errors(recs, "r_euler_rad")
    status = np.array([x.status for x in recs])
    localised = status == "localised"
    skipped = int((status == "skipped").sum())
    evaluated = n - skipped
    ok = within_gate(t, r, PAPER_GATE) if n else np.zeros(0, bool)
    inl = np.array([x.num_inliers for x in recs], np.float64)
    times = np.array([x.time_s for x in recs if x.status != "skipped"], np.float64)
    fails: dict[str, int] = {}
    for x in recs:
        if x.status == "failed":
            fails[x.failure or "unknown"] = fails.get(x.failure or "unknown", 0) + 1
    corr_ratio = [x.num_correct / x.num_correspondences for x in recs
                  if x.num_correct is not None and x.num_correspondences > 0]
    # A ceiling for any outlier filter: PnP needs at least 4 correct matches among the candidates.
    reachable = [x.num_correct >= MIN_CORRESPONDENCES for x in recs if x.num_correct is not None]
    out: dict[str, Any] = {
        "protocol": _common(recs, "protocol"),
        "estimator": _common(recs, "estimator"),
        "frames": n,
        "evaluated": evaluated,
        "skipped": skipped,
        "failed": int((status == "failed").sum()),
        "localised": int(localised.sum()),
        "failures": fails,
        "successes": int(ok.sum()),
        "success_rate": _rate(ok.sum(), n),
        "success_rate_evaluated": _rate(ok.sum(), evaluated),
        "success_rate_authors": _rate(((t <= PAPER_GATE[0]) & (e <= AUTHORS_EULER_GATE_RAD)).sum(), n),
        "gates": [{"t_m": g[0], "r_deg": g[1], "successes": int(within_gate(t, r, g).sum()),
                   "success_rate": _rate(within_gate(t, r, g).sum(), n)} for g in gates],
        "median_t_m": _stat(np.median, t[localised & np.isfinite(t)]),
        "median_r_deg": _stat(np.median, r[localised & np.isfinite(r)]),
        "median_t_m_success": _stat(np.median, t[ok]),
        "median_r_deg_success": _stat(np.median, r[ok]),
        "mean_t_m_success": _stat(np.mean, t[ok]),
        "mean_r_deg_success": _stat(np.mean, r[ok]),
        "mean_r_euler_deg_success": _stat(np.mean, np.degrees(e[ok])),
        "mean_inliers": _stat(np.mean, inl[localised]),
        "mean_inliers_success": _stat(np.mean, inl[ok]),
        "mean_correspondences": _stat(np.mean, np.array([x.num_correspondences for x in recs], float)),
        "mean_correct_ratio": _stat(np.mean, np.array(corr_ratio, float)),
        "frames_with_4_correct": int(sum(reachable)) if reachable else None,
        "frames_with_4_correct_rate": _rate(sum(reachable), n) if reachable else None,
        "mean_time_s": _stat(np.mean, times),
        "median_time_s": _stat(np.median, times),
    }
    return out


def _common(recs, attr):
    vals = sorted({getattr(r, attr) for r in recs})
    return vals[0] if len(vals) == 1 else (vals or None)


def _rate(k, n) -> float | None:
    return float(k) / n if n else None


def _stat(fn, a: np.ndarray) -> float | None:
    a = np.asarray(a, np.float64)
    v = float(fn(a)) if a.size else None
    return v if v is not None and np.isfinite(v) else None


def _json_float(v):
    return None if v is None or not np.isfinite(v) else float(v)


def group_records(records: Iterable, by: Sequence[str] = ("protocol",)) -> dict[tuple, list]:
    """Group records by record fields or ``frame`` metadata keys (e.g. ``("traversal", "protocol")``)."""
    groups: dict[tuple, list] = {}
    for rec in _records(records):
        key = tuple(getattr(rec, b) if b in FrameRecord.__dataclass_fields__ else rec.frame.get(b)
                    for b in by)
        groups.setdefault(key, []).append(rec)
    return groups


def success_curve(records: Iterable, thresholds: np.ndarray, kind: str = "t",
                  r_gate_deg: float | None = None, t_gate_m: float | None = None) -> np.ndarray:
    """Share of all frames localised within each threshold (the paper's Fig. 8).

    ``kind="t"``: translation thresholds (m), optionally also requiring ``r_deg <= r_gate_deg``;
    ``kind="r"``: rotation thresholds (degrees), optionally requiring ``t_m <= t_gate_m``.
    Frames without a pose count as never localised.
    """
    recs = _records(records)
    if not recs:
        return np.full(len(np.atleast_1d(thresholds)), np.nan)
    t, r = _errors(recs, "t_m"), _errors(recs, "r_deg")
    thr = np.asarray(thresholds, np.float64)
    if kind == "t":
        err, keep = t, (r <= r_gate_deg) if r_gate_deg is not None else np.ones(len(t), bool)
    elif kind == "r":
        err, keep = r, (t <= t_gate_m) if t_gate_m is not None else np.ones(len(r), bool)
    else:
        raise ConfigError(f"kind must be 't' or 'r', got {kind!r}")
    return ((err[None, :] <= thr[:, None]) & keep[None, :]).mean(1)


def plot_success_curves(records_by_label: Mapping[str, Iterable], t_max_m: float = 20.0,
                        r_max_deg: float = 45.0, axes=None, title: str | None = None):
    """Cumulative success ratio over translation and rotation thresholds, one line per label.

    Returns the matplotlib figure. The translation panel also requires rotation <= 45 deg and the
    rotation panel translation <= 10 m (the paper's gate), as its Fig. 8 counts localised frames.
    """
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    else:
        fig = axes[0].figure
    t_thr = np.linspace(0, t_max_m, 201)
    r_thr = np.linspace(0, r_max_deg, 181)
    for label, recs in records_by_label.items():
        recs = _records(recs)
        axes[0].plot(t_thr, success_curve(recs, t_thr, "t", r_gate_deg=PAPER_GATE[1]), label=label)
        axes[1].plot(r_thr, success_curve(recs, r_thr, "r", t_gate_m=PAPER_GATE[0]), label=label)
    axes[0].set(xlabel="translation error threshold (m)", ylabel="ratio of localised frames",
                ylim=(0, 1), xlim=(0, t_max_m))
    axes[1].set(xlabel="rotation error threshold (deg)", ylim=(0, 1), xlim=(0, r_max_deg))
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


TABLE_COLUMNS = (("frames", "Frames", "d"), ("skipped", "Skipped", "d"),
                 ("successes", "Successes", "d"), ("success_rate", "Success", "%"),
                 ("mean_t_m_success", "Avg T err (m)", ".2f"),
                 ("mean_r_deg_success", "Avg R err (deg)", ".2f"),
                 ("mean_inliers_success", "Avg inliers", ".1f"),
                 ("median_t_m", "Median T (m)", ".2f"), ("median_r_deg", "Median R (deg)", ".2f"),
                 ("mean_time_s", "Time/frame (s)", ".3f"))


def format_table(summaries: Mapping[Any, Mapping[str, Any]], markdown: bool = True,
                 columns: Sequence[tuple[str, str, str]] = TABLE_COLUMNS) -> str:
    """A Table I-style table: one row per summary (key: a label or a tuple such as
    ``(traversal, protocol)``), columns from :func:`summarize`. Averages are over successes at
    (10 m, 45 deg), as in the paper; oracle protocols are marked with '*'."""
    header = ["", *[c[1] for c in columns]]
    rows = []
    for key, s in summaries.items():
        label = " / ".join(str(k) for k in key) if isinstance(key, tuple) else str(key)
        if s.get("protocol") in ORACLE_PROTOCOLS:
            label += " *"
        cells = [label]
        for name, _, fmt in columns:
            v = s.get(name)
            if v is None:
                cells.append("–")
            elif fmt == "%":
                cells.append(f"{100 * v:.1f} %")
            else:
                cells.append(format(v, fmt))
        rows.append(cells)
    note = "* uses ground truth to choose correspondences (oracle)."
    if markdown:
        rule = "|" + "|".join(["---"] + ["---:"] * len(columns)) + "|"
        lines = ["| " + " | ".join(header) + " |", rule]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines) + f"\n\n{note}\n"
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt_row = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                  for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt_row(header), fmt_row(["-" * w for w in widths]), *map(fmt_row, rows), note])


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


# ================================================================================ the settings
@dataclass(frozen=True)
class LocalizationSettings:
    """How putative correspondences become a pose; every option uses descriptors only.

    ``k``: candidates per patch (the paper's 5). ``sampler``: ``"prosac"`` tries the candidates
    with the smallest descriptor distance first (MAGSAC only; EPnP samples uniformly).
    ``ratio``: Lowe's ratio test on the patch's first two candidate distances (None: off).
    ``mutual_k``: keep a candidate only when the patch is among the volume's ``mutual_k`` nearest
    patches (None: off). ``reproj_px``: the RANSAC inlier threshold; None keeps the estimator's
    (the paper's 8 px), ``"scaled"`` uses 8 px times fx / 400 (the paper's threshold at this
    camera's resolution). The filters apply to the no-ground-truth protocols (honest, random,
    sift_map); the oracle protocols take every pair they are given.
    """

    k: int = 5
    sampler: str = "uniform"
    ratio: float | None = None
    mutual_k: int | None = None
    reproj_px: float | str | None = None
    iterations: int | None = None
    min_inliers: int | None = None

    def reproj_for(self, K: np.ndarray) -> float | None:
        if self.reproj_px == "scaled":
            return 8.0 * float(np.asarray(K)[0, 0]) / 400.0
        return None if self.reproj_px is None else float(self.reproj_px)

    def estimator_options(self, estimator: str, K: np.ndarray) -> dict:
        opts = {"reproj_px": self.reproj_for(K), "iterations": self.iterations,
                "min_inliers": self.min_inliers}
        if estimator in PRIOR_ESTIMATORS:       # its own 3 px default; no RANSAC iterations
            opts = {"reproj_px": None if self.reproj_px is None else opts["reproj_px"],
                    "min_inliers": self.min_inliers}
        if estimator == "magsac":
            opts["sampler"] = self.sampler
        return {k: v for k, v in opts.items() if v is not None}

    def to_dict(self) -> dict:
        return asdict(self)


#: Named settings. ``paper``: the authors' (top-5, every candidate, uniform sampling, 8 px).
#: ``kit``: the kit's default, chosen on the validation slice (the test submaps of the mapping
#: traversals, never the held-out traversal) -- see notebook 06 and the evaluation report.
SETTINGS: dict[str, LocalizationSettings] = {
    "paper": LocalizationSettings(),
    "kit": LocalizationSettings(k=5, sampler="prosac"),
}
DEFAULT_SETTINGS = "kit"


def get_settings(settings: str | LocalizationSettings | Mapping | None = None, **overrides) -> LocalizationSettings:
    """A :class:`LocalizationSettings` from a name in :data:`SETTINGS`, a dict, or as given."""
    if settings is None:
        settings = DEFAULT_SETTINGS
    if isinstance(settings, str):
        if settings not in SETTINGS:
            raise ConfigError(f"unknown localisation settings {settings!r}; choose one of {sorted(SETTINGS)}")
        settings = SETTINGS[settings]
    elif isinstance(settings, Mapping):
        settings = LocalizationSettings(**settings)
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if overrides:
        from dataclasses import replace

        settings = replace(settings, **overrides)
    if settings.k < 1 or settings.sampler not in ("uniform", "prosac"):
        raise ConfigError(f"bad localisation settings {settings}: need k >= 1, sampler uniform/prosac")
    return settings


# ================================================================================ the SIFT map
@dataclass
class SiftMap:
    """The traditional baseline's map of one test submap: SIFT descriptors from the mapping
    traversals' images attached to the submap's 3D keypoints.

    ``descriptors`` (R, 128) float32, ``keypoint`` (R,) the 3D keypoint (row of the submap's
    ``points3d``) each descriptor describes; one row per (keypoint, mapping view). ``views`` counts
    the mapping images used, ``registered`` tells whether the mapping images were placed with the
    world's true poses (``"truth"``) or with their INS (``"ins"``).
    """

    descriptors: np.ndarray
    keypoint: np.ndarray
    views: int
    runs: list
    registered: str

    def __len__(self) -> int:
        return int(len(self.keypoint))

    @property
    def keypoints_described(self) -> int:
        return int(len(np.unique(self.keypoint)))


@dataclass(frozen=True)
class SiftMapConfig:
    """How the SIFT map is built (see :func:`build_sift_map`)."""

    max_views_per_run: int = 8          # mapping images per traversal and camera, evenly spaced
    min_keypoints_in_view: int = 20     # a mapping image must see this many 3D keypoints
    max_depth_m: float = 40.0
    match_radius_px: float = 3.0        # nearest detected SIFT keypoint to the projection (paper's rule)
    use_truth: bool = True              # register the mapping images with the true poses when known


def _sift_descriptors(grey: np.ndarray, kp: np.ndarray | None = None, mask=None, detector=None):
    """(keypoints (N, 4) u, v, scale, orientation; descriptors (N, 128) float32): detected when
    ``kp`` is None, else computed at the given keypoints (scale = sigma / 1.6, as the kit stores)."""
    import cv2

    sift = detector if detector is not None else SiftConfig().create()
    if kp is None:
        m = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8)
        kps, desc = sift.detectAndCompute(grey, m)
    else:
        kp = np.asarray(kp, np.float64).reshape(-1, 4)
        kps = [cv2.KeyPoint(float(u), float(v), float(2 * SIFT_BASE_SIGMA * s), float(a), 0, 0, i)
               for i, (u, v, s, a) in enumerate(kp)]
        if not kps:
            return np.zeros((0, 4)), np.zeros((0, 128), np.float32)
        kps, desc = sift.compute(grey, kps)
    if not kps or desc is None:
        return np.zeros((0, 4)), np.zeros((0, 128), np.float32)
    arr = np.array([(k.pt[0], k.pt[1], k.size / (2 * SIFT_BASE_SIGMA), k.angle, k.class_id) for k in kps])
    desc = np.asarray(desc, np.float32)
    if kp is not None:  # OpenCV may drop keypoints at the border: put rows back in the given order
        out = np.full((len(kp), 128), np.nan, np.float32)
        out[arr[:, 4].astype(np.int64)] = desc
        return kp[:, :4], out
    return arr[:, :4], desc


def query_sift_descriptors(query) -> np.ndarray:
    """(P, 128) SIFT descriptors of a :class:`mmn.dataset.TestQuery`'s keypoints (NaN rows where
    OpenCV could not describe one)."""

    if len(query.keypoints) == 0:
        return np.zeros((0, 128), np.float32)
    return _sift_descriptors(to_grey(query.image()), query.keypoints[:, :4])[1]


def build_sift_map(world, run: str, submap: int, points3d: np.ndarray, image_size: tuple[int, int],
                   points3d_true: np.ndarray | None = None, config: SiftMapConfig | None = None,
                   mapping_runs: Sequence[str] | None = None) -> SiftMap:
    """The SIFT map of test submap ``submap`` of ``run`` (see :class:`SiftMap`).

    For every mapping traversal (every run but ``run``) and camera, the images whose camera sees at
    least ``min_keypoints_in_view`` of the submap's 3D keypoints within ``max_depth_m`` are found
    from the poses alone; ``max_views_per_run`` of them, evenly spaced in time, are used. In each,
    SIFT keypoints are detected (OpenCV, the kit's settings) and every visible 3D keypoint takes the
    descriptor of the nearest detected SIFT keypoint within ``match_radius_px`` of its projection
    (the paper's correspondence rule). Visibility: the world's depth image when registered with the
    truth, else a z-buffer of the submap's Lidar points.

    Registration (a decision, documented): with ``use_truth`` and a synthetic world the mapping
    images are placed with their TRUE poses relative to the submap's true frame -- an idealised,
    perfectly registered SIFT map (a real one is built from the same images by SfM, so its 2D-3D
    associations are self-consistent; INS drift between traversals would otherwise blur the
    association, making the baseline weaker than a real one). The query side stays honest: its
    SIFT descriptors are matched to the map's with top-K, no ground truth.
    """

    cfg = config or SiftMapConfig()
    lmap = load_map(world.path / "maps" / run)
    entry = lmap.submaps[int(submap)]
    truth_ok = (cfg.use_truth and points3d_true is not None and entry.get("origin_true") is not None
                and np.all(np.isfinite(points3d_true)))
    X = np.asarray(points3d_true if truth_ok else points3d, np.float64)
    origin = np.asarray(entry["origin_true"] if truth_ok else entry["origin"], np.float64)
    inv_origin = invert_se3(origin)
    runs = [r for r in (mapping_runs or world.runs) if r != run]
    sift = SiftConfig().create()
    descs, kps_idx, views = [], [], 0
    zbuf_points = None
    if len(X) == 0:
        return SiftMap(np.zeros((0, 128), np.float32), np.zeros(0, np.int64), 0, runs,
                       "truth" if truth_ok else "ins")
    for mrun in runs:
        rc = world.run(mrun)
        truth = world.truth(mrun) if truth_ok else None
        ins = truth.ins_true if truth_ok else rc.ins
        for cam in rc.cameras:
            ts = rc.timestamps(cam)
            t0, t1 = ins.time_range
            ts = ts[(ts >= t0) & (ts <= t1)]
            if len(ts) == 0:
                continue
            T = inv_origin @ ins.poses_at(ts) @ rc.rig.T_ins_camera(cam)        # T_submap_camera
            model = rc.camera_model(cam)
            # how many keypoints each frame sees (poses only): in front, within range, in the image
            T_ic = np.linalg.inv(T @ model.G_camera_image)                       # image <- submap
            q = np.einsum("nij,mj->nmi", T_ic[:, :3, :3], X) + T_ic[:, None, :3, 3]
            z = q[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = model.K[0, 0] * q[..., 0] / z + model.K[0, 2]
                v = model.K[1, 1] * q[..., 1] / z + model.K[1, 2]
            h, w = size = tuple(int(x) for x in image_size)
            with np.errstate(invalid="ignore"):
                seen = ((z > 0.5) & (z < cfg.max_depth_m) & (u >= 0) & (u <= w - 1)
                        & (v >= 0) & (v <= h - 1))
            cand = np.flatnonzero(seen.sum(1) >= cfg.min_keypoints_in_view)
            if len(cand) == 0:
                continue
            pick = cand[np.unique(np.round(np.linspace(0, len(cand) - 1,
                                                       min(cfg.max_views_per_run, len(cand)))).astype(int))]
            mask = valid_pixel_mask(model, size)
            for f in pick:
                img = rc.image(cam, ts[f])
                kp2, d2 = _sift_descriptors(to_grey(img), mask=mask, detector=sift)
                views += 1
                vis = np.flatnonzero(seen[f])
                uv = np.c_[u[f, vis], v[f, vis]]
                if truth_ok:
                    ok = visible_in_depth_map(truth.image_depth(cam, ts[f]), uv, z[f, vis])
                else:
                    if zbuf_points is None:
                        sm = lmap.load_submap(int(submap))
                        zbuf_points = (np.concatenate([sm.points, sm.ground_points])
                                       if sm.ground_points is not None else sm.points).astype(np.float64)
                    qz = zbuf_points @ T_ic[f, :3, :3].T + T_ic[f, :3, 3]
                    with np.errstate(divide="ignore", invalid="ignore"):
                        uvz = np.c_[model.K[0, 0] * qz[:, 0] / qz[:, 2] + model.K[0, 2],
                                    model.K[1, 1] * qz[:, 1] / qz[:, 2] + model.K[1, 2]]
                    zb = depth_buffer(uvz, qz[:, 2], size, model.K[0, 0])
                    ok = ~is_occluded(zbuffer_depth_at(zb, uv), z[f, vis], 0.3, 0.0)
                vis, uv = vis[ok], uv[ok]
                nn, _ = nearest_within(uv, kp2[:, :2], cfg.match_radius_px)
                hit = nn >= 0
                descs.append(d2[nn[hit]])
                kps_idx.append(vis[hit])
    if descs:
        D = np.concatenate(descs).astype(np.float32)
        kidx = np.concatenate(kps_idx).astype(np.int64)
    else:
        D, kidx = np.zeros((0, 128), np.float32), np.zeros(0, np.int64)
    return SiftMap(D, kidx, views, runs, "truth" if truth_ok else "ins")


def sift_map_topk(query_desc: np.ndarray, sift_map: SiftMap, num_keypoints: int, k: int):
    """Top-``k`` distinct 3D keypoints per query descriptor: (idx (P, k), squared dist (P, k)).

    A keypoint's distance is its nearest map descriptor's. Keypoints without any descriptor can
    never be candidates; a patch with fewer than ``k`` described keypoints gets fewer (the rest
    padded with its last candidate repeated at infinite distance is avoided: the columns are cut
    to the smallest count). Query rows OpenCV could not describe (NaN) get no candidates.
    """

    P = len(query_desc)
    if P == 0 or len(sift_map) == 0:
        return np.zeros((P, 0), np.int64), np.zeros((P, 0))
    qd = np.nan_to_num(np.asarray(query_desc, np.float64), nan=0.0)
    d = pairwise_sq_distances(qd, sift_map.descriptors)                    # (P, R)
    per_kp = np.full((P, int(num_keypoints)), np.inf)
    # the nearest descriptor of each keypoint: min over its rows
    order = np.argsort(sift_map.keypoint, kind="stable")
    kp_sorted = sift_map.keypoint[order]
    starts = np.r_[0, np.flatnonzero(np.diff(kp_sorted)) + 1]
    mins = np.minimum.reduceat(d[:, order], starts, axis=1)
    per_kp[:, kp_sorted[starts]] = mins
    kk = min(int(k), len(starts))
    idx = np.argsort(per_kp, axis=1, kind="stable")[:, :kk]
    dist = np.take_along_axis(per_kp, idx, 1)
    bad = ~np.isfinite(np.asarray(query_desc, np.float64)).all(1)
    dist[bad] = np.inf
    return idx.astype(np.int64), dist


# ============================================================================ evaluation driver


def localize_test_query(query, patch_desc: np.ndarray, volume_desc: np.ndarray, *,
                        protocols: Sequence[str] = ALL_PROTOCOLS, estimators: Sequence[str] = ("magsac",),
                        settings: str | LocalizationSettings | None = None, seed: int = 0,
                        sift_map: SiftMap | None = None, vote: VoteContext | None = None) -> list[FrameRecord]:
    """One :class:`mmn.dataset.TestQuery` through every protocol and estimator -> frame records.

    Retrieval: top-K of the patch descriptors among the submap's volume descriptors (squared L2),
    the same for every protocol that uses it. ``sift_map`` is needed for the ``sift_map`` protocol,
    ``vote`` (the submap's :class:`VoteContext`) for the ``vote`` estimator: the query's up
    direction comes from its INS attitude (roll and pitch only, what an IMU measures); with a match
    likelihood, ``honest`` and ``random`` poses are verified with every descriptor rank of their
    own descriptors, the other protocols by their inlier count.
    """
    cfg = get_settings(settings)
    kp2d = query.keypoints[:, :2] if len(query.keypoints) else np.zeros((0, 2))
    kp3d = query.points3d
    P, M = len(kp2d), len(kp3d)
    gt = np.asarray(query.gt_pairs, np.int64).reshape(-1, 2)
    meta = {"traversal": query.run, "submap": int(query.submap), "camera": query.camera,
            "timestamp": int(query.timestamp), "image_id": query.image_id,
            "num_patches": P, "num_volumes": M, "num_gt_pairs": int(len(gt))}
    if M and P:
        idx, dist = top_k(patch_desc, volume_desc, cfg.k)
    else:
        idx, dist = np.zeros((P, 0), np.int64), np.zeros((P, 0))
    mask = None
    if cfg.mutual_k and idx.shape[1]:
        mask = mutual_mask(patch_desc, volume_desc, idx, cfg.mutual_k)
    out = []
    for protocol in protocols:
        kw = {}
        if protocol == "sift_map":
            if sift_map is None:
                raise ConfigError("the sift_map protocol needs a SiftMap (build_sift_map)")
            qd = query_sift_descriptors(query)
            sidx, sdist = sift_map_topk(qd, sift_map, M, cfg.k)
            corr = build_correspondences("sift_map", sidx, sdist, kp2d, kp3d, gt,
                                         ratio=cfg.ratio if sidx.shape[1] >= 2 else None,
                                         mask=np.isfinite(sdist))
        elif protocol in ("honest", "random"):
            corr = build_correspondences(protocol, idx, dist, kp2d, kp3d, gt, k=cfg.k,
                                         ratio=cfg.ratio if min(cfg.k, M) >= 2 else None,
                                         mask=mask if protocol == "honest" else None,
                                         seed=seed, key=query.image_id)
        else:
            corr = build_correspondences(protocol, idx, dist, kp2d, kp3d, gt, k=cfg.k)
        for est in estimators:
            opts = cfg.estimator_options(est, query.K)
            if protocol not in HONEST_PROTOCOLS:
                opts.pop("min_inliers", None)
            prior = None
            if est in PRIOR_ESTIMATORS and vote is not None:
                prior = vote.prior(query, patch_desc if protocol == "honest" else None, volume_desc,
                                   random_key=query.image_id if protocol == "random" else None, seed=seed)
            out.append(localize_frame(corr, query.K, est, T_world_camera_true=query.T_submap_camera,
                                      seed=derive_seed(seed, "pnp", protocol, query.image_id) % (2**31),
                                      frame=meta, prior=prior, **opts))
    return out


@dataclass
class VoteContext:
    """What the ``vote`` estimator needs about one test submap (see :mod:`mmn.pose_voting`).

    ``ground`` the submap's :class:`mmn.pose_voting.GroundModel` (from the ground points the map
    builder removed), ``camera_height_m`` the camera's height above the ground (measured on the
    mapping traversals, :func:`rig_camera_height`), ``likelihood`` the checkpoint's
    :class:`mmn.pose_voting.MatchLikelihood` (None: verify by inlier count).
    ``gravity_noise_deg`` tilts each query's up direction by that angle about a random horizontal
    axis (seeded per image): how an IMU's error would affect the estimator.
    """

    ground: Any
    camera_height_m: float
    likelihood: Any = None
    gravity_noise_deg: float = 0.0      # tilt the measured up direction this much (an IMU's error)

    def prior(self, query, patch_desc=None, volume_desc=None, random_key=None, seed: int = 0):
        """The :class:`mmn.pose_voting.VotePrior` of ``query``; a verifier from ``patch_desc`` (the
        query's descriptors) or from the random baseline's descriptors drawn with ``random_key``."""

        R_submap_image = np.asarray(query.T_submap_camera)[:3, :3] @ G_CAMERA_IMAGE[:3, :3]
        gravity = gravity_in_image(R_submap_image, self.ground.E[2])
        if self.gravity_noise_deg:

            axis = np.cross(gravity, rng(seed, "gravity-noise", query.image_id).normal(size=3))
            axis *= math.radians(self.gravity_noise_deg) / np.linalg.norm(axis)
            gravity = rotation_from_axis_angle(axis) @ gravity
        verifier = None
        kp = query.keypoints[:, :2] if len(query.keypoints) else np.zeros((0, 2))
        M = len(query.points3d)
        if self.likelihood is not None and len(kp) and M:
            if random_key is not None:
                q, d = random_descriptors(len(kp), M, seed=seed, key=random_key)
                dist = pairwise_sq_distances(q, d)
            elif patch_desc is not None and volume_desc is not None and len(patch_desc) == len(kp):
                dist = pairwise_sq_distances(patch_desc, volume_desc)
            else:
                dist = None
            if dist is not None:
                verifier = RankVerifier.from_distances(kp, query.points3d, dist, self.likelihood,
                                                       query.image_size)
        return VotePrior(gravity, self.ground, self.camera_height_m, verifier)


def submap_ground(world_path, run: str, submap: int):
    """The :class:`mmn.pose_voting.GroundModel` of a map's submap (its removed ground points)."""

    lmap = load_map(Path(world_path) / "maps" / run)
    sm = lmap.load_submap(int(submap), ground=True)
    if sm.ground_points is None or not len(sm.ground_points):
        raise DataFormatError(f"submap {submap} has no ground points (the vote estimator needs them)",
                              lmap.path / "index.json")
    return GroundModel.from_points(sm.ground_points, sm.up, source=str(lmap.path))


def rig_camera_height(world_path, runs: Sequence[str], max_submaps: int = 2) -> float:
    """Median height of the cameras above the ground, measured on the first submaps of ``runs``.

    A constant of the rig (its mounting height), measured on the mapping traversals' own maps and
    INS poses, never on the traversal being localised.
    """

    heights = []
    for run in runs:
        lmap = load_map(Path(world_path) / "maps" / run)
        for i in range(min(int(max_submaps), len(lmap))):
            sm = lmap.load_submap(i, ground=True)
            if sm.ground_points is None or len(sm.ground_points) < 3:
                continue
            ground = GroundModel.from_points(sm.ground_points, sm.up)
            for cam in sm.cameras:
                if len(sm.cameras[cam]):
                    centres = lmap.camera_poses(i, cam)[:, :3, 3]
                    heights.append(camera_height_above_ground(centres, ground))
        if heights:
            break
    h = np.concatenate(heights) if heights else np.zeros(0)
    h = h[np.isfinite(h)]
    if not len(h):
        raise DataFormatError(f"no camera above mapped ground in the first submaps of {list(runs)}",
                              Path(world_path) / "maps")
    return float(np.median(h))


# ============================================================================== synthetic frames
# Small generators with a known answer, for the tests, the benchmark and notebook 06.
SYNTHETIC_K = ROBOTCAR_MONO_K                 # synthetic frames: the RobotCar mono camera
SYNTHETIC_IMAGE_SIZE = ROBOTCAR_MONO_SIZE     # (height, width)


def synthetic_camera_pose(g: np.random.Generator) -> np.ndarray:
    """A vehicle-like ``T_world_camera`` in a submap-like NED frame: within 30 m of the origin,
    1.5-2.5 m above the ground (z down), any heading, a few degrees of pitch and roll."""

    xyz = [g.uniform(-30, 30), g.uniform(-30, 30), -g.uniform(1.5, 2.5)]
    rpy = [g.normal(0, 0.03), g.normal(0, 0.03), g.uniform(-np.pi, np.pi)]
    return se3_from_xyzrpy(np.r_[xyz, rpy])


def synthetic_visible_points(g: np.random.Generator, T_world_camera: np.ndarray, n: int,
                             K: np.ndarray = SYNTHETIC_K,
                             image_size: tuple[int, int] = SYNTHETIC_IMAGE_SIZE,
                             depth_m: tuple[float, float] = (3.0, 60.0)):
    """``n`` world points seen by the camera at pixels spread over the image: ``(uv, points_world)``."""
    h, w = image_size
    uv = np.c_[g.uniform(0.5, w - 0.5, n), g.uniform(0.5, h - 0.5, n)]
    z = np.exp(g.uniform(np.log(depth_m[0]), np.log(depth_m[1]), n))  # more near points
    q = np.c_[(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z]
    T_world_image = np.asarray(T_world_camera) @ G_CAMERA_IMAGE
    return uv, q @ T_world_image[:3, :3].T + T_world_image[:3, 3]


def synthetic_correspondences(num: int, outlier_ratio: float, seed: int = 0, key: Any = 0,
                              noise_px: float = 0.5, K: np.ndarray = SYNTHETIC_K):
    """``num`` 2D-3D correspondences with a known camera pose, a share ``outlier_ratio`` wrong.

    Correct rows pair a 3D point with its projection plus Gaussian noise (``noise_px``); wrong rows
    pair a real image keypoint with some other 3D point of a 120 m map around the camera (as a
    wrong retrieval does). Returns ``(points2d, points3d, T_world_camera, is_inlier)``.
    """
    g = rng(seed, "synthetic-correspondences", key)
    T = synthetic_camera_pose(g)
    uv, X = synthetic_visible_points(g, T, num, K)
    uv = uv + g.normal(0, noise_px, uv.shape)
    n_out = int(round(outlier_ratio * num))
    wrong = g.permutation(num)[:n_out]
    X = X.copy()
    X[wrong] = T[:3, 3] + np.c_[g.uniform(-60, 60, n_out), g.uniform(-60, 60, n_out),
                                g.uniform(-10, 1.5, n_out)]
    inlier = np.ones(num, bool)
    inlier[wrong] = False
    return uv, X, T, inlier


@dataclass
class SyntheticQuery:
    """One synthetic query image with a retrieval result, as the evaluation sees a real one."""

    K: np.ndarray
    T_world_camera: np.ndarray
    kp2d: np.ndarray  # (P, 2) patch keypoints
    kp3d: np.ndarray  # (M, 3) database volume keypoints
    gt_pairs: np.ndarray  # (G, 2) [patch, volume]
    topk_idx: np.ndarray  # (P, k)
    topk_dist: np.ndarray  # (P, k) squared L2
    recall: dict  # recall@k of the matchable patches


def synthetic_query(seed: int = 0, key: Any = 0, num_patches: int = 300, num_volumes: int = 1000,
                    num_visible: int = 400, matchable_fraction: float = 0.6,
                    descriptor_noise: float = 2.5, dim: int = 32, k: int = 10,
                    noise_px: float = 0.5, K: np.ndarray = SYNTHETIC_K) -> SyntheticQuery:
    """A query mimicking the real setting: ``num_patches`` SIFT patches, a submap database of
    ``num_volumes`` ISS volumes of which ``num_visible`` are in view, ``matchable_fraction`` of the
    patches having a true volume.

    Descriptors are simulated, not learned: volumes get random unit descriptors; a matchable patch
    gets its volume's descriptor plus Gaussian noise of norm ~``descriptor_noise``, an unmatchable
    one a random descriptor. Retrieval is real (:func:`mmn.retrieval.top_k`), so ranks and
    distances are consistent.
    """
    g = rng(seed, "synthetic-query", key)
    T = synthetic_camera_pose(g)
    uv_vis, X_vis = synthetic_visible_points(g, T, num_visible, K)
    n_other = num_volumes - num_visible
    X_other = T[:3, 3] + np.c_[g.uniform(-60, 60, n_other), g.uniform(-60, 60, n_other),
                               g.uniform(-10, 1.5, n_other)]
    kp3d = np.r_[X_vis, X_other]
    n_match = int(round(matchable_fraction * num_patches))
    true_vol = g.choice(num_visible, size=n_match, replace=False)
    kp2d = np.r_[uv_vis[true_vol] + g.normal(0, noise_px, (n_match, 2)),
                 np.c_[g.uniform(0.5, SYNTHETIC_IMAGE_SIZE[1] - 0.5, num_patches - n_match),
                       g.uniform(0.5, SYNTHETIC_IMAGE_SIZE[0] - 0.5, num_patches - n_match)]]
    gt = np.c_[np.arange(n_match), true_vol].astype(np.int64)
    vol_desc = g.standard_normal((num_volumes, dim))
    vol_desc /= np.linalg.norm(vol_desc, axis=1, keepdims=True)
    pat_desc = g.standard_normal((num_patches, dim))
    pat_desc[:n_match] = vol_desc[true_vol] + descriptor_noise / np.sqrt(dim) * pat_desc[:n_match]
    pat_desc /= np.linalg.norm(pat_desc, axis=1, keepdims=True)
    idx, dist = top_k(pat_desc, vol_desc, k)
    hit = idx[:n_match] == true_vol[:, None]
    recall = {kk: float(hit[:, :kk].any(1).mean()) if n_match else float("nan")
              for kk in range(1, k + 1)}
    return SyntheticQuery(K=np.asarray(K, np.float64), T_world_camera=T, kp2d=kp2d, kp3d=kp3d,
                          gt_pairs=gt, topk_idx=idx, topk_dist=dist, recall=recall)


# ==================================================================================== command line

