"""nodes/tf.py alone: the transforms of one pose (directions, extrinsics, map -> odom composition), the message
round trip, refusals; and the tf2_msgs package built by tools/build_tf2_msgs.sh. The nodes' /tf output over DDS is
tested in test_tracker_node.py, test_dense_refiner.py and test_sparse_localizer.py."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter

from hi2gsloc_ros.geometry.poses import camera_center, invert_pose, look_at, make_pose
from hi2gsloc_ros.nodes.common import SharedResources
from hi2gsloc_ros.nodes.conversions import T_base_cam_from_params, ns_to_stamp, transform_stamped
from hi2gsloc_ros.nodes.dense_refiner import DenseRefinerNode
from hi2gsloc_ros.nodes.tf import T_parent_child_from_transform, _is_rigid, tf_transforms

from ._harness import FakeLocalizer, FakeMapStore

ROOT = Path(__file__).resolve().parents[2]
DOMAIN = 62
FRAMES = {"map_frame": "map", "camera_frame": "cam_optical", "base_frame": "base_link", "odom_frame": "odom"}
# a nadir camera 2 m north of and 40 m above the map origin, image top = north; base_link 0.3 m behind the camera
T_CAM_WORLD = look_at([0.0, 2.0, 40.0], [0.0, 2.0, 0.0], up=[0.0, 1.0, 0.0])
NADIR_XYZ, NADIR_RPY = [0.3, 0.0, -0.1], [math.pi, 0.0, -math.pi / 2]


def test_camera_transform_is_the_camera_pose_in_map_not_its_inverse():
    (parent, child, T), _ = tf_transforms(T_CAM_WORLD, np.eye(4), None, use_odometry=False, **FRAMES)
    assert (parent, child) == ("map", "cam_optical")
    # a transform parent -> child holds the child's origin in the parent frame: the camera centre in map
    np.testing.assert_allclose(T[:3, 3], [0.0, 2.0, 40.0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], camera_center(T_CAM_WORLD), atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)  # optical z (forward) points down
    np.testing.assert_allclose(T[:3, 1], [0.0, -1.0, 0.0], atol=1e-12)  # optical y (image down) points south


def test_base_transform_applies_the_extrinsics():
    T_base_cam = T_base_cam_from_params(NADIR_XYZ, NADIR_RPY)
    _, (parent, child, T_map_base) = tf_transforms(T_CAM_WORLD, T_base_cam, None, use_odometry=False, **FRAMES)
    assert (parent, child) == ("map", "base_link")
    # nadir mount, image top forward: base_link x (forward) = north, z = up; the camera is 0.3 m ahead of and
    # 0.1 m below the base origin, so base_link's origin is 0.3 m south of and 0.1 m above the camera
    np.testing.assert_allclose(T_map_base[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(T_map_base[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(T_map_base[:3, 3], [0.0, 1.7, 40.1], atol=1e-12)


def test_with_odometry_map_to_odom_replaces_map_to_base():
    T_base_cam = T_base_cam_from_params(NADIR_XYZ, NADIR_RPY)
    yaw = math.radians(-70.0)
    T_map_odom_true = make_pose(np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0],
                                          [0, 0, 1.0]]), [5.0, -8.0, 1.5])
    T_map_base = invert_pose(T_CAM_WORLD) @ invert_pose(T_base_cam)
    T_odom_cam = invert_pose(T_map_odom_true) @ T_map_base @ T_base_cam  # what the odometry says, with extrinsics
    out = tf_transforms(T_CAM_WORLD, T_base_cam, T_odom_cam, use_odometry=True, **FRAMES)
    assert [(p, c) for p, c, _ in out] == [("map", "cam_optical"), ("map", "odom")]  # no map -> base_link
    np.testing.assert_allclose(out[1][2], T_map_odom_true, atol=1e-12)
    # no odometry at the image stamp: the camera only, never a second parent for base_link
    only = tf_transforms(T_CAM_WORLD, T_base_cam, None, use_odometry=True, **FRAMES)
    assert [(p, c) for p, c, _ in only] == [("map", "cam_optical")]
    # no camera frame: the base (or odom) transform only
    assert [c for _, c, _ in tf_transforms(T_CAM_WORLD, T_base_cam, None, use_odometry=False,
                                           **{**FRAMES, "camera_frame": None})] == ["base_link"]


def test_message_round_trip_and_refused_poses():
    T = invert_pose(T_CAM_WORLD)
    ts = transform_stamped(T, ns_to_stamp(1_700_000_000_123_456_789), "map", "cam_optical")
    np.testing.assert_allclose(T_parent_child_from_transform(ts.transform), T, atol=1e-12)
    assert _is_rigid(T_CAM_WORLD)
    bad = T_CAM_WORLD.copy()
    bad[0, 3] = np.nan
    assert not _is_rigid(bad)
    bad = T_CAM_WORLD.copy()
    bad[:3, :3] *= 1.01  # scaled: not a rotation
    assert not _is_rigid(bad)
    assert not _is_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection


def test_duplicate_frame_names_fail_the_node_construction():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    try:
        shared = SharedResources(map_store=FakeMapStore(), localizer=FakeLocalizer())
        with pytest.raises(ValueError, match="TF frames must be non-empty and distinct"):
            DenseRefinerNode(shared=shared, context=ctx, parameter_overrides=[Parameter("odom_frame", value="map")])
    finally:
        rclpy.try_shutdown(context=ctx)


def test_build_script_is_idempotent_on_the_installed_package():
    """make venv ran tools/build_tf2_msgs.sh: a second run finds the package up to date and changes nothing."""
    venv = Path(sys.prefix)
    r = subprocess.run(["bash", str(ROOT / "tools" / "build_tf2_msgs.sh"), str(venv)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "up to date" in r.stdout, r.stdout + r.stderr
