"""The whole graph over real DDS with the real localizer: a tiny synthetic scene (generate_scene) built into a map
(build_map), its rosbag2 flight bag played by a publisher node into the running one-process stack; a subscriber
collects poses and validity records and they are checked against the bag's ground truth."""

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from hi2gsloc_ros.geometry.poses import invert_pose, pose_errors
from hi2gsloc_ros.nodes.common import LATCHED_QOS, POSE_QOS, SENSOR_QOS, VALIDITY_QOS
from hi2gsloc_ros.nodes.conversions import T_cam_world_from_pose_msg, ns_to_stamp, parse_validity, stamp_to_ns
from hi2gsloc_ros.nodes.stack import Stack, StackError

from ._harness import Graph

DOMAIN = 64
# Ground-truth tolerance for the tiny 160 x 120 scene at 40 m (built in seconds, weak detector): the localizer
# itself reaches 0.5-6 m / 0.6-8 deg there (errors along the nadir tilt/translation ambiguity, measured with
# the core Localizer directly). The nodes must add nothing, which is checked exactly against direct
# Localizer.localize() calls below; this bound catches frame/convention errors (an inverted or optical-vs-body
# pose is tens of metres / tens of degrees off).
MAX_TE_M = 10.0
MAX_AE_DEG = 15.0
# The localizer settings of this module, for the stack's parameters and the direct Localizer alike:
# - 2 dense iterations (default 3) keep the module within its time budget on a 2-core CPU;
# - the torch CPU rasterizer: with the numba backend the first localization of a process differs from later
#   ones of the same image by ~2 cm / 0.03 deg (last-bit differences of its multi-threaded kernels, amplified by
#   the dense and photometric stages; NUMBA_NUM_THREADS=1 removes it), which would make "the same pose"
#   unverifiable. The CPU backend repeats exactly and is as fast on this tiny scene.
LOCALIZER = {"dense": {"num_iterations": 2}, "render_backend": "cpu"}


@pytest.fixture(scope="module")
def scene_and_map(tmp_path_factory):
    from hi2gsloc_ros.mapping import build_map as build_mod
    from hi2gsloc_ros.synthetic import scene as scene_mod

    root = tmp_path_factory.mktemp("stack")
    cfg = scene_mod.SceneConfig(seed=3, area=60.0, altitude=40.0, width=160, height=120, num_train=9, num_query=3,
                                rate_hz=2.0, spacing=0.5, supersample=1, texture_resolution=0.25,
                                terrain_resolution=0.5, hill_amplitude=3.0, progress=False)
    info = scene_mod.generate_scene(cfg, root / "scene")
    b = build_mod.BuildConfig(colmap=root / "scene/sparse/0", images=root / "scene/images", out=root / "map",
                              gaussians=root / "scene/scene.ply", fine_long_edge=160, num_landmarks=2000,
                              detector_iterations=10, eval_views=0, progress=False, detector={"crop": 96})
    build_mod.build_map(b)
    return info, root / "map", root / "scene" / "flight_bag"


def _bag_messages(bag_dir: Path):
    """(topic, rclpy message) in log order, deserialised from the bag's own CDR bytes (exact replay)."""
    from rosbags.rosbag2 import Reader

    types = {"/camera/image_raw": Image, "/camera/camera_info": CameraInfo}
    out = []
    with Reader(bag_dir) as r:
        conns = [c for c in r.connections if c.topic in types]
        for conn, _, raw in r.messages(connections=conns):
            out.append((conn.topic, deserialize_message(bytes(raw), types[conn.topic])))
    return out


def _ground_truth(bag_dir: Path) -> dict[int, np.ndarray]:
    from hi2gsloc_ros.formats.bags import open_bag

    with open_bag(bag_dir) as bag:
        return {p.stamp_ns: invert_pose(p.T_world_cam) for p in bag.poses("/ground_truth/pose")}


@pytest.fixture
def graph():
    g = Graph(DOMAIN)
    yield g
    g.close()


