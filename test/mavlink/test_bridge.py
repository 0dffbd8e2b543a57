"""MavlinkBridge end to end over loopback UDP: what reaches the autopilot for given localization results."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from hi2gsloc_ros.geometry.geodesy import GeoOrigin
from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID
from hi2gsloc_ros.mavlink.bridge import BridgeConfig, MavlinkBridge
from hi2gsloc_ros.mavlink.frames import extrinsics_T_body_cam
from hi2gsloc_ros.mavlink.link import LinkConfig
from hi2gsloc_ros.mavlink.messages import MavlinkConfigError

from .helpers import FakeAutopilot, euler_zyx_from_wxyz, free_udp_port, mavlink2, yaw_pose
from .test_frames import _enu_to_geodetic_via_ecef

POSE_TYPES = {"ODOMETRY", "VISION_POSITION_ESTIMATE"}
T_NADIR = extrinsics_T_body_cam("nadir")


@pytest.fixture
def autopilot():
    ap = FakeAutopilot()
    yield ap
    ap.close()


@pytest.fixture
def make_bridge(autopilot):
    bridges = []

    def make(url=None, **cfg):
        cfg.setdefault("max_age_ms", 60000.0)  # stamps in these tests lie a few seconds in the past
        b = MavlinkBridge(BridgeConfig(**cfg), LinkConfig(connection=url or autopilot.url, system_id=1,
                                                          reconnect_min_s=0.1, reconnect_max_s=0.3))
        b.start()
        bridges.append(b)
        if url is None:
            autopilot.wait_for_peer()
        return b

    yield make
    for b in bridges:
        b.close()


def cam_pose(T_map_body, T_body_cam=T_NADIR):
    """The camera pose the localizer would report for a vehicle pose."""
    return T_map_body @ T_body_cam


def feed(bridge, stamp_ns, T_map_body, status=VALID, confidence=0.8, cov=None, validity_first=False,
         with_pose=True):
    """One image's outputs, pose and validity record in either order; returns the outcome of the second."""
    out = None
    if validity_first:
        out = bridge.on_validity(stamp_ns, status, confidence)
    if with_pose:
        out = bridge.on_pose(stamp_ns, cam_pose(T_map_body), cov)
    if not validity_first:
        out = bridge.on_validity(stamp_ns, status, confidence)
    return out


def test_odometry_values_for_a_known_pose(make_bridge, autopilot):
    bridge = make_bridge(profile="px4")
    stamp = time.time_ns() - 50_000_000
    cov = np.diag([0.01, 0.04, 0.09, 1e-4, 4e-4, 9e-4])
    assert feed(bridge, stamp, yaw_pose(1.0, 2.0, 3.0, 0.0), confidence=0.8, cov=cov) == "sent"
    (m,) = autopilot.collect(1.0, types=POSE_TYPES, until=bool)
    assert m.get_type() == "ODOMETRY"
    assert m.time_usec == stamp // 1000  # the image stamp, not the send time
    assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -3.0), abs=1e-6)
    roll, pitch, yaw = euler_zyx_from_wxyz(m.q)
    assert (roll, pitch, yaw) == (pytest.approx(0, abs=1e-4), pytest.approx(0, abs=1e-4), pytest.approx(90, abs=1e-4))
    assert (m.frame_id, m.child_frame_id) == (mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD)
    assert m.estimator_type == 2
    assert m.quality == 80  # round(1 + 99 * 0.8) = 80
    assert m.reset_counter == 0
    assert all(math.isnan(v) for v in (m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed))
    assert math.isnan(m.velocity_covariance[0])
    diag = [m.pose_covariance[i] for i in (0, 6, 11, 15, 18, 20)]
    assert diag == pytest.approx([0.04, 0.01, 0.09, 4e-4, 1e-4, 9e-4], rel=1e-6)


