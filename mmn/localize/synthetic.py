"""Synthetic frames with a known camera pose, for the tests, the benchmark and notebook 06:
:func:`synthetic_correspondences` (2D-3D matches with a share of outliers) and
:func:`synthetic_query` (a query with a simulated retrieval result, :class:`SyntheticQuery`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry import ROBOTCAR_MONO_K, ROBOTCAR_MONO_SIZE, se3_from_xyzrpy
from ..retrieval import top_k
from ..robotcar import G_CAMERA_IMAGE
from ..utils import rng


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
