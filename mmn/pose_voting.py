"""Gravity-aware pose voting: localisation when the query's vertical direction is known.

Why this exists. At the outlier rates of learned cross-domain matches (on the small world about one
correct top-5 candidate in 700), PnP inside RANSAC cannot work: a P3P sample is all-correct with
probability ~(1/700)^3. A camera on a vehicle (or a phone) knows two things a map-based localiser
may use without any ground truth: the **direction of gravity** in the image (its IMU's roll and
pitch; here the query's own INS attitude, the only part of its pose that is used) and its **height
above the ground** (the rig's mounting height; measured on the mapping traversals' maps). With both,
one 2D-3D correspondence and a heading fix the camera: the ray from the 3D point back along the
pixel's bearing meets the plane "ground + camera height" in one point. So every candidate votes, for
each heading, for one camera position, and the correct candidates pile up in one (heading, x, y) cell
while the outliers scatter -- the pose-voting idea of Zeisl, Sattler and Pollefeys (ICCV 2015) and
Svärm et al. (TPAMI 2017), who localise at 99 %+ outliers with known gravity.

The peaks of the vote histogram are then *verified*. Counting inliers among the top-K candidates is
a poor score at these rates (a wrong pose collects more chance inliers than the true one has correct
matches), so :class:`RankVerifier` scores a pose with every descriptor distance instead: each patch
that a projected 3D keypoint lands on (within ``reproj_px``) adds the log likelihood ratio of that
keypoint's rank among the patch's candidates, ``log P(rank | true match) / P(rank | chance)``
(:class:`MatchLikelihood`, fitted on the validation slice -- the test submaps of the *mapping*
traversals -- never on the held-out traversal). A true pose puts its keypoints on patches that rank
them high; a wrong one puts them on patches that rank them anywhere.

Pieces: :func:`gravity_aligned_basis`, :class:`GroundModel` (the map's ground heights),
:func:`camera_height_above_ground`, :class:`VoteConfig`, :func:`vote_pose` (returns a
:class:`VoteResult`; :func:`mmn.localize.estimate_pose` with ``estimator="vote"`` wraps it),
:class:`MatchLikelihood` and :class:`RankVerifier`. Frames: the kit's image frame (x right, y down,
z forward; OpenCV's) and the submap frame; internally a gravity-aligned copy of the submap frame
(z up, see :func:`gravity_aligned_basis`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .checkpoint import model_digest
from .configs import Config
from .errors import ConfigError, DataFormatError, MissingFileError, MMNWarning
from .geometry import (make_se3, project_pinhole, ROBOTCAR_MONO_K, ROBOTCAR_MONO_SIZE,
                       rotation_from_axis_angle, scale_intrinsics)
from .utils import write_json_atomic


LIKELIHOOD_FORMAT = "mmn-match-likelihood/1"


# ================================================================================ geometry
def gravity_aligned_basis(up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation E whose rows are an orthonormal basis with ``E[2] = up``: ``v_aligned = E @ v``."""
    up = np.asarray(up, np.float64).ravel()
    n = np.linalg.norm(up)
    if up.shape != (3,) or not np.isfinite(n) or n < 1e-9:
        raise ConfigError(f"up must be a finite non-zero 3-vector, got {up}")
    up = up / n
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ up) * up            # identity when up is already the z axis
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


def rotation_to_z(g: np.ndarray) -> np.ndarray:
    """The smallest rotation R with ``R @ g/|g| = (0, 0, 1)``."""
    g = np.asarray(g, np.float64).ravel()
    g = g / np.linalg.norm(g)
    v = np.cross(g, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(v), g[2]
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)


def yaw_rotation(theta) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def gravity_in_image(R_world_image: np.ndarray, up_world: np.ndarray) -> np.ndarray:
    """The up direction seen from the image frame, ``R^T up``: what an IMU on the camera measures.

    Only the attitude's roll and pitch enter (a change of heading or position leaves it unchanged).
    """
    g = np.asarray(R_world_image, np.float64)[:3, :3].T @ np.asarray(up_world, np.float64)
    return g / np.linalg.norm(g)


# ================================================================================ the ground
@dataclass
class GroundModel:
    """Ground heights of a submap on a grid, in the gravity-aligned frame ``E`` (rows of the basis).

    ``height[i, j]`` is the mean aligned height of the ground points in the cell whose lower corner
    is ``origin + (i, j) * cell_m`` (NaN where the map has no ground; holes up to ``fill`` cells are
    filled from their neighbours). Built from the ground points the map builder removed.
    """

    E: np.ndarray
    origin: np.ndarray
    cell_m: float
    height: np.ndarray

    @classmethod
    def from_points(cls, ground_points: np.ndarray, up: np.ndarray, cell_m: float = 1.0,
                    fill: int = 3, source: str = "ground points") -> "GroundModel":
        pts = np.asarray(ground_points, np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(1)]
        if len(pts) < 3:
            raise DataFormatError(f"{len(pts)} finite ground points: cannot model the ground", source)
        E = gravity_aligned_basis(up)
        a = pts @ E.T
        origin = a[:, :2].min(0) - cell_m
        n = np.floor((a[:, :2].max(0) + cell_m - origin) / cell_m).astype(int) + 1
        ij = np.floor((a[:, :2] - origin) / cell_m).astype(int)
        flat = ij[:, 0] * n[1] + ij[:, 1]
        cnt = np.bincount(flat, minlength=n[0] * n[1])
        tot = np.bincount(flat, weights=a[:, 2], minlength=n[0] * n[1])
        h = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan).reshape(n)
        for _ in range(int(fill)):        # the lidar leaves gaps (under parked cars, beside the kerb)
            pad = np.pad(h, 1, constant_values=np.nan)
            nb = np.stack([pad[1 + di:1 + di + n[0], 1 + dj:1 + dj + n[1]]
                           for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj])
            cnt_nb = np.isfinite(nb).sum(0)
            mean_nb = np.where(cnt_nb > 0, np.nansum(nb, 0) / np.maximum(cnt_nb, 1), np.nan)
            h = np.where(np.isnan(h) & (cnt_nb >= 3), mean_nb, h)
        return cls(E=E, origin=origin, cell_m=float(cell_m), height=h)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (aligned z) at aligned ``xy`` (..., 2); NaN off the mapped ground."""
        xy = np.asarray(xy, np.float64)
        ij = np.floor((xy - self.origin) / self.cell_m).astype(np.int64)
        n = self.height.shape
        ok = (ij[..., 0] >= 0) & (ij[..., 1] >= 0) & (ij[..., 0] < n[0]) & (ij[..., 1] < n[1])
        out = np.full(xy.shape[:-1], np.nan)
        out[ok] = self.height[ij[..., 0][ok], ij[..., 1][ok]]
        return out

    @property
    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) aligned xy corners of the grid."""
        return self.origin, self.origin + np.array(self.height.shape) * self.cell_m


