"""TF output of the localizing nodes (tracker, dense_refiner, sparse_localizer): for every pose a node publishes as
its result, one tf2_msgs/TFMessage on /tf stamped with the image stamp, holding

- ``map`` -> camera optical frame (``tf_camera``; the frame is ``camera_frame``, by default the image's
  header.frame_id): the published pose itself;
- ``map`` -> ``base_frame`` (base_link), the camera pose composed with the camera -> base_link extrinsics
  (``camera_to_base_xyz`` / ``camera_to_base_rpy``), or, when the node is given odometry (the tracker's
  ``use_odometry``), ``map`` -> ``odom_frame`` instead, so that the tree stays a tree (REP-105: odom -> base_link
  belongs to the odometry source): T_map_odom = T_map_base(t) · inv(T_odom_base(t)) at the image stamp.

tf2_msgs has no Jazzy wheel on PyPI; ``make venv`` builds it (tools/build_tf2_msgs.sh). Without it a node with
``publish_tf`` logs one warning at configure and works on without TF.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from hi2gsloc_ros.geometry.poses import invert_pose, make_pose, quat_to_rotmat
from hi2gsloc_ros.nodes.common import Param
from hi2gsloc_ros.nodes.conversions import T_base_cam_from_params, transform_stamped

try:  # built at install time by tools/build_tf2_msgs.sh (no Jazzy wheel on PyPI); a colcon install has it
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the environment
    TFMessage = None

TF_TOPIC = "/tf"
# tf2_ros's TransformBroadcaster / TransformListener QoS for /tf: reliable, volatile, depth 100.
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
# A rotation block further than this from orthonormal (max |R^T R - I|) is not published as a transform.
_MAX_ORTHONORMAL_ERROR = 1e-6


def tf_params(publish_default: bool) -> list[Param]:
    """The TF parameters of a localizing node; ``publish_default``: the node's default of ``publish_tf``."""
    return [
        Param("publish_tf", publish_default, "publish the pose on /tf (tf2_msgs/TFMessage, stamp = image stamp): "
                                             "map -> camera optical frame (tf_camera) and map -> base_frame, or "
                                             "map -> odom_frame when odometry is used; needs the tf2_msgs package "
                                             "(make venv builds it), without it a warning is logged"),
        Param("tf_camera", True, "with publish_tf: also map -> camera optical frame. Set false when the camera "
                                 "frame is already in your TF tree (URDF / static base_link -> camera): a frame "
                                 "has one parent"),
        Param("camera_frame", "", "child frame of the camera transform; empty = the image's header.frame_id"),
        Param("base_frame", "base_link", "child frame of the map -> base transform (REP-105 base_link)"),
        Param("odom_frame", "odom", "with odometry (the tracker's use_odometry): map -> odom_frame is published "
                                    "instead of map -> base_frame, odom -> base_link being the odometry source's"),
        Param("camera_to_base_xyz", [0.0, 0.0, 0.0], "camera optical frame origin in base_link (m); for "
                                                     "map -> base_link and the tracker's odometry"),
        # Default: the nadir mount the MAVLink bridge assumes (extrinsics_preset "nadir"), the usual mapping camera.
        Param("camera_to_base_rpy", [math.pi, 0.0, -math.pi / 2],
              "camera optical -> base_link rotation as fixed-axis roll, pitch, yaw (rad); default = nadir camera with "
              "the image top forward (the bridge's nadir preset), a forward camera (REP-103) is [-pi/2, 0, -pi/2]"),
    ]


def T_parent_child_from_transform(transform: Any) -> np.ndarray:
    """geometry_msgs/Transform -> [4, 4] child -> parent (p_parent = T p_child), the inverse of what
    conversions.transform_stamped packs (the quaternion is normalized)."""
    t, q = transform.translation, transform.rotation
    return make_pose(quat_to_rotmat(np.array([q.w, q.x, q.y, q.z])), np.array([t.x, t.y, t.z]))


def _is_rigid(T: np.ndarray) -> bool:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(np.max(np.abs(R.T @ R - np.eye(3))) < _MAX_ORTHONORMAL_ERROR and np.linalg.det(R) > 0)


