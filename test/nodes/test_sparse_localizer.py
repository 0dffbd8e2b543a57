"""sparse_localizer standalone in-process, its neighbours (camera driver, dense refiner, diagnostics viewer) faked
by real publishers/subscribers over DDS; the localizer itself is a deterministic core double (FakeLocalizer)
so these tests check the node's plumbing: validation, pairing, queue policy, stamps, records."""

import math
import resource
import time
import tracemalloc

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, NavSatFix
from tf2_msgs.msg import TFMessage

from hi2gsloc_ros.geometry.poses import invert_pose, look_at
from hi2gsloc_ros.nodes.common import POSE_QOS, SENSOR_QOS, VALIDITY_QOS, SharedResources
from hi2gsloc_ros.nodes.conversions import (
    ERROR,
    OK,
    WARN,
    T_world_frame_from_pose_msg,
    ns_to_stamp,
    parse_validity,
    stamp_to_ns,
)
from hi2gsloc_ros.nodes.sparse_localizer import SparseLocalizerNode
from hi2gsloc_ros.nodes.tf import TF_QOS, T_parent_child_from_transform

from ._harness import (
    TINY_CAMERA,
    FakeLocalizer,
    FakeMapStore,
    Graph,
    camera_info_msg,
    fake_pose,
    fake_sparse_counts,
    image_msg,
    tagged_image,
)

DOMAIN = 61
T0 = 1_700_000_000_000_000_000


@pytest.fixture
def graph():
    g = Graph(DOMAIN)
    yield g
    g.close()


def _setup(graph, delay_s=0.0, overrides=()):
    shared = SharedResources(map_store=FakeMapStore(), localizer=FakeLocalizer(delay_s))
    node = graph.add(SparseLocalizerNode(shared=shared, context=graph.ctx, parameter_overrides=list(overrides)))
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    io = {
        "image": graph.publisher(Image, "/camera/image_raw", SENSOR_QOS),
        "info": graph.publisher(CameraInfo, "/camera/camera_info", SENSOR_QOS),
        "initial": graph.collect(PoseWithCovarianceStamped, "/hi2gsloc/initial_pose", POSE_QOS),
        "sparse": graph.collect(DiagnosticArray, "/hi2gsloc/sparse_status", POSE_QOS),
        "validity": graph.collect(DiagnosticArray, "/hi2gsloc/validity", VALIDITY_QOS),
        "diag": graph.collect(DiagnosticArray, "/diagnostics", POSE_QOS),
    }
    graph.wait_matched(io["image"])
    graph.wait_matched(io["info"])
    graph.wait_for(lambda: node.count_publishers("/hi2gsloc/validity") >= 1 and
                   io_matched(node), what="outputs matched")
    return node, shared, io


def io_matched(node):
    return all(p.get_subscription_count() >= 1 for p in node._pubs.values())


def _diag_status(graph, diag, check="processing"):
    for arr in reversed(graph.snapshot(diag)):
        for st in arr.status:
            if st.name == f"sparse_localizer: {check}":
                return st
    return None


def _assert_initial_pose(msg, stamp, x):
    """msg is the fake's sparse pose for the image tagged x, stamped with the image stamp, in the map frame."""
    assert stamp_to_ns(msg.header.stamp) == stamp and msg.header.frame_id == "map"
    # camera optical pose in map = inv(T_cam_world)
    np.testing.assert_allclose(T_world_frame_from_pose_msg(msg.pose.pose), invert_pose(fake_pose(x)), atol=1e-9)


def test_good_image_gives_initial_pose_with_image_stamp(graph):
    node, shared, io = _setup(graph)
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    time.sleep(0.1)
    for k, x in enumerate((17, 18)):  # two images: each output must be the one of its own image
        stamp = T0 + 123_456_789 + k
        io["image"].publish(image_msg(tagged_image("valid", x=x), stamp))
        graph.wait_for(lambda k=k: len(io["initial"]) == k + 1 and len(io["sparse"]) == k + 1, what="initial pose")
        m = io["initial"][k]
        _assert_initial_pose(m, stamp, x)
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert np.allclose(np.diag(cov)[:3], 1.0) and np.allclose(np.diag(cov)[3:], math.radians(2.0) ** 2)
        st = io["sparse"][k].status[0]
        assert st.level == OK and stamp_to_ns(io["sparse"][k].header.stamp) == stamp
        assert io["sparse"][k].header.frame_id == "camera_optical"
        vals = {kv.key: kv.value for kv in st.values}
        assert (int(vals["matches"]), int(vals["inliers"])) == fake_sparse_counts(x)
        # in-process: the SparseOutput is left for the dense refiner under the image stamp
        hand = shared.handoff.take(stamp)
        assert hand is not None and hand[1] == "camera_optical"
        assert hand[0].features["x"] == x
    # Valid sparse poses get their validity record from the dense refiner, none from here: a failing image's
    # record comes from the same writer, in order, so once it is here an earlier record would be too.
    io["image"].publish(image_msg(tagged_image("sparse_fail"), T0 + 2 * 10**9))
    graph.wait_for(lambda: len(io["validity"]) >= 1, what="the failing image's record")
    assert [parse_validity(v)["stamp_ns"] for v in graph.snapshot(io["validity"])] == [T0 + 2 * 10**9]