def camera_height_above_ground(camera_positions: np.ndarray, ground: GroundModel) -> np.ndarray:
    """Height of each camera centre (submap frame, (N, 3)) above the ground below it (NaN: no ground)."""
    a = np.asarray(camera_positions, np.float64).reshape(-1, 3) @ ground.E.T
    return a[:, 2] - ground.height_at(a[:, :2])


# ============================================================================ the likelihood
@dataclass
class MatchLikelihood:
    """log P(rank quantile | true match) - log P(rank quantile | chance), piecewise constant.

    A patch's candidates are ranked by descriptor distance among the submap's M volumes; the
    quantile of volume v is ``(rank + 0.5) / M`` (uniform on (0, 1) for a chance pairing). ``edges``
    are the lower bin edges (first 0), ``log_lr`` the log density ratio per bin, clipped at
    ``floor`` so one unlucky bin cannot veto a pose. Fitted by :meth:`fit` on ground-truth pairs.
    """

    edges: list
    log_lr: list
    pairs: int = 0
    source: dict = field(default_factory=dict)

    DEFAULT_EDGES = (0.0, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128, 0.256, 0.512)

    @classmethod
    def fit(cls, quantiles: np.ndarray, edges=DEFAULT_EDGES, floor: float = 0.02,
            source: dict | None = None) -> "MatchLikelihood":
        q = np.asarray(quantiles, np.float64).ravel()
        q = q[np.isfinite(q)]
        if len(q) < 50:
            raise DataFormatError(f"only {len(q)} ground-truth pairs to fit the match likelihood "
                                  "(need >= 50)", (source or {}).get("dataset", "validation slice"))
        e = np.asarray(edges, np.float64)
        bounds = np.append(e, 1.0 + 1e-9)
        hist, _ = np.histogram(np.clip(q, 0, 1), bounds)
        dens = hist / len(q) / np.diff(bounds)
        return cls(edges=e.tolist(), log_lr=np.log(np.maximum(dens, floor)).tolist(), pairs=int(len(q)),
                   source=dict(source or {}))

    def __call__(self, quantile: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(np.asarray(self.edges), quantile, side="right") - 1
        return np.asarray(self.log_lr, np.float32)[np.clip(idx, 0, len(self.log_lr) - 1)]

    def to_dict(self) -> dict:
        return {"format": LIKELIHOOD_FORMAT, **asdict(self)}

    def save(self, path) -> Path:
        path = Path(path)
        write_json_atomic(path, self.to_dict())
        return path

    @classmethod
    def load(cls, path) -> "MatchLikelihood":
        path = Path(path)
        if not path.exists():
            raise MissingFileError("match likelihood file not found", path)
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DataFormatError(f"not JSON ({e})", path) from None
        if d.get("format") != LIKELIHOOD_FORMAT:
            raise DataFormatError(f"format {d.get('format')!r}, expected {LIKELIHOOD_FORMAT!r}", path)
        edges, log_lr = d.get("edges"), d.get("log_lr")
        if (not isinstance(edges, list) or not isinstance(log_lr, list) or len(edges) != len(log_lr)
                or not edges or edges[0] != 0 or not np.all(np.isfinite(log_lr))
                or np.any(np.diff(edges) <= 0)):
            raise DataFormatError("edges/log_lr must be equal-length lists, edges increasing from 0, "
                                  "finite values", path)
        return cls(edges=edges, log_lr=log_lr, pairs=int(d.get("pairs", 0)), source=d.get("source", {}))

    def expected_chance_score(self) -> float:
        """Mean log ratio of a chance pairing (negative: a wrong pose loses score per patch it hits)."""
        b = np.append(np.asarray(self.edges), 1.0)
        return float(np.sum(np.diff(b) * np.asarray(self.log_lr)))


def rank_quantiles(distances: np.ndarray) -> np.ndarray:
    """(P, M) float32: quantile ``(rank + 0.5) / M`` of every volume among each patch's candidates."""
    d = np.asarray(distances)
    P, M = d.shape
    if M == 0:
        return np.zeros((P, 0), np.float32)
    ranks = np.empty((P, M), np.int32)
    order = np.argsort(d, axis=1, kind="stable")
    np.put_along_axis(ranks, order, np.arange(M, dtype=np.int32)[None].repeat(P, 0), axis=1)
    return ((ranks + 0.5) / M).astype(np.float32)


@dataclass
class RankVerifier:
    """Scores a pose with every patch-volume descriptor rank (see the module docstring).

    ``keypoints`` (P, 2) undistorted pixels of every patch, ``points3d`` (M, 3) every volume of the
    submap, ``log_lr`` (P, M) the match likelihood of each pair (``MatchLikelihood(rank_quantiles)``).
    """

    keypoints: np.ndarray
    points3d: np.ndarray
    log_lr: np.ndarray
    image_size: tuple | None = None     # (height, width): projections outside are not visible
    _grid: Any = field(default=None, repr=False)

    @classmethod
    def from_distances(cls, keypoints, points3d, distances, likelihood: MatchLikelihood,
                       image_size=None) -> "RankVerifier":
        return cls(np.asarray(keypoints, np.float64).reshape(-1, 2),
                   np.asarray(points3d, np.float64).reshape(-1, 3),
                   likelihood(rank_quantiles(distances)), image_size)

    @classmethod
    def from_quantiles(cls, keypoints, points3d, quantiles, likelihood: MatchLikelihood,
                       image_size=None) -> "RankVerifier":
        return cls(np.asarray(keypoints, np.float64).reshape(-1, 2),
                   np.asarray(points3d, np.float64).reshape(-1, 3), likelihood(quantiles), image_size)

    def score(self, R_world_image: np.ndarray, centre: np.ndarray, K: np.ndarray, reproj_px: float,
              max_depth_m: float = 80.0):
        """(score, support): the summed log ratio, and the (patch, volume) pairs that scored > 0."""
        pc = (self.points3d - centre) @ R_world_image
        z = pc[:, 2]
        vis = (z > 0.3) & (z < max_depth_m)
        if not vis.any() or not len(self.keypoints):
            return 0.0, np.zeros((0, 2), np.int64)
        vi = np.flatnonzero(vis)
        uv, _ = project_pinhole(pc[vi], K)
        if self.image_size is not None:
            h, w = self.image_size[:2]
            inside = (uv[:, 0] > -0.5) & (uv[:, 1] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] < h - 0.5)
            vi, uv = vi[inside], uv[inside]
            if not len(vi):
                return 0.0, np.zeros((0, 2), np.int64)
        p, j = self._pairs_within(uv, reproj_px)
        if not len(p):
            return 0.0, np.zeros((0, 2), np.int64)
        v = vi[j]
        ll = self.log_lr[p, v]
        o = np.lexsort((-ll, p))                 # per patch, its best-scoring keypoint first
        p, v, ll = p[o], v[o], ll[o]
        first = np.r_[True, p[1:] != p[:-1]]
        p, v, ll = p[first], v[first], ll[first]
        pos = ll > 0
        return float(ll.sum()), np.stack([p[pos], v[pos]], 1).astype(np.int64)

    def _pairs_within(self, uv: np.ndarray, radius: float):
        """(patch, row of uv) pairs closer than ``radius`` px, through a grid of ``radius`` cells."""
        if self._grid is None or self._grid[0] != radius:
            cell = np.floor(self.keypoints / radius).astype(np.int64)
            lo = cell.min(0) - 1
            shape = cell.max(0) - lo + 2
            key = (cell[:, 0] - lo[0]) * shape[1] + (cell[:, 1] - lo[1])
            order = np.argsort(key, kind="stable")
            starts = np.searchsorted(key[order], np.arange(shape[0] * shape[1] + 1))
            self._grid = (radius, lo, shape, order, starts)
        _, lo, shape, order, starts = self._grid
        c = np.floor(uv / radius).astype(np.int64) - lo
        rows, keys = [], []
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ci, cj = c[:, 0] + di, c[:, 1] + dj
                ok = (ci >= 0) & (cj >= 0) & (ci < shape[0]) & (cj < shape[1])
                rows.append(np.flatnonzero(ok))
                keys.append(ci[ok] * shape[1] + cj[ok])
        rows, keys = np.concatenate(rows), np.concatenate(keys)
        cnt = starts[keys + 1] - starts[keys]
        rows = np.repeat(rows, cnt)
        offs = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        p = order[np.repeat(starts[keys], cnt) + offs]
        d2 = ((self.keypoints[p] - uv[rows]) ** 2).sum(1)
        close = d2 < radius * radius
        return p[close], rows[close]


