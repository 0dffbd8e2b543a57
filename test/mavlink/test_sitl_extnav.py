"""ArduPilot SITL (EKF3) fuses the bridge's ODOMETRY: the bridge (mavlink.bridge + mavlink.link, the code the
mavlink_bridge node runs) is the only position, velocity and yaw source (sitl.EXTNAV_PARAMS, GPS off).

One SITL per module (a reboot costs seconds); the tests run in file order on it, each with a new bridge. The
vehicle sits on the ground, disarmed; we move the pose and the EKF must follow. What EKF3 reported is printed
(``pytest -s``) and recorded in docs/MAVLINK.md.
"""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

from hi2gsloc_ros.geometry.geodesy import AMSL, GeoOrigin
from hi2gsloc_ros.mavlink.bridge import BridgeConfig, MavlinkBridge
from hi2gsloc_ros.mavlink.frames import extrinsics_T_body_cam
from hi2gsloc_ros.mavlink.link import LinkConfig
from hi2gsloc_ros.nodes.mavlink_bridge import MavlinkBridgeNode
from test.nodes._harness import Graph
from test.nodes.test_mavlink_bridge_node import RELIABLE10, RELIABLE50, pose_msg, validity

from .helpers import mavlink2, yaw_pose
from .sitl import (
    EKF_CONST_POS_MODE,
    EKF_POSITION_FUSED,
    EXTNAV_PARAMS,
    configured_sitl,
    feed_poses,
    ned_of_enu,
    sitl_binary_or_skip_reason,
)

BINARY, SKIP_REASON = sitl_binary_or_skip_reason()
pytestmark = pytest.mark.skipif(bool(SKIP_REASON), reason=SKIP_REASON)

T_NADIR = extrinsics_T_body_cam("nadir")
NODE_DOMAIN_ID = 88  # this file's own DDS domain for the node test
# SITL's home (the vehicle's simulated position) as the map's geo origin: the bridge sends it as
# SET_GPS_GLOBAL_ORIGIN, which EKF3 needs before it uses external navigation.
SITL_ORIGIN = GeoOrigin(-35.363262, 149.165237, 584.0, AMSL)
POS_STD_M = 0.3  # the position sigma we send (ArduPilot takes max(its VISO_POS_M_NSE 0.2, what we send))
COVARIANCE = np.diag([POS_STD_M**2] * 3 + [math.radians(2.0) ** 2] * 3)
# The map point the vehicle is held at: ENU (-1, 2, 0) = NED (2, -1, 0), facing north. Height 0: see
# docs/MAVLINK.md on EKF3's first ExtNav height.
BASE = np.array([-1.0, 2.0, 0.0])
# STATUSTEXT that would say EKF3 stopped using or rejected our feed.
FAILURE_TEXT = re.compile(r"(?i)(ext.?nav|visual|viso).*(fail|lost|timeout|unhealthy|reject)|stopped aiding|"
                          r"position lost|navigation failure")


@pytest.fixture(scope="module")
def sitl():
    with configured_sitl(BINARY, EXTNAV_PARAMS) as s:
        yield s


@pytest.fixture
def make_bridge(sitl):
    bridges = []

    def make(**cfg):
        cfg.setdefault("profile", "ardupilot")
        cfg.setdefault("geo_origin", SITL_ORIGIN)
        b = MavlinkBridge(BridgeConfig(**cfg), LinkConfig(connection=sitl.bridge_url, system_id=1))
        b.start()
        bridges.append(b)
        sitl.wait_for(lambda: b.link.status().autopilot_alive, 5.0, "the bridge to hear the SITL heartbeat")
        return b

    yield make
    for b in bridges:
        b.close()


