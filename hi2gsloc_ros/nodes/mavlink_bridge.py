"""mavlink_bridge: gated camera poses in, MAVLink vision poses out to PX4 / ArduPilot (lifecycle node).

Subscribes (names are the ``topics.*`` parameters, remappable like every node's)
- topics.pose, /hi2gsloc/pose (geometry_msgs/PoseWithCovarianceStamped, reliable depth 10): VALID camera optical
  poses in ``map`` (ENU), header.stamp = image stamp.
- topics.validity, /hi2gsloc/validity (diagnostic_msgs/DiagnosticArray, reliable depth 50): one record per image
  (formats.validity_record); the pose of an image is sent only when its record says valid.
Publishes
- topics.diagnostics, /diagnostics (~1 Hz): "mavlink_bridge: link" and "mavlink_bridge: pose feed", hardware_id =
  the connection string.

Lifecycle (nodes.common.ReleasingLifecycleNode, like the other nodes): configure reads the parameters and opens
the link, activate starts consuming poses, deactivate stops, cleanup / shutdown close the link. ``main()``
configures and activates by itself unless ``autostart`` is false. All logic is in ``hi2gsloc_ros.mavlink``;
this node only converts messages and parameters. A link problem never raises here: it shows in /diagnostics.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn

from hi2gsloc_ros.formats.validity_record import ValidityRecordError
from hi2gsloc_ros.geometry import geodesy
from hi2gsloc_ros.localize.result import FAILED
from hi2gsloc_ros.mavlink import link as mavlink_link
from hi2gsloc_ros.mavlink.bridge import MIN_RATE_HZ, BridgeConfig, MavlinkBridge
from hi2gsloc_ros.mavlink.frames import ExtrinsicsError
from hi2gsloc_ros.mavlink.link import LinkConfig
from hi2gsloc_ros.mavlink.messages import MavlinkConfigError
from hi2gsloc_ros.nodes.common import (
    POSE_QOS,
    VALIDITY_QOS,
    DiagnosticsReporter,
    Param,
    ReleasingLifecycleNode,
    declare_params,
    run_node_main,
    topic_params,
)
from hi2gsloc_ros.nodes.conversions import (
    ERROR,
    OK,
    WARN,
    T_world_frame_from_pose_msg,
    stamp_to_ns,
    validity_record_from_msg,
)

NODE_NAME = "mavlink_bridge"

_LINK_LEVEL = {
    mavlink_link.CONNECTED: OK,
    mavlink_link.WAITING_FOR_AUTOPILOT: WARN,
    mavlink_link.NO_AUTOPILOT: WARN,
    mavlink_link.AUTOPILOT_LOST: WARN,
    mavlink_link.CONNECTING: WARN,
    mavlink_link.ERROR: ERROR,
    mavlink_link.INVALID: ERROR,
    mavlink_link.CLOSED: ERROR,
}


def mavlink_bridge_params() -> list[Param]:
    """Every parameter, in the order of config/mavlink_bridge.yaml (docs/MAVLINK.md explains them)."""
    return [
        Param("connection", "udpout:127.0.0.1:14540", "MAVLink connection: udpout:HOST:PORT, udpin:HOST:PORT, "
              "tcp:HOST:PORT or a serial device path (e.g. /dev/ttyTHS1, baud from 'baud')"),
        Param("baud", 921600, "serial baud rate", (1200, 12000000)),
        Param("system_id", 1, "our MAVLink system id (normally the autopilot's, onboard components share it)",
              (1, 255)),
        Param("component_id", 197, "our MAVLink component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)", (1, 255)),
        Param("heartbeat_rate_hz", 1.0, "HEARTBEAT rate", (0.1, 50.0)),
        Param("autopilot_timeout_s", 3.0, "no autopilot HEARTBEAT for this long is reported", (0.1, 600.0)),
        Param("queue_size", 32, "send queue length (oldest dropped when full)", (1, 10000)),
        Param("reconnect_min_s", 0.5, "first retry delay after a link error (doubles up to reconnect_max_s)",
              (0.01, 60.0)),
        Param("reconnect_max_s", 5.0, "longest retry delay", (0.01, 600.0)),
        Param("profile", "px4", "autopilot profile: px4 (LOCAL_NED for a north-aligned map, LOCAL_FRD otherwise) or "
              "ardupilot (LOCAL_FRD / BODY_FRD only)"),
        Param("message", "odometry", "pose message: odometry (ODOMETRY #331) or vision_position_estimate (#102)"),
        Param("map_north_aligned", False, "the map's x axis points east and y north (implied by a geo origin)"),
        Param("extrinsics_preset", "nadir", "camera mount: nadir (image top forward), forward (rpy -pi/2 0 -pi/2), "
              "or custom (extrinsics_quat_wxyz)"),
        Param("extrinsics_xyz", [0.0, 0.0, 0.0], "optical centre in the body FLU frame (m), all presets"),
        Param("extrinsics_quat_wxyz", [1.0, 0.0, 0.0, 0.0], "custom preset only: optical frame rotation in the body "
              "frame (w, x, y, z)"),
        Param("jump_threshold_m", 3.0, "reset_counter increments when the vehicle moves more than this between two "
              "sent poses (set above speed x pose period)", (0.01, 10000.0)),
        Param("jump_threshold_deg", 20.0, "reset_counter increments when the attitude changes more than this "
              "between two sent poses", (0.1, 180.0)),
        Param("invalid_gap_s", 1.0, "reset_counter increments when invalid results came in between and the last "
              "sent pose is older than this", (0.01, 3600.0)),
        Param("max_age_ms", 0.0, "poses whose capture stamp is older than this when they would be sent are dropped "
              "and counted (0 = the profile's: 300 ms px4, 250 ms ardupilot)", (0.0, 3.6e6)),
        Param("validity_timeout_s", 0.3, "how long a pose waits for its validity record", (0.01, 10.0)),
        Param("require_validity", True, "drop a pose whose validity record never came (else send it with "
              "quality 0)"),
        Param("min_position_variance", 1e-4, "floor of the sent position variances (m^2)", (1e-12, 1e6)),
        Param("min_angle_variance", 1e-6, "floor of the sent angle variances (rad^2)", (1e-12, 1e3)),
        Param("fallback_position_std_m", 0.5, "position std used when a pose carries no covariance (all zero)",
              (1e-6, 1e4)),
        Param("fallback_angle_std_deg", 3.0, "angle std used when a pose carries no covariance", (1e-6, 180.0)),
        Param("geo_origin_source", "none", "none, parameters (geo_origin_* below) or map (map_dir/map.yaml "
              "frame.geo_origin)"),
        Param("map_dir", "", "map directory whose map.yaml holds the geo origin (geo_origin_source = map)"),
        Param("geo_origin_lat_deg", 0.0, "map origin latitude (WGS84 degrees), geo_origin_source = parameters",
              (-90.0, 90.0)),
        Param("geo_origin_lon_deg", 0.0, "map origin longitude (WGS84 degrees)", (-180.0, 180.0)),
        Param("geo_origin_alt_m", 0.0, "map origin altitude (m AMSL)", (-1000.0, 100000.0)),
        Param("geoid_separation_m", 0.0, "geoid height N at the map origin (ellipsoidal - AMSL height, m), for a "
              "geo origin that states none; 0 = not known (no geoid model offline): the two heights are taken "
              "as equal", (-200.0, 200.0)),
        Param("origin_period_s", 2.0, "SET_GPS_GLOBAL_ORIGIN repeat period until acknowledged", (0.05, 600.0)),
        Param("origin_max_sends", 10, "SET_GPS_GLOBAL_ORIGIN is sent at most this many times per autopilot boot",
              (1, 10000)),
        Param("gps_input", False, "GNSS-denied mode: also send each pose as GPS_INPUT (needs a geo origin)"),
        Param("latency_compensation", False, "carry each pose from its capture time to the send time with the "
              "autopilot's LOCAL_POSITION_NED + ATTITUDE (asked for on this link), covariance grown; off: poses "
              "older than max_age_ms are dropped"),
        Param("compensation_max_age_ms", 1500.0, "with latency_compensation: oldest pose that is propagated",
              (1.0, 60000.0)),
        Param("compensation_drift_mps", 1.0, "position std added per second of propagation (odometry error; 1.0 "
              "keeps EKF3 stable when the odometry is its own estimate, docs/MAVLINK.md)",
              (1e-6, 100.0)),
        Param("compensation_drift_deg_s", 1.0, "angle std added per second of propagation", (1e-6, 180.0)),
        Param("compensation_odometry_rate_hz", 20.0, "LOCAL_POSITION_NED / ATTITUDE rate asked of the autopilot",
              (0.5, 200.0)),
        Param("diagnostics_period_s", 1.0, "/diagnostics period", (0.05, 60.0)),
        Param("poll_period_s", 0.05, "period of the validity-timeout / geo-origin check", (0.005, 5.0)),
        Param("map_frame", "map", "expected header.frame_id of incoming poses; others are dropped"),
        Param("autostart", True, "main(): configure and activate at start"),
        *topic_params("pose", "validity", "diagnostics"),
    ]


def read_map_geo_origin(map_dir: str | Path, geoid_separation_m: float = 0.0) -> geodesy.GeoOrigin | None:
    """The geo origin of a map directory's manifest (``map.yaml``; geodesy.geo_origin_from_manifest reads the
    keys), or None when it has none. ``geoid_separation_m`` applies when the manifest states none. Raises
    MavlinkConfigError naming the file when it cannot be read or the origin is malformed."""
    path = Path(map_dir) / "map.yaml"
    try:
        manifest = yaml.safe_load(path.read_text())
    except OSError as e:
        raise MavlinkConfigError(f"cannot read the map manifest {path}: {e}") from e
    except yaml.YAMLError as e:
        raise MavlinkConfigError(f"map manifest {path} is not valid YAML: {e}") from e
    if not isinstance(manifest, dict):
        raise MavlinkConfigError(f"map manifest {path} is not a mapping")
    try:
        return geodesy.geo_origin_from_manifest(manifest, str(path), geoid_separation_m)
    except geodesy.GeoOriginError as e:
        raise MavlinkConfigError(str(e)) from e


class MavlinkBridgeNode(ReleasingLifecycleNode):
    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        params = mavlink_bridge_params()
        # max_age_s of earlier parameter files: declared only when given (rclpy keeps the --params-file / -p /
        # stack overrides in _parameter_overrides; there is no public accessor)
        if "max_age_s" in self._parameter_overrides:
            params.append(Param("max_age_s", 0.0, "deprecated, use max_age_ms (seconds)", (0.0, 3600.0)))
        self.p = declare_params(self, params)
        self._bridge: MavlinkBridge | None = None
        self._active = False
        self._subs: list = []
        self._poll_timer = None
        self.error = ""  # why the last configure failed; the stack and main() report it
        self.state = "unconfigured"
        self._ignored = {"wrong_frame": 0, "inactive": 0, "bad_message": 0}
        # Diagnostics run in every lifecycle state so a failed configure is visible too.
        self.diagnostics = DiagnosticsReporter(self, self.p["diagnostics_period_s"], self.p["topics.diagnostics"],
                                               hardware_id=lambda: self.p["connection"])
        self.diagnostics.register("link", self._link_check)
        self.diagnostics.register("pose feed", self._feed_check)

    # ------------------------------------------------------------------ configuration
    def _geo_origin(self) -> geodesy.GeoOrigin | None:
        source = self.p["geo_origin_source"]
        if source == "none":
            return None
        if source == "parameters":
            return geodesy.GeoOrigin(self.p["geo_origin_lat_deg"], self.p["geo_origin_lon_deg"],
                                     self.p["geo_origin_alt_m"], geodesy.AMSL, self.p["geoid_separation_m"])
        if source == "map":
            map_dir = self.p["map_dir"]
            if not map_dir:
                raise MavlinkConfigError("geo_origin_source is 'map' but map_dir is empty")
            origin = read_map_geo_origin(map_dir, self.p["geoid_separation_m"])
            if origin is None:
                raise MavlinkConfigError(f"{map_dir}/map.yaml has no frame.geo_origin (geo_origin_source = map)")
            return origin
        raise MavlinkConfigError(f"geo_origin_source must be none, parameters or map, got {source!r}")

    def _read_configs(self) -> tuple[BridgeConfig, LinkConfig]:
        p = self.p
        preset = p["extrinsics_preset"]
        bridge_cfg = BridgeConfig(
            profile=p["profile"],
            message=p["message"],
            map_north_aligned=bool(p["map_north_aligned"]),
            extrinsics_preset=preset,
            extrinsics_xyz=tuple(p["extrinsics_xyz"]),
            extrinsics_quat_wxyz=tuple(p["extrinsics_quat_wxyz"]) if preset == "custom" else None,
            jump_threshold_m=float(p["jump_threshold_m"]),
            jump_threshold_deg=float(p["jump_threshold_deg"]),
            invalid_gap_s=float(p["invalid_gap_s"]),
            max_age_ms=self._max_age_ms(),
            validity_timeout_s=float(p["validity_timeout_s"]),
            require_validity=bool(p["require_validity"]),
            min_position_variance=float(p["min_position_variance"]),
            min_angle_variance=float(p["min_angle_variance"]),
            fallback_position_std_m=float(p["fallback_position_std_m"]),
            fallback_angle_std_deg=float(p["fallback_angle_std_deg"]),
            geo_origin=self._geo_origin(),
            gps_input=bool(p["gps_input"]),
            origin_period_s=float(p["origin_period_s"]),
            origin_max_sends=int(p["origin_max_sends"]),
            latency_compensation=bool(p["latency_compensation"]),
            compensation_max_age_ms=float(p["compensation_max_age_ms"]),
            compensation_drift_mps=float(p["compensation_drift_mps"]),
            compensation_drift_deg_s=float(p["compensation_drift_deg_s"]),
            compensation_odometry_rate_hz=float(p["compensation_odometry_rate_hz"]),
        )
        link_cfg = LinkConfig(
            connection=p["connection"],
            baud=int(p["baud"]),
            system_id=int(p["system_id"]),
            component_id=int(p["component_id"]),
            heartbeat_rate_hz=float(p["heartbeat_rate_hz"]),
            autopilot_timeout_s=float(p["autopilot_timeout_s"]),
            queue_size=int(p["queue_size"]),
            reconnect_min_s=float(p["reconnect_min_s"]),
            reconnect_max_s=float(p["reconnect_max_s"]),
        )
        return bridge_cfg, link_cfg

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            bridge_cfg, link_cfg = self._read_configs()
            bridge = MavlinkBridge(bridge_cfg, link_cfg, clock_ns=self._now_ns)
        except (MavlinkConfigError, ExtrinsicsError, ValueError) as e:
            self.error = f"configuration rejected: {e}"
            self.state = "failed"
            self.get_logger().error(self.error)
            self.diagnostics.publish_now()
            return TransitionCallbackReturn.FAILURE
        self.error = ""
        self._bridge = bridge
        bridge.start()  # never raises: an unusable connection becomes a link state shown in /diagnostics
        self._subs = [
            self.create_subscription(PoseWithCovarianceStamped, self.p["topics.pose"], self._on_pose, POSE_QOS),
            self.create_subscription(DiagnosticArray, self.p["topics.validity"], self._on_validity, VALIDITY_QOS),
        ]
        self._poll_timer = self.create_timer(float(self.p["poll_period_s"]), self._poll)
        self.state = "configured"
        fid, cfid = bridge.frame_ids
        self.get_logger().info(
            f"MAVLink bridge on {link_cfg.connection} (sysid {link_cfg.system_id}, comp {link_cfg.component_id}), "
            f"profile {bridge_cfg.profile}, {bridge_cfg.message} frame_id {fid} child {cfid}, "
            f"extrinsics {bridge_cfg.extrinsics_preset}, geo origin {bridge_cfg.geo_origin}, "
            f"poses from {self.p['topics.pose']}, validity from {self.p['topics.validity']}")
        if bridge_cfg.geo_origin is not None:
            # SET_GPS_GLOBAL_ORIGIN and GPS_INPUT carry AMSL heights.
            note = geodesy.datum_note(bridge_cfg.geo_origin, geodesy.AMSL)
            if note:
                self.get_logger().warning(note)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = True
        self.state = "active"
        return super().on_activate(state)

    def release(self) -> None:
        """Close the link and drop the subscriptions; safe to call more than once."""
        self._stop_processing()
        if self._poll_timer is not None:
            self.destroy_timer(self._poll_timer)
            self._poll_timer = None
        if self._bridge is not None:
            self._bridge.close()
            self._bridge = None

    def destroy_node(self):
        self.release()
        return super().destroy_node()

    # ------------------------------------------------------------------ callbacks
    def _now_ns(self) -> int:
        # The pose stamps' clock (ROS time, sim time in replays): used for max age and TIMESYNC replies.
        return self.get_clock().now().nanoseconds

    def _on_pose(self, msg: PoseWithCovarianceStamped) -> None:
        bridge = self._bridge
        if bridge is None or not self._active:
            self._ignored["inactive"] += 1
            return
        if msg.header.frame_id != self.p["map_frame"]:
            self._ignored["wrong_frame"] += 1
            self.get_logger().warn(
                f"pose in frame {msg.header.frame_id!r}, expected {self.p['map_frame']!r}: dropped",
                throttle_duration_sec=5.0)
            return
        try:
            T = T_world_frame_from_pose_msg(msg.pose.pose)  # camera-to-map
            cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
            bridge.on_pose(stamp_to_ns(msg.header.stamp), T, cov)
        except Exception as e:  # noqa: BLE001 - one bad message must not stop the feed
            self._ignored["bad_message"] += 1
            self.get_logger().warn(f"pose message not usable: {e}", throttle_duration_sec=5.0)

    def _on_validity(self, msg: DiagnosticArray) -> None:
        bridge = self._bridge
        if bridge is None or not self._active or not msg.status:
            return
        stamp_ns = stamp_to_ns(msg.header.stamp)
        try:
            record = validity_record_from_msg(msg)
            status, confidence, tracker_reset = record.status, record.confidence, record.reset_counter
        except ValidityRecordError as e:
            # A record that cannot be read says the image has no usable pose: its pose must not be sent, not
            # even with quality 0 after validity_timeout_s.
            self._ignored["bad_message"] += 1
            self.get_logger().warn(f"validity record not usable, its pose is dropped: {e}", throttle_duration_sec=5.0)
            status, confidence, tracker_reset = FAILED, None, None
        try:
            bridge.on_validity(stamp_ns, status, confidence, tracker_reset)
        except Exception as e:  # noqa: BLE001
            self._ignored["bad_message"] += 1
            self.get_logger().warn(f"validity record not usable: {e}", throttle_duration_sec=5.0)

    def _max_age_ms(self) -> float:
        """max_age_ms, or the deprecated max_age_s of an older parameter file when only that one is set; both set
        is a configuration error (which one was meant cannot be known)."""
        ms, s = float(self.p["max_age_ms"]), float(self.p.get("max_age_s", 0.0))
        if s > 0 and ms > 0:
            raise MavlinkConfigError(f"both max_age_ms ({ms:g}) and the deprecated max_age_s ({s:g}) are set: "
                                     f"keep only max_age_ms")
        if s > 0:
            self.get_logger().warning(f"parameter max_age_s is deprecated: use max_age_ms ({s * 1000:g})")
            return s * 1000.0
        return ms

    def _poll(self) -> None:
        if self._bridge is not None:
            try:
                self._bridge.poll()
            except Exception as e:  # noqa: BLE001
                self.get_logger().warn(f"bridge poll failed: {e}", throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ diagnostics
    def _not_configured(self) -> tuple[bytes, str, dict]:
        return (ERROR if self.error else WARN), (self.error or "not configured"), {}

    def _link_check(self) -> tuple[bytes, str, dict]:
        bridge = self._bridge
        if bridge is None:
            return self._not_configured()
        ls = bridge.stats().link
        values = {
            "state": ls.state,
            "autopilot_seen": ls.autopilot_seen,
            "autopilot_alive": ls.autopilot_alive,
            "autopilot": (f"{ls.autopilot_name} sysid {ls.autopilot_sysid} comp {ls.autopilot_compid}"
                          if ls.autopilot_seen else ""),
            "heartbeat_age_s": "" if ls.heartbeat_age_s is None else round(ls.heartbeat_age_s, 2),
            "messages_sent": ls.sent_total,
            **{f"sent_{k.lower()}": v for k, v in sorted(ls.sent.items())},
            "queue_dropped": ls.queue_dropped,
            "expired_dropped": ls.expired_dropped,
            "link_down_dropped": ls.link_down_dropped,
            "no_peer_dropped": ls.no_peer_dropped,
            "send_errors": ls.send_errors,
            "reconnects": ls.reconnects,
            "timesync_answered": ls.timesync_answered,
            "messages_received": ls.received,
            "last_error": ls.last_error,
        }
        return _LINK_LEVEL.get(ls.state, WARN), ls.message, values

    def _feed_check(self) -> tuple[bytes, str, dict]:
        bridge = self._bridge
        if bridge is None:
            return self._not_configured()
        s = bridge.stats()
        cfg = bridge.config
        min_rate = MIN_RATE_HZ[cfg.profile]
        if s.poses_sent == 0 or s.pose_rate_hz == 0.0:
            level, message = WARN, "no valid pose sent in the last 5 s"
        elif s.pose_rate_hz < min_rate:
            level = WARN
            message = (f"{s.pose_rate_hz:.1f} Hz of valid poses, below the {min_rate:g} Hz {cfg.profile} "
                       f"needs to keep fusing")
        else:
            level, message = OK, f"{s.pose_rate_hz:.1f} Hz of valid poses"
        dropped = dict(s.dropped)
        for k, v in self._ignored.items():
            if v:
                dropped[k] = v
        values = {
            "profile": cfg.profile,
            "message": cfg.message,
            "frame_id": bridge.frame_ids[0],
            "child_frame_id": bridge.frame_ids[1],
            "poses_received": s.poses_received,
            "validity_received": s.validity_received,
            "invalid_results": s.invalid_results,
            "poses_sent": s.poses_sent,
            "poses_propagated": s.poses_propagated,
            "gps_input_sent": s.gps_input_sent,
            "pose_rate_hz": round(s.pose_rate_hz, 2),
            "latency_ms_p50": "" if s.latency_ms_p50 is None else round(s.latency_ms_p50, 1),
            "latency_ms_p90": "" if s.latency_ms_p90 is None else round(s.latency_ms_p90, 1),
            "max_age_ms": round(s.max_age_ms, 1),
            "dropped_total": sum(dropped.values()),
            **{f"dropped_{k}": v for k, v in sorted(dropped.items())},
            "reset_counter": s.reset_counter,
            "resets": s.resets,
            "last_reset_reason": s.last_reset_reason,
            "last_quality": "" if s.last_quality is None else s.last_quality,
            "origin_sends": s.origin_sends,
            "origin_acknowledged": s.origin_acknowledged,
            "origin_note": s.origin_note,
            "last_error": s.last_error,
        }
        return level, message, values


def _print_help() -> None:
    print("usage: mavlink_bridge [--ros-args -p NAME:=VALUE ... | --params-file config/mavlink_bridge.yaml]\n\n"
          "Feeds gated Hi2-GSLoc camera poses (/hi2gsloc/pose + /hi2gsloc/validity) to PX4 / ArduPilot over\n"
          "MAVLink and publishes /diagnostics. Parameters (default):")
    for p in mavlink_bridge_params():
        print(f"  {p.name} ({p.default!r}): {p.description}")


def main(args: list[str] | None = None) -> int:
    argv = sys.argv if args is None else args
    user_args = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in user_args or "--help" in user_args:
        _print_help()
        return 0
    nodes: list[MavlinkBridgeNode] = []

    def make() -> MavlinkBridgeNode:
        nodes.append(MavlinkBridgeNode())
        return nodes[-1]

    rc = run_node_main(make, argv)
    if rc == 1 and nodes and nodes[0].error:
        # A bad parameter ends the program with the reason on stderr, like the stack does; link problems do not.
        print(f"mavlink_bridge: {nodes[0].error}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