def _direct(store, image_msg, cam_info):
    """The core Localizer on one image message, with this module's settings (the reference the graph must
    reproduce). It runs in a new thread, as the nodes' workers do: torch's intra-op thread count is per thread
    (the map build in the fixture raised this one's to 2, a new thread starts at OMP_NUM_THREADS), and the
    localizer's result moves by centimetres with the rounding of a different thread split."""
    from hi2gsloc_ros.formats.image_codec import decode_image
    from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
    from hi2gsloc_ros.nodes.conversions import camera_from_camera_info

    m = image_msg
    out: dict = {}

    def run():
        try:
            out["result"] = Localizer(store, LocalizerConfig.from_dict(LOCALIZER)).localize(
                decode_image(m.encoding, m.width, m.height, m.step, m.data), camera_from_camera_info(cam_info))
        except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
            out["error"] = e

    t = threading.Thread(target=run, name="direct_localizer")
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out["result"]


def _restamped_info(msg: CameraInfo, stamp_ns: int) -> CameraInfo:
    out = deserialize_message(serialize_message(msg), CameraInfo)
    out.header.stamp = ns_to_stamp(stamp_ns)
    return out


def _restamped(msg: Image, stamp_ns: int) -> Image:
    out = Image(height=msg.height, width=msg.width, encoding=msg.encoding, is_bigendian=msg.is_bigendian,
                step=msg.step, data=bytes(msg.data))
    out.header.stamp = ns_to_stamp(stamp_ns)
    out.header.frame_id = msg.header.frame_id
    return out