def test_sparse_failure_gives_failed_validity_and_no_pose(graph):
    node, _, io = _setup(graph)
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    time.sleep(0.1)
    io["image"].publish(image_msg(tagged_image("sparse_fail"), T0 + 5))
    graph.wait_for(lambda: len(io["validity"]) == 1 and len(io["sparse"]) == 1, what="records")
    v = parse_validity(io["validity"][0])
    assert v["stamp_ns"] == T0 + 5 and v["status"] == "failed" and v["level"] == ERROR
    assert "too few inliers" in v["reason"] and v["inliers"] == 2 and v["matches"] == 7 and v["stage"] == "sparse"
    assert io["sparse"][0].status[0].level == ERROR
    # No initial pose for it: /hi2gsloc/initial_pose has one reliable writer, in order, so once a later good
    # image's pose is here a pose for the failed image would be too.
    io["image"].publish(image_msg(tagged_image("valid", x=6), T0 + 6))
    graph.wait_for(lambda: len(io["initial"]) >= 1, what="the later image's pose")
    assert len(io["initial"]) == 1
    _assert_initial_pose(io["initial"][0], T0 + 6, 6)


def test_tf_is_off_by_default(graph):
    """In the cold graph the dense refiner publishes the gated pose's TF: the sparse localizer does not."""
    node, _, io = _setup(graph)
    assert not node._tf.enabled and graph.probe.count_publishers("/tf") == 0


def test_with_publish_tf_the_sparse_pose_is_on_tf(graph):
    """With publish_tf one TFMessage per sparse pose on /tf (a real subscriber): map -> camera (camera_frame) = the
    published initial pose and map -> base_link, stamped with the image stamp; none for a failed sparse stage."""
    tf = graph.collect(TFMessage, "/tf", TF_QOS)
    node, _, io = _setup(graph, overrides=[Parameter("publish_tf", value=True),
                                           Parameter("camera_frame", value="downward_camera_optical")])
    assert node._tf.enabled
    graph.wait_for(lambda: node._tf._pub.get_subscription_count() >= 1, what="/tf matched")
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    time.sleep(0.1)
    io["image"].publish(image_msg(tagged_image("sparse_fail"), T0 + 8))
    graph.wait_for(lambda: len(io["validity"]) >= 1, what="the failed record")
    io["image"].publish(image_msg(tagged_image("valid", x=9), T0 + 9))
    graph.wait_for(lambda: len(tf) >= 1 and len(io["initial"]) >= 1, what="TF of the sparse pose")
    time.sleep(0.2)
    (m,) = graph.snapshot(tf)  # none for T0 + 8
    assert [(t.header.frame_id, t.child_frame_id) for t in m.transforms] == [("map", "downward_camera_optical"),
                                                                            ("map", "base_link")]
    assert all(stamp_to_ns(t.header.stamp) == T0 + 9 for t in m.transforms)
    T_map_cam = T_parent_child_from_transform(m.transforms[0].transform)
    np.testing.assert_allclose(T_map_cam, T_world_frame_from_pose_msg(io["initial"][0].pose.pose), atol=1e-9)
    np.testing.assert_allclose(T_map_cam, invert_pose(fake_pose(9)), atol=1e-9)
    np.testing.assert_allclose(T_parent_child_from_transform(m.transforms[1].transform) @ node._tf.T_base_cam,
                               T_map_cam, atol=1e-9)


def _bad_image(kind):
    m = image_msg(tagged_image("valid"), 0)
    if kind == "encoding":
        m.encoding = "32FC1"
    elif kind == "unsupported":
        m.encoding = "yuv422"
    elif kind == "step":
        m.step = 10  # less than one row
    elif kind == "data":
        m.data = bytes(m.data)[:-7]
    elif kind == "height":
        m.height = 30  # inconsistent with the payload
    return m


