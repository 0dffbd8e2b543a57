"""dense_refiner standalone in-process; the sparse localizer and the camera are faked by real publishers (and the
in-process handoff), the MAVLink bridge by a real subscriber; the localizer is the deterministic FakeLocalizer."""

import math
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image
from tf2_msgs.msg import TFMessage

from hi2gsloc_ros.geometry.poses import invert_pose
from hi2gsloc_ros.localize.result import StageEstimate
from hi2gsloc_ros.nodes import tf as tf_mod
from hi2gsloc_ros.nodes.common import POSE_QOS, SENSOR_QOS, VALIDITY_QOS, SharedResources
from hi2gsloc_ros.nodes.conversions import (
    ERROR,
    OK,
    WARN,
    T_base_cam_from_params,
    T_world_frame_from_pose_msg,
    covariance_with_floor,
    ns_to_stamp,
    parse_validity,
    pose_with_covariance_msg,
    sparse_status_msg,
    stamp_to_ns,
)
from hi2gsloc_ros.nodes.dense_refiner import DenseRefinerNode
from hi2gsloc_ros.nodes.tf import TF_QOS, T_parent_child_from_transform

from ._harness import (
    TINY_CAMERA,
    FakeLocalizer,
    FakeMapStore,
    FakeSparseOutput,
    Graph,
    camera_info_msg,
    fake_dense_counts,
    fake_pose,
    fake_refined,
    image_msg,
    tagged_image,
)

DOMAIN = 62
# tf2_msgs/msg/TFMessage's type hash in ROS 2 Jazzy (as a full install's robot_state_publisher reports it)
UPSTREAM_TF_MESSAGE_HASH = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
T0 = 1_700_000_100_000_000_000
COV = covariance_with_floor(None, 1.0, 0.1)


@pytest.fixture
def graph():
    g = Graph(DOMAIN)
    yield g
    g.close()


def _setup(graph, overrides=()):
    shared = SharedResources(map_store=FakeMapStore(), localizer=FakeLocalizer())
    node = graph.add(DenseRefinerNode(shared=shared, context=graph.ctx, parameter_overrides=list(overrides)))
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    io = {
        "initial": graph.publisher(PoseWithCovarianceStamped, "/hi2gsloc/initial_pose", POSE_QOS),
        "image": graph.publisher(Image, "/camera/image_raw", SENSOR_QOS),
        "info": graph.publisher(CameraInfo, "/camera/camera_info", SENSOR_QOS),
        "status": graph.publisher(DiagnosticArray, "/hi2gsloc/sparse_status", POSE_QOS),
        "pose": graph.collect(PoseWithCovarianceStamped, "/hi2gsloc/pose", POSE_QOS),
        "validity": graph.collect(DiagnosticArray, "/hi2gsloc/validity", VALIDITY_QOS),
    }
    for k in ("initial", "image", "info", "status"):
        graph.wait_matched(io[k])
    graph.wait_for(lambda: all(p.get_subscription_count() >= 1 for p in node._pubs.values()), what="outputs")
    return node, shared, io


def _handoff(shared, stamp, kind, x=10.0):
    est = StageEstimate("sparse", fake_pose(x), 300, 120)
    shared.handoff.put(stamp, FakeSparseOutput(est, {"kind": {"valid": 2, "unreliable": 1}[kind], "x": x},
                                               TINY_CAMERA), "camera_optical")
    return pose_with_covariance_msg(fake_pose(x), COV, ns_to_stamp(stamp), "map")


def _assert_refined_pose(msg, stamp, T_start):
    """msg is the pose the fake dense stage returns when it starts from T_start, stamped with the image stamp."""
    assert stamp_to_ns(msg.header.stamp) == stamp and msg.header.frame_id == "map"
    np.testing.assert_allclose(T_world_frame_from_pose_msg(msg.pose.pose), invert_pose(fake_refined(T_start)),
                               atol=1e-9)


def _sentinel(graph, shared, io, stamp):
    """Send one valid initial pose (handed off) and wait for its pose. /hi2gsloc/pose has one reliable writer,
    whose samples arrive in order: once this pose is here, a pose for any earlier initial pose would be too."""
    io["initial"].publish(_handoff(shared, stamp, "valid", x=99.0))
    graph.wait_for(lambda: any(stamp_to_ns(p.header.stamp) == stamp for p in graph.snapshot(io["pose"])),
                   what="the sentinel's pose")