def test_flight_bag_through_the_stack(graph, scene_and_map):
    info, map_dir, bag_dir = scene_and_map
    msgs = _bag_messages(bag_dir)
    gt = _ground_truth(bag_dir)
    images = [m for t, m in msgs if t == "/camera/image_raw"]
    cam_info = next(m for t, m in msgs if t == "/camera/camera_info")
    assert len(images) == len(gt) >= 3

    stack = Stack(None, context=graph.ctx, params={
        "nodes": ["map_server", "sparse_localizer", "dense_refiner"],
        "/**": {"map_dir": str(map_dir), "diagnostics_period_s": 0.5, "localizer": LOCALIZER},
    })
    try:
        t0 = time.perf_counter()
        stack.start()
        startup_s = time.perf_counter() - t0
        nodes = stack.nodes
        # one MapStore, one Localizer for both localizing nodes
        assert nodes["sparse_localizer"].map_store is nodes["map_server"].store is nodes["dense_refiner"].map_store
        assert nodes["sparse_localizer"].localizer is nodes["dense_refiner"].localizer

        img_pub = graph.publisher(Image, "/camera/image_raw", SENSOR_QOS)
        info_pub = graph.publisher(CameraInfo, "/camera/camera_info", SENSOR_QOS)
        poses = graph.collect(PoseWithCovarianceStamped, "/hi2gsloc/pose", POSE_QOS)
        initial = graph.collect(PoseWithCovarianceStamped, "/hi2gsloc/initial_pose", POSE_QOS)
        validity = graph.collect(DiagnosticArray, "/hi2gsloc/validity", VALIDITY_QOS)
        diag = graph.collect(DiagnosticArray, "/diagnostics", POSE_QOS)
        map_info = graph.collect(String, "/hi2gsloc/map_info", LATCHED_QOS)
        graph.wait_matched(img_pub, 2)  # sparse_localizer + dense_refiner
        graph.wait_matched(info_pub, 2)
        graph.wait_for(lambda: len(map_info) >= 1, what="latched map_info")
        assert json.loads(map_info[0].data)["num_cells"] >= 1

        # Play the bag in lockstep (next image once the previous one has its validity record), so every image
        # is localized; the queue-drop policy is covered by the flood tests.
        t_play = time.perf_counter()
        n_img = 0
        for i, (topic, m) in enumerate(msgs):
            (img_pub if topic == "/camera/image_raw" else info_pub).publish(m)
            n_img += topic == "/camera/image_raw"
            # wait once the image and its camera info (same stamp, either order in the bag) are out
            nxt = msgs[i + 1][1] if i + 1 < len(msgs) else None
            if n_img and (nxt is None or nxt.header.stamp != m.header.stamp):
                graph.wait_for(lambda n_img=n_img: len(validity) >= n_img, timeout=60,
                               what=f"validity for image {n_img}")
        per_image_s = (time.perf_counter() - t_play) / n_img
        stamps = [stamp_to_ns(m.header.stamp) for m in images]

        # An out-of-map view (featureless grey sky): the localizer's own failure, compared below like the bag's
        # images; and a corrupt image: the node's input check.
        grey = Image(height=120, width=160, encoding="rgb8", step=480, data=bytes([128]) * (160 * 120 * 3))
        grey.header.stamp = ns_to_stamp(stamps[-1] + 10**9)
        grey.header.frame_id = "camera_optical"
        img_pub.publish(grey)
        graph.wait_for(lambda: len(validity) >= n_img + 1, timeout=30, what="record for the grey image")
        bad = Image(height=120, width=160, encoding="rgb8", step=480, data=bytes(100))
        bad.header.stamp = ns_to_stamp(stamps[-1] + 2 * 10**9)
        img_pub.publish(bad)
        graph.wait_for(lambda: len(validity) >= n_img + 2, timeout=10, what="record for the corrupt image")

        # The reference: every localizable image localized directly with the core Localizer (same map, same
        # settings, seeded RANSAC).
        compared = images + [grey]
        direct = {stamp_to_ns(m.header.stamp): _direct(nodes["map_server"].store, m, cam_info) for m in compared}
        # The scenario has both outcomes, so neither branch of the comparison below can pass vacuously.
        assert any(r.is_valid for r in direct.values()), {s: (r.status, r.reason) for s, r in direct.items()}
        assert any(not r.is_valid for r in direct.values()), {s: (r.status, r.reason) for s, r in direct.items()}

        # A sentinel: a valid image again under a later stamp. /hi2gsloc/pose has one reliable writer, whose
        # samples arrive in order (and a valid record is published before its pose): once the sentinel's pose is
        # here, every pose the graph published for the images before it is here too.
        ref_img = next(m for m in images if direct[stamp_to_ns(m.header.stamp)].is_valid)
        sentinel = stamps[-1] + 3 * 10**9
        img_pub.publish(_restamped(ref_img, sentinel))
        graph.wait_for(lambda: any(stamp_to_ns(p.header.stamp) == sentinel for p in graph.snapshot(poses)),
                       timeout=60, what="the sentinel's pose")
        direct[sentinel] = direct[stamp_to_ns(ref_img.header.stamp)]

        recs = {}
        for v in graph.snapshot(validity):
            r = parse_validity(v)
            assert r["stamp_ns"] not in recs, f"two validity records for stamp {r['stamp_ns']}"
            recs[r["stamp_ns"]] = r
        # one record per image, stamps preserved
        assert sorted(recs) == sorted(stamps + [stamp_to_ns(grey.header.stamp), stamp_to_ns(bad.header.stamp),
                                               sentinel])
        got = {}
        for p in graph.snapshot(poses):
            s = stamp_to_ns(p.header.stamp)
            assert s not in got, f"two poses for stamp {s}"
            got[s] = p
        # The nodes add nothing, in every case: a valid direct result -> the same pose on /hi2gsloc/pose; an
        # unreliable or failed one -> no pose for that stamp and a record with the same status and reason.
        for s, d in direct.items():
            assert (recs[s]["status"], recs[s]["reason"]) == (d.status, d.reason), (s, recs[s], d.reason)
            if d.is_valid:
                assert s in got, f"valid image {s} has no pose on /hi2gsloc/pose"
                te, ae = pose_errors(T_cam_world_from_pose_msg(got[s].pose.pose), d.T_cam_world)
                assert te < 1e-6 and ae < 1e-4, (s, te, ae)
            else:
                assert s not in got, f"{d.status} image {s} has a pose on /hi2gsloc/pose"
        r_bad = recs[stamp_to_ns(bad.header.stamp)]
        assert r_bad["status"] == "failed" and "data has 100 bytes" in r_bad["reason"]
        assert set(got) == {s for s, r in recs.items() if r["status"] == "valid"}  # only valid poses published

        errs = []
        for s in stamps:
            if s not in got:
                continue
            p = got[s]
            assert p.header.frame_id == "map"
            cov = np.diag(np.array(p.pose.covariance).reshape(6, 6))
            assert np.all(cov > 0)
            errs.append(pose_errors(T_cam_world_from_pose_msg(p.pose.pose), gt[s]))
        errs = np.array(errs)
        print(f"\nstack: startup {startup_s:.2f} s, {per_image_s:.2f} s/image, TE {errs[:, 0].round(3)} m, "
              f"AE {errs[:, 1].round(3)} deg, timings {recs[stamps[-1]]['timings_ms']}")
        assert np.all(errs[:, 0] < MAX_TE_M) and np.all(errs[:, 1] < MAX_AE_DEG), errs
        # the handoff carried the features: nothing was recomputed
        assert nodes["dense_refiner"].stats.counts["handoff_hits"] == len(initial)
        assert nodes["dense_refiner"].stats.counts.get("recomputed_features", 0) == 0
        # /diagnostics: every node reports, named "<node>: <check>"
        graph.wait_for(lambda: {s.name.split(":")[0] for a in graph.snapshot(diag) for s in a.status}
                       >= {"map_server", "sparse_localizer", "dense_refiner"}, what="diagnostics of all nodes")
        names = {s.name for a in graph.snapshot(diag) for s in a.status}
        assert {"map_server: map", "sparse_localizer: processing", "dense_refiner: processing"} <= names
    finally:
        stack.stop()