# ================================================================================ the voting
@dataclass(frozen=True)
class VoteConfig(Config):
    """Options of :func:`vote_pose` (defaults chosen on the small world's validation slice: the
    README's "Measured choices").

    ``yaw_bins`` heading bins over 360 deg, ``cell_m`` the position cell; votes are smoothed over
    3 x 3 x 3 bins. ``peaks`` hypotheses are verified (non-maximum suppressed within
    ``nms_bins`` headings / ``nms_cells`` cells). ``reproj_px`` the inlier threshold (the kit's
    ground-truth rule is 3 px). ``min_depth_m``/``max_depth_m`` bound the ray length; rays within
    ``min_elevation_deg`` of horizontal are not used (they cannot fix a position). ``min_support``
    supporting matches needed to accept the pose. ``refine_tilt``: each hypothesis' refinement also
    corrects the up direction's tilt within the IMU's stated accuracy (:func:`vote_pose`'s
    ``gravity_sigma_deg``; off, or a sigma of 0, keeps the up direction as measured), each pose's
    score then adding the Gaussian log prior of its correction. ``tilt_hypotheses`` (with
    ``refine_tilt``): the votes are also cast for that many up directions on a ring
    ``tilt_hypothesis_sigmas`` sigma around the measured one, each with its own ``peaks``.
    ``coarse_factor``: each hypothesis' refinement first takes the candidates within
    ``coarse_factor`` x ``reproj_px`` of its peak's pose, then half that, down to ``reproj_px``
    (a peak is a bin: its heading and centre can be off by more than the finest threshold).
    """

    yaw_bins: int = 120
    cell_m: float = 1.5
    peaks: int = 50
    nms_bins: int = 2
    nms_cells: int = 2
    reproj_px: float = 3.0
    min_depth_m: float = 0.5
    max_depth_m: float = 60.0
    min_elevation_deg: float = 1.5
    min_support: int = 4
    refine_support: bool = True
    refine_tilt: bool = False
    tilt_hypotheses: int = 0
    tilt_hypothesis_sigmas: float = 1.5
    coarse_factor: float = 6.0

    def validate(self):
        if not (self.yaw_bins >= 8 and self.cell_m > 0 and self.peaks >= 1 and self.reproj_px > 0
                and 0 <= self.min_depth_m < self.max_depth_m and self.min_support >= 1):
            raise ConfigError(f"bad vote options {self}")
        if self.tilt_hypotheses < 0 or (self.tilt_hypotheses and not self.refine_tilt) \
                or not self.tilt_hypothesis_sigmas > 0:
            raise ConfigError(f"bad vote options {self}: tilt_hypotheses >= 0 needs refine_tilt, "
                              "tilt_hypothesis_sigmas > 0")
        if not (1.0 <= self.coarse_factor <= 64.0):
            raise ConfigError(f"bad vote options {self}: coarse_factor must be in [1, 64]")

    def thresholds_px(self) -> tuple[float, ...]:
        """The refinement's inlier thresholds, coarse to fine (``coarse_factor``).

        Example:
            >>> VoteConfig().thresholds_px()
            (18.0, 9.0, 4.5, 3.0)
            >>> VoteConfig(coarse_factor=4).thresholds_px()
            (12.0, 6.0, 3.0)
        """
        out, f = [], float(self.coarse_factor)
        while f > 1.0:
            out.append(f * self.reproj_px)
            f /= 2.0
        return tuple(out) + (float(self.reproj_px),)


