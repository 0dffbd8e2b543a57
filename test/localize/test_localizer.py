"""Localizer end to end on a tiny synthetic feature-Gaussian map (test/localize/tiny_scene.py; GSD ≈ 0.154 m/px).

Measured on this scene (6 queries at 36–44 m, tilts ≤ 6°, /tmp measurement in the report): sparse median
0.61 m / 0.82°, after 3 dense iterations 0.28 m / 0.35° (≈ 1.8 GSD). The test uses the same 6 queries; 2 of
them end worse after dense refinement than after sparse (0.43 -> 0.66 m, 0.67 -> 0.98 m, sliding along the
rotation/translation ambiguity of a near-nadir view), so the assertions are on medians. The floor of ~1–2 GSD
comes from the features, not the solver: rendering at the ground-truth pose and matching gives 0.16–0.4 m already
(1/8-resolution XFeat descriptors, see the report).
"""


import cv2
import numpy as np
import pytest
import torch

from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, camera_center, make_pose, pose_errors
from hi2gsloc_ros.localize.config import LEGACY_FLAT_KEYS, DenseConfig, PhotometricConfig, SparseConfig
from hi2gsloc_ros.localize.detector import LandmarkDetector
from hi2gsloc_ros.localize.gate import covariance_confidence, pose_confidence
from hi2gsloc_ros.localize.photometric import PhotometricError
from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig, LocalizerError, PosePrior
from hi2gsloc_ros.map.store import MapStore

from .tiny_scene import GSD, TRAIN_CAM, build_tiny_map, make_cloud, render_rgb, view_pose

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    tm = build_tiny_map(tmp_path_factory.mktemp("tiny") / "map")
    store = MapStore(tm.map_dir)
    return tm, store, Localizer(store, LocalizerConfig(sparse=SparseConfig(detector="xfeat")))


def _queries(n, seed=7):
    rng = np.random.default_rng(seed)
    return [view_pose(*rng.uniform(-15, 15, 2), rng.uniform(36, 44), rng.uniform(-10, 10), rng.uniform(-6, 6, 2))
            for _ in range(n)]


# ------------------------------------------------------------------------------------------ config (no map)
def test_config_from_dict_and_errors():
    cfg = LocalizerConfig.from_dict({"dense": {"num_iterations": 2, "temperature": 1, "matcher": "mnn"},
                                     "sparse": {"top_k": 3.0}})
    assert cfg.dense.num_iterations == 2 and cfg.dense.temperature == 1.0 and isinstance(cfg.dense.temperature, float)
    assert cfg.sparse.top_k == 3 and isinstance(cfg.sparse.top_k, int)
    assert LocalizerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(LocalizerError, match=r"unknown LocalizerConfig key\(s\) \['bogus'\]"):
        LocalizerConfig.from_dict({"bogus": 1})
    with pytest.raises(LocalizerError, match=r"unknown LocalizerConfig.dense key\(s\) \['bogus'\]"):
        LocalizerConfig.from_dict({"dense": {"bogus": 1}})
    with pytest.raises(LocalizerError, match="LocalizerConfig.dense is a section"):
        LocalizerConfig.from_dict({"dense": 3})
    with pytest.raises(LocalizerError, match="matcher must be one of"):
        DenseConfig(matcher="nn")
    with pytest.raises(LocalizerError, match="LocalizerConfig.sparse.top_k must be a int"):
        LocalizerConfig.from_dict({"sparse": {"top_k": 1.5}})
    with pytest.raises(LocalizerError, match="temperature must be > 0"):
        DenseConfig(temperature=0.0)
    with pytest.raises(LocalizerError, match="detector must be a str"):
        LocalizerConfig.from_dict({"sparse": {"detector": 3}})
    with pytest.raises(PhotometricError, match="max_flow_px must be finite and > 0"):
        LocalizerConfig.from_dict({"photometric": {"max_flow_px": 0.0}})
    # Every leaf is a scalar: the ROS nodes expose each one as a parameter localizer.<section>.<field>.
    def leaves(d):
        return [x for v in d.values() for x in (leaves(v) if isinstance(v, dict) else [v])]
    assert all(isinstance(v, (bool, int, float, str)) for v in leaves(LocalizerConfig().to_dict()))


