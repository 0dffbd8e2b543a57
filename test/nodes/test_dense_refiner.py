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

from hi2gsloc_ros.geometry.poses import invert_pose
from hi2gsloc_ros.localize.result import StageEstimate
from hi2gsloc_ros.nodes import dense_refiner as dense_mod
from hi2gsloc_ros.nodes.common import POSE_QOS, SENSOR_QOS, VALIDITY_QOS, SharedResources
from hi2gsloc_ros.nodes.conversions import (ERROR, OK, WARN, T_world_frame_from_pose_msg, covariance_with_floor,
                                            ns_to_stamp, parse_validity, pose_with_covariance_msg, sparse_status_msg,
                                            stamp_to_ns)
from hi2gsloc_ros.nodes.dense_refiner import DenseRefinerNode

from ._harness import (TINY_CAMERA, FakeLocalizer, FakeMapStore, FakeSparseOutput, Graph, camera_info_msg,
                       fake_pose, image_msg, tagged_image)

DOMAIN = 62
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


def test_valid_result_publishes_pose_and_ok_record_with_floored_covariance(graph):
    node, shared, io = _setup(graph)
    stamp = T0 + 42
    io["initial"].publish(_handoff(shared, stamp, "valid", x=33.0))
    graph.wait_for(lambda: len(io["pose"]) == 1 and len(io["validity"]) == 1, what="pose + record")
    p = io["pose"][0]
    assert stamp_to_ns(p.header.stamp) == stamp and p.header.frame_id == "map"
    np.testing.assert_allclose(T_world_frame_from_pose_msg(p.pose.pose), invert_pose(fake_pose(33.0)), atol=1e-9)
    cov = np.array(p.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(np.diag(cov)[:3], [0.04, 0.04, 0.09])
    # the result's 1e-6 rad² rotation variance is raised to the 0.1° floor
    np.testing.assert_allclose(np.diag(cov)[3:], math.radians(0.1) ** 2)
    v = parse_validity(io["validity"][0])
    assert v["stamp_ns"] == stamp and v["level"] == OK and v["status"] == "valid"
    assert v["frame_id"] == "camera_optical" and v["inliers"] == 800 and v["matches"] == 900
    assert v["confidence"] == pytest.approx(0.9) and v["timings_ms"]["dense"] == 5.0
    assert "dense_node" in v["timings_ms"]
    assert shared.localizer.recomputed == 0 and node.stats.counts["handoff_hits"] == 1


def test_unreliable_result_gets_warn_record_and_no_pose(graph):
    node, shared, io = _setup(graph)
    io["initial"].publish(_handoff(shared, T0 + 1, "unreliable"))
    graph.wait_for(lambda: len(io["validity"]) == 1, what="record")
    v = parse_validity(io["validity"][0])
    assert v["level"] == WARN and v["status"] == "unreliable" and "disagree" in v["reason"]
    time.sleep(0.3)
    assert io["pose"] == []


def test_across_processes_pairs_with_buffered_image_and_recomputes(graph):
    """No handoff (as when the sparse localizer runs in another process): the refiner pairs the initial pose
    with the buffered image of the same stamp and recomputes the features."""
    node, shared, io = _setup(graph, overrides=[Parameter("sparse_status_wait_s", value=0.2)])
    shared.localizer.no_covariance = True  # -> the documented default sigmas, never zeros
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    stamps = [T0 + k * 50_000_000 for k in range(3)]
    for s in stamps:
        io["image"].publish(image_msg(tagged_image("valid", x=5), s))
    graph.wait_for(lambda: len(node._images) == 3, what="images buffered")
    io["status"].publish(sparse_status_msg(ns_to_stamp(stamps[1]), "camera_optical", "sparse_localizer: sparse",
                                           True, "", inliers=77, matches=200))
    io["initial"].publish(pose_with_covariance_msg(fake_pose(5.0), COV, ns_to_stamp(stamps[1]), "map"))
    graph.wait_for(lambda: len(io["pose"]) == 1, what="pose")
    assert stamp_to_ns(io["pose"][0].header.stamp) == stamps[1]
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
    assert v["status"] == "failed" and "no /hi2gsloc/sparse_status record" in v["reason"]


def test_bad_buffered_image_gives_failed_record(graph):
    node, shared, io = _setup(graph)
    io["info"].publish(camera_info_msg(TINY_CAMERA.scaled(64, 48), T0))
    io["image"].publish(image_msg(tagged_image("valid"), T0 + 7))
    graph.wait_for(lambda: len(node._images) == 1, what="image buffered")
    io["initial"].publish(pose_with_covariance_msg(fake_pose(5.0), COV, ns_to_stamp(T0 + 7), "map"))
    graph.wait_for(lambda: len(io["validity"]) == 1, what="record")
    v = parse_validity(io["validity"][0])
    assert v["level"] == ERROR and "differs from camera info 64x48" in v["reason"]
    assert io["pose"] == []


def test_flood_of_initial_poses_one_record_each_newest_kept(graph):
    node, shared, io = _setup(graph)
    shared.localizer.dense_delay_s = 0.1
    n = 30
    stamps = [T0 + k * 33_333_333 for k in range(n)]
    for s in stamps:
        io["initial"].publish(_handoff(shared, s, "valid"))
        time.sleep(1 / 30)
    graph.wait_for(lambda: len(io["validity"]) >= n, timeout=15, what="one record per initial pose")
    time.sleep(0.3)
    recs = [parse_validity(m) for m in graph.snapshot(io["validity"])]
    assert sorted(r["stamp_ns"] for r in recs) == stamps
    dropped = [r for r in recs if r["reason"].startswith("dropped")]
    valid = [r for r in recs if r["status"] == "valid"]
    assert len(dropped) + len(valid) == n and len(dropped) > 0
    assert sorted(stamp_to_ns(p.header.stamp) for p in graph.snapshot(io["pose"])) == sorted(r["stamp_ns"] for r in valid)
    assert valid[-1]["stamp_ns"] == stamps[-1]
    assert len(shared.handoff) <= 4  # dropped handoff entries do not pile up


def test_publish_tf_without_tf2_msgs_is_skipped_and_said(graph):
    node, shared, io = _setup(graph, overrides=[Parameter("publish_tf", value=True)])
    if dense_mod.TFMessage is None:
        assert node._tf_pub is None  # skipped (warning logged), everything else works
    else:  # pragma: no cover - only with a full ROS install
        assert node._tf_pub is not None
    io["initial"].publish(_handoff(shared, T0 + 3, "valid"))
    graph.wait_for(lambda: len(io["pose"]) == 1, what="pose with publish_tf")
