"""tracker: camera image + camera info -> a consistency-gated camera pose for every frame, at camera rate once it
knows where it is (lifecycle node; the stack's default in place of sparse_localizer + dense_refiner).

Input handling is the sparse localizer's (decode and validate, pair with a camera info, optional priors; bad
input gets a "failed" record). Two worker threads, each with a one-slot queue (the newest frame wins; a replaced
frame gets a "failed"/"dropped" record):

- the tracking path: while TRACKING, a frame is aligned from the predicted pose (``localize.tracking``; tens to
  a few hundred ms); otherwise it is handed to the cold path if that is idle, or gets a "failed" record saying a
  cold relocalization is running;
- the cold path: full relocalization (heading search, sparse, dense, photometric, gate) of the frames handed to
  it; a valid pose (re)starts tracking, after the tracker has caught up through the frames that arrived
  meanwhile (remembered ``BACKLOG_SPACING_S`` apart). While tracking, it also re-localizes a tracked frame every
  ``localizer.tracking.verify_period_s`` and resets the tracker when the two disagree. The cold path never
  blocks the tracking path (frames keep flowing while it runs).

Exactly one validity record per image (stamp = image stamp) on /hi2gsloc/validity, with the tracker state,
mode (track | cold) and reset counter; valid poses only on /hi2gsloc/pose (camera optical pose in ``map``,
covariance floored); the sparse pose of a cold relocalization on /hi2gsloc/initial_pose; the state and its
transitions on /diagnostics. TF (``publish_tf``, on by default; nodes/tf.py): per valid pose map -> camera optical
frame and map -> base_link, or map -> odom with ``use_odometry`` (from the odometry at the image stamp), on /tf.
No /hi2gsloc/sparse_status: the tracker declares ``topics.sparse_status`` (parameter files of earlier releases
set it) but has no publisher on it.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn

from hi2gsloc_ros.localize.result import VALID
from hi2gsloc_ros.localize.tracking import PrefetchConfig, TrackedFrame, Tracker
from hi2gsloc_ros.nodes.common import (
    POSE_QOS,
    SENSOR_QOS,
    LatestOnlyWorker,
    Param,
    SharedResources,
    StampBuffer,
    ms_since,
    run_node_main,
)
from hi2gsloc_ros.nodes.conversions import (
    ERROR,
    LEVEL_OF_STATUS,
    OK,
    WARN,
    T_world_frame_from_pose_msg,
    ns_to_stamp,
    stamp_to_ns,
    validity_from_result,
)
from hi2gsloc_ros.nodes.sparse_localizer import SparseLocalizerNode, _Job, sparse_localizer_params

NODE_NAME = "tracker"
ODOMETRY_BUFFER = 512  # odometry messages kept (a few seconds at an autopilot's 50-100 Hz)
BACKLOG_FRAMES = 64
BACKLOG_SPACING_S = 0.2  # under the catch-up step: 64 frames hold ~13 s, longer than a cold relocalization


def tracker_params() -> list[Param]:
    return [
        *sparse_localizer_params(publish_tf_default=True),
        Param("topics.pose", "/hi2gsloc/pose", "topic name for pose (default /hi2gsloc/pose)"),
        Param("default_position_sigma_m", 0.5, "position standard deviation used when a result has no "
                                               "covariance", (1e-6, 1e4)),
        Param("default_rotation_sigma_deg", 1.0, "rotation standard deviation used when a result has no "
                                                 "covariance", (1e-6, 180.0)),
        Param("verify", True, "re-localize a tracked frame cold every localizer.tracking.verify_period_s and "
                              "reset the tracker when the poses disagree"),
        Param("use_odometry", False, "predict each frame's pose from the vehicle's odometry (topics.odometry: the "
                                     "autopilot's local position, visual-inertial odometry) instead of the "
                                     "constant-velocity model, when odometry covers both stamps"),
        Param("odometry_slop_s", 0.05, "max |odometry stamp - image stamp| for the odometry of a frame (the "
                                       "prediction and map -> odom on /tf)", (0.0, 1.0)),
        Param("topics.odometry", "/hi2gsloc/odometry", "topic name for odometry (nav_msgs/Odometry: base_link "
                                                       "pose in an odometry frame)"),
        Param("prefetch_enabled", True, "page the map cells the motion model predicts in view over "
                                        "prefetch_horizon_s in a background thread, ahead of the motion"),
        Param("prefetch_horizon_s", 4.0, "how far ahead the prefetch looks (s); cover a cell's load time at the "
                                         "vehicle's speed", (0.0, 60.0)),
    ]


@dataclass
class _ColdJob:
    job: _Job
    verify: bool  # True: a verification of an already tracked (and recorded) frame; no record of its own


class TrackerNode(SparseLocalizerNode):
    node_name = NODE_NAME
    publishes_sparse_status = False  # no sparse stage of its own: the cold path's sparse pose is on initial_pose

    @property
    def uses_odometry(self) -> bool:  # type: ignore[override]
        """TF: map -> odom instead of map -> base_link when the tracker is given odometry."""
        return bool(self.p["use_odometry"])

    def __init__(self, shared: SharedResources | None = None, **kwargs: Any):
        super().__init__(shared=shared, params=tracker_params(), **kwargs)
        self.tracker: Tracker | None = None
        self._cold: LatestOnlyWorker | None = None
        # Frames received while not tracking, for the catch-up after a cold relocalization (Tracker.relocalize):
        # thinned to BACKLOG_SPACING_S apart, bounded.
        self._backlog: collections.deque = collections.deque(maxlen=BACKLOG_FRAMES)
        self._backlog_lock = threading.Lock()
        self._odometry: StampBuffer = StampBuffer(ODOMETRY_BUFFER)  # stamp -> T_odom_cam [4, 4]
        self.diagnostics.register("tracking", self._tracking_check)

    # ------------------------------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_configure(state)
        if result != TransitionCallbackReturn.SUCCESS:
            return result
        self._pubs["pose"] = self.create_lifecycle_publisher(PoseWithCovarianceStamped, self.p["topics.pose"],
                                                             POSE_QOS)
        if self.p["use_odometry"]:
            self._subs.append(self.create_subscription(Odometry, self.p["topics.odometry"], self._on_odometry,
                                                       SENSOR_QOS))
        self.tracker = Tracker(self.localizer, PrefetchConfig(enabled=self.p["prefetch_enabled"],
                                                              horizon_s=self.p["prefetch_horizon_s"]))
        self._cold = LatestOnlyWorker(f"{NODE_NAME}_cold", self._process_cold, self._cold_error)
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._cold is not None:
            cj = self._cold.take_pending()
            if cj is not None and not cj.verify:
                self._fail(cj.job.stamp_ns, cj.job.frame_id, "dropped: node deactivated before relocalizing", "queue")
        return super().on_deactivate(state)

    def _stop_processing(self) -> None:
        super()._stop_processing()  # the tracking path first: it may still hand a frame to the cold path
        if self._cold is not None:
            cj = self._cold.stop()
            if cj is not None and not cj.verify:
                self._fail(cj.job.stamp_ns, cj.job.frame_id, "dropped: node stopped before relocalizing", "queue")
            self._cold = None

    def release(self) -> None:
        super().release()
        if self.tracker is not None:
            self.tracker.close()  # withdraws its prefetch request; the store may be shared with other nodes
        self.tracker = None
        with self._backlog_lock:
            self._backlog.clear()

    # ------------------------------------------------------------------------------------------ processing
    def _process(self, job: _Job) -> None:
        """The tracking path (the base class's worker thread)."""
        tracker, cold = self.tracker, self._cold
        if tracker is None or cold is None:
            self._fail(job.stamp_ns, job.frame_id, "tracker released before processing", "queue")
            return
        queue_ms = ms_since(job.t_received)
        self.stats.latency("queue", queue_ms)
        odometry = self._odometry_for(job.stamp_ns)
        T_pred = tracker.predict(job.stamp_ns, odometry)
        if T_pred is None:
            accepted, replaced = cold.try_submit(_ColdJob(job, verify=False)) if cold.idle() else (False, None)
            if not accepted:
                self._fail(job.stamp_ns, job.frame_id, f"{tracker.state}: a cold relocalization of an earlier frame "
                                                       f"is running", "tracking", count="waiting_for_cold", level=WARN)
            elif replaced is not None and not replaced.verify:  # cannot happen while idle; kept for safety
                self._fail(replaced.job.stamp_ns, replaced.job.frame_id, "dropped: replaced by a newer frame", "queue")
            return
        t0 = time.perf_counter()
        frame = tracker.track(job.image, job.camera, job.stamp_ns, T_pred)
        self.stats.latency("track", ms_since(t0))
        if odometry is not None:
            self.stats.count("odometry_predictions")
            frame.result.reason += " (predicted from odometry)"
        self._publish_frame(job, frame, {"queue": queue_ms})
        if (frame.result.status == VALID and self.p["verify"] and cold.idle()
                and tracker.wants_verification(job.stamp_ns)):
            cold.try_submit(_ColdJob(job, verify=True))

    def _process_cold(self, cj: _ColdJob) -> None:
        """The cold path (its own worker thread)."""
        tracker, job = self.tracker, cj.job
        if tracker is None:
            if not cj.verify:
                self._fail(job.stamp_ns, job.frame_id, "tracker released before relocalizing", "queue")
            return
        queue_ms = ms_since(job.t_received)
        t0 = time.perf_counter()
        if cj.verify:
            result = self.localizer.localize(job.image, job.camera, job.prior)
            self.stats.latency("verify", ms_since(t0))
            self.stats.count("verifications")
            why = tracker.verify(job.stamp_ns, result)
            if why:
                self.stats.count("verifier_resets")
                self.stats.set_last(tracker.state, why, WARN)
                self.get_logger().warning(why)
            return
        frame = tracker.relocalize(job.image, job.camera, job.stamp_ns, job.prior, catch_up=self._frames_after)
        self.stats.latency("cold", ms_since(t0))
        sparse = frame.result.sparse
        if sparse is not None and sparse.T_cam_world is not None:
            self._publish("initial_pose", self.floored_pose_msg(
                sparse.T_cam_world, None, ns_to_stamp(job.stamp_ns), self.p["sparse_position_sigma_m"],
                self.p["sparse_rotation_sigma_deg"]))
        self._publish_frame(job, frame, {"queue": queue_ms})

    def _process_error(self, job: _Job, e: BaseException) -> None:
        self.get_logger().error(f"tracking failed on image {job.stamp_ns}: {type(e).__name__}: {e}")
        self._fail(job.stamp_ns, job.frame_id, f"tracker error: {type(e).__name__}: {e}", "track", count="errors")

    def _record_fields(self) -> dict:
        """Failed records carry the tracker's state and reset counter too."""
        tr = self.tracker
        return {} if tr is None else {"tracking_state": tr.state, "reset_counter": tr.reset_counter}

    def _cold_error(self, cj: _ColdJob, e: BaseException) -> None:
        self.get_logger().error(f"cold relocalization failed on image {cj.job.stamp_ns}: {type(e).__name__}: {e}")
        if not cj.verify:
            self._fail(cj.job.stamp_ns, cj.job.frame_id, f"localizer error: {type(e).__name__}: {e}", "cold",
                       count="errors")

    def _on_odometry(self, msg) -> None:
        try:
            T_odom_base = T_world_frame_from_pose_msg(msg.pose.pose)
        except ValueError:
            self.stats.count("odometry_rejected")
            return
        self._odometry.put(stamp_to_ns(msg.header.stamp), T_odom_base @ self._tf.T_base_cam)
        self.stats.count("odometry")

    def _odometry_for(self, stamp_ns: int) -> tuple | None:
        """(T_odom_cam at the tracker's last pose, T_odom_cam at ``stamp_ns``) when odometry covers both, else
        None (the constant-velocity model predicts)."""
        tracker = self.tracker
        if not self.p["use_odometry"] or tracker is None or tracker.motion.last_stamp_ns is None:
            return None
        slop = int(self.p["odometry_slop_s"] * 1e9)
        last = self._odometry.nearest(tracker.motion.last_stamp_ns, slop)
        now = self._odometry.nearest(stamp_ns, slop)
        return None if last is None or now is None else (last[1], now[1])

    def _accepted(self, job: _Job) -> None:
        """Every paired frame while not tracking is remembered for the catch-up, also those the tracking path
        never takes (replaced by a newer one while it was busy)."""
        tracker = self.tracker
        if tracker is None or tracker.state == "tracking":
            return
        with self._backlog_lock:
            if self._backlog and job.stamp_ns - self._backlog[-1][0] < BACKLOG_SPACING_S * 1e9:
                return
            self._backlog.append((job.stamp_ns, job.image, job.camera))

    def _frames_after(self, stamp_ns: int) -> list:
        """The remembered frames newer than ``stamp_ns`` (stamp order); older ones are forgotten."""
        with self._backlog_lock:
            while self._backlog and self._backlog[0][0] <= stamp_ns:
                self._backlog.popleft()
            return list(self._backlog)

    # --------------------------------------------------------------------------------------------- output
    def _publish_frame(self, job: _Job, frame: TrackedFrame, extra: dict) -> None:
        result = frame.result
        stamp = ns_to_stamp(job.stamp_ns)
        extra = dict(extra, node_total=ms_since(job.t_received))
        self._publish("validity", validity_from_result(
            stamp, job.frame_id, f"{self.get_name()}: validity", result, extra, stage=frame.mode,
            tracking_state=frame.state, reset_counter=frame.reset_counter))
        self.stats.count(result.status)
        self.stats.count(f"{frame.mode}_{result.status}")
        self.stats.set_last(result.status, result.reason or result.status, LEVEL_OF_STATUS[result.status])
        if result.status != VALID:
            return
        self._publish("pose", self.floored_pose_msg(result.T_cam_world, result.covariance, stamp,
                                                    self.p["default_position_sigma_m"],
                                                    self.p["default_rotation_sigma_deg"]))
        odometry = self._odometry.nearest(job.stamp_ns, int(self.p["odometry_slop_s"] * 1e9)) \
            if self.p["use_odometry"] else None
        self._tf.publish(result.T_cam_world, stamp, job.frame_id, None if odometry is None else odometry[1])
        self.stats.count("poses")

    def _tracking_check(self) -> tuple[bytes, str, dict]:
        tr = self.tracker
        if tr is None:
            return ERROR, "not configured", {}
        level = OK if tr.state == "tracking" else WARN
        values = {"state": tr.state, "reset_counter": tr.reset_counter,
                  "pose_rate_hz": f"{self.stats.rate_hz('poses'):.2f}"}
        if tr.transitions:
            s, state, why = tr.transitions[-1]
            values.update(last_transition_stamp_ns=s, last_transition=f"{state}: {why}")
        return level, tr.state, values


def main(args: list[str] | None = None) -> int:
    return run_node_main(lambda: TrackerNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())