def test_config_legacy_flat_keys(caplog):
    """The flat keys of earlier releases (config files in the field) still work and map onto their sections."""
    cfg = LocalizerConfig.from_dict({"num_dense_iterations": 2, "min_sparse_inliers": 15, "gate_rotation_deg": 10,
                                     "photometric": False, "photometric_iterations": 3, "detector": "xfeat"})
    assert cfg.dense.num_iterations == 2 and cfg.sparse.min_inliers == 15 and cfg.gate.rotation_deg == 10.0
    assert cfg.photometric.enabled is False and cfg.photometric.max_iterations == 3 and cfg.sparse.detector == "xfeat"
    assert "'num_dense_iterations' is now 'dense.num_iterations'" in caplog.text
    with pytest.raises(LocalizerError, match="'num_dense_iterations' and its new name 'dense.num_iterations'"):
        LocalizerConfig.from_dict({"num_dense_iterations": 2, "dense": {"num_iterations": 3}})
    # every legacy key names a real field
    d = LocalizerConfig().to_dict()
    for old, (section, name) in LEGACY_FLAT_KEYS.items():
        assert name in d[section], old


def test_pose_prior_validation():
    assert np.allclose(PosePrior(position=[1, 2, 3]).center(), [1, 2, 3])
    T = view_pose(1.0, 2.0, 40.0)
    assert np.allclose(PosePrior(T_cam_world=T, radius_m=5).center(), camera_center(T))
    with pytest.raises(ValueError, match="needs T_cam_world or position"):
        PosePrior()
    with pytest.raises(ValueError, match="radius_m"):
        PosePrior(position=[0, 0, 0], radius_m=-1)


# -------------------------------------------------------------------------------------------- end to end
def test_accuracy_and_dense_improves_on_sparse(tiny):
    tm, _, loc = tiny
    sparse_te, final_te, final_ae, sparse_ae = [], [], [], []
    for T in _queries(6):
        r = loc.localize(render_rgb(tm.cloud, TRAIN_CAM, T), TRAIN_CAM)
        assert r.status == "valid", r.reason
        assert r.sparse is not None and r.sparse.T_cam_world is not None
        # up to dense.num_iterations (3); the loop stops at the first step within converged_gsd / converged_deg
        assert 1 <= len(r.dense) <= 3 and all(d.T_cam_world is not None for d in r.dense)
        steps = [pose_errors(a.T_cam_world, b.T_cam_world) for a, b in zip([r.sparse, *r.dense], r.dense)]
        gsd = loc.gsd_at(r.dense[-1].T_cam_world, TRAIN_CAM)
        small = [te <= 3.0 * gsd and ae <= 1.0 for te, ae in steps]
        assert small[-1] or len(r.dense) == 3, steps  # stopped because converged, or ran all
        assert not any(small[:-1]), steps  # and not later than the first converged step
        te_s, ae_s = pose_errors(r.sparse.T_cam_world, T)
        te, ae = pose_errors(r.T_cam_world, T)
        sparse_te.append(te_s), sparse_ae.append(ae_s), final_te.append(te), final_ae.append(ae)
        # Result plumbing: timings per stage, confidence, covariance with floors.
        for k in ("features", "sparse", *(f"dense_{i + 1}" for i in range(len(r.dense))), "dense", "gate", "total"):
            assert k in r.timings_ms and r.timings_ms[k] >= 0
        assert r.timings_ms["total"] >= r.timings_ms["dense"]
        # inlier support × P(within 1 GSD, 0.25°) under the published covariance; this tiny map is good to ~1.8 GSD,
        # so its covariance (floors in GSD) gives the second term well under 1 (measured 0.38-0.45), and its
        # photometric stage (flow on the camera's grid) keeps 71-99 inliers, so the support term is ~0.25-0.75:
        # confidences measured 0.11-0.31 (2026-12-22)
        final = r.photometric if r.photometric is not None and r.photometric.T_cam_world is not None else r.dense[-1]
        support = pose_confidence(final.num_inliers, final.num_matches, loc.config.dense.min_inliers,
                                  loc.config.gate.confidence_count_scale)
        gsd_final = loc.gsd_at(r.T_cam_world, TRAIN_CAM)
        assert r.confidence == pytest.approx(support * covariance_confidence(r.covariance, gsd_final), rel=1e-6)
        assert 0.05 < r.confidence <= 1.0
        assert r.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(r.covariance) > 0)
        assert np.all(np.diag(r.covariance)[:3] >= 0.05**2)
        d = r.to_json_dict("q.png")
        assert d["status"] == "valid" and len(d["stages"]["dense"]) == len(r.dense) and len(d["qvec"]) == 4
    med_te, med_ae = float(np.median(final_te)), float(np.median(final_ae))
    assert med_te < 3.0 * GSD, (final_te, GSD)  # 0.46 m; measured ~1.8 GSD
    assert med_ae < 0.8, final_ae
    assert med_te < float(np.median(sparse_te)), (sparse_te, final_te)
    assert med_ae < float(np.median(sparse_ae)), (sparse_ae, final_ae)


