"""Exercises for the notebooks: checkers, student copies (strip) and grading runs (check).

Every numbered notebook holds one to three exercises, each three cells that follow nbgrader's
conventions, so instructors who use nbgrader can import the notebooks unchanged:

1. a Markdown **prompt** (nbgrader: read-only, locked);
2. a **solution** cell defining a function ``my_<something>``, the solution between the lines
   ``### BEGIN SOLUTION`` and ``### END SOLUTION`` (nbgrader metadata ``"solution": true``);
3. a **check** cell (nbgrader: ``"grade": true``, locked, one point) calling a checker of this module,
   e.g. ``mmn.exercises.check_se3_from_xyzrpy(my_se3_from_xyzrpy)``.

A checker runs the student's function on several cases and compares it with the kit's own
implementation (or the ground truth it stands for): on a mismatch it raises :class:`ExerciseFailed`
(an ``AssertionError``) saying which input, what was expected, what came out and, where a common
mistake is recognised, a hint; on success it prints ``✓ passed: ...``. A function that still raises
``NotImplementedError`` gives :class:`NotAttempted`.

Exercises are self-contained: the rest of each notebook keeps using ``mmn``'s implementation, and the
names an exercise defines (``my_*``) are used nowhere else, so a student who skips one still runs the
whole notebook. The cells carry ``"mmn": {"exercise": <grade_id>, "role": "prompt" | "solution" |
"check"}`` metadata beside nbgrader's, which is how :func:`check_notebook` pairs them. :func:`strip`
reproduces nbgrader's ClearSolutions: ``nbgrader generate_assignment`` (0.9.6) on notebooks 01-03
gives cell sources identical to ``python -m mmn exercises strip``.

Command line (``python -m mmn exercises ...``)::

    strip notebooks --out DIR     student copies: each solution becomes ``raise NotImplementedError()``
                                  (nbgrader's replacement), outputs of stripped notebooks cleared
    check NOTEBOOK [--timeout S]  execute a notebook (``MMN_PRESET`` respected, ``--preset`` sets it)
                                  and report each exercise as passed or failed; exit code 1 if any
                                  exercise fails or another cell raises
    list NOTEBOOK...              the exercises of notebooks
"""

from __future__ import annotations

import argparse
import copy
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .classes import ID, NAMES, UNKNOWN
from .errors import ConfigError, DataFormatError, MissingFileError, MMNError
from .geometry import make_se3, rotation_from_axis_angle, rotation_from_rpy, se3_from_xyzrpy
from .lidar_map import cut_submaps
from .localize import rotation_error_deg, translation_error
from .mining import count_views, greedy_suppression, nearest_within
from .network import triplet_loss
from .retrieval import pairwise_sq_distances, recall_at_k
from .robotcar import CameraModel, InsTable
from .utils import atomic_path, run_stage, temporary_environ, write_json_atomic


BEGIN_SOLUTION = "### BEGIN SOLUTION"
END_SOLUTION = "### END SOLUTION"
# nbgrader's delimiters: a line CONTAINING one of these opens or closes a region, whatever precedes it
BEGIN_DELIMITER, END_DELIMITER = "BEGIN SOLUTION", "END SOLUTION"
BEGIN_HIDDEN, END_HIDDEN = "BEGIN HIDDEN TESTS", "END HIDDEN TESTS"
#: nbgrader's default replacement of a solution region in a Python cell (ClearSolutions.code_stub).
CODE_STUB = "# YOUR CODE HERE\nraise NotImplementedError()"
#: ... and of a solution region in a Markdown cell (ClearSolutions.text_stub).
TEXT_STUB = "YOUR ANSWER HERE"
NBGRADER_SCHEMA_VERSION = 3
ROLES = ("prompt", "solution", "check")


class ExerciseFailed(MMNError, AssertionError):
    """A student's function disagrees with the kit (the message says on what, and how)."""


class NotAttempted(ExerciseFailed):
    """The student's function still raises ``NotImplementedError``."""


# ======================================================================== checker machinery
def _fmt(x: Any, precision: int = 4) -> str:
    """A compact, readable rendering of an input or output for messages."""
    try:
        import torch

        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
    except ImportError:  # pragma: no cover - torch is a dependency of the kit
        pass
    if isinstance(x, dict):
        return "{" + ", ".join(f"{k!r}: {_fmt(v, precision)}" for k, v in x.items()) + "}"
    if isinstance(x, (list, tuple)) and not all(np.isscalar(v) for v in x):
        return "(" + ", ".join(_fmt(v, precision) for v in x) + ")"
    a = np.asarray(x)
    if a.dtype == object:
        return repr(x)
    s = np.array2string(a, precision=precision, suppress_small=True, max_line_width=96, threshold=24,
                        edgeitems=3, separator=", ")
    if a.ndim >= 1 and a.size > 6:
        s += f"   shape {a.shape}"
    return s.replace("\n", "\n            ")


def _as_array(name: str, case: str, value: Any, what: str) -> np.ndarray:
    try:
        import torch

        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ExerciseFailed(f"{name}: case {case!r}: {what} should be numbers, got "
                             f"{type(value).__name__} ({e})") from None


