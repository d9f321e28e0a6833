"""Checkers of notebook 02 (keypoints): the two halves of ISS, with their references (the rule
open3d applies)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .base import _as_array, _call, _compare, _name, _passed, case_rng, checker


def _test_cloud(seed: int = 0, n: int = 1200) -> np.ndarray:
    """A small street-like cloud: a wall with a recessed window, a pole, a box corner, noise."""
    g = case_rng(seed)                    # another cloud in the hidden run
    a = g.uniform(0, 1, (n, 2))
    wall = np.c_[a[:, 0] * 6, np.zeros(n), a[:, 1] * 3]
    hole = (np.abs(wall[:, 0] - 3) < 0.6) & (np.abs(wall[:, 2] - 1.5) < 0.5)
    wall[hole, 1] = 0.25                                                # the recessed window
    t = g.uniform(0, 1, n // 3)
    ang = g.uniform(0, 2 * np.pi, n // 3)
    pole = np.c_[8 + 0.08 * np.cos(ang), 1 + 0.08 * np.sin(ang), t * 4]
    b = g.uniform(0, 1.2, (n // 2, 2))
    face = g.integers(0, 3, n // 2)
    box = np.where(face[:, None] == 0, np.c_[b, np.zeros(n // 2)],
                   np.where(face[:, None] == 1, np.c_[b[:, 0], np.zeros(n // 2), b[:, 1]],
                            np.c_[np.zeros(n // 2), b]))
    box = box + [2.0, 3.0, 0.0]
    pts = np.concatenate([wall, pole, box])
    return pts + g.normal(0, 0.01, pts.shape)


def iss_third_eigenvalues(points: np.ndarray, salient_radius: float, gamma_21: float = 0.975,
                          gamma_32: float = 0.975, min_neighbors: int = 5) -> np.ndarray:
    """ISS saliency as open3d computes it: for every point, the eigenvalues ``l1 >= l2 >= l3`` of
    the covariance of its neighbours within ``salient_radius`` (itself included); ``l3`` where the
    point has at least ``min_neighbors`` neighbours and ``l2/l1 < gamma_21`` and ``l3/l2 < gamma_32``,
    else 0. The reference of :func:`check_iss_saliency`."""
    from scipy.sparse import csr_matrix
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64)
    n = len(pts)
    tree = cKDTree(pts)
    nbrs = tree.query_ball_point(pts, salient_radius)
    counts = np.array([len(x) for x in nbrs])
    A = csr_matrix((np.ones(counts.sum()), np.concatenate(nbrs), np.r_[0, np.cumsum(counts)]), shape=(n, n))
    mean = (A @ pts) / counts[:, None]
    second = (A @ (pts[:, :, None] * pts[:, None, :]).reshape(n, 9)).reshape(n, 3, 3) / counts[:, None, None]
    cov = second - mean[:, :, None] * mean[:, None, :]
    ev = np.linalg.eigvalsh(cov)                    # ascending: l3, l2, l1
    l3, l2, l1 = ev[:, 0], ev[:, 1], ev[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        salient = (counts >= min_neighbors) & (l2 / l1 < gamma_21) & (l3 / l2 < gamma_32)
    return np.where(salient, l3, 0.0)


def iss_non_max(points: np.ndarray, l3: np.ndarray, non_max_radius: float, min_neighbors: int = 5) -> np.ndarray:
    """ISS keypoint mask as open3d decides it: ``l3 > 0``, at least ``min_neighbors`` points within
    ``non_max_radius`` (itself included), and no point among them with a larger ``l3``."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64)
    l3 = np.asarray(l3, np.float64)
    nbrs = cKDTree(pts).query_ball_point(pts, non_max_radius)
    keep = np.zeros(len(pts), bool)
    for i in np.flatnonzero(l3 > 0):
        nb = nbrs[i]
        keep[i] = len(nb) >= min_neighbors and l3[i] >= l3[nb].max()
    return keep