def test_perturbed_initial_pose_converges(tiny):
    tm, _, loc = tiny
    T = view_pose(4.0, -6.0, 40.0, 3.0, (2.0, -3.0))
    img = render_rgb(tm.cloud, TRAIN_CAM, T)
    # 3 m sideways + 3° about a tilted axis: ~20 px off at the fine grid, far outside the sub-cell regime.
    C = camera_center(T) + np.array([2.0, -2.0, 1.0])
    R_wc = axis_angle_to_rotmat(np.radians(3.0) * np.array([0.6, 0.8, 0.0])) @ T[:3, :3].T
    T0 = make_pose(R_wc.T, -R_wc.T @ C)
    te0, ae0 = pose_errors(T0, T)
    sp = loc.sparse_output_from_pose(img, TRAIN_CAM, T0, num_inliers=100, num_matches=100)
    r = loc.refine_dense(sp)
    te, ae = pose_errors(r.T_cam_world, T)
    assert te0 > 3.0 and ae0 > 2.9
    assert r.status == "valid", r.reason
    assert te < 3.0 * GSD and ae < 0.8, (te, ae)
    errs = [pose_errors(d.T_cam_world, T)[0] for d in r.dense]
    assert errs[0] < te0 / 3  # the first iteration already removes most of the offset


def test_a_photometric_stage_beyond_its_jump_limit_leaves_the_pose_unreliable(tiny):
    """With a jump limit no real step fits in (1e-4 GSD / 1e-4°), the photometric stage converges, is refused
    for moving too far, and the gate does not call the dense pose it kept valid."""
    tm, store, _ = tiny
    loc = Localizer(store, LocalizerConfig(sparse=SparseConfig(detector="xfeat"),
                                           photometric=PhotometricConfig(max_shift_gsd=1e-4, max_deg=1e-4)))
    T = view_pose(4.0, -6.0, 40.0, 3.0, (2.0, -3.0))
    r = loc.localize(render_rgb(tm.cloud, TRAIN_CAM, T), TRAIN_CAM)
    assert r.photometric is not None and r.photometric.T_cam_world is None and r.photometric.disagrees
    assert r.status == "unreliable" and "photometric disagrees with dense_" in r.reason, r.reason
    assert r.T_cam_world is not None and r.confidence == 0.0


def test_out_of_map_view_is_never_valid(tiny):
    _, _, loc = tiny
    other = make_cloud(seed=99)  # the same kind of terrain, other texture: a place the map does not contain
    img = render_rgb(other, TRAIN_CAM, view_pose(0.0, 0.0, 40.0))
    r = loc.localize(img, TRAIN_CAM)
    assert r.status in ("failed", "unreliable"), (r.status, r.reason)
    assert r.reason
    assert r.confidence == 0.0