def _call(fn: Callable, name: str, case: str, args: tuple, kwargs: dict | None = None,
          inputs: str = ""):
    """Call the student's function on deep copies of the inputs; turn its errors into messages."""
    if not callable(fn):
        raise ExerciseFailed(f"{name} should be a function, got {type(fn).__name__}")
    try:
        return fn(*copy.deepcopy(args), **copy.deepcopy(kwargs or {}))
    except NotImplementedError:
        raise NotAttempted(f"{name} is not written yet: it raises NotImplementedError. Replace "
                           "'raise NotImplementedError()' in its cell with your code, run that cell, "
                           "then this one.") from None
    except ExerciseFailed:
        raise
    except Exception as e:  # noqa: BLE001 - any error of the student's code is reported
        raise ExerciseFailed(f"{name} raised {type(e).__name__}: {e}\n  case:     {case}\n"
                             f"  input:    {inputs}") from e


def _fail(name: str, case: str, inputs: str, expected: Any, got: Any, reference: str,
          detail: str = "", hint: str | None = None) -> None:
    msg = (f"{name} is not right yet (case: {case})\n"
           f"  input:    {inputs}\n"
           f"  expected: {_fmt(expected)}   <- {reference}\n"
           f"  got:      {_fmt(got)}")
    if detail:
        msg += f"\n  {detail}"
    if hint:
        msg += f"\n  hint:     {hint}"
    raise ExerciseFailed(msg)


def _compare(name: str, case: str, inputs: str, got: Any, expected: np.ndarray, reference: str,
             what: str = "the result", atol: float = 1e-6, rtol: float = 1e-6,
             hint: str | Callable[[np.ndarray], str | None] | None = None, exact: bool = False) -> None:
    """Fail unless ``got`` has ``expected``'s shape and values (within tolerances, NaN == NaN)."""
    expected = np.asarray(expected)
    g = _as_array(name, case, got, what)
    if g.shape != expected.shape:
        _fail(name, case, inputs, expected, got, reference,
              f"{what} has shape {g.shape}, expected {expected.shape}")
    e = expected.astype(np.float64)
    if exact:
        ok = g == e
    else:
        ok = np.isclose(g, e, atol=atol, rtol=rtol, equal_nan=True)
    if not np.all(ok):
        bad = np.argwhere(~np.atleast_1d(ok))
        first = tuple(int(i) for i in bad[0]) if g.ndim else ()
        detail = f"{what}: {len(bad)} of {max(e.size, 1)} values differ"
        if g.ndim:
            detail += f", first at index {list(first)}: expected {e[first]:.6g}, got {g[first]:.6g}"
        h = hint(g) if callable(hint) else hint
        _fail(name, case, inputs, expected, got, reference, detail, h)


def _passed(name: str, cases: int, reference: str, extra: str = "") -> None:
    print(f"✓ passed: {name} agrees with {reference} on {cases} cases{extra}")


def _name(fn: Callable, default: str) -> str:
    return getattr(fn, "__name__", default) if callable(fn) else default


# ======================================================================= 01: the Lidar map
def check_se3_from_xyzrpy(fn: Callable) -> None:
    """``fn(xyzrpy)`` -> the 4x4 pose of one ``x y z roll pitch yaw`` row (RobotCar convention)."""
    name = _name(fn, "se3_from_xyzrpy")
    ref = "mmn.geometry.se3_from_xyzrpy"
    g = np.random.default_rng(6)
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


def check_project_points(fn: Callable) -> None:
    """``fn(points_camera (N, 3), K (3, 3), image_size (H, W))`` -> ``(uv (N, 2), depth (N,),
    visible (N,))`` as :meth:`mmn.robotcar.CameraModel.project` (camera frame x forward, y right,
    z down; visible: depth > 0 and 0.5 <= u <= W - 0.5, 0.5 <= v <= H - 0.5)."""
    name = _name(fn, "project_points")
    ref = "mmn.robotcar.CameraModel.project"
    g = np.random.default_rng(1)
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


def check_submap_ids(fn: Callable) -> None:
    """``fn(xyz (N, 3), length_m, min_last_m)`` -> (N,) submap id of every INS row: cut every
    ``length_m`` of travel, the last shorter stretch kept only if at least ``min_last_m`` long
    (-1 for rows of a dropped tail), as :func:`mmn.lidar_map.cut_submaps`."""
    name = _name(fn, "submap_ids")
    ref = "mmn.lidar_map.cut_submaps"
    g = np.random.default_rng(3)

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


# ========================================================================= 02: keypoints
def _test_cloud(seed: int = 0, n: int = 1200) -> np.ndarray:
    """A small street-like cloud: a wall with a recessed window, a pole, a box corner, noise."""
    g = np.random.default_rng(seed)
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