@checker("mmn.exercises.keypoints.iss_third_eigenvalues")
def check_iss_saliency(fn: Callable) -> None:
    """``fn(points (N, 3), salient_radius, gamma_21, gamma_32, min_neighbors)`` -> (N,) ``l3`` of
    salient points, 0 elsewhere (see :func:`iss_third_eigenvalues`)."""
    name = _name(fn, "iss_saliency")
    ref = "the ISS definition (mmn.exercises.iss_third_eigenvalues, = open3d's)"
    cases = [("a small street cloud, salient radius 0.5 m", _test_cloud(0, 600), 0.5, 0.975, 0.975, 5),
             ("the same, salient radius 1 m, stricter ratios", _test_cloud(0, 600), 1.0, 0.9, 0.9, 5),
             ("another cloud, 20 neighbours at least", _test_cloud(1, 500), 0.4, 0.975, 0.975, 20)]
    for case, pts, r, g21, g32, mn in cases:
        inputs = (f"points = {len(pts)} points of a wall, a window, a pole and a box, salient_radius = {r}, "
                  f"gamma_21 = {g21}, gamma_32 = {g32}, min_neighbors = {mn}")
        got = _call(fn, name, case, (pts.copy(), r, g21, g32, mn), inputs=inputs)
        expected = iss_third_eigenvalues(pts, r, g21, g32, mn)

        def hint(got_l3, expected=expected, pts=pts, r=r):
            if got_l3.shape != expected.shape:
                return None
            both = (got_l3 > 0) & (expected > 0)
            if both.any():
                from scipy.spatial import cKDTree

                cnt = np.asarray(cKDTree(pts).query_ball_point(pts, r, return_length=True))
                ratio = got_l3[both] / expected[both]
                if np.allclose(ratio, cnt[both], rtol=1e-6):
                    return "you returned the scatter matrix's eigenvalue: divide it by the number of neighbours (the covariance)"
                if np.allclose(ratio, cnt[both] / (cnt[both] - 1), rtol=1e-6):
                    return "divide by the number of neighbours n, not n - 1"
            if ((got_l3 > 0) != (expected > 0)).any():
                return ("which points are salient differs: l2/l1 < gamma_21 AND l3/l2 < gamma_32, with the "
                        "eigenvalues sorted l1 >= l2 >= l3, neighbours within the radius including the point itself")
            return None
        _compare(name, case, inputs, got, expected, ref, "l3", atol=1e-10, rtol=1e-6, hint=hint)
    _passed(name, len(cases), ref)


@checker("mmn.exercises.keypoints.iss_non_max")
def check_iss_non_max(fn: Callable) -> None:
    """``fn(points (N, 3), l3 (N,), non_max_radius, min_neighbors)`` -> (N,) bool keypoint mask
    (see :func:`iss_non_max`). With the saliency of :func:`iss_third_eigenvalues` in front, the rule
    gives the keypoints of :func:`mmn.keypoints.iss_keypoints` (open3d), except where two neighbours
    have exactly the same ``l3`` (identical neighbourhoods): the rule keeps both, open3d one of them,
    whichever its rounding favours; the check therefore compares with the rule on the given ``l3``."""
    name = _name(fn, "iss_non_max")
    ref = "the ISS rule (mmn.exercises.iss_non_max, = open3d's up to rounding of exact ties)"
    cases = [("a small street cloud, 0.5 m / 0.3 m", _test_cloud(0, 600), 0.5, 0.3, 5),
             ("another cloud, 1 m / 0.5 m", _test_cloud(2, 600), 1.0, 0.5, 5),
             ("30 neighbours at least", _test_cloud(3, 600), 0.5, 0.3, 30)]
    for case, pts, r_sal, r_nm, mn in cases:
        l3 = iss_third_eigenvalues(pts, r_sal)
        l3[::7] = 0.0                                  # some points not salient
        inputs = (f"points = {len(pts)} points, l3 from ISS with salient_radius {r_sal} "
                  f"({int((l3 > 0).sum())} salient), non_max_radius = {r_nm}, min_neighbors = {mn}")
        got = _call(fn, name, case, (pts.copy(), l3.copy(), r_nm, mn), inputs=inputs)
        expected = iss_non_max(pts, l3, r_nm, mn)

        def hint(got_mask, expected=expected, l3=l3):
            if got_mask.shape == expected.shape and (got_mask.astype(bool) & (l3 <= 0)).any():
                return "a point that is not salient (l3 = 0) is never a keypoint"
            return ("keep point i when l3[i] > 0, it has at least min_neighbors points within non_max_radius "
                    "(itself included), and none of them has a larger l3 (ties keep both)")
        got_a = _as_array(name, case, got, "the mask")
        _compare(name, case, inputs, got_a.astype(bool).astype(float) if got_a.shape == expected.shape else got_a,
                 expected.astype(float), ref, "the keypoint mask", exact=True, hint=hint)
    _passed(name, len(cases), ref)
