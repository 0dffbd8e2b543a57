"""Frames for the autopilot feed: camera→body extrinsics, ENU/FLU → NED/FRD, covariance transforms and packing.

Inputs follow the project conventions (docs/INTERFACES.md): the localizer gives ``T_map_cam``, the camera
optical frame's pose in the map (local ENU, metres), with a 6x6 covariance over (x, y, z, rot X, rot Y, rot Z)
expressed in the map frame (ROS PoseWithCovariance: rotations about the fixed parent axes, i.e. a small
rotation ``dtheta`` perturbs the pose as ``R' = Exp(dtheta) R``).

The vehicle body frame is ROS FLU (REP-103: x forward, y left, z up). The extrinsics give ``T_body_cam`` (maps
optical-frame points into the body frame), so the vehicle pose is ``T_map_body = T_map_cam @ inv(T_body_cam)``.

The autopilot wants NED / FRD. The conversion is mavros's (see ../shared/docs/ROS_MAVLINK.md):
``p_ned = (y, x, -z)``, ``q_ned_frd = Q_NED_ENU ⊗ q_enu_flu ⊗ Q_FLU_FRD``, ``C_ned = T C Tᵀ`` with
``T = blkdiag(P, P)``. No rclpy here.
"""

from __future__ import annotations

import math

import numpy as np

from hi2gsloc_ros.geometry.poses import (
    invert_pose,
    make_pose,
    quat_multiply,
    quat_normalize,
    quat_to_rotmat,
    rotmat_to_quat,
)

_S = math.sqrt(0.5)
# Rotation taking ENU vectors to NED (180° about the (1, 1, 0)/√2 axis): (e, n, u) -> (n, e, -u).
Q_NED_ENU = np.array([0.0, _S, _S, 0.0])
# Rotation taking FRD body vectors to FLU (180° about x): (f, r, d) -> (f, -r, -d).
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])
# The same swap as a matrix, used on positions and on both 3x3 blocks of the covariance.
P_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# Camera optical axes (x right, y down, z forward) expressed in the body FLU frame: the columns are the optical
# x, y, z axes. Nadir with the image top pointing forward (REP-105 note): x_opt = -y_body, y_opt = -x_body,
# z_opt = -z_body.
R_BODY_CAM_NADIR = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

EXTRINSICS_PRESETS = ("nadir", "forward", "custom")

# Upper-triangle indices of a 6x6 in MAVLink's row-major order; the diagonal lands at 0, 6, 11, 15, 18, 20.
_UT_ROWS, _UT_COLS = np.triu_indices(6)
COVARIANCE_DIAGONAL_INDICES = (0, 6, 11, 15, 18, 20)


class ExtrinsicsError(ValueError):
    """Bad camera-to-body extrinsics parameters (names the field)."""


def rpy_to_rotmat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ROS/URDF fixed-axis roll-pitch-yaw (radians) -> R [3, 3] = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# Forward-looking camera: base→optical rpy (−π/2, 0, −π/2) (REP-103/105): z_opt = x_body, x_opt = -y_body,
# y_opt = -z_body.
R_BODY_CAM_FORWARD = rpy_to_rotmat(-math.pi / 2, 0.0, -math.pi / 2)


