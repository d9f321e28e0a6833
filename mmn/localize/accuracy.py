"""Pose errors and success gates: translation error (m), geodesic rotation error (degrees), the
authors' Euler-angle-norm measure (for comparison with their numbers), and :func:`within_gate`.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_angle, rpy_from_rotation


#: Success gates (translation m, rotation degrees); the first is the paper's (Sattler et al.).
PAPER_GATE = (10.0, 45.0)
GATES = (PAPER_GATE, (5.0, 10.0), (2.0, 5.0), (0.5, 2.0))
#: The authors' rotation gate: 0.8 rad on the norm of the Euler angles of R_pred^T R_gt.
AUTHORS_EULER_GATE_RAD = 0.8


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