def test_valid_result_publishes_pose_and_ok_record_with_floored_covariance(graph):
    node, shared, io = _setup(graph)
    for k, x in enumerate((33.0, 34.0)):  # two images: each pose and record must be the one of its own image
        stamp = T0 + 42 + k
        io["initial"].publish(_handoff(shared, stamp, "valid", x=x))
        graph.wait_for(lambda k=k: len(io["pose"]) == k + 1 and len(io["validity"]) == k + 1, what="pose + record")
        p = io["pose"][k]
        _assert_refined_pose(p, stamp, fake_pose(x))  # the refined pose, not the initial one
        cov = np.array(p.pose.covariance).reshape(6, 6)
        np.testing.assert_allclose(np.diag(cov)[:3], [0.04, 0.04, 0.09])
        # the result's 1e-6 rad² rotation variance is raised to the 0.1° floor
        np.testing.assert_allclose(np.diag(cov)[3:], math.radians(0.1) ** 2)
        v = parse_validity(io["validity"][k])
        assert v["stamp_ns"] == stamp and v["level"] == OK and v["status"] == "valid"
        assert v["frame_id"] == "camera_optical" and (v["matches"], v["inliers"]) == fake_dense_counts(x)
        assert v["confidence"] == pytest.approx(0.9) and v["timings_ms"]["dense"] == 5.0
        assert "dense_node" in v["timings_ms"]
    assert shared.localizer.recomputed == 0 and node.stats.counts["handoff_hits"] == 2


def test_unreliable_result_gets_warn_record_and_no_pose(graph):
    node, shared, io = _setup(graph)
    io["initial"].publish(_handoff(shared, T0 + 1, "unreliable", x=12.0))
    graph.wait_for(lambda: len(io["validity"]) == 1, what="record")
    v = parse_validity(io["validity"][0])
    assert v["stamp_ns"] == T0 + 1 and v["level"] == WARN and v["status"] == "unreliable"
    assert v["reason"] == "dense iterates disagree by 3.1 m" and (v["matches"], v["inliers"]) == fake_dense_counts(12)
    _sentinel(graph, shared, io, T0 + 2)
    assert [stamp_to_ns(p.header.stamp) for p in graph.snapshot(io["pose"])] == [T0 + 2]


def test_across_processes_pairs_with_buffered_image_and_recomputes(graph):
    """No handoff (as when the sparse localizer runs in another process): the refiner pairs the initial pose
    with the buffered image of the same stamp and recomputes the features."""
    node, shared, io = _setup(graph, overrides=[Parameter("sparse_status_wait_s", value=0.2)])
    shared.localizer.no_covariance = True  # -> the documented default sigmas, never zeros
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    stamps = [T0 + k * 50_000_000 for k in range(3)]
    tags = [4, 5, 6]  # each buffered image is told apart by its tag (the fake's counts follow it)
    for s, x in zip(stamps, tags):
        io["image"].publish(image_msg(tagged_image("valid", x=x), s))
    graph.wait_for(lambda: len(node._images) == 3, what="images buffered")
    io["status"].publish(sparse_status_msg(ns_to_stamp(stamps[1]), "camera_optical", "sparse_localizer: sparse",
                                           True, "", inliers=77, matches=200))
    # The initial pose differs from every image's own fake pose: refinement must start from the received pose.
    T_initial = fake_pose(7.0)
    io["initial"].publish(pose_with_covariance_msg(T_initial, COV, ns_to_stamp(stamps[1]), "map"))
    graph.wait_for(lambda: len(io["pose"]) == 1 and len(io["validity"]) == 1, what="pose + record")
    _assert_refined_pose(io["pose"][0], stamps[1], T_initial)
    v = parse_validity(io["validity"][0])
    assert v["stamp_ns"] == stamps[1] and v["frame_id"] == "camera_optical" and v["status"] == "valid"
    assert (v["matches"], v["inliers"]) == fake_dense_counts(tags[1])  # refined with the image of that stamp
    assert shared.localizer.recomputed == 1
    assert shared.localizer.recomputed_counts == [(77, 200)]  # the sparse counts reach the gate
    cov = np.diag(np.array(io["pose"][0].pose.covariance).reshape(6, 6))
    np.testing.assert_allclose(cov, [0.25] * 3 + [math.radians(1.0) ** 2] * 3)
    assert len(node._images) == 1  # the paired image and the older one are gone
    # An initial pose whose image never arrived: failed record naming the pairing problem, no pose.
    io["initial"].publish(pose_with_covariance_msg(fake_pose(5.0), COV, ns_to_stamp(T0 + 999), "map"))
    graph.wait_for(lambda: len(io["validity"]) == 2, what="unpaired record")
    v = parse_validity(io["validity"][1])
    assert v["status"] == "failed" and v["stamp_ns"] == T0 + 999 and "no image with stamp" in v["reason"]
    assert v["stage"] == "pairing" and len(io["pose"]) == 1
    # An image and initial pose but no sparse_status: failed after sparse_status_wait_s, naming it.
    io["image"].publish(image_msg(tagged_image("valid", x=5), T0 + 5 * 10**9))
    graph.wait_for(lambda: len(node._images) == 2, what="image buffered")
    io["initial"].publish(pose_with_covariance_msg(fake_pose(5.0), COV, ns_to_stamp(T0 + 5 * 10**9), "map"))
    graph.wait_for(lambda: len(io["validity"]) == 3, what="no-status record")
    v = parse_validity(io["validity"][2])
    assert v["status"] == "failed" and v["stamp_ns"] == T0 + 5 * 10**9
    assert "no /hi2gsloc/sparse_status record" in v["reason"]
    _sentinel(graph, shared, io, T0 + 6 * 10**9)
    assert [stamp_to_ns(p.header.stamp) for p in graph.snapshot(io["pose"])] == [stamps[1], T0 + 6 * 10**9]


