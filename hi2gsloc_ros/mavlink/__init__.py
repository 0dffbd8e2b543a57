"""MAVLink feed for PX4 / ArduPilot: frames (ENU/FLU -> NED/FRD), messages, the link, and the bridge logic.

No rclpy in this package; ``hi2gsloc_ros.nodes.mavlink_bridge`` is the ROS 2 node around it.
"""

from hi2gsloc_ros.mavlink.bridge import MIN_RATE_HZ, BridgeConfig, BridgeStats, MavlinkBridge
from hi2gsloc_ros.mavlink.link import ConnectionStringError, LinkConfig, LinkStatus, MavlinkLink, parse_connection_string
from hi2gsloc_ros.mavlink.messages import GeoOrigin, MavlinkConfigError, read_geo_origin

__all__ = [
    "MIN_RATE_HZ",
    "BridgeConfig",
    "BridgeStats",
    "ConnectionStringError",
    "GeoOrigin",
    "LinkConfig",
    "LinkStatus",
    "MavlinkBridge",
    "MavlinkConfigError",
    "MavlinkLink",
    "parse_connection_string",
    "read_geo_origin",
]
