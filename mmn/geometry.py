"""Rigid-body geometry shared by every stage: SE3 from ``x y z roll pitch yaw``, quaternions, slerp.

Conventions (those of the Oxford RobotCar SDK):

* ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; a pose ``T`` maps points of the child frame into the parent:
  ``p_parent = T @ p_child``.
* Frames are right-handed; the INS world frame is (northing, easting, down), the vehicle frame
  x forward, y right, z down.
* Quaternions are ``(w, x, y, z)`` with ``w >= 0``.

Everything is vectorised over leading dimensions and never modifies its arguments.
"""

from __future__ import annotations

import numpy as np


def rotation_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Rz(yaw) Ry(pitch) Rx(roll)`` for ``rpy`` of shape (..., 3)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(rpy.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def rpy_from_rotation(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_rpy` (pitch in [-pi/2, pi/2]); shape (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def se3_from_xyzrpy(xyzrpy) -> np.ndarray:
    """4x4 poses from ``(..., 6)`` arrays ``x y z roll pitch yaw``."""
    xyzrpy = np.asarray(xyzrpy, dtype=np.float64)
    if xyzrpy.shape[-1] != 6:
        raise ValueError(f"expected (..., 6) x y z roll pitch yaw, got shape {xyzrpy.shape}")
    T = np.zeros(xyzrpy.shape[:-1] + (4, 4))
    T[..., :3, :3] = rotation_from_rpy(xyzrpy[..., 3:])
    T[..., :3, 3] = xyzrpy[..., :3]
    T[..., 3, 3] = 1.0
    return T


def xyzrpy_from_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`se3_from_xyzrpy`; shape (..., 6)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], rpy_from_rotation(T[..., :3, :3])], axis=-1)


#: The RobotCar mono cameras' intrinsics idealised for synthetic frames (fx = fy = 400 at
#: 1024 x 1024, principal point at the centre); :func:`scale_intrinsics` gives other sizes.
ROBOTCAR_MONO_K = np.array([[400.0, 0.0, 512.0], [0.0, 400.0, 512.0], [0.0, 0.0, 1.0]])
ROBOTCAR_MONO_SIZE = (1024, 1024)   # (height, width)


def scale_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """``K`` of the same lens on an image ``factor`` times as large (focal lengths and principal
    point scale; the last row stays).

    Example:
        >>> scale_intrinsics(ROBOTCAR_MONO_K, 288 / 1024)[0]
        array([112.5,   0. , 144. ])
    """
    K = np.array(K, dtype=np.float64)
    K[:2] *= float(factor)
    return K


def project_pinhole(points_image: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of image-frame points (x right, y down, z forward).

    Args:
        points_image: (N, 3) points in the image frame.
        K: (3, 3) intrinsics (no skew).

    Returns:
        ``(uv (N, 2), z (N,))``: pixel coordinates ``(x/z fx + cx, y/z fy + cy)`` and the depth
        along the optical axis. Points at or behind ``z = 0`` get inf or NaN pixels: the caller
        decides which depths count (every caller masks with its own rule).

    Example:
        >>> project_pinhole(np.array([[1.0, -1.0, 4.0]]), ROBOTCAR_MONO_K)[0]
        array([[612., 412.]])
    """
    q = np.asarray(points_image, np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"points_image must be (N, 3), got {q.shape}")
    K = np.asarray(K, np.float64)
    z = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = q[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms of shape (..., 4, 4), using the rotation's transpose."""
    T = np.asarray(T, dtype=np.float64)
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    Ti[..., 3, 3] = 1.0
    return Ti


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one 4x4 transform to points of shape (N, 3)."""
    T = np.asarray(T, dtype=np.float64)
    points = np.asarray(points)
    return points @ T[:3, :3].T + T[:3, 3]


def make_se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------------- quaternions
def quat_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z)``, ``w >= 0``, from rotations (..., 3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    # Pick, per matrix, the numerically largest of the four candidate components.
    cand = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((R.shape[0], 4))
    m = k == 0
    s = np.sqrt(1.0 + tr[m]) * 2
    q[m] = np.stack([0.25 * s, (R[m, 2, 1] - R[m, 1, 2]) / s, (R[m, 0, 2] - R[m, 2, 0]) / s,
                     (R[m, 1, 0] - R[m, 0, 1]) / s], axis=1)
    m = k == 1
    s = np.sqrt(1.0 + R[m, 0, 0] - R[m, 1, 1] - R[m, 2, 2]) * 2
    q[m] = np.stack([(R[m, 2, 1] - R[m, 1, 2]) / s, 0.25 * s, (R[m, 0, 1] + R[m, 1, 0]) / s,
                     (R[m, 0, 2] + R[m, 2, 0]) / s], axis=1)
    m = k == 2
    s = np.sqrt(1.0 + R[m, 1, 1] - R[m, 0, 0] - R[m, 2, 2]) * 2
    q[m] = np.stack([(R[m, 0, 2] - R[m, 2, 0]) / s, (R[m, 0, 1] + R[m, 1, 0]) / s, 0.25 * s,
                     (R[m, 1, 2] + R[m, 2, 1]) / s], axis=1)
    m = k == 3
    s = np.sqrt(1.0 + R[m, 2, 2] - R[m, 0, 0] - R[m, 1, 1]) * 2
    q[m] = np.stack([(R[m, 1, 0] - R[m, 0, 1]) / s, (R[m, 0, 2] + R[m, 2, 0]) / s,
                     (R[m, 1, 2] + R[m, 2, 1]) / s, 0.25 * s], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(shape + (4,))


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions ``(w, x, y, z)`` of shape (..., 4) (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between quaternions (..., 4) at fractions ``t`` (...)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64).copy()
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # take the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# ------------------------------------------------------------------------------- axis and angle
def rotation_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for rotation vectors (..., 3) (axis times angle in radians)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(rotvec, axis=-1)
    safe = np.where(theta < 1e-12, 1.0, theta)
    k = rotvec / safe[..., None]
    K = np.zeros(rotvec.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = np.sin(theta)[..., None, None], np.cos(theta)[..., None, None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + s * K + (1 - c) * (K @ K)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (radians) of rotations (..., 3, 3), robust near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    # arctan2 of |axis| and cos is accurate over the whole range, unlike arccos near 0.
    s = 0.5 * np.linalg.norm(np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                                       R[..., 1, 0] - R[..., 0, 1]], axis=-1), axis=-1)
    return np.arctan2(s, np.clip(c, -1.0, 1.0))
