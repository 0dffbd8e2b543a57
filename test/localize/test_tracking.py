"""Tracking (localize.tracking): the motion model, the tracker's states, its gate against a wrong prediction, the
LOST -> re-initialization path and the verifier, on the tiny feature-Gaussian map (queries rendered from it)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from hi2gsloc_ros.geometry.poses import camera_center, invert_pose, pose_errors
from hi2gsloc_ros.localize.config import LocalizerConfig, LocalizerError, TrackingConfig
from hi2gsloc_ros.localize.pipeline import Localizer
from hi2gsloc_ros.localize.result import VALID, StageEstimate
from hi2gsloc_ros.localize.tracking import INITIALIZING, LOST, TRACKING, MotionModel, Tracker, track_frame
from hi2gsloc_ros.map.store import MapStore

from .tiny_scene import ALTITUDE, GSD, TRAIN_CAM, build_tiny_map, render_rgb, view_pose

NS = 1_000_000_000


def _T(x, y, yaw_deg, z=ALTITUDE):
    return view_pose(x, y, z, yaw_deg)


def _nadir(x, y, yaw_deg, z=ALTITUDE):
    """A nadir camera at (x, y, z) (no terrain following: exact constant-velocity motion)."""
    yaw = math.radians(yaw_deg)
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    R_wc = Rz @ np.diag([1.0, -1.0, -1.0])
    T_wc = np.eye(4)
    T_wc[:3, :3], T_wc[:3, 3] = R_wc, [x, y, z]
    return invert_pose(T_wc)


# ------------------------------------------------------------------------------------------- motion model
def test_motion_model_constant_velocity_and_odometry():
    mm = MotionModel(max_prediction_s=1.0)
    assert mm.predict(0) is None and mm.velocity() is None
    mm.update(0, _nadir(0.0, 0.0, 10.0))
    np.testing.assert_allclose(mm.predict(NS // 10), _nadir(0.0, 0.0, 10.0), atol=1e-12)  # one pose: stay
    mm.update(NS // 10, _nadir(0.5, 0.2, 12.0))  # 5 m/s east, 2 m/s north, 20 deg/s yaw
    pred = mm.predict(3 * NS // 10)
    dt, dr = pose_errors(pred, _nadir(1.5, 0.6, 16.0))
    assert dt < 1e-6 and dr < 1e-6
    v, w = mm.velocity()
    np.testing.assert_allclose(v, [5.0, 2.0, 0.0], atol=1e-6)
    assert abs(np.linalg.norm(w) - math.radians(20.0)) < 1e-6
    assert mm.predict(NS // 10 + int(1.5 * NS)) is None  # older than max_prediction_s: no prediction
    mm.update(0, _nadir(9.0, 9.0, 0.0))  # an older pose (a late cold result) is ignored
    assert mm.last_stamp_ns == NS // 10
    # odometry: the camera's motion in the odometry frame replaces the constant velocity
    O_last = np.eye(4)  # T_odom_cam at the last pose
    O_now = np.eye(4)
    O_now[:3, 3] = [0.0, 0.0, 3.0]  # then 3 m along the camera's optical axis (down for this nadir camera)
    pred = mm.predict(2 * NS // 10, odometry=(O_last, O_now))
    c_last, c_pred = camera_center(_nadir(0.5, 0.2, 12.0)), camera_center(pred)
    np.testing.assert_allclose(c_pred - c_last, [0.0, 0.0, -3.0], atol=1e-9)


def test_motion_model_velocity_needs_a_baseline():
    """Two poses 1 ms apart (a late frame published right after the one before, both stamped at publication)
    must not give the velocity: their 5 cm of noise over 1 ms is 50 m/s. The model takes the newest pose at
    least MIN_VELOCITY_BASELINE_S older instead, and has no velocity when there is none."""
    ms = NS // 1000
    mm = MotionModel(max_prediction_s=1.0)
    mm.update(0, _nadir(0.0, 0.0, 0.0))
    mm.update(1 * ms, _nadir(0.05, 0.0, 0.0))
    assert mm.velocity() is None and not mm.has_velocity  # only 1 ms of baseline: stay at the last pose
    np.testing.assert_allclose(mm.predict(100 * ms), _nadir(0.05, 0.0, 0.0), atol=1e-12)
    mm.update(100 * ms, _nadir(0.5, 0.0, 0.0))  # 5 m/s east
    mm.update(101 * ms, _nadir(0.55, 0.0, 0.0))  # 1 ms later, 5 cm of noise
    v, _ = mm.velocity()
    np.testing.assert_allclose(v, [(0.55 - 0.05) / 0.1, 0.0, 0.0], atol=1e-6)  # from the pose 100 ms back
    c = camera_center(mm.predict(201 * ms))
    assert abs(c[0] - (0.55 + 0.5)) < 1e-6  # 0.1 s on at 5 m/s, not 5 m off


def test_tracking_config_errors():
    with pytest.raises(LocalizerError, match="tracking.min_coverage must be in"):
        TrackingConfig(min_coverage=1.5)
    with pytest.raises(LocalizerError, match="tracking.rounds must be >= 1"):
        LocalizerConfig.from_dict({"tracking": {"rounds": 0}})
    with pytest.raises(LocalizerError, match=r"tracking.flow_method must be one of \('dis', 'lk'\), got 'farneback'"):
        LocalizerConfig.from_dict({"tracking": {"flow_method": "farneback"}})
    # the cold stage's flow and the tracking step's are set apart: DIS for the cold query, LK (cost per point)
    # within the tracking step's 100 ms
    cfg = LocalizerConfig()
    assert cfg.photometric.method == "dis" and cfg.tracking.flow_method == "lk"


# --------------------------------------------------------------------------------------------- the tracker
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    tm = build_tiny_map(tmp_path_factory.mktemp("tracking") / "map", fine_texture=True)
    store = MapStore(tm.map_dir)
    return tm, Localizer(store, LocalizerConfig.from_dict({"sparse": {"detector": "xfeat"}}))


def _frame(tm, T):
    return render_rgb(tm.cloud, TRAIN_CAM, T)


def test_tracker_starts_cold_then_tracks(tiny):
    tm, loc = tiny
    tracker = Tracker(loc)
    assert tracker.state == INITIALIZING
    errs, modes = [], []
    for k in range(6):  # 10 Hz, 3 m/s east, 15 deg/s yaw
        t = k * NS // 10
        T_gt = _T(-4.0 + 0.3 * k, 2.0, 5.0 + 1.5 * k)
        f = tracker.process(_frame(tm, T_gt), TRAIN_CAM, t)
        modes.append(f.mode)
        assert f.result.status == VALID, (k, f.result.reason)
        errs.append(pose_errors(f.result.T_cam_world, T_gt))
        assert 0.0 < f.result.confidence <= 1.0
    assert modes == ["cold"] + ["track"] * 5
    assert tracker.state == TRACKING and tracker.reset_counter == 1
    # sub-GSD on this finely textured map, no drift over the frames (tracking runs one photometric round on
    # 1000 points when it converges: a little less precise than a cold query, measured up to ~0.6 GSD here)
    assert max(e[0] for e in errs[1:]) < 1.0 * GSD and max(e[1] for e in errs[1:]) < 0.15, errs
    # the tracked frames skipped the sparse stage and the heading search: their "sparse" is the prediction
    assert f.result.sparse.name == "prediction" and "sparse" not in f.result.timings_ms


def test_tracking_step_runs_its_own_flow_method(tiny, monkeypatch):
    """The cold query's photometric stage runs DIS, the tracking step LK (tracking.flow_method): seen by the flow
    function itself, on one cold query and one tracked frame."""
    import hi2gsloc_ros.localize.photometric as photometric

    tm, loc = tiny
    seen: list[str] = []
    real = photometric.photometric_correspondences

    def spy(*args, **kwargs):
        seen.append(args[6].method)  # the PhotometricConfig the round runs with
        return real(*args, **kwargs)

    monkeypatch.setattr(photometric, "photometric_correspondences", spy)
    T_gt = _T(1.0, 1.0, 10.0)
    image = _frame(tm, T_gt)
    assert loc.localize(image, TRAIN_CAM).status == VALID
    cold, seen[:] = list(seen), []
    tracked, _, _ = track_frame(loc, image, TRAIN_CAM, _T(1.3, 0.9, 11.0), dt_s=0.1)
    assert tracked.status == VALID, tracked.reason
    assert cold and set(cold) == {"dis"} and seen and set(seen) == {"lk"}, (cold, seen)


def test_tracking_gate_rejects_a_wrong_prediction(tiny):
    """A prediction 30 m / 20 deg off must not come back as a valid pose (whatever the alignment finds)."""
    tm, loc = tiny
    T_gt = _T(2.0, -3.0, 30.0)
    image = _frame(tm, T_gt)
    ok, _, _ = track_frame(loc, image, TRAIN_CAM, _T(2.4, -3.1, 31.0), dt_s=0.1)
    assert ok.status == VALID  # the same frame from a good prediction tracks
    wrong = _T(2.0 + 30.0 * math.cos(0.3), -3.0 + 30.0 * math.sin(0.3), 50.0)
    bad, _, _ = track_frame(loc, image, TRAIN_CAM, wrong, dt_s=0.1)
    assert bad.status != VALID and bad.confidence == 0.0
    assert ("tracking gate" in bad.reason or "tracking failed" in bad.reason or "not visible" in bad.reason), bad.reason


def test_a_dense_fallback_beyond_the_gate_is_not_rendered(tiny, monkeypatch):
    """When the photometric stage fails at the prediction and the dense fallback lands beyond what the motion
    allows (a wrong match), the frame is refused at once: nothing is rendered at that pose (on a paged map a
    render there loads the cells around it on demand)."""
    tm, loc = tiny
    T_gt = _T(2.0, -3.0, 30.0)
    far = _T(2.0 + 40.0, -3.0, 30.0)
    photometric_from = []
    views = []
    real_view = loc.map_store.gaussians_for_view

    def failing_photometric(image, cam, T_from, *args, **kwargs):
        photometric_from.append(np.asarray(T_from).copy())
        return StageEstimate("photometric", None, 0, 0, "injected failure"), None, None

    def wrong_dense(features, T, name, query_valid=None):
        return StageEstimate(name, far.copy(), 200, 150), None, None

    def recorded_view(camera, T, *args, **kwargs):
        views.append(np.asarray(T).copy())
        return real_view(camera, T, *args, **kwargs)

    monkeypatch.setattr(loc.photometric, "run", failing_photometric)
    monkeypatch.setattr(loc.dense, "iteration", wrong_dense)
    monkeypatch.setattr(loc.map_store, "gaussians_for_view", recorded_view)
    r, moved_m, _ = track_frame(loc, _frame(tm, T_gt), TRAIN_CAM, T_gt, dt_s=0.1)
    assert r.status != VALID and r.T_cam_world is None
    assert "tracking gate: the dense fallback moved 40.00 m" in r.reason, r.reason
    assert abs(moved_m - 40.0) < 0.01  # view_pose follows the terrain: a few mm of height too
    assert len(photometric_from) == 1 and np.allclose(photometric_from[0], T_gt)  # only at the prediction
    assert all(pose_errors(T, far)[0] > 1.0 for T in views)


def test_lost_then_reinitialized(tiny):
    """Frames that cannot be tracked (the flight jumped off the map) -> LOST after lost_after frames; the next
    frame over the map is relocalized cold and tracking restarts with reset_counter incremented."""
    tm, loc = tiny
    tracker = Tracker(loc)
    t = 0
    for k in range(2):
        f = tracker.process(_frame(tm, _T(0.3 * k, 0.0, 0.0)), TRAIN_CAM, t)
        assert f.result.status == VALID
        t += NS // 10
    assert tracker.state == TRACKING and tracker.reset_counter == 1
    blank = np.full((TRAIN_CAM.height, TRAIN_CAM.width, 3), 128, np.uint8)  # over-exposed / nothing of the map
    states = []
    for _ in range(tracker.config.lost_after):
        f = tracker.process(blank, TRAIN_CAM, t)
        assert f.result.status != VALID
        states.append(f.state)
        t += NS // 10
    assert states[-1] == LOST and states[:-1] == [TRACKING] * (tracker.config.lost_after - 1)
    f = tracker.process(_frame(tm, _T(6.0, -5.0, 5.0)), TRAIN_CAM, t)  # back over the map, elsewhere
    assert f.mode == "cold" and f.result.status == VALID, f.result.reason
    assert tracker.state == TRACKING and tracker.reset_counter == 2
    assert [s for _, s, _ in tracker.transitions] == [TRACKING, LOST, INITIALIZING, TRACKING]


def test_verifier_resets_a_tracker_on_the_wrong_place(tiny):
    tm, loc = tiny
    tracker = Tracker(loc)
    T_gt = _T(-2.0, 4.0, 0.0)
    image = _frame(tm, T_gt)
    f = tracker.process(image, TRAIN_CAM, 0)
    assert f.state == TRACKING
    # The tracker is locked onto a place 4 m (26 ground pixels) off: what it tracked at t = 0.1 s.
    T_wrong = _T(2.0, 4.0, 0.0)
    tracker.motion.update(NS // 10, T_wrong)
    tracker._tracked[NS // 10] = T_wrong
    assert tracker.wants_verification(NS // 10)
    assert not tracker.wants_verification(NS // 10 + 1)  # one verification per verify_period_s
    cold = loc.localize(image, TRAIN_CAM)  # the independent cold relocalization of that frame
    assert cold.status == VALID
    why = tracker.verify(NS // 10, cold)
    m = re.match(r"verifier: the cold relocalization is (\d+\.\d+) m / ", why)  # the 4 m offset, +- the pose error
    assert m and abs(float(m.group(1)) - 4.0) < 0.1 and tracker.state == LOST, why
    # agreeing poses keep tracking
    tracker2 = Tracker(loc)
    tracker2.process(image, TRAIN_CAM, 0)
    tracker2._tracked[0] = tracker2.motion.predict(0)
    assert tracker2.verify(0, cold) == "" and tracker2.state == TRACKING


def test_cold_relocalization_catches_up_to_the_present(tiny):
    """A cold relocalization takes seconds: the frames that came meanwhile are tracked through before tracking
    declares itself, so the next prediction starts from the newest frame, not from the cold one."""
    tm, loc = tiny
    tracker = Tracker(loc)
    flight = [(k * NS // 10, _T(-6.0 + 0.4 * k, 0.0, 2.0 * k)) for k in range(21)]  # 4 m/s, 20 deg/s, 2 s
    frames = [(s, _frame(tm, T), TRAIN_CAM) for s, T in flight]
    asked = []

    def frames_after(stamp):
        asked.append(stamp)
        return [f for f in frames[1:] if f[0] > stamp]

    f = tracker.relocalize(frames[0][1], TRAIN_CAM, frames[0][0], catch_up=frames_after)
    assert f.result.status == VALID and f.state == TRACKING and tracker.reset_counter == 1
    assert tracker.motion.last_stamp_ns == flight[-1][0]  # caught up to the newest frame
    te, ae = pose_errors(tracker.motion.predict(flight[-1][0]), flight[-1][1])
    assert te < 1.0 * GSD and ae < 0.15
    # a catch-up through frames that cannot be tracked leaves the tracker LOST, the cold pose still valid
    lost = Tracker(loc)
    blank = np.full((TRAIN_CAM.height, TRAIN_CAM.width, 3), 128, np.uint8)
    f = lost.relocalize(frames[0][1], TRAIN_CAM, 0, catch_up=lambda s: [(NS // 2, blank, TRAIN_CAM)])
    assert f.result.status == VALID and f.state == LOST and lost.reset_counter == 0
    assert "catch-up after the cold pose failed" in lost.transitions[-1][2]


def test_cold_relocalization_after_lost_tries_the_last_heading_first(tiny):
    """Re-acquisition after LOST (a blind segment, failed frames) hands the last valid pose to the sparse stage as
    a heading-only prior (no landmark radius: after a kidnap the position is unknown), within heading_hint_s; a
    caller's prior wins, and a pose the verifier contradicted is no hint."""
    tm, loc = tiny
    tracker = Tracker(loc)
    seen = []
    real_localize = loc.localize

    def recording_localize(image, camera, prior=None):
        seen.append(prior)
        return real_localize(image, camera, prior)

    loc.localize = recording_localize
    try:
        T0 = _T(0.0, 0.0, 10.0)
        f = tracker.relocalize(_frame(tm, T0), TRAIN_CAM, 0)
        assert f.result.status == VALID and seen == [None]  # nothing known yet: no hint
        T_first = f.result.T_cam_world
        tracker.motion.reset()
        tracker._set_state(NS, LOST, "test: frames failed")
        f = tracker.relocalize(_frame(tm, _T(2.0, 0.0, 10.0)), TRAIN_CAM, 5 * NS)
        hint = seen[-1]
        assert hint is not None and hint.radius_m == 0.0 and hint.position is None
        assert np.allclose(hint.T_cam_world, T_first)  # the last valid pose: the first cold relocalization's
        assert f.result.status == VALID
        # too old: no hint
        tracker._set_state(6 * NS, LOST, "test")
        tracker.relocalize(_frame(tm, T0), TRAIN_CAM, int(5 * NS + (tracker.config.heading_hint_s + 1) * NS))
        assert seen[-1] is None
        # the verifier's reset forgets it
        tracker.relocalize(_frame(tm, T0), TRAIN_CAM, 200 * NS)
        tracker.reset(201 * NS, "verifier: test")
        tracker.relocalize(_frame(tm, T0), TRAIN_CAM, 202 * NS)
        assert seen[-1] is None
    finally:
        del loc.localize  # the instance attribute: the class method again
