"""ROS messages <-> core types. The only place where message layouts meet the project's numpy conventions, so
the nodes stay thin and these conversions are unit-tested once.

Conventions (DESIGN.md §3): poses on topics are the camera optical frame's pose in ``map`` (camera-to-map,
i.e. ``inv(T_cam_world)``), header.stamp = the image's stamp; covariances are 6x6 row-major over
(x, y, z, rot x, rot y, rot z) in ``map``.
"""

from __future__ import annotations

import json
import math
from typing import Any, Iterable, Mapping

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseWithCovarianceStamped, TransformStamped

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import invert_pose, make_pose, quat_to_rotmat, qvec_tvec_from_pose, rotmat_to_quat
from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID, LocalizationResult

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE

# Validity level per result status (INTERFACES.md topic table).
LEVEL_OF_STATUS = {VALID: OK, UNRELIABLE: WARN, FAILED: ERROR}
STATUS_OF_LEVEL = {v: k for k, v in LEVEL_OF_STATUS.items()}


class CameraInfoError(ValueError):
    """A CameraInfo that cannot describe the image (uncalibrated, NaN/zero focal length, bad size, ...)."""


# ---------------------------------------------------------------------------------------------------- stamps
def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    ns = int(ns)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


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
_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def _geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = _WGS84_A / math.sqrt(1 - _WGS84_E2 * math.sin(lat) ** 2)
    return np.array([
        (n + alt_m) * math.cos(lat) * math.cos(lon),
        (n + alt_m) * math.cos(lat) * math.sin(lon),
        (n * (1 - _WGS84_E2) + alt_m) * math.sin(lat),
    ])


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float,
                    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float) -> np.ndarray:
    """WGS84 latitude/longitude/ellipsoid altitude -> local ENU metres about the origin (exact, via ECEF)."""
    vals = (lat_deg, lon_deg, alt_m, origin_lat_deg, origin_lon_deg, origin_alt_m)
    if not all(math.isfinite(float(v)) for v in vals):
        raise ValueError(f"geodetic coordinates must be finite, got {vals}")
    d = _geodetic_to_ecef(lat_deg, lon_deg, alt_m) - _geodetic_to_ecef(origin_lat_deg, origin_lon_deg, origin_alt_m)
    lat0, lon0 = math.radians(origin_lat_deg), math.radians(origin_lon_deg)
    R = np.array([
        [-math.sin(lon0), math.cos(lon0), 0.0],
        [-math.sin(lat0) * math.cos(lon0), -math.sin(lat0) * math.sin(lon0), math.cos(lat0)],
        [math.cos(lat0) * math.cos(lon0), math.cos(lat0) * math.sin(lon0), math.sin(lat0)],
    ])
    return R @ d


def geo_origin_from_manifest(manifest: Mapping) -> tuple[float, float, float] | None:
    """(lat, lon, alt) of the map's optional geo origin, or None. Accepts the manifest's ``frame.geo_origin``
    as a mapping with lat/lon/alt (or latitude/longitude/altitude) or a 3-list."""
    frame = manifest.get("frame") or {}
    g = frame.get("geo_origin") if isinstance(frame, Mapping) else None
    if g is None:
        g = manifest.get("geo_origin")
    if g is None:
        return None
    if isinstance(g, Mapping):
        lat = g.get("lat", g.get("latitude"))
        lon = g.get("lon", g.get("longitude"))
        alt = g.get("alt", g.get("altitude", 0.0))
        if lat is None or lon is None:
            return None
        return float(lat), float(lon), float(alt or 0.0)
    g = list(g)
    if len(g) < 2:
        return None
    return float(g[0]), float(g[1]), float(g[2]) if len(g) > 2 else 0.0


# ----------------------------------------------------------------------------------------- validity records
def _kv(key: str, value: Any) -> KeyValue:
    if isinstance(value, float):
        value = f"{value:.6g}"
    elif isinstance(value, (dict, list)):
        value = json.dumps(value, separators=(",", ":"))
    return KeyValue(key=key, value=str(value))


def validity_msg(stamp: Time, frame_id: str, name: str, status: str, reason: str, *, confidence: float = 0.0,
                 inliers: int = 0, matches: int = 0, timings_ms: Mapping[str, float] | None = None,
                 stage: str = "", T_cam_world: np.ndarray | None = None) -> DiagnosticArray:
    """The per-image validity record of /hi2gsloc/validity (INTERFACES.md).

    header.stamp = image stamp; status[0].level OK/WARN/ERROR for valid/unreliable/failed; message = reason;
    values: status, confidence, inliers, matches, timings_ms (JSON object), stage (which step decided), and
    qvec / tvec (JSON lists, COLMAP world-to-camera in `map`) whenever a pose exists, also for unreliable results,
    so evaluation can score rejected frames; such a pose is never published on /hi2gsloc/pose.
    """
    if status not in LEVEL_OF_STATUS:
        raise ValueError(f"unknown status {status!r}")
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.header.frame_id = frame_id
    st = DiagnosticStatus()
    st.level = LEVEL_OF_STATUS[status]
    st.name = name
    st.message = reason or status
    st.hardware_id = frame_id
    st.values = [
        _kv("status", status),
        _kv("confidence", float(confidence)),
        _kv("inliers", int(inliers)),
        _kv("matches", int(matches)),
        _kv("timings_ms", {k: round(float(v), 3) for k, v in (timings_ms or {}).items()}),
        _kv("stage", stage),
    ]
    if T_cam_world is not None:
        q, t = qvec_tvec_from_pose(T_cam_world)
        st.values += [_kv("qvec", [float(v) for v in q]), _kv("tvec", [float(v) for v in t])]
    arr.status = [st]
    return arr


def validity_from_result(stamp: Time, frame_id: str, name: str, result: LocalizationResult,
                         extra_timings: Mapping[str, float] | None = None) -> DiagnosticArray:
    last = result.dense[-1] if result.dense else result.sparse
    inliers = last.num_inliers if last is not None else 0
    matches = last.num_matches if last is not None else 0
    timings = dict(result.timings_ms)
    timings.update(extra_timings or {})
    return validity_msg(stamp, frame_id, name, result.status, result.reason, confidence=result.confidence,
                        inliers=inliers, matches=matches, timings_ms=timings, stage="dense",
                        T_cam_world=result.T_cam_world)


def parse_validity(msg: DiagnosticArray) -> dict:
    """A validity record back as a dict (stamp_ns, level, status, reason, confidence, inliers, matches,
    timings_ms, stage) — for the replay, the bridge and tests."""
    st = msg.status[0]
    vals = {kv.key: kv.value for kv in st.values}
    return {
        "stamp_ns": stamp_to_ns(msg.header.stamp),
        "frame_id": msg.header.frame_id,
        "level": st.level,
        "status": vals.get("status", STATUS_OF_LEVEL.get(st.level, FAILED)),
        "reason": st.message,
        "confidence": float(vals.get("confidence", 0.0)),
        "inliers": int(vals.get("inliers", 0)),
        "matches": int(vals.get("matches", 0)),
        "timings_ms": json.loads(vals.get("timings_ms", "{}")),
        "stage": vals.get("stage", ""),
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
