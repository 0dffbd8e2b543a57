"""Replay end to end on a small synthetic bag: report files, metrics against the known answer, both modes.

The localizer here is a scripted stand-in (``ScriptedLocalizer``): it reads the frame index from the image
pixels and answers with the ground truth moved by an exactly known error, so every number in metrics.json has a
hand-computed expected value. The through-ROS test runs it inside a real rclpy node over real DDS (``ScriptedGraph``)
so the bag -> publish -> /hi2gsloc/validity + /hi2gsloc/pose -> report path is the real one; the test with the real
Localizer and node stack on a generated scene is ``test_real_stack_matches_in_process`` below.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from hi2gsloc_ros.evaluation.replay import REPORT_FILES, ReplayConfig, ReplayError, run_replay
from hi2gsloc_ros.formats.bags import FlightFrame, write_flight_bag
from hi2gsloc_ros.formats.tum import read_tum, write_tum
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import (
    axis_angle_to_rotmat,
    invert_pose,
    look_at,
    make_pose,
    pose_errors,
)
from hi2gsloc_ros.localize.result import LocalizationResult, StageEstimate

DOMAIN_ID = 73  # this file's own DDS domain (tests of other modules use others)
CAMERA = PinholeCamera(40.0, 40.0, 16.0, 12.0, 32, 24)
STAMP0 = 1_700_000_000_000_000_000
DT = 100_000_000  # 10 Hz
GSD = 0.05
# frame index -> (status, TE m, AE deg); None errors = no pose
PLAN = [
    ("valid", 0.01, 0.1),
    ("valid", 0.02, 0.2),
    ("valid", 0.04, 0.3),
    ("unreliable", 2.0, 25.0),
    ("failed", None, None),
    ("valid", 3.0, 10.0),  # valid but wrong (> 20 GSD = 1 m)
]


def gt_T_cam_world(i: int) -> np.ndarray:
    eye = np.array([10.0 * i, 5.0, 60.0])
    return look_at(eye, eye - np.array([0.0, 0.0, 60.0]) + np.array([0.0, 0.1, 0.0]), up=(0.0, 1.0, 0.0))


def perturbed(T_cam_world: np.ndarray, te: float, ae: float) -> np.ndarray:
    C = invert_pose(T_cam_world)
    R = C[:3, :3] @ axis_angle_to_rotmat(np.array([0.0, 0.0, math.radians(ae)]))
    return invert_pose(make_pose(R, C[:3, 3] + np.array([te, 0.0, 0.0])))


def image_for(i: int) -> np.ndarray:
    img = np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8)
    img[..., 0] = 10 * i  # the frame index, for the scripted localizer
    img[..., 1] = np.arange(CAMERA.width, dtype=np.uint8)[None, :]
    return img


class ScriptedLocalizer:
    """Answers PLAN[i] for the image of frame i (index read from the red channel)."""

    def __init__(self):
        self.calls = 0

    def localize(self, image_rgb, camera, prior=None) -> LocalizationResult:
        self.calls += 1
        assert camera.width == CAMERA.width and camera.height == CAMERA.height
        i = int(image_rgb[0, 0, 0]) // 10
        status, te, ae = PLAN[i]
        T = None if te is None else perturbed(gt_T_cam_world(i), te, ae)
        reason = {"valid": "consistent", "unreliable": "dense iterates disagree by 25°",
                  "failed": "too few inliers"}[status]
        sparse = StageEstimate("sparse", T, 100, 50 + i)
        return LocalizationResult(status, reason, T, sparse=sparse, dense=[], confidence=0.5 if T is not None else 0,
                                  timings_ms={"features": 10.0 + i, "sparse": 20.0 + i, "total": 40.0 + i})


class ScriptedGraph:
    """A real rclpy node standing in for the node stack: image + camera info in, /hi2gsloc/validity and
    /hi2gsloc/pose out (the stack's topics, QoS and message layouts, via nodes.conversions)."""

    def __init__(self, cfg, context):
        from rclpy.node import Node
        from sensor_msgs.msg import CameraInfo, Image

        from hi2gsloc_ros.formats.image_codec import decode_image
        from hi2gsloc_ros.nodes import common
        from hi2gsloc_ros.nodes import conversions as cv

        self.localizer = ScriptedLocalizer()
        self.answer = True
        node = Node("scripted_graph", context=context)
        self.spin_nodes = [node]
        validity_pub = node.create_publisher(type(cv.validity_msg(cv.ns_to_stamp(0), "c", "n", "valid", "")),
                                             "/hi2gsloc/validity", common.VALIDITY_QOS)
        from geometry_msgs.msg import PoseWithCovarianceStamped

        pose_pub = node.create_publisher(PoseWithCovarianceStamped, "/hi2gsloc/pose", common.POSE_QOS)
        self.info = None

        def on_info(msg):
            self.info = msg

        def on_image(msg):
            if not self.answer:
                return
            img = decode_image(msg.encoding, msg.width, msg.height, msg.step, bytes(msg.data), msg.is_bigendian)
            cam = cv.camera_from_camera_info(self.info)
            res = self.localizer.localize(img, cam)
            # The record carries qvec/tvec whenever a pose exists: the replay scores rejected frames with it.
            arr = cv.validity_from_result(msg.header.stamp, msg.header.frame_id, "scripted", res)
            if res.status == "valid":
                pose_pub.publish(cv.pose_with_covariance_msg(res.T_cam_world, [0.01] * 36, msg.header.stamp, "map"))
            validity_pub.publish(arr)

        node.create_subscription(CameraInfo, "/camera/camera_info", on_info, common.SENSOR_QOS)
        node.create_subscription(Image, "/camera/image_raw", on_image, common.SENSOR_QOS)
        # A map server latches its description; the replay waits for it before the first image.
        from std_msgs.msg import String

        self.map_info_pub = node.create_publisher(String, "/hi2gsloc/map_info", common.LATCHED_QOS)
        self.map_info_pub.publish(String(data='{"map": "scripted"}'))

    def shutdown(self):
        for n in self.spin_nodes:
            n.destroy_node()


def write_bag(path: Path, storage="mcap", with_gt=True, n: int | None = None) -> Path:
    n = len(PLAN) if n is None else n
    frames = [FlightFrame(STAMP0 + i * DT, image_for(i), CAMERA, invert_pose(gt_T_cam_world(i)) if with_gt else None)
              for i in range(n)]
    return write_flight_bag(path, frames, storage=storage)


@pytest.fixture
def map_dir(tmp_path) -> Path:
    d = tmp_path / "map"
    d.mkdir()
    (d / "map.yaml").write_text(yaml.safe_dump({"format_version": 1, "extra": {"gsd_m": GSD}}))
    return d


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("bag") / "flight")


