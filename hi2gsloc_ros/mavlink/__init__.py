"""MAVLink feed for PX4 / ArduPilot: frames (ENU/FLU -> NED/FRD), messages, the link, and the bridge logic.

No rclpy in this package; ``hi2gsloc_ros.nodes.mavlink_bridge`` is the ROS 2 node around it. The map's geo origin
and its altitude datums are ``hi2gsloc_ros.geometry.geodesy``'s (GeoOrigin).
"""

from hi2gsloc_ros.mavlink.bridge import MIN_RATE_HZ, BridgeConfig, BridgeStats, MavlinkBridge
from hi2gsloc_ros.mavlink.link import (
    ConnectionStringError,
    LinkConfig,
    LinkStatus,
    MavlinkLink,
    parse_connection_string,
)
from hi2gsloc_ros.mavlink.messages import MavlinkConfigError

__all__ = [
    "MIN_RATE_HZ",
    "BridgeConfig",
    "BridgeStats",
    "ConnectionStringError",
    "LinkConfig",
    "LinkStatus",
    "MavlinkBridge",
    "MavlinkConfigError",
    "MavlinkLink",
    "parse_connection_string",
]