BAD = [
    ("encoding", None, r"unsupported image encoding '32FC1'"),
    ("unsupported", None, r"unsupported image encoding 'yuv422'"),
    ("step", None, r"step 10 is smaller than one row"),
    ("data", None, r"data has 2297 bytes but step \* height"),
    ("height", None, r"data has 2304 bytes but step \* height = 96 \* 30"),
    ("ok", "nan_focal", r"invalid camera info: camera info focal length is not finite"),
    ("ok", "zero_focal", r"invalid camera info: camera info is uncalibrated"),
    ("ok", "neg_focal", r"invalid camera info: camera info focal length must be positive"),
    ("ok", "size", r"image size 32x24 differs from camera info 64x48"),
]


def test_bad_messages_give_reasoned_failed_records_and_diagnostics(graph):
    """Every kind of bad input in one node instance: each gets a failed validity record naming the problem
    and an ERROR on /diagnostics; the node keeps working afterwards."""
    import re

    node, _, io = _setup(graph)
    # No camera info yet: the first image is refused for that.
    io["image"].publish(image_msg(tagged_image("valid"), T0))
    graph.wait_for(lambda: len(io["validity"]) == 1, what="missing camera info record")
    v = parse_validity(io["validity"][0])
    assert v["status"] == "failed" and v["reason"] == "no camera info received on /camera/camera_info"
    assert v["stage"] == "input"
    graph.wait_for(lambda: (s := _diag_status(graph, io["diag"])) is not None and s.level == ERROR
                   and "no camera info" in s.message, timeout=5, what="diagnostic ERROR for missing camera info")

    for i, (img_kind, info_kind, match) in enumerate(BAD, start=1):
        cam_info = camera_info_msg(TINY_CAMERA, T0 + i * 1000)
        if info_kind == "nan_focal":
            cam_info.k[0] = float("nan")
        elif info_kind == "zero_focal":
            cam_info.k[0] = cam_info.k[4] = 0.0
        elif info_kind == "neg_focal":
            cam_info.k[4] = -3.0
        elif info_kind == "size":
            cam_info.width, cam_info.height = 64, 48
        io["info"].publish(cam_info)
        time.sleep(0.05)
        m = _bad_image(img_kind)
        m.header.stamp = ns_to_stamp(T0 + i * 1000)
        n = len(io["validity"])
        io["image"].publish(m)
        graph.wait_for(lambda n=n: len(io["validity"]) == n + 1, what=f"record for {img_kind}/{info_kind}")
        v = parse_validity(io["validity"][-1])
        assert v["stamp_ns"] == T0 + i * 1000, (img_kind, info_kind)
        assert v["status"] == "failed" and v["level"] == ERROR
        assert re.search(match, v["reason"]), (v["reason"], match)
    graph.wait_for(lambda: (s := _diag_status(graph, io["diag"])) is not None and s.level == ERROR
                   and "differs from camera info" in s.message, timeout=5, what="last diagnostic reason")
    st = _diag_status(graph, io["diag"])
    vals = {kv.key: kv.value for kv in st.values}
    assert int(vals["rejected_images"]) == len(BAD) + 1

    # Still alive: a good calibration and image localize; its pose is the only one (the initial_pose topic has
    # one reliable writer, in order: a pose for any bad image would have come before it).
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0 + 10**9))
    time.sleep(0.05)
    io["image"].publish(image_msg(tagged_image("valid", x=21), T0 + 10**9))
    graph.wait_for(lambda: len(io["initial"]) >= 1, what="pose after bad inputs")
    assert len(io["initial"]) == 1
    _assert_initial_pose(io["initial"][0], T0 + 10**9, 21)


def test_camera_info_once_is_reused_and_changed_info_pairs_by_stamp(graph):
    node, _, io = _setup(graph)
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))  # once, long before the images
    time.sleep(0.1)
    for k in range(3):
        io["image"].publish(image_msg(tagged_image("valid", x=k), T0 + (k + 1) * 10**9))
        graph.wait_for(lambda k=k: len(io["initial"]) == k + 1, what=f"pose {k}")
        _assert_initial_pose(io["initial"][k], T0 + (k + 1) * 10**9, k)
    # A changed calibration (different size) at a later stamp: images stamped after it pair with it.
    big = camera_info_msg(TINY_CAMERA.scaled(64, 48), T0 + 10 * 10**9)
    io["info"].publish(big)
    time.sleep(0.1)
    io["image"].publish(image_msg(tagged_image("valid"), T0 + 11 * 10**9))
    graph.wait_for(lambda: len(io["validity"]) == 1, what="size mismatch with the new calibration")
    assert "differs from camera info 64x48" in parse_validity(io["validity"][0])["reason"]
    # An image stamped before the change still pairs with the old calibration (sample and hold).
    io["image"].publish(image_msg(tagged_image("valid", x=9), T0 + 5 * 10**9))
    graph.wait_for(lambda: len(io["initial"]) == 4, what="pose for the older image")
    _assert_initial_pose(io["initial"][3], T0 + 5 * 10**9, 9)