@dataclass
class VotePrior:
    """What the vote estimator knows besides the correspondences (nothing of it is ground truth).

    ``gravity_image`` the up direction in the query's image frame (its IMU: :func:`gravity_in_image`
    of the query's INS attitude), ``ground`` the submap's :class:`GroundModel`, ``camera_height_m``
    the camera's height above the ground (the rig, measured on the mapping traversals), ``verifier``
    the :class:`RankVerifier` of this query (None: count inliers among the candidates),
    ``gravity_sigma_deg`` the IMU's stated roll and pitch accuracy (1 sigma; 0: exact).
    """

    gravity_image: np.ndarray
    ground: GroundModel
    camera_height_m: float
    verifier: RankVerifier | None = None
    gravity_sigma_deg: float = 0.0


@dataclass
class VoteResult:
    """What :func:`vote_pose` found. ``R_world_image``/``centre`` the pose (None when none);
    ``inliers`` the candidate rows within ``reproj_px``; ``support_pairs`` (S, 2) the verifier's
    (patch, 3D point) rows that scored for the pose (None without a verifier)."""

    R_world_image: np.ndarray | None
    centre: np.ndarray | None
    inliers: np.ndarray
    score: float = 0.0
    support: int = 0
    hypotheses: int = 0
    failure: str | None = None
    reason: str = ""
    support_pairs: np.ndarray | None = None

    @property
    def T_image_world(self) -> np.ndarray | None:
        if self.R_world_image is None:
            return None
        return make_se3(self.R_world_image.T, -self.R_world_image.T @ self.centre)


def _project(R, c, X, K):
    pc = (X - c) @ R
    z = pc[:, 2]
    uv, _ = project_pinhole(np.c_[pc[:, :2], np.where(np.abs(z) < 1e-9, 1e-9, z)], K)   # no 0 / 0
    return uv, z


def _pose(x, Ra, E):
    """Image rotation and centre in the submap frame from (heading, aligned centre[, tilt]).

    A 6-vector's last two entries tilt the measured up direction (radians about the heading-0
    aligned x and y axes): the correction to the IMU that :func:`_refine` may estimate.
    """
    R = yaw_rotation(x[0])
    if len(x) > 4:
        R = R @ rotation_from_axis_angle([x[4], x[5], 0.0])
    return E.T @ R @ Ra, E.T @ x[1:4]


def _poses(P, Ra, E):
    """:func:`_pose` of every row of ``P`` (B, 4 or 6) at once: rotations (B, 3, 3), centres (B, 3)
    (the same bits as row by row: the Jacobian of :func:`_refine` is one batched evaluation)."""
    B = len(P)
    cos, sin = np.cos(P[:, 0]), np.sin(P[:, 0])
    Y = np.zeros((B, 3, 3))
    Y[:, 0, 0], Y[:, 0, 1], Y[:, 1, 0], Y[:, 1, 1], Y[:, 2, 2] = cos, -sin, sin, cos, 1.0
    if P.shape[1] > 4:
        Y = Y @ rotation_from_axis_angle(np.c_[P[:, 4], P[:, 5], np.zeros(B)])
    return E.T @ Y @ Ra, (E.T @ P[:, 1:4, None])[:, :, 0]


