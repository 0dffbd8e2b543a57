"""The tracker node in the one-process stack over real DDS, with the real localizer on the tiny feature map:
a flight streamed in real time is relocalized cold once, then tracked; a 30 Hz flood while tracking still gets
exactly one validity record per image; a kidnap (the flight jumps to another place) goes LOST and re-acquires.
TF: a real /tf subscriber checks the transforms of every valid pose (map -> camera, map -> base_link; map -> odom
with odometry)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import CameraInfo, Image
from tf2_msgs.msg import TFMessage

from hi2gsloc_ros.geometry.poses import invert_pose, make_pose, pose_errors, rotation_angle_deg
from hi2gsloc_ros.nodes.common import POSE_QOS, SENSOR_QOS, VALIDITY_QOS
from hi2gsloc_ros.nodes.conversions import (
    T_base_cam_from_params,
    T_cam_world_from_pose_msg,
    T_world_frame_from_pose_msg,
    stamp_to_ns,
    validity_record_from_msg,
)
from hi2gsloc_ros.nodes.stack import Stack, StackError
from hi2gsloc_ros.nodes.tf import TF_QOS, T_parent_child_from_transform

from ..localize.tiny_scene import ALTITUDE, GSD, TRAIN_CAM, build_tiny_map, render_rgb, view_pose
from ._harness import Graph, camera_info_msg, image_msg

DOMAIN = 67
NS = 1_000_000_000
T0 = 1_700_000_000 * NS
# step_budget_ms 0: every tracked frame gets its photometric rounds whatever this machine's speed, so the
# accuracy bound below is the one test/localize/test_tracking.py measures (with the budget, a loaded machine
# leaves out second rounds: 1.13 GSD at worst once, against the 1 GSD bound)
LOCALIZER = {"sparse": {"detector": "xfeat"}, "tracking": {"verify_period_s": 1000.0, "step_budget_ms": 0.0}}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return build_tiny_map(tmp_path_factory.mktemp("tracker_node") / "map", fine_texture=True)


@pytest.fixture
def graph():
    g = Graph(DOMAIN)
    yield g
    g.close()


def _flight(n, x0=-6.0, y0=1.0, vx=2.0, yaw0=3.0, yaw_rate=5.0, rate_hz=10.0):
    """(stamp_ns, T_cam_world) of a flight at rate_hz: vx m/s east, yaw_rate deg/s."""
    return [(T0 + int(k * NS / rate_hz), view_pose(x0 + vx * k / rate_hz, y0, ALTITUDE, yaw0 + yaw_rate * k / rate_hz))
            for k in range(n)]


def _records(graph, validity):
    out = {}
    for m in graph.snapshot(validity):
        s = stamp_to_ns(m.header.stamp)
        assert s not in out, f"two validity records for image {s}"
        out[s] = validity_record_from_msg(m)
    return out


def _tf_by_stamp(graph, tf) -> dict:
    """{stamp_ns: {(parent, child): T_parent_child [4, 4]}} of the received TFMessages; one message per stamp."""
    out: dict = {}
    for m in graph.snapshot(tf):
        stamps = {stamp_to_ns(t.header.stamp) for t in m.transforms}
        assert len(stamps) == 1, "one TFMessage holds the transforms of one image"
        s = stamps.pop()
        assert s not in out, f"two TFMessages for image {s}"
        out[s] = {(t.header.frame_id, t.child_frame_id): T_parent_child_from_transform(t.transform)
                  for t in m.transforms}
    return out


def _start(graph, tiny, extra=None):
    stack = Stack(None, context=graph.ctx, params={
        "nodes": ["map_server", "tracker"],
        "/**": {"map_dir": str(tiny.map_dir), "diagnostics_period_s": 0.5, "localizer": LOCALIZER},
        **(extra or {}),
    }).start()
    img_pub = graph.publisher(Image, "/camera/image_raw", SENSOR_QOS)
    info_pub = graph.publisher(CameraInfo, "/camera/camera_info", SENSOR_QOS)
    graph.wait_matched(img_pub, 1)
    graph.wait_matched(info_pub, 1)
    return stack, img_pub, info_pub


def test_stack_refuses_tracker_with_the_cold_nodes(graph, tiny):
    with pytest.raises(StackError, match="run either tracker or sparse_localizer"):
        Stack(None, context=graph.ctx, params={"nodes": ["map_server", "tracker", "dense_refiner"],
                                              "/**": {"map_dir": str(tiny.map_dir)}})


def test_streamed_flight_is_tracked_and_a_flood_gets_one_record_per_image(graph, tiny):
    poses = graph.collect(PoseWithCovarianceStamped, "/hi2gsloc/pose", POSE_QOS)
    validity = graph.collect(DiagnosticArray, "/hi2gsloc/validity", VALIDITY_QOS)
    tf = graph.collect(TFMessage, "/tf", TF_QOS)
    stack, img_pub, info_pub = _start(graph, tiny)
    try:
        graph.wait_for(lambda: graph.probe.count_publishers("/tf") == 1, what="the tracker's /tf publisher (default)")
        flight = _flight(40, rate_hz=10.0)
        frames = [(s, T, render_rgb(tiny.cloud, TRAIN_CAM, T)) for s, T in flight]
        # the first frame alone (cold relocalization takes seconds), then the rest streamed at 10 Hz
        info_pub.publish(camera_info_msg(TRAIN_CAM, frames[0][0]))
        img_pub.publish(image_msg(frames[0][2], frames[0][0]))
        graph.wait_for(lambda: len(validity) >= 1, timeout=60, what="the cold record of the first frame")
        t_start = time.monotonic()
        for k, (s, _T, img) in enumerate(frames[1:], 1):
            while time.monotonic() < t_start + k / 10.0:
                time.sleep(0.002)
            img_pub.publish(image_msg(img, s))
        graph.wait_for(lambda: len(validity) >= len(frames), timeout=60, what="one record per streamed frame")
        recs = _records(graph, validity)
        assert set(recs) == {s for s, _, _ in frames}
        first = recs[frames[0][0]]
        assert first.status == "valid" and first.stage == "cold" and first.tracking_state == "tracking"
        tracked = [recs[s] for s, _, _ in frames[1:] if recs[s].stage == "track"]
        # How many frames are tracked depends on this machine's speed (0.1-0.5 s a frame here, CPU shared; rates are
        # measured by benchmarks/bench_tracking.py): the rest are dropped for a newer frame, each with its record.
        assert len(tracked) >= 3, {s: (r.status, r.stage, r.reason) for s, r in recs.items()}
        assert all(r.status == "valid" and r.reset_counter == 1 for r in tracked), \
            [(r.status, r.reason) for r in tracked]
        # frames not tracked were dropped (a newer frame arrived while the tracker was busy), never silently lost
        assert all(r.stage == "track" or r.reason.startswith("dropped") for s, r in recs.items() if s != frames[0][0])
        # valid poses only, and within a GSD (see test/localize/test_tracking.py)
        gt = {s: T for s, T, _ in frames}
        graph.wait_for(lambda: len(poses) >= 1 + len(tracked), timeout=10, what="the valid poses")
        got = {stamp_to_ns(p.header.stamp): T_cam_world_from_pose_msg(p.pose.pose) for p in graph.snapshot(poses)}
        assert set(got) == {s for s, r in recs.items() if r.status == "valid"}
        errs = [pose_errors(T, gt[s]) for s, T in got.items()]
        assert max(e[0] for e in errs) < 1.0 * GSD and max(e[1] for e in errs) < 0.15, errs
        # TF: for each valid pose (and no other image) map -> camera optical frame (the image's frame_id) = the
        # published pose, and map -> base_link = it composed with the default extrinsics (nadir camera)
        graph.wait_for(lambda: len(tf) >= len(got), timeout=10, what="the TF of each valid pose")
        tfs = _tf_by_stamp(graph, tf)
        assert set(tfs) == set(got)
        T_base_cam = T_base_cam_from_params([0.0, 0.0, 0.0], [math.pi, 0.0, -math.pi / 2])
        for p in graph.snapshot(poses):
            t = tfs[stamp_to_ns(p.header.stamp)]
            assert set(t) == {("map", "camera_optical"), ("map", "base_link")}
            np.testing.assert_allclose(t["map", "camera_optical"], T_world_frame_from_pose_msg(p.pose.pose),
                                       atol=1e-9)
            np.testing.assert_allclose(t["map", "base_link"] @ T_base_cam, t["map", "camera_optical"], atol=1e-9)

        # A 30 Hz flood while tracking: every image gets exactly one record, processed or dropped.
        n_before = len(validity)
        # it continues the streamed flight's motion 1.1 s after its last frame (x = -6 + 2 m/s * 5 s)
        flood = [(s + 5 * NS, T) for s, T in _flight(45, x0=4.0, yaw0=3.0 + 5.0 * 5, rate_hz=30.0)]
        imgs = [(s, render_rgb(tiny.cloud, TRAIN_CAM, T)) for s, T in flood]
        t_start = time.monotonic()
        for k, (s, img) in enumerate(imgs):
            while time.monotonic() < t_start + k / 30.0:
                time.sleep(0.001)
            img_pub.publish(image_msg(img, s))
        graph.wait_for(lambda: len(validity) >= n_before + len(imgs), timeout=60, what="one record per flood frame")
        recs = _records(graph, validity)
        flood_recs = [recs[s] for s, _ in imgs]
        assert sum(r.reason.startswith("dropped") for r in flood_recs) >= 1  # 30 Hz is faster than the tracker here
        assert sum(r.status == "valid" for r in flood_recs) >= 1
        # every processed flood frame tracked (valid); the others were dropped for a newer frame
        assert all(r.status == "valid" or r.reason.startswith("dropped") for r in flood_recs), \
            [(r.status, r.reason) for r in flood_recs]
        time.sleep(0.3)
        assert len(validity) == n_before + len(imgs)  # nothing extra arrives later
        valid_stamps = {s for s, r in _records(graph, validity).items() if r.status == "valid"}
        assert set(_tf_by_stamp(graph, tf)) == valid_stamps  # TF for valid poses only, flood included
    finally:
        stack.stop()


def test_kidnap_goes_lost_and_reacquires(graph, tiny):
    validity = graph.collect(DiagnosticArray, "/hi2gsloc/validity", VALIDITY_QOS)
    stack, img_pub, info_pub = _start(graph, tiny)
    try:
        info_pub.publish(camera_info_msg(TRAIN_CAM, T0))
        before = _flight(4, x0=-8.0, y0=-6.0)
        after = [(s + 2 * NS, view_pose(9.0 + 0.2 * k, 8.0, ALTITUDE, 0.0)) for k, (s, _) in enumerate(_flight(30))]
        sent = []
        # lock-step: each frame once the previous has its record, so every frame is processed in order
        for s, T in before + after:
            img_pub.publish(image_msg(render_rgb(tiny.cloud, TRAIN_CAM, T), s))
            sent.append(s)
            n_sent = len(sent)
            graph.wait_for(lambda n=n_sent: len(validity) >= n, timeout=60, what=f"record {n_sent}")
            if stack.nodes["tracker"].tracker.reset_counter >= 2 and s in dict(after):
                break
        recs = _records(graph, validity)
        states = [recs[s].tracking_state for s in sent]
        counters = [recs[s].reset_counter for s in sent]
        assert states[0] == "tracking" and counters[0] == 1
        # the jump: the first frames after it fail the tracking gate, the tracker goes LOST, a cold relocalization
        # re-acquires (reset_counter 2); no frame after the jump is valid at the old place
        assert "lost" in states, states
        assert counters[-1] == 2 and recs[sent[-1]].status == "valid", [(r.status, r.reason) for r in recs.values()]
        gt = dict(before + after)
        for s in sent:
            if recs[s].status == "valid":
                te, ae = pose_errors(recs[s].T_cam_world, gt[s])
                assert te < 1.0 * GSD and ae < 0.15, (s, te, ae, recs[s].reason)
        # re-acquired within 2 cold relocalizations after the jump
        colds_after = [s for s in sent if s in dict(after) and recs[s].stage == "cold"]
        assert 1 <= len(colds_after) <= 2
    finally:
        stack.stop()



def test_odometry_predicts_the_next_frame(graph, tiny):
    """With use_odometry the prediction is the last pose moved by the vehicle's odometry (nav_msgs/Odometry of
    base_link in an odometry frame; here the camera frame itself, extrinsics identity): frames 1 s apart with a
    speed change that the constant-velocity model would mispredict by metres are tracked from the odometry.
    The odometry frame is rotated and shifted against map (as an autopilot's local frame is): the tracker then
    publishes map -> odom, not map -> base_link, and it is the one that puts the odometry's base_link on the
    tracked pose."""
    from nav_msgs.msg import Odometry

    from hi2gsloc_ros.nodes.conversions import ns_to_stamp, pose_msg_from_T_world_frame

    validity = graph.collect(DiagnosticArray, "/hi2gsloc/validity", VALIDITY_QOS)
    poses = graph.collect(PoseWithCovarianceStamped, "/hi2gsloc/pose", POSE_QOS)
    tf = graph.collect(TFMessage, "/tf", TF_QOS)
    stack, img_pub, info_pub = _start(graph, tiny, {"tracker": {
        "use_odometry": True, "camera_to_base_xyz": [0.0, 0.0, 0.0], "camera_to_base_rpy": [0.0, 0.0, 0.0]}})
    yaw = math.radians(30.0)
    T_map_odom_true = make_pose(np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0],
                                          [0.0, 0.0, 1.0]]), [12.0, -3.0, 0.5])
    try:
        odo_pub = graph.publisher(Odometry, "/hi2gsloc/odometry", SENSOR_QOS)
        graph.wait_matched(odo_pub, 1)
        info_pub.publish(camera_info_msg(TRAIN_CAM, T0))
        # x: 0 m, 0.3 m (after 0.1 s), then 1 s later 4.3 m (4 m/s instead of 3 m/s), 1 s later 5.3 m (1 m/s)
        plan = [(T0, -6.0), (T0 + NS // 10, -5.7), (T0 + NS + NS // 10, -1.7), (T0 + 2 * NS + NS // 10, -0.7)]
        sent, T_odom_base = [], {}
        for s, x in plan:
            T = view_pose(x, 2.0, ALTITUDE, 4.0)
            T_odom_base[s] = invert_pose(T_map_odom_true) @ invert_pose(T)  # base_link = camera (identity)
            odo = Odometry()
            odo.header.stamp = ns_to_stamp(s)
            odo.header.frame_id = "odom"
            odo.pose.pose = pose_msg_from_T_world_frame(T_odom_base[s])
            odo_pub.publish(odo)
            time.sleep(0.05)  # the odometry is there before the image, as from a 50-100 Hz autopilot
            img_pub.publish(image_msg(render_rgb(tiny.cloud, TRAIN_CAM, T), s))
            sent.append(s)
            n_sent = len(sent)
            graph.wait_for(lambda n=n_sent: len(validity) >= n, timeout=60, what=f"record {n_sent}")
        recs = _records(graph, validity)
        assert recs[plan[0][0]].stage == "cold" and recs[plan[0][0]].status == "valid"
        for s, _ in plan[1:]:
            r = recs[s]
            assert r.stage == "track" and r.status == "valid", (r.status, r.reason)
            assert r.reason.endswith("(predicted from odometry)"), r.reason
            te, ae = pose_errors(r.T_cam_world, view_pose(dict(plan)[s], 2.0, ALTITUDE, 4.0))
            assert te < 1.0 * GSD and ae < 0.15, (te, ae)
        assert stack.nodes["tracker"].stats.counts["odometry_predictions"] == 3
        # TF: map -> odom (never map -> base_link: odom -> base_link is the odometry source's) for every frame,
        # T_map_odom · T_odom_base(t) = the published pose at t, and T_map_odom = the true offset within the
        # tracking error
        graph.wait_for(lambda: len(tf) >= len(plan) and len(poses) >= len(plan), what="the TF of each pose")
        tfs = _tf_by_stamp(graph, tf)
        assert set(tfs) == set(T_odom_base)
        for p in graph.snapshot(poses):
            s = stamp_to_ns(p.header.stamp)
            assert set(tfs[s]) == {("map", "camera_optical"), ("map", "odom")}
            T_map_odom = tfs[s]["map", "odom"]
            np.testing.assert_allclose(T_map_odom @ T_odom_base[s], T_world_frame_from_pose_msg(p.pose.pose),
                                       atol=1e-9)
            # the true offset up to the tracking error: at the vehicle within a GSD, in rotation within 0.15 deg
            te = np.linalg.norm((T_map_odom @ T_odom_base[s])[:3, 3] - (T_map_odom_true @ T_odom_base[s])[:3, 3])
            ae = rotation_angle_deg(T_map_odom[:3, :3], T_map_odom_true[:3, :3])
            assert te < 1.0 * GSD and ae < 0.15, (te, ae)
    finally:
        stack.stop()
