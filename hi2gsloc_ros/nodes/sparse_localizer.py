"""sparse_localizer: camera image + camera info -> sparse (landmark PnP) camera pose (lifecycle node).

Per image, in the subscription callback (cheap, never the localizer): decode and validate the image, pair it
with a camera info (nearest stamp within ``camera_info_slop_s``; an unchanged calibration is reused), check the
sizes agree. A bad image gets a "failed" validity record (/hi2gsloc/validity, stamped with the image stamp) and
a WARN/ERROR on /diagnostics with the reason. A good one is handed to a worker thread with a one-slot queue:
processing always takes the newest image; a replaced (stale) image is counted and gets a "failed" validity
record with reason "dropped". The worker runs Localizer.localize_sparse and publishes
/hi2gsloc/initial_pose (camera optical pose in ``map``, stamp = image stamp) and /hi2gsloc/sparse_status;
when the sparse stage fails, the failed validity record is published here (the dense refiner never sees it),
so every received image gets exactly one validity record from the two nodes together.

TF (``publish_tf``, off by default here): the sparse pose on /tf (nodes/tf.py) for a sparse-only graph; in the
cold graph the dense refiner publishes the gated pose's TF, and two nodes publishing the same frames at the same
stamp with different values would contradict each other.

Optional prior: /hi2gsloc/prior (PoseWithCovarianceStamped, camera or vehicle position in ``map``) or
/hi2gsloc/prior_fix (NavSatFix, converted to ``map`` with the map's geo origin).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import CameraInfo, Image, NavSatFix, NavSatStatus

from hi2gsloc_ros.formats.image_codec import ImageDecodeError, decode_image
from hi2gsloc_ros.localize.result import FAILED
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
    OK,
    WARN,
    T_cam_world_from_pose_msg,
    geo_origin_from_manifest,
    geodetic_to_enu,
    ns_to_stamp,
    sparse_status_msg,
    stamp_to_ns,
    validity_msg,
)
from hi2gsloc_ros.nodes.localizer_base import LocalizingNode
from hi2gsloc_ros.nodes.tf import TfPublisher, tf_params

NODE_NAME = "sparse_localizer"


def sparse_localizer_params(publish_tf_default: bool = False) -> list[Param]:
    """publish_tf_default: the node's default of ``publish_tf`` (the tracker, which reuses these, publishes TF by
    default; the sparse localizer does not, see the module docstring)."""
    return [
        Param("camera_info_wait_s", 0.5, "an image with no matching camera info yet waits this long for one "
                                         "(drivers publish image and info in either order)", (0.0, 10.0)),
        Param("use_prior", True, "use /hi2gsloc/prior or /hi2gsloc/prior_fix, when recent, to restrict the search"),
        Param("prior_radius_m", 50.0, "minimum search radius around a prior position", (0.0, 1.0e5)),
        Param("prior_max_age_s", 2.0, "a prior older than this (vs. the image stamp) is ignored", (0.0, 3600.0)),
        Param("sparse_position_sigma_m", 1.0, "1-sigma position uncertainty reported with the sparse pose "
                                              "(the sparse stage has no covariance of its own)", (1e-4, 1e4)),
        Param("sparse_rotation_sigma_deg", 2.0, "1-sigma rotation uncertainty reported with the sparse pose",
              (1e-4, 180.0)),
        Param("position_sigma_floor_m", 0.01, "floor of every position standard deviation in the covariance",
              (1e-6, 1e3)),
        Param("rotation_sigma_floor_deg", 0.1, "floor of every rotation standard deviation in the covariance",
              (1e-6, 180.0)),
        *tf_params(publish_tf_default),
        *topic_params("image", "camera_info", "initial_pose", "sparse_status", "validity", "prior", "prior_fix",
                      "diagnostics"),
    ]


@dataclass
class _Job:
    stamp_ns: int
    frame_id: str
    image: np.ndarray
    camera: Any
    prior: Any
    t_received: float  # perf_counter at reception


# A prior's orientation is used (as the query's heading, skipping the heading search of canonical-heading maps)
# only when its yaw standard deviation is known and at most this; XFeat matches well within ±45° of the heading.
PRIOR_MAX_YAW_SIGMA_DEG = 20.0


def _prior_orientation(msg: PoseWithCovarianceStamped, cov: np.ndarray) -> np.ndarray | None:
    """T_cam_world [4, 4] of a /hi2gsloc/prior message (camera optical pose in map) when its orientation is usable:
    a unit quaternion and a finite, positive yaw variance (covariance[5, 5], rotation about the map's z) of at
    most PRIOR_MAX_YAW_SIGMA_DEG². A zero yaw variance is taken as "not filled in" (the message default), not
    as certainty. None otherwise: the prior is then a position only."""
    o = msg.pose.pose.orientation
    q = np.array([o.w, o.x, o.y, o.z])
    yaw_var = float(cov[5, 5])
    if not (np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-3):
        return None
    if not (math.isfinite(yaw_var) and 0.0 < yaw_var <= math.radians(PRIOR_MAX_YAW_SIGMA_DEG) ** 2):
        return None
    try:
        return T_cam_world_from_pose_msg(msg.pose.pose)
    except ValueError:
        return None


class SparseLocalizerNode(LocalizingNode):
    node_name = NODE_NAME
    publishes_sparse_status = True  # the tracker, a subclass, has no sparse stage of its own to report
    uses_odometry = False  # TF: map -> base_link (False) or map -> odom (True)

    def __init__(self, shared: SharedResources | None = None, params: list[Param] | None = None, **kwargs: Any):
        """params: the node's own parameters (default sparse_localizer_params(); the tracker node adds its own)."""
        super().__init__(sparse_localizer_params() if params is None else params, shared=shared, **kwargs)
        self._subs: list = []
        self._pubs: dict[str, Any] = {}
        self._tf = TfPublisher(self, use_odometry=self.uses_odometry)
        self._worker: LatestOnlyWorker | None = None
        self._prior: tuple[Any, int] | None = None  # (PosePrior, stamp_ns)
        self._prior_lock = threading.Lock()
        self._geo_origin = None
        # Images waiting for their camera info: (frame_id, image, t_received), bounded.
        self._waiting: StampBuffer = StampBuffer(4)
        self._wait_timer = None

    # ------------------------------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self.acquire_localizer():
            return TransitionCallbackReturn.FAILURE
        try:
            self._geo_origin = geo_origin_from_manifest(self.map_store.manifest)
        except Exception:  # noqa: BLE001 - a map without geo origin just cannot take NavSatFix priors
            self._geo_origin = None
        t = lambda k: self.p[f"topics.{k}"]  # noqa: E731
        self._pubs = {
            "initial_pose": self.create_lifecycle_publisher(PoseWithCovarianceStamped, t("initial_pose"), POSE_QOS),
            "validity": self.create_lifecycle_publisher(DiagnosticArray, t("validity"), VALIDITY_QOS),
        }
        if self.publishes_sparse_status:
            self._pubs["sparse_status"] = self.create_lifecycle_publisher(DiagnosticArray, t("sparse_status"),
                                                                          POSE_QOS)
        self._tf.configure()
        self._subs = [
            self.create_subscription(Image, t("image"), self._on_image, SENSOR_QOS),
            self.create_subscription(CameraInfo, t("camera_info"), self.on_camera_info, self.camera_info_qos()),
            self.create_subscription(PoseWithCovarianceStamped, t("prior"), self._on_prior_pose, POSE_QOS),
            self.create_subscription(NavSatFix, t("prior_fix"), self._on_prior_fix, SENSOR_QOS),
        ]
        self._worker = LatestOnlyWorker(f"{NODE_NAME}_worker", self._process, self._process_error)
        # Runs only while images wait for their camera info (reset when one starts waiting, cancelled when none
        # is left): an idle 20 Hz timer costs the executor thread a wake-up each time, and that thread's Python
        # work competes with the localizer for the GIL. The node's callbacks share one mutually exclusive group,
        # so the image callback and this timer never run at the same time.
        self._wait_timer = self.create_timer(0.05, self._expire_waiting)
        self._wait_timer.cancel()
        self.state = "configured"
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._worker is not None:
            job = self._worker.take_pending()
            if job is not None:
                self._fail(job.stamp_ns, job.frame_id, "dropped: node deactivated before processing", "queue")
        for s, (f, _, _) in self._waiting.pop_older_than(2**63 - 1):
            self._fail(s, f, "dropped: node deactivated while the image waited for its camera info", "input")
        return super().on_deactivate(state)

    def release(self) -> None:
        self._active = False
        if self._wait_timer is not None:
            self.destroy_timer(self._wait_timer)
            self._wait_timer = None
        self._waiting.clear()
        self._stop_processing()
        for p in self._pubs.values():
            self.destroy_lifecycle_publisher(p)
        self._pubs = {}
        self._tf.release()
        self.camera_infos.clear()
        self._camera_cache.clear()
        self.drop_localizer()

    # ---------------------------------------------------------------------------------------------- input
    def _on_image(self, msg: Image) -> None:
        if not self._active:
            return
        t_recv = time.perf_counter()
        self.stats.count("images")
        stamp_ns = stamp_to_ns(msg.header.stamp)
        frame_id = msg.header.frame_id
        try:
            img = decode_image(msg.encoding, msg.width, msg.height, msg.step, msg.data, msg.is_bigendian)
        except ImageDecodeError as e:
            self._fail(stamp_ns, frame_id, f"bad image: {e}", "input", count="rejected_images")
            return
        if not self._pair_and_submit(stamp_ns, frame_id, img, t_recv, final=False):
            # No camera info for this stamp yet: wait for it (bounded in count and in time).
            for s, (f, _, _) in self._waiting.put(stamp_ns, (frame_id, img, t_recv)):
                self._pair_and_submit(s, f, None, 0.0, final=True)
            if self._wait_timer is not None and self._wait_timer.is_canceled():
                self._wait_timer.reset()

    def on_camera_info(self, msg) -> None:
        super().on_camera_info(msg)
        if self._active and len(self._waiting):
            self._retry_waiting(expire_before=None)

    def _expire_waiting(self) -> None:
        if len(self._waiting):
            self._retry_waiting(expire_before=time.perf_counter() - float(self.p["camera_info_wait_s"]))
        if not len(self._waiting) and self._wait_timer is not None:
            self._wait_timer.cancel()

    def _retry_waiting(self, expire_before: float | None) -> None:
        """Pair the waiting images again; those that waited longer than camera_info_wait_s fail."""
        for s, (f, img, t_recv) in sorted(self._waiting.pop_older_than(2**63 - 1)):
            final = expire_before is not None and t_recv < expire_before
            if not self._pair_and_submit(s, f, img, t_recv, final=final):
                self._waiting.put(s, (f, img, t_recv))

    def _pair_and_submit(self, stamp_ns: int, frame_id: str, img, t_recv: float, final: bool) -> bool:
        """Pair with a camera info, check sizes, hand to the worker. False when no camera info matched and
        this is not the final attempt (the caller keeps the image waiting); True when handled either way."""
        camera, why, retry = self.camera_for_retry(stamp_ns)
        if camera is None:
            if retry and not final:
                return False
            self._fail(stamp_ns, frame_id, why, "input", count="rejected_images")
            return True
        if img is None:  # evicted from the waiting buffer before its camera info came
            self._fail(stamp_ns, frame_id, "no camera info arrived in time (more images waiting than the buffer "
                                           "holds)", "input", count="rejected_images")
            return True
        cw, ch = int(camera.width), int(camera.height)
        if (cw, ch) != (img.shape[1], img.shape[0]):
            self._fail(stamp_ns, frame_id, f"image size {img.shape[1]}x{img.shape[0]} differs from camera info "
                                           f"{cw}x{ch}", "input", count="rejected_images")
            return True
        self.stats.latency("decode_pair", ms_since(t_recv))
        job = _Job(stamp_ns, frame_id, img, camera, self._current_prior(stamp_ns), t_recv)
        self._accepted(job)
        worker = self._worker  # local: cleanup may clear it while this callback runs
        accepted, dropped = worker.try_submit(job) if worker is not None else (False, None)
        if accepted and dropped is not None:
            self._fail(dropped.stamp_ns, dropped.frame_id,
                       "dropped: a newer image arrived while the localizer was busy", "queue", count="dropped_stale",
                       level=WARN)
        return True

    def _accepted(self, job: _Job) -> None:
        """A decoded, paired image about to go to the worker (which may replace it by a newer one); a hook for
        subclasses (the tracker remembers frames for its catch-up)."""

    def _on_prior_pose(self, msg: PoseWithCovarianceStamped) -> None:
        p = msg.pose.pose.position
        pos = np.array([p.x, p.y, p.z])
        if not np.all(np.isfinite(pos)):
            self.stats.count("priors_rejected")
            return
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
        sigma = math.sqrt(max(float(np.max(np.diag(cov)[:3])), 0.0)) if np.all(np.isfinite(cov)) else 0.0
        self._set_prior(pos, 3.0 * sigma, stamp_to_ns(msg.header.stamp), _prior_orientation(msg, cov))

    def _on_prior_fix(self, msg: NavSatFix) -> None:
        if self._geo_origin is None:
            self.stats.count("priors_rejected")
            self.stats.set_last(self.stats.last_status, "NavSatFix prior ignored: the map has no geo origin", WARN)
            return
        # STATUS_NO_FIX is refused; STATUS_UNKNOWN (the message default) is accepted, many drivers leave it.
        if msg.status.status == NavSatStatus.STATUS_NO_FIX or not all(
                math.isfinite(v) for v in (msg.latitude, msg.longitude, msg.altitude)):
            self.stats.count("priors_rejected")
            return
        pos = geodetic_to_enu(msg.latitude, msg.longitude, msg.altitude, *self._geo_origin)
        cov = np.asarray(msg.position_covariance, dtype=np.float64)
        known = msg.position_covariance_type != NavSatFix.COVARIANCE_TYPE_UNKNOWN and np.all(np.isfinite(cov))
        sigma = math.sqrt(max(cov[0], cov[4], 0.0)) if known else 0.0
        self._set_prior(pos, 3.0 * sigma, stamp_to_ns(msg.header.stamp))

    def _set_prior(self, position: np.ndarray, radius_m: float, stamp_ns: int,
                   T_cam_world: np.ndarray | None = None) -> None:
        """T_cam_world: the prior's full pose when its orientation is known well enough (see _prior_orientation):
        the localizer then needs no heading search. Otherwise a position prior."""
        if not self.p["use_prior"]:
            return
        from hi2gsloc_ros.localize.pipeline import PosePrior

        radius = max(float(self.p["prior_radius_m"]), float(radius_m))
        if T_cam_world is not None:
            prior = PosePrior(T_cam_world=T_cam_world, radius_m=radius)
        else:
            prior = PosePrior(position=np.asarray(position, dtype=np.float64), radius_m=radius)
        with self._prior_lock:
            self._prior = (prior, stamp_ns)
        self.stats.count("priors")

    def _current_prior(self, image_stamp_ns: int):
        with self._prior_lock:
            if self._prior is None:
                return None
            prior, s = self._prior
        if abs(image_stamp_ns - s) > self.p["prior_max_age_s"] * 1e9:
            return None
        return prior

    # ------------------------------------------------------------------------------------------ processing
    def _process(self, job: _Job) -> None:
        loc = self.localizer
        if loc is None:
            self._fail(job.stamp_ns, job.frame_id, "localizer released before processing", "queue")
            return
        queue_ms = ms_since(job.t_received)
        t0 = time.perf_counter()
        sparse = loc.localize_sparse(job.image, job.camera, job.prior)
        sparse_ms = ms_since(t0)
        self.stats.latency("queue", queue_ms)
        self.stats.latency("sparse", sparse_ms)
        est = sparse.estimate
        timings = {"queue": queue_ms, "sparse_node": sparse_ms}
        timings.update(getattr(sparse, "timings_ms", None) or {})
        stamp = ns_to_stamp(job.stamp_ns)
        name = f"{self.get_name()}: sparse"
        if est.T_cam_world is None:
            reason = est.reason or "sparse stage produced no pose"
            self._publish("sparse_status", sparse_status_msg(stamp, job.frame_id, name, False, reason,
                                                             inliers=est.num_inliers, matches=est.num_matches,
                                                             timings_ms=timings))
            self._fail(job.stamp_ns, job.frame_id, reason, "sparse", count="sparse_failed",
                       inliers=est.num_inliers, matches=est.num_matches, timings=timings)
            return
        if self.shared is not None:
            # In one process the dense refiner takes the features from here instead of recomputing them.
            self.shared.handoff.put(job.stamp_ns, sparse, job.frame_id)
        # The status first: a refiner in another process reads the inlier counts from it.
        self._publish("sparse_status", sparse_status_msg(stamp, job.frame_id, name, True, est.reason,
                                                         inliers=est.num_inliers, matches=est.num_matches,
                                                         timings_ms=timings))
        self._publish("initial_pose", self.floored_pose_msg(est.T_cam_world, None, stamp,
                                                            self.p["sparse_position_sigma_m"],
                                                            self.p["sparse_rotation_sigma_deg"]))
        self._tf.publish(est.T_cam_world, stamp, job.frame_id)
        self.stats.count("initial_poses")
        self.stats.set_last("sparse pose", f"{est.num_inliers} inliers / {est.num_matches} matches", OK)

    def _process_error(self, job: _Job, e: BaseException) -> None:
        self.get_logger().error(f"localize_sparse failed on image {job.stamp_ns}: {type(e).__name__}: {e}")
        self._fail(job.stamp_ns, job.frame_id, f"localizer error: {type(e).__name__}: {e}", "sparse",
                   count="errors")

    # --------------------------------------------------------------------------------------------- output
    def _publish(self, which: str, msg) -> None:
        pub = self._pubs.get(which)
        if pub is not None:
            try:
                pub.publish(msg)
            except Exception as e:  # noqa: BLE001 - context shutting down during a late worker publish
                self.get_logger().debug(f"{which} not published: {e}")

    def _fail(self, stamp_ns: int, frame_id: str, reason: str, stage: str, *, count: str = "failed",
              level: bytes = ERROR, inliers: int = 0, matches: int = 0, timings: dict | None = None) -> None:
        """A "failed" validity record for an image that will not reach the dense refiner."""
        self.stats.count(count)
        self.stats.set_last(FAILED, reason, level)
        self._publish("validity", validity_msg(ns_to_stamp(stamp_ns), frame_id, f"{self.get_name()}: validity",
                                               FAILED, reason, inliers=inliers, matches=matches,
                                               timings_ms=timings, stage=stage, **self._record_fields()))

    def _record_fields(self) -> dict:
        """Extra validity-record fields of this node's failed records (the tracker adds its state)."""
        return {}


def main(args: list[str] | None = None) -> int:
    return run_node_main(lambda: SparseLocalizerNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