# ============================================================================= 03: mining
def check_match_tracks(fn: Callable) -> None:
    """The paper's correspondence rule. ``fn(projections, sift_xy, radius_px, min_views)`` with
    ``projections`` (F, M, 2) the pixel positions of M 3D keypoints in F images (NaN where a
    keypoint does not project into the image) and ``sift_xy`` a list of F arrays (P_f, 2) ->
    ``(match (F, M) int, keep (M,) bool)``: the index of the nearest SIFT keypoint within
    ``radius_px`` (-1: none), and which 3D keypoints matched in at least ``min_views`` images
    (as :func:`mmn.mining.nearest_within` and :func:`mmn.mining.count_views`)."""
    name = _name(fn, "match_tracks")
    ref = "mmn.mining.nearest_within + count_views"
    g = np.random.default_rng(4)

    def make(F, M, P, noise, visible_share):
        proj = g.uniform(10, 300, (M, 2))[None] + g.normal(0, 1.0, (F, M, 2))
        proj[g.random((F, M)) > visible_share] = np.nan
        sift = []
        for f in range(F):
            pick = (g.random(M) < 0.6) & np.isfinite(proj[f, :, 0])   # keypoints with a SIFT nearby
            near = proj[f, pick] + g.normal(0, noise, (int(pick.sum()), 2))
            sift.append(np.concatenate([near, g.uniform(0, 320, (P, 2))]))
        return proj, sift

    cases = [("4 images, 6 keypoints", *make(4, 6, 10, 2.0, 0.9), 3.0, 3),
             ("8 images, 40 keypoints, cluttered", *make(8, 40, 120, 2.5, 0.7), 3.0, 3),
             ("the authors' code: more than 3 views", *make(6, 30, 60, 2.0, 0.8), 3.0, 4),
             ("an image without SIFT keypoints", *make(3, 5, 0, 1.0, 1.0), 3.0, 2)]
    cases[3][2][1] = np.zeros((0, 2))
    for case, proj, sift, radius, min_views in cases:
        inputs = (f"projections of shape {proj.shape} (NaN = outside the image), sift_xy = {len(sift)} arrays "
                  f"of {[len(s) for s in sift]} keypoints, radius_px = {radius}, min_views = {min_views}")
        out = _call(fn, name, case, (proj.copy(), [s.copy() for s in sift], radius, min_views), inputs=inputs)
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            raise ExerciseFailed(f"{name} should return a tuple (match, keep), got {type(out).__name__}")
        match, keep = out
        F, M = proj.shape[:2]
        e_match = np.full((F, M), -1, np.int64)
        for f in range(F):
            ok = np.isfinite(proj[f, :, 0])
            idx, _ = nearest_within(proj[f, ok], sift[f], radius)
            e_match[f, ok] = idx
        fr, kp = np.nonzero(e_match >= 0)
        e_keep = count_views(kp, fr, M) >= min_views

        def hint_match(got_m, e_match=e_match):
            if got_m.shape == e_match.shape and ((got_m >= 0) & (e_match < 0)).any():
                return "only a SIFT keypoint within radius_px counts (distance <= 3 px); otherwise -1"
            return "for each projection take the NEAREST SIFT keypoint of that image; NaN projections get -1"
        _compare(name, case, inputs, match, e_match, ref, "match", exact=True, hint=hint_match)
        keep_a = _as_array(name, case, keep, "keep")
        _compare(name, case, inputs, keep_a.astype(bool).astype(float) if keep_a.shape == e_keep.shape else keep_a,
                 e_keep.astype(float), ref, "keep", exact=True,
                 hint="a 3D keypoint is kept when it matched in at least min_views different images")
    _passed(name, len(cases), ref)


def check_greedy_suppression(fn: Callable) -> None:
    """``fn(positions (N, D), priority (N,), radius)`` -> (N,) bool: visiting points by decreasing
    priority (ties: lower index first), keep one unless it lies within ``radius`` of a kept one
    (the 4 m / 32 px rule; :func:`mmn.mining.greedy_suppression`)."""
    name = _name(fn, "greedy_suppression")
    ref = "mmn.mining.greedy_suppression"
    g = np.random.default_rng(5)
    line = np.c_[np.arange(6) * 3.0, np.zeros(6)]
    cases = [("points 3 m apart on a line, 4 m radius", line, np.array([1, 5, 2, 8, 3, 0.5]), 4.0),
             ("3D keypoints in a 30 m submap, 4 m radius", g.uniform(0, 30, (60, 3)), g.random(60), 4.0),
             ("SIFT keypoints in an image, 32 px radius", g.uniform(0, 320, (80, 2)), g.random(80), 32.0),
             ("equal priorities: the lower index wins", line, np.ones(6), 4.0)]
    for case, pos, prio, radius in cases:
        inputs = f"positions = {_fmt(pos)}, priority = {_fmt(prio)}, radius = {radius}"
        got = _call(fn, name, case, (pos.copy(), prio.copy(), radius), inputs=inputs)
        expected = greedy_suppression(pos, prio, radius)

        def hint(got_mask, expected=expected, pos=pos, prio=prio, radius=radius):
            from scipy.spatial.distance import cdist

            if got_mask.shape != expected.shape:
                return None
            d = cdist(pos, pos)
            np.fill_diagonal(d, np.inf)
            local_max = np.array([all(prio[i] >= prio[j] for j in np.flatnonzero(d[i] <= radius)) for i in range(len(pos))])
            if np.array_equal(got_mask.astype(bool), local_max):
                return ("you kept the local maxima; greedy suppression is sequential: a point removed by a "
                        "stronger one no longer removes others")
            return "sort by decreasing priority (np.lexsort((index, -priority))), keep, then remove everything within radius"
        got_a = _as_array(name, case, got, "the mask")
        _compare(name, case, inputs, got_a.astype(bool).astype(float) if got_a.shape == expected.shape else got_a,
                 expected.astype(float), ref, "the keep mask", exact=True, hint=hint)
    _passed(name, len(cases), ref)