def test_flood_at_30hz_keeps_newest_drops_stale_and_memory_is_bounded(graph):
    """A slow localizer (0.15 s per image) under a 30 Hz camera: the node never queues more than one image,
    every image gets exactly one outcome (initial pose or a 'dropped' record), memory stays bounded."""
    node, shared, io = _setup(graph, delay_s=0.15)
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    time.sleep(0.1)
    n_images = 60
    msgs = [image_msg(tagged_image("valid", x=k % 200), T0 + k * 33_333_333) for k in range(n_images)]
    tracemalloc.start()
    try:
        base = None
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t_start = time.monotonic()
        for k, m in enumerate(msgs):
            io["image"].publish(m)
            if k == 10:
                base = tracemalloc.get_traced_memory()[0]
            time.sleep(max(0.0, t_start + (k + 1) / 30.0 - time.monotonic()))
        # The camera topic is best effort (sensor data QoS, reader history depth 5), so DDS drops images that
        # arrive while the executor has not taken the previous ones: measured 0-20 of these 60 back-to-back images
        # on this 2-core machine (more on an idle machine than a loaded one; not fully explained yet). The
        # contract is one outcome per *received* image, which is what this test checks.
        t_flood = time.monotonic() - t_start  # ~2 s; longer when the machine is loaded
        time.sleep(0.5)
        graph.wait_for(lambda: len(io["initial"]) + len(io["validity"]) >= node.stats.counts["images"], timeout=15,
                       what="one outcome per received image")
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    time.sleep(0.3)
    poses = graph.snapshot(io["initial"])
    records = [parse_validity(m) for m in graph.snapshot(io["validity"])]
    stamps = sorted([stamp_to_ns(p.header.stamp) for p in poses] + [r["stamp_ns"] for r in records])
    received = node.stats.counts["images"]
    assert received >= n_images // 2, f"only {received} of {n_images} images reached the node"
    sent = {T0 + k * 33_333_333 for k in range(n_images)}
    assert len(stamps) == len(set(stamps)) == received and set(stamps) <= sent  # exactly one outcome per image
    # validity level follows the status (failed = ERROR); the diagnostics level for a drop is WARN
    assert all(r["reason"].startswith("dropped") and r["level"] == ERROR for r in records), records[:3]
    assert _diag_status(graph, io["diag"]).level in (OK, WARN)
    # The worker takes 0.15 s per image, so it can process at most one image per 0.15 s of flood (plus the one in
    # hand and the newest at the end); a fixed bound of 20 failed once when a loaded machine stretched the 2 s
    # flood (21 poses).
    max_poses = int((t_flood + 0.5) / 0.15) + 2
    assert len(records) >= received // 2 and 5 <= len(poses) <= max_poses, (len(poses), max_poses, t_flood)
    # the newest image is always processed: the last one sent must have a pose
    assert stamp_to_ns(poses[-1].header.stamp) == T0 + (n_images - 1) * 33_333_333
    for p in poses:  # each pose is the one of its own image (image k is tagged k), never a neighbour's
        s = stamp_to_ns(p.header.stamp)
        _assert_initial_pose(p, s, (s - T0) // 33_333_333)
    assert node.stats.counts["dropped_stale"] == len(records)
    # Memory: the traced growth after warm-up stays far below what queuing 50 images (~115 kB each as decoded
    # arrays + messages) would cost; RSS does not grow by more than a few MB.
    assert current - base < 2_000_000, (current, base, peak)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert rss1 - rss0 < 50_000  # kB
    # handoff is bounded too
    assert len(shared.handoff) <= 4


def test_navsatfix_prior_is_converted_with_the_map_geo_origin(graph):
    node, shared, io = _setup(graph, overrides=[Parameter("prior_radius_m", value=20.0)])
    fix_pub = graph.publisher(NavSatFix, "/hi2gsloc/prior_fix", SENSOR_QOS)
    graph.wait_matched(fix_pub)
    fix = NavSatFix()
    fix.header.stamp = ns_to_stamp(T0)
    fix.latitude, fix.longitude, fix.altitude = 47.0 + 100.0 / 111_195.0, 8.0, 410.0  # ~100 m north, 10 m up
    fix.position_covariance = [100.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0, 0.0, 400.0]  # sigma 10 m -> radius 30 m > 20
    fix.position_covariance_type = NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN
    fix_pub.publish(fix)
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    graph.wait_for(lambda: node.stats.counts["priors"] == 1, what="prior received")
    io["image"].publish(image_msg(tagged_image("valid"), T0 + 10**8))
    graph.wait_for(lambda: len(io["initial"]) == 1, what="pose")
    prior = shared.localizer.priors[-1]
    assert prior is not None
    pos = np.asarray(prior.position)
    assert abs(pos[0]) < 0.5 and abs(pos[1] - 100.0) < 1.0 and abs(pos[2] - 10.0) < 0.5
    assert prior.radius_m == pytest.approx(30.0)
    # an image far from the prior's stamp does not use it
    io["image"].publish(image_msg(tagged_image("valid"), T0 + 60 * 10**9))
    graph.wait_for(lambda: len(io["initial"]) == 2, what="pose 2")
    assert shared.localizer.priors[-1] is None


def test_pose_prior_with_known_yaw_is_a_full_pose_prior(graph):
    """/hi2gsloc/prior with a yaw standard deviation <= 20 deg gives the localizer a full-pose prior (its heading
    replaces the heading search of canonical-heading maps); without a usable yaw variance it is a position."""
    from hi2gsloc_ros.geometry.poses import pose_errors
    from hi2gsloc_ros.nodes.conversions import pose_msg_from_T_world_frame

    node, shared, io = _setup(graph)
    pub = graph.publisher(PoseWithCovarianceStamped, "/hi2gsloc/prior", POSE_QOS)
    graph.wait_matched(pub)
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0))
    # a nadir camera 100 m up, image top towards the east
    T_cw = look_at(np.array([30.0, -20.0, 100.0]), np.array([30.0, -20.0, 0.0]), up=np.array([1.0, 0.0, 0.0]))
    cases = [((np.radians(10.0)) ** 2, True), (0.0, False), (np.radians(40.0) ** 2, False)]
    for k, (yaw_var, full) in enumerate(cases):
        msg = PoseWithCovarianceStamped()
        msg.header.stamp = ns_to_stamp(T0 + k * 10**9)
        msg.header.frame_id = "map"
        msg.pose.pose = pose_msg_from_T_world_frame(invert_pose(T_cw))
        cov = np.diag([4.0, 4.0, 4.0, 0.01, 0.01, yaw_var])
        msg.pose.covariance = [float(v) for v in cov.ravel()]
        pub.publish(msg)
        graph.wait_for(lambda k=k: node.stats.counts["priors"] == k + 1, what=f"prior {k}")
        io["image"].publish(image_msg(tagged_image("valid"), T0 + k * 10**9 + 10**7))
        graph.wait_for(lambda k=k: len(io["initial"]) == k + 1, what=f"pose {k}")
        prior = shared.localizer.priors[-1]
        np.testing.assert_allclose(prior.center(), [30.0, -20.0, 100.0], atol=1e-6)
        if full:
            assert prior.T_cam_world is not None
            te, ae = pose_errors(prior.T_cam_world, T_cw)
            assert te < 1e-6 and ae < 1e-6
        else:
            assert prior.T_cam_world is None, yaw_var


