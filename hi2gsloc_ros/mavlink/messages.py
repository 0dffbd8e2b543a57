"""What the bridge sends: the vehicle estimate in NED/FRD and the MAVLink messages built from it. No rclpy.

Messages are built as pymavlink MAVLink 2 message objects (``pymavlink.dialects.v20.common``) so that they can
be queued and packed later by the link thread, which owns the sequence numbers.

Semantics (documented in docs/MAVLINK.md):
- ``time_usec`` is the image capture stamp, never the send time.
- ``quality`` = round(1 + 99 · confidence) for a confidence in [0, 1] (1 = barely valid, 100 = certain);
  0 ("unknown") when the localizer gave no confidence. −1 ("failed") is never sent: failed results are not
  poses.
- Velocities are NaN (unknown): a single-image localizer measures no velocity.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

# The v20 dialect module is imported directly (not through mavutil) so message classes are MAVLink 2 whatever
# MAVLINK20 says; ODOMETRY and GPS_INPUT extensions exist only there.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from hi2gsloc_ros.geometry.geodesy import GeoOrigin, enu_to_gps_input_lla  # noqa: E402
from hi2gsloc_ros.geometry.poses import quat_to_rotmat  # noqa: E402
from hi2gsloc_ros.mavlink.frames import (  # noqa: E402
    body_pose_from_camera,
    camera_covariance_to_body,
    covariance_enu_to_ned,
    floor_variances,
    pack_covariance_upper_triangle,
    pose_enu_flu_to_ned_frd,
    rotmat_to_euler_zyx,
)

PROFILES = ("px4", "ardupilot")
MESSAGE_TYPES = ("odometry", "vision_position_estimate")

MAV_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED  # 1
MAV_FRAME_BODY_FRD = mavlink2.MAV_FRAME_BODY_FRD  # 12
MAV_FRAME_LOCAL_FRD = mavlink2.MAV_FRAME_LOCAL_FRD  # 20
MAV_ESTIMATOR_TYPE_VISION = mavlink2.MAV_ESTIMATOR_TYPE_VISION  # 2
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL  # 511
# The vehicle odometry latency compensation asks for (mavlink.odometry).
ODOMETRY_STREAM_IDS = (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE)

# GPS_INPUT: we measure no velocity, so the autopilot must ignore the velocity fields and their accuracy.
GPS_INPUT_IGNORE_FLAGS = (
    mavlink2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
    | mavlink2.GPS_INPUT_IGNORE_FLAG_VEL_VERT
    | mavlink2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
)
GPS_FIX_TYPE_3D = 3
# A constant, plausible satellite count: autopilots gate GPS health on it (ArduPilot wants >= 6 for a 3D fix).
GPS_INPUT_SATELLITES_VISIBLE = 10
# DOP = accuracy / UERE with the user-equivalent range error taken as 1 m, i.e. hdop numerically equals the
# horizontal 1-sigma accuracy in metres.
GPS_UERE_M = 1.0
GPS_EPOCH_UNIX_S = 315964800  # 1980-01-06T00:00:00Z
GPS_LEAP_SECONDS = 18  # GPS - UTC since 2017-01-01

class MavlinkConfigError(ValueError):
    """A bad bridge setting (profile, message type, geo origin source); the message names it."""


def frame_ids(profile: str, map_north_aligned: bool) -> tuple[int, int]:
    """(frame_id, child_frame_id) for ODOMETRY.

    px4: LOCAL_NED when the map's x axis points east and y north (EKF2 may then fuse the vision heading as a
    true heading), LOCAL_FRD otherwise (EKF2 estimates the yaw offset). ardupilot: LOCAL_FRD / BODY_FRD only,
    anything else is dropped silently by ArduPilot.
    """
    if profile == "px4":
        return (MAV_FRAME_LOCAL_NED if map_north_aligned else MAV_FRAME_LOCAL_FRD), MAV_FRAME_BODY_FRD
    if profile == "ardupilot":
        return MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD
    raise MavlinkConfigError(f"unknown autopilot profile {profile!r}; expected one of {PROFILES}")


def quality_from_confidence(confidence: float | None) -> int:
    """Localizer confidence in [0, 1] -> MAVLink quality 1..100 (0 = unknown when confidence is missing)."""
    if confidence is None or not math.isfinite(confidence):
        return 0
    c = min(max(float(confidence), 0.0), 1.0)
    return int(math.floor(1 + 99 * c + 0.5))  # half up (Python round() is half-even)


@dataclass
class VehicleEstimate:
    """One vehicle pose ready to send.

    time_usec: image capture time (µs, on the stamp clock); position_ned [3] m; q_ned_frd [4] wxyz (FRD body →
    NED); covariance_ned [6, 6] over (x, y, z, rot x, rot y, rot z) in NED axes, floored; T_map_body [4, 4] in
    ENU/FLU (kept for jump detection and GPS_INPUT); covariance_map [6, 6] body covariance in the ENU map frame.
    """

    time_usec: int
    position_ned: np.ndarray
    q_ned_frd: np.ndarray
    covariance_ned: np.ndarray
    T_map_body: np.ndarray
    covariance_map: np.ndarray

    @property
    def euler_ned(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) radians of the FRD body in NED."""
        return rotmat_to_euler_zyx(quat_to_rotmat(self.q_ned_frd))


