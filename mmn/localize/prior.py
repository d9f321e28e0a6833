"""The priors-only floor (protocol ``prior``): what an estimator gets from its priors alone, with no
descriptor information, so that every pose its priors allow is equally likely.

Every success rate needs this floor beside it: a localiser that is told the submap, the direction
of gravity and the camera's height has already narrowed the pose down before it looks at a single
descriptor, and ``random`` (random descriptors through the same estimator) can fall *below* what
those priors alone are worth (an estimator that fails on random votes returns no pose at all).

What each estimator is told, and so what a pose drawn from its priors is:

- ``vote`` (:mod:`mmn.pose_voting`): the submap, the up direction in the image (the query's IMU),
  the camera's height above the mapped ground. A draw is a heading uniform in [0, 2 pi) and a
  camera centre uniform on the submap's mapped ground cells (the domain the vote searches, each
  cell equally likely), at the rig's height above that cell's ground, with the measured up
  direction.
- ``magsac``, ``epnp`` (PnP inside RANSAC): only the submap. A draw is a camera centre uniform in
  the bounding box of the submap's 3D keypoints and an orientation uniform on SO(3).

A query from whose keypoints and 3D points no estimator could fix a pose (fewer than four of
either, or collinear ones) gives the failed record every other protocol gives it: whatever the
descriptor, there is nothing to localise with. A frame's record holds one draw (its pose and errors, for the curves) and ``gate_shares``: the
share of :data:`PRIOR_DRAWS` seeded draws that pass each of :data:`mmn.localize.GATES`. Summaries of
``prior`` records report that expectation, not the single draw.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ConfigError
from ..geometry import invert_se3
from ..pose_voting import rotation_to_z
from ..robotcar import G_CAMERA_IMAGE
from ..utils import rng
from .accuracy import GATES, pose_errors, within_gate
from .estimators import _degeneracy, MIN_CORRESPONDENCES, PRIOR_ESTIMATORS
from .protocols import FrameRecord

#: Poses drawn per frame for the expected success of the priors alone.
PRIOR_DRAWS = 1000


def _yaw(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _uniform_rotations(g: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = g.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _poses_from_image(R_world_image: np.ndarray, centres: np.ndarray,
                      G_camera_image: np.ndarray = G_CAMERA_IMAGE) -> np.ndarray:
    """``T_world_camera`` (n, 4, 4) from image-frame rotations (n, 3, 3) and camera centres (n, 3)."""
    n = len(centres)
    T_world_image = np.tile(np.eye(4), (n, 1, 1))
    T_world_image[:, :3, :3] = R_world_image
    T_world_image[:, :3, 3] = centres
    return T_world_image @ invert_se3(np.asarray(G_camera_image, np.float64))


def prior_poses(estimator: str, n: int, g: np.random.Generator, *, points3d: np.ndarray | None = None,
                prior=None) -> np.ndarray:
    """``n`` camera poses ``T_world_camera`` (n, 4, 4) drawn from what ``estimator`` is told.

    Args:
        estimator: ``vote`` (needs ``prior``, a :class:`mmn.pose_voting.VotePrior`) or a PnP
            estimator (needs ``points3d``, the submap's 3D keypoints (M, 3)).
        n: the number of draws.
        g: the random generator.

    Returns:
        (n, 4, 4) poses in the submap frame.

    Example:
        >>> T = prior_poses("magsac", 5, np.random.default_rng(0), points3d=np.random.rand(10, 3))
        >>> T.shape
        (5, 4, 4)
    """
    if estimator in PRIOR_ESTIMATORS:
        if prior is None:
            raise ConfigError(f"the {estimator} estimator's priors are needed (a VotePrior)")
        ground = prior.ground
        cells = np.argwhere(np.isfinite(ground.height))
        if not len(cells):
            raise ConfigError("the submap has no mapped ground: the vote estimator's prior is empty")
        pick = cells[g.integers(0, len(cells), n)]
        xy = ground.origin + (pick + g.random((n, 2))) * ground.cell_m
        h = ground.height[pick[:, 0], pick[:, 1]] + float(prior.camera_height_m)
        E = ground.E
        Ra = rotation_to_z(prior.gravity_image)
        R = E.T @ _yaw(g.random(n) * (2 * np.pi)) @ Ra
        centres = np.c_[xy, h] @ E
        return _poses_from_image(R, centres)
    pts = np.asarray(points3d if points3d is not None else np.zeros((0, 3)), np.float64).reshape(-1, 3)
    if not len(pts):
        raise ConfigError("no 3D keypoints in the submap: the PnP estimators' prior is empty")
    lo, hi = pts.min(0), pts.max(0)
    centres = lo + g.random((n, 3)) * (hi - lo)
    return _poses_from_image(_uniform_rotations(g, n), centres)


def prior_record(query, estimator: str, *, prior=None, seed: int = 0, frame: Mapping[str, Any] | None = None,
                 draws: int = PRIOR_DRAWS, gates: Sequence[tuple[float, float]] = GATES) -> FrameRecord:
    """The ``prior`` protocol's record of one query: one draw, and the share of ``draws`` that pass
    each gate (``gate_shares``), measured against the query's reference pose.

    Args:
        query: a :class:`mmn.dataset.TestQuery` (its 3D keypoints, reference pose, image id).
        estimator: the estimator whose priors are drawn from.
        prior: the :class:`mmn.pose_voting.VotePrior` of the query (``vote`` only).
        seed: draws come from (seed, "prior", estimator, image id).
    """
    meta = dict(frame or {})
    kp = np.asarray(query.keypoints, np.float64)
    kp2d = kp[:, :2] if kp.ndim == 2 and len(kp) else np.zeros((0, 2))
    kp3d = np.asarray(query.points3d, np.float64).reshape(-1, 3)
    if len(kp2d) < MIN_CORRESPONDENCES or len(kp3d) < MIN_CORRESPONDENCES:
        return FrameRecord("prior", estimator, "failed", meta, failure="too_few_correspondences",
                           reason=f"{len(kp2d)} keypoints and {len(kp3d)} 3D points "
                                  f"(need {MIN_CORRESPONDENCES} of each)")
    degenerate = _degeneracy(kp2d, kp3d)
    if degenerate is not None:
        return FrameRecord("prior", estimator, "failed", meta, failure=degenerate[0], reason=degenerate[1])
    g = rng(seed, "prior", estimator, query.image_id)
    try:
        T = prior_poses(estimator, int(draws), g, points3d=query.points3d, prior=prior)
    except ConfigError as e:
        return FrameRecord("prior", estimator, "failed", meta, failure="no_solution", reason=str(e))
    err = pose_errors(T, np.asarray(query.T_submap_camera, np.float64))
    shares = [float(np.mean(within_gate(err["t_m"], err["r_deg"], gate))) for gate in gates]
    return FrameRecord("prior", estimator, "localised", meta, num_correspondences=0,
                       t_m=float(err["t_m"][0]), r_deg=float(err["r_deg"][0]),
                       r_euler_rad=float(err["r_euler_rad"][0]), T_world_camera=T[0].tolist(),
                       gate_shares=shares)