def rotmat_to_euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """R [3, 3] (body→world) -> (roll, pitch, yaw) radians, aerospace Z-Y-X order as MAVLink uses.

    At pitch = ±90° (gimbal lock) yaw absorbs the roll; not a concern for a flying multicopter's camera feed.
    """
    R = np.asarray(R, dtype=np.float64)
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def extrinsics_T_body_cam(preset: str, xyz=(0.0, 0.0, 0.0), quat_wxyz=None) -> np.ndarray:
    """Camera-to-body extrinsics ``T_body_cam`` [4, 4] (body FLU, camera optical).

    preset: "nadir" or "forward" (rotation fixed by the preset, ``quat_wxyz`` must be None), or "custom"
    (``quat_wxyz`` = rotation of the optical frame in the body frame, (w, x, y, z)). ``xyz`` is the optical
    centre's position in the body frame (metres) for every preset.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1)
    if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
        raise ExtrinsicsError(f"extrinsics xyz must be 3 finite numbers (metres), got {list(xyz)}")
    if preset == "nadir":
        R = R_BODY_CAM_NADIR
    elif preset == "forward":
        R = R_BODY_CAM_FORWARD
    elif preset == "custom":
        if quat_wxyz is None:
            raise ExtrinsicsError("extrinsics preset 'custom' needs a quaternion (w, x, y, z)")
        q = np.asarray(quat_wxyz, dtype=np.float64).reshape(-1)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise ExtrinsicsError(
                f"extrinsics quaternion must be 4 finite numbers (w, x, y, z), not zero; got {list(q)}")
        R = quat_to_rotmat(q)
    else:
        raise ExtrinsicsError(f"unknown extrinsics preset {preset!r}; expected one of {EXTRINSICS_PRESETS}")
    return make_pose(R, xyz)


def body_pose_from_camera(T_map_cam: np.ndarray, T_body_cam: np.ndarray) -> np.ndarray:
    """Vehicle pose ``T_map_body = T_map_cam · T_cam_body`` [4, 4]."""
    return np.asarray(T_map_cam, dtype=np.float64) @ invert_pose(T_body_cam)


def lever_arm_jacobian(offset_map: np.ndarray) -> np.ndarray:
    """6x6 Jacobian of the body pose w.r.t. the camera pose, both perturbed in the map frame.

    With ``p_body = p_cam + r`` (``r`` = camera→body offset in map axes) and a left rotation perturbation,
    ``p_body' ≈ p_body + dp + dtheta × r = p_body + dp − [r]× dtheta``; the rotation perturbation is unchanged
    because the extrinsics are fixed.
    """
    r = np.asarray(offset_map, dtype=np.float64)
    skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    J = np.eye(6)
    J[:3, 3:] = -skew
    return J


def camera_covariance_to_body(cov_cam: np.ndarray, T_map_cam: np.ndarray, T_map_body: np.ndarray) -> np.ndarray:
    """Covariance [6, 6] of the camera pose (map frame) -> covariance of the body pose (map frame)."""
    J = lever_arm_jacobian(np.asarray(T_map_body)[:3, 3] - np.asarray(T_map_cam)[:3, 3])
    C = np.asarray(cov_cam, dtype=np.float64)
    return J @ C @ J.T


def position_enu_to_ned(p_enu: np.ndarray) -> np.ndarray:
    """(e, n, u) -> (n, e, -u)."""
    return P_NED_ENU @ np.asarray(p_enu, dtype=np.float64)


def quat_enu_flu_to_ned_frd(q_enu_flu: np.ndarray) -> np.ndarray:
    """Body orientation: q_enu_flu (FLU body → ENU world) -> q_ned_frd (FRD body → NED world), (w, x, y, z)."""
    return quat_normalize(quat_multiply(quat_multiply(Q_NED_ENU, q_enu_flu), Q_FLU_FRD))


def covariance_enu_to_ned(cov_enu: np.ndarray) -> np.ndarray:
    """C_ned = T C Tᵀ, T = blkdiag(P, P): both the position and the rotation-axis components swap like vectors."""
    T = np.zeros((6, 6))
    T[:3, :3] = P_NED_ENU
    T[3:, 3:] = P_NED_ENU
    C = np.asarray(cov_enu, dtype=np.float64)
    return T @ C @ T.T


def pose_enu_flu_to_ned_frd(T_map_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_map_body [4, 4] (ENU world, FLU body) -> (p_ned [3], q_ned_frd [4] wxyz)."""
    T = np.asarray(T_map_body, dtype=np.float64)
    return position_enu_to_ned(T[:3, 3]), quat_enu_flu_to_ned_frd(rotmat_to_quat(T[:3, :3]))


def floor_variances(cov: np.ndarray, min_position_variance: float, min_angle_variance: float) -> np.ndarray:
    """Raise diagonal entries below the floors (m², rad²); NaN/inf diagonals become the floor too.

    Autopilots refuse or mis-weight zero variances (PX4's ROS 2 interface rejects them; EKF2 would treat a zero
    as perfect), and a raised diagonal keeps a positive semi-definite matrix positive semi-definite.
    """
    C = np.array(cov, dtype=np.float64, copy=True)
    floors = np.array([min_position_variance] * 3 + [min_angle_variance] * 3)
    d = np.diag(C).copy()
    bad = ~np.isfinite(d) | (d < floors)
    d[bad] = floors[bad]
    np.fill_diagonal(C, d)
    return C


def pack_covariance_upper_triangle(cov: np.ndarray) -> list[float]:
    """6x6 -> the 21-float row-major upper triangle MAVLink ODOMETRY / VISION_POSITION_ESTIMATE carry."""
    C = np.asarray(cov, dtype=np.float64)
    if C.shape != (6, 6):
        raise ValueError(f"covariance must be 6x6, got shape {C.shape}")
    return [float(v) for v in C[_UT_ROWS, _UT_COLS]]


def unpack_covariance_upper_triangle(packed) -> np.ndarray:
    """Inverse of :func:`pack_covariance_upper_triangle` (symmetric 6x6)."""
    v = np.asarray(packed, dtype=np.float64)
    if v.shape != (21,):
        raise ValueError(f"packed covariance must have 21 elements, got {v.shape}")
    C = np.zeros((6, 6))
    C[_UT_ROWS, _UT_COLS] = v
    return C + np.triu(C, 1).T