def _residuals(P, Ra, E, X, uv, K, tilt_sigma_rad: float):
    """(B, 2N [+ 2]) reprojection residuals of ``X`` against ``uv`` for each pose row of ``P``
    (with a tilt, its prior residual: the tilt in sigmas)."""
    R, c = _poses(P, Ra, E)
    pc = (X[None] - c[:, None, :]) @ R
    z = pc[..., 2]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)                                        # no 0 / 0
    pr = pc[..., :2] / z[..., None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]      # project_pinhole
    r = (pr - uv).reshape(len(P), -1)
    return np.concatenate([r, P[:, 4:] / tilt_sigma_rad], 1) if P.shape[1] > 4 else r


def _refine(x, Ra, E, X, uv, K, tilt_sigma_rad: float = 0.0, iterations: int = 5):
    """Gauss-Newton on heading and centre, Huber-weighted at 2 px; with ``tilt_sigma_rad`` > 0 also
    on the up direction's tilt (a 6-vector), held near the IMU's by a Gaussian prior of that sigma
    (the pixel residuals count as 1 px sigma). With 0 the up direction stays fixed (a 4-vector).
    The Jacobian is a forward difference of 1e-6 in each parameter."""
    x = np.asarray(x, np.float64).copy()
    if tilt_sigma_rad > 0 and len(x) == 4:
        x = np.r_[x, 0.0, 0.0]
    n = len(x)
    steps = np.eye(n) * 1e-6
    for _ in range(iterations):
        r = _residuals(np.concatenate([x[None], x + steps]), Ra, E, X, uv, K, tilt_sigma_rad)
        r0 = r[0]
        J = np.ascontiguousarray(((r[1:] - r0) / 1e-6).T)     # C order: the products' rounding
        w = np.repeat(1.0 / np.maximum(1.0, np.abs(r0[:2 * len(X)].reshape(-1, 2)).max(1) / 2.0), 2)
        w = np.concatenate([w, np.ones(n - 4)])
        step = np.linalg.solve(J.T @ (J * w[:, None]) + 1e-6 * np.eye(n), J.T @ (w * r0))
        if not np.all(np.isfinite(step)):
            break
        x -= step
        if np.abs(step).max() < 1e-7:
            break
    return x


def _tilt_log_prior(x, tilt_sigma_rad: float) -> float:
    """The Gaussian log prior of a pose's tilt correction (0 for a 4-vector): a hypothesis that
    must tilt the IMU's up direction far to fit its matches pays for it in the verifier's score."""
    if len(x) <= 4 or tilt_sigma_rad <= 0:
        return 0.0
    return -0.5 * float(x[4] ** 2 + x[5] ** 2) / tilt_sigma_rad ** 2


def _plausible(x_new, x_old, tilt_sigma_rad: float, max_move_m: float = 10.0,
               max_tilt_sigmas: float = 5.0) -> bool:
    """Whether one tilt-correcting refinement moved its pose at most ``max_move_m`` from where it
    started and kept the tilt within ``max_tilt_sigmas`` of the measured up direction: with the up
    direction free, a few wrong matches can pull Gauss-Newton far off (a pose that sees nothing
    scores 0, above every wrong pose's negative score)."""
    return bool(np.all(np.isfinite(x_new)) and np.linalg.norm(x_new[1:4] - x_old[1:4]) <= max_move_m
                and np.hypot(x_new[4], x_new[5]) <= max_tilt_sigmas * tilt_sigma_rad)


def _unique_matches(err, ok, patch, point):
    """Indices of rows with ``ok``, best error first, at most one per patch and one per 3D point."""
    sel = np.flatnonzero(ok)
    sel = sel[np.argsort(err[sel], kind="stable")]
    _, first = np.unique(patch[sel], return_index=True)
    sel = sel[np.sort(first)]
    _, first = np.unique(point[sel], return_index=True)
    return sel[np.sort(first)]


