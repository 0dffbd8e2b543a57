"""ROS 2 node ``mavlink_bridge``: gated camera poses in, MAVLink vision poses out to PX4 / ArduPilot.

Subscribes
- /hi2gsloc/pose (geometry_msgs/PoseWithCovarianceStamped, reliable depth 10): VALID camera optical poses in
  ``map`` (ENU), header.stamp = image stamp.
- /hi2gsloc/validity (diagnostic_msgs/DiagnosticArray, reliable depth 50): one record per image;
  status[0].level OK = valid, WARN = unreliable, ERROR = failed; values include "confidence".
Publishes
- /diagnostics (diagnostic_msgs/DiagnosticArray, ~1 Hz): "mavlink_bridge: link" and "mavlink_bridge: pose feed".

Lifecycle (rclpy.lifecycle.LifecycleNode, like ros2/demos lifecycle_py): configure reads the parameters and
opens the link, activate starts consuming poses, deactivate stops, cleanup closes the link. ``main()``
configures and activates by itself unless ``autostart`` is false. All logic is in ``hi2gsloc_ros.mavlink``;
this node only converts messages and parameters. A link problem never raises here: it shows in /diagnostics.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import QoSProfile, ReliabilityPolicy

from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID
from hi2gsloc_ros.mavlink import link as mavlink_link
from hi2gsloc_ros.mavlink.bridge import MIN_RATE_HZ, BridgeConfig, MavlinkBridge
from hi2gsloc_ros.mavlink.frames import ExtrinsicsError
from hi2gsloc_ros.mavlink.link import LinkConfig
from hi2gsloc_ros.mavlink.messages import GeoOrigin, MavlinkConfigError, read_geo_origin
from hi2gsloc_ros.nodes.conversions import T_world_frame_from_pose_msg, stamp_to_ns

NODE_NAME = "mavlink_bridge"
POSE_TOPIC = "/hi2gsloc/pose"
VALIDITY_TOPIC = "/hi2gsloc/validity"

_LEVEL_TO_STATUS = {b"\x00": VALID, b"\x01": UNRELIABLE, b"\x02": FAILED}
_OK, _WARN, _ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
_LINK_LEVEL = {
    mavlink_link.CONNECTED: _OK,
    mavlink_link.WAITING_FOR_AUTOPILOT: _WARN,
    mavlink_link.NO_AUTOPILOT: _WARN,
    mavlink_link.AUTOPILOT_LOST: _WARN,
    mavlink_link.CONNECTING: _WARN,
    mavlink_link.ERROR: _ERROR,
    mavlink_link.INVALID: _ERROR,
    mavlink_link.CLOSED: _ERROR,
}


def _float_range(lo: float, hi: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]


def _int_range(lo: int, hi: int) -> list[IntegerRange]:
    return [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]


# name: (default, description, range or None). Kept in one table so --help, the YAML and the code agree.
PARAMETERS: dict[str, tuple] = {
    "connection": ("udpout:127.0.0.1:14540", "MAVLink connection: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT "
                   "or a serial device path (e.g. /dev/ttyTHS1, baud from 'baud')", None),
    "baud": (921600, "serial baud rate", _int_range(1200, 12000000)),
    "system_id": (1, "our MAVLink system id (normally the autopilot's, onboard components share it)", _int_range(1, 255)),
    "component_id": (197, "our MAVLink component id (197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)", _int_range(1, 255)),
    "profile": ("px4", "autopilot profile: px4 (LOCAL_NED for a north-aligned map, LOCAL_FRD otherwise) or "
                "ardupilot (LOCAL_FRD / BODY_FRD only)", None),
    "message": ("odometry", "pose message: odometry (ODOMETRY #331) or vision_position_estimate (#102)", None),
    "map_north_aligned": (False, "the map's x axis points east and y north (implied by a geo origin)", None),
    "extrinsics_preset": ("nadir", "camera mount: nadir (image top forward), forward (rpy -pi/2 0 -pi/2), or custom "
                          "(extrinsics_quat_wxyz)", None),
    "extrinsics_xyz": ([0.0, 0.0, 0.0], "optical centre in the body FLU frame (m), all presets", None),
    "extrinsics_quat_wxyz": ([1.0, 0.0, 0.0, 0.0], "custom preset only: optical frame rotation in the body frame "
                             "(w, x, y, z)", None),
    "jump_threshold_m": (3.0, "reset_counter increments when the vehicle moves more than this between two sent "
                         "poses (set above speed x pose period)", _float_range(0.01, 10000.0)),
    "jump_threshold_deg": (20.0, "reset_counter increments when the attitude changes more than this between two "
                           "sent poses", _float_range(0.1, 180.0)),
    "invalid_gap_s": (1.0, "reset_counter increments when invalid results came in between and the last sent pose is "
                      "older than this", _float_range(0.01, 3600.0)),
    "max_age_s": (0.5, "poses whose image stamp is older than this are dropped, never sent",
                  _float_range(0.01, 3600.0)),
    "validity_timeout_s": (0.3, "how long a pose waits for its validity record", _float_range(0.01, 10.0)),
    "require_validity": (True, "drop a pose whose validity record never came (else send it with quality 0)", None),
    "min_position_variance": (1e-4, "floor of the sent position variances (m^2)", _float_range(1e-12, 1e6)),
    "min_angle_variance": (1e-6, "floor of the sent angle variances (rad^2)", _float_range(1e-12, 1e3)),
    "fallback_position_std_m": (0.5, "position std used when a pose carries no covariance (all zero)",
                                _float_range(1e-6, 1e4)),
    "fallback_angle_std_deg": (3.0, "angle std used when a pose carries no covariance", _float_range(1e-6, 180.0)),
    "geo_origin_source": ("none", "none, parameters (geo_origin_* below) or map (map_dir/map.yaml frame.geo_origin)",
                          None),
    "map_dir": ("", "map directory whose map.yaml holds the geo origin (geo_origin_source = map)", None),
    "geo_origin_lat_deg": (0.0, "map origin latitude (WGS84 degrees), geo_origin_source = parameters",
                           _float_range(-90.0, 90.0)),
    "geo_origin_lon_deg": (0.0, "map origin longitude (WGS84 degrees)", _float_range(-180.0, 180.0)),
    "geo_origin_alt_m": (0.0, "map origin altitude (m AMSL)", _float_range(-1000.0, 100000.0)),
    "origin_period_s": (2.0, "SET_GPS_GLOBAL_ORIGIN repeat period until acknowledged", _float_range(0.05, 600.0)),
    "origin_max_sends": (10, "SET_GPS_GLOBAL_ORIGIN is sent at most this many times per autopilot boot",
                         _int_range(1, 10000)),
    "gps_input": (False, "GNSS-denied mode: also send each pose as GPS_INPUT (needs a geo origin)", None),
    "heartbeat_rate_hz": (1.0, "HEARTBEAT rate", _float_range(0.1, 50.0)),
    "autopilot_timeout_s": (3.0, "no autopilot HEARTBEAT for this long is reported", _float_range(0.1, 600.0)),
    "queue_size": (32, "send queue length (oldest dropped when full)", _int_range(1, 10000)),
    "reconnect_min_s": (0.5, "first retry delay after a link error (doubles up to reconnect_max_s)",
                        _float_range(0.01, 60.0)),
    "reconnect_max_s": (5.0, "longest retry delay", _float_range(0.01, 600.0)),
    "diagnostics_period_s": (1.0, "/diagnostics period", _float_range(0.05, 60.0)),
    "poll_period_s": (0.05, "period of the validity-timeout / geo-origin check", _float_range(0.005, 5.0)),
    "map_frame": ("map", "expected header.frame_id of incoming poses; others are dropped", None),
    "autostart": (True, "main(): configure and activate at start", None),
}

_PARAM_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}


def _kv(key: str, value) -> KeyValue:
    if isinstance(value, float):
        value = f"{value:.6g}"
    return KeyValue(key=key, value=str(value))


class MavlinkBridgeNode(LifecycleNode):
    def __init__(self, node_name: str = NODE_NAME, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        for name, (default, description, rng) in PARAMETERS.items():
            if isinstance(default, list):
                ptype = ParameterType.PARAMETER_DOUBLE_ARRAY
            else:
                ptype = _PARAM_TYPES[type(default)]
            desc = ParameterDescriptor(name=name, type=ptype, description=description)
            if rng is not None:
                if ptype == ParameterType.PARAMETER_DOUBLE:
                    desc.floating_point_range = rng
                else:
                    desc.integer_range = rng
            self.declare_parameter(name, default, desc)
        self._bridge: MavlinkBridge | None = None
        self._active = False
        self._subs: list = []
        self._poll_timer = None
        self._config_error = ""
        self._ignored = {"wrong_frame": 0, "inactive": 0, "bad_message": 0}
        # Diagnostics run in every lifecycle state so a failed configure is visible too.
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_timer = self.create_timer(float(self.get_parameter("diagnostics_period_s").value),
                                             self._publish_diagnostics)

    @property
    def error(self) -> str:
        """Why the last configure failed (empty when it did not); the stack reports it."""
        return self._config_error

    # ------------------------------------------------------------------ configuration
    def _p(self, name: str):
        return self.get_parameter(name).value

    def _read_configs(self) -> tuple[BridgeConfig, LinkConfig]:
        source = self._p("geo_origin_source")
        origin = None
        if source == "parameters":
            origin = GeoOrigin(float(self._p("geo_origin_lat_deg")), float(self._p("geo_origin_lon_deg")),
                               float(self._p("geo_origin_alt_m")))
        elif source == "map":
            map_dir = self._p("map_dir")
            if not map_dir:
                raise MavlinkConfigError("geo_origin_source is 'map' but map_dir is empty")
            origin = read_geo_origin(map_dir)
            if origin is None:
                raise MavlinkConfigError(f"{map_dir}/map.yaml has no frame.geo_origin (geo_origin_source = map)")
        elif source != "none":
            raise MavlinkConfigError(f"geo_origin_source must be none, parameters or map, got {source!r}")
        preset = self._p("extrinsics_preset")
        bridge_cfg = BridgeConfig(
            profile=self._p("profile"),
            message=self._p("message"),
            map_north_aligned=bool(self._p("map_north_aligned")),
            extrinsics_preset=preset,
            extrinsics_xyz=tuple(self._p("extrinsics_xyz")),
            extrinsics_quat_wxyz=tuple(self._p("extrinsics_quat_wxyz")) if preset == "custom" else None,
            jump_threshold_m=float(self._p("jump_threshold_m")),
            jump_threshold_deg=float(self._p("jump_threshold_deg")),
            invalid_gap_s=float(self._p("invalid_gap_s")),
            max_age_s=float(self._p("max_age_s")),
            validity_timeout_s=float(self._p("validity_timeout_s")),
            require_validity=bool(self._p("require_validity")),
            min_position_variance=float(self._p("min_position_variance")),
            min_angle_variance=float(self._p("min_angle_variance")),
            fallback_position_std_m=float(self._p("fallback_position_std_m")),
            fallback_angle_std_deg=float(self._p("fallback_angle_std_deg")),
            geo_origin=origin,
            gps_input=bool(self._p("gps_input")),
            origin_period_s=float(self._p("origin_period_s")),
            origin_max_sends=int(self._p("origin_max_sends")),
        )
        link_cfg = LinkConfig(
            connection=self._p("connection"),
            baud=int(self._p("baud")),
            system_id=int(self._p("system_id")),
            component_id=int(self._p("component_id")),
            heartbeat_rate_hz=float(self._p("heartbeat_rate_hz")),
            autopilot_timeout_s=float(self._p("autopilot_timeout_s")),
            queue_size=int(self._p("queue_size")),
            reconnect_min_s=float(self._p("reconnect_min_s")),
            reconnect_max_s=float(self._p("reconnect_max_s")),
        )
        return bridge_cfg, link_cfg

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            bridge_cfg, link_cfg = self._read_configs()
            bridge = MavlinkBridge(bridge_cfg, link_cfg, clock_ns=self._now_ns)
        except (MavlinkConfigError, ExtrinsicsError, ValueError) as e:
            self._config_error = f"configuration rejected: {e}"
            self.get_logger().error(self._config_error)
            return TransitionCallbackReturn.FAILURE
        self._config_error = ""
        self._bridge = bridge
        bridge.start()  # never raises: an unusable connection becomes a link state shown in /diagnostics
        self._subs = [
            self.create_subscription(PoseWithCovarianceStamped, POSE_TOPIC, self._on_pose,
                                     QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)),
            self.create_subscription(DiagnosticArray, VALIDITY_TOPIC, self._on_validity,
                                     QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)),
        ]
        self._poll_timer = self.create_timer(float(self._p("poll_period_s")), self._poll)
        fid, cfid = bridge.frame_ids
        self.get_logger().info(
            f"MAVLink bridge on {link_cfg.connection} (sysid {link_cfg.system_id}, comp {link_cfg.component_id}), "
            f"profile {bridge_cfg.profile}, {bridge_cfg.message} frame_id {fid} child {cfid}, "
            f"extrinsics {bridge_cfg.extrinsics_preset}, geo origin {bridge_cfg.geo_origin}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = True
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def release(self) -> None:
        """Close the link and drop the subscriptions; safe to call more than once."""
        self._active = False
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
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
        if msg.header.frame_id != self._p("map_frame"):
            self._ignored["wrong_frame"] += 1
            self.get_logger().warn(
                f"pose in frame {msg.header.frame_id!r}, expected {self._p('map_frame')!r}: dropped",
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
        status = msg.status[0]
        confidence = None
        for kv in status.values:
            if kv.key == "confidence":
                try:
                    confidence = float(kv.value)
                except ValueError:
                    confidence = None
                if confidence is not None and not math.isfinite(confidence):
                    confidence = None
        level = status.level if isinstance(status.level, bytes) else bytes([int(status.level)])
        try:
            bridge.on_validity(stamp_to_ns(msg.header.stamp), _LEVEL_TO_STATUS.get(level, FAILED), confidence)
        except Exception as e:  # noqa: BLE001
            self._ignored["bad_message"] += 1
            self.get_logger().warn(f"validity record not usable: {e}", throttle_duration_sec=5.0)

    def _poll(self) -> None:
        if self._bridge is not None:
            try:
                self._bridge.poll()
            except Exception as e:  # noqa: BLE001
                self.get_logger().warn(f"bridge poll failed: {e}", throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ diagnostics
    def diagnostics(self) -> list[DiagnosticStatus]:
        """The statuses /diagnostics carries (also used by the stack)."""
        name = self.get_name()
        link = DiagnosticStatus(name=f"{name}: link", hardware_id=str(self._p("connection")))
        feed = DiagnosticStatus(name=f"{name}: pose feed", hardware_id=str(self._p("connection")))
        bridge = self._bridge
        if bridge is None:
            level = _ERROR if self._config_error else _WARN
            link.level = feed.level = level
            link.message = feed.message = self._config_error or "not configured"
            return [link, feed]
        s = bridge.stats()
        ls = s.link
        link.level = _LINK_LEVEL.get(ls.state, _WARN)
        link.message = ls.message
        link.values = [
            _kv("state", ls.state),
            _kv("autopilot_seen", ls.autopilot_seen),
            _kv("autopilot_alive", ls.autopilot_alive),
            _kv("autopilot", f"{ls.autopilot_name} sysid {ls.autopilot_sysid} comp {ls.autopilot_compid}"
                if ls.autopilot_seen else ""),
            _kv("heartbeat_age_s", "" if ls.heartbeat_age_s is None else round(ls.heartbeat_age_s, 2)),
            _kv("messages_sent", ls.sent_total),
            *[_kv(f"sent_{k.lower()}", v) for k, v in sorted(ls.sent.items())],
            _kv("queue_dropped", ls.queue_dropped),
            _kv("expired_dropped", ls.expired_dropped),
            _kv("link_down_dropped", ls.link_down_dropped),
            _kv("no_peer_dropped", ls.no_peer_dropped),
            _kv("send_errors", ls.send_errors),
            _kv("reconnects", ls.reconnects),
            _kv("timesync_answered", ls.timesync_answered),
            _kv("messages_received", ls.received),
            _kv("last_error", ls.last_error),
        ]
        cfg = bridge.config
        min_rate = MIN_RATE_HZ[cfg.profile]
        if s.poses_sent == 0 or s.pose_rate_hz == 0.0:
            feed.level, feed.message = _WARN, "no valid pose sent in the last 5 s"
        elif s.pose_rate_hz < min_rate:
            feed.level = _WARN
            feed.message = (f"{s.pose_rate_hz:.1f} Hz of valid poses, below the {min_rate:g} Hz {cfg.profile} "
                            f"needs to keep fusing")
        else:
            feed.level, feed.message = _OK, f"{s.pose_rate_hz:.1f} Hz of valid poses"
        dropped = dict(s.dropped)
        for k, v in self._ignored.items():
            if v:
                dropped[k] = v
        feed.values = [
            _kv("profile", cfg.profile),
            _kv("message", cfg.message),
            _kv("frame_id", bridge.frame_ids[0]),
            _kv("child_frame_id", bridge.frame_ids[1]),
            _kv("poses_received", s.poses_received),
            _kv("validity_received", s.validity_received),
            _kv("invalid_results", s.invalid_results),
            _kv("poses_sent", s.poses_sent),
            _kv("gps_input_sent", s.gps_input_sent),
            _kv("pose_rate_hz", round(s.pose_rate_hz, 2)),
            _kv("dropped_total", sum(dropped.values())),
            *[_kv(f"dropped_{k}", v) for k, v in sorted(dropped.items())],
            _kv("reset_counter", s.reset_counter),
            _kv("resets", s.resets),
            _kv("last_reset_reason", s.last_reset_reason),
            _kv("last_quality", "" if s.last_quality is None else s.last_quality),
            _kv("origin_sends", s.origin_sends),
            _kv("origin_acknowledged", s.origin_acknowledged),
            _kv("origin_note", s.origin_note),
            _kv("last_error", s.last_error),
        ]
        return [link, feed]

    def _publish_diagnostics(self) -> None:
        try:
            arr = DiagnosticArray()
            arr.header.stamp = self.get_clock().now().to_msg()
            arr.status = self.diagnostics()
            self._diag_pub.publish(arr)
        except Exception as e:  # noqa: BLE001 - diagnostics must never take the node down
            self.get_logger().warn(f"diagnostics failed: {e}", throttle_duration_sec=5.0)


def _print_help() -> None:
    print("usage: mavlink_bridge [--ros-args -p NAME:=VALUE ... | --params-file config/mavlink_bridge.yaml]\n\n"
          "Feeds gated Hi2-GSLoc camera poses (/hi2gsloc/pose + /hi2gsloc/validity) to PX4 / ArduPilot over\n"
          "MAVLink and publishes /diagnostics. Parameters (default):")
    for name, (default, description, _) in PARAMETERS.items():
        print(f"  {name} ({default!r}): {description}")


def main(args: list[str] | None = None) -> int:
    argv = sys.argv if args is None else args
    user_args = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in user_args or "--help" in user_args:
        _print_help()
        return 0
    rclpy.init(args=argv)
    node = None
    rc = 0
    try:
        node = MavlinkBridgeNode()
        if node.get_parameter("autostart").value:
            # A bad parameter ends the program with the reason, like the stack does; link problems do not.
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                print(f"mavlink_bridge: {node.error}", file=sys.stderr)
                return 1
            node.trigger_activate()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
