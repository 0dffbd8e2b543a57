"""Message <-> core conversions (no DDS needed) and the node-side plumbing classes."""

import math
import threading
import time

import numpy as np
import pytest
from builtin_interfaces.msg import Time

from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.localize.result import LocalizationResult, StageEstimate
from hi2gsloc_ros.nodes.common import CameraInfoCache, LatestOnlyWorker, StampBuffer
from hi2gsloc_ros.nodes.conversions import (
    ERROR,
    OK,
    WARN,
    CameraInfoError,
    T_base_cam_from_params,
    T_cam_world_from_pose_msg,
    T_map_base,
    camera_from_camera_info,
    covariance_with_floor,
    geo_origin_from_manifest,
    geodetic_to_enu,
    ns_to_stamp,
    parse_validity,
    pose_with_covariance_msg,
    stamp_to_ns,
    validity_from_result,
    validity_msg,
)

from ._harness import TINY_CAMERA, camera_info_msg


def test_stamp_round_trip():
    for ns in (0, 1, 999_999_999, 1_700_000_000_123_456_789):
        assert stamp_to_ns(ns_to_stamp(ns)) == ns
    assert ns_to_stamp(1_500_000_000).sec == 1 and ns_to_stamp(1_500_000_000).nanosec == 500_000_000


def test_pose_message_is_camera_to_map():
    T = look_at(np.array([3.0, 4.0, 50.0]), np.array([3.5, 4.0, 0.0]), up=np.array([0.0, 1.0, 0.0]))
    m = pose_with_covariance_msg(T, covariance_with_floor(None, 0.1, 0.01), Time(sec=5), "map")
    p = m.pose.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], [3.0, 4.0, 50.0], atol=1e-12)  # camera centre in map
    np.testing.assert_allclose(T_cam_world_from_pose_msg(m.pose.pose), T, atol=1e-12)
    assert m.header.frame_id == "map" and m.header.stamp.sec == 5


def test_covariance_floor_never_zero_and_keeps_correlations():
    c = covariance_with_floor(None, 0.01, math.radians(0.1))
    assert np.allclose(np.diag(np.reshape(c, (6, 6))), [1e-4] * 3 + [math.radians(0.1) ** 2] * 3)
    C = np.diag([1e-8, 0.04, 0.09, 1e-10, 1e-2, 1e-2])
    C[0, 1] = C[1, 0] = 1e-9
    out = np.reshape(covariance_with_floor(C, 0.01, 0.001), (6, 6))
    np.testing.assert_allclose(np.diag(out), [1e-4, 0.04, 0.09, 1e-6, 1e-2, 1e-2])
    assert out[0, 1] == 1e-9 and np.all(np.linalg.eigvalsh(out) > 0)
    out = np.reshape(covariance_with_floor(np.full((6, 6), np.nan), 0.01, 0.001, 0.5, 0.02), (6, 6))
    np.testing.assert_allclose(np.diag(out), [0.25] * 3 + [4e-4] * 3)
    with pytest.raises(ValueError, match="positive"):
        covariance_with_floor(None, 0.0, 0.1)


def test_camera_info_conversion_and_errors():
    cam = camera_from_camera_info(camera_info_msg(TINY_CAMERA, 0))
    assert cam == TINY_CAMERA
    m = camera_info_msg(TINY_CAMERA, 0)
    m.d = [-0.1, 0.01, 0.0, 0.0, 0.0]
    distorted = camera_from_camera_info(m)
    assert distorted.is_distorted and distorted.pinhole().fx == TINY_CAMERA.fx
    cases = [
        (dict(width=0), "size must be positive"),
        (dict(k0=float("nan")), "focal length is not finite"),
        (dict(k0=0.0, k4=0.0), "uncalibrated"),
        (dict(k4=-1.0), "must be positive"),
        (dict(k2=float("inf")), "principal point is not finite"),
        (dict(d=[float("nan")] * 5), "distortion d has non-finite"),
    ]
    for change, match in cases:
        m = camera_info_msg(TINY_CAMERA, 0)
        for key, v in change.items():
            if key.startswith("k"):
                m.k[int(key[1:])] = v
            else:
                setattr(m, key, v)
        with pytest.raises(CameraInfoError, match=match):
            camera_from_camera_info(m)


def test_geodetic_to_enu_and_manifest_origin():
    e = geodetic_to_enu(47.0, 8.0 + 1e-3, 400.0, 47.0, 8.0, 400.0)
    lat = math.radians(47.0)
    n_radius = 6378137.0 / math.sqrt(1 - 6.69437999014e-3 * math.sin(lat) ** 2)  # WGS84 prime vertical
    assert e[0] == pytest.approx((n_radius + 400.0) * math.cos(lat) * math.radians(1e-3), rel=1e-6)
    assert abs(e[1]) < 0.01 and abs(e[2]) < 0.01
    n = geodetic_to_enu(47.001, 8.0, 410.0, 47.0, 8.0, 400.0)
    assert n[1] == pytest.approx(111.19, rel=2e-3) and n[2] == pytest.approx(10.0, abs=0.01)
    manifest = {"frame": {"geo_origin": {"latitude": 1, "longitude": 2, "altitude": 3}}}
    assert geo_origin_from_manifest(manifest) == (1, 2, 3)
    assert geo_origin_from_manifest({"frame": {"geo_origin": None}}) is None
    with pytest.raises(ValueError, match="finite"):
        geodetic_to_enu(float("nan"), 0, 0, 0, 0, 0)


