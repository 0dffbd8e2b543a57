"""dense_refiner: initial (sparse) pose + its image -> refined, consistency-gated pose (lifecycle node).

For every /hi2gsloc/initial_pose it publishes exactly one validity record on /hi2gsloc/validity (stamp = image
stamp; level OK / WARN / ERROR for valid / unreliable / failed; message = reason), and the refined camera pose
on /hi2gsloc/pose only when it is valid — the MAVLink bridge reads that topic, so an unreliable pose never
reaches the autopilot.

Where the sparse stage's output comes from:
- in one process (``hi2gsloc-stack``) the sparse localizer leaves its SparseOutput (pose + dense features) in
  the shared in-process handoff, keyed by image stamp; the refiner takes it and runs refine_dense directly, so
  features are computed once;
- across processes it pairs the initial pose with the image of the same stamp (a small bounded buffer of raw
  image messages, ``image_buffer_size``; nearest stamp within ``pair_slop_s``), and recomputes the features
  (Localizer.localize_sparse) before refining from the received initial pose.
TF (``publish_tf``, on by default): for each valid pose map -> camera optical frame and map -> base_link on /tf,
stamped with the image stamp (nodes/tf.py; tf2_msgs is built by ``make venv``, without it a warning is logged).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import CameraInfo, Image

from hi2gsloc_ros.formats.image_codec import ImageDecodeError, decode_image
from hi2gsloc_ros.localize.result import FAILED, VALID
from hi2gsloc_ros.nodes.common import (
    POSE_QOS,
    SENSOR_QOS,
    VALIDITY_QOS,
    LatestOnlyWorker,
    Param,
    SharedResources,
    StampBuffer,
    ms_since,
    run_node_main,
    topic_params,
)
from hi2gsloc_ros.nodes.conversions import (
    ERROR,
    LEVEL_OF_STATUS,
    WARN,
    T_cam_world_from_pose_msg,
    ns_to_stamp,
    stamp_to_ns,
    validity_from_result,
    validity_msg,
)
from hi2gsloc_ros.nodes.localizer_base import LocalizingNode
from hi2gsloc_ros.nodes.tf import TfPublisher, tf_params

NODE_NAME = "dense_refiner"


def dense_refiner_params() -> list[Param]:
    return [
        Param("pair_slop_s", 0.001, "max |initial pose stamp - image stamp| when pairing across processes (the "
                                    "sparse localizer copies the image stamp, so they are equal)", (0.0, 10.0)),
        Param("image_buffer_size", 8, "raw images kept for pairing (oldest dropped); covers the sparse "
                                      "stage's latency at the camera rate", (1, 1000)),
        Param("sparse_status_wait_s", 0.5, "across processes: how long refinement waits for the sparse_status "
                                           "record (inlier counts) of an initial pose", (0.0, 10.0)),
        Param("position_sigma_floor_m", 0.01, "floor of every position standard deviation in the published "
                                              "covariance (m)", (1e-6, 1e3)),
        Param("rotation_sigma_floor_deg", 0.1, "floor of every rotation standard deviation (deg)", (1e-6, 180.0)),
        Param("default_position_sigma_m", 0.5, "position standard deviation used when a result has no "
                                               "covariance", (1e-6, 1e4)),
        Param("default_rotation_sigma_deg", 1.0, "rotation standard deviation used when a result has no "
                                                 "covariance", (1e-6, 180.0)),
        *tf_params(publish_default=True),
        *topic_params("image", "camera_info", "initial_pose", "sparse_status", "pose", "validity", "diagnostics"),
    ]


@dataclass
class _Job:
    stamp_ns: int
    frame_id: str
    T_initial: np.ndarray
    handoff: tuple | None  # (SparseOutput, frame_id) from the in-process handoff, or None
    image_msg: Any  # raw sensor_msgs/Image when not handed off
    t_received: float


class DenseRefinerNode(LocalizingNode):
    node_name = NODE_NAME

    def __init__(self, shared: SharedResources | None = None, **kwargs: Any):
        super().__init__(dense_refiner_params(), shared=shared, **kwargs)
        self._subs: list = []
        self._pubs: dict[str, Any] = {}
        self._tf = TfPublisher(self)
        self._worker: LatestOnlyWorker | None = None
        self._images: StampBuffer = StampBuffer(int(self.p["image_buffer_size"]))
        # (inliers, matches) of the sparse stage by image stamp, from /hi2gsloc/sparse_status: across processes
        # the initial pose alone does not carry them, and the gate checks the sparse inlier count.
        self._sparse_counts: StampBuffer = StampBuffer(32)

    # ------------------------------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self.acquire_localizer():
            return TransitionCallbackReturn.FAILURE
        t = lambda k: self.p[f"topics.{k}"]  # noqa: E731
        self._pubs = {
            "pose": self.create_lifecycle_publisher(PoseWithCovarianceStamped, t("pose"), POSE_QOS),
            "validity": self.create_lifecycle_publisher(DiagnosticArray, t("validity"), VALIDITY_QOS),
        }
        self._tf.configure()
        self._subs = [
            self.create_subscription(PoseWithCovarianceStamped, t("initial_pose"), self._on_initial_pose, POSE_QOS),
            self.create_subscription(Image, t("image"), self._on_image, SENSOR_QOS),
            self.create_subscription(CameraInfo, t("camera_info"), self.on_camera_info, self.camera_info_qos()),
            self.create_subscription(DiagnosticArray, t("sparse_status"), self._on_sparse_status, POSE_QOS),
        ]
        self._worker = LatestOnlyWorker(f"{NODE_NAME}_worker", self._process, self._process_error)
        self.state = "configured"
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._worker is not None:
            job = self._worker.take_pending()
            if job is not None:
                self._fail(job, "dropped: node deactivated before refining", "queue")
        return super().on_deactivate(state)

    def release(self) -> None:
        self._stop_processing()
        for p in self._pubs.values():
            self.destroy_lifecycle_publisher(p)
        self._pubs = {}
        self._tf.release()
        self._images.clear()
        self._sparse_counts.clear()
        self.camera_infos.clear()
        self._camera_cache.clear()
        self.drop_localizer()

    # ---------------------------------------------------------------------------------------------- input
    def _on_image(self, msg: Image) -> None:
        # Raw messages only, bounded: decoding waits until an initial pose asks for the image (in the stack
        # none is needed: the handoff carries the sparse stage's features).
        if self._active:
            self._images.put(stamp_to_ns(msg.header.stamp), msg)

    def _on_sparse_status(self, msg: DiagnosticArray) -> None:
        if not self._active or not msg.status:
            return
        vals = {kv.key: kv.value for kv in msg.status[0].values}
        try:
            counts = (int(vals["inliers"]), int(vals["matches"]))
        except (KeyError, ValueError):
            return
        self._sparse_counts.put(stamp_to_ns(msg.header.stamp), counts)

    def _sparse_counts_for(self, stamp_ns: int) -> tuple[int, int] | None:
        """The sparse stage's (inliers, matches) for the stamp, waiting up to sparse_status_wait_s (the status
        and the initial pose are two topics: their arrival order is not guaranteed)."""
        end = time.monotonic() + float(self.p["sparse_status_wait_s"])
        while True:
            hit = self._sparse_counts.pop_nearest(stamp_ns, 0)
            if hit is not None or time.monotonic() >= end:
                return None if hit is None else hit[1]
            time.sleep(0.005)

    def _on_initial_pose(self, msg: PoseWithCovarianceStamped) -> None:
        if not self._active:
            return
        t_recv = time.perf_counter()
        self.stats.count("initial_poses")
        stamp_ns = stamp_to_ns(msg.header.stamp)
        try:
            T = T_cam_world_from_pose_msg(msg.pose.pose)
        except ValueError as e:
            self._fail_stamp(stamp_ns, msg.header.frame_id, f"bad initial pose: {e}", "input")
            return
        handoff = self.shared.handoff.take(stamp_ns) if self.shared is not None else None
        image_msg = None
        if handoff is None:
            hit = self._images.pop_nearest(stamp_ns, int(self.p["pair_slop_s"] * 1e9))
            if hit is None:
                self._fail_stamp(stamp_ns, "", f"no image with stamp {stamp_ns} ns within {self.p['pair_slop_s']} s "
                                               f"in the buffer of {self._images.capacity}", "pairing",
                                 count="unpaired")
                return
            image_msg = hit[1]
            self._images.pop_older_than(stamp_ns)  # older images can no longer be asked for
        frame_id = image_msg.header.frame_id if image_msg is not None else handoff[1]
        job = _Job(stamp_ns, frame_id, T, handoff, image_msg, t_recv)
        worker = self._worker  # local: cleanup may clear it while this callback runs
        accepted, dropped = worker.try_submit(job) if worker is not None else (False, None)
        if not accepted:
            return  # shutting down
        if dropped is not None:
            self._fail(dropped, "dropped: a newer initial pose arrived while refining", "queue", level=WARN,
                       count="dropped_stale")

    # ------------------------------------------------------------------------------------------ processing
    def _sparse_output(self, job: _Job):
        """The SparseOutput to refine: from the handoff, or recomputed from the buffered image."""
        if job.handoff is not None:
            self.stats.count("handoff_hits")
            return job.handoff[0]
        msg = job.image_msg
        try:
            img = decode_image(msg.encoding, msg.width, msg.height, msg.step, msg.data, msg.is_bigendian)
        except ImageDecodeError as e:
            raise _InputError(f"bad image: {e}") from e
        camera, why = self.camera_for(job.stamp_ns)
        if camera is None:
            raise _InputError(why)
        if (int(camera.width), int(camera.height)) != (img.shape[1], img.shape[0]):
            raise _InputError(f"image size {img.shape[1]}x{img.shape[0]} differs from camera info "
                              f"{camera.width}x{camera.height}")
        counts = self._sparse_counts_for(job.stamp_ns)
        if counts is None:
            raise _InputError(f"no /hi2gsloc/sparse_status record for stamp {job.stamp_ns} ns within "
                              f"{self.p['sparse_status_wait_s']} s (the sparse inlier count is needed by the gate)")
        self.stats.count("recomputed_features")
        # Across processes the features are recomputed here; the refinement starts from the received pose.
        return self.localizer.sparse_output_from_pose(img, camera, job.T_initial, num_matches=counts[1],
                                                      num_inliers=counts[0])

    def _process(self, job: _Job) -> None:
        loc = self.localizer
        if loc is None:
            self._fail(job, "localizer released before refining", "queue")
            return
        queue_ms = ms_since(job.t_received)
        t0 = time.perf_counter()
        try:
            sparse = self._sparse_output(job)
        except _InputError as e:
            self._fail(job, str(e), "input", count="rejected_images")
            return
        prep_ms = ms_since(t0)
        t1 = time.perf_counter()
        result = loc.refine_dense(sparse)
        dense_ms = ms_since(t1)
        self.stats.latency("queue", queue_ms)
        self.stats.latency("prepare", prep_ms)
        self.stats.latency("dense", dense_ms)
        stamp = ns_to_stamp(job.stamp_ns)
        extra = {"queue_refiner": queue_ms, "prepare_refiner": prep_ms, "dense_node": dense_ms}
        self._publish("validity", validity_from_result(stamp, job.frame_id, f"{self.get_name()}: validity",
                                                       result, extra))
        self.stats.count(result.status)
        self.stats.set_last(result.status, result.reason or result.status, LEVEL_OF_STATUS[result.status])
        if result.status != VALID:
            return
        self._publish("pose", self.floored_pose_msg(result.T_cam_world, result.covariance, stamp,
                                                    self.p["default_position_sigma_m"],
                                                    self.p["default_rotation_sigma_deg"]))
        self._tf.publish(result.T_cam_world, stamp, job.frame_id)

    def _process_error(self, job: _Job, e: BaseException) -> None:
        self.get_logger().error(f"dense refinement failed on image {job.stamp_ns}: {type(e).__name__}: {e}")
        self._fail(job, f"refiner error: {type(e).__name__}: {e}", "dense", count="errors")

    # --------------------------------------------------------------------------------------------- output
    def _publish(self, which: str, msg) -> None:
        pub = self._pubs.get(which)
        if pub is not None:
            try:
                pub.publish(msg)
            except Exception as e:  # noqa: BLE001 - context shutting down during a late worker publish
                self.get_logger().debug(f"{which} not published: {e}")

    def _fail(self, job: _Job, reason: str, stage: str, *, level: bytes = ERROR, count: str = "failed") -> None:
        self._fail_stamp(job.stamp_ns, job.frame_id, reason, stage, level=level, count=count)

    def _fail_stamp(self, stamp_ns: int, frame_id: str, reason: str, stage: str, *, level: bytes = ERROR,
                    count: str = "failed") -> None:
        self.stats.count(count)
        self.stats.set_last(FAILED, reason, level)
        self._publish("validity", validity_msg(ns_to_stamp(stamp_ns), frame_id, f"{self.get_name()}: validity",
                                               FAILED, reason, stage=stage))


class _InputError(Exception):
    pass


def main(args: list[str] | None = None) -> int:
    return run_node_main(lambda: DenseRefinerNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
