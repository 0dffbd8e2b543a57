"""SE(3) and quaternion helpers, and pose errors.

Conventions used everywhere in the project:
- Quaternions are (w, x, y, z), Hamilton product, and rotate vectors actively: v' = q v q*.
- A pose ``T_a_b`` is a 4x4 matrix mapping points from frame b to frame a (p_a = T_a_b @ p_b).
  COLMAP's (qvec, tvec) is world-to-camera: T_cam_world.
- Rotation errors use the clamped-trace formula: acos((clamp(trace(R_a R_b^T), -1, 3) - 1) / 2).

Functions take numpy arrays with the shapes documented; batched variants accept leading dimensions.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """q: [..., 4] (w, x, y, z) -> unit quaternion with w >= 0."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(q)):
        raise ValueError("quaternion must be finite and non-zero")
    q = q / n
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """q: [..., 4] (w, x, y, z), any norm > 0 -> R: [..., 3, 3]."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(R.shape[:-1] + (3, 3))


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """R: [3, 3] rotation matrix -> q: [4] (w, x, y, z), w >= 0 (Shepperd's method, stable for all R)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"expected a 3x3 rotation matrix, got shape {R.shape}")
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b; a, b: [..., 4] (w, x, y, z)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def axis_angle_to_rotmat(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues: axis_angle [3] (radians, direction = axis) -> R [3, 3]."""
    v = np.asarray(axis_angle, dtype=np.float64)
    theta = np.linalg.norm(v)
    if theta < 1e-12:
        return np.eye(3)
    k = v / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx


def rotmat_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """R [3, 3] -> axis * angle [3] (radians)."""
    q = rotmat_to_quat(R)
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return np.zeros(3)
    angle = 2 * math.atan2(s, q[0])
    return q[1:] / s * angle


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R [3, 3], t [3] -> T [4, 4]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform T [4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    t = T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def pose_from_qvec_tvec(qvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """COLMAP (qvec wxyz, tvec) -> T_cam_world [4, 4]."""
    return make_pose(quat_to_rotmat(qvec), tvec)


def qvec_tvec_from_pose(T_cam_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_cam_world [4, 4] -> (qvec [4] wxyz, tvec [3]) in the COLMAP convention."""
    T = np.asarray(T_cam_world, dtype=np.float64)
    return rotmat_to_quat(T[:3, :3]), T[:3, 3].copy()


def camera_center(T_cam_world: np.ndarray) -> np.ndarray:
    """World position [3] of the camera centre of a world-to-camera pose."""
    T = np.asarray(T_cam_world, dtype=np.float64)
    return -T[:3, :3].T @ T[:3, 3]


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle between two rotations in degrees, clamped-trace formula (METHOD.md §6)."""
    R_rel = np.asarray(R_a, dtype=np.float64) @ np.asarray(R_b, dtype=np.float64).T
    c = (np.clip(np.trace(R_rel), -1.0, 3.0) - 1.0) / 2.0
    return float(math.degrees(math.acos(np.clip(c, -1.0, 1.0))))


def pose_errors(T_est_cam_world: np.ndarray, T_gt_cam_world: np.ndarray) -> tuple[float, float]:
    """(translation error in metres between camera centres, rotation error in degrees)."""
    te = float(np.linalg.norm(camera_center(T_est_cam_world) - camera_center(T_gt_cam_world)))
    ae = rotation_angle_deg(np.asarray(T_est_cam_world)[:3, :3], np.asarray(T_gt_cam_world)[:3, :3])
    return te, ae


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera pose [4, 4] (OpenCV optical axes: x right, y down, z forward) looking from eye to target.

    ``up`` is the world direction that should appear towards the top of the image; for a nadir view pass the
    direction the image top should point to (e.g. north (0, 1, 0)).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)  # right = forward × up for y-down optical axes
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], axis=1)
    return invert_pose(make_pose(R_world_cam, eye))