def test_bad_buffered_image_gives_failed_record(graph):
    node, shared, io = _setup(graph)
    io["info"].publish(camera_info_msg(TINY_CAMERA.scaled(64, 48), T0))
    io["image"].publish(image_msg(tagged_image("valid"), T0 + 7))
    graph.wait_for(lambda: len(node._images) == 1, what="image buffered")
    io["initial"].publish(pose_with_covariance_msg(fake_pose(5.0), COV, ns_to_stamp(T0 + 7), "map"))
    graph.wait_for(lambda: len(io["validity"]) == 1, what="record")
    v = parse_validity(io["validity"][0])
    assert v["stamp_ns"] == T0 + 7 and v["level"] == ERROR and "differs from camera info 64x48" in v["reason"]
    _sentinel(graph, shared, io, T0 + 8)
    assert [stamp_to_ns(p.header.stamp) for p in graph.snapshot(io["pose"])] == [T0 + 8]


def test_flood_of_initial_poses_one_record_each_newest_kept(graph):
    node, shared, io = _setup(graph)
    shared.localizer.dense_delay_s = 0.1
    n = 30
    stamps = [T0 + k * 33_333_333 for k in range(n)]
    tag = {s: float(k) for k, s in enumerate(stamps)}  # every initial pose its own fake pose
    for s in stamps:
        io["initial"].publish(_handoff(shared, s, "valid", x=tag[s]))
        time.sleep(1 / 30)
    graph.wait_for(lambda: len(io["validity"]) >= n, timeout=15, what="one record per initial pose")
    recs = [parse_validity(m) for m in graph.snapshot(io["validity"])]
    assert sorted(r["stamp_ns"] for r in recs) == stamps
    dropped = [r for r in recs if r["reason"].startswith("dropped")]
    valid = [r for r in recs if r["status"] == "valid"]
    assert len(dropped) + len(valid) == n and len(dropped) > 0
    # A valid result's record is published before its pose: all records are in, so wait for the poses.
    graph.wait_for(lambda: len(io["pose"]) >= len(valid), what="the poses of the valid records")
    poses = graph.snapshot(io["pose"])
    assert sorted(stamp_to_ns(p.header.stamp) for p in poses) == sorted(r["stamp_ns"] for r in valid)
    for p in poses:  # each pose is the refinement of its own initial pose, never a neighbour's
        s = stamp_to_ns(p.header.stamp)
        _assert_refined_pose(p, s, fake_pose(tag[s]))
    for r in valid:
        assert (r["matches"], r["inliers"]) == fake_dense_counts(tag[r["stamp_ns"]])
    assert valid[-1]["stamp_ns"] == stamps[-1]
    assert len(shared.handoff) <= 4  # dropped handoff entries do not pile up