def _vote_peaks(a, X, ground: GroundModel, camera_height_m: float, h_cam: float, patch, point,
                cfg: VoteConfig) -> list[tuple[int, int, int]]:
    """The vote's peaks (heading bin, x cell, y cell), strongest first, for gravity-aligned
    bearings ``a`` (N, 3; heading 0) and aligned points ``X`` (N, 3)."""
    n = len(a)
    # ---- votes: for every heading, the camera centre on the plane ground + camera height
    T = cfg.yaw_bins
    th = (np.arange(T) + 0.5) * (2 * np.pi / T)
    cos, sin = np.cos(th)[None], np.sin(th)[None]
    dx = a[:, :1] * cos - a[:, 1:2] * sin                              # (N, T)
    dy = a[:, :1] * sin + a[:, 1:2] * cos
    usable = np.abs(a[:, 2]) >= math.sin(math.radians(cfg.min_elevation_deg))
    hc = np.full((n, T), h_cam)
    dz_safe = np.where(usable, a[:, 2], 1.0)[:, None]
    for _ in range(3):      # the plane's height follows the ground under the candidate centre
        s = (X[:, 2:3] - hc) / dz_safe
        cx, cy = X[:, :1] - s * dx, X[:, 1:2] - s * dy
        g = ground.height_at(np.stack([cx, cy], -1))
        hc = np.where(np.isfinite(g), g + camera_height_m, h_cam)
    s = (X[:, 2:3] - hc) / dz_safe
    cx, cy = X[:, :1] - s * dx, X[:, 1:2] - s * dy
    lo, hi = ground.extent
    nx, ny = np.ceil((hi - lo) / cfg.cell_m).astype(int)
    ix = np.floor((cx - lo[0]) / cfg.cell_m).astype(np.int64)
    iy = np.floor((cy - lo[1]) / cfg.cell_m).astype(np.int64)
    ok = (usable[:, None] & (s > cfg.min_depth_m) & (s < cfg.max_depth_m) & np.isfinite(g)
          & (ix >= 0) & (iy >= 0) & (ix < nx) & (iy < ny))
    rows, ti = np.nonzero(ok)
    if not len(rows):
        return []
    key = (ti * nx + ix[rows, ti]) * ny + iy[rows, ti]
    # one vote per (bin, 3D point) and per (bin, patch)
    _, keep = np.unique(key * (point.max() + 1) + point[rows], return_index=True)
    key, rows = key[keep], rows[keep]
    _, keep = np.unique(key * (patch.max() + 1) + patch[rows], return_index=True)
    key = key[keep]
    H = np.bincount(key, minlength=T * nx * ny).reshape(T, nx, ny).astype(np.float32)
    S = H + np.roll(H, 1, 0) + np.roll(H, -1, 0)
    S2 = S.copy()
    S2[:, 1:] += S[:, :-1]
    S2[:, :-1] += S[:, 1:]
    S = S2.copy()
    S[:, :, 1:] += S2[:, :, :-1]
    S[:, :, :-1] += S2[:, :, 1:]
    # ---- peaks (greedy non-maximum suppression among the strongest bins)
    flat = S.ravel()
    m = min(len(flat), 30 * cfg.peaks)
    top = np.argpartition(-flat, m - 1)[:m]
    top = top[np.lexsort((top, -flat[top]))]
    top = top[flat[top] > 0]
    peaks: list[tuple[int, int, int]] = []
    for q in top:
        t_, i_, j_ = np.unravel_index(q, S.shape)
        if all(min(abs(t_ - p[0]), T - abs(t_ - p[0])) > cfg.nms_bins or abs(i_ - p[1]) > cfg.nms_cells
               or abs(j_ - p[2]) > cfg.nms_cells for p in peaks):
            peaks.append((int(t_), int(i_), int(j_)))
            if len(peaks) >= cfg.peaks:
                break
    return peaks


def pose_bin(R_world_image: np.ndarray, centre: np.ndarray, gravity_image: np.ndarray,
             ground: GroundModel, cfg: VoteConfig) -> tuple[int, int, int]:
    """The vote's bin (heading bin, x cell, y cell) of a camera pose: image-to-submap rotation
    ``R_world_image``, ``centre`` in the submap, seen with the measured up direction ``gravity_image``."""
    M = ground.E @ np.asarray(R_world_image, np.float64) @ rotation_to_z(gravity_image).T
    heading = math.atan2(M[1, 0], M[0, 0]) % (2 * math.pi)
    i, j = np.floor(((ground.E @ np.asarray(centre, np.float64))[:2] - ground.extent[0]) / cfg.cell_m)
    return int(heading / (2 * math.pi / cfg.yaw_bins)) % cfg.yaw_bins, int(i), int(j)


def hypothesis_start(t: int, i: int, j: int, ground: GroundModel, camera_height_m: float, h_cam: float,
                     cfg: VoteConfig, tilt_sigma_rad: float = 0.0, tilt_x: float = 0.0,
                     tilt_y: float = 0.0) -> np.ndarray:
    """The pose a peak (heading bin ``t``, cell ``i``, ``j``) starts from: (heading, aligned centre
    at camera height above the ground there, else ``h_cam``[, the tilt of its up direction])."""
    cxy = ground.extent[0] + (np.array([i, j]) + 0.5) * cfg.cell_m
    gz = ground.height_at(cxy[None])[0]
    x = np.array([(t + 0.5) * (2 * np.pi / cfg.yaw_bins), *cxy,
                  (gz if np.isfinite(gz) else h_cam - camera_height_m) + camera_height_m])
    return np.r_[x, tilt_x, tilt_y] if tilt_sigma_rad > 0 else x


def verify_hypothesis(x, p2, p3, K, Ra, E, patch, point, verifier: RankVerifier | None,
                      tilt_sigma_rad: float, cfg: VoteConfig):
    """One hypothesis of :func:`vote_pose`: refine the pose ``x`` on the candidates within each of
    ``cfg.thresholds_px()`` in turn, then score it (with ``verifier``, refining once more on its
    support pairs; without, by unique inliers). Returns (score, support, R, centre, support pairs)."""
    tilt = tilt_sigma_rad
    for thr in cfg.thresholds_px():
        R, c = _pose(x, Ra, E)
        pr, z = _project(R, c, p3, K)
        err = np.linalg.norm(pr - p2, axis=1)
        sel = _unique_matches(err, (err < thr) & (z > 0), patch, point)
        if len(sel) < 3:
            break
        x_new = _refine(x, Ra, E, p3[sel], p2[sel], K, tilt)
        if tilt > 0 and not _plausible(x_new, x, tilt):
            break
        x = x_new
    R, c = _pose(x, Ra, E)
    if verifier is None:
        pr, z = _project(R, c, p3, K)
        err = np.linalg.norm(pr - p2, axis=1)
        support = len(_unique_matches(err, (err < cfg.reproj_px) & (z > 0), patch, point))
        return float(support), support, R, c, None
    score, sup = verifier.score(R, c, K, cfg.reproj_px, cfg.max_depth_m)
    score += _tilt_log_prior(x, tilt)
    if cfg.refine_support and len(sup) >= 3:
        x2 = _refine(x, Ra, E, verifier.points3d[sup[:, 1]], verifier.keypoints[sup[:, 0]], K, tilt)
        R2, c2 = _pose(x2, Ra, E)
        score2, sup2 = verifier.score(R2, c2, K, cfg.reproj_px, cfg.max_depth_m)
        score2 += _tilt_log_prior(x2, tilt)
        if score2 > score and (tilt == 0 or _plausible(x2, x, tilt)):
            R, c, score, sup = R2, c2, score2, sup2
    return score, len(sup), R, c, sup


