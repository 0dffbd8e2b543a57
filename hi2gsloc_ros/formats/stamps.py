"""Stamps: integer nanoseconds <-> (sec, nanosec), the layout of builtin_interfaces/Time. No rclpy.

The project keeps every stamp as one Python int of nanoseconds (exact: a float of seconds loses the nanoseconds
of a 2020s epoch stamp). These two functions are the only place that splits or joins one; ROS Time messages go
through ``nodes.conversions.stamp_to_ns`` / ``ns_to_stamp``, rosbags messages and headers of either kind through
``header_stamp_ns``. Text stamps of TUM files are ``formats.tum``'s.
"""

from __future__ import annotations

from typing import Any

NS_PER_S = 1_000_000_000


def sec_nanosec(stamp_ns: int) -> tuple[int, int]:
    """Nanoseconds -> (sec, nanosec) with 0 <= nanosec < 1e9 (floor division, so a negative stamp keeps a
    non-negative nanosec, as builtin_interfaces/Time requires)."""
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    return sec, nanosec


def stamp_ns(sec: int, nanosec: int) -> int:
    """(sec, nanosec) -> nanoseconds."""
    return int(sec) * NS_PER_S + int(nanosec)


def header_stamp_ns(header: Any) -> int:
    """The stamp of any message header (rclpy or rosbags: anything with ``stamp.sec`` and ``stamp.nanosec``)."""
    return stamp_ns(header.stamp.sec, header.stamp.nanosec)


__all__ = ["NS_PER_S", "header_stamp_ns", "sec_nanosec", "stamp_ns"]
