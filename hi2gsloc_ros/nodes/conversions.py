"""ROS messages <-> core types. The only place where message layouts meet the project's numpy conventions, so
the nodes stay thin and these conversions are unit-tested once.

Conventions (DESIGN.md §3): poses on topics are the camera optical frame's pose in ``map`` (camera-to-map,
i.e. ``inv(T_cam_world)``), header.stamp = the image's stamp; covariances are 6x6 row-major over
(x, y, z, rot x, rot y, rot z) in ``map``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseWithCovarianceStamped, TransformStamped

from hi2gsloc_ros.formats import stamps
from hi2gsloc_ros.formats.validity_record import LEVEL_OF_STATUS as _RECORD_LEVELS
from hi2gsloc_ros.formats.validity_record import ValidityRecord, ValidityRecordError
from hi2gsloc_ros.geometry import geodesy
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import invert_pose, make_pose, quat_to_rotmat, rotmat_to_quat
from hi2gsloc_ros.localize.result import LocalizationResult

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE

# Validity level per result status (INTERFACES.md topic table), as the DiagnosticStatus byte.
LEVEL_OF_STATUS = {status: bytes([level]) for status, level in _RECORD_LEVELS.items()}
STATUS_OF_LEVEL = {v: k for k, v in LEVEL_OF_STATUS.items()}


class CameraInfoError(ValueError):
    """A CameraInfo that cannot describe the image (uncalibrated, NaN/zero focal length, bad size, ...)."""


# ---------------------------------------------------------------------------------------------------- stamps
def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (formats.stamps does the arithmetic)."""
    return stamps.stamp_ns(stamp.sec, stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    sec, nanosec = stamps.sec_nanosec(ns)
    return Time(sec=sec, nanosec=nanosec)


# ----------------------------------------------------------------------------------------------------- poses
def pose_msg_from_T_world_frame(T_world_frame: np.ndarray) -> Pose:
    """A 4x4 frame-to-world transform -> geometry_msgs/Pose (the frame's pose in world)."""
    T = np.asarray(T_world_frame, dtype=np.float64)
    q = rotmat_to_quat(T[:3, :3])
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z = (float(v) for v in q)
    return p


def T_world_frame_from_pose_msg(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4 frame-to-world; raises ValueError on a non-finite or zero quaternion."""
    q = np.array([pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z])
    t = np.array([pose.position.x, pose.position.y, pose.position.z])
    if not np.all(np.isfinite(t)):
        raise ValueError(f"pose position is not finite: {t.tolist()}")
    return make_pose(quat_to_rotmat(q), t)


def T_cam_world_from_pose_msg(pose: Pose) -> np.ndarray:
    """Camera pose in map (camera-to-map) -> T_cam_world (world-to-camera, COLMAP)."""
    return invert_pose(T_world_frame_from_pose_msg(pose))


def covariance_with_floor(cov: np.ndarray | None, position_sigma_floor_m: float, rotation_sigma_floor_rad: float,
                          default_position_sigma_m: float | None = None,
                          default_rotation_sigma_rad: float | None = None) -> list[float]:
    """A 6x6 pose covariance as the 36-float row-major list of PoseWithCovariance, never zeros.

    ``cov`` None or non-finite -> a diagonal from the defaults (or the floors). Otherwise the matrix is
    symmetrised and each diagonal variance raised to at least floor² (position m², rotation rad²); raising a
    diagonal element keeps the matrix positive semi-definite. Autopilots refuse or over-trust zero variances
    (PX4 refuses them, mavros sends them), hence the floor.
    """
    pf2 = float(position_sigma_floor_m) ** 2
    rf2 = float(rotation_sigma_floor_rad) ** 2
    if pf2 <= 0 or rf2 <= 0:
        raise ValueError("covariance floors must be positive")
    floor = np.array([pf2] * 3 + [rf2] * 3)
    C = None if cov is None else np.asarray(cov, dtype=np.float64)
    if C is None or C.shape != (6, 6) or not np.all(np.isfinite(C)):
        dp = pf2 if default_position_sigma_m is None else float(default_position_sigma_m) ** 2
        dr = rf2 if default_rotation_sigma_rad is None else float(default_rotation_sigma_rad) ** 2
        C = np.diag([max(dp, pf2)] * 3 + [max(dr, rf2)] * 3)
    else:
        C = 0.5 * (C + C.T)
        d = np.diag(C)
        C = C + np.diag(np.maximum(floor - d, 0.0))
    return [float(v) for v in C.reshape(-1)]


def pose_with_covariance_msg(T_cam_world: np.ndarray, covariance36: Iterable[float], stamp: Time,
                             frame_id: str) -> PoseWithCovarianceStamped:
    """Camera optical pose in ``frame_id`` (camera-to-map) from T_cam_world, stamped with the image stamp."""
    m = PoseWithCovarianceStamped()
    m.header.stamp = stamp
    m.header.frame_id = frame_id
    m.pose.pose = pose_msg_from_T_world_frame(invert_pose(T_cam_world))
    m.pose.covariance = [float(v) for v in covariance36]
    return m


def T_base_cam_from_params(xyz: Iterable[float], rpy: Iterable[float]) -> np.ndarray:
    """Camera optical frame -> base_link transform from translation (m) and fixed-axis roll, pitch, yaw (rad),
    the URDF/static_transform_publisher convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    x = np.asarray(list(xyz), dtype=np.float64)
    r, p, y = (float(v) for v in rpy)
    if x.shape != (3,):
        raise ValueError(f"camera-to-base translation needs 3 values, got {x.tolist()}")
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return make_pose(Rz @ Ry @ Rx, x)


def T_map_base(T_cam_world: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """base_link pose in map: T_map_cam @ T_cam_base."""
    return invert_pose(T_cam_world) @ invert_pose(T_base_cam)


def transform_stamped(T_parent_child: np.ndarray, stamp: Time, parent: str, child: str) -> TransformStamped:
    ts = TransformStamped()
    ts.header.stamp = stamp
    ts.header.frame_id = parent
    ts.child_frame_id = child
    p = pose_msg_from_T_world_frame(T_parent_child)
    ts.transform.translation.x, ts.transform.translation.y, ts.transform.translation.z = (
        p.position.x, p.position.y, p.position.z)
    ts.transform.rotation = p.orientation
    return ts


# ---------------------------------------------------------------------------------------------------- camera
def camera_from_camera_info(msg: Any):
    """sensor_msgs/CameraInfo -> PinholeCamera (no distortion) or geometry.camera.CameraModel (distorted).

    Uses K (not P): K is the intrinsic matrix of the raw image the localizer receives. Raises CameraInfoError
    naming the bad field: zero size, uncalibrated (K[0] == 0), NaN or non-positive focal length, non-finite
    principal point or distortion.
    """
    w, h = int(msg.width), int(msg.height)
    if w <= 0 or h <= 0:
        raise CameraInfoError(f"camera info size must be positive, got {w}x{h}")
    k = np.asarray(msg.k, dtype=np.float64)
    if k.shape != (9,):
        raise CameraInfoError(f"camera info k must have 9 elements, got {k.size}")
    fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    if not (np.isfinite(fx) and np.isfinite(fy)):
        raise CameraInfoError(f"camera info focal length is not finite (fx={fx}, fy={fy})")
    if fx == 0 and fy == 0:
        raise CameraInfoError("camera info is uncalibrated: focal length is zero (k[0] == k[4] == 0)")
    if fx <= 0 or fy <= 0:
        raise CameraInfoError(f"camera info focal length must be positive (fx={fx}, fy={fy})")
    if not (np.isfinite(cx) and np.isfinite(cy)):
        raise CameraInfoError(f"camera info principal point is not finite (cx={cx}, cy={cy})")
    d = np.asarray(msg.d, dtype=np.float64)
    if not np.all(np.isfinite(d)):
        raise CameraInfoError(f"camera info distortion d has non-finite values: {d.tolist()}")
    if d.size == 0 or not np.any(d):
        # ROS/OpenCV put pixel centres on integers, the project (COLMAP, gsplat) at +0.5: shift K's principal
        # point exactly as CameraModel.from_camera_info does for distorted cameras.
        return PinholeCamera(float(fx), float(fy), float(cx) + 0.5, float(cy) + 0.5, w, h)
    try:
        from hi2gsloc_ros.geometry.camera import CameraModel  # the formats owner's distorted models
    except ImportError as e:  # pragma: no cover - only while geometry.camera lacks CameraModel
        raise CameraInfoError("distorted camera info needs geometry.camera.CameraModel, which is missing") from e
    try:
        return CameraModel.from_camera_info(w, h, str(msg.distortion_model), d, k)
    except ValueError as e:
        raise CameraInfoError(f"camera info: {e}") from e


def camera_info_key(msg: Any) -> tuple:
    """What identifies a camera calibration (everything but the header), to detect 'unchanged' infos."""
    return (int(msg.width), int(msg.height), str(msg.distortion_model), tuple(float(v) for v in msg.d),
            tuple(float(v) for v in msg.k), int(msg.binning_x), int(msg.binning_y))


# --------------------------------------------------------------------------------------------------- geodesy
# The numbers and the datums are geometry.geodesy's; these two keep the tuple-shaped calls of map_info and the
# NavSatFix prior.
def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float,
                    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float) -> np.ndarray:
    """WGS84 latitude/longitude/altitude -> local ENU metres [3] about the origin (exact, via ECEF). Both altitudes
    must be in the same datum (e.g. a NavSatFix altitude, ellipsoidal, with an ellipsoidal origin); with a
    GeoOrigin of a stated datum use geodesy.navsatfix_lla_to_enu / gps_input_lla_to_enu instead."""
    vals = (lat_deg, lon_deg, alt_m, origin_lat_deg, origin_lon_deg, origin_alt_m)
    if not all(math.isfinite(float(v)) for v in vals):
        raise ValueError(f"geodetic coordinates must be finite, got {vals}")
    origin = geodesy.GeoOrigin(origin_lat_deg, origin_lon_deg, origin_alt_m, geodesy.ELLIPSOID)
    return geodesy.geodetic_to_enu([lat_deg, lon_deg, alt_m], origin)


def geo_origin_from_manifest(manifest: Mapping) -> tuple[float, float, float] | None:
    """(lat, lon, alt) of the map's optional geo origin in the manifest's altitude datum (AMSL unless it states
    ``altitude_datum``), or None; geodesy.geo_origin_from_manifest reads it (and gives the datum)."""
    g = geodesy.geo_origin_from_manifest(manifest)
    return None if g is None else (g.lat_deg, g.lon_deg, g.alt_m)


# ----------------------------------------------------------------------------------------- validity records
def _kv(key: str, value: Any) -> KeyValue:
    if isinstance(value, float):
        value = f"{value:.6g}"
    elif isinstance(value, (dict, list)):
        value = json.dumps(value, separators=(",", ":"))
    return KeyValue(key=key, value=str(value))


def _level_int(level: Any) -> int:
    # rclpy gives DiagnosticStatus.level as one byte
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


def validity_array(stamp: Time, frame_id: str, name: str, record: ValidityRecord) -> DiagnosticArray:
    """A ValidityRecord as the /hi2gsloc/validity message: header.stamp = image stamp, one DiagnosticStatus with
    the record's level, message and key values (formats.validity_record defines the record)."""
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.header.frame_id = frame_id
    st = DiagnosticStatus()
    st.level = bytes([record.level])
    st.name = name
    st.message = record.message
    st.hardware_id = frame_id
    st.values = [KeyValue(key=k, value=v) for k, v in record.to_key_values()]
    arr.status = [st]
    return arr


def validity_msg(stamp: Time, frame_id: str, name: str, status: str, reason: str, *, confidence: float = 0.0,
                 inliers: int = 0, matches: int = 0, timings_ms: Mapping[str, float] | None = None,
                 stage: str = "", T_cam_world: np.ndarray | None = None, tracking_state: str = "",
                 reset_counter: int | None = None) -> DiagnosticArray:
    """The per-image validity record of /hi2gsloc/validity (INTERFACES.md; layout in formats.validity_record).

    qvec / tvec (COLMAP world-to-camera in `map`) are included whenever a pose exists, also for unreliable
    results, so evaluation can score rejected frames; such a pose is never published on /hi2gsloc/pose. Raises
    ValidityRecordError (a ValueError) on an unknown status.
    """
    record = ValidityRecord.with_pose(status, reason, T_cam_world=T_cam_world, confidence=float(confidence),
                                      inliers=int(inliers), matches=int(matches), timings_ms=dict(timings_ms or {}),
                                      stage=stage, tracking_state=tracking_state, reset_counter=reset_counter)
    return validity_array(stamp, frame_id, name, record)


def validity_from_result(stamp: Time, frame_id: str, name: str, result: LocalizationResult,
                         extra_timings: Mapping[str, float] | None = None, *, stage: str = "dense",
                         tracking_state: str = "", reset_counter: int | None = None) -> DiagnosticArray:
    return validity_array(stamp, frame_id, name, ValidityRecord.from_result(
        result, extra_timings, stage=stage, tracking_state=tracking_state, reset_counter=reset_counter))


def validity_record_from_msg(msg: DiagnosticArray) -> ValidityRecord:
    """Decode a /hi2gsloc/validity message (its first status); raises ValidityRecordError naming what is wrong.
    The stamp and frame are the header's (``stamp_to_ns(msg.header.stamp)``)."""
    if not msg.status:
        raise ValidityRecordError("the DiagnosticArray carries no status")
    st = msg.status[0]
    return ValidityRecord.from_key_values(((kv.key, kv.value) for kv in st.values), message=st.message,
                                          level=_level_int(st.level))


def parse_validity(msg: DiagnosticArray) -> dict:
    """A validity record back as a dict (stamp_ns, frame_id, level, status, reason, confidence, inliers, matches,
    timings_ms, stage) — for tests and logs; code that acts on records uses validity_record_from_msg."""
    rec = validity_record_from_msg(msg)
    return {
        "stamp_ns": stamp_to_ns(msg.header.stamp),
        "frame_id": msg.header.frame_id,
        "level": msg.status[0].level,
        "status": rec.status,
        "reason": rec.reason,
        "confidence": 0.0 if rec.confidence is None else rec.confidence,
        "inliers": rec.inliers,
        "matches": rec.matches,
        "timings_ms": dict(rec.timings_ms),
        "stage": rec.stage,
    }


def sparse_status_msg(stamp: Time, frame_id: str, name: str, ok: bool, reason: str, *, inliers: int,
                      matches: int, timings_ms: Mapping[str, float] | None = None) -> DiagnosticArray:
    """The stamped sparse record of /hi2gsloc/sparse_status: OK when the sparse stage produced a pose."""
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.header.frame_id = frame_id
    st = DiagnosticStatus(level=OK if ok else ERROR, name=name, message=reason or ("ok" if ok else "failed"),
                          hardware_id=frame_id)
    st.values = [
        _kv("inliers", int(inliers)),
        _kv("matches", int(matches)),
        _kv("timings_ms", {k: round(float(v), 3) for k, v in (timings_ms or {}).items()}),
    ]
    arr.status = [st]
    return arr


def diagnostic_status(name: str, level: bytes, message: str, values: Mapping[str, Any] | None = None,
                      hardware_id: str = "") -> DiagnosticStatus:
    st = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id)
    st.values = [_kv(k, v) for k, v in (values or {}).items()]
    return st