def vote_pose(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, gravity_image: np.ndarray,
              ground: GroundModel, camera_height_m: float, *, patch_ids: np.ndarray | None = None,
              point_ids: np.ndarray | None = None, verifier: RankVerifier | None = None,
              gravity_sigma_deg: float = 0.0, config: VoteConfig = VoteConfig()) -> VoteResult:
    """Camera pose from putative correspondences, a known up direction and a known camera height.

    ``points2d`` (N, 2) undistorted pixels and ``points3d`` (N, 3) submap points (the candidates),
    ``gravity_image`` the up direction in the image frame (:func:`gravity_in_image`), ``ground`` the
    submap's :class:`GroundModel` (its basis carries the submap's up direction), ``camera_height_m``
    the camera's height above the ground. ``patch_ids``/``point_ids`` (N,) say which rows share a
    patch or a 3D point (one vote per bin each: a 3D point that is every patch's candidate must
    not outvote the rest). ``verifier`` scores the hypotheses (None: unique inliers among the
    candidates). ``gravity_sigma_deg``: the up direction's stated accuracy (1 sigma of its roll and
    of its pitch); the votes use the up direction as measured, and with ``config.refine_tilt`` and a
    sigma > 0 every hypothesis' refinement also corrects its tilt under that Gaussian prior.
    Deterministic; never raises on bad geometry (a failed :class:`VoteResult`).
    """
    cfg = config
    if not (gravity_sigma_deg >= 0 and math.isfinite(gravity_sigma_deg)):
        raise ConfigError(f"gravity_sigma_deg must be finite and >= 0, got {gravity_sigma_deg}")
    tilt = math.radians(gravity_sigma_deg) if cfg.refine_tilt else 0.0
    p2 = np.asarray(points2d, np.float64).reshape(-1, 2)
    p3 = np.asarray(points3d, np.float64).reshape(-1, 3)
    n = len(p2)
    patch = np.arange(n) if patch_ids is None else np.asarray(patch_ids, np.int64).ravel()
    point = np.arange(n) if point_ids is None else np.asarray(point_ids, np.int64).ravel()
    if len(p3) != n or len(patch) != n or len(point) != n:
        raise ConfigError(f"points2d, points3d, patch_ids, point_ids must have the same length ({n})")
    empty = np.zeros(0, np.int64)
    if n == 0:
        return VoteResult(None, None, empty, failure="too_few_correspondences", reason="no correspondences")
    E = ground.E
    Ra = rotation_to_z(gravity_image)
    b = np.c_[(p2 - [K[0, 2], K[1, 2]]) / [K[0, 0], K[1, 1]], np.ones(n)]
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    X = p3 @ E.T
    h_all = ground.height[np.isfinite(ground.height)]
    h_cam = float(np.median(h_all)) + camera_height_m if len(h_all) else camera_height_m
    # the measured up direction and, with tilt hypotheses, the same tilted by a few sigma
    tilts = [(0.0, 0.0)]
    if tilt > 0 and cfg.tilt_hypotheses:
        ring = np.arange(cfg.tilt_hypotheses) * (2 * np.pi / cfg.tilt_hypotheses)
        r_ = cfg.tilt_hypothesis_sigmas * tilt
        tilts += [(r_ * math.cos(w), r_ * math.sin(w)) for w in ring]
    hypotheses: list[tuple] = []
    for tx, ty in tilts:
        R_aligned = rotation_from_axis_angle([tx, ty, 0.0]) @ Ra if (tx or ty) else Ra
        peaks = _vote_peaks(b @ R_aligned.T, X, ground, camera_height_m, h_cam, patch, point, cfg)
        hypotheses += [(t_, i_, j_, tx, ty) for t_, i_, j_ in peaks]
    if not hypotheses:
        return VoteResult(None, None, empty, failure="no_solution",
                          reason="no candidate ray meets the ground plane at camera height inside the map")
    # ---- verify every peak: refine heading and centre on its candidate inliers, then score
    best = None
    for t_, i_, j_, tx, ty in hypotheses:
        x = hypothesis_start(t_, i_, j_, ground, camera_height_m, h_cam, cfg, tilt, tx, ty)
        score, support, R, c, sup = verify_hypothesis(x, p2, p3, K, Ra, E, patch, point, verifier, tilt, cfg)
        if best is None or score > best[0]:
            best = (score, support, R, c, sup)
    if best is None:
        return VoteResult(None, None, empty, hypotheses=0, failure="no_solution", reason="no vote peak")
    score, support, R, c, sup = best
    pr, z = _project(R, c, p3, K)
    err = np.linalg.norm(pr - p2, axis=1)
    inliers = _unique_matches(err, (err < cfg.reproj_px) & (z > 0), patch, point)
    res = VoteResult(R, c, inliers.astype(np.int64), score=float(score), support=int(support),
                     hypotheses=len(hypotheses), support_pairs=sup)
    if support < cfg.min_support:
        res.failure = "too_few_inliers"
        res.reason = (f"best pose has {support} supporting matches at {cfg.reproj_px:g} px, fewer than "
                      f"min_support={cfg.min_support}")
    return res


