import cv2
import numpy as np
import pytest

from hi2gsloc_ros.geometry.camera import CameraModel, CameraModelError, PinholeCamera

W, H = 160, 120
MODELS = {
    "SIMPLE_PINHOLE": [150.0, 81.0, 59.5],
    "PINHOLE": [150.0, 140.0, 81.0, 59.5],
    "SIMPLE_RADIAL": [150.0, 81.0, 59.5, -0.12],
    "RADIAL": [150.0, 81.0, 59.5, -0.1, 0.03],
    "OPENCV": [150.0, 140.0, 81.0, 59.5, -0.1, 0.02, 0.003, -0.002],
    "FULL_OPENCV": [150.0, 140.0, 81.0, 59.5, -0.1, 0.02, 0.003, -0.002, 0.01, 0.02, -0.01, 0.005],
}


def test_pinhole_camera_api_unchanged():
    cam = PinholeCamera(100.0, 110.0, 50.0, 40.0, 100, 80)
    np.testing.assert_array_equal(cam.K, [[100, 0, 50], [0, 110, 40], [0, 0, 1]])
    assert PinholeCamera.from_dict(cam.to_dict()) == cam
    assert cam.scaled(50, 40).fx == 50.0


def hand_projection(model, p, X):
    """COLMAP's formulas written out for one point X [3]."""
    x, y = X[0] / X[2], X[1] / X[2]
    r2 = x * x + y * y
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        return f * x + cx, f * y + cy
    if model == "PINHOLE":
        fx, fy, cx, cy = p
        return fx * x + cx, fy * y + cy
    if model == "SIMPLE_RADIAL":
        f, cx, cy, k = p
        return f * x * (1 + k * r2) + cx, f * y * (1 + k * r2) + cy
    if model == "RADIAL":
        f, cx, cy, k1, k2 = p
        s = 1 + k1 * r2 + k2 * r2 * r2
        return f * x * s + cx, f * y * s + cy
    fx, fy, cx, cy, k1, k2, p1, p2 = p[:8]
    if model == "OPENCV":
        s = 1 + k1 * r2 + k2 * r2**2
    else:
        k3, k4, k5, k6 = p[8:]
        s = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * s + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * s + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return fx * xd + cx, fy * yd + cy


@pytest.mark.parametrize("model", list(MODELS))
def test_projection_matches_colmap_formulas_and_opencv(model):
    cam = CameraModel(model, W, H, MODELS[model])
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, 20), rng.uniform(-0.4, 0.4, 20), rng.uniform(1, 3, 20)])
    uv = cam.project(pts)
    expected = np.array([hand_projection(model, MODELS[model], X) for X in pts])
    np.testing.assert_allclose(uv, expected, atol=1e-12, rtol=0)
    # OpenCV's implementation of the same distortion agrees (pure maths, so no pixel-centre shift here).
    cv_uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.opencv_dist_coeffs())
    np.testing.assert_allclose(uv, cv_uv.reshape(-1, 2), atol=1e-9)
    assert np.isnan(cam.project(np.array([[0.1, 0.1, -1.0]]))).all()


@pytest.mark.parametrize("model", list(MODELS))
def test_undistort_distort_roundtrip(model):
    cam = CameraModel(model, W, H, MODELS[model])
    rng = np.random.default_rng(4)
    uv = np.column_stack([rng.uniform(0, W, 200), rng.uniform(0, H, 200)])
    np.testing.assert_allclose(cam.distort_points(cam.undistort_points(uv)), uv, atol=1e-6, rtol=0)
    np.testing.assert_allclose(cam.undistort_points(cam.distort_points(uv)), uv, atol=1e-6, rtol=0)
    assert cam.is_distorted == (model not in ("PINHOLE", "SIMPLE_PINHOLE"))


