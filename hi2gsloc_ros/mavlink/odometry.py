"""The vehicle's own odometry as the autopilot reports it on the link (LOCAL_POSITION_NED + ATTITUDE), kept for a
few seconds so that a pose captured in the past can be carried forward to the send time. No rclpy.

Why: a pose that took longer to compute than the EKF's delay horizon (ArduPilot EKF3: 250 ms at most; PX4 EKF2:
a few hundred ms) cannot be fused where it belongs. The autopilot knows how the vehicle moved since the image was
captured; the relative motion between the two instants, taken in the body frame, does not depend on the offset
between the autopilot's local frame and our map, so ``T_map_body(now) = T_map_body(capture) · Δ`` with
``Δ = T_odom_body(capture)⁻¹ · T_odom_body(now)``.

Samples are timed by their arrival on the bridge clock (the clock of the pose stamps); the telemetry's own
transport delay (milliseconds on a companion link) is not corrected.
"""

from __future__ import annotations

import collections
import threading

import numpy as np

from hi2gsloc_ros.geometry.poses import make_pose, quat_normalize, quat_to_rotmat, rotmat_to_quat
from hi2gsloc_ros.mavlink.frames import P_NED_ENU, rpy_to_rotmat

# FLU <-> FRD body axes (180 deg about x), as a matrix.
_FLU_FRD = np.diag([1.0, -1.0, -1.0])

__all__ = ["VehicleOdometry", "local_ned_frd_to_enu_flu"]


def local_ned_frd_to_enu_flu(p_ned, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Autopilot local position (NED, m) and attitude (rad, Z-Y-X) -> T_local_body [4, 4] in ENU / FLU."""
    R_ned_frd = rpy_to_rotmat(roll, pitch, yaw)
    return make_pose(P_NED_ENU @ R_ned_frd @ _FLU_FRD, P_NED_ENU @ np.asarray(p_ned, dtype=np.float64))


class VehicleOdometry:
    """Thread-safe history of the autopilot's local pose. Feed it every received message (``on_message``, from
    the link thread); ask ``delta_body(t_from_ns, t_to_ns)``."""

    def __init__(self, clock_ns, history_s: float = 5.0, max_gap_s: float = 0.25) -> None:
        self._clock_ns = clock_ns
        self._history_ns = int(history_s * 1e9)
        self._max_gap_ns = int(max_gap_s * 1e9)
        self._lock = threading.Lock()
        self._samples: collections.deque = collections.deque()  # (t_ns, p_enu [3], q_enu_flu [4] wxyz)
        self._attitude: tuple[float, float, float] | None = None

    def on_message(self, msg) -> bool:
        """Take LOCAL_POSITION_NED / ATTITUDE from the autopilot (component 1); True when one was used."""
        mtype = msg.get_type()
        if mtype not in ("ATTITUDE", "LOCAL_POSITION_NED") or msg.get_srcComponent() != 1:
            return False
        with self._lock:
            if mtype == "ATTITUDE":
                self._attitude = (float(msg.roll), float(msg.pitch), float(msg.yaw))
                return True
            if self._attitude is None:
                return False
            t = int(self._clock_ns())
            T = local_ned_frd_to_enu_flu((msg.x, msg.y, msg.z), *self._attitude)
            self._samples.append((t, T[:3, 3].copy(), rotmat_to_quat(T[:3, :3])))
            while self._samples and t - self._samples[0][0] > self._history_ns:
                self._samples.popleft()
            return True

    def latest_age_s(self) -> float | None:
        with self._lock:
            return None if not self._samples else (self._clock_ns() - self._samples[-1][0]) / 1e9

    def pose_at(self, t_ns: int) -> np.ndarray | None:
        """T_local_body [4, 4] (ENU / FLU) at ``t_ns``: interpolated between the two samples around it (position
        linearly, attitude by normalized quaternion interpolation), or the newest one when ``t_ns`` is at most
        ``max_gap_s`` after it. None when the history does not cover ``t_ns`` or has a gap there."""
        with self._lock:
            samples = list(self._samples)
        if not samples or t_ns < samples[0][0]:
            return None
        if t_ns >= samples[-1][0]:
            t, p, q = samples[-1]
            return make_pose(quat_to_rotmat(q), p) if t_ns - t <= self._max_gap_ns else None
        for (t0, p0, q0), (t1, p1, q1) in zip(samples, samples[1:], strict=False):
            if t0 <= t_ns <= t1:
                if t1 - t0 > self._max_gap_ns:
                    return None
                a = (t_ns - t0) / max(t1 - t0, 1)
                q1 = q1 if float(np.dot(q0, q1)) >= 0 else -q1
                return make_pose(quat_to_rotmat(quat_normalize((1 - a) * q0 + a * q1)), (1 - a) * p0 + a * p1)
        return None

    def delta_body(self, t_from_ns: int, t_to_ns: int) -> np.ndarray | None:
        """Relative motion Δ [4, 4] of the body from ``t_from_ns`` to ``t_to_ns`` in the body frame at
        ``t_from_ns`` (T(to) = T(from) · Δ), or None when the history does not cover both instants."""
        T_from, T_to = self.pose_at(int(t_from_ns)), self.pose_at(int(t_to_ns))
        if T_from is None or T_to is None:
            return None
        return np.linalg.inv(T_from) @ T_to