def test_vision_position_estimate_values(make_bridge, autopilot):
    bridge = make_bridge(message="vision_position_estimate")
    stamp = time.time_ns()
    feed(bridge, stamp, yaw_pose(-4.0, 7.5, 12.0, 30.0), cov=np.diag([0.25, 0.01, 0.04, 1e-3, 2e-3, 3e-3]))
    (m,) = autopilot.collect(1.0, types=POSE_TYPES, until=bool)
    assert m.get_type() == "VISION_POSITION_ESTIMATE"
    assert m.usec == stamp // 1000
    assert (m.x, m.y, m.z) == pytest.approx((7.5, -4.0, -12.0), abs=1e-5)
    assert math.degrees(m.yaw) == pytest.approx(60.0, abs=1e-4)
    assert m.roll == pytest.approx(0.0, abs=1e-6) and m.pitch == pytest.approx(0.0, abs=1e-6)
    assert [m.covariance[i] for i in (0, 6, 11, 15, 18, 20)] == pytest.approx([0.01, 0.25, 0.04, 2e-3, 1e-3, 3e-3])
    assert m.reset_counter == 0


@pytest.mark.parametrize("profile, north, expected", [
    ("px4", True, (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD)),
    ("px4", False, (mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD)),
    ("ardupilot", True, (mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD)),
])
def test_profile_frame_ids(make_bridge, autopilot, profile, north, expected):
    bridge = make_bridge(profile=profile, map_north_aligned=north)
    feed(bridge, time.time_ns(), yaw_pose(0, 0, 5, 0))
    (m,) = autopilot.collect(1.0, types=POSE_TYPES, until=bool)
    assert (m.frame_id, m.child_frame_id) == expected