def test_pinhole_and_accessors():
    cam = CameraModel("SIMPLE_RADIAL", 1000, 750, [752.2, 500.0, 375.0, -0.0047])
    pin = cam.pinhole()
    assert pin == PinholeCamera(752.2, 752.2, 500.0, 375.0, 1000, 750)
    assert cam.model_id == 2 and cam.param_names == ("f", "cx", "cy", "k")
    assert cam.to_colmap_line(1) == "1 SIMPLE_RADIAL 1000 750 752.2 500.0 375.0 -0.0047"
    np.testing.assert_array_equal(cam.to_colmap_params(), [752.2, 500.0, 375.0, -0.0047])
    assert CameraModel.from_dict(cam.to_dict()) == cam
    assert CameraModel.from_pinhole(pin).pinhole() == pin
    with pytest.raises(ValueError):
        cam.params[0] = 1.0  # immutable


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "OPENCV"])
def test_scaled_keeps_normalised_distortion(model):
    cam = CameraModel(model, W, H, MODELS[model])
    for w, h in [(80, 60), (100, 60)]:  # isotropic, then anisotropic (SIMPLE_RADIAL becomes OPENCV)
        s = cam.scaled(w, h)
        X = np.array([[0.2, -0.1, 1.5]])
        expected = cam.project(X) * [w / W, h / H]
        np.testing.assert_allclose(s.project(X), expected, atol=1e-10)
    assert cam.scaled(100, 60).model == "OPENCV"


def test_from_camera_info_plumb_bob_equals_opencv():
    K_ros = [150.0, 0, 80.5, 0, 140.0, 59.0, 0, 0, 1]
    d = [-0.1, 0.02, 0.003, -0.002, 0.0]
    cam = CameraModel.from_camera_info(W, H, "plumb_bob", d, K_ros)
    assert cam == CameraModel("OPENCV", W, H, [150, 140, 81.0, 59.5, -0.1, 0.02, 0.003, -0.002])
    # k3 != 0 needs FULL_OPENCV; check it against OpenCV itself in OpenCV pixel coordinates (ours - 0.5).
    d3 = [-0.1, 0.02, 0.003, -0.002, 0.01]
    cam3 = CameraModel.from_camera_info(W, H, "plumb_bob", d3, K_ros)
    assert cam3.model == "FULL_OPENCV"
    pts = np.array([[0.3, -0.2, 2.0], [-0.4, 0.3, 1.2], [0.0, 0.0, 5.0]])
    cv_uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.array(K_ros).reshape(3, 3), np.array(d3))
    np.testing.assert_allclose(cam3.project(pts) - 0.5, cv_uv.reshape(-1, 2), atol=1e-9)
    # to_camera_info inverts from_camera_info.
    dm, d_back, k_back = cam3.to_camera_info()
    assert dm == "plumb_bob"
    np.testing.assert_allclose(d_back, d3)
    np.testing.assert_allclose(k_back, K_ros)
    assert CameraModel.from_camera_info(W, H, *cam.to_camera_info()) == cam


def test_from_camera_info_pinhole_and_rational():
    K_ros = [150.0, 0, 80.0, 0, 150.0, 60.0, 0, 0, 1]
    assert CameraModel.from_camera_info(W, H, "plumb_bob", [0.0] * 5, K_ros).model == "PINHOLE"
    assert CameraModel.from_camera_info(W, H, "", [], K_ros).pinhole() == PinholeCamera(150, 150, 80.5, 60.5, W, H)
    rat = CameraModel.from_camera_info(W, H, "rational_polynomial", [-0.1, 0.02, 0, 0, 0.01, 0.02, -0.01, 0.005], K_ros)
    assert rat.model == "FULL_OPENCV"
    np.testing.assert_array_equal(rat.opencv_dist_coeffs(), [-0.1, 0.02, 0, 0, 0.01, 0.02, -0.01, 0.005])


@pytest.mark.parametrize(
    "args, match",
    [
        (("FISHEYE_X", W, H, [1, 2, 3]), r"model: unknown camera model 'FISHEYE_X'"),
        (("OPENCV_FISHEYE", W, H, [1] * 8), r"model: COLMAP camera model OPENCV_FISHEYE is not supported"),
        (("PINHOLE", W, H, [100, 100, 50]), r"params: PINHOLE takes 4 parameters \(fx fy cx cy\), got 3"),
        (("PINHOLE", W, H, [100, np.nan, 50, 50]), r"params.fy: must be finite"),
        (("SIMPLE_RADIAL", W, H, [0.0, 50, 50, 0.1]), r"params.f: focal length must be positive"),
        (("OPENCV", W, H, [100, -1, 50, 50, 0, 0, 0, 0]), r"params.fy: focal length must be positive"),
        (("PINHOLE", 0, H, [100, 100, 50, 50]), r"width/height: image size must be positive"),
    ],
)
def test_camera_model_validation(args, match):
    with pytest.raises(CameraModelError, match=match):
        CameraModel(*args)