def sanitize_camera_covariance(cov, fallback_position_std_m: float, fallback_angle_std_rad: float) -> np.ndarray:
    """The localizer's 6x6, or a diagonal fallback when it is missing, all zero (mavros-style "unknown"), of the
    wrong shape, or not finite."""
    fallback = np.diag([fallback_position_std_m**2] * 3 + [fallback_angle_std_rad**2] * 3)
    if cov is None:
        return fallback
    C = np.asarray(cov, dtype=np.float64)
    if C.size != 36 or not np.all(np.isfinite(C)) or not np.any(C):
        return fallback
    C = C.reshape(6, 6)
    return 0.5 * (C + C.T)  # symmetrise: float32 round trips through messages leave tiny asymmetries


def make_vehicle_estimate(
    stamp_ns: int,
    T_map_cam: np.ndarray,
    cov_cam,
    T_body_cam: np.ndarray,
    *,
    min_position_variance: float,
    min_angle_variance: float,
    fallback_position_std_m: float,
    fallback_angle_std_rad: float,
) -> VehicleEstimate:
    """Camera pose + covariance (map ENU) -> vehicle pose in NED/FRD with a floored NED covariance."""
    T_map_body = body_pose_from_camera(T_map_cam, T_body_cam)
    C_cam = sanitize_camera_covariance(cov_cam, fallback_position_std_m, fallback_angle_std_rad)
    C_body = camera_covariance_to_body(C_cam, T_map_cam, T_map_body)
    C_ned = floor_variances(covariance_enu_to_ned(C_body), min_position_variance, min_angle_variance)
    p_ned, q_ned = pose_enu_flu_to_ned_frd(T_map_body)
    return VehicleEstimate(
        time_usec=int(stamp_ns) // 1000,
        position_ned=p_ned,
        q_ned_frd=q_ned,
        covariance_ned=C_ned,
        T_map_body=T_map_body,
        covariance_map=C_body,
    )


def propagate_vehicle_estimate(est: VehicleEstimate, delta_body: np.ndarray, stamp_ns: int, dt_s: float,
                               drift_mps: float, drift_rad_s: float, min_position_variance: float,
                               min_angle_variance: float) -> VehicleEstimate:
    """Carry ``est`` forward by the body-frame motion ``delta_body`` [4, 4] (ENU/FLU, T(new) = T(old) · Δ) that
    took ``dt_s`` seconds, and restamp it ``stamp_ns``.

    The covariance [6, 6] (map frame) grows by (drift · dt)² on the position and on the angle diagonals: the
    odometry's own error over the span, which is unknown to us and set by the two drift rates. The pose's
    uncertainty itself is carried unchanged (its rotation uncertainty moving the propagated position by
    δθ × displacement is neglected: the displacement over a second is small against the map distances).
    """
    T_map_body = est.T_map_body @ np.asarray(delta_body, dtype=np.float64)
    dt = max(float(dt_s), 0.0)
    C_map = est.covariance_map + np.diag([(drift_mps * dt) ** 2] * 3 + [(drift_rad_s * dt) ** 2] * 3)
    C_ned = floor_variances(covariance_enu_to_ned(C_map), min_position_variance, min_angle_variance)
    p_ned, q_ned = pose_enu_flu_to_ned_frd(T_map_body)
    return VehicleEstimate(time_usec=int(stamp_ns) // 1000, position_ned=p_ned, q_ned_frd=q_ned,
                           covariance_ned=C_ned, T_map_body=T_map_body, covariance_map=C_map)