def tf_transforms(T_cam_world: np.ndarray, T_base_cam: np.ndarray, T_odom_cam: np.ndarray | None, *,
                  map_frame: str, camera_frame: str | None, base_frame: str, odom_frame: str,
                  use_odometry: bool) -> list[tuple[str, str, np.ndarray]]:
    """(parent, child, T_parent_child [4, 4]) of one pose; no ROS types, so the arithmetic is checked alone.

    T_cam_world [4, 4]: world (map) -> camera (COLMAP), the localizer's result; T_base_cam [4, 4]: camera optical ->
    base_link (p_base = T_base_cam p_cam); T_odom_cam [4, 4] or None: the camera's pose in the odometry frame at the
    image stamp (odometry's base_link pose composed with T_base_cam). camera_frame None: no camera transform.
    With use_odometry but no T_odom_cam only the camera transform is given (publishing map -> base_link would give
    base_link a second parent)."""
    T_map_cam = invert_pose(T_cam_world)
    out = []
    if camera_frame:
        out.append((map_frame, camera_frame, T_map_cam))
    if not use_odometry:
        out.append((map_frame, base_frame, T_map_cam @ invert_pose(T_base_cam)))
    elif T_odom_cam is not None:
        out.append((map_frame, odom_frame, T_map_cam @ invert_pose(T_odom_cam)))
    return out


class TfPublisher:
    """A localizing node's /tf output; ``configure()`` in on_configure, ``publish()`` per valid pose,
    ``release()`` with the node's other publishers. Counts on ``node.stats``: tf (messages), tf_without_odometry."""

    def __init__(self, node: Any, use_odometry: bool = False):
        self.node = node
        self.use_odometry = bool(use_odometry)
        p = node.p
        self.T_base_cam = T_base_cam_from_params(p["camera_to_base_xyz"], p["camera_to_base_rpy"])
        # Checked at construction, like the parameter ranges: the parameters are read-only.
        frames = [p["map_frame"], p["base_frame"], p["odom_frame"]] + ([p["camera_frame"]] if p["camera_frame"] else [])
        if any(not f for f in frames) or len(set(frames)) != len(frames):
            raise ValueError(f"TF frames must be non-empty and distinct: map_frame {p['map_frame']!r}, base_frame "
                             f"{p['base_frame']!r}, odom_frame {p['odom_frame']!r}, camera_frame {p['camera_frame']!r}")
        self._pub = None
        self._warned_camera_frame = False

    @property
    def enabled(self) -> bool:
        return self._pub is not None

    def configure(self) -> None:
        p, log = self.node.p, self.node.get_logger()
        if not p["publish_tf"]:
            return
        if TFMessage is None:
            log.warning("publish_tf is true but the tf2_msgs Python package is not installed (make venv builds it "
                        "with tools/build_tf2_msgs.sh; a colcon install has it): nothing is published on /tf, "
                        "poses are still published")
            return
        self._pub = self.node.create_lifecycle_publisher(TFMessage, TF_TOPIC, TF_QOS)
        child = f"odom_frame {p['odom_frame']!r}" if self.use_odometry else f"base_frame {p['base_frame']!r}"
        cam = (f" and camera frame {p['camera_frame'] or '(image frame_id)'}" if p["tf_camera"] else "")
        log.info(f"publishing TF on {TF_TOPIC}: {p['map_frame']} -> {child}{cam}")

    def release(self) -> None:
        if self._pub is not None:
            self.node.destroy_lifecycle_publisher(self._pub)
            self._pub = None

    def publish(self, T_cam_world: np.ndarray, stamp: Time, image_frame_id: str,
                T_odom_cam: np.ndarray | None = None) -> None:
        """The TF of one valid pose (T_cam_world [4, 4], world -> camera), stamped with the image ``stamp``;
        T_odom_cam [4, 4]: the camera's pose in the odometry frame at that stamp, when odometry is used."""
        pub = self._pub
        if pub is None:
            return
        p = self.node.p
        if not _is_rigid(T_cam_world) or (T_odom_cam is not None and not _is_rigid(T_odom_cam)):
            self.node.get_logger().warning("TF not published: the pose is not a finite rigid transform")
            return
        camera_frame = None
        if p["tf_camera"]:
            camera_frame = p["camera_frame"] or image_frame_id
            if not camera_frame or camera_frame in (p["map_frame"], p["base_frame"], p["odom_frame"]):
                if not self._warned_camera_frame:
                    self._warned_camera_frame = True
                    self.node.get_logger().warning(
                        f"TF map -> camera skipped: camera frame {camera_frame!r} (the image's header.frame_id, "
                        f"camera_frame is empty) is empty or one of map_frame, base_frame, odom_frame")
                camera_frame = None
        if self.use_odometry and T_odom_cam is None:
            self.node.stats.count("tf_without_odometry")
        transforms = tf_transforms(T_cam_world, self.T_base_cam, T_odom_cam, map_frame=p["map_frame"],
                                   camera_frame=camera_frame, base_frame=p["base_frame"], odom_frame=p["odom_frame"],
                                   use_odometry=self.use_odometry)
        if not transforms:
            return
        msg = TFMessage(transforms=[transform_stamped(T, stamp, parent, child) for parent, child, T in transforms])
        try:
            pub.publish(msg)
        except Exception as e:  # noqa: BLE001 - context shutting down during a late worker publish
            self.node.get_logger().debug(f"tf not published: {e}")
            return
        self.node.stats.count("tf")