@pytest.mark.parametrize(
    "dm, d, k, match",
    [
        ("plumb_bob", [0] * 5, [0.0] * 9, r"k\[0\]: .*uncalibrated"),
        ("plumb_bob", [0] * 5, [100, 0, 50, 0, 100, 50, 0, 0], r"k: CameraInfo K must have 9 values, got 8"),
        ("plumb_bob", [0.1, 0, 0], [100, 0, 50, 0, 100, 50, 0, 0, 1], r"d: plumb_bob takes 5 coefficients, got 3"),
        ("equidistant", [0.1] * 4, [100, 0, 50, 0, 100, 50, 0, 0, 1],
         r"distortion_model: 'equidistant' is not supported"),
        ("plumb_bob", [np.nan] * 5, [100, 0, 50, 0, 100, 50, 0, 0, 1], r"d: CameraInfo distortion must be finite"),
        ("plumb_bob", [0] * 5, [100, 0, np.inf, 0, 100, 50, 0, 0, 1], r"k: CameraInfo K must be finite"),
    ],
)
def test_camera_info_validation(dm, d, k, match):
    with pytest.raises(CameraModelError, match=match):
        CameraModel.from_camera_info(W, H, dm, d, k)


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "OPENCV", "FULL_OPENCV"])
def test_undistort_maps_use_colmap_pixel_centres(model):
    params = list(MODELS[model])
    params[4 if model != "SIMPLE_RADIAL" else 3] = -0.35  # strong distortion: a 0.5 px mix-up shows clearly
    cam = CameraModel(model, W, H, params)
    map_x, map_y = cam.undistort_maps()
    vv, uu = np.mgrid[0:H, 0:W]
    # Destination pixel (u, v) has its centre at (u + 0.5, v + 0.5); remap wants OpenCV coordinates (ours - 0.5).
    src = cam.distort_points(np.stack([uu + 0.5, vv + 0.5], axis=-1)) - 0.5
    np.testing.assert_allclose(map_x, src[..., 0], atol=2e-3)
    np.testing.assert_allclose(map_y, src[..., 1], atol=2e-3)


def render_blobs(centres, sigma=1.1):
    """Float image [H, W] with a Gaussian blob at each centre (our pixel coordinates: centres at +0.5)."""
    vv, uu = np.mgrid[0:H, 0:W] + 0.5
    img = np.zeros((H, W))
    for u, v in centres:
        img += np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma**2))
    return img


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "RADIAL", "OPENCV"])
def test_undistorted_image_matches_pinhole_projection(model):
    params = list(MODELS[model])
    params[4 if model in ("OPENCV",) else 3] = -0.25
    cam = CameraModel(model, W, H, params)
    pin = cam.pinhole()
    # A grid of 3D points, imaged through the lens as blobs.
    gu, gv = np.meshgrid(np.linspace(15, W - 15, 7), np.linspace(15, H - 15, 5))
    uv_pin = np.column_stack([gu.ravel(), gv.ravel()])
    Z = 2.0
    pts = np.column_stack([(uv_pin[:, 0] - pin.cx) / pin.fx * Z, (uv_pin[:, 1] - pin.cy) / pin.fy * Z,
                           np.full(len(uv_pin), Z)])
    distorted = render_blobs(cam.project(pts)).astype(np.float32)
    undistorted, out_cam = cam.undistort_image(distorted)
    assert out_cam == pin and undistorted.shape == (H, W) and undistorted.dtype == np.float32
    expected = (pin.K @ pts.T).T
    expected = expected[:, :2] / expected[:, 2:]
    for u, v in expected:
        c0, r0 = int(u), int(v)
        win = undistorted[r0 - 4 : r0 + 5, c0 - 4 : c0 + 5].astype(np.float64)
        vv, uu = np.mgrid[r0 - 4 : r0 + 5, c0 - 4 : c0 + 5] + 0.5
        centroid = np.array([(win * uu).sum(), (win * vv).sum()]) / win.sum()
        assert np.abs(centroid - [u, v]).max() < 0.1, (centroid, (u, v))
    # RGB uint8 goes through unchanged in type and shape.
    rgb = np.repeat((distorted[..., None] * 200).astype(np.uint8), 3, axis=2)
    out, _ = cam.undistort_image(rgb)
    assert out.shape == (H, W, 3) and out.dtype == np.uint8
    with pytest.raises(CameraModelError, match=r"img: image is 80x120, camera is 160x120"):
        cam.undistort_image(rgb[:, :80])
