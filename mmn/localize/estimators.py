"""Camera pose from putative 2D-3D correspondences: :func:`estimate_pose`, three robust estimators
behind one call, returning a :class:`PoseResult`; the frame helpers around PnP.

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
  descriptor rank. It needs a :class:`mmn.pose_voting.VotePrior`; the evaluation builds one per
  query (:class:`mmn.localize.queries.VoteContext`).

Degenerate input (fewer than 4 correspondences, coincident or collinear points, NaNs, an empty
database) and solutions with too few inliers come back as a failed :class:`PoseResult` with a
``failure`` code and a readable ``reason``: a recorded failure for that frame, never an exception.

Frames: PnP works in OpenCV's camera frame, which is the kit's *image frame* (x right, y down,
z forward); the kit's *camera frame* is x forward, y right, z down, and ``G_camera_image`` maps the
former into the latter. :func:`camera_pose_from_pnp` converts a PnP result into ``T_world_camera``.
"world" here is whatever frame the 3D keypoints are in (the submap frame during evaluation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError
from ..geometry import invert_se3, make_se3, project_pinhole
from ..pose_voting import vote_pose, VoteConfig
from ..robotcar import G_CAMERA_IMAGE
from ..utils import derive_seed, rng


#: Named estimator configurations (hloc style); keyword arguments of :func:`estimate_pose`
#: override them. ``min_inliers`` 4 accepts what OpenCV accepts (the authors counted any pose).
ESTIMATORS: dict[str, dict[str, Any]] = {
    "epnp": {"iterations": 5000, "reproj_px": 8.0, "confidence": 0.99, "min_inliers": 4,
             "sampler": "uniform"},
    "magsac": {"iterations": 100_000, "reproj_px": 8.0, "confidence": 0.99, "min_inliers": 4,
               "sampler": "uniform", "refine_rounds": 3},
    # gravity-aware pose voting (mmn.pose_voting): needs the query's up direction and the map's
    # ground; 3 px is the kit's ground-truth rule, so a correct match is an inlier by definition
    "vote": {"reproj_px": 3.0, "min_inliers": 4, "peaks": 50, "yaw_bins": 120, "cell_m": 1.5,
             "refine_tilt": False, "tilt_hypotheses": 0, "coarse_factor": 6.0},
}
#: Estimators that need a :class:`mmn.pose_voting.VotePrior` (gravity, ground, camera height).
PRIOR_ESTIMATORS = ("vote",)
MIN_CORRESPONDENCES = 4  # PnP with a unique solution; also the paper's skip rule (< 4 pairs)

# Failure codes of PoseResult.failure (grouped by the failure analysis).
FAILURES = ("too_few_correspondences", "non_finite", "degenerate_3d", "degenerate_2d",
            "no_solution", "too_few_inliers", "opencv_error", "no_prior")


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
    the budget (OpenCV does not report how many iterations it ran). ``support_pairs`` (S, 2): for
    the vote estimator with a verifier, the (patch, 3D point) pairs of the whole query that scored
    for the pose (what the pose was refined on, beyond the candidates); None otherwise.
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
    support_pairs: np.ndarray | None = None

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
    extra = {k: conf[k] for k in ("peaks", "yaw_bins", "cell_m", "refine_tilt", "tilt_hypotheses",
                                  "coarse_factor") if k in conf}
    return VoteConfig(reproj_px=float(conf["reproj_px"]), min_support=int(conf["min_inliers"]),
                      **extra)


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray,
                  estimator: str = "magsac", *, reproj_px: float | None = None,
                  iterations: int | None = None, confidence: float | None = None,
                  min_inliers: int | None = None, sampler: str | None = None,
                  order: np.ndarray | None = None, refine_rounds: int | None = None,
                  seed: int = 0, prior=None, patch_ids: np.ndarray | None = None,
                  point_ids: np.ndarray | None = None, peaks: int | None = None,
                  yaw_bins: int | None = None, cell_m: float | None = None,
                  refine_tilt: bool | None = None, tilt_hypotheses: int | None = None,
                  coarse_factor: float | None = None) -> PoseResult:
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
             {"peaks": peaks, "yaw_bins": yaw_bins, "cell_m": cell_m, "refine_tilt": refine_tilt,
              "tilt_hypotheses": tilt_hypotheses, "coarse_factor": coarse_factor}
             if estimator == "vote" else {})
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
                  patch_ids=ids[0], point_ids=ids[1], verifier=prior.verifier,
                  gravity_sigma_deg=prior.gravity_sigma_deg, config=vote_config(conf))
    if r.T_image_world is None:
        return fail(r.failure or "no_solution", r.reason)
    T = r.T_image_world
    result = PoseResult(r.failure is None, "vote", n, failure=r.failure, reason=r.reason, T_image_world=T,
                        inliers=r.inliers, residuals_px=reprojection_residuals(T, p2, p3, K),
                        iterations_bound=float(r.hypotheses), support_pairs=r.support_pairs)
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


def _json_float(v):
    return None if v is None or not np.isfinite(v) else float(v)