def test_reset_counter_after_invalid_gap_and_jump(make_bridge, autopilot):
    bridge = make_bridge(invalid_gap_s=1.0, jump_threshold_m=2.0, jump_threshold_deg=20.0)
    t0 = time.time_ns() - 10_000_000_000
    s = lambda sec: t0 + int(sec * 1e9)  # noqa: E731
    feed(bridge, s(0.0), yaw_pose(0, 0, 10, 0))  # first pose: 0
    feed(bridge, s(0.2), yaw_pose(0.5, 0, 10, 0))  # small step: 0
    feed(bridge, s(0.4), yaw_pose(0.6, 0, 10, 0), status=FAILED, with_pose=False)
    feed(bridge, s(0.8), yaw_pose(0.6, 0, 10, 0), status=UNRELIABLE)  # a pose that its record then rejects
    feed(bridge, s(1.0), yaw_pose(0.6, 0, 10, 0), status=FAILED, with_pose=False)
    # 1.3 s after the last sent one, invalid in between: 1
    feed(bridge, s(1.5), yaw_pose(0.8, 0, 10, 0), validity_first=True)
    feed(bridge, s(1.7), yaw_pose(4.0, 0, 10, 0))  # 3.2 m jump: 2
    feed(bridge, s(1.9), yaw_pose(4.1, 0, 10, 25.0))  # 25° turn: 3
    feed(bridge, s(2.1), yaw_pose(4.2, 0, 10, 25.0))  # nothing special: 3
    feed(bridge, s(3.6), yaw_pose(4.3, 0, 10, 25.0))  # 1.5 s gap but no invalid result in between: 3
    got = autopilot.collect(1.5, types=POSE_TYPES, until=lambda ms: len(ms) >= 7)
    assert [m.time_usec for m in got] == [s(t) // 1000 for t in (0.0, 0.2, 1.5, 1.7, 1.9, 2.1, 3.6)]
    assert [m.reset_counter for m in got] == [0, 0, 1, 2, 3, 3, 3]
    st = bridge.stats()
    assert st.reset_counter == 3 and st.resets == 3
    assert "jump" in st.last_reset_reason
    assert st.invalid_results == 3 and st.dropped.get("not_valid") == 1  # the UNRELIABLE one had a pose


def test_tracker_reinitialization_increments_reset_counter(make_bridge, autopilot):
    """A change of the tracker's reset counter (in its validity records) between two sent poses is a reset, even
    without a jump or an invalid gap; and the EKF gets the confidence as quality."""
    bridge = make_bridge(invalid_gap_s=10.0, jump_threshold_m=50.0)
    t0 = time.time_ns() - 5_000_000_000
    for k, tracker_reset in enumerate([1, 1, 2, 2]):
        stamp = t0 + k * 100_000_000
        bridge.on_pose(stamp, cam_pose(yaw_pose(0.1 * k, 0, 10, 0)))
        bridge.on_validity(stamp, VALID, 0.25 * (k + 1), tracker_reset)
    got = autopilot.collect(1.5, types=POSE_TYPES, until=lambda ms: len(ms) >= 4)
    assert [m.reset_counter for m in got] == [0, 0, 1, 1]
    assert [m.quality for m in got] == [26, 51, 75, 100]
    assert "tracker re-initialized" in bridge.stats().last_reset_reason


@pytest.mark.parametrize("profile, limit_ms", [("px4", 300.0), ("ardupilot", 250.0)])
def test_age_limit_follows_the_profile_and_latency_is_reported(make_bridge, autopilot, profile, limit_ms):
    bridge = make_bridge(profile=profile, max_age_ms=0.0)
    assert bridge.config.max_age_s * 1000 == limit_ms and bridge.stats().max_age_ms == limit_ms
    now = time.time_ns()
    late = now - int((limit_ms + 50) * 1e6)  # just beyond what the EKF could fuse
    assert feed(bridge, late, yaw_pose(0, 0, 10, 0), validity_first=True) == "dropped:too_old"
    fresh = now - 100_000_000  # 100 ms old
    assert feed(bridge, fresh, yaw_pose(0, 0, 10, 0), validity_first=True) == "sent"
    st = bridge.stats()
    assert 100.0 <= st.latency_ms_p50 < limit_ms and st.dropped == {"too_old": 1}
    assert len(autopilot.collect(1.0, types=POSE_TYPES, until=bool)) == 1


def test_invalid_results_send_nothing(make_bridge, autopilot):
    bridge = make_bridge()
    now = time.time_ns()
    assert feed(bridge, now, yaw_pose(0, 0, 5, 0), status=FAILED) == "dropped:not_valid"
    got = feed(bridge, now + 100_000_000, yaw_pose(0, 0, 5, 0), status=UNRELIABLE, validity_first=True)
    assert got == "dropped:not_valid"
    bridge.on_validity(now + 200_000_000, FAILED, 0.0)  # a failed image without any pose
    assert autopilot.collect(0.6, types=POSE_TYPES) == []
    assert bridge.stats().poses_sent == 0


def test_each_pose_sent_once_never_stale(make_bridge, autopilot):
    bridge = make_bridge()
    now = time.time_ns()
    T = yaw_pose(1, 1, 5, 0)
    assert feed(bridge, now, T) == "sent"
    assert bridge.on_pose(now, cam_pose(T)) == "dropped:duplicate"  # the same stamp again
    assert bridge.on_validity(now, VALID, 0.9) == "recorded"
    assert bridge.on_pose(now - 10_000_000, cam_pose(T)) == "dropped:out_of_order"
    for _ in range(10):  # nothing new arrives: nothing is re-sent to keep fusion alive
        bridge.poll()
    got = autopilot.collect(1.2, types=POSE_TYPES)
    assert len(got) == 1 and got[0].time_usec == now // 1000
    assert bridge.stats().dropped == {"duplicate": 1, "out_of_order": 1}


def test_too_old_pose_is_dropped(make_bridge, autopilot):
    bridge = make_bridge(max_age_ms=500.0)
    old = time.time_ns() - 2_000_000_000
    assert bridge.on_validity(old, VALID, 0.9) == "recorded"
    assert bridge.on_pose(old, cam_pose(yaw_pose(0, 0, 5, 0))) == "dropped:too_old"
    assert autopilot.collect(0.4, types=POSE_TYPES) == []
    assert bridge.stats().dropped == {"too_old": 1}


@pytest.mark.parametrize("require", [True, False])
def test_pose_without_validity_record(make_bridge, autopilot, require):
    bridge = make_bridge(validity_timeout_s=0.1, require_validity=require)
    stamp = time.time_ns()
    assert bridge.on_pose(stamp, cam_pose(yaw_pose(0, 0, 5, 0))) == "pending"
    got = autopilot.collect(0.6, types=POSE_TYPES, tick=bridge.poll, until=bool)
    if require:
        assert got == [] and bridge.stats().dropped == {"no_validity": 1}
    else:
        assert len(got) == 1 and got[0].quality == 0 and got[0].time_usec == stamp // 1000


def test_geo_origin_sent_until_acknowledged(make_bridge, autopilot):
    origin = GeoOrigin(47.397742, 8.545594, 488.25)
    bridge = make_bridge(geo_origin=origin, origin_period_s=0.15, origin_max_sends=20)
    assert autopilot.collect(0.3, types={"SET_GPS_GLOBAL_ORIGIN"}, tick=bridge.poll) == []  # not before it is heard
    autopilot.heartbeat()
    got = autopilot.collect(1.0, types={"SET_GPS_GLOBAL_ORIGIN"}, tick=bridge.poll, until=lambda ms: len(ms) >= 2)
    assert len(got) >= 2  # repeated while unacknowledged
    m = got[0]
    assert (m.target_system, m.latitude, m.longitude, m.altitude) == (1, 473977420, 85455940, 488250)
    autopilot.conn.mav.gps_global_origin_send(473977420, 85455940, 488250)
    time.sleep(0.1)
    autopilot.collect(0.2, types={"SET_GPS_GLOBAL_ORIGIN"}, tick=bridge.poll)
    assert bridge.stats().origin_acknowledged
    assert autopilot.collect(0.6, types={"SET_GPS_GLOBAL_ORIGIN"}, tick=bridge.poll) == []


def test_geo_origin_stops_after_max_sends(make_bridge, autopilot):
    bridge = make_bridge(geo_origin=GeoOrigin(10.0, 20.0, 30.0), origin_period_s=0.05, origin_max_sends=3)
    autopilot.heartbeat()
    got = autopilot.collect(0.8, types={"SET_GPS_GLOBAL_ORIGIN"}, tick=bridge.poll)
    assert len(got) == 3
    assert "without a matching GPS_GLOBAL_ORIGIN" in bridge.stats().origin_note


def test_gps_input_values(make_bridge, autopilot):
    origin = GeoOrigin(47.397742, 8.545594, 488.0)
    bridge = make_bridge(geo_origin=origin, gps_input=True, origin_period_s=100.0)
    stamp = time.time_ns()
    cov = np.diag([4.0, 9.0, 0.25, 1e-3, 1e-3, 1e-3])  # σe = 2 m, σn = 3 m, σu = 0.5 m
    feed(bridge, stamp, yaw_pose(100.0, 200.0, 10.0, 30.0), cov=cov)
    got = autopilot.collect(1.0, types={"GPS_INPUT", "ODOMETRY"}, until=lambda ms: len(ms) >= 2)
    gps = next(m for m in got if m.get_type() == "GPS_INPUT")
    odo = next(m for m in got if m.get_type() == "ODOMETRY")
    assert odo.frame_id == mavlink2.MAV_FRAME_LOCAL_NED  # a geo-referenced map is north-aligned
    lat, lon, alt = _enu_to_geodetic_via_ecef(47.397742, 8.545594, 488.0, 100.0, 200.0, 10.0)
    assert gps.lat == pytest.approx(lat * 1e7, abs=2)  # 1e-7 deg ≈ 1 cm
    assert gps.lon == pytest.approx(lon * 1e7, abs=2)
    assert gps.alt == pytest.approx(alt, abs=0.01)
    assert gps.time_usec == stamp // 1000
    assert gps.fix_type == 3
    assert gps.ignore_flags == (mavlink2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | mavlink2.GPS_INPUT_IGNORE_FLAG_VEL_VERT
                                | mavlink2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY)
    assert gps.horiz_accuracy == pytest.approx(math.sqrt(13.0), rel=1e-6)
    assert gps.vert_accuracy == pytest.approx(0.5, rel=1e-6)
    assert gps.hdop == pytest.approx(math.sqrt(13.0), rel=1e-6) and gps.vdop == pytest.approx(0.5, rel=1e-6)
    assert gps.satellites_visible == 10
    assert gps.yaw == 6000  # heading 60° in cdeg
    assert gps.time_week > 2000


def test_gps_input_needs_an_origin():
    with pytest.raises(MavlinkConfigError, match="gps_input needs a geo origin"):
        BridgeConfig(gps_input=True).validate()
    with pytest.raises(MavlinkConfigError, match="profile must be one of"):
        MavlinkBridge(BridgeConfig(profile="inav"), LinkConfig())


@pytest.mark.parametrize("url, state", [("not-a-connection", "invalid"), ("udpin:127.0.0.1:{busy}", "error")])
def test_link_problems_never_stop_consuming_poses(url, state):
    import socket

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    bridge = MavlinkBridge(BridgeConfig(), LinkConfig(connection=url.format(busy=busy.getsockname()[1]),
                                                      reconnect_min_s=0.1, reconnect_max_s=0.2))
    bridge.start()
    try:
        time.sleep(0.2)
        now = time.time_ns()
        for i in range(5):
            assert feed(bridge, now + i * 1000, yaw_pose(i, 0, 5, 0)) == "dropped:link_down"
        st = bridge.stats()
        assert st.link.state == state
        assert st.poses_received == 5 and st.dropped == {"link_down": 5}
        assert st.link.message  # a readable reason
    finally:
        bridge.close()
        busy.close()


def test_no_autopilot_listening_poses_still_sent():
    bridge = MavlinkBridge(BridgeConfig(), LinkConfig(connection=f"udpout:127.0.0.1:{free_udp_port()}",
                                                      autopilot_timeout_s=0.2))
    bridge.start()
    try:
        time.sleep(0.4)
        assert feed(bridge, time.time_ns(), yaw_pose(0, 0, 5, 0)) == "sent"
        st = bridge.stats()
        assert st.link.state == "no_autopilot" and "no autopilot heartbeat" in st.link.message
    finally:
        bridge.close()


def test_50hz_stream_arrives_complete_in_order_and_fast(make_bridge, autopilot):
    import threading

    bridge = make_bridge(max_age_ms=500.0)
    fed_at: dict[int, float] = {}
    n = 100

    def feeder():
        for i in range(n):
            stamp = time.time_ns()
            fed_at[stamp // 1000] = time.monotonic()
            feed(bridge, stamp, yaw_pose(0.02 * i, 0, 10, 0))
            time.sleep(0.02)

    t = threading.Thread(target=feeder)
    t.start()
    try:
        got = autopilot.collect(6.0, types=POSE_TYPES, until=lambda ms: len(ms) >= n)
    finally:
        t.join()
    arrivals = [ts for ts, m in autopilot.received if m.get_type() == "ODOMETRY"]
    stamps = [m.time_usec for m in got]
    assert len(got) == n and stamps == sorted(stamps) and len(set(stamps)) == n
    latency_ms = sorted((a - fed_at[s]) * 1000 for a, s in zip(arrivals, stamps))
    median, worst = latency_ms[n // 2], latency_ms[-1]
    print(f"\n50 Hz stream: {n} poses, bridge-to-autopilot latency median {median:.2f} ms, max {worst:.2f} ms")
    assert median < 20.0 and worst < 200.0  # generous bounds for a loaded 2-core machine
    st = bridge.stats()
    assert st.poses_sent == n and st.link.queue_dropped == 0 and st.link.expired_dropped == 0


def test_pose_without_validity_record_keeps_the_tracker_reset_counter(make_bridge, autopilot):
    """A pose sent without its record (require_validity false) says nothing about the tracker: a change of the
    tracker's counter across it still increments ours."""
    bridge = make_bridge(validity_timeout_s=0.05, require_validity=False, invalid_gap_s=10.0, jump_threshold_m=50.0)
    t0 = time.time_ns() - 2_000_000_000
    for k, tracker_reset in enumerate([1, None, 2]):
        stamp = t0 + k * 100_000_000
        bridge.on_pose(stamp, cam_pose(yaw_pose(0.1 * k, 0, 10, 0)))
        if tracker_reset is None:
            autopilot.collect(0.3, types=POSE_TYPES, tick=bridge.poll)  # the record never comes
        else:
            bridge.on_validity(stamp, VALID, 0.5, tracker_reset)
    got = [m for _, m in autopilot.received if m.get_type() in POSE_TYPES]
    got += autopilot.collect(1.0, types=POSE_TYPES, until=lambda ms: len(got) + len(ms) >= 3)
    assert [m.reset_counter for m in got] == [0, 0, 1]


def test_latency_compensation_carries_a_late_pose_with_the_vehicle_odometry(make_bridge, autopilot):
    """The autopilot reports the vehicle flying north at 1 m/s (LOCAL_POSITION_NED + ATTITUDE on the link, after
    the bridge asked for them); a pose captured 1 s ago is sent 1 m further north, stamped now, its variance
    grown by (0.1 m/s x 1 s)^2, instead of being dropped as too old."""
    autopilot.autopilot = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    bridge = make_bridge(profile="ardupilot", max_age_ms=0.0, latency_compensation=True,
                         compensation_drift_mps=0.1)
    start = time.monotonic()
    requests = []

    def stream():  # 20 Hz odometry, heading north (NED yaw 0), moving north at 1 m/s
        bridge.poll()
        t = time.monotonic() - start
        if int(t * 20) != getattr(stream, "k", -1):
            stream.k = int(t * 20)
            if stream.k % 20 == 0:
                autopilot.heartbeat()
            autopilot.conn.mav.attitude_send(int(t * 1000), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            autopilot.conn.mav.local_position_ned_send(int(t * 1000), 1.0 * t, 0.0, -10.0, 1.0, 0.0, 0.0)

    requests = autopilot.collect(1.5, types={"COMMAND_LONG"}, tick=stream)
    assert {int(m.param1) for m in requests if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL} == {30, 32}
    stamp = time.time_ns() - 1_000_000_000
    cov = np.diag([0.01] * 3 + [1e-4] * 3)
    assert feed(bridge, stamp, yaw_pose(0.0, 0.0, 10.0, 90.0), cov=cov, validity_first=True) == "sent"
    got = autopilot.collect(1.0, types={"ODOMETRY"}, tick=stream, until=bool)
    assert len(got) == 1
    m = got[0]
    assert abs(m.x - 1.0) < 0.1 and abs(m.y) < 0.05 and abs(m.z + 10.0) < 0.05  # NED: 1 m north of the capture
    assert abs(m.time_usec - time.time_ns() // 1000) < 300_000  # stamped at the send time, not the capture
    assert m.pose_covariance[0] == pytest.approx(0.01 + 0.1**2, rel=0.05)
    st = bridge.stats()
    assert st.poses_propagated == 1 and st.dropped == {}


def test_latency_compensation_without_odometry_drops_late_poses(make_bridge, autopilot):
    bridge = make_bridge(profile="ardupilot", max_age_ms=0.0, latency_compensation=True)
    late = time.time_ns() - 1_000_000_000
    assert feed(bridge, late, yaw_pose(0, 0, 10, 0), validity_first=True) == "dropped:no_odometry"
    fresh = time.time_ns() - 50_000_000
    assert feed(bridge, fresh, yaw_pose(0, 0, 10, 0), validity_first=True) == "sent"  # within max_age: as is
    assert bridge.stats().poses_propagated == 0
