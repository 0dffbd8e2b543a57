import math

import numpy as np
import pytest

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, camera_center, invert_pose, look_at, make_pose
from hi2gsloc_ros.localize.gate import (
    CONFIDENCE_RADIUS_DEG,
    CONFIDENCE_RADIUS_GSD,
    consistency_gate,
    covariance_confidence,
    pose_confidence,
    pose_covariance,
    reprojection_jacobian,
)
from hi2gsloc_ros.localize.pnp import solve_pnp_ransac
from hi2gsloc_ros.localize.result import StageEstimate

CAM = PinholeCamera(300.0, 300.0, 160.0, 120.0, 320, 240)
T0 = look_at(np.array([0.0, 0.0, 40.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))


def _rotated(T, deg, axis=(0.3, 1.0, 0.2)):
    a = np.asarray(axis) / np.linalg.norm(axis) * math.radians(deg)
    return make_pose(axis_angle_to_rotmat(a) @ T[:3, :3], T[:3, 3])


def _stage(name, T, inl=200, matches=300):
    return StageEstimate(name, T, matches, inl)


def test_rotation_threshold_19_valid_21_unreliable():
    sp = _stage("sparse", T0)
    ok = consistency_gate(sp, [_stage("dense_1", _rotated(T0, 19.0)), _stage("dense_2", _rotated(T0, 19.0))])
    assert ok.status == "valid", ok.reason
    assert ok.max_rotation_change_deg == pytest.approx(19.0, abs=1e-6)
    bad = consistency_gate(sp, [_stage("dense_1", T0), _stage("dense_2", _rotated(T0, 21.0))])
    assert bad.status == "unreliable"
    assert "21.0 deg between dense_1 and dense_2" in bad.reason
    # Custom threshold.
    assert consistency_gate(sp, [_stage("dense_1", _rotated(T0, 10.0))], max_rotation_deg=5.0).status == "unreliable"


def test_skipped_iterations_are_ignored_and_chain_uses_neighbours():
    sp = _stage("sparse", T0)
    # dense_2 kept the previous pose (None): the chain is sparse -> dense_1 -> dense_3.
    dense = [_stage("dense_1", _rotated(T0, 15.0)), StageEstimate("dense_2", None, 2, 0, "too few matches"),
             _stage("dense_3", _rotated(T0, 30.0))]
    d = consistency_gate(sp, dense)
    # 15 -> 30 deg about the same axis is a 15 deg step: valid, even though sparse -> dense_3 is 30 deg.
    assert d.status == "valid", d.reason
    assert len(d.rotation_changes_deg) == 2 and d.final_stage == "dense_3"


def test_a_stage_converging_beyond_its_jump_limit_makes_the_pose_unreliable():
    """The photometric stage kept the dense pose because it converged too far from it: the two disagree, so the
    dense pose is not valid (it is kept, unreliable, with the reason)."""
    sp, d1 = _stage("sparse", T0), _stage("dense_1", T0)
    refused = StageEstimate("photometric", None, 900, 850, "photometric moved 2.48 m / 1.65 deg (limits 2.44 m / "
                            "3.00 deg): kept the previous pose", disagrees=True)
    d = consistency_gate(sp, [d1, refused])
    assert d.status == "unreliable" and d.final_stage == "dense_1"
    assert "photometric disagrees with dense_1" in d.reason and "2.48 m" in d.reason
    # refused for another reason (too few matches on a texture-poor view): no evidence against the dense pose
    poor = StageEstimate("photometric", None, 20, 0, "only 20 photometric matches < 30")
    assert consistency_gate(sp, [d1, poor]).status == "valid"


def test_failures():
    assert consistency_gate(None, []).status == "failed"
    r = consistency_gate(StageEstimate("sparse", None, 10, 0, "PnP found no pose"), [])
    assert r.status == "failed" and "PnP found no pose" in r.reason
    r = consistency_gate(_stage("sparse", T0, inl=3), [_stage("dense_1", T0)], min_sparse_inliers=10)
    assert r.status == "failed" and "3 inliers < 10" in r.reason
    r = consistency_gate(_stage("sparse", T0), [_stage("dense_1", T0, inl=5)], min_dense_inliers=20)
    assert r.status == "failed" and "dense_1 has 5 inliers < 20" in r.reason
    # No dense iteration produced a pose: the sparse pose is unverified -> failed, with the stages' reasons.
    r = consistency_gate(_stage("sparse", T0), [StageEstimate("dense_1", None, 0, 0, "render is empty")])
    assert r.status == "failed" and "render is empty" in r.reason
    # Sparse-only configuration: valid on the inlier check alone.
    r = consistency_gate(_stage("sparse", T0), [], dense_expected=False)
    assert r.status == "valid" and "sparse only" in r.reason


def test_translation_check_optional():
    T1 = T0.copy()
    T1[:3, 3] += np.array([5.0, 0.0, 0.0])
    sp = _stage("sparse", T0)
    assert consistency_gate(sp, [_stage("dense_1", T1)]).status == "valid"
    r = consistency_gate(sp, [_stage("dense_1", T1)], max_translation_m=2.0)
    assert r.status == "unreliable" and "5.00 m" in r.reason


def test_confidence():
    assert pose_confidence(3, 100) == 0.0
    assert pose_confidence(100, 0) == 0.0
    a = pose_confidence(50, 100)
    b = pose_confidence(300, 400)
    assert 0.0 < a < b <= 1.0
    assert pose_confidence(1000, 1000) == pytest.approx(1.0, abs=1e-6)
    # Same inlier count, worse ratio -> lower confidence.
    assert pose_confidence(200, 2000) < pose_confidence(200, 300)


def _diag_cov(sigma_pos_m, sigma_rot_deg):
    return np.diag([sigma_pos_m**2] * 3 + [np.radians(sigma_rot_deg) ** 2] * 3)


def test_covariance_confidence_is_the_chi2_probability_of_the_radius():
    from scipy.stats import chi2

    gsd = 0.4
    for s_pos, s_rot in [(0.1, 0.05), (0.4, 0.1), (1.0, 0.3)]:
        expected = (chi2.cdf((CONFIDENCE_RADIUS_GSD * gsd / s_pos) ** 2, 3)
                    * chi2.cdf((CONFIDENCE_RADIUS_DEG / s_rot) ** 2, 3))
        assert covariance_confidence(_diag_cov(s_pos, s_rot), gsd) == pytest.approx(expected, abs=1e-9)
    # a wider covariance (fewer or less spread points) ranks lower; a coarser ground pixel makes the same metres
    # count less
    assert covariance_confidence(_diag_cov(0.2, 0.05), gsd) > covariance_confidence(_diag_cov(0.3, 0.05), gsd)
    assert covariance_confidence(_diag_cov(0.2, 0.05), 0.8) > covariance_confidence(_diag_cov(0.2, 0.05), 0.4)
    # unknown geometry: neither trusted nor refused
    assert covariance_confidence(None, gsd) == 0.5
    assert covariance_confidence(np.full((6, 6), np.nan), gsd) == 0.5


def _points(n, seed):
    rng = np.random.default_rng(seed)
    X = np.stack([rng.uniform(-20, 20, n), rng.uniform(-15, 15, n), rng.uniform(-1, 1, n)], axis=1)
    return X


def test_jacobian_matches_finite_differences():
    X = _points(20, 0)
    T = _rotated(T0, 7.0)
    uv, J = reprojection_jacobian(T, X, CAM)
    C = camera_center(T)
    R_wc = T[:3, :3].T
    h = 1e-6
    for k in range(6):
        def proj(sign, k=k):  # called within this iteration; k bound explicitly
            dc = np.zeros(3)
            dth = np.zeros(3)
            (dc if k < 3 else dth)[k % 3] = sign * h
            Tk = invert_pose(make_pose(axis_angle_to_rotmat(dth) @ R_wc, C + dc))
            u2, _ = reprojection_jacobian(Tk, X, CAM)
            return u2
        num = (proj(1) - proj(-1)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, rtol=1e-4, atol=1e-4)


def test_covariance_matches_monte_carlo():
    X = _points(150, 1)
    T = T0
    Xc = X @ T[:3, :3].T + T[:3, 3]
    uv = np.stack([CAM.fx * Xc[:, 0] / Xc[:, 2] + CAM.cx, CAM.fy * Xc[:, 1] / Xc[:, 2] + CAM.cy], 1)
    sigma = 1.0
    rng = np.random.default_rng(7)
    centers, covs = [], []
    for _ in range(60):
        noisy = uv + rng.normal(0, sigma, uv.shape)
        r = solve_pnp_ransac(noisy, X, CAM, 6.0, 200, 20)
        assert r.success
        centers.append(camera_center(r.T_cam_world))
        covs.append(pose_covariance(r.T_cam_world, noisy, X, CAM, position_sigma_floor_m=1e-4,
                                    rotation_sigma_floor_deg=1e-4))
    emp = np.cov(np.array(centers).T)
    pred = np.mean(covs, axis=0)[:3, :3]
    # Standard deviations per axis agree within 35 % (60 samples: the empirical std itself is ±10 %).
    ratio = np.sqrt(np.diag(emp) / np.diag(pred))
    assert np.all((ratio > 0.65) & (ratio < 1.35)), ratio
    c = covs[0]
    assert c.shape == (6, 6)
    np.testing.assert_allclose(c, c.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(c) > 0)


def test_covariance_floors_and_degenerate():
    X = _points(100, 2)
    Xc = X @ T0[:3, :3].T + T0[:3, 3]
    uv = np.stack([CAM.fx * Xc[:, 0] / Xc[:, 2] + CAM.cx, CAM.fy * Xc[:, 1] / Xc[:, 2] + CAM.cy], 1)
    c = pose_covariance(T0, uv, X, CAM, position_sigma_floor_m=0.05, rotation_sigma_floor_deg=0.1)
    # Exact data: the residual is 0, the 0.5 px floor and the diagonal floors keep the covariance honest.
    assert np.all(np.diag(c)[:3] >= 0.05**2)
    assert np.all(np.diag(c)[3:] >= math.radians(0.1) ** 2)
    assert np.all(np.isfinite(c))
    assert np.allclose(pose_covariance(T0, uv[:3], X[:3], CAM), np.diag(np.full(6, 1e6)))


def test_low_dense_inlier_ratio_is_unreliable():
    """A dense iterate that explains few of its matches has locked onto a wrong pose, even when the iterates agree."""
    import numpy as np

    from hi2gsloc_ros.localize.gate import consistency_gate
    from hi2gsloc_ros.localize.result import StageEstimate

    T = np.eye(4)
    sparse = StageEstimate("sparse", T, 200, 100)
    dense = [StageEstimate("dense_1", T, 1000, 500), StageEstimate("dense_2", T, 1000, 120)]
    d = consistency_gate(sparse, dense, min_dense_inlier_ratio=0.3)
    assert d.status == "unreliable" and "12%" in d.reason
    assert consistency_gate(sparse, dense, min_dense_inlier_ratio=0.1).status == "valid"
    # a photometric iterate after the dense ones does not hide the ratio of the last dense iterate
    photo = StageEstimate("photometric", T, 2000, 1900)
    assert consistency_gate(sparse, dense + [photo], min_dense_inlier_ratio=0.3).status == "unreliable"