# ============================================================================ 04: training
def check_soft_margin_triplet_loss(fn: Callable) -> None:
    """``fn(p, q_pos, q_neg, alpha)`` (torch tensors (B, D)) -> the scalar loss
    ``mean ln(1 + exp(alpha (d_pos - d_neg)))`` with Euclidean distances (paper Eq. 1); it must be
    differentiable (same gradients as :func:`mmn.network.triplet_loss`)."""
    import torch

    name = _name(fn, "soft_margin_triplet_loss")
    ref = "mmn.network.triplet_loss"
    gen = torch.Generator().manual_seed(0)

    def unit(b, d):
        x = torch.randn(b, d, generator=gen, dtype=torch.float64)
        return x / x.norm(dim=1, keepdim=True)

    p = unit(8, 16)
    cases = [("8 triplets of unit descriptors, alpha = 5", p, unit(8, 16), unit(8, 16), 5.0),
             ("positives close to the anchors", p, (p + 0.05 * unit(8, 16)), unit(8, 16), 5.0),
             ("alpha = 1, 128-D", unit(32, 128), unit(32, 128), unit(32, 128), 1.0),
             ("descriptors far apart (not normalised): exp overflows", 1000 * unit(4, 8), -1000 * unit(4, 8), 0.1 * unit(4, 8), 5.0)]
    for case, a, qp, qn, alpha in cases:
        inputs = f"p, q_pos, q_neg of shape {tuple(a.shape)} (float64), alpha = {alpha}"
        args = [t.clone().requires_grad_(True) for t in (a, qp, qn)]
        try:
            got = fn(*args, alpha=alpha)
        except NotImplementedError:
            raise NotAttempted(f"{name} is not written yet: it raises NotImplementedError. Replace "
                               "'raise NotImplementedError()' in its cell with your code.") from None
        except Exception as e:  # noqa: BLE001
            raise ExerciseFailed(f"{name} raised {type(e).__name__}: {e}\n  case:     {case}\n  input:    {inputs}") from e
        ref_args = [t.clone().requires_grad_(True) for t in (a, qp, qn)]
        expected, d_pos, d_neg = triplet_loss(*ref_args, alpha=alpha)
        if not isinstance(got, torch.Tensor):
            raise ExerciseFailed(f"{name} should return a torch tensor (so that training can "
                                 f"backpropagate through it), got {type(got).__name__}")
        if got.numel() != 1:
            raise ExerciseFailed(f"{name} should return one number (the mean over the batch), got a "
                                 f"tensor of shape {tuple(got.shape)}\n  hint:     take .mean() over the triplets")

        def hint(g_val, d_pos=d_pos.detach(), d_neg=d_neg.detach(), alpha=alpha):
            v = float(np.asarray(g_val).reshape(-1)[0])
            sq = torch.nn.functional.softplus(alpha * (d_pos ** 2 - d_neg ** 2)).mean().item()
            if not np.isfinite(v):
                return "ln(1 + exp(x)) overflows for large x: use torch.nn.functional.softplus(x)"
            if np.isclose(v, sq, rtol=1e-6):
                return "use the Euclidean distance ||p - q||, not its square"
            if np.isclose(v, torch.nn.functional.softplus(alpha * (d_pos - d_neg)).sum().item(), rtol=1e-6):
                return "average over the triplets (mean), do not sum"
            if np.isclose(v, torch.nn.functional.softplus(alpha * (d_neg - d_pos)).mean().item(), rtol=1e-6):
                return "d = d_pos - d_neg: the loss must grow when the positive is FARTHER than the negative"
            return "L = mean over triplets of ln(1 + exp(alpha * (||p - q_pos|| - ||p - q_neg||)))"
        _compare(name, case, inputs, got.detach().reshape(()), expected.detach().numpy(), ref, "the loss",
                 atol=1e-9, rtol=1e-7, hint=hint)
        if not got.requires_grad:
            raise ExerciseFailed(f"{name}: the loss carries no gradient (case {case!r})\n  hint:     compute "
                                 "it with torch operations only (no .item(), .numpy() or float())")
        got.backward()
        expected.backward()
        for label, mine, theirs in zip(("p", "q_pos", "q_neg"), args, ref_args):
            gm = mine.grad if mine.grad is not None else torch.zeros_like(theirs.grad)
            _compare(name, case, inputs, gm.numpy(), theirs.grad.numpy(), ref, f"the gradient w.r.t. {label}",
                     atol=1e-7, rtol=1e-6, hint="compute the loss from the inputs with torch operations only")
    _passed(name, len(cases), ref, " (values and gradients)")