def expected_errors():
    return {i: (te, ae) for i, (_, te, ae) in enumerate(PLAN) if te is not None}


def cfg_for(map_dir, bag, out, **kw) -> ReplayConfig:
    return ReplayConfig(map_dir=map_dir, bag_path=bag, out_dir=out, progress=False, domain_id=DOMAIN_ID, **kw)


def check_report(out: Path, through_ros: bool) -> dict:
    for f in REPORT_FILES + ("trajectory_top.png", "trajectory_3d.png", "errors_over_time.png",
                             "error_histograms.png", "latency.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert not any(p.name.startswith(".") for p in out.parent.iterdir() if p.name.startswith(f".{out.name}"))
    m = json.loads((out / "metrics.json").read_text())
    c = m["counts"]
    assert (c["frames"], c["valid"], c["unreliable"], c["failed"], c["valid_but_wrong"]) == (6, 4, 1, 1, 1)
    fil, unf = m["filtered"], m["unfiltered"]
    assert fil["n"] == 4
    assert fil["median_te_m"] == pytest.approx(0.03, abs=1e-6)  # of 0.01, 0.02, 0.04, 3.0
    assert fil["median_ae_deg"] == pytest.approx(0.25, abs=1e-4)
    assert fil["recall"]["5m_10deg"]["count"] == 4
    assert fil["recall"]["0.05m_1deg"]["count"] == 3
    assert fil["recall_gsd"]["1gsd_0.2deg"]["count"] == 2  # 0.01/0.1, 0.02/0.2 (<= 0.05 m, <= 0.2°)
    assert unf["n"] == 5 and unf["median_te_m"] == pytest.approx(0.04, abs=1e-6)
    assert m["gsd_m"] == GSD and m["run"]["mode"] == ("ros" if through_ros else "in_process")
    for stage in ("features", "sparse", "total", "end_to_end"):
        assert m["latency_ms"][stage]["n"] == 6
    assert m["latency_ms"]["total"]["p50"] == pytest.approx(42.5)

    # poses.tum: the 4 valid poses, camera-to-map, exactly the scripted ones
    stamps, poses = read_tum(out / "poses.tum")
    assert stamps.tolist() == [STAMP0 + i * DT for i in (0, 1, 2, 5)]
    for s, T in zip(stamps, poses):
        i = (int(s) - STAMP0) // DT
        te, ae = pose_errors(invert_pose(T), gt_T_cam_world(i))
        assert te == pytest.approx(PLAN[i][1], abs=1e-6) and ae == pytest.approx(PLAN[i][2], abs=1e-4)
    rows = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert [r["status"] for r in rows] == [p[0] for p in PLAN]
    assert [r["stamp_ns"] for r in rows] == [STAMP0 + i * DT for i in range(6)]
    assert "qvec" not in rows[4] and rows[3]["reason"] == "dense iterates disagree by 25°"
    assert rows[0]["te_m"] == pytest.approx(0.01, abs=1e-6)

    # estimated_poses.mcap: a single-file rosbag2 MCAP that mcap_ros2 (Foxglove's format) reads
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    topics: dict[str, int] = {}
    with (out / "estimated_poses.mcap").open("rb") as fh:
        for _, channel, _, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if channel.topic == "/hi2gsloc/validity":
                assert msg.status[0].values[0].key == "status"
    assert topics == {"/hi2gsloc/pose": 4, "/hi2gsloc/validity": 6, "/ground_truth/pose": 6}
    md = (out / "report.md").read_text()
    assert "![trajectory_top](trajectory_top.png)" in md and "| 4 | 1 | 1 | 1 |" in md
    return m


def test_in_process_report(map_dir, bag, tmp_path):
    loc = ScriptedLocalizer()
    outcome = run_replay(cfg_for(map_dir, bag, tmp_path / "rep"), localizer=loc)
    assert loc.calls == 6
    check_report(tmp_path / "rep", through_ros=False)
    assert "valid 4, unreliable 1, failed 1" in outcome.summary()


def test_through_ros_matches_in_process(map_dir, bag, tmp_path):
    m_proc = check_report(run_replay(cfg_for(map_dir, bag, tmp_path / "a"), localizer=ScriptedLocalizer()).out_dir,
                          False)
    cfg = cfg_for(map_dir, bag, tmp_path / "b", through_ros=True, rate=0.0, result_timeout_s=20.0)
    out = run_replay(cfg, stack_factory=ScriptedGraph)
    m_ros = check_report(out.out_dir, True)
    for block in ("filtered", "unfiltered"):
        assert m_ros[block]["median_te_m"] == pytest.approx(m_proc[block]["median_te_m"], abs=1e-9)
        assert m_ros[block]["recall"] == m_proc[block]["recall"]
    assert m_ros["counts"] == m_proc["counts"]


def test_sqlite3_bag_and_tum_ground_truth(map_dir, tmp_path):
    bag = write_bag(tmp_path / "flight_db", storage="sqlite3", with_gt=False)
    tum = write_tum(tmp_path / "gt.tum", [STAMP0 + i * DT + 1000 for i in range(6)],  # 1 µs off: within tolerance
                    [invert_pose(gt_T_cam_world(i)) for i in range(6)])
    out = run_replay(cfg_for(map_dir, bag, tmp_path / "rep", gt_tum=tum), localizer=ScriptedLocalizer())
    m = check_report(out.out_dir, False)
    assert m["run"]["bag_storage"] == "sqlite3" and "TUM" in m["run"]["ground_truth"]


def test_no_ground_truth_still_writes_poses(map_dir, tmp_path):
    bag = write_bag(tmp_path / "nogt", with_gt=False)
    out = run_replay(cfg_for(map_dir, bag, tmp_path / "rep", gsd_m=0.1), localizer=ScriptedLocalizer()).out_dir
    m = json.loads((out / "metrics.json").read_text())
    assert m["filtered"] is None and m["counts"]["valid"] == 4 and m["gsd_m"] == 0.1
    assert any("no ground truth" in n for n in m["notes"])
    assert "no ground truth" in (out / "report.md").read_text()
    assert len(read_tum(out / "poses.tum")[0]) == 4


def test_gsd_from_scene_yaml(tmp_path, bag):
    scene = tmp_path / "scene"
    scene.mkdir()
    shutil.copytree(bag, scene / "flight_bag")
    (scene / "scene.yaml").write_text(yaml.safe_dump({"gsd_m": 0.2}))
    mdir = tmp_path / "m"
    mdir.mkdir()
    (mdir / "map.yaml").write_text("format_version: 1\n")
    out = run_replay(cfg_for(mdir, scene / "flight_bag", tmp_path / "rep"), localizer=ScriptedLocalizer())
    assert out.metrics["gsd_m"] == 0.2 and out.metrics["run"]["gsd_source"].endswith("scene.yaml")


def test_output_exists_refused_then_forced(map_dir, bag, tmp_path):
    out = tmp_path / "rep"
    out.mkdir()
    (out / "old.txt").write_text("x")
    with pytest.raises(ReplayError, match=r"output folder .*rep already exists \(pass --force"):
        run_replay(cfg_for(map_dir, bag, out), localizer=ScriptedLocalizer())
    run_replay(cfg_for(map_dir, bag, out, force=True), localizer=ScriptedLocalizer())
    assert not (out / "old.txt").exists() and (out / "metrics.json").is_file()


def test_missing_topic_lists_topics(map_dir, bag, tmp_path):
    with pytest.raises(ReplayError, match=r"no image topic '/cam/img'; its topics: /camera/image_raw "
                                          r"\(sensor_msgs/msg/Image\)"):
        run_replay(cfg_for(map_dir, bag, tmp_path / "rep", image_topic="/cam/img"), localizer=ScriptedLocalizer())
    with pytest.raises(ReplayError, match=r"no ground-truth topic '/gt'; its topics: .*/ground_truth/pose"):
        run_replay(cfg_for(map_dir, bag, tmp_path / "rep", gt_topic="/gt"), localizer=ScriptedLocalizer())
    assert not (tmp_path / "rep").exists()


def test_truncated_bag(map_dir, bag, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(bag, broken)
    mcap = next(broken.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    with pytest.raises(ReplayError, match=r"broken"):
        run_replay(cfg_for(map_dir, broken, tmp_path / "rep"), localizer=ScriptedLocalizer())
    assert not (tmp_path / "rep").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".rep")]  # no half-written folder left


def test_external_graph(map_dir, bag, tmp_path):
    """--external-graph: the replay starts no stack and talks to a graph already running in the domain (here a
    ScriptedGraph in its own rclpy context and executor, as another process would be)."""
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    graph = ScriptedGraph(None, ctx)
    ex = SingleThreadedExecutor(context=ctx)
    for n in graph.spin_nodes:
        ex.add_node(n)
    t = threading.Thread(target=ex.spin, daemon=True)
    t.start()
    try:
        cfg = cfg_for(map_dir, bag, tmp_path / "rep", through_ros=True, start_stack=False, rate=0.0,
                      result_timeout_s=20.0)
        check_report(run_replay(cfg).out_dir, True)
        assert graph.localizer.calls == 6
    finally:
        ex.shutdown(timeout_sec=2.0)
        graph.shutdown()
        rclpy.try_shutdown(context=ctx)
        t.join(timeout=5.0)


def test_external_graph_absent(map_dir, bag, tmp_path):
    cfg = cfg_for(map_dir, bag, tmp_path / "rep", through_ros=True, start_stack=False, discovery_timeout_s=1.0)
    with pytest.raises(ReplayError, match=r"no ROS node subscribes to /camera/image_raw and publishes "
                                          r"/hi2gsloc/validity within 1 s"):
        run_replay(cfg)
    assert not (tmp_path / "rep").exists()


def test_graph_timeout_marks_frames_failed(map_dir, bag, tmp_path):
    """A graph that never answers: every frame failed with the timeout reason, the report still complete."""

    class SilentGraph(ScriptedGraph):
        def __init__(self, cfg, context):
            super().__init__(cfg, context)
            self.answer = False

    cfg = cfg_for(map_dir, bag, tmp_path / "rep", through_ros=True, rate=0.0, result_timeout_s=0.3, max_frames=2)
    out = run_replay(cfg, stack_factory=SilentGraph)
    m = out.metrics
    assert m["counts"]["failed"] == 2 and m["counts"]["frames"] == 2
    rows = [json.loads(x) for x in (out.out_dir / "poses.jsonl").read_text().splitlines()]
    assert all("no validity record from the ROS graph within 0.3 s" in r["reason"] for r in rows)


def test_bad_config_values(map_dir, bag, tmp_path):
    with pytest.raises(ReplayError, match="--rate must be"):
        cfg_for(map_dir, bag, tmp_path / "r", rate=-1)
    with pytest.raises(ReplayError, match="either --gt-topic or --gt-tum"):
        cfg_for(map_dir, bag, tmp_path / "r", gt_topic="/a", gt_tum=tmp_path / "x.tum")
    with pytest.raises(ReplayError, match="has no map.yaml"):
        run_replay(cfg_for(tmp_path, bag, tmp_path / "r"), localizer=ScriptedLocalizer())


# ------------------------------------------------------------------------------------------------------------
# The real thing: generated scene -> built map -> replay with the real Localizer, in-process and through the real
# node stack over DDS. Tiny on purpose (160 x 120 px, 9 training views, 3 queries; the settings of
# test/nodes/test_stack_graph.py) so the module stays within its time budget on a 2-core CPU.
# ------------------------------------------------------------------------------------------------------------
REAL_LOCALIZER = {"num_dense_iterations": 2}


@pytest.fixture(scope="module")
def real_scene(tmp_path_factory):
    from hi2gsloc_ros.mapping.build_map import BuildConfig, build_map
    from hi2gsloc_ros.synthetic import SceneConfig, generate_scene

    root = tmp_path_factory.mktemp("real")
    cfg = SceneConfig(seed=3, area=60.0, altitude=40.0, width=160, height=120, num_train=9, num_query=3,
                      rate_hz=2.0, spacing=0.5, supersample=1, texture_resolution=0.25, terrain_resolution=0.5,
                      hill_amplitude=3.0, progress=False)
    info = generate_scene(cfg, root / "scene")
    build_map(BuildConfig(colmap=root / "scene/sparse/0", images=root / "scene/images", out=root / "map",
                          gaussians=root / "scene/scene.ply", fine_long_edge=160, num_landmarks=1000,
                          detector_iterations=10, eval_views=0, progress=False, detector={"crop": 96}))
    return info, root / "map", root / "scene" / "flight_bag"


def _poses_by_stamp(out: Path) -> dict[int, dict]:
    return {r["stamp_ns"]: r for r in map(json.loads, (out / "poses.jsonl").read_text().splitlines())}


def test_real_stack_matches_in_process(real_scene, tmp_path):
    from hi2gsloc_ros.formats.bags import open_bag
    from hi2gsloc_ros.geometry.poses import pose_from_qvec_tvec

    info, map_dir, bag = real_scene
    a = run_replay(cfg_for(map_dir, bag, tmp_path / "inproc", localizer_config=REAL_LOCALIZER))
    b = run_replay(cfg_for(map_dir, bag, tmp_path / "ros", localizer_config=REAL_LOCALIZER, through_ros=True,
                           rate=0.0, result_timeout_s=90.0))
    for out in (a.out_dir, b.out_dir):
        for f in REPORT_FILES:
            assert (out / f).is_file(), f
    ma, mb = a.metrics, b.metrics
    assert ma["gsd_m"] == pytest.approx(info.gsd_m) and ma["counts"]["frames"] == len(info.queries) == 3

    # metrics.json agrees with the ground truth: recompute every valid frame's error from poses.tum and the bag.
    with open_bag(bag) as fb:
        gt = {p.stamp_ns: invert_pose(p.T_world_cam) for p in fb.poses("/ground_truth/pose")}
    stamps, poses = read_tum(a.out_dir / "poses.tum")
    errs = np.array([pose_errors(invert_pose(T), gt[int(s)]) for s, T in zip(stamps, poses)]).reshape(-1, 2)
    assert len(errs) == ma["counts"]["valid"] >= 1
    # (poses.tum keeps 9 decimals: a rotation error recomputed from it agrees to ~1e-7°)
    assert ma["filtered"]["median_te_m"] == pytest.approx(float(np.median(errs[:, 0])), abs=1e-6)
    assert ma["filtered"]["median_ae_deg"] == pytest.approx(float(np.median(errs[:, 1])), abs=1e-5)
    # frame/convention errors would be tens of metres / degrees off (bound of test/nodes/test_stack_graph.py)
    assert np.all(errs[:, 0] < 10.0) and np.all(errs[:, 1] < 15.0), errs

    # Both modes: same statuses frame by frame, same poses (the localizer is deterministic: seeded RANSAC).
    ra, rb = _poses_by_stamp(a.out_dir), _poses_by_stamp(b.out_dir)
    assert ra.keys() == rb.keys()
    statuses = ([ra[s]["status"] for s in sorted(ra)], [rb[s]["status"] for s in sorted(rb)])
    diffs = [pose_errors(pose_from_qvec_tvec(np.array(ra[s]["qvec"]), np.array(ra[s]["tvec"])),
                         pose_from_qvec_tvec(np.array(rb[s]["qvec"]), np.array(rb[s]["tvec"])))
             for s in ra if ra[s]["status"] == rb[s]["status"] == "valid"]
    from hi2gsloc_ros.nodes.conversions import camera_from_camera_info

    with open_bag(bag) as fb:
        node_cam = camera_from_camera_info(fb.camera_infos()[0][1])
    # the node graph must read CameraInfo with the same pixel convention as the in-process path
    assert node_cam.cx == pytest.approx(info.pinhole.cx, abs=1e-9)
    assert node_cam.cy == pytest.approx(info.pinhole.cy, abs=1e-9)
    assert statuses[0] == statuses[1]
    status_counts = ("frames", "valid", "unreliable", "failed", "with_ground_truth")
    assert {k: ma["counts"][k] for k in status_counts} == {k: mb["counts"][k] for k in status_counts}
    # (with_pose may differ: the stack publishes no pose for an unreliable frame, see the module docstring)
    assert max(d[0] for d in diffs) < 1e-4 and max(d[1] for d in diffs) < 1e-3, diffs
    assert mb["filtered"]["median_te_m"] == pytest.approx(ma["filtered"]["median_te_m"], abs=1e-4)
