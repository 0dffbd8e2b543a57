"""mavlink_bridge node: real rclpy publishers -> the node (in-process executor, own context and domain) ->
real UDP -> pymavlink as the autopilot; and /diagnostics."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from hi2gsloc_ros.geometry.geodesy import GeoOrigin
from hi2gsloc_ros.geometry.poses import rotmat_to_quat
from hi2gsloc_ros.mavlink.frames import extrinsics_T_body_cam
from hi2gsloc_ros.mavlink.messages import MavlinkConfigError
from hi2gsloc_ros.nodes.conversions import ns_to_stamp, validity_msg
from hi2gsloc_ros.nodes.mavlink_bridge import MavlinkBridgeNode, main, mavlink_bridge_params, read_map_geo_origin
from test.mavlink.helpers import FakeAutopilot, euler_zyx_from_wxyz, mavlink2, yaw_pose

from ._harness import Graph

DOMAIN_ID = 87  # not the suite default (42) nor the other node tests' domains
RELIABLE10 = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
RELIABLE50 = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
POSE_TYPES = {"ODOMETRY", "VISION_POSITION_ESTIMATE"}


@pytest.fixture
def graph():
    g = Graph(DOMAIN_ID)
    yield g
    g.close()
    alive = [t for t in threading.enumerate() if t.name == "mavlink-link" and t.is_alive()]
    assert not alive, "the node left its MAVLink thread running"


@pytest.fixture
def autopilot():
    ap = FakeAutopilot()
    yield ap
    ap.close()


def pose_msg(stamp_ns: int, T_map_cam: np.ndarray, cov_diag=(0.01, 0.04, 0.09, 1e-4, 4e-4, 9e-4), frame="map"):
    m = PoseWithCovarianceStamped()
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.header.frame_id = frame
    q = rotmat_to_quat(T_map_cam[:3, :3])
    p = m.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in T_map_cam[:3, 3])
    p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z = (float(v) for v in q)
    m.pose.covariance = [float(v) for v in np.diag(cov_diag).reshape(-1)]
    return m


def validity(stamp_ns: int, level: bytes, confidence: float):
    """The record the dense refiner publishes (the one encoder, nodes.conversions.validity_msg)."""
    status = {b"\x00": "valid", b"\x01": "unreliable", b"\x02": "failed"}[level]
    return validity_msg(ns_to_stamp(stamp_ns), "camera_optical", "dense_refiner: validity", status, "",
                        confidence=confidence)


def start_bridge(graph, pose_topic="/hi2gsloc/pose", validity_topic="/hi2gsloc/validity", cli_args=None, **params):
    node = graph.add(MavlinkBridgeNode(
        context=graph.ctx, cli_args=cli_args, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]))
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    pose_pub = graph.publisher(PoseWithCovarianceStamped, pose_topic, RELIABLE10)
    val_pub = graph.publisher(DiagnosticArray, validity_topic, RELIABLE50)
    graph.wait_matched(pose_pub)
    graph.wait_matched(val_pub)
    return node, pose_pub, val_pub


def diag_values(arrays: list, name: str) -> tuple[DiagnosticStatus | None, dict]:
    for arr in reversed(arrays):
        for st in arr.status:
            if st.name == name:
                return st, {kv.key: kv.value for kv in st.values}
    return None, {}


@pytest.mark.parametrize("profile, message, north, frame_ids", [
    ("px4", "odometry", False, (mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD)),
    ("px4", "odometry", True, (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD)),
    ("ardupilot", "odometry", True, (mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD)),
    ("px4", "vision_position_estimate", False, None),
    ("ardupilot", "vision_position_estimate", False, None),
])
def test_valid_poses_reach_the_autopilot(graph, autopilot, profile, message, north, frame_ids):
    diags = graph.collect(DiagnosticArray, "/diagnostics", RELIABLE10)
    node, pose_pub, val_pub = start_bridge(graph, connection=autopilot.url, profile=profile, message=message,
                                           map_north_aligned=north, diagnostics_period_s=0.3)
    autopilot.wait_for_peer()
    autopilot.heartbeat()
    T_body_cam = extrinsics_T_body_cam("nadir")
    t0 = node.get_clock().now().nanoseconds
    frames = [  # (dt s, ENU x, ENU yaw deg, validity level)
        (0.0, 1.0, 30.0, b"\x00"), (0.1, 1.1, 30.0, b"\x00"), (0.2, 1.2, 30.0, b"\x02"),
        (0.3, 1.3, 30.0, b"\x01"), (0.4, 1.4, 30.0, b"\x00"),
    ]
    for dt, x, yaw, level in frames:
        stamp = t0 + int(dt * 1e9)
        if level == b"\x00":  # the refiner publishes a pose only for valid results
            pose_pub.publish(pose_msg(stamp, yaw_pose(x, 2.0, 3.0, yaw) @ T_body_cam))
        val_pub.publish(validity(stamp, level, 0.9))
    got = autopilot.collect(3.0, types=POSE_TYPES, until=lambda ms: len(ms) >= 3)
    assert len(got) == 3, [m.get_type() for m in got]
    expected_type = "ODOMETRY" if message == "odometry" else "VISION_POSITION_ESTIMATE"
    assert {m.get_type() for m in got} == {expected_type}
    for m, dt, x in zip(got, (0.0, 0.1, 0.4), (1.0, 1.1, 1.4)):
        if message == "odometry":
            assert m.time_usec == (t0 + int(dt * 1e9)) // 1000
            assert (m.frame_id, m.child_frame_id) == frame_ids
            assert m.quality == 90  # round(1 + 99 * 0.9)
            assert m.estimator_type == 2 and m.reset_counter == 0
            assert euler_zyx_from_wxyz(m.q)[2] == pytest.approx(60.0, abs=1e-3)
            cov = m.pose_covariance
        else:
            assert m.usec == (t0 + int(dt * 1e9)) // 1000
            assert math.degrees(m.yaw) == pytest.approx(60.0, abs=1e-3)
            assert abs(m.roll) < 1e-5 and abs(m.pitch) < 1e-5
            cov = m.covariance
        assert (m.x, m.y, m.z) == pytest.approx((2.0, x, -3.0), abs=1e-5)
        assert [cov[i] for i in (0, 6, 11)] == pytest.approx([0.04, 0.01, 0.09], rel=1e-5)
    # Nothing more: the failed and unreliable images send nothing, no pose is repeated.
    assert autopilot.collect(0.5, types=POSE_TYPES) == []

    def feed_diag_ok():
        st, vals = diag_values(graph.snapshot(diags), "mavlink_bridge: pose feed")
        return st is not None and vals.get("poses_sent") == "3"

    graph.wait_for(feed_diag_ok, timeout=5.0, what="/diagnostics with poses_sent 3")
    arrays = graph.snapshot(diags)
    link_st, link_vals = diag_values(arrays, "mavlink_bridge: link")
    feed_st, feed_vals = diag_values(arrays, "mavlink_bridge: pose feed")
    assert link_st.level == DiagnosticStatus.OK, link_st.message  # the autopilot's heartbeat was heard
    assert link_vals["state"] == "connected" and link_vals["autopilot_seen"] == "True"
    assert int(link_vals["messages_sent"]) >= 4  # 3 poses + heartbeats
    assert feed_vals["invalid_results"] == "2" and feed_vals["reset_counter"] == "0"
    assert feed_vals["profile"] == profile
    assert feed_st.level == DiagnosticStatus.WARN  # 3 poses over 5 s is below any autopilot's fusion rate


def test_link_errors_are_diagnostics_and_poses_keep_being_consumed(graph):
    diags = graph.collect(DiagnosticArray, "/diagnostics", RELIABLE10)
    node, pose_pub, val_pub = start_bridge(graph, connection="radio:0", diagnostics_period_s=0.2)
    t0 = node.get_clock().now().nanoseconds
    for i in range(3):
        stamp = t0 + i * 100_000_000
        pose_pub.publish(pose_msg(stamp, yaw_pose(0, 0, 10, 0) @ extrinsics_T_body_cam("nadir")))
        val_pub.publish(validity(stamp, b"\x00", 0.7))

    def consumed():
        _, vals = diag_values(graph.snapshot(diags), "mavlink_bridge: pose feed")
        return vals.get("dropped_link_down") == "3"

    graph.wait_for(consumed, timeout=5.0, what="3 poses consumed while the link is unusable")
    st, vals = diag_values(graph.snapshot(diags), "mavlink_bridge: link")
    assert st.level == DiagnosticStatus.ERROR
    assert "unsupported MAVLink connection string 'radio:0'" in st.message
    assert vals["state"] == "invalid"


def test_bad_configuration_fails_configure_with_a_reason(graph):
    diags = graph.collect(DiagnosticArray, "/diagnostics", RELIABLE10)
    node = graph.add(MavlinkBridgeNode(context=graph.ctx, parameter_overrides=[
        Parameter("profile", value="inav"), Parameter("diagnostics_period_s", value=0.2)]))
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert "profile must be one of" in node.error
    graph.wait_for(lambda: diag_values(graph.snapshot(diags), "mavlink_bridge: link")[0] is not None, 5.0)
    st, _ = diag_values(graph.snapshot(diags), "mavlink_bridge: link")
    assert st.level == DiagnosticStatus.ERROR and "configuration rejected" in st.message


def test_geo_origin_from_map_dir_and_gps_input(graph, autopilot, tmp_path):
    (tmp_path / "map.yaml").write_text(
        "format_version: 1\nframe: {type: local_enu, geo_origin: {latitude: 47.0, longitude: 8.0, altitude: 400.0}}\n")
    node, pose_pub, val_pub = start_bridge(graph, connection=autopilot.url, geo_origin_source="map",
                                           map_dir=str(tmp_path), gps_input=True, origin_period_s=0.2)
    autopilot.wait_for_peer()
    autopilot.heartbeat()
    origin = autopilot.collect(2.0, types={"SET_GPS_GLOBAL_ORIGIN"}, until=bool)
    assert origin and (origin[0].latitude, origin[0].longitude, origin[0].altitude) == (470000000, 80000000, 400000)
    stamp = node.get_clock().now().nanoseconds
    pose_pub.publish(pose_msg(stamp, yaw_pose(0.0, 0.0, 20.0, 90.0) @ extrinsics_T_body_cam("nadir")))
    val_pub.publish(validity(stamp, b"\x00", 0.5))
    got = autopilot.collect(3.0, types={"GPS_INPUT", "ODOMETRY"}, until=lambda ms: len(ms) >= 2)
    gps = [m for m in got if m.get_type() == "GPS_INPUT"]
    assert gps, [m.get_type() for m in got]
    assert (gps[0].lat, gps[0].lon) == (470000000, 80000000) and gps[0].alt == pytest.approx(420.0, abs=1e-3)
    assert gps[0].yaw == 36000  # facing north
    odo = next(m for m in got if m.get_type() == "ODOMETRY")
    assert odo.frame_id == mavlink2.MAV_FRAME_LOCAL_NED and odo.quality == 51


def test_deactivate_stops_consuming_and_cleanup_closes_the_link(graph, autopilot):
    node, pose_pub, val_pub = start_bridge(graph, connection=autopilot.url)
    autopilot.wait_for_peer()
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    stamp = node.get_clock().now().nanoseconds
    pose_pub.publish(pose_msg(stamp, yaw_pose(0, 0, 5, 0) @ extrinsics_T_body_cam("nadir")))
    val_pub.publish(validity(stamp, b"\x00", 0.9))
    assert autopilot.collect(0.6, types=POSE_TYPES) == []
    assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
    assert not [t for t in threading.enumerate() if t.name == "mavlink-link" and t.is_alive()]


def test_main_help_lists_the_parameters(capsys):
    assert main(["mavlink_bridge", "--help"]) == 0
    out = capsys.readouterr().out
    for name in ("connection", "profile", "extrinsics_preset", "gps_input", "jump_threshold_m"):
        assert name in out


def test_config_yaml_matches_the_declared_parameters(graph):
    import yaml

    from hi2gsloc_ros.nodes.stack import _flatten
    from test.conftest import REPO_ROOT

    declared = {p.name: p.default for p in mavlink_bridge_params()}
    path = REPO_ROOT / "config" / "mavlink_bridge.yaml"
    params = _flatten(yaml.safe_load(path.read_text())["mavlink_bridge"]["ros__parameters"])
    assert set(params) == set(declared)
    for name, value in params.items():
        assert value == declared[name], f"{name}: YAML {value!r} != declared default {declared[name]!r}"
    # And ROS accepts the file as a params file for this node (types and ranges).
    node = graph.add(MavlinkBridgeNode(context=graph.ctx, cli_args=["--ros-args", "--params-file", str(path)]))
    assert node.get_parameter("connection").value == "udpout:127.0.0.1:14540"
    assert list(node.get_parameter("extrinsics_xyz").value) == [0.0, 0.0, 0.0]


def test_main_exits_with_the_reason_on_a_bad_parameter(capsys, monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))  # main() uses the default context: keep off the suite domain
    assert main(["mavlink_bridge", "--ros-args", "-p", "profile:=inav"]) == 1
    assert "profile must be one of" in capsys.readouterr().err


def test_topics_are_parameters_and_remappable(graph, autopilot):
    """Like every node's: topics.* parameters, and ROS remapping rules on the defaults."""
    node, pose_pub, val_pub = start_bridge(graph, connection=autopilot.url, pose_topic="/drone/pose",
                                           validity_topic="/remapped/validity",
                                           cli_args=["--ros-args", "-r", "/hi2gsloc/validity:=/remapped/validity"],
                                           **{"topics.pose": "/drone/pose"})
    assert node.get_parameter("topics.validity").value == "/hi2gsloc/validity"  # the default, remapped
    autopilot.wait_for_peer()
    stamp = node.get_clock().now().nanoseconds
    pose_pub.publish(pose_msg(stamp, yaw_pose(1.0, 2.0, 3.0, 0.0) @ extrinsics_T_body_cam("nadir")))
    val_pub.publish(validity(stamp, b"\x00", 0.9))
    got = autopilot.collect(3.0, types=POSE_TYPES, until=bool)
    assert len(got) == 1 and got[0].time_usec == stamp // 1000