# ====================================================================== a synthetic street
# synthetic streets: the RobotCar mono camera at the small preset's 288 x 288
SYNTHETIC_STREET_IMAGE_SIZE = (288, 288)
SYNTHETIC_STREET_K = scale_intrinsics(ROBOTCAR_MONO_K, SYNTHETIC_STREET_IMAGE_SIZE[0] / ROBOTCAR_MONO_SIZE[0])


@dataclass
class SyntheticStreet:
    """A street with a known camera for tests and benchmarks (see :func:`synthetic_street`)."""

    points2d: np.ndarray
    points3d: np.ndarray
    correct: np.ndarray
    K: np.ndarray
    image_size: tuple
    gravity_image: np.ndarray
    ground: GroundModel
    camera_height_m: float
    R_world_image: np.ndarray
    centre: np.ndarray
    map_points: np.ndarray


def synthetic_street(seed: int = 0, num_correct: int = 40, num_outliers: int = 360,
                     pixel_noise: float = 0.5, camera_height_m: float = 1.35,
                     slope: float = 0.03) -> SyntheticStreet:
    """Facades 8 m either side of a sloping road; a side-looking camera ``camera_height_m`` above it.

    The submap frame is a random rotation of the street's gravity-aligned frame (so "up" is not
    the z axis). ``num_correct`` visible facade points with ``pixel_noise`` px of noise, plus
    ``num_outliers`` random pixels paired with random facade points. Deterministic per ``seed``.
    """
    g = np.random.default_rng(seed)
    # a random submap frame: v_submap = Q @ v_aligned
    Q, _ = np.linalg.qr(g.normal(size=(3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    xs = np.arange(-35.0, 35.0, 0.5)
    gx, gy = np.meshgrid(xs, np.arange(-8.0, 8.01, 0.5), indexing="ij")
    ground_a = np.c_[gx.ravel(), gy.ravel(), slope * gx.ravel()]
    side = g.choice([-1.0, 1.0], size=4000)
    fx = g.uniform(-35, 35, 4000)
    facade_a = np.c_[fx, 8.0 * side, slope * fx + g.uniform(0.3, 10.0, 4000)]
    cx, cy = g.uniform(-15, 15), g.uniform(-3, 3)
    centre_a = np.array([cx, cy, slope * cx + camera_height_m])
    yaw = g.choice([np.pi / 2, -np.pi / 2]) + g.uniform(-0.5, 0.5)
    roll, pitch = g.uniform(-0.05, 0.05, 2)
    # image axes (x right, y down, z forward) of a level camera looking along +x, then tilted, turned
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    tilt = rotation_from_axis_angle([roll, 0.0, 0.0]) @ rotation_from_axis_angle([0.0, pitch, 0.0])
    R_a = yaw_rotation(yaw) @ tilt @ level
    K = SYNTHETIC_STREET_K.copy()
    h, w = SYNTHETIC_STREET_IMAGE_SIZE
    pc = (facade_a - centre_a) @ R_a
    uv, _ = project_pinhole(pc, K)
    vis = np.flatnonzero((pc[:, 2] > 1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h))
    pick = g.choice(vis, size=min(num_correct, len(vis)), replace=False)
    p2 = uv[pick] + g.normal(scale=pixel_noise, size=(len(pick), 2))
    p3 = facade_a[pick]
    out2 = g.uniform([0, 0], [w, h], size=(num_outliers, 2))
    out3 = facade_a[g.integers(0, len(facade_a), num_outliers)]
    P2, P3 = np.r_[p2, out2], np.r_[p3, out3]
    correct = np.r_[np.ones(len(p2), bool), np.zeros(num_outliers, bool)]
    perm = g.permutation(len(P2))
    up = Q @ np.array([0.0, 0.0, 1.0])
    R_s = Q @ R_a
    return SyntheticStreet(points2d=P2[perm], points3d=(P3 @ Q.T)[perm], correct=correct[perm], K=K,
                           image_size=SYNTHETIC_STREET_IMAGE_SIZE, gravity_image=gravity_in_image(R_s, up),
                           ground=GroundModel.from_points(ground_a @ Q.T, up), camera_height_m=camera_height_m,
                           R_world_image=R_s, centre=Q @ centre_a, map_points=facade_a @ Q.T)


# ============================================================ fitting the likelihood (calibration)
def likelihood_path(checkpoint) -> Path:
    """Where the match likelihood of a checkpoint lives: beside it, ``<name>.likelihood.json``."""
    p = Path(checkpoint)
    return p.with_name(p.stem + ".likelihood.json")


def checkpoint_likelihood(checkpoint, model=None) -> MatchLikelihood | None:
    """The match likelihood stored beside ``checkpoint`` (None when there is none).

    With ``model``, a file fitted for other weights is ignored with a warning (its digest differs).
    """
    import warnings

    path = likelihood_path(checkpoint)
    if not path.exists():
        return None
    lik = MatchLikelihood.load(path)
    if model is not None:
        digest = model_digest(model)
        if lik.source.get("checkpoint_digest") != digest:
            warnings.warn(f"{path}: fitted for weights {lik.source.get('checkpoint_digest')}, not these "
                          f"({digest}); ignored (refit: python -m mmn calibrate)", MMNWarning, stacklevel=2)
            return None
    return lik