def test_stack_with_bad_map_fails_with_the_reason(graph, tmp_path):
    stack = Stack(None, context=graph.ctx, params={"nodes": ["map_server", "sparse_localizer", "dense_refiner"],
                                                   "/**": {"map_dir": str(tmp_path / "missing")}})
    try:
        with pytest.raises(StackError, match=r"map_server: configure failed: cannot load map .*does not exist"):
            stack.configure_and_activate()
    finally:
        stack.stop()


def test_stack_rejects_unknown_parameters_and_nodes(graph):
    with pytest.raises(StackError, match=r"sparse_localizer: unknown parameter\(s\) \['no_such_param'\]"):
        Stack(None, context=graph.ctx, params={"nodes": ["sparse_localizer"],
                                               "sparse_localizer": {"no_such_param": 1}})
    with pytest.raises(StackError, match=r"unknown nodes \['camera_driver'\]"):
        Stack(None, context=graph.ctx, params={"nodes": ["camera_driver"]})
    with pytest.raises(StackError, match=r"dense_refiner: cannot create the node.*image_buffer_size"):
        Stack(None, context=graph.ctx, params={"nodes": ["dense_refiner"],
                                               "dense_refiner": {"image_buffer_size": 0}})


def _localizer_parameters():
    """LOCALIZER as ROS parameter overrides (localizer.<section>.<field>)."""
    from rclpy.parameter import Parameter

    def flat(prefix, d):
        for k, v in d.items():
            yield from flat(f"{prefix}.{k}", v) if isinstance(v, dict) else [Parameter(f"{prefix}.{k}", value=v)]

    return list(flat("localizer", LOCALIZER))