# =========================================================================== 05: retrieval
def check_recall_at_k(fn: Callable) -> None:
    """``fn(query (N, D), database (M, D), true_index (N,), ks)`` -> ``{k: share of queries whose
    true database row is among their k nearest}`` (:func:`mmn.retrieval.recall_at_k`)."""
    name = _name(fn, "recall_at_k")
    ref = "mmn.retrieval.recall_at_k"
    g = np.random.default_rng(7)
    db = g.normal(size=(50, 16))
    true = g.integers(0, 50, 40)
    cases = [("perfect descriptors (queries = their true rows)", db[true], db, true, (1, 5)),
             ("noisy descriptors", db[true] + g.normal(0, 0.8, (40, 16)), db, true, (1, 2, 5, 10)),
             ("random descriptors", g.normal(size=(40, 16)), db, true, (1, 5, 25)),
             ("k larger than the database", g.normal(size=(5, 4)), g.normal(size=(3, 4)), np.array([0, 1, 2, 0, 1]), (1, 3, 10))]
    for case, q, d, t, ks in cases:
        inputs = f"query {q.shape}, database {d.shape}, true_index = {_fmt(t)}, ks = {ks}"
        got = _call(fn, name, case, (q.copy(), d.copy(), t.copy(), ks), inputs=inputs)
        expected = recall_at_k(q, d, t, ks)
        if not isinstance(got, dict) or sorted(int(k) for k in got) != sorted(ks):
            _fail(name, case, inputs, expected, got, ref, "should return a dict {k: recall} with one entry per k")
        got_v = np.array([float(got[k]) for k in ks])
        exp_v = np.array([expected[k] for k in ks])

        def hint(gv, q=q, d=d, t=t, ks=ks):
            far = np.argsort(-pairwise_sq_distances(q, d), axis=1)
            wrong = np.array([np.mean([t[i] in far[i, :k] for i in range(len(t))]) for k in ks])
            if np.allclose(gv, wrong):
                return "you took the k FARTHEST rows: sort the distances in increasing order"
            if np.all(gv > 1) or np.all(gv[exp_v > 0] > 1):
                return "return a share (a number in [0, 1]), not a count"
            return "recall@k = mean over queries of [true row among the k nearest database rows]"
        _compare(name, case, inputs, got_v, exp_v, ref, f"recall at k = {list(ks)}", atol=1e-12, hint=hint)
    _passed(name, len(cases), ref)


# ======================================================================== 06: localisation
def check_pose_errors(fn: Callable) -> None:
    """``fn(T_est (4, 4), T_true (4, 4))`` -> ``(translation error m, rotation error degrees)``: the
    distance between the positions and the geodesic angle of ``R_est^T R_true``
    (:func:`mmn.localize.translation_error`, :func:`mmn.localize.rotation_error_deg`)."""
    name = _name(fn, "pose_errors")
    ref = "mmn.localize.translation_error / rotation_error_deg"
    g = np.random.default_rng(8)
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


# ==================================================================== 07: failure analysis
def precision_by_class(class_ids: np.ndarray, correct: np.ndarray) -> dict[str, float]:
    """Share of correct items per semantic class present (names from :data:`mmn.classes.NAMES`,
    ``"unknown"`` for 255): the reference of :func:`check_precision_by_class`."""
    ids = np.asarray(class_ids, np.int64)
    ok = np.asarray(correct, bool)
    out = {}
    for c in np.unique(ids):
        out["unknown" if c == UNKNOWN else NAMES[c]] = float(ok[ids == c].mean())
    return out


def check_precision_by_class(fn: Callable) -> None:
    """``fn(class_ids (N,), correct (N,) bool)`` -> ``{class name: share correct}`` for every class
    present (``mmn.classes.NAMES``; 255 is ``"unknown"``)."""
    name = _name(fn, "precision_by_class")
    ref = "mmn.exercises.precision_by_class (the definition)"
    g = np.random.default_rng(9)
    few = np.array([ID["wall"], ID["wall"], ID["tree_crown"], ID["window"], ID["tree_crown"], ID["wall"]])
    many = g.choice([ID["wall"], ID["window"], ID["pole"], ID["car"], ID["tree_crown"], UNKNOWN], 300)
    cases = [("six matches", few, np.array([True, False, False, True, False, True])),
             ("300 matches, trees mostly wrong", many, np.where(many == ID["tree_crown"], g.random(300) < 0.2, g.random(300) < 0.7)),
             ("every match correct", many[:40], np.ones(40, bool))]
    for case, ids, ok in cases:
        inputs = f"class_ids = {_fmt(ids)}, correct = {_fmt(ok)}"
        got = _call(fn, name, case, (ids.copy(), ok.copy()), inputs=inputs)
        expected = precision_by_class(ids, ok)
        if not isinstance(got, dict) or set(got) != set(expected):
            _fail(name, case, inputs, expected, got, ref,
                  f"should return a dict with exactly the classes present: {sorted(expected)}",
                  "use mmn.classes.NAMES[id] for the names and 'unknown' for 255")
        keys = sorted(expected)

        def hint(gv, ids=ids, ok=ok, keys=keys):
            share = {("unknown" if c == UNKNOWN else NAMES[c]): float(np.mean((ids == c) & ok)) for c in np.unique(ids)}
            if np.allclose(gv, [share[k] for k in keys]):
                return "divide by the number of matches OF THAT CLASS, not by all matches"
            return "precision of class c = correct matches on c / matches on c"
        _compare(name, case, inputs, np.array([float(got[k]) for k in keys]), np.array([expected[k] for k in keys]),
                 ref, f"precision of {keys}", atol=1e-12, hint=hint)
    _passed(name, len(cases), ref)