def test_publish_tf_without_tf2_msgs_logs_and_works_on(graph, monkeypatch):
    """Without the tf2_msgs package (an environment that did not run tools/build_tf2_msgs.sh) the node makes no
    /tf publisher and works on; made here by hiding the installed package from nodes/tf.py."""
    monkeypatch.setattr(tf_mod, "TFMessage", None)
    node, shared, io = _setup(graph)  # publish_tf is on by default
    assert not node._tf.enabled
    io["initial"].publish(_handoff(shared, T0 + 3, "valid", x=3.0))
    graph.wait_for(lambda: len(io["pose"]) == 1, what="pose without tf2_msgs")
    _assert_refined_pose(io["pose"][0], T0 + 3, fake_pose(3.0))
    assert graph.probe.count_publishers("/tf") == 0


def test_tf_is_the_published_pose_for_valid_poses_only(graph):
    """On by default: for each valid pose one TFMessage on /tf (a real subscriber, tf2's QoS) with map -> camera
    optical frame (the image's frame_id) = the published pose, and map -> base_link = that pose composed with the
    extrinsics, stamped with the image stamp; nothing for an unreliable result. The type hash is upstream tf2_msgs'
    (so tf2 nodes of a full ROS install read it)."""
    tf = graph.collect(TFMessage, "/tf", TF_QOS)
    xyz, rpy = [0.1, -0.05, 0.2], [math.pi, 0.0, -math.pi / 2]  # a nadir camera 0.2 m above the base origin
    node, shared, io = _setup(graph, overrides=[Parameter("camera_to_base_xyz", value=xyz),
                                                Parameter("camera_to_base_rpy", value=rpy)])
    assert node._tf.enabled
    graph.wait_for(lambda: graph.probe.count_publishers("/tf") == 1, what="the /tf publisher")
    (info,) = graph.probe.get_publishers_info_by_topic("/tf")
    assert str(info.topic_type_hash) == UPSTREAM_TF_MESSAGE_HASH
    graph.wait_for(lambda: node._tf._pub.get_subscription_count() >= 1, what="/tf matched")
    io["initial"].publish(_handoff(shared, T0 + 4, "unreliable", x=4.0))
    io["initial"].publish(_handoff(shared, T0 + 5, "valid", x=5.0))
    graph.wait_for(lambda: len(tf) >= 1 and len(io["pose"]) >= 1 and len(io["validity"]) >= 2, what="TF of T0 + 5")
    _sentinel(graph, shared, io, T0 + 6)
    graph.wait_for(lambda: len(tf) >= 2, what="TF of the sentinel")
    msgs = graph.snapshot(tf)
    assert [stamp_to_ns(m.transforms[0].header.stamp) for m in msgs] == [T0 + 5, T0 + 6]  # none for T0 + 4
    m, pose = msgs[0], io["pose"][0]
    assert [(t.header.frame_id, t.child_frame_id) for t in m.transforms] == [("map", "camera_optical"),
                                                                            ("map", "base_link")]
    assert all(stamp_to_ns(t.header.stamp) == T0 + 5 for t in m.transforms)
    T_map_cam = T_parent_child_from_transform(m.transforms[0].transform)
    np.testing.assert_allclose(T_map_cam, T_world_frame_from_pose_msg(pose.pose.pose), atol=1e-9)
    np.testing.assert_allclose(T_map_cam, invert_pose(fake_refined(fake_pose(5.0))), atol=1e-9)
    # base_link: the camera sits at xyz in base_link, so base_link's origin is the camera centre minus the
    # extrinsic offset rotated into map; a nadir camera looking down means base_link's z is map up
    T_map_base = T_parent_child_from_transform(m.transforms[1].transform)
    T_base_cam = T_base_cam_from_params(xyz, rpy)
    np.testing.assert_allclose(T_map_base @ T_base_cam, T_map_cam, atol=1e-9)
    np.testing.assert_allclose(T_map_base[:3, 3], T_map_cam[:3, 3] - T_map_base[:3, :3] @ np.array(xyz), atol=1e-9)
    np.testing.assert_allclose(T_map_base[:3, 2], [0.0, 0.0, 1.0], atol=1e-9)
    assert node.stats.counts["tf"] == 2


def test_publish_tf_false_publishes_no_tf(graph):
    node, shared, io = _setup(graph, overrides=[Parameter("publish_tf", value=False)])
    assert not node._tf.enabled
    _sentinel(graph, shared, io, T0 + 7)
    assert graph.probe.count_publishers("/tf") == 0 and "tf" not in node.stats.counts