def settle_at_base(sitl, bridge, timeout_s: float = 10.0) -> float:
    """Feed BASE until LOCAL_POSITION_NED has stayed within 0.15 m of it for 1 s: the tests that follow start from a
    converged EKF, not from what the previous test left (e.g. a velocity error). Returns the seconds it took."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        feed_poses(bridge, 1.0, held(), covariance=COVARIANCE, T_body_cam=T_NADIR)
        errs = [horizontal_error(m, BASE) for _, m in sitl.messages("LOCAL_POSITION_NED", time.monotonic() - 1.0)]
        if errs and max(errs) < 0.15:
            return time.monotonic() - start
    raise AssertionError(f"EKF3 did not settle within 0.15 m of the pose we send in {timeout_s:g} s: {errs}")


def held(p_enu=BASE, yaw_deg=90.0):
    return lambda t: yaw_pose(*p_enu, yaw_deg)


def fused(flags: int) -> bool:
    return (flags & EKF_POSITION_FUSED) == EKF_POSITION_FUSED and not flags & EKF_CONST_POS_MODE


def horizontal_error(lpn, p_enu) -> float:
    n, e, _ = ned_of_enu(p_enu)
    return math.hypot(lpn.x - n, lpn.y - e)


def vision_healthy(sys_status) -> bool:
    bit = mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    return bool(sys_status.onboard_control_sensors_health & bit)


def ekf_flags_since(sitl, since: float) -> list[int]:
    return [m.flags for _, m in sitl.messages("EKF_STATUS_REPORT", since)]


def test_odometry_at_tracker_rate_is_fused_and_followed(sitl, make_bridge):
    """(a) 10 Hz ODOMETRY, 40 ms capture latency: EKF3 starts using it, its flags show ExtNav position fusion, and
    LOCAL_POSITION_NED follows a 0.5 m radius circle at 0.2 m/s within the 3 sigma we send (median within 1)."""
    bridge = make_bridge()
    start = time.monotonic()
    # One full circle at 0.2 m/s, ending at BASE. The simulated vehicle does not move (its IMU says so), so EKF3
    # lags a pose that does: a 10 s circle at 0.31 m/s gave a 0.25 m median error, this one ~0.13 m.
    radius, omega, hold_s = 0.5, 2 * math.pi / 16.0, 3.0

    def trajectory(t):
        a = omega * max(t - hold_s, 0.0)
        return yaw_pose(BASE[0] + radius * math.sin(a), BASE[1] + radius * (1 - math.cos(a)), BASE[2], 90.0)

    feed_poses(bridge, hold_s + 16.5, trajectory, covariance=COVARIANCE, T_body_cam=T_NADIR)
    texts = sitl.statustexts(start)
    print("STATUSTEXT:", texts)
    assert any("is using external nav data" in t for t in texts), texts
    assert not [t for t in texts if FAILURE_TEXT.search(t)], texts
    # From 2 s on (the EKF's alignment), every EKF_STATUS_REPORT shows the position fused.
    flags = ekf_flags_since(sitl, start + 2.0)
    print("EKF_STATUS_REPORT flags:", sorted({f"{f:#06x}" for f in flags}))
    assert flags and all(fused(f) for f in flags), [f"{f:#06x}" for f in flags]
    errs_h, errs_v = [], []
    for t, lpn in sitl.messages("LOCAL_POSITION_NED", start + 2.0):
        truth = trajectory(t - start)[:3, 3]
        errs_h.append(horizontal_error(lpn, truth))
        errs_v.append(abs(lpn.z - ned_of_enu(truth)[2]))
    errs_h, errs_v = np.array(errs_h), np.array(errs_v)
    print(f"LOCAL_POSITION_NED vs sent: {len(errs_h)} samples, horizontal median {np.median(errs_h):.3f} max "
          f"{errs_h.max():.3f} m, vertical max {errs_v.max():.3f} m (sigma sent {POS_STD_M} m)")
    assert len(errs_h) > 100
    assert errs_h.max() < 3 * POS_STD_M and np.median(errs_h) < POS_STD_M
    assert errs_v.max() < 3 * POS_STD_M
    stats = bridge.stats()
    assert stats.origin_acknowledged, stats.origin_note
    assert stats.dropped == {}, stats.dropped


def test_the_node_over_dds_feeds_ekf3(sitl):
    """The mavlink_bridge node itself: PoseWithCovarianceStamped + validity records over DDS (real rclpy, own
    domain) -> the node -> ODOMETRY to SITL. A pose held 0.5 m east of where (a) left EKF3: LOCAL_POSITION_NED
    moves there and the flags stay fused."""
    graph = Graph(NODE_DOMAIN_ID)
    try:
        node = graph.add(MavlinkBridgeNode(context=graph.ctx, parameter_overrides=[
            Parameter("connection", value=sitl.bridge_url), Parameter("profile", value="ardupilot"),
            Parameter("geo_origin_source", value="parameters"),
            Parameter("geo_origin_lat_deg", value=SITL_ORIGIN.lat_deg),
            Parameter("geo_origin_lon_deg", value=SITL_ORIGIN.lon_deg),
            Parameter("geo_origin_alt_m", value=SITL_ORIGIN.amsl_alt_m)]))
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        pose_pub = graph.publisher(PoseWithCovarianceStamped, "/hi2gsloc/pose", RELIABLE10)
        val_pub = graph.publisher(DiagnosticArray, "/hi2gsloc/validity", RELIABLE50)
        graph.wait_matched(pose_pub)
        graph.wait_matched(val_pub)
        sitl.wait_for(lambda: node._bridge.link.status().autopilot_alive, 5.0, "the node's link to hear SITL")
        target = BASE + np.array([0.5, 0.0, 0.0])
        start = time.monotonic()
        while time.monotonic() - start < 6.0:
            stamp = node.get_clock().now().nanoseconds - 40_000_000
            pose_pub.publish(pose_msg(stamp, yaw_pose(*target, 90.0) @ T_NADIR,
                                      cov_diag=[POS_STD_M**2] * 3 + [math.radians(2.0) ** 2] * 3))
            val_pub.publish(validity(stamp, b"\x00", 0.8))
            time.sleep(0.1)
        stats = node._bridge.stats()
        errs = [horizontal_error(m, target) for _, m in sitl.messages("LOCAL_POSITION_NED", start + 4.0)]
        flags = ekf_flags_since(sitl, start)
        print(f"node: {stats.poses_sent} poses sent, dropped {stats.dropped}; LOCAL_POSITION_NED over the last 2 s "
              f"{min(errs):.3f}..{max(errs):.3f} m from the pose; flags {sorted({f'{f:#06x}' for f in flags})}")
        # Each pose leaves 40 ms after its capture stamp and crosses DDS and the node's executor: on this shared
        # 2-core machine one of the ~60 was once stalled past ArduPilot's 250 ms age limit (CI 12-22, capture ->
        # send p90 49 ms), and the bridge dropped and counted it, as it must. A systematic delay drops many.
        assert stats.poses_sent >= 50 and set(stats.dropped) <= {"too_old"}, stats
        assert stats.dropped.get("too_old", 0) <= 2, stats
        assert flags and all(fused(f) for f in flags)
        assert errs and max(errs) < POS_STD_M
    finally:
        graph.close()


def test_relocalization_jump_with_reset_counter_is_taken(sitl, make_bridge):
    """(b) a 10 m relocalization jump: the bridge increments reset_counter and EKF3 resets to the new pose at once
    (the same jump without a changed counter is rejected: the module's last test)."""
    bridge = make_bridge()
    settle_at_base(sitl, bridge)
    jumped = BASE + np.array([10.0, 0.0, 0.0])
    t_jump = time.monotonic()
    feed_poses(bridge, 2.0, held(jumped), covariance=COVARIANCE, T_body_cam=T_NADIR)
    stats = bridge.stats()
    assert stats.resets == 1 and "jump" in stats.last_reset_reason, stats
    lpns = sitl.messages("LOCAL_POSITION_NED", t_jump)
    took = next((t - t_jump for t, m in lpns if horizontal_error(m, jumped) < 0.3), None)
    print(f"jump of 10 m with reset_counter {stats.reset_counter}: LOCAL_POSITION_NED within 0.3 m after {took} s; "
          f"flags {sorted({f'{f:#06x}' for f in ekf_flags_since(sitl, t_jump)})}")
    assert took is not None and took < 1.0, [(round(t - t_jump, 2), m.x, m.y) for t, m in lpns[:20]]
    assert all(fused(f) for f in ekf_flags_since(sitl, t_jump + 1.0))



def test_feed_pause_degrades_and_recovers_nothing_stale(sitl, make_bridge):
    """(c) 3 s of LOST (validity records 'failed', no pose): nothing is sent; ArduPilot reports the vision position
    sensor unhealthy (SYS_STATUS health bit, its 300 ms timeout) while EKF3 dead-reckons with its flags unchanged
    (0x033f, on the ground) and its innovation test ratio frozen; on resumption the bridge increments
    reset_counter, the sensor is healthy again and EKF3 fuses at our pose."""
    bridge = make_bridge()
    settle_at_base(sitl, bridge)
    var_before = sitl.latest("EKF_STATUS_REPORT").pos_horiz_variance
    sent_before = bridge.link.status().sent.get("ODOMETRY", 0)
    t_pause = time.monotonic()
    feed_poses(bridge, 3.0, held(), status="failed")
    sent_during = bridge.link.status().sent.get("ODOMETRY", 0) - sent_before
    pause_flags = ekf_flags_since(sitl, t_pause)
    pause_health = [vision_healthy(m) for _, m in sitl.messages("SYS_STATUS", t_pause + 0.5)]
    var_pause = sitl.latest("EKF_STATUS_REPORT").pos_horiz_variance
    t_resume = time.monotonic()
    feed_poses(bridge, 4.0, held(), covariance=COVARIANCE, T_body_cam=T_NADIR)
    texts = sitl.statustexts(t_pause)
    var_after = sitl.latest("EKF_STATUS_REPORT").pos_horiz_variance
    print(f"pause: pos_horiz_variance before {var_before:.4g}, at its end {var_pause:.4g}, 4 s after resumption "
          f"{var_after:.4g}; vision position healthy during it {sorted(set(pause_health))}; ODOMETRY sent during it "
          f"{sent_during}; flags during it "
          f"{[f'{f:#06x}' for f in pause_flags[::5]]}; after resumption "
          f"{sorted({f'{f:#06x}' for f in ekf_flags_since(sitl, t_resume + 1.0)})}; STATUSTEXT {texts}")
    assert sent_during == 0
    assert pause_health and not any(pause_health), pause_health
    after_health = [vision_healthy(m) for _, m in sitl.messages("SYS_STATUS", t_resume + 1.0)]
    assert after_health and all(after_health), after_health
    stats = bridge.stats()
    assert stats.resets == 1 and "relocalized" in stats.last_reset_reason, stats
    after = ekf_flags_since(sitl, t_resume + 1.0)
    assert after and all(fused(f) for f in after), [f"{f:#06x}" for f in after]
    # EKF3 dead-reckoned away during the pause (0.3-1.3 m seen, depending on the velocity error it had) and,
    # although reset_counter changed, pulls back through fusion rather than snapping to us as in (b): required
    # here is that the error shrinks (docs/MAVLINK.md records the figures).
    errs = [horizontal_error(m, BASE) for _, m in sitl.messages("LOCAL_POSITION_NED", t_resume + 0.5)]
    print(f"after resumption: horizontal error {errs[0]:.3f} -> {errs[-1]:.3f} m in 3.5 s; SITL clock / ours "
          f"{sitl.sim_time_ratio(t_pause)}")
    assert errs and (errs[-1] < POS_STD_M or errs[-1] < 0.8 * errs[0]), errs


def test_capture_stamps_within_the_delay_horizon_fused_older_not_sent(sitl, make_bridge):
    """(e) VISO_DELAY_MS = 50 and poses stamped with their capture time 40 ms ago are fused (test (a)); a pose
    older than EKF3's 250 ms delay horizon never leaves the bridge."""
    assert sitl.get_param("VISO_DELAY_MS") == EXTNAV_PARAMS["VISO_DELAY_MS"]
    bridge = make_bridge()
    stamp = time.time_ns() - 400_000_000
    assert bridge.on_pose(stamp, yaw_pose(*BASE, 90.0) @ T_NADIR, COVARIANCE) == "dropped:too_old"
    bridge.on_validity(stamp, "valid", 0.8, 0)
    time.sleep(0.3)
    assert bridge.link.status().sent.get("ODOMETRY", 0) == 0
    start = time.monotonic()
    feed_poses(bridge, 2.0, held(), covariance=COVARIANCE, T_body_cam=T_NADIR)
    st = bridge.stats()
    assert st.dropped == {"too_old": 1} and st.poses_sent >= 18
    # The latency the bridge measures (capture stamp -> link) is what VISO_DELAY_MS is set from.
    print(f"measured capture -> send latency p50 {st.latency_ms_p50:.1f} ms, p90 {st.latency_ms_p90:.1f} ms; "
          f"VISO_DELAY_MS {EXTNAV_PARAMS['VISO_DELAY_MS']}")
    assert 40.0 <= st.latency_ms_p50 <= EXTNAV_PARAMS["VISO_DELAY_MS"]
    flags = ekf_flags_since(sitl, start + 0.5)
    assert flags and all(fused(f) for f in flags)


def test_latency_compensation_makes_1s_late_poses_fusable(sitl, make_bridge):
    """Poses that come 1 s after their capture (an artificial processing delay). Without compensation all are
    dropped as too old. With it (default drift 1.0 m/s) they are carried to the send time with the vehicle's
    LOCAL_POSITION_NED + ATTITUDE, their position sigma grown to ~1 m, and EKF3 keeps fusing them, following our
    pose within that sigma.
    The odometry here is EKF3's own estimate built from our feed: with a small drift (0.1 m/s, sigma barely grown)
    the 1 s late corrections make it oscillate (benchmarks/results/sitl_latency_compensation.md), which is why
    the growth defaults to 1.0 m/s."""
    settling = make_bridge()
    settle_at_base(sitl, settling)
    settling.close()
    plain = make_bridge()
    feed_poses(plain, 1.0, held(), latency_s=1.0, covariance=COVARIANCE, T_body_cam=T_NADIR)
    s = plain.stats()
    assert s.poses_sent == 0 and s.dropped.get("too_old", 0) >= 9, s
    plain.close()

    bridge = make_bridge(latency_compensation=True)
    assert bridge.config.compensation_drift_mps == 1.0
    sitl.wait_for(lambda: bridge.odometry.latest_age_s() is not None, 5.0, "LOCAL_POSITION_NED on the bridge link",
                  poll=bridge.poll)
    start = time.monotonic()
    feed_poses(bridge, 8.0, held(), latency_s=1.0, covariance=COVARIANCE, T_body_cam=T_NADIR)
    s = bridge.stats()
    flags = ekf_flags_since(sitl, start + 2.0)
    errs = [horizontal_error(m, BASE) for _, m in sitl.messages("LOCAL_POSITION_NED", start + 2.0)]
    print(f"1 s late poses with compensation: {s.poses_propagated} of {s.poses_sent} propagated, dropped "
          f"{s.dropped}; SITL clock / ours {sitl.sim_time_ratio(start)}; flags {sorted({f'{f:#06x}' for f in flags})}; "
          f"horizontal error max {max(errs):.3f} m over {len(errs)} samples")
    assert s.poses_sent >= 65 and s.poses_propagated == s.poses_sent and not s.dropped.get("too_old"), s
    assert flags and all(fused(f) for f in flags)
    # Within the sigma the propagated poses carry (0.3 m grown by 1.0 m/s x 1 s): with 0.1 m/s EKF3 oscillates
    # beyond the 0.32 m it is told (0.89 m measured), with 1.0 m/s it stays well inside its 1.04 m.
    sigma_sent = math.sqrt(POS_STD_M**2 + (bridge.config.compensation_drift_mps * 1.0) ** 2)
    assert max(errs) < sigma_sent


def test_jump_without_reset_counter_is_rejected(sitl, make_bridge):
    """Control for (b), last because it leaves EKF3 disturbed: a 10 m jump with reset_counter unchanged (jump
    detection off) is rejected by EKF3's innovation gate: LOCAL_POSITION_NED stays where it was."""
    bridge = make_bridge(jump_threshold_m=1000.0)
    settle_at_base(sitl, bridge)
    t_jump = time.monotonic()
    jumped = BASE + np.array([10.0, 0.0, 0.0])
    feed_poses(bridge, 2.0, held(jumped), covariance=COVARIANCE, T_body_cam=T_NADIR)
    assert bridge.stats().resets == 0
    far = [horizontal_error(m, jumped) for _, m in sitl.messages("LOCAL_POSITION_NED", t_jump + 0.5)]
    print(f"jump without reset: LOCAL_POSITION_NED stays {min(far):.2f}..{max(far):.2f} m from the new pose")
    assert far and min(far) > 5.0