#: grade_id prefix -> the checkers, for ``list`` and the documentation.
CHECKERS = {
    "se3_from_xyzrpy": check_se3_from_xyzrpy, "project_points": check_project_points,
    "submap_ids": check_submap_ids, "iss_saliency": check_iss_saliency, "iss_non_max": check_iss_non_max,
    "match_tracks": check_match_tracks, "greedy_suppression": check_greedy_suppression,
    "soft_margin_triplet_loss": check_soft_margin_triplet_loss, "recall_at_k": check_recall_at_k,
    "pose_errors": check_pose_errors, "precision_by_class": check_precision_by_class,
}


# ============================================================================ notebook cells
def nbgrader_metadata(role: str, grade_id: str, points: int = 1) -> dict:
    """nbgrader cell metadata of an exercise cell (schema 3)."""
    if role not in ROLES:
        raise ConfigError(f"role must be one of {ROLES}, got {role!r}")
    if not re.fullmatch(r"[A-Za-z0-9_\-]+", grade_id):
        raise ConfigError(f"grade_id {grade_id!r}: use letters, digits, '-' and '_' only")
    md = {"grade": role == "check", "solution": role == "solution", "locked": role != "solution",
          "schema_version": NBGRADER_SCHEMA_VERSION, "grade_id": grade_id, "task": False}
    if role == "check":
        md["points"] = points
    return md


def cell_role(cell) -> tuple[str | None, str | None]:
    """``(exercise id, role)`` of a cell from its ``mmn`` metadata, or from nbgrader's alone."""
    m = cell.get("metadata", {}).get("mmn", {})
    if m.get("exercise"):
        return m["exercise"], m.get("role")
    nb = cell.get("metadata", {}).get("nbgrader", {})
    if nb.get("solution"):
        return nb.get("grade_id"), "solution"
    if nb.get("grade"):
        return nb.get("grade_id"), "check"
    return None, None


def _source(cell) -> str:
    s = cell.get("source", "")
    return "".join(s) if isinstance(s, list) else s


def replace_solution_regions(source: str, code: bool = True, where: str = "") -> tuple[str, bool]:
    """nbgrader's ClearSolutions on one cell: every region from a line containing ``BEGIN SOLUTION``
    to one containing ``END SOLUTION`` (markers included) becomes the stub, indented like the BEGIN
    line; ``BEGIN HIDDEN TESTS`` regions are removed (ClearHiddenTests). Returns the new source and
    whether anything was replaced."""
    stub = (CODE_STUB if code else TEXT_STUB).split("\n")
    out: list[str] = []
    in_solution = in_hidden = replaced = False
    for line in source.split("\n"):
        if BEGIN_DELIMITER in line:
            if in_solution:
                raise DataFormatError(f"{where}nested '{BEGIN_SOLUTION}'")
            in_solution = replaced = True
            indent = re.match(r"\s*", line).group(0)
            out.extend(indent + s for s in stub)
        elif END_DELIMITER in line:
            if not in_solution:
                raise DataFormatError(f"{where}'{END_SOLUTION}' without '{BEGIN_SOLUTION}'")
            in_solution = False
        elif BEGIN_HIDDEN in line:
            in_hidden = replaced = True
        elif END_HIDDEN in line:
            in_hidden = False
        elif not in_solution and not in_hidden:
            out.append(line)
    if in_solution:
        raise DataFormatError(f"{where}'{BEGIN_SOLUTION}' without '{END_SOLUTION}' (nbgrader treats every "
                              f"line containing '{BEGIN_DELIMITER}' as a marker)")
    if in_hidden:
        raise DataFormatError(f"{where}'{BEGIN_HIDDEN}' without '{END_HIDDEN}'")
    return "\n".join(out), replaced


def strip_notebook(nb, path: str | os.PathLike = "notebook"):
    """A student copy of a notebook (``nbformat.NotebookNode``; the input is not modified) and the
    number of cells changed. Metadata is kept (nbgrader's included); when anything was replaced,
    every output and execution count is cleared (the outputs would show the solutions' results)."""
    nb = copy.deepcopy(nb)
    changed = 0
    for i, cell in enumerate(nb.cells):
        if cell.cell_type not in ("code", "markdown"):
            continue
        src = _source(cell)
        new, replaced = replace_solution_regions(src, cell.cell_type == "code", where=f"{path}: cell {i}: ")
        if replaced:
            cell.source = new
            changed += 1
    if changed:
        for cell in nb.cells:
            if cell.cell_type == "code":
                cell.outputs = []
                cell.execution_count = None
                cell.get("metadata", {}).pop("execution", None)
    return nb, changed


