"""Checkers of notebook 06 (localisation): the pose errors, RANSAC's iteration count, inlier
scoring."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..geometry import make_se3, rotation_from_axis_angle, se3_from_xyzrpy
from ..localize import ransac_iterations_needed, reprojection_residuals, rotation_error_deg, translation_error

from .base import _as_array, _call, _compare, _fmt, _name, _passed, case_rng, checker, ExerciseFailed


@checker("mmn.localize.accuracy.translation_error", "mmn.localize.accuracy.rotation_error_deg")
def check_pose_errors(fn: Callable) -> None:
    """``fn(T_est (4, 4), T_true (4, 4))`` -> ``(translation error m, rotation error degrees)``: the
    distance between the positions and the geodesic angle of ``R_est^T R_true``
    (:func:`mmn.localize.translation_error`, :func:`mmn.localize.rotation_error_deg`)."""
    name = _name(fn, "pose_errors")
    ref = "mmn.localize.translation_error / rotation_error_deg"
    g = case_rng(8)
    T0 = se3_from_xyzrpy([10, -4, 1.5, 0.1, -0.05, 2.0])
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    cases = [("the same pose", T0, T0.copy()),
             ("3 m apart, same rotation", T0, make_se3(T0[:3, :3], T0[:3, 3] + [0, 3, 0])),
             ("30 degrees about an oblique axis", make_se3(rotation_from_axis_angle(axis * np.radians(30)) @ T0[:3, :3], T0[:3, 3]), T0),
             ("a 180 degree turn", make_se3(rotation_from_axis_angle([0, 0, np.pi]) @ T0[:3, :3], [1, 1, 1]), T0),
             ("an almost perfect estimate (1e-7 rad)", make_se3(rotation_from_axis_angle(axis * 1e-7) @ T0[:3, :3], T0[:3, 3] + 1e-6), T0),
             ("a random pose", se3_from_xyzrpy(np.r_[g.uniform(-50, 50, 3), g.uniform(-np.pi, np.pi, 3)]), T0)]
    for case, Te, Tt in cases:
        inputs = f"T_est = {_fmt(Te)}, T_true = {_fmt(Tt)}"
        out = _call(fn, name, case, (Te.copy(), Tt.copy()), inputs=inputs)
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            raise ExerciseFailed(f"{name} should return a tuple (t_m, r_deg), got {type(out).__name__}")
        t_m, r_deg = out
        _compare(name, case, inputs, np.asarray(t_m, dtype=np.float64).reshape(()) if np.size(t_m) == 1 else t_m,
                 translation_error(Te, Tt), ref, "the translation error (m)", atol=1e-9,
                 hint="the translation error is ||t_est - t_true|| (the last columns, rows 0-2)")

        def hint(gr, Te=Te, Tt=Tt):
            v = float(np.asarray(gr).reshape(-1)[0])
            if not np.isfinite(v):
                return "cos(angle) = (trace(R) - 1) / 2 can leave [-1, 1] by rounding: np.clip it before arccos"
            if np.isclose(v, np.radians(rotation_error_deg(Te, Tt)), atol=1e-6):
                return "return degrees (np.degrees), not radians"
            return "angle = arccos((trace(R_est^T R_true) - 1) / 2), in degrees"
        _compare(name, case, inputs, np.asarray(r_deg, dtype=np.float64).reshape(()) if np.size(r_deg) == 1 else r_deg,
                 rotation_error_deg(Te, Tt), ref, "the rotation error (degrees)", atol=1e-4, hint=hint)
    _passed(name, len(cases), ref)


@checker("mmn.localize.estimators.ransac_iterations_needed")
def check_ransac_iterations(fn: Callable) -> None:
    """``fn(inlier_ratio, sample_size, confidence)`` -> how many RANSAC iterations draw at least one
    all-inlier sample with probability ``confidence`` (:func:`mmn.localize.ransac_iterations_needed`:
    ``inf`` with no inliers, 1 with no outliers; rounding up to an integer is accepted)."""
    name = _name(fn, "ransac_iterations")
    ref = "mmn.localize.ransac_iterations_needed"
    g = case_rng(13)
    cases = [("half inliers, P3P (3 points), 99 %", 0.5, 3, 0.99),
             ("10 % inliers, EPnP as the paper runs it (5 points)", 0.1, 5, 0.99),
             ("1 % inliers, P3P, 99.9 %", 0.01, 3, 0.999),
             ("no outliers", 1.0, 4, 0.99),
             ("no inliers", 0.0, 3, 0.99)]
    cases += [(f"random case {i + 1}", float(g.uniform(0.02, 0.9)), int(g.integers(2, 8)), float(g.choice([0.9, 0.99, 0.999])))
              for i in range(4)]
    for case, w, s, c in cases:
        inputs = f"inlier_ratio = {w:.6g}, sample_size = {s}, confidence = {c}"
        got = _call(fn, name, case, (w, s, c), inputs=inputs)
        expected = ransac_iterations_needed(w, s, c)
        try:
            value = float(np.asarray(got, dtype=np.float64).reshape(()))
        except (TypeError, ValueError):
            raise ExerciseFailed(f"{name} should return one number, got {type(got).__name__} (case {case!r})") from None
        if np.isfinite(expected) and np.isclose(value, np.ceil(expected - 1e-9), rtol=0, atol=1e-9):
            continue                                       # rounded up: also right

        def hint(v, w=w, s=s, c=c):
            v = float(np.asarray(v).reshape(-1)[0])
            if 0 < w < 1 and np.isclose(v, np.log(1 - c) / np.log(1 - w), rtol=1e-6):
                return "a sample is all inliers with probability w ** sample_size, not w"
            if 0 < w < 1 and np.isclose(v, np.log(c) / np.log(1 - w ** s), rtol=1e-6):
                return "the probability of never drawing an all-inlier sample is 1 - confidence"
            if w == 0:
                return "with no inliers no number of iterations is enough: return inf"
            if w == 1:
                return "with no outliers the first sample is all inliers: 1 iteration"
            return "(1 - w**s) ** n is the chance that n samples all contain an outlier: solve (1 - w**s) ** n = 1 - confidence"
        _compare(name, case, inputs, value, np.float64(expected), ref, "the iteration count", rtol=1e-6, atol=0, hint=hint)
    _passed(name, len(cases), ref)


def _pnp_case(g, n, outliers, behind, noise_px=0.5):
    """A camera pose, n 3D points (some behind the camera, some outliers) and their pixels."""
    T = se3_from_xyzrpy(np.r_[g.uniform(-5, 5, 3), g.uniform(-0.3, 0.3, 2), g.uniform(-np.pi, np.pi)])
    K = np.array([[400.0, 0, 512], [0, 400.0, 512], [0, 0, 1]])
    cam = np.c_[g.uniform(-8, 8, n), g.uniform(-6, 6, n), g.uniform(3, 40, n)]
    cam[:behind, 2] *= -1                                 # behind the camera
    world = (cam - T[:3, 3]) @ T[:3, :3]                  # T maps world -> image frame
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[:, :2] / cam[:, 2:3] * 400.0 + 512.0
    uv += g.normal(0, noise_px, uv.shape)
    bad = g.permutation(np.arange(behind, n))[:outliers]
    uv[bad] = g.uniform(0, 1024, (len(bad), 2))
    return T, uv, world, K


@checker("mmn.localize.estimators.reprojection_residuals", "mmn.geometry.project_pinhole")
def check_inliers(fn: Callable) -> None:
    """``fn(T_image_world (4, 4), points2d (N, 2), points3d (N, 3), K (3, 3), threshold_px)`` ->
    (N,) bool: the correspondences a pose explains, reprojection error <= ``threshold_px``; a 3D
    point at or behind the camera is never an inlier (:func:`mmn.localize.reprojection_residuals`)."""
    name = _name(fn, "inliers")
    ref = "mmn.localize.reprojection_residuals <= threshold"
    g = case_rng(14)
    cases = [("20 matches, no outliers, 8 px", *_pnp_case(g, 20, 0, 0), 8.0),
             ("60 matches, 40 outliers, 8 px", *_pnp_case(g, 60, 40, 0), 8.0),
             ("points behind the camera", *_pnp_case(g, 30, 5, 6), 8.0),
             ("a tight 1 px threshold", *_pnp_case(g, 50, 10, 2, noise_px=1.0), 1.0)]
    for case, T, uv, xyz, K, thr in cases:
        inputs = f"T_image_world = {_fmt(T)}, {len(uv)} matches, K = {_fmt(K)}, threshold_px = {thr}"
        got = _call(fn, name, case, (T.copy(), uv.copy(), xyz.copy(), K.copy(), thr), inputs=inputs)
        expected = reprojection_residuals(T, uv, xyz, K) <= thr

        def hint(got_mask, T=T, uv=uv, xyz=xyz, K=K, thr=thr, expected=expected):
            if got_mask.shape != expected.shape:
                return "return one True/False per correspondence"
            inv = np.linalg.inv(T)
            if np.array_equal(got_mask.astype(bool), reprojection_residuals(inv, uv, xyz, K) <= thr):
                return "T_image_world maps WORLD points into the image frame: x_img = R @ x_world + t (do not invert it)"
            q = xyz @ T[:3, :3].T + T[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv_any = q[:, :2] / q[:, 2:3] @ K[:2, :2].T + K[:2, 2]     # no depth test
            if np.array_equal(got_mask.astype(bool), np.linalg.norm(uv_any - uv, axis=1) <= thr):
                return "a point at or behind the camera (depth <= 0) is never an inlier"
            return "project x_img = R x + t with K, divide by the depth, compare the pixel distance with the threshold"
        got_a = _as_array(name, case, got, "the inlier mask")
        _compare(name, case, inputs, got_a.astype(bool).astype(float) if got_a.shape == expected.shape else got_a,
                 expected.astype(float), ref, "the inlier mask", exact=True, hint=hint)
    _passed(name, len(cases), ref)