def test_image_before_its_camera_info_waits_for_it(graph):
    """Drivers (and bags) publish image and camera info in either order: an image waits up to
    camera_info_wait_s for its info; one that never gets any fails with the reason after the wait."""
    node, _, io = _setup(graph, overrides=[Parameter("camera_info_wait_s", value=0.3)])
    io["image"].publish(image_msg(tagged_image("valid", x=3), T0 + 10))
    time.sleep(0.1)
    assert io["validity"] == [] and io["initial"] == []  # waiting, not failed
    io["info"].publish(camera_info_msg(TINY_CAMERA, T0 + 10))
    graph.wait_for(lambda: len(io["initial"]) == 1, what="pose once the camera info came")
    assert stamp_to_ns(io["initial"][0].header.stamp) == T0 + 10 and io["validity"] == []
    # A changed calibration (other size): an image stamped later with no info within slop waits, then fails
    io["info"].publish(camera_info_msg(TINY_CAMERA.scaled(64, 48), T0 + 10**9))
    time.sleep(0.1)
    t = time.monotonic()
    io["image"].publish(image_msg(tagged_image("valid"), T0 + 10**8))  # before the new info: pairs with old
    graph.wait_for(lambda: len(io["initial"]) == 2, what="pose paired with the earlier calibration")
    assert time.monotonic() - t < 0.3