def _read_notebook(path: Path):
    import nbformat

    if not path.exists():
        raise MissingFileError("notebook not found", path)
    try:
        return nbformat.read(path, as_version=4)
    except Exception as e:  # noqa: BLE001 - nbformat raises several kinds
        raise DataFormatError(f"not a readable notebook ({e})", path) from e


def _notebook_paths(items: Iterable[str | os.PathLike]) -> list[Path]:
    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            paths.extend(sorted(q for q in p.glob("*.ipynb") if not q.name.startswith(".")))
        elif p.suffix == ".ipynb":
            if not p.exists():
                raise MissingFileError("notebook not found", p)
            paths.append(p)
        else:
            raise ConfigError(f"{p}: not a notebook (.ipynb) or a folder of notebooks")
    if not paths:
        raise MissingFileError("no notebooks found in " + ", ".join(map(str, items)))
    return paths


def strip(notebooks: Iterable[str | os.PathLike], out_dir: str | os.PathLike) -> list[dict]:
    """Write student copies of notebooks (files or folders of ``*.ipynb``) into ``out_dir``.

    Notebooks without exercises are copied unchanged. Refuses to write over a source notebook.
    Returns one ``{"notebook", "output", "exercises", "cells_stripped"}`` per notebook.
    """
    import nbformat

    out = Path(out_dir)
    paths = _notebook_paths(notebooks)
    for p in paths:
        if (out / p.name).resolve() == p.resolve():
            raise ConfigError(f"--out {out} would overwrite the source notebook {p}: choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for p in paths:
        nb = _read_notebook(p)
        stripped, changed = strip_notebook(nb, p)
        with atomic_path(out / p.name) as tmp:
            nbformat.write(stripped, str(tmp))
        rows.append({"notebook": str(p), "output": str(out / p.name), "exercises": len(list_exercises(nb)),
                     "cells_stripped": changed})
    return rows


def list_exercises(nb) -> list[dict]:
    """The exercises of a notebook in order: ``{"id", "title", "solution", "check", "prompt"}`` with
    cell indices (None where a role is missing)."""
    found: dict[str, dict] = {}
    for i, cell in enumerate(nb.cells):
        ex, role = cell_role(cell)
        if ex is None or role not in ROLES:
            continue
        key = ex[:-len("-check")] if role == "check" and ex.endswith("-check") and ex[:-6] in found else ex
        e = found.setdefault(key, {"id": key, "title": "", "prompt": None, "solution": None, "check": None})
        e[role] = i
        if role == "prompt" and not e["title"]:
            first = next((ln for ln in _source(cell).splitlines() if ln.strip()), "")
            e["title"] = first.lstrip("#").strip()
    return list(found.values())


# ================================================================================ checking
@dataclass
class ExerciseResult:
    id: str
    title: str
    passed: bool
    status: str                  # "passed", "failed", "not attempted", "error in the solution cell", "not run"
    message: str = ""


@dataclass
class NotebookReport:
    notebook: str
    preset: str | None
    exercises: list[ExerciseResult] = field(default_factory=list)
    other_errors: list[dict] = field(default_factory=list)    # {"cell", "ename", "evalue"}
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(e.passed for e in self.exercises) and not self.other_errors

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d

    def format(self) -> str:
        n_pass = sum(e.passed for e in self.exercises)
        lines = [f"{self.notebook} (preset {self.preset or 'default'}, {self.seconds:.0f} s): "
                 f"{n_pass} of {len(self.exercises)} exercises passed"]
        for e in self.exercises:
            mark = "✓" if e.passed else "✗"
            lines.append(f"  {mark} {e.id:<24} {e.status:<14} {e.title}")
            if not e.passed and e.message:
                lines.extend("      " + ln for ln in e.message.splitlines()[:14])
        if self.other_errors:
            lines.append(f"  {len(self.other_errors)} other cell(s) raised an error:")
            for err in self.other_errors:
                lines.append(f"    cell {err['cell']}: {err['ename']}: {err['evalue'].splitlines()[0] if err['evalue'] else ''}")
        else:
            lines.append("  every other cell ran")
        return "\n".join(lines)


def cell_errors(nb) -> dict[int, dict]:
    """``{cell index: {"ename", "evalue"}}`` of the code cells of an executed notebook that raised."""
    errs = {}
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                errs[i] = {"cell": i, "ename": out.get("ename", ""), "evalue": out.get("evalue", "")}
                break
    return errs


def execute_notebook(nb, cwd: str | os.PathLike, timeout: int = 600, kernel_name: str | None = None,
                     env: dict | None = None):
    """Execute every cell (errors are recorded in the cells' outputs, execution goes on; a cell that
    times out is interrupted). Returns the executed notebook."""
    from nbclient import NotebookClient

    nb = copy.deepcopy(nb)
    kwargs = {"kernel_name": kernel_name} if kernel_name else {}
    client = NotebookClient(nb, timeout=timeout, allow_errors=True, interrupt_on_timeout=True,
                            resources={"metadata": {"path": str(cwd)}}, **kwargs)
    with temporary_environ(env):         # the kernel inherits this process's environment
        client.execute()
    return nb


def grade_executed(nb, notebook: str = "notebook", preset: str | None = None) -> NotebookReport:
    """Pair an executed notebook's exercise cells with their errors: the report of :func:`check_notebook`."""
    errs = cell_errors(nb)
    report = NotebookReport(notebook, preset)
    exercise_cells = set()
    for e in list_exercises(nb):
        cells = [e[r] for r in ROLES if e[r] is not None]
        exercise_cells.update(cells)
        sol, chk = e["solution"], e["check"]
        ran = chk is not None and nb.cells[chk].get("execution_count") is not None
        if sol is not None and sol in errs:
            err = errs[sol]
            status = "not attempted" if err["ename"] == "NotImplementedError" else "error in the solution cell"
            res = ExerciseResult(e["id"], e["title"], False, status, f"{err['ename']}: {err['evalue']}")
        elif chk is None:
            res = ExerciseResult(e["id"], e["title"], False, "no check cell", "")
        elif chk in errs:
            err = errs[chk]
            status = "not attempted" if err["ename"] in ("NotAttempted", "NotImplementedError") else "failed"
            res = ExerciseResult(e["id"], e["title"], False, status, f"{err['ename']}: {err['evalue']}")
        elif not ran:
            res = ExerciseResult(e["id"], e["title"], False, "not run", "the check cell did not run")
        else:
            text = "".join(o.get("text", "") for o in nb.cells[chk].get("outputs", []) if o.get("output_type") == "stream")
            res = ExerciseResult(e["id"], e["title"], True, "passed", text.strip())
        report.exercises.append(res)
    report.other_errors = [v for k, v in sorted(errs.items()) if k not in exercise_cells]
    return report


def check_notebook(path: str | os.PathLike, timeout: int = 600, preset: str | None = None,
                   kernel_name: str | None = None, output: str | os.PathLike | None = None) -> NotebookReport:
    """Execute a (student's) notebook and report each exercise as passed or failed.

    ``preset`` sets ``MMN_PRESET`` for the kernel (else the environment's value, else the
    notebook's default). ``output`` saves the executed notebook.
    """
    import time

    import nbformat

    path = Path(path)
    nb = _read_notebook(path)
    env = {"MMN_PRESET": preset} if preset else {}
    t0 = time.perf_counter()
    executed = execute_notebook(nb, path.parent.resolve(), timeout, kernel_name, env)
    report = grade_executed(executed, str(path), preset or os.environ.get("MMN_PRESET"))
    report.seconds = time.perf_counter() - t0
    if output:
        with atomic_path(output) as tmp:
            nbformat.write(executed, str(tmp))
    return report


# ===================================================================================== CLI
def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    p = argparse.ArgumentParser(
        prog=prog or "python -m mmn.exercises",
        description="Exercises of the notebooks: student copies and grading runs.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("strip", help="write student copies (solutions replaced by raise NotImplementedError())")
    s.add_argument("notebooks", nargs="+", help="notebooks or folders of notebooks (e.g. notebooks)")
    s.add_argument("--out", required=True, help="folder for the student copies (not the source folder)")
    c = sub.add_parser("check", help="execute notebooks and report each exercise as passed or failed")
    c.add_argument("notebooks", nargs="+", help="notebooks (or folders) to execute and grade")
    c.add_argument("--timeout", type=int, default=600, help="seconds per cell (default 600)")
    c.add_argument("--preset", default=None, help="MMN_PRESET for the kernel (default: the environment's)")
    c.add_argument("--kernel", default=None, help="Jupyter kernel name (default: the notebook's)")
    c.add_argument("--output", default=None, help="save the executed notebook here (one notebook only)")
    c.add_argument("--json", default=None, help="write the reports as JSON to this file")
    ls = sub.add_parser("list", help="list the exercises of notebooks")
    ls.add_argument("notebooks", nargs="+")
    a = p.parse_args(argv)

    if a.command == "strip":
        rows = strip(a.notebooks, a.out)
        for r in rows:
            what = (f"{r['exercises']} exercises, {r['cells_stripped']} cells stripped" if r["cells_stripped"]
                    else "no exercises: copied unchanged")
            print(f"{r['notebook']} -> {r['output']} ({what})")
        return 0
    if a.command == "list":
        for path in _notebook_paths(a.notebooks):
            nb = _read_notebook(path)
            print(path)
            for e in list_exercises(nb):
                print(f"  {e['id']:<24} cells {e['prompt']}/{e['solution']}/{e['check']}  {e['title']}")
        return 0
    paths = _notebook_paths(a.notebooks)
    if a.output and len(paths) != 1:
        raise ConfigError("--output needs exactly one notebook")
    reports = []
    for path in paths:
        rep = check_notebook(path, a.timeout, a.preset, a.kernel, a.output)
        print(rep.format(), flush=True)
        reports.append(rep)
    if a.json:
        write_json_atomic(a.json, [r.to_dict() for r in reports])
    return 0 if all(r.ok for r in reports) else 1


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "exercises"))
