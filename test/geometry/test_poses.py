import math

import numpy as np
import pytest

from hi2gsloc_ros.geometry import poses as g


def random_rotation(rng):
    q = rng.normal(size=4)
    return g.quat_to_rotmat(q)


def test_quat_roundtrip_and_orthonormal():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = g.quat_normalize(rng.normal(size=4))
        R = g.quat_to_rotmat(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(g.rotmat_to_quat(R), q, atol=1e-12)


def test_quat_multiply_matches_matrix_product():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=4), rng.normal(size=4)
    np.testing.assert_allclose(
        g.quat_to_rotmat(g.quat_multiply(a, b)), g.quat_to_rotmat(a) @ g.quat_to_rotmat(b), atol=1e-12
    )


def test_rotation_about_z_by_90_degrees():
    q = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(g.quat_to_rotmat(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_rotation_angle_clamped_trace():
    R = g.axis_angle_to_rotmat(np.array([0, 0, math.radians(30)]))
    assert g.rotation_angle_deg(R, np.eye(3)) == pytest.approx(30.0)
    # identical rotations whose trace rounds above 3 must give exactly 0, not NaN
    assert g.rotation_angle_deg(np.eye(3) * (1 + 1e-15), np.eye(3)) == 0.0
    R180 = g.axis_angle_to_rotmat(np.array([math.pi, 0, 0]))
    assert g.rotation_angle_deg(R180, np.eye(3)) == pytest.approx(180.0)


def test_pose_inverse_and_errors():
    rng = np.random.default_rng(2)
    T = g.make_pose(random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(T @ g.invert_pose(T), np.eye(4), atol=1e-12)
    T2 = T.copy()
    # move the camera centre by 0.3 m along world x
    c = g.camera_center(T) + [0.3, 0, 0]
    T2[:3, 3] = -T2[:3, :3] @ c
    te, ae = g.pose_errors(T2, T)
    assert te == pytest.approx(0.3)
    assert ae == pytest.approx(0.0, abs=1e-6)


def test_look_at_nadir():
    T = g.look_at([10, 20, 100], [10, 20, 0], up=[0, 1, 0])
    np.testing.assert_allclose(g.camera_center(T), [10, 20, 100], atol=1e-12)
    # optical z points down, image top (−y) points north
    R_wc = T[:3, :3].T
    np.testing.assert_allclose(R_wc[:, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(-R_wc[:, 1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R_wc[:, 0], [1, 0, 0], atol=1e-12)


def test_quat_rejects_zero_and_nan():
    with pytest.raises(ValueError, match="finite and non-zero"):
        g.quat_normalize(np.zeros(4))
    with pytest.raises(ValueError, match="finite and non-zero"):
        g.quat_normalize(np.array([np.nan, 0, 0, 1]))
