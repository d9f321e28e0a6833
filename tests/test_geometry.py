import numpy as np
import pytest

from mmn import geometry as g


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_rpy_matches_explicit_product(rng):
    r, p, y = rng.uniform(-1, 1, 3)
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(g.rotation_from_rpy([r, p, y]), Rz @ Ry @ Rx, atol=1e-15)


def test_se3_round_trip(rng):
    x = np.concatenate([rng.normal(size=(100, 3)) * 50, rng.uniform(-1.5, 1.5, (100, 3))], 1)
    np.testing.assert_allclose(g.xyzrpy_from_se3(g.se3_from_xyzrpy(x)), x, atol=1e-12)


def test_invert_and_transform(rng):
    T = g.se3_from_xyzrpy(np.concatenate([rng.normal(size=3) * 10, rng.uniform(-1, 1, 3)]))
    np.testing.assert_allclose(g.invert_se3(T) @ T, np.eye(4), atol=1e-12)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(g.transform_points(g.invert_se3(T), g.transform_points(T, p)), p,
                               atol=1e-12)


def test_quaternion_round_trip_including_near_pi(rng):
    R = g.rotation_from_rpy(rng.uniform(-3, 3, (200, 3)))
    R[0] = g.rotation_from_axis_angle(np.array([0, 0, np.pi - 1e-9]))
    q = g.quat_from_rotation(R)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(g.rotation_from_quat(q), R, atol=1e-9)


def test_slerp_halfway_is_half_angle():
    q0 = g.quat_from_rotation(np.eye(3))
    q1 = g.quat_from_rotation(g.rotation_from_axis_angle(np.array([0, 0, 1.2])))
    mid = g.rotation_from_quat(g.slerp(q0, q1, 0.5))
    np.testing.assert_allclose(mid, g.rotation_from_axis_angle(np.array([0, 0, 0.6])), atol=1e-12)
    # Endpoints, and the short way round for antipodal representations.
    np.testing.assert_allclose(g.slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(g.rotation_from_quat(g.slerp(q0, -q1, 1.0)), g.rotation_from_quat(q1),
                               atol=1e-12)


def test_rotation_angle(rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    for ang in (0.0, 1e-7, 0.3, 2.0, np.pi - 1e-6):
        assert g.rotation_angle(g.rotation_from_axis_angle(axis * ang)) == pytest.approx(ang, abs=1e-9)


def test_pinhole_projection_and_scaled_intrinsics():
    K = g.scale_intrinsics(g.ROBOTCAR_MONO_K, 288 / 1024)
    np.testing.assert_allclose(K, [[112.5, 0, 144], [0, 112.5, 144], [0, 0, 1]])
    assert g.ROBOTCAR_MONO_K[0, 0] == 400.0                          # the constant is not changed
    rng = np.random.default_rng(0)
    X = rng.uniform([-5, -5, 1], [5, 5, 30], (50, 3))
    uv, z = g.project_pinhole(X, K)
    np.testing.assert_array_equal(z, X[:, 2])
    h = (K @ X.T).T                                                # the homogeneous projection
    np.testing.assert_allclose(uv, h[:, :2] / h[:, 2:], rtol=1e-12)
    uv0, _ = g.project_pinhole(np.array([[1.0, 1.0, 0.0]]), K)     # on the camera plane: not finite
    assert not np.isfinite(uv0).any()
    with pytest.raises(ValueError):
        g.project_pinhole(np.zeros((3, 2)), K)