def test_malformed_validity_record_drops_its_pose(graph, autopilot):
    diags = graph.collect(DiagnosticArray, "/diagnostics", RELIABLE10)
    node, pose_pub, val_pub = start_bridge(graph, connection=autopilot.url, require_validity=False,
                                           validity_timeout_s=0.1, diagnostics_period_s=0.2)
    autopilot.wait_for_peer()
    stamp = node.get_clock().now().nanoseconds
    bad = validity(stamp, b"\x00", 0.9)
    bad.status[0].values[1] = KeyValue(key="confidence", value="high")
    val_pub.publish(bad)
    pose_pub.publish(pose_msg(stamp, yaw_pose(1.0, 2.0, 3.0, 0.0) @ extrinsics_T_body_cam("nadir")))
    # Not sent, not even with quality 0 once the validity timeout passed: the record was there but unreadable.
    assert autopilot.collect(0.8, types=POSE_TYPES) == []

    def counted():
        _, vals = diag_values(graph.snapshot(diags), "mavlink_bridge: pose feed")
        return vals.get("dropped_bad_message") == "1" and vals.get("dropped_not_valid") == "1"

    graph.wait_for(counted, timeout=5.0, what="the unreadable record counted and its pose dropped")
    st, _ = diag_values(graph.snapshot(diags), "mavlink_bridge: link")
    assert st.hardware_id == autopilot.url