def test_distorted_camera_with_offcentre_principal_point(tiny):
    tm, _, loc = tiny
    cam = CameraModel("OPENCV", 320, 240, [250.0, 252.0, 171.0, 112.5, -0.12, 0.03, 0.001, -0.0015])
    pin = cam.pinhole()
    T = view_pose(-5.0, 6.0, 41.0, -4.0, (3.0, 2.0))
    sharp = render_rgb(tm.cloud, pin, T)
    # Distort: distorted pixel (u_d, v_d) shows what the pinhole camera sees at undistort_points(u_d, v_d).
    ys, xs = np.mgrid[0:240, 0:320].astype(np.float64)
    uv_d = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    uv_u = cam.undistort_points(uv_d) - 0.5  # OpenCV remap coordinates: integer pixel centres
    mx = uv_u[:, 0].reshape(240, 320).astype(np.float32)
    my = uv_u[:, 1].reshape(240, 320).astype(np.float32)
    distorted = cv2.remap(sharp, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    r = loc.localize(distorted, cam)
    assert r.status == "valid", r.reason
    te, ae = pose_errors(r.T_cam_world, T)
    assert te < 3.0 * GSD and ae < 0.8, (te, ae)


def test_scale_mismatch_and_bad_input_are_refused_with_reasons(tiny):
    tm, _, loc = tiny
    img = np.zeros((240, 320, 3), np.uint8)
    zoom = PinholeCamera(260.0 * 5, 260.0 * 5, 160.0, 120.0, 320, 240)
    r = loc.localize(img, zoom)
    assert r.status == "failed" and r.T_cam_world is None
    assert "scale differs from the map's by 5.00x" in r.reason
    # A 4x larger image of the same field of view is the same scale on the fine grid: accepted.
    big = PinholeCamera(260.0 * 4, 260.0 * 4, 640.0, 480.0, 1280, 960)
    assert loc.scale_check(big) == ""
    r = loc.localize(np.zeros((100, 100, 3), np.uint8), TRAIN_CAM)
    assert r.status == "failed" and "image is 100x100 but its camera is 320x240" in r.reason
    r = loc.localize(np.zeros((240, 320, 3), np.float32), TRAIN_CAM)
    assert r.status == "failed" and "uint8" in r.reason
    r = loc.localize(img, "not a camera")
    assert r.status == "failed" and "PinholeCamera or CameraModel" in r.reason


def test_clipped_images_are_refused_before_any_stage(tiny):
    """An over-exposed (or black) frame cannot be matched: refused at once with the share of clipped pixels, so
    a cold relocalization does not spend seconds on it; a well-exposed image with some clipping still runs."""
    tm, _, loc = tiny
    img = render_rgb(tm.cloud, TRAIN_CAM, view_pose(0.0, 0.0, 40.0))
    white = np.clip(img.astype(np.float32) * 6.0, 0, 255).astype(np.uint8)  # the stream benchmark's blind frames
    r = loc.localize(white, TRAIN_CAM)
    assert r.status == "failed" and r.reason.startswith("image is over-exposed: ") and "clipped white" in r.reason
    assert r.timings_ms.get("sparse", 0.0) == 0.0  # no stage ran
    r = loc.localize(np.zeros_like(img), TRAIN_CAM)
    assert r.status == "failed" and r.reason.startswith("image is black: ")
    partly = img.copy()
    partly[: img.shape[0] // 3] = 255  # a third blown out (sun glint): still localized
    assert loc.query_input.exposure_check(partly) == ""


def test_prior_radius_restricts_landmarks(tiny):
    tm, store, _ = tiny
    loc = Localizer(store, LocalizerConfig(sparse=SparseConfig(detector="xfeat"), dense=DenseConfig(num_iterations=1)))
    T = view_pose(5.0, 5.0, 40.0)
    img = render_rgb(tm.cloud, TRAIN_CAM, T)
    r = loc.localize(img, TRAIN_CAM, PosePrior(position=camera_center(T), radius_m=30.0))
    assert r.status == "valid", r.reason
    assert pose_errors(r.T_cam_world, T)[0] < 3.0 * GSD
    far = loc.localize(img, TRAIN_CAM, PosePrior(position=[500.0, 500.0, 40.0], radius_m=10.0))
    assert far.status == "failed" and "landmarks within 10 m" in far.reason


def test_dense_keeps_pose_when_render_is_empty(tiny):
    tm, _, loc = tiny
    img = render_rgb(tm.cloud, TRAIN_CAM, view_pose(0.0, 0.0, 40.0))
    away = view_pose(0.0, 0.0, 40.0)
    away = make_pose(away[:3, :3], away[:3, 3] + np.array([0.0, 0.0, -1000.0]))  # map behind the camera
    r = loc.refine_dense(loc.sparse_output_from_pose(img, TRAIN_CAM, away, num_inliers=50, num_matches=60))
    assert all(d.T_cam_world is None and "render is empty" in d.reason for d in r.dense)
    assert r.status == "failed" and "sparse pose unverified" in r.reason
    np.testing.assert_allclose(r.T_cam_world, away)  # the pose that exists is reported, flagged failed


def test_lgd_detector_path_and_missing_detector(tiny):
    tm, store, _ = tiny
    # The tiny map has no detector: "lgd" falls back to XFeat keypoints, with the choice recorded.
    loc = Localizer(store, LocalizerConfig(sparse=SparseConfig(detector="lgd")))
    assert loc.detector is None and loc.detector_name == "xfeat"
    # A map with an (untrained) L-G.D detector: the detector's score map drives the keypoints. The store is
    # wrapped rather than rebuilt (a second map build would double this file's run time).
    state = {k: v.detach().clone() for k, v in LandmarkDetector(64).state_dict().items()}

    class WithDetector:
        def __getattr__(self, name):
            return getattr(store, name)

        def detector_state(self):
            return state

    loc2 = Localizer(WithDetector(),
                     LocalizerConfig(sparse=SparseConfig(detector="lgd"), dense=DenseConfig(num_iterations=1)))
    assert loc2.detector is not None and loc2.detector_name == "lgd"
    img = render_rgb(tm.cloud, TRAIN_CAM, view_pose(0.0, 0.0, 40.0))
    feats, _, reason, _ = loc2.extract(img, TRAIN_CAM)
    assert not reason
    uv, scores = loc2.keypoints(feats)
    assert 0 < len(uv) <= 2048
    expected = loc2.detector.score_map(feats.fine)
    iu, iv = uv[:, 0].long(), uv[:, 1].long()
    torch.testing.assert_close(scores, expected[iv, iu], atol=1e-6, rtol=0)
    # A detector for another feature dimension is refused at set-up.
    state32 = {k: v.detach().clone() for k, v in LandmarkDetector(32).state_dict().items()}

    class Wrong(WithDetector):
        def detector_state(self):
            return state32

    with pytest.raises(LocalizerError, match="detector takes 32-D"):
        Localizer(Wrong(), LocalizerConfig(sparse=SparseConfig(detector="lgd")))


def test_map_without_landmarks_is_an_error(tiny):
    _, store, _ = tiny

    class NoLandmarks:
        extractor_info = store.extractor_info
        training_camera = store.training_camera

        def landmarks(self):
            from hi2gsloc_ros.map.store import Landmarks

            return Landmarks(np.zeros((0, 3)), np.zeros((0, 64)), np.zeros(0), np.zeros(0), np.zeros(0))

        def detector_state(self):
            return None

    with pytest.raises(LocalizerError, match="no usable landmarks"):
        Localizer(NoLandmarks(), LocalizerConfig(sparse=SparseConfig(detector="xfeat")))
