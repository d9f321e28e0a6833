"""Checkers of notebook 01 (the Lidar map): a pose from ``x y z roll pitch yaw``, cutting a
traversal into submaps, projecting points into an image."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..geometry import rotation_from_rpy, se3_from_xyzrpy
from ..lidar_map import cut_submaps
from ..robotcar import CameraModel, InsTable

from .base import _as_array, _call, _compare, _fail, _fmt, _name, _passed, case_rng, checker, ExerciseFailed


@checker("mmn.geometry.se3_from_xyzrpy", "mmn.geometry.rotation_from_rpy")
def check_se3_from_xyzrpy(fn: Callable) -> None:
    """``fn(xyzrpy)`` -> the 4x4 pose of one ``x y z roll pitch yaw`` row (RobotCar convention)."""
    name = _name(fn, "se3_from_xyzrpy")
    ref = "mmn.geometry.se3_from_xyzrpy"
    g = case_rng(6)
    cases = [("zero pose", [0, 0, 0, 0, 0, 0]),
             ("translation only", [1.5, -2.0, 0.25, 0, 0, 0]),
             ("roll only", [0, 0, 0, 0.4, 0, 0]),
             ("pitch only", [0, 0, 0, 0, -0.3, 0]),
             ("yaw only", [0, 0, 0, 0, 0, 1.2]),
             ("roll, pitch and yaw together", [0, 0, 0, 0.3, -0.2, 2.5])]
    cases += [(f"random pose {i + 1}", list(np.r_[g.uniform(-100, 100, 3), g.uniform(-np.pi, np.pi, 3)]))
              for i in range(3)]

    def hint_for(x):
        def hint(got):
            r, p, y = x[3:]
            Rx, Ry, Rz = (rotation_from_rpy(v) for v in ([r, 0, 0], [0, p, 0], [0, 0, y]))
            if got.shape != (4, 4):
                return None
            R = got[:3, :3]
            if np.allclose(R, Rz @ Ry @ Rx, atol=1e-6):
                if not np.allclose(got[:3, 3], x[:3]):
                    return "the translation (x, y, z) goes in the last column, rows 0-2"
                return "the last row of a pose is [0, 0, 0, 1]"
            if np.allclose(R, Rx @ Ry @ Rz, atol=1e-6):
                return "you composed Rx @ Ry @ Rz; the RobotCar convention is R = Rz(yaw) @ Ry(pitch) @ Rx(roll)"
            if np.allclose(R, (Rz @ Ry @ Rx).T, atol=1e-6):
                return "your rotation is the transpose (the inverse) of the expected one: check the signs of the sines"
            return "build Rx(roll), Ry(pitch), Rz(yaw) one by one and compare each with the 'only' cases"
        return hint

    for case, x in cases:
        x = np.asarray(x, np.float64)
        got = _call(fn, name, case, (x.copy(),), inputs=f"xyzrpy = {_fmt(x)}")
        _compare(name, case, f"xyzrpy = {_fmt(x)}", got, se3_from_xyzrpy(x), ref, "the pose",
                 atol=1e-9, hint=hint_for(x))
    _passed(name, len(cases), ref)


def _reference_camera(fx=200.0, fy=210.0, cx=160.0, cy=120.0):
    return CameraModel("exercise", fx, fy, cx, cy)


@checker("mmn.robotcar.CameraModel.project", "mmn.geometry.project_pinhole")
def check_project_points(fn: Callable) -> None:
    """``fn(points_camera (N, 3), K (3, 3), image_size (H, W))`` -> ``(uv (N, 2), depth (N,),
    visible (N,))`` as :meth:`mmn.robotcar.CameraModel.project` (camera frame x forward, y right,
    z down; visible: depth > 0 and 0.5 <= u <= W - 0.5, 0.5 <= v <= H - 0.5)."""
    name = _name(fn, "project_points")
    ref = "mmn.robotcar.CameraModel.project"
    g = case_rng(1)
    image_size = (240, 320)
    model = _reference_camera()
    K = model.K
    on_axis = np.array([[10.0, 0.0, 0.0], [5.0, 1.0, -0.5], [20.0, -3.0, 2.0]])
    behind = np.array([[-5.0, 0.5, 0.2], [0.0, 1.0, 1.0]])
    edge = np.array([[10.0, 10.0 * (319.5 - 160) / 200, 0.0],      # u = W - 0.5: still visible
                     [10.0, 10.0 * (320.5 - 160) / 200, 0.0],      # just outside
                     [10.0, 0.0, 10.0 * (0.4 - 120) / 210]])       # v = 0.4: outside
    rand = np.c_[g.uniform(1, 40, 20), g.uniform(-30, 30, 20), g.uniform(-10, 10, 20)]
    cases = [("points in front of the camera", on_axis), ("points behind the camera", behind),
             ("points at the image border", edge), ("20 random points", rand)]

    def hint_for(pts):
        def hint(got_uv):
            q = pts  # treated as if already in the image frame
            with np.errstate(divide="ignore", invalid="ignore"):
                naive = np.stack([K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2], K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]], 1)
            if got_uv.shape == naive.shape and np.allclose(got_uv, naive, equal_nan=True):
                return ("the points are in the CAMERA frame (x forward, y right, z down); the pinhole "
                        "model needs the image frame (x right, y down, z forward): x_img = y_cam, "
                        "y_img = z_cam, z_img = x_cam")
            return "u = fx * x_img / z_img + cx, v = fy * y_img / z_img + cy"
        return hint

    for case, pts in cases:
        inputs = f"points_camera = {_fmt(pts)}, K = fx {K[0, 0]}, fy {K[1, 1]}, cx {K[0, 2]}, cy {K[1, 2]}, image_size = {image_size}"
        out = _call(fn, name, case, (pts.copy(), K.copy(), image_size), inputs=inputs)
        if not isinstance(out, (tuple, list)) or len(out) != 3:
            raise ExerciseFailed(f"{name} should return a tuple (uv, depth, visible), got "
                                 f"{type(out).__name__}")
        uv, depth, visible = out
        e_uv, e_depth, e_vis = model.project(pts, image_size)
        front = e_depth > 0
        _compare(name, case, inputs, depth, e_depth, ref, "depth (the image-frame z)", atol=1e-9,
                 hint="depth is the distance along the optical axis: the camera frame's x")
        uv_a = _as_array(name, case, uv, "uv")
        if uv_a.shape != e_uv.shape:
            _fail(name, case, inputs, e_uv, uv, ref, f"uv has shape {uv_a.shape}, expected {e_uv.shape}")
        _compare(name, case + " (uv of the points in front)", inputs, uv_a[front], e_uv[front], ref,
                 "uv", atol=1e-6, hint=hint_for(pts[front]))
        _compare(name, case, inputs, np.asarray(visible, bool).astype(float) if np.shape(visible) == e_vis.shape
                 else visible, e_vis.astype(float), ref, "visible", exact=True,
                 hint="visible = depth > 0 and 0.5 <= u <= W - 0.5 and 0.5 <= v <= H - 0.5 (the kit's rule; the SDK's differs at the right and bottom edges)")
    _passed(name, len(cases), ref)


@checker("mmn.lidar_map.cut_submaps")
def check_submap_ids(fn: Callable) -> None:
    """``fn(xyz (N, 3), length_m, min_last_m)`` -> (N,) submap id of every INS row: cut every
    ``length_m`` of travel, the last shorter stretch kept only if at least ``min_last_m`` long
    (-1 for rows of a dropped tail), as :func:`mmn.lidar_map.cut_submaps`."""
    name = _name(fn, "submap_ids")
    ref = "mmn.lidar_map.cut_submaps"
    g = case_rng(3)

    def drive(n, step, turn=0.02):
        heading = np.cumsum(g.normal(0, turn, n))
        steps = np.c_[np.cos(heading), np.sin(heading), g.normal(0, 0.01, n)] * step[:, None]
        return np.cumsum(steps, axis=0)

    cases = [("a straight 250 m drive, 60 m submaps", np.c_[np.linspace(0, 250, 501), np.zeros(501), np.zeros(501)], 60.0, 30.0),
             ("a winding drive with a short tail (dropped)", drive(400, g.uniform(0.3, 0.6, 400)), 60.0, 30.0),
             ("a winding drive, 25 m submaps, stops and goes", drive(600, np.where(g.random(600) < 0.2, 0.0, g.uniform(0.1, 0.5, 600))), 25.0, 10.0)]
    for case, xyz, length, min_last in cases:
        ts = np.arange(len(xyz), dtype=np.int64) * 20000 + 1_400_000_000_000_000
        ins = InsTable(None, ts, np.c_[xyz, np.zeros((len(xyz), 3))])
        expected = np.full(len(xyz), -1, np.int64)
        for k, (t0, t1, _) in enumerate(cut_submaps(ins, int(ts[0]), int(ts[-1]), length, min_last)):
            expected[(ts >= t0) & (ts < t1)] = k
        inputs = f"xyz = {_fmt(xyz)}, length_m = {length}, min_last_m = {min_last}"
        got = _call(fn, name, case, (xyz.copy(), length, min_last), inputs=inputs)

        def hint(got_ids, expected=expected, xyz=xyz, length=length):
            s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))]
            if got_ids.shape == expected.shape and np.array_equal(got_ids, np.floor(s / length)):
                return "the last, shorter stretch must be dropped (id -1) when shorter than min_last_m"
            if got_ids.shape == expected.shape and np.array_equal(got_ids, np.floor(np.linalg.norm(xyz - xyz[0], axis=1) / length)):
                return "measure the distance TRAVELLED (cumulative sum of steps), not the distance from the start"
            return "s = cumulative distance travelled; id = floor(s / length_m)"
        _compare(name, case, inputs, got, expected, ref, "the submap ids", exact=True, hint=hint)
    _passed(name, len(cases), ref)
