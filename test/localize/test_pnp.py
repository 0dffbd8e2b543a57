import numpy as np
import pytest

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, look_at, make_pose, pose_errors
from hi2gsloc_ros.localize.pnp import reprojection_errors, solve_pnp_ransac

CAM = PinholeCamera(fx=400.0, fy=410.0, cx=333.0, cy=231.5, width=640, height=480)


def _scene(n=200, seed=0):
    """A mildly non-planar ground patch seen from 50 m, like the UAV case (points mostly on a plane)."""
    rng = np.random.default_rng(seed)
    T = look_at(np.array([3.0, -4.0, 50.0]), np.array([0.0, 0.0, 0.0]), up=np.array([0.0, 1.0, 0.0]))
    T = make_pose(axis_angle_to_rotmat(np.array([0.02, -0.03, 0.1])) @ T[:3, :3], T[:3, 3])
    # Sample pixels, back-project to a terrain z = small bumps, so every point is in view.
    uv = np.stack([rng.uniform(0, CAM.width, n), rng.uniform(0, CAM.height, n)], axis=1)
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    rays = np.stack([(uv[:, 0] - CAM.cx) / CAM.fx, (uv[:, 1] - CAM.cy) / CAM.fy, np.ones(n)], axis=1) @ R
    pts = []
    for ray, _ in zip(rays, range(n)):
        s = -C[2] / ray[2]  # intersect z = 0 first, then add a bump along the ray's ground point
        p = C + s * ray
        pts.append(p)
    X = np.array(pts)
    X[:, 2] += rng.uniform(-2.0, 2.0, n)  # relief
    # Project to get exact 2D (pixel-centre convention is built into the projection with cx, cy).
    Xc = X @ R.T + t
    uv = np.stack([CAM.fx * Xc[:, 0] / Xc[:, 2] + CAM.cx, CAM.fy * Xc[:, 1] / Xc[:, 2] + CAM.cy], axis=1)
    return T, uv, X


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
def test_exact_correspondences_recover_pose(backend):
    T, uv, X = _scene()
    res = solve_pnp_ransac(uv, X, CAM, threshold_px=2.0, max_iterations=2000, min_iterations=100, backend=backend)
    assert res.success, res.reason
    assert res.backend == backend
    te, ae = pose_errors(res.T_cam_world, T)
    assert te < 1e-5 and ae < 1e-5
    assert res.num_inliers == len(uv) and res.inliers.all()


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
def test_noisy_with_outliers(backend):
    T, uv, X = _scene(n=300, seed=1)
    rng = np.random.default_rng(2)
    noisy = uv + rng.normal(0.0, 0.5, uv.shape)
    n_out = 120  # 40 % outliers
    out = rng.choice(len(uv), n_out, replace=False)
    noisy[out] = np.stack([rng.uniform(0, 640, n_out), rng.uniform(0, 480, n_out)], axis=1)
    res = solve_pnp_ransac(noisy, X, CAM, threshold_px=3.0, max_iterations=10000, min_iterations=200, backend=backend)
    assert res.success, res.reason
    te, ae = pose_errors(res.T_cam_world, T)
    # 0.5 px noise at 400 px focal and 50 m: ~0.06 m per point; 180 inliers average it down well below 0.3 m.
    assert te < 0.3, te
    assert ae < 0.1, ae
    truly_in = np.ones(len(uv), bool)
    truly_in[out] = False
    # Nearly every true inlier is kept; a random outlier lands within 3 px only by chance (~0.2 % of the image).
    assert res.inliers[truly_in].mean() > 0.97
    assert res.inliers[~truly_in].mean() < 0.05


def test_opencv_pixel_convention_matches_poselib():
    # If the -0.5 shift were applied to only one side, OpenCV would be off by half a pixel everywhere and
    # the refined pose would differ measurably from poselib's.
    T, uv, X = _scene(n=100, seed=3)
    a = solve_pnp_ransac(uv, X, CAM, 1.0, 500, 50, backend="poselib")
    b = solve_pnp_ransac(uv, X, CAM, 1.0, 500, 50, backend="opencv")
    assert a.success and b.success
    te, ae = pose_errors(a.T_cam_world, b.T_cam_world)
    assert te < 1e-5 and ae < 1e-5
    assert np.max(reprojection_errors(b.T_cam_world, uv, X, CAM)) < 1e-5


def test_auto_uses_poselib():
    T, uv, X = _scene(n=50)
    res = solve_pnp_ransac(uv, X, CAM, 2.0, 500, 50)
    assert res.success and res.backend == "poselib"


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
def test_degenerate_inputs_give_reasons(backend):
    T, uv, X = _scene(n=50)
    r = solve_pnp_ransac(uv[:3], X[:3], CAM, backend=backend)
    assert not r.success and "too few" in r.reason and r.num_inliers == 0
    # NaNs are dropped: 3 finite left -> too few, and the reason says rows were dropped.
    uv_nan = uv[:6].copy()
    uv_nan[:3] = np.nan
    r = solve_pnp_ransac(uv_nan, X[:6], CAM, backend=backend)
    assert not r.success and "non-finite" in r.reason and r.inliers.shape == (6,)
    # Collinear 3D points.
    Xl = np.stack([np.linspace(0, 10, 20), np.linspace(0, 5, 20), np.zeros(20)], axis=1)
    r = solve_pnp_ransac(uv[:20], Xl, CAM, backend=backend)
    assert not r.success and "collinear" in r.reason
    # All 3D points identical.
    r = solve_pnp_ransac(uv[:10], np.ones((10, 3)), CAM, backend=backend)
    assert not r.success and "coincident" in r.reason
    # Image points on a line.
    uvl = np.stack([np.linspace(10, 600, 20), np.full(20, 240.0)], axis=1)
    r = solve_pnp_ransac(uvl, X[:20], CAM, backend=backend)
    assert not r.success and "image points are collinear" in r.reason
    # Pure garbage: random 2D for random 3D with a tight threshold. Whatever comes back is honest: either a
    # reason, or a pose whose claimed inliers really reproject within the threshold (never a stand-in identity).
    rng = np.random.default_rng(5)
    g2, g3 = rng.uniform(0, 640, (40, 2)), rng.normal(0, 1, (40, 3)) + [0, 0, 5]
    r = solve_pnp_ransac(g2, g3, CAM, 0.01, 200, 50, backend=backend)
    if r.success:
        assert not np.allclose(r.T_cam_world, np.eye(4))
        assert np.all(reprojection_errors(r.T_cam_world, g2, g3, CAM)[r.inliers] < 0.01)
    else:
        assert r.reason and r.T_cam_world is None


def test_shape_errors_raise():
    with pytest.raises(ValueError, match=r"points2d \[N, 2\]"):
        solve_pnp_ransac(np.zeros((5, 3)), np.zeros((5, 3)), CAM)
    with pytest.raises(ValueError, match="differ in length"):
        solve_pnp_ransac(np.zeros((5, 2)), np.zeros((6, 3)), CAM)
    with pytest.raises(ValueError, match="unknown PnP backend"):
        solve_pnp_ransac(np.zeros((5, 2)), np.zeros((5, 3)), CAM, backend="magic")


def test_points_behind_camera_are_not_inliers():
    T, uv, X = _scene(n=30)
    err = reprojection_errors(T, uv, X, CAM)
    assert np.max(err) < 1e-9
    # Mirror a point through the camera centre: same projection line, negative depth.
    C = -T[:3, :3].T @ T[:3, 3]
    Xb = X.copy()
    Xb[0] = 2 * C - X[0]
    assert np.isinf(reprojection_errors(T, uv, Xb, CAM)[0])
