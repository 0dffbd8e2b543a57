"""Replay a recorded flight (rosbag2, MCAP or sqlite3) through the localizer and write a report folder.

Size: the two replay modes (in-process and through the ROS graph) share their bag reading, stamping and
report code, and must give the same numbers; splitting them would duplicate that.

Two modes give the same numbers (within noise), which a test checks:
- in-process: every image goes straight into ``localize.pipeline.Localizer.localize`` as fast as the machine allows;
- through ROS (``through_ros=True``): the bag's images and camera infos are published into a live ROS 2 graph
  (the node stack started in this process, or an already running graph) with ``/clock`` for sim time, and the
  replay collects ``/hi2gsloc/validity`` (one record per image) and ``/hi2gsloc/pose`` (valid poses).

Through ROS, the replay runs lock-step by default: it publishes one image, then waits for that image's validity
record (or ``result_timeout_s``; a frame without one is reported failed with that reason) before the next. A real
camera does not wait, but a 2-core CPU needs seconds per query, so publishing at the bag's rate would drop almost
every frame in the nodes' newest-only queues and measure the queue, not the localizer. ``rate`` still caps the
pace (stamp gaps / rate of wall time between images); ``wait_for_results=False`` publishes at that pace
regardless, to see what a real-time feed gets. /clock carries each image's stamp just before the image, so every
node on sim time (the stack is started with use_sim_time) sees the bag's time: pose ages, priors, the MAVLink
bridge's time_usec. After each result the graph gets ``settle_s`` before the clock moves on (the bridge would
otherwise see the frame's pose one frame interval old), and ``drain_s`` at the end.

Both modes localize with the same camera: an undistorted CameraInfo becomes the PinholeCamera of its K (ROS
principal point + 0.5, ``CameraModel.from_camera_info``), a distorted one the CameraModel. Through ROS, rejected
frames carry a pose only when the graph puts ``qvec``/``tvec`` into their validity record (the stack publishes
valid poses only); otherwise their errors are missing from the unfiltered metrics, which metrics.json notes.

The report folder (written into a hidden temporary sibling and renamed at the end, so a folder that exists is a
complete one): poses.tum, poses.jsonl, metrics.json, report.md, PNG plots, estimated_poses.mcap.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from hi2gsloc_ros.evaluation.metrics import FrameEval, MetricsConfig, compute_metrics, match_stamps
from hi2gsloc_ros.evaluation.plots import write_plots
from hi2gsloc_ros.evaluation.report import summary_text, write_report_md
from hi2gsloc_ros.formats.bags import (
    CAMERA_INFO_TOPIC,
    GT_TOPIC,
    IMAGE_TOPIC,
    POSE_TOPIC,
    BagError,
    FlightBag,
    camera_model_from_info,
    open_bag,
)
from hi2gsloc_ros.formats.stamps import header_stamp_ns, sec_nanosec
from hi2gsloc_ros.formats.tum import TumError, format_stamp_ns, read_tum, write_tum
from hi2gsloc_ros.formats.validity_record import ValidityRecord, ValidityRecordError, level_of_status
from hi2gsloc_ros.geometry.poses import invert_pose, rotmat_to_quat
from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID, LocalizationResult

VALIDITY_TOPIC = "/hi2gsloc/validity"
MAP_INFO_TOPIC = "/hi2gsloc/map_info"
CLOCK_TOPIC = "/clock"
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
REPORT_FILES = ("poses.tum", "poses.jsonl", "metrics.json", "report.md", "estimated_poses.mcap")


class ReplayError(RuntimeError):
    """Bad input to the replay (bag, topic, map, ground truth, output folder); one line naming it."""


@dataclass
class ReplayConfig:
    map_dir: Path
    bag_path: Path
    out_dir: Path
    through_ros: bool = False
    rate: float = 1.0  # through ROS: at most this many times the bag's speed (0 = no pacing, lock-step only)
    image_topic: str = IMAGE_TOPIC
    camera_info_topic: str = CAMERA_INFO_TOPIC
    gt_topic: str | None = None  # None: /ground_truth/pose when the bag has it, else no ground truth
    gt_tum: Path | None = None
    # Ground truth is matched to images by header stamp. 5 ms is far below any camera's frame interval and above
    # the microsecond rounding of TUM files written by other tools.
    gt_tolerance_s: float = 0.005
    gsd_m: float | None = None  # None: from the map manifest's extra, else a scene.yaml next to the bag
    force: bool = False
    max_frames: int | None = None
    device: str = "cpu"
    localizer_config: dict | None = None
    wrong_te_gsd: float = 20.0
    wrong_te_m: float = 1.0
    wrong_ae_deg: float = 5.0
    progress: bool = True
    # --- through ROS ---
    start_stack: bool = True  # False: use a graph that is already running (same ROS_DOMAIN_ID)
    stack_params: dict | None = None  # extra parameters for the in-process stack
    wait_for_results: bool = True
    result_timeout_s: float = 120.0  # per image; a slow CPU needs seconds, a dead graph should not hang forever
    discovery_timeout_s: float = 30.0
    # After each result (lock-step), let the rest of the graph (e.g. the MAVLink bridge) handle that frame before
    # /clock jumps to the next stamp: otherwise a consumer that checks pose age against sim time sees the pose a
    # whole frame interval old. At the end, give the graph drain_s before it is shut down.
    settle_s: float = 0.2
    drain_s: float = 1.0
    domain_id: int | None = None  # None: ROS_DOMAIN_ID of the environment

    def __post_init__(self) -> None:
        self.map_dir = Path(self.map_dir)
        self.bag_path = Path(self.bag_path)
        self.out_dir = Path(self.out_dir)
        self.gt_tum = Path(self.gt_tum) if self.gt_tum is not None else None
        if self.rate < 0 or not np.isfinite(self.rate):
            raise ReplayError(f"--rate must be a non-negative number, got {self.rate}")
        if self.gt_tolerance_s < 0:
            raise ReplayError(f"--gt-tolerance must be non-negative, got {self.gt_tolerance_s}")
        if self.gsd_m is not None and not self.gsd_m > 0:
            raise ReplayError(f"--gsd must be positive, got {self.gsd_m}")
        if self.gt_tum is not None and self.gt_topic is not None:
            raise ReplayError("give either --gt-topic or --gt-tum, not both")
        if self.max_frames is not None and self.max_frames <= 0:
            raise ReplayError(f"--max-frames must be positive, got {self.max_frames}")


@dataclass
class ReplayOutcome:
    out_dir: Path
    mode: str
    frames: list[FrameEval]
    metrics: dict
    wall_s: float
    localize_wall_s: float
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return summary_text(self.metrics)


# --------------------------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------------------------
def _topics_line(bag: FlightBag) -> str:
    return ", ".join(f"{t.topic} ({t.msgtype})" for t in bag.topics.values()) or "none"


def _require_topic(bag: FlightBag, topic: str, what: str, types: tuple[str, ...] | None = None) -> None:
    if topic not in bag.topics:
        raise ReplayError(f"bag {bag.path} has no {what} topic {topic!r}; its topics: {_topics_line(bag)}")
    if types is not None and bag.topics[topic].msgtype not in types:
        raise ReplayError(f"bag {bag.path}: {what} topic {topic} has type {bag.topics[topic].msgtype}, "
                          f"expected {' or '.join(types)}")


def read_map_manifest(map_dir: Path) -> dict:
    """The map's map.yaml as a dict (only what the replay reads; MapStore validates the rest when it loads)."""
    p = Path(map_dir) / "map.yaml"
    if not Path(map_dir).is_dir():
        raise ReplayError(f"map directory {map_dir} does not exist")
    if not p.is_file():
        raise ReplayError(f"map directory {map_dir} has no map.yaml (not a hi2gsloc map)")
    try:
        m = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ReplayError(f"map manifest {p} is not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(m, dict):
        raise ReplayError(f"map manifest {p} is not a mapping")
    return m


def _gsd_from(d) -> float | None:
    if not isinstance(d, dict):
        return None
    for k in ("gsd_m", "gsd"):
        v = d.get(k)
        if isinstance(v, (int, float)) and v > 0:
            return float(v)
    return None


def find_gsd(cfg: ReplayConfig, manifest: dict) -> tuple[float | None, str]:
    """(GSD in metres, where it came from): --gsd, the manifest's extra, or a scene.yaml near the bag."""
    if cfg.gsd_m is not None:
        return cfg.gsd_m, "--gsd"
    for src in (manifest.get("extra"), manifest):
        g = _gsd_from(src)
        if g is None and isinstance(src, dict):
            g = _gsd_from(src.get("scene"))
        if g is not None:
            return g, f"{cfg.map_dir / 'map.yaml'}"
    bag = cfg.bag_path.resolve()
    for d in (bag.parent, bag.parent.parent, bag if bag.is_dir() else bag.parent):
        y = d / "scene.yaml"
        if y.is_file():
            try:
                s = yaml.safe_load(y.read_text())
            except yaml.YAMLError:
                continue
            # hi2gsloc-synth writes flight.gsd_m; accept it at the top level or under "scene" too
            g = _gsd_from(s) or (_gsd_from(s.get("flight")) or _gsd_from(s.get("scene")) if isinstance(s, dict)
                                 else None)
            if g is not None:
                return g, str(y)
    return None, "unknown"


def load_ground_truth(cfg: ReplayConfig, bag: FlightBag) -> tuple[np.ndarray, list[np.ndarray], str]:
    """(stamps_ns [M], T_cam_world list [M], description). Empty when there is no ground truth."""
    if cfg.gt_tum is not None:
        try:
            stamps, poses = read_tum(cfg.gt_tum)
        except TumError as e:
            raise ReplayError(f"ground truth: {e}") from None
        return stamps, [invert_pose(T) for T in poses], f"TUM file {cfg.gt_tum}"
    topic = cfg.gt_topic
    if topic is None:
        if GT_TOPIC not in bag.topics:
            return np.zeros(0, dtype=np.int64), [], "none"
        topic = GT_TOPIC
    from hi2gsloc_ros.formats.bags import POSE_TYPES

    _require_topic(bag, topic, "ground-truth", POSE_TYPES)
    try:
        poses = bag.poses(topic)
    except BagError as e:
        raise ReplayError(str(e)) from None
    return (np.array([p.stamp_ns for p in poses], dtype=np.int64), [invert_pose(p.T_world_cam) for p in poses],
            f"topic {topic}")


# --------------------------------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------------------------------
class _Progress:
    """tqdm bar: frames done, rate, ETA, and the running median TE / AE of the valid frames (when GT is known)."""

    def __init__(self, total: int, enabled: bool, desc: str):
        from tqdm import tqdm

        self.bar = tqdm(total=total, unit="img", desc=desc, disable=not enabled, dynamic_ncols=True)
        self.te: list[float] = []
        self.ae: list[float] = []
        self.counts = {"valid": 0, "unreliable": 0, "failed": 0}

    def update(self, f: FrameEval) -> None:
        self.counts[f.status] += 1
        e = f.errors()
        if e is not None and f.status == VALID:
            self.te.append(e[0])
            self.ae.append(e[1])
        post = {"ok": self.counts["valid"], "unrel": self.counts["unreliable"], "fail": self.counts["failed"]}
        if self.te:
            post["medTE"] = f"{statistics.median(self.te):.3g}m"
            post["medAE"] = f"{statistics.median(self.ae):.3g}°"
        self.bar.set_postfix(post, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


# --------------------------------------------------------------------------------------------------------------
# In-process
# --------------------------------------------------------------------------------------------------------------
def make_localizer(cfg: ReplayConfig):
    """The real Localizer over the map (imported here so metrics/plots work without torch loaded)."""
    from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerConfig
    from hi2gsloc_ros.map.store import MapError, MapStore

    try:
        store = MapStore(cfg.map_dir)
    except MapError as e:
        raise ReplayError(f"map {cfg.map_dir}: {e}") from None
    lc = LocalizerConfig.from_dict(cfg.localizer_config) if cfg.localizer_config else LocalizerConfig()
    return Localizer(store, lc, device=cfg.device)


def _run_in_process(cfg: ReplayConfig, bag: FlightBag, gt_lookup: Callable, total: int, localizer) -> list:
    localizer = localizer if localizer is not None else make_localizer(cfg)
    progress = _Progress(total, cfg.progress, "replay (in-process)")
    out = []
    try:
        frames = bag.frames(cfg.image_topic, cfg.camera_info_topic, gt_topic=None)
        for i, fr in enumerate(frames):
            if i >= total:
                break
            if fr.camera_info is None:
                raise ReplayError(f"bag {bag.path}: no camera info on {cfg.camera_info_topic} for the image at "
                                  f"{format_stamp_ns(fr.stamp_ns)}")
            camera = camera_model_from_info(fr.camera_info)
            if not camera.is_distorted:
                # What the nodes hand the localizer for an undistorted camera info (nodes.conversions), so both
                # modes run exactly the same computation.
                camera = camera.pinhole()
            t0 = time.perf_counter()
            res: LocalizationResult = localizer.localize(fr.image_rgb, camera)
            wall_ms = (time.perf_counter() - t0) * 1e3
            timings = dict(res.timings_ms)
            timings["end_to_end"] = wall_ms
            f = FrameEval(fr.stamp_ns, res.status, res.reason, res.T_cam_world, gt_lookup(fr.stamp_ns), timings)
            out.append((f, res))
            progress.update(f)
    except BagError as e:
        raise ReplayError(str(e)) from None
    finally:
        progress.close()
    return out


# --------------------------------------------------------------------------------------------------------------
# Through ROS
# --------------------------------------------------------------------------------------------------------------
class _StackHandle:
    """The in-process node stack (nodes/stack.py), spinning in its own executor thread."""

    def __init__(self, stack):
        self.stack = stack

    def shutdown(self) -> None:
        self.stack.stop()


def start_stack_in_process(cfg: ReplayConfig, context) -> _StackHandle:
    """Start the node stack (map_server, sparse_localizer, dense_refiner, optionally mavlink_bridge) in
    ``context``, every node on sim time so that stamps, ages and timeouts follow the bag's /clock.

    ``cfg.stack_params``: the stack's parameter dict (nodes/stack.py ``Stack(params=...)``: ``{"nodes": [...],
    "params_file": path, "/**": {...}, "<node name>": {parameter: value}}``), merged over the replay's own
    settings (map_dir, device, localizer.* from ``cfg.localizer_config``).
    """
    from hi2gsloc_ros.nodes.stack import Stack, StackError

    extra = dict(cfg.stack_params or {})
    params_file = extra.pop("params_file", None)
    params: dict = {
        "nodes": list(extra.pop("nodes", ["map_server", "sparse_localizer", "dense_refiner"])),
        "/**": {"use_sim_time": True},
        "map_server": {"map_dir": str(cfg.map_dir)},
    }
    for n in ("sparse_localizer", "dense_refiner"):
        if n in params["nodes"]:
            # The same LocalizerConfig as the in-process mode; the torch device is one of its fields there.
            params[n] = {"localizer": {**(cfg.localizer_config or {}), "device": cfg.device}}
    for key, values in extra.items():
        params.setdefault(key, {}).update(values)
    stack = None
    try:
        stack = Stack(params_file, params=params, context=context)
        if stack.skipped:
            raise ReplayError("; ".join(f"{n} not started: {w}" for n, w in stack.skipped.items()))
        stack.start()
    except (StackError, ReplayError) as e:
        if stack is not None:
            stack.stop()
        raise ReplayError(f"node stack failed to start: {e}") from None
    return _StackHandle(stack)


class _GraphReplayer:
    """Publishes a bag into a ROS 2 graph and collects what comes back. Owns its rclpy context."""

    def __init__(self, cfg: ReplayConfig, stack_factory: Callable | None):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String

        self.cfg = cfg
        self.rclpy = rclpy
        self.context = rclpy.Context()
        domain = cfg.domain_id if cfg.domain_id is not None else int(os.environ.get("ROS_DOMAIN_ID", "0"))
        rclpy.init(context=self.context, domain_id=domain)
        self.domain = domain
        self.stack = None
        self.executor = None
        self._thread = None
        self._stopping = threading.Event()
        try:
            self.node = rclpy.create_node("hi2gsloc_replay", context=self.context)
            self.Image, self.CameraInfo, self.Clock = Image, CameraInfo, Clock
            self.image_pub = self.node.create_publisher(Image, cfg.image_topic, qos_profile_sensor_data)
            self.info_pub = self.node.create_publisher(CameraInfo, cfg.camera_info_topic, qos_profile_sensor_data)
            self.clock_pub = self.node.create_publisher(Clock, CLOCK_TOPIC, 10)
            self.cond = threading.Condition()
            self.validity: dict[int, tuple[ValidityRecord, float]] = {}  # stamp -> (decoded record, receive time)
            self.poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # stamp -> (T_cam_world, covariance 6x6)
            self.map_info: str | None = None
            self.callback_errors: list[str] = []
            self.node.create_subscription(DiagnosticArray, VALIDITY_TOPIC, self._on_validity,
                                          QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
            self.node.create_subscription(PoseWithCovarianceStamped, POSE_TOPIC, self._on_pose,
                                          QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
            self.node.create_subscription(
                String, MAP_INFO_TOPIC, self._on_map_info,
                QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL))
            # The replay's own callbacks must run while the stack's nodes are busy localizing: a multi-threaded
            # executor spinning in a background thread, the main thread publishing and waiting.
            self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
            self.executor.add_node(self.node)
            if cfg.start_stack:
                self.stack = (stack_factory or start_stack_in_process)(cfg, self.context)
                # A factory may hand back nodes for the replay's executor to spin (test stand-ins do).
                for n in getattr(self.stack, "spin_nodes", []) or []:
                    self.executor.add_node(n)
            self._thread = threading.Thread(target=self._spin, name="replay-executor", daemon=True)
            self._thread.start()
        except BaseException:
            self.shutdown()
            raise

    # --- callbacks (executor thread) ---
    def _spin(self) -> None:
        # spin_once in a loop rather than spin(): an exception raised by some node's callback must not stop the
        # replay's own subscriptions (the frame then just times out and is reported as failed).
        while self.context.ok() and not self._stopping.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception as e:  # noqa: BLE001 - reported, the loop goes on
                if not self.context.ok():
                    break
                self.callback_errors.append(f"{type(e).__name__}: {e}")

    def _on_validity(self, msg) -> None:
        from hi2gsloc_ros.nodes.conversions import stamp_to_ns, validity_record_from_msg

        # Rejected frames carry no /hi2gsloc/pose; the estimate in their record (qvec/tvec, COLMAP
        # world-to-camera, like poses.jsonl) lets the unfiltered metrics score them.
        try:
            rec = validity_record_from_msg(msg)
        except ValidityRecordError as e:
            # The frame is then reported failed with the reason, rather than timing out.
            rec = ValidityRecord(FAILED, f"malformed validity record from the ROS graph: {e}")
        with self.cond:
            self.validity[stamp_to_ns(msg.header.stamp)] = (rec, time.perf_counter())
            self.cond.notify_all()

    def _on_pose(self, msg) -> None:
        from hi2gsloc_ros.nodes.conversions import T_cam_world_from_pose_msg, stamp_to_ns

        stamp = stamp_to_ns(msg.header.stamp)
        T = T_cam_world_from_pose_msg(msg.pose.pose)
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
        with self.cond:
            self.poses[stamp] = (T, cov)
            self.cond.notify_all()

    def _on_map_info(self, msg) -> None:
        with self.cond:
            self.map_info = msg.data
            self.cond.notify_all()

    # --- main thread ---
    def wait_for_graph(self) -> None:
        """Wait until something subscribes to the image topic and publishes validity, and (when the graph has a
        map server) until the map is loaded, so the first images are not dropped into an empty graph."""
        deadline = time.monotonic() + self.cfg.discovery_timeout_s
        while time.monotonic() < deadline:
            if (self.image_pub.get_subscription_count() > 0
                    and self.node.count_publishers(VALIDITY_TOPIC) > 0):
                break
            time.sleep(0.05)
        else:
            raise ReplayError(
                f"no ROS node subscribes to {self.cfg.image_topic} and publishes {VALIDITY_TOPIC} within "
                f"{self.cfg.discovery_timeout_s:g} s (is the stack running with ROS_DOMAIN_ID={self.domain}?)")
        if self.node.count_publishers(MAP_INFO_TOPIC) > 0:
            with self.cond:
                self.cond.wait_for(lambda: self.map_info is not None, timeout=max(0.0, deadline - time.monotonic()))
        # Discovery is per endpoint: the first image subscription seen does not mean that every node's image and
        # camera-info subscriptions are matched yet (the dense refiner pairs the raw image too). Wait until the
        # subscriber counts have been stable for a moment.
        last, stable_since = None, time.monotonic()
        while time.monotonic() < deadline:
            counts = (self.image_pub.get_subscription_count(), self.info_pub.get_subscription_count())
            if counts != last:
                last, stable_since = counts, time.monotonic()
            elif time.monotonic() - stable_since >= 0.5:
                break
            time.sleep(0.05)

    def publish_frame(self, stamp_ns: int, image_msg, info_msg) -> float:
        from hi2gsloc_ros.nodes.conversions import ns_to_stamp

        self.clock_pub.publish(self.Clock(clock=ns_to_stamp(stamp_ns)))
        if info_msg is not None:
            self.info_pub.publish(info_msg)
        t = time.perf_counter()
        self.image_pub.publish(image_msg)
        return t

    def wait_result(self, stamp_ns: int, timeout_s: float) -> bool:
        with self.cond:
            ok = self.cond.wait_for(lambda: stamp_ns in self.validity, timeout=timeout_s)
            if ok and self.validity[stamp_ns][0].status == VALID:
                # The pose and its validity record travel on two topics; give the pose a moment to catch up.
                self.cond.wait_for(lambda: stamp_ns in self.poses, timeout=2.0)
            return ok

    def shutdown(self) -> None:
        if self.stack is not None:
            try:
                self.stack.shutdown()
            except Exception:
                pass
        # The spin thread ends before the executor shuts down (see nodes.common.spin_until for why)
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self.executor is not None:
            from hi2gsloc_ros.nodes.common import shutdown_executor

            shutdown_executor(self.executor, 2.0)
        self.rclpy.try_shutdown(context=self.context)


def _bag_to_rclpy(ts, msg, msgtype: str, rclpy_type):
    """A rosbags message -> the rclpy message of the same type, through CDR bytes (exact, no re-encoding)."""
    from rclpy.serialization import deserialize_message

    return deserialize_message(bytes(ts.serialize_cdr(msg, msgtype)), rclpy_type)


def _run_through_ros(cfg: ReplayConfig, bag: FlightBag, gt_lookup: Callable, total: int,
                     stack_factory: Callable | None) -> list:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    try:
        # The camera infos as messages (not parsed), so the graph gets exactly what the bag recorded.
        infos = [(header_stamp_ns(m.header), m) for _, _, _, m in bag.messages([cfg.camera_info_topic])]
    except BagError as e:
        raise ReplayError(str(e)) from None
    infos.sort(key=lambda r: r[0])
    info_stamps = np.array([s for s, _ in infos], dtype=np.int64)

    g = _GraphReplayer(cfg, stack_factory)
    progress = None
    published: dict[int, float] = {}
    order: list[int] = []
    try:
        g.wait_for_graph()
        progress = _Progress(total, cfg.progress, "replay (ROS graph)")
        wall0 = None
        stamp0 = None
        for i, (_, _, _, msg) in enumerate(bag.messages([cfg.image_topic])):
            if i >= total:
                break
            stamp = header_stamp_ns(msg.header)
            info_msg = None
            if infos:
                j = max(int(np.searchsorted(info_stamps, stamp, side="right")) - 1, 0)
                info_msg = _bag_to_rclpy(ts, infos[j][1], CAMERA_INFO_TYPE, g.CameraInfo)
            image_msg = _bag_to_rclpy(ts, msg, IMAGE_TYPE, g.Image)
            if wall0 is None:
                wall0, stamp0 = time.perf_counter(), stamp
            elif cfg.rate > 0:
                # Never faster than `rate` x the bag's own timing (a camera cannot deliver faster either).
                due = wall0 + (stamp - stamp0) / 1e9 / cfg.rate
                delay = due - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            published[stamp] = g.publish_frame(stamp, image_msg, info_msg)
            order.append(stamp)
            if cfg.wait_for_results:
                if g.wait_result(stamp, cfg.result_timeout_s) and cfg.settle_s > 0:
                    time.sleep(cfg.settle_s)
            progress.update(_frame_from_graph(g, stamp, published[stamp], gt_lookup, cfg)[0])
        if not cfg.wait_for_results:  # give the graph the time to finish the tail of the flight
            deadline = time.monotonic() + cfg.result_timeout_s
            for s in order:
                g.wait_result(s, max(0.0, deadline - time.monotonic()))
        if cfg.drain_s > 0:
            time.sleep(cfg.drain_s)
        with g.cond:  # freeze what arrived
            return [_frame_from_graph(g, s, published[s], gt_lookup, cfg) for s in order]
    except BagError as e:
        raise ReplayError(str(e)) from None
    finally:
        if progress is not None:
            progress.close()
        g.shutdown()


def _frame_from_graph(g: _GraphReplayer, stamp: int, t_pub: float, gt_lookup: Callable, cfg: ReplayConfig):
    """FrameEval + LocalizationResult of one published image from what the graph sent back."""
    v = g.validity.get(stamp)
    if v is None:
        res = LocalizationResult(FAILED, f"no validity record from the ROS graph within {cfg.result_timeout_s:g} s",
                                 None)
        return FrameEval(stamp, FAILED, res.reason, None, gt_lookup(stamp), {}), res
    rec, t_recv = v
    pose = g.poses.get(stamp)
    T = pose[0] if pose is not None else None
    status = rec.status
    if T is None and status != VALID:
        T = rec.T_cam_world
    reason = rec.reason
    if status == VALID and T is None:
        # A valid record whose pose never arrived: keep the status honest rather than invent a pose.
        status, reason = FAILED, "validity said valid but no pose arrived on " + POSE_TOPIC
    timings = {k: float(v) for k, v in rec.timings_ms.items()}
    timings["end_to_end"] = (t_recv - t_pub) * 1e3
    res = LocalizationResult(status, reason, T, timings_ms=timings, confidence=rec.confidence or 0.0,
                             covariance=pose[1] if pose is not None else None)
    return FrameEval(stamp, status, reason, T, gt_lookup(stamp), timings), res


# --------------------------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------------------------
def _write_estimates_bag(path: Path, results: list[tuple[FrameEval, LocalizationResult]]) -> None:
    """estimated_poses.mcap: a single-file rosbag2 MCAP (what Foxglove and `ros2 bag play` open) with
    /hi2gsloc/pose (valid poses, PoseWithCovarianceStamped, camera-to-map like the live topic), /hi2gsloc/validity
    (one DiagnosticArray per frame) and /ground_truth/pose (PoseStamped) for side-by-side display."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T_ = ts.types

    def header(stamp: int, frame_id: str):
        sec, nanosec = sec_nanosec(stamp)
        return T_["std_msgs/msg/Header"](stamp=T_["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                         frame_id=frame_id)

    def pose(T_cam_world: np.ndarray):
        T = invert_pose(T_cam_world)
        q = rotmat_to_quat(T[:3, :3])
        return T_["geometry_msgs/msg/Pose"](
            position=T_["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=T_["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]),
                                                           w=float(q[0])))

    stage = path.parent / (path.stem + ".bagtmp")
    w = Writer(stage, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    try:
        conns = {
            "pose": w.add_connection(POSE_TOPIC, "geometry_msgs/msg/PoseWithCovarianceStamped", typestore=ts),
            "validity": w.add_connection(VALIDITY_TOPIC, "diagnostic_msgs/msg/DiagnosticArray", typestore=ts),
            "gt": w.add_connection(GT_TOPIC, "geometry_msgs/msg/PoseStamped", typestore=ts),
        }

        def put(kind: str, stamp: int, msg) -> None:
            w.write(conns[kind], stamp, bytes(ts.serialize_cdr(msg, conns[kind].msgtype)))

        for f, res in results:
            s = int(f.stamp_ns)
            if f.T_gt_cam_world is not None:
                put("gt", s, T_["geometry_msgs/msg/PoseStamped"](header=header(s, "map"), pose=pose(f.T_gt_cam_world)))
            if f.status == VALID and f.T_cam_world is not None:
                cov = res.covariance if res.covariance is not None else np.zeros((6, 6))
                put("pose", s, T_["geometry_msgs/msg/PoseWithCovarianceStamped"](
                    header=header(s, "map"),
                    pose=T_["geometry_msgs/msg/PoseWithCovariance"](
                        pose=pose(f.T_cam_world), covariance=np.asarray(cov, dtype=np.float64).reshape(36))))
            kv = T_["diagnostic_msgs/msg/KeyValue"]
            values = [kv(key="status", value=f.status), kv(key="confidence", value=f"{res.confidence:.6g}"),
                      kv(key="timings_ms", value=json.dumps({k: round(v, 3) for k, v in f.timings_ms.items()}))]
            e = f.errors()
            if e is not None:
                values += [kv(key="te_m", value=f"{e[0]:.6g}"), kv(key="ae_deg", value=f"{e[1]:.6g}")]
            st = T_["diagnostic_msgs/msg/DiagnosticStatus"](
                level=level_of_status(f.status), name="hi2gsloc: validity", message=f.reason or f.status,
                hardware_id="camera_optical", values=values)
            put("validity", s, T_["diagnostic_msgs/msg/DiagnosticArray"](header=header(s, "camera_optical"),
                                                                          status=[st]))
    finally:
        w.close()
    os.replace(stage / f"{stage.name}.mcap", path)
    shutil.rmtree(stage)


def _jsonl_row(f: FrameEval, res: LocalizationResult) -> dict:
    name = format_stamp_ns(f.stamp_ns)
    row = {"stamp_ns": int(f.stamp_ns), "stamp": name}
    row.update(res.to_json_dict(name))
    row["timings_ms"] = {k: float(v) for k, v in f.timings_ms.items()}
    e = f.errors()
    if e is not None:
        row["te_m"], row["ae_deg"] = e
    row["has_ground_truth"] = f.T_gt_cam_world is not None
    return row


def _prepare_output(cfg: ReplayConfig) -> Path:
    out = cfg.out_dir
    if out.exists() and not cfg.force:
        raise ReplayError(f"output folder {out} already exists (pass --force to replace it)")
    if out.exists() and not out.is_dir():
        raise ReplayError(f"output path {out} exists and is not a folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def _commit_output(tmp: Path, out: Path) -> None:
    if out.exists():  # --force: swap in the new folder, then drop the old one
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def write_report(out_dir: Path, results: list[tuple[FrameEval, LocalizationResult]], metrics: dict,
                 info: dict, gsd_m: float | None) -> None:
    frames = [f for f, _ in results]
    valid = [f for f in frames if f.status == VALID and f.T_cam_world is not None]
    write_tum(out_dir / "poses.tum", [f.stamp_ns for f in valid], [invert_pose(f.T_cam_world) for f in valid])
    with (out_dir / "poses.jsonl").open("w") as fh:
        for f, res in results:
            fh.write(json.dumps(_jsonl_row(f, res)) + "\n")
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    plots = write_plots(out_dir, frames, gsd_m)
    write_report_md(out_dir, metrics, plots, info)
    _write_estimates_bag(out_dir / "estimated_poses.mcap", results)


# --------------------------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------------------------
def run_replay(cfg: ReplayConfig, *, localizer=None, stack_factory: Callable | None = None) -> ReplayOutcome:
    """Replay ``cfg.bag_path`` and write the report folder ``cfg.out_dir``.

    ``localizer``: an object with ``localize(image_rgb, camera) -> LocalizationResult`` to use instead of building
    one from the map (in-process mode). ``stack_factory(cfg, context) -> handle`` with ``.shutdown()`` (and
    optionally ``.spin_nodes`` for the replay's executor to spin) replaces the in-process stack (through-ROS mode).
    Raises ReplayError (one line, naming the bad input) for anything the user can fix.
    """
    t_start = time.perf_counter()
    if cfg.out_dir.exists() and not cfg.force:  # fail before any work
        raise ReplayError(f"output folder {cfg.out_dir} already exists (pass --force to replace it)")
    manifest = read_map_manifest(cfg.map_dir)
    try:
        bag = open_bag(cfg.bag_path)
    except BagError as e:
        raise ReplayError(str(e)) from None
    with bag:
        _require_topic(bag, cfg.image_topic, "image", (IMAGE_TYPE,))
        _require_topic(bag, cfg.camera_info_topic, "camera info", (CAMERA_INFO_TYPE,))
        gt_stamps, gt_poses, gt_desc = load_ground_truth(cfg, bag)
        gsd_m, gsd_src = find_gsd(cfg, manifest)
        tol_ns = int(round(cfg.gt_tolerance_s * 1e9))

        def gt_lookup(stamp_ns: int):
            if not gt_poses:
                return None
            i = int(match_stamps([stamp_ns], gt_stamps, tol_ns)[0])
            return gt_poses[i] if i >= 0 else None

        n_images = bag.topics[cfg.image_topic].count
        if n_images == 0:
            raise ReplayError(f"bag {bag.path}: image topic {cfg.image_topic} has no messages")
        total = min(n_images, cfg.max_frames or n_images)
        tmp = _prepare_output(cfg)
        try:
            t0 = time.perf_counter()
            if cfg.through_ros:
                results = _run_through_ros(cfg, bag, gt_lookup, total, stack_factory)
            else:
                results = _run_in_process(cfg, bag, gt_lookup, total, localizer)
            localize_wall = time.perf_counter() - t0
            frames = [f for f, _ in results]
            mcfg = MetricsConfig(gsd_m=gsd_m, wrong_te_gsd=cfg.wrong_te_gsd, wrong_te_m=cfg.wrong_te_m,
                                 wrong_ae_deg=cfg.wrong_ae_deg)
            metrics = compute_metrics(frames, mcfg)
            mode = "through ROS (live node graph, /clock sim time)" if cfg.through_ros else "in-process"
            if cfg.through_ros:
                n_unrel = sum(1 for f in frames if f.status == UNRELIABLE and f.T_cam_world is None)
                if n_unrel:
                    metrics["notes"].append(
                        f"through ROS, {n_unrel} unreliable frames came without their rejected pose (the graph "
                        "publishes valid poses only and its validity records carry no qvec/tvec), so the "
                        "unfiltered errors miss them")
            metrics["run"] = {
                "mode": "ros" if cfg.through_ros else "in_process",
                "map": str(cfg.map_dir), "bag": str(cfg.bag_path), "bag_storage": bag.storage,
                "image_topic": cfg.image_topic, "ground_truth": gt_desc, "gsd_source": gsd_src,
                "gt_tolerance_s": cfg.gt_tolerance_s, "frames_in_bag": n_images,
                "localize_wall_s": localize_wall,
                "throughput_hz": (len(frames) / localize_wall) if localize_wall > 0 else None,
            }
            info = {
                "mode": mode, "map": str(cfg.map_dir), "bag": f"{cfg.bag_path} ({bag.storage})",
                "frames": f"{len(frames)} of {n_images}", "ground truth": gt_desc,
                "GSD": f"{gsd_m:.4g} m ({gsd_src})" if gsd_m else "unknown",
                "replay wall time": f"{localize_wall:.1f} s ({metrics['run']['throughput_hz'] or 0:.2f} img/s)",
            }
            if cfg.through_ros:
                info["rate"] = f"{cfg.rate:g}x, " + ("lock-step (waits for each result)" if cfg.wait_for_results
                                                     else "free-running")
            write_report(tmp, results, metrics, info, gsd_m)
            _commit_output(tmp, cfg.out_dir)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return ReplayOutcome(cfg.out_dir, "ros" if cfg.through_ros else "in_process", frames, metrics,
                         time.perf_counter() - t_start, localize_wall)