def test_forward_camera_extrinsics_and_base_pose():
    T_base_cam = T_base_cam_from_params([0.1, 0.0, -0.05], [-math.pi / 2, 0.0, -math.pi / 2])
    # optical z (forward) is base x, optical x (right) is base -y, optical y (down) is base -z (REP-103)
    np.testing.assert_allclose(T_base_cam[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T_base_cam[:3, :3] @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(T_base_cam[:3, :3] @ [0, 1, 0], [0, 0, -1], atol=1e-12)
    T_cam_world = look_at(np.array([10.0, 0, 5.0]), np.array([20.0, 0, 5.0]))  # facing east, level
    T = T_map_base(T_cam_world, T_base_cam)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-9)  # base faces east = identity in ENU
    np.testing.assert_allclose(T[:3, 3], [9.9, 0.0, 5.05], atol=1e-9)


def test_validity_record_round_trip():
    arr = validity_msg(ns_to_stamp(42), "cam", "dense_refiner: validity", "unreliable", "iterates disagree",
                       confidence=0.25, inliers=30, matches=80, timings_ms={"dense": 12.5}, stage="dense")
    assert arr.status[0].level == WARN and arr.header.stamp.nanosec == 42
    d = parse_validity(arr)
    assert d == {"stamp_ns": 42, "frame_id": "cam", "level": WARN, "status": "unreliable",
                 "reason": "iterates disagree", "confidence": 0.25, "inliers": 30, "matches": 80,
                 "timings_ms": {"dense": 12.5}, "stage": "dense"}
    T = np.eye(4)
    r = LocalizationResult("valid", "", T, StageEstimate("sparse", T, 10, 9), [StageEstimate("dense_1", T, 50, 40)],
                           {"total": 3.0}, 0.8)
    d = parse_validity(validity_from_result(ns_to_stamp(1), "cam", "x", r, {"queue": 1.0}))
    assert d["level"] == OK and d["inliers"] == 40 and d["timings_ms"] == {"total": 3.0, "queue": 1.0}
    assert parse_validity(validity_msg(ns_to_stamp(1), "c", "x", "failed", "no pose"))["level"] == ERROR
    with pytest.raises(ValueError, match="unknown status"):
        validity_msg(ns_to_stamp(1), "c", "x", "maybe", "")


def test_stamp_buffer_pairs_nearest_within_slop_and_is_bounded():
    b = StampBuffer(3)
    for s in (10, 20, 30):
        assert b.put(s, f"m{s}") == []
    assert b.put(40, "m40") == [(10, "m10")]
    assert b.pop_nearest(22, 5) == (20, "m20")
    assert b.pop_nearest(22, 5) is None and len(b) == 2
    assert b.pop_older_than(35) == [(30, "m30")] and len(b) == 1


def test_camera_info_cache_reuse_and_sample_and_hold():
    c = CameraInfoCache()
    assert c.lookup(0, 10) is None
    a = camera_info_msg(TINY_CAMERA, 100)
    c.put(a)
    assert c.lookup(10**12, 10) is a  # one calibration: reused whatever the stamp
    b = camera_info_msg(TINY_CAMERA.scaled(64, 48), 1000)
    c.put(b)
    assert c.changed
    assert c.lookup(1005, 10) is b and c.lookup(500, 10) is a and c.lookup(5000, 10) is b
    assert c.lookup(50, 10) is None  # before any calibration of a changing camera: refused, not guessed


def test_latest_only_worker_keeps_newest_and_survives_errors():
    done, errors = [], []
    gate = threading.Event()

    def handle(x):
        if x == "boom":
            raise RuntimeError("bad item")
        gate.wait(5)
        done.append(x)

    w = LatestOnlyWorker("t", handle, lambda item, e: errors.append((item, str(e))))
    try:
        assert w.submit(1) is None
        time.sleep(0.1)  # 1 is being processed (blocked on the gate)
        assert w.submit(2) is None
        assert w.submit(3) == 2  # 2 was stale: replaced and handed back
        gate.set()
        assert w.wait_idle(5)
        assert done == [1, 3]
        w.submit("boom")
        assert w.wait_idle(5) and errors == [("boom", "bad item")]
        w.submit(4)
        assert w.wait_idle(5) and done == [1, 3, 4]  # still alive after the error
    finally:
        w.stop()
    assert not w._thread.is_alive()
    with pytest.raises(RuntimeError, match="stopped"):
        w.submit(5)



def test_localizing_nodes_shorten_the_gil_switch_interval():
    """A localizing node sets the process's GIL switch interval to 0.5 ms (the executor thread otherwise holds
    the GIL up to 5 ms each time the localizer's threads release it), and never lengthens a shorter one."""
    import sys

    from hi2gsloc_ros.nodes.common import GIL_SWITCH_INTERVAL_S, shorten_gil_switch_interval

    before = sys.getswitchinterval()
    try:
        sys.setswitchinterval(0.005)
        shorten_gil_switch_interval()
        assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_INTERVAL_S)
        sys.setswitchinterval(0.0001)
        shorten_gil_switch_interval()
        assert sys.getswitchinterval() == pytest.approx(0.0001)
    finally:
        sys.setswitchinterval(before)