def set_message_interval_message(target_system: int, target_component: int, message_id: int, interval_us: float):
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL: ask the autopilot to stream ``message_id`` on this link."""
    return mavlink2.MAVLink_command_long_message(int(target_system), int(target_component),
                                                 MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(message_id),
                                                 float(interval_us), 0, 0, 0, 0, 0)


_NAN = float("nan")
# MAVLink's "unknown covariance": NaN in the first element.
_UNKNOWN_COVARIANCE = [_NAN] + [0.0] * 20


def odometry_message(
    est: VehicleEstimate,
    *,
    frame_id: int,
    child_frame_id: int,
    reset_counter: int,
    quality: int,
    estimator_type: int = MAV_ESTIMATOR_TYPE_VISION,
) -> mavlink2.MAVLink_odometry_message:
    """ODOMETRY (#331): pose in ``frame_id``, velocities unknown (NaN) in ``child_frame_id``."""
    x, y, z = (float(v) for v in est.position_ned)
    return mavlink2.MAVLink_odometry_message(
        est.time_usec,
        frame_id,
        child_frame_id,
        x,
        y,
        z,
        [float(v) for v in est.q_ned_frd],
        _NAN,
        _NAN,
        _NAN,
        _NAN,
        _NAN,
        _NAN,
        pack_covariance_upper_triangle(est.covariance_ned),
        list(_UNKNOWN_COVARIANCE),
        reset_counter & 0xFF,
        estimator_type,
        int(quality),
    )


def vision_position_estimate_message(est: VehicleEstimate, *,
                                     reset_counter: int) -> mavlink2.MAVLink_vision_position_estimate_message:
    """VISION_POSITION_ESTIMATE (#102): NED position and Euler angles (PX4 always reads it as NED)."""
    roll, pitch, yaw = est.euler_ned
    x, y, z = (float(v) for v in est.position_ned)
    return mavlink2.MAVLink_vision_position_estimate_message(
        est.time_usec, x, y, z, roll, pitch, yaw, pack_covariance_upper_triangle(est.covariance_ned),
        reset_counter & 0xFF
    )


def origin_e7(origin: GeoOrigin) -> tuple[int, int, int]:
    """(latitude degE7, longitude degE7, altitude mm AMSL) of the map origin, as SET_GPS_GLOBAL_ORIGIN carries it and
    GPS_GLOBAL_ORIGIN reports it back."""
    return (int(round(origin.lat_deg * 1e7)), int(round(origin.lon_deg * 1e7)),
            int(round(origin.amsl_alt_m * 1000.0)))


def gps_week_and_ms(time_usec: int) -> tuple[int, int]:
    """UNIX time (µs) -> (GPS week, ms of week). Stamps before the GPS epoch (e.g. a simulated clock starting at
    0) give (0, 0): the autopilot then cannot take the time from it, which is harmless for positioning."""
    gps_ms = (int(time_usec) // 1000) - (GPS_EPOCH_UNIX_S - GPS_LEAP_SECONDS) * 1000
    if gps_ms < 0:
        return 0, 0
    week_ms = 604800 * 1000
    return gps_ms // week_ms, gps_ms % week_ms


def set_gps_global_origin_message(origin: GeoOrigin, target_system: int, time_usec: int = 0):
    """SET_GPS_GLOBAL_ORIGIN (#48): the EKF origin (ArduPilot needs one before it uses external navigation); its
    altitude is AMSL."""
    lat_e7, lon_e7, alt_mm = origin_e7(origin)
    return mavlink2.MAVLink_set_gps_global_origin_message(int(target_system), lat_e7, lon_e7, alt_mm, int(time_usec))


def gps_input_message(est: VehicleEstimate, origin: GeoOrigin, *,
                      satellites_visible: int = GPS_INPUT_SATELLITES_VISIBLE):
    """GPS_INPUT (#232) for GNSS-denied flight: the vehicle position as a 3D fix.

    lat/lon from the body's ENU position, exact WGS84 (``geometry.geodesy.enu_to_gps_input_lla``), alt in metres
    AMSL (the origin's N, geoid separation, taken as constant over the map); horiz_accuracy = sqrt(σe² + σn²)
    (DRMS), vert_accuracy = σu, from the body position covariance; hdop/vdop = accuracy / 1 m; velocities ignored
    (ignore_flags); yaw = heading in cdeg (36000 = north, 0 would mean "no yaw").
    """
    lat, lon, alt = (float(v) for v in enu_to_gps_input_lla(est.T_map_body[:3, 3], origin))
    C = est.covariance_ned
    horiz = math.sqrt(max(C[0, 0], 0.0) + max(C[1, 1], 0.0))
    vert = math.sqrt(max(C[2, 2], 0.0))
    week, week_ms = gps_week_and_ms(est.time_usec)
    yaw_deg = math.degrees(est.euler_ned[2]) % 360.0
    yaw_cd = int(round(yaw_deg * 100)) or 36000
    if yaw_cd > 36000:
        yaw_cd = 36000
    return mavlink2.MAVLink_gps_input_message(
        est.time_usec,
        0,
        GPS_INPUT_IGNORE_FLAGS,
        week_ms,
        week,
        GPS_FIX_TYPE_3D,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        float(alt),
        horiz / GPS_UERE_M,
        vert / GPS_UERE_M,
        0.0,
        0.0,
        0.0,
        0.0,
        horiz,
        vert,
        int(satellites_visible),
        yaw_cd,
    )
