"""Shared helpers for the MAVLink tests: an autopilot stand-in (pymavlink on real loopback UDP) and poses."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from hi2gsloc_ros.geometry.poses import make_pose  # noqa: E402


def free_udp_port() -> int:
    """An ephemeral loopback UDP port that was free a moment ago."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def free_tcp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class FakeAutopilot:
    """The autopilot end: pymavlink listening on udpin:127.0.0.1:PORT, sysid 1 comp 1, PX4 by default."""

    def __init__(self, port: int | None = None, autopilot=mavlink2.MAV_AUTOPILOT_PX4, sysid: int = 1) -> None:
        self.port = port or free_udp_port()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=sysid,
                                               source_component=1, dialect="common")
        self.autopilot = autopilot
        self.received: list = []

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, self.autopilot, 0, 0, mavlink2.MAV_STATE_STANDBY)

    def collect(self, duration: float, types=None, until=None, tick=None) -> list:
        """Receive for ``duration`` seconds (or until ``until(messages)`` is true); calls ``tick()`` between
        reads (e.g. the bridge's poll). Returns the messages of ``types`` (all when None)."""
        out = []
        end = time.monotonic() + duration
        while time.monotonic() < end:
            if tick is not None:
                tick()
            m = self.conn.recv_match(blocking=True, timeout=0.02)
            while m is not None:
                if m.get_type() != "BAD_DATA":
                    self.received.append((time.monotonic(), m))
                    if types is None or m.get_type() in types:
                        out.append(m)
                m = self.conn.recv_match(blocking=False)
            if until is not None and until(out):
                break
        return out

    def wait_for_peer(self, timeout: float = 3.0) -> None:
        """Block until the link under test has sent something (then we know its address to reply to)."""
        msgs = self.collect(timeout, types={"HEARTBEAT"}, until=lambda ms: bool(ms))
        assert msgs, "the link under test sent no HEARTBEAT within the timeout"

    def close(self) -> None:
        self.conn.close()


def yaw_pose(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    """A level FLU body at (x, y, z) in ENU with ENU yaw (0 = facing east, counter-clockwise)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return make_pose(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [x, y, z])


def euler_zyx_from_wxyz(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) degrees from a wxyz quaternion, with scipy (independent of the code under test)."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = q
    yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX", degrees=True)
    return roll, pitch, yaw