def test_separate_nodes_without_sharing_recompute_and_agree(graph, scene_and_map):
    """sparse_localizer and dense_refiner as if in separate processes (no SharedResources: each opens the map,
    the refiner pairs the initial pose with its buffered image and recomputes the features): the same validity
    and pose as the one-process stack path (the direct Localizer call), for a failing image (grey sky: the
    sparse stage passes, the dense stage fails) and a valid one."""
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from hi2gsloc_ros.nodes.dense_refiner import DenseRefinerNode
    from hi2gsloc_ros.nodes.sparse_localizer import SparseLocalizerNode

    info, map_dir, bag_dir = scene_and_map
    msgs = _bag_messages(bag_dir)
    # the flight's second frame: the first one's dense pose is 2.1 m / 2.9° off and its photometric stage converges
    # beyond its jump limit from it, so the gate calls it unreliable (measured 2026-12-22); the second is valid
    image = [m for t, m in msgs if t == "/camera/image_raw"][1]
    cam_info = _restamped_info(next(m for t, m in msgs if t == "/camera/camera_info"), stamp_to_ns(image.header.stamp))
    grey = Image(height=120, width=160, encoding="rgb8", step=480, data=bytes([128]) * (160 * 120 * 3))
    grey.header.stamp = ns_to_stamp(stamp_to_ns(image.header.stamp) - 10**9)
    grey.header.frame_id = image.header.frame_id
    ov = [Parameter("map_dir", value=str(map_dir)), *_localizer_parameters()]
    sparse = graph.add(SparseLocalizerNode(context=graph.ctx, parameter_overrides=ov))
    dense = graph.add(DenseRefinerNode(context=graph.ctx, parameter_overrides=ov))
    for n in (sparse, dense):
        assert n.trigger_configure() == TransitionCallbackReturn.SUCCESS, n.error
        assert n.trigger_activate() == TransitionCallbackReturn.SUCCESS
    assert sparse.map_store is not dense.map_store  # standalone: each has its own
    img_pub = graph.publisher(Image, "/camera/image_raw", SENSOR_QOS)
    info_pub = graph.publisher(CameraInfo, "/camera/camera_info", SENSOR_QOS)
    poses = graph.collect(PoseWithCovarianceStamped, "/hi2gsloc/pose", POSE_QOS)
    validity = graph.collect(DiagnosticArray, "/hi2gsloc/validity", VALIDITY_QOS)
    graph.wait_matched(img_pub, 2)
    graph.wait_matched(info_pub, 2)
    graph.wait_for(lambda: sparse._pubs["initial_pose"].get_subscription_count() >= 1, what="initial_pose link")
    grey_info = _restamped_info(cam_info, stamp_to_ns(grey.header.stamp))
    direct = {}
    for k, (img, inf) in enumerate(((grey, grey_info), (image, cam_info))):
        info_pub.publish(inf)
        time.sleep(0.1)
        img_pub.publish(img)
        graph.wait_for(lambda k=k: len(validity) >= k + 1, timeout=60, what=f"validity of image {k}")
        direct[stamp_to_ns(img.header.stamp)] = _direct(sparse.map_store, img, inf)
    d_grey, d_img = direct[stamp_to_ns(grey.header.stamp)], direct[stamp_to_ns(image.header.stamp)]
    # the scenario has both outcomes, through the recomputing path (the grey image passes the sparse stage)
    assert d_img.is_valid and not d_grey.is_valid, (d_img.reason, d_grey.reason)
    assert d_grey.sparse is not None and d_grey.sparse.T_cam_world is not None, d_grey.reason
    # valid image: its record is published before its pose; /hi2gsloc/pose has one writer, in order, so once
    # this pose is here a pose for the grey image would be too
    graph.wait_for(lambda: len(poses) >= 1, what="pose")
    recs = {r["stamp_ns"]: r for r in (parse_validity(v) for v in graph.snapshot(validity))}
    assert sorted(recs) == sorted(direct) and len(validity) == 2
    for s, d in direct.items():
        assert (recs[s]["status"], recs[s]["reason"]) == (d.status, d.reason), (recs[s], d.reason)
    assert [stamp_to_ns(p.header.stamp) for p in graph.snapshot(poses)] == [stamp_to_ns(image.header.stamp)]
    # the initial pose crossed a message (float64 quaternion): agreement to well below the localizer's accuracy
    te, ae = pose_errors(T_cam_world_from_pose_msg(poses[0].pose.pose), d_img.T_cam_world)
    assert te < 1e-3 and ae < 1e-2, (te, ae)
    assert dense.stats.counts["recomputed_features"] == 2 and dense.stats.counts.get("handoff_hits", 0) == 0


def test_full_stack_includes_the_mavlink_bridge(graph, scene_and_map):
    """All four nodes in one process: the MAVLink bridge (its own module) runs in the stack and talks to a
    pymavlink endpoint on the loopback."""
    from hi2gsloc_ros.nodes.stack import _bridge_class

    # the bridge is part of the package (pymavlink is in requirements-dev.txt): the stack must find it
    assert _bridge_class() is not None, "the stack does not find the MAVLink bridge node class"
    import socket

    from pymavlink import mavutil

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    _, map_dir, _ = scene_and_map
    threads_before = {t.ident for t in threading.enumerate()}
    stack = Stack(str(Path(__file__).resolve().parents[2] / "config" / "hi2gsloc.yaml"), context=graph.ctx,
                  params={"/**": {"map_dir": str(map_dir)},
                          "mavlink_bridge": {"connection": f"udpout:127.0.0.1:{port}"}})
    try:
        assert list(stack.nodes) == ["map_server", "tracker", "mavlink_bridge"]  # the shipped config's graph
        stack.start()
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None and hb.get_srcComponent() == 197
        assert stack.nodes["mavlink_bridge"]._state_machine.current_state[1] == "active"
    finally:
        stack.stop()
        gcs.close()
    time.sleep(0.5)
    left = [t.name for t in threading.enumerate() if t.ident not in threads_before and t.is_alive()]
    assert left == [], f"threads left running after Stack.stop(): {left}"