def test_map_geo_origin_reader(tmp_path):
    (tmp_path / "map.yaml").write_text(
        "format_version: 1\nframe: {type: local_enu, geo_origin: {lat: 47.1, lon: 8.2, alt: 400.5}}\n")
    assert read_map_geo_origin(tmp_path) == GeoOrigin(47.1, 8.2, 400.5, "amsl")  # no datum stated: AMSL
    assert read_map_geo_origin(tmp_path, 48.0).geoid_separation_m == 48.0
    (tmp_path / "map.yaml").write_text("frame: {geo_origin: {latitude: 47.1, longitude: 8.2, altitude: 450.0, "
                                       "altitude_datum: ellipsoid, geoid_separation_m: 49.5}}\n")
    o = read_map_geo_origin(tmp_path, 48.0)
    assert (o.alt_datum, o.geoid_separation_m, o.amsl_alt_m) == ("ellipsoid", 49.5, 400.5)  # the manifest's N wins
    (tmp_path / "map.yaml").write_text("format_version: 1\nframe: {type: local_enu}\n")
    assert read_map_geo_origin(tmp_path) is None
    (tmp_path / "map.yaml").write_text("frame: {geo_origin: {lat: 47.1}}\n")
    with pytest.raises(MavlinkConfigError, match=r"map.yaml geo_origin: needs both latitude and longitude"):
        read_map_geo_origin(tmp_path)
    (tmp_path / "map.yaml").write_text("frame: {geo_origin: {lat: 47.1, lon: 8, altitude_datum: wgs84}}\n")
    with pytest.raises(MavlinkConfigError, match="altitude datum must be one of"):
        read_map_geo_origin(tmp_path)
    with pytest.raises(MavlinkConfigError, match="cannot read the map manifest"):
        read_map_geo_origin(tmp_path / "missing")


def test_max_age_s_and_max_age_ms_together_are_rejected(graph):
    """The deprecated max_age_s beside max_age_ms: which one was meant cannot be known, so configure fails and says
    so (max_age_s alone is still read, with a warning)."""
    node = graph.add(MavlinkBridgeNode(context=graph.ctx, parameter_overrides=[
        Parameter("max_age_s", value=0.5), Parameter("max_age_ms", value=200.0)]))
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert "both max_age_ms" in node.error and "max_age_s" in node.error
    only_s = graph.add(MavlinkBridgeNode(node_name="bridge_only_s", context=graph.ctx, parameter_overrides=[
        Parameter("max_age_s", value=0.5), Parameter("connection", value="udpout:127.0.0.1:9")]))
    assert only_s.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert only_s._bridge.config.max_age_ms == 500.0
