"""The bridge logic: which localization results become MAVLink messages, when, and with which reset counter.
No rclpy: the node feeds it plain values (stamps in ns, 4x4 poses, 6x6 covariances).

Rules (each one is tested):
- Only gate-valid poses are sent. A pose is paired with its validity record by stamp (they come on separate
  topics in either order); it is sent when the record says "valid", dropped when it says unreliable/failed, and
  after ``validity_timeout_s`` without a record it is dropped (``require_validity``) or sent with quality 0.
- Each pose is sent at most once and never out of order: a stamp equal to or older than the last sent one is
  dropped. Nothing is re-sent to keep the autopilot's fusion alive; with no new pose, nothing is sent.
- A pose older than ``max_age_ms`` (capture stamp vs. the bridge clock; default from the profile: 300 ms for
  PX4's EKF2 external vision, 250 ms for ArduPilot's EKF3, whose VISO_DELAY_MS counts toward its 250 ms sensor
  delay horizon) is dropped, at arrival and again in the link queue: the EKF could not fuse it. The
  capture -> send latency of every sent pose is measured (``BridgeStats.latency_ms_p50`` / ``_p90``).
- ``reset_counter`` (uint8, wraps) increments when the vehicle pose jumps more than ``jump_threshold_m`` /
  ``jump_threshold_deg`` from the last sent one, or when invalid results came in between and the time since
  the last sent pose exceeds ``invalid_gap_s`` (a relocalization), or when the tracker's own reset counter (in
  the validity record) changed since the last sent pose (it re-initialized from a cold relocalization). The EKF
  then resets to the vision pose instead of rejecting the jump.
- Latency compensation (``latency_compensation``, off by default): a pose is carried from its capture time to the
  send time with the vehicle's own odometry (LOCAL_POSITION_NED + ATTITUDE that the bridge asks the autopilot for
  on the link, mavlink.odometry), its position / angle variances grown by ``compensation_drift_mps`` /
  ``compensation_drift_deg_s`` per second of propagation, and stamped with the send time; poses up to
  ``compensation_max_age_ms`` old are then usable. Without odometry covering the capture time a pose is sent
  unpropagated if it is within ``max_age_ms``, else dropped ("no_odometry"). Off by default because it needs the
  autopilot's telemetry on this link (it changes the link's stream rates) and a late pose is better fixed at its
  source; on for a slow pipeline (cold relocalization) that still must reach the EKF.
- With a geo origin, SET_GPS_GLOBAL_ORIGIN is sent once the autopilot is heard, every ``origin_period_s`` until
  the autopilot reports the same origin in GPS_GLOBAL_ORIGIN or ``origin_max_sends`` were sent; again after the
  autopilot reappears (it may have rebooted). Optionally every pose is also sent as GPS_INPUT.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hi2gsloc_ros.geometry.geodesy import GeoOrigin
from hi2gsloc_ros.geometry.poses import rotation_angle_deg
from hi2gsloc_ros.localize.result import FAILED, STATUSES, VALID
from hi2gsloc_ros.mavlink.frames import extrinsics_T_body_cam
from hi2gsloc_ros.mavlink.link import LinkConfig, LinkStatus, MavlinkLink
from hi2gsloc_ros.mavlink.messages import (
    MESSAGE_TYPES,
    ODOMETRY_STREAM_IDS,
    PROFILES,
    MavlinkConfigError,
    frame_ids,
    gps_input_message,
    make_vehicle_estimate,
    odometry_message,
    origin_e7,
    propagate_vehicle_estimate,
    quality_from_confidence,
    set_gps_global_origin_message,
    set_message_interval_message,
    vision_position_estimate_message,
)
from hi2gsloc_ros.mavlink.odometry import VehicleOdometry

# The slowest pose rate each autopilot fuses (ROS_MAVLINK.md): PX4 EKF2 wants samples < 200 ms apart,
# ArduPilot EKF3 at least 4 Hz. Diagnostics warn below these.
MIN_RATE_HZ = {"px4": 5.0, "ardupilot": 4.0}
# Oldest pose worth sending: PX4 EKF2's delay compensation reaches a few hundred ms (EKF2_EV_DELAY); ArduPilot
# EKF3 counts VISO_DELAY_MS toward a maximum sensor delay of 250 ms.
PROFILE_MAX_AGE_MS = {"px4": 300.0, "ardupilot": 250.0}

_MAX_PENDING_POSES = 64
_MAX_VALIDITY_RECORDS = 256
_RATE_WINDOW_S = 5.0

__all__ = ["BridgeConfig", "BridgeStats", "MavlinkBridge", "MIN_RATE_HZ", "PROFILE_MAX_AGE_MS"]


@dataclass
class BridgeConfig:
    profile: str = "px4"  # "px4" | "ardupilot"
    message: str = "odometry"  # "odometry" | "vision_position_estimate"
    map_north_aligned: bool = False  # map x = east, y = north (PX4: LOCAL_NED instead of LOCAL_FRD)
    extrinsics_preset: str = "nadir"  # "nadir" | "forward" | "custom"
    extrinsics_xyz: tuple = (0.0, 0.0, 0.0)  # optical centre in the body frame (m)
    extrinsics_quat_wxyz: tuple | None = None  # custom only: optical frame rotation in the body frame
    jump_threshold_m: float = 3.0
    jump_threshold_deg: float = 20.0
    invalid_gap_s: float = 1.0
    max_age_ms: float = 0.0  # 0 = the profile's (PROFILE_MAX_AGE_MS)
    validity_timeout_s: float = 0.3
    require_validity: bool = True
    min_position_variance: float = 1e-4  # m² (1 cm)
    min_angle_variance: float = 1e-6  # rad² (0.06°)
    fallback_position_std_m: float = 0.5  # used when the pose carries no covariance (all zero)
    fallback_angle_std_deg: float = 3.0
    geo_origin: GeoOrigin | None = None
    gps_input: bool = False
    origin_period_s: float = 2.0
    origin_max_sends: int = 10
    latency_compensation: bool = False
    compensation_max_age_ms: float = 1500.0
    compensation_drift_mps: float = 1.0
    compensation_drift_deg_s: float = 1.0
    compensation_odometry_rate_hz: float = 20.0

    def validate(self) -> None:
        if self.profile not in PROFILES:
            raise MavlinkConfigError(f"profile must be one of {PROFILES}, got {self.profile!r}")
        if self.message not in MESSAGE_TYPES:
            raise MavlinkConfigError(f"message must be one of {MESSAGE_TYPES}, got {self.message!r}")
        if not (math.isfinite(self.max_age_ms) and self.max_age_ms >= 0):
            raise MavlinkConfigError(f"max_age_ms must be >= 0 (0 = the profile's), got {self.max_age_ms!r}")
        for name in ("jump_threshold_m", "jump_threshold_deg", "invalid_gap_s", "validity_timeout_s",
                     "min_position_variance", "min_angle_variance", "fallback_position_std_m",
                     "fallback_angle_std_deg", "origin_period_s", "compensation_max_age_ms",
                     "compensation_drift_mps", "compensation_drift_deg_s", "compensation_odometry_rate_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise MavlinkConfigError(f"{name} must be a positive number, got {v!r}")
        if int(self.origin_max_sends) < 1:
            raise MavlinkConfigError(f"origin_max_sends must be >= 1, got {self.origin_max_sends}")
        if self.gps_input and self.geo_origin is None:
            raise MavlinkConfigError("gps_input needs a geo origin (geo_origin parameters or a map_dir whose "
                                     "map.yaml has frame.geo_origin)")

    @property
    def max_age_s(self) -> float:
        """The age limit in use: ``max_age_ms``, or the profile's when it is 0."""
        return (self.max_age_ms or PROFILE_MAX_AGE_MS[self.profile]) / 1000.0

    @property
    def accept_age_s(self) -> float:
        """The oldest pose still worth handling: the compensation's limit when it is on, else ``max_age_s``."""
        if self.latency_compensation:
            return max(self.compensation_max_age_ms / 1000.0, self.max_age_s)
        return self.max_age_s

    @property
    def north_aligned(self) -> bool:
        # A geo-referenced map is ENU by the map contract, hence north-aligned.
        return bool(self.map_north_aligned or self.geo_origin is not None)


@dataclass
class BridgeStats:
    """Snapshot for diagnostics; ``link`` is the link's own snapshot."""

    link: LinkStatus
    poses_received: int = 0
    validity_received: int = 0
    invalid_results: int = 0
    poses_sent: int = 0  # handed to the link (ODOMETRY or VISION_POSITION_ESTIMATE)
    poses_propagated: int = 0  # of those, carried to the send time with the vehicle's odometry
    gps_input_sent: int = 0
    dropped: dict[str, int] = field(default_factory=dict)  # reason -> count
    reset_counter: int = 0
    resets: int = 0
    last_reset_reason: str = ""
    last_sent_stamp_ns: int | None = None
    last_quality: int | None = None
    pose_rate_hz: float = 0.0  # sent poses per second over the last 5 s
    latency_ms_p50: float | None = None  # capture stamp -> handed to the link, over the last 5 s of sent poses
    latency_ms_p90: float | None = None
    max_age_ms: float = 0.0  # the age limit in use
    origin_sends: int = 0
    origin_acknowledged: bool = False
    origin_note: str = ""
    last_error: str = ""


class MavlinkBridge:
    """Owns a MavlinkLink; feed it ``on_pose`` / ``on_validity`` and call ``poll()`` periodically (~20 Hz)."""

    def __init__(
        self,
        config: BridgeConfig,
        link_config: LinkConfig,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        config.validate()
        self.config = config
        self._clock_ns = clock_ns
        self._T_body_cam = extrinsics_T_body_cam(config.extrinsics_preset, config.extrinsics_xyz,
                                                 config.extrinsics_quat_wxyz)
        self._frame_id, self._child_frame_id = frame_ids(config.profile, config.north_aligned)
        self._lock = threading.RLock()
        self._pending: collections.OrderedDict[int, tuple] = collections.OrderedDict()
        # stamp -> (status, confidence, the tracker's reset counter or None)
        self._validity: collections.OrderedDict[int, tuple[str, float | None, int | None]] = collections.OrderedDict()
        self._dropped: collections.Counter = collections.Counter()
        self._counts: collections.Counter = collections.Counter()
        self._last_sent_stamp: int | None = None
        self._last_T_map_body: np.ndarray | None = None
        self._reset_counter = 0
        self._resets = 0
        self._last_reset_reason = ""
        self._last_quality: int | None = None
        self._last_tracker_reset: int | None = None
        self._sent_times: collections.deque = collections.deque()
        self._latencies: collections.deque = collections.deque()  # (monotonic send time, capture->send ms)
        self._origin_epoch = 0
        self._origin_sends = 0
        self._origin_last_send: float | None = None
        self._origin_acked = False
        self._origin_note = ""
        self._last_error = ""
        self.odometry = VehicleOdometry(clock_ns)
        self._odom_epoch = 0
        self._odom_last_request: float | None = None
        self.link = MavlinkLink(link_config, clock_ns=clock_ns, on_message=self._on_link_message)

    @property
    def T_body_cam(self) -> np.ndarray:
        return self._T_body_cam.copy()

    @property
    def frame_ids(self) -> tuple[int, int]:
        return self._frame_id, self._child_frame_id

    def start(self) -> None:
        self.link.start()

    def close(self) -> None:
        self.link.close()

    # ------------------------------------------------------------------ inputs
    def on_pose(self, stamp_ns: int, T_map_cam: np.ndarray, covariance=None) -> str:
        """A camera pose in the map (valid by the topic's contract, still paired with its validity record).

        Returns what happened: "sent", "pending", or "dropped:<reason>".
        """
        stamp_ns = int(stamp_ns)
        T = np.asarray(T_map_cam, dtype=np.float64)
        with self._lock:
            self._counts["poses_received"] += 1
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                return self._drop("bad_pose")
            if self._last_sent_stamp is not None and stamp_ns <= self._last_sent_stamp:
                return self._drop("duplicate" if stamp_ns == self._last_sent_stamp else "out_of_order")
            if stamp_ns in self._pending:
                return self._drop("duplicate")
            if self._too_old(stamp_ns):
                return self._drop("too_old")
            record = self._validity.get(stamp_ns)
            if record is not None:
                status, confidence, tracker_reset = record
                if status != VALID:
                    return self._drop("not_valid")
                return self._emit(stamp_ns, T, covariance, confidence, tracker_reset)
            self._pending[stamp_ns] = (T, covariance, time.monotonic())
            while len(self._pending) > _MAX_PENDING_POSES:
                self._pending.popitem(last=False)
                self._dropped["no_validity"] += 1
            return "pending"

    def on_validity(self, stamp_ns: int, status: str, confidence: float | None = None,
                    tracker_reset_counter: int | None = None) -> str:
        """The validity record of one image (every image has one, valid or not); ``tracker_reset_counter``: the
        tracker's reset counter in the record (a change between sent poses increments ours)."""
        stamp_ns = int(stamp_ns)
        if status not in STATUSES:
            status = FAILED  # e.g. a STALE diagnostic level: anything unknown is not a usable pose
        with self._lock:
            self._counts["validity_received"] += 1
            if status != VALID:
                self._counts["invalid_results"] += 1
            self._validity[stamp_ns] = (status, confidence, tracker_reset_counter)
            while len(self._validity) > _MAX_VALIDITY_RECORDS:
                self._validity.popitem(last=False)
            pending = self._pending.pop(stamp_ns, None)
            if pending is None:
                return "recorded"
            if status != VALID:
                return self._drop("not_valid")
            T, cov, _ = pending
            if self._last_sent_stamp is not None and stamp_ns <= self._last_sent_stamp:
                return self._drop("out_of_order")
            if self._too_old(stamp_ns):
                return self._drop("too_old")
            return self._emit(stamp_ns, T, cov, confidence, tracker_reset_counter)

    def poll(self) -> None:
        """Expire poses that never got a validity record; send the geo origin when due."""
        now = time.monotonic()
        with self._lock:
            for stamp in [s for s, (_, _, t) in self._pending.items() if now - t > self.config.validity_timeout_s]:
                T, cov, _ = self._pending.pop(stamp)
                if self.config.require_validity:
                    self._drop("no_validity")
                elif self._last_sent_stamp is not None and stamp <= self._last_sent_stamp:
                    self._drop("out_of_order")
                elif self._too_old(stamp):
                    self._drop("too_old")
                else:
                    self._emit(stamp, T, cov, None)
            self._poll_origin(now)
            self._poll_odometry_streams(now)

    # ------------------------------------------------------------------ outputs
    def stats(self) -> BridgeStats:
        now = time.monotonic()
        with self._lock:
            while self._sent_times and now - self._sent_times[0] > _RATE_WINDOW_S:
                self._sent_times.popleft()
            while self._latencies and now - self._latencies[0][0] > _RATE_WINDOW_S:
                self._latencies.popleft()
            lat = np.array([ms for _, ms in self._latencies])
            return BridgeStats(
                link=self.link.status(),
                poses_received=self._counts["poses_received"],
                validity_received=self._counts["validity_received"],
                invalid_results=self._counts["invalid_results"],
                poses_sent=self._counts["poses_sent"],
                poses_propagated=self._counts["poses_propagated"],
                gps_input_sent=self._counts["gps_input_sent"],
                dropped=dict(self._dropped),
                reset_counter=self._reset_counter,
                resets=self._resets,
                last_reset_reason=self._last_reset_reason,
                last_sent_stamp_ns=self._last_sent_stamp,
                last_quality=self._last_quality,
                pose_rate_hz=len(self._sent_times) / _RATE_WINDOW_S,
                latency_ms_p50=float(np.percentile(lat, 50)) if len(lat) else None,
                latency_ms_p90=float(np.percentile(lat, 90)) if len(lat) else None,
                max_age_ms=self.config.max_age_s * 1000.0,
                origin_sends=self._origin_sends,
                origin_acknowledged=self._origin_acked,
                origin_note=self._origin_note,
                last_error=self._last_error,
            )

    # ------------------------------------------------------------------ internals
    def _drop(self, reason: str) -> str:
        self._dropped[reason] += 1
        return f"dropped:{reason}"

    def _too_old(self, stamp_ns: int) -> bool:
        return (self._clock_ns() - stamp_ns) > self.config.accept_age_s * 1e9

    def _emit(self, stamp_ns: int, T_map_cam: np.ndarray, covariance, confidence: float | None,
              tracker_reset: int | None = None) -> str:
        cfg = self.config
        try:
            est = make_vehicle_estimate(
                stamp_ns, T_map_cam, covariance, self._T_body_cam,
                min_position_variance=cfg.min_position_variance,
                min_angle_variance=cfg.min_angle_variance,
                fallback_position_std_m=cfg.fallback_position_std_m,
                fallback_angle_std_rad=math.radians(cfg.fallback_angle_std_deg),
            )
        except ValueError as e:  # e.g. a degenerate rotation
            self._last_error = f"pose at stamp {stamp_ns} not convertible: {e}"
            return self._drop("bad_pose")
        capture_age_s = (self._clock_ns() - stamp_ns) / 1e9
        propagated = False
        if cfg.latency_compensation:
            now_ns = self._clock_ns()
            delta = self.odometry.delta_body(stamp_ns, now_ns)
            if delta is not None:
                est = propagate_vehicle_estimate(est, delta, now_ns, (now_ns - stamp_ns) / 1e9,
                                                 cfg.compensation_drift_mps,
                                                 math.radians(cfg.compensation_drift_deg_s),
                                                 cfg.min_position_variance, cfg.min_angle_variance)
                propagated = True
            elif capture_age_s > cfg.max_age_s:
                # Consumed: a later odometry sample must not make this pose usable out of order.
                self._last_sent_stamp = stamp_ns
                return self._drop("no_odometry")

        reason = self._reset_reason(stamp_ns, est.T_map_body, tracker_reset)
        if reason:
            self._reset_counter = (self._reset_counter + 1) % 256
            self._resets += 1
            self._last_reset_reason = reason

        quality = quality_from_confidence(confidence)
        if cfg.message == "odometry":
            msg = odometry_message(est, frame_id=self._frame_id, child_frame_id=self._child_frame_id,
                                   reset_counter=self._reset_counter, quality=quality)
        else:
            msg = vision_position_estimate_message(est, reset_counter=self._reset_counter)
        # The link drops the message if it is still queued when the pose (propagated: its send stamp) reaches
        # max_age_s.
        age_s = (self._clock_ns() - est.time_usec * 1000) / 1e9
        expires_at = time.monotonic() + max(cfg.max_age_s - age_s, 0.0)
        queued = self.link.send(msg, expires_at)
        if queued and cfg.gps_input and cfg.geo_origin is not None:
            if self.link.send(gps_input_message(est, cfg.geo_origin), expires_at):
                self._counts["gps_input_sent"] += 1
        # Bookkeeping even when the link is down: the pose is consumed and must never be sent later.
        self._last_sent_stamp = stamp_ns
        self._last_T_map_body = est.T_map_body
        self._last_quality = quality
        if tracker_reset is not None:
            # A pose sent without a validity record (require_validity false) says nothing about the tracker.
            self._last_tracker_reset = tracker_reset
        # Records older than this stamp can no longer matter (older poses are dropped as out of order).
        for s in [s for s in self._validity if s < stamp_ns]:
            del self._validity[s]
        if not queued:
            return self._drop("link_down")
        self._counts["poses_sent"] += 1
        if propagated:
            self._counts["poses_propagated"] += 1
        now = time.monotonic()
        self._sent_times.append(now)
        self._latencies.append((now, (self._clock_ns() - stamp_ns) / 1e6))
        return "sent"

    def _reset_reason(self, stamp_ns: int, T_map_body: np.ndarray, tracker_reset: int | None = None) -> str:
        if self._last_sent_stamp is None or self._last_T_map_body is None:
            return ""
        cfg = self.config
        last_tracker = self._last_tracker_reset
        if tracker_reset is not None and last_tracker is not None and tracker_reset != last_tracker:
            return f"the tracker re-initialized (its reset counter {self._last_tracker_reset} -> {tracker_reset})"
        dist = float(np.linalg.norm(T_map_body[:3, 3] - self._last_T_map_body[:3, 3]))
        angle = rotation_angle_deg(T_map_body[:3, :3], self._last_T_map_body[:3, :3])
        if dist > cfg.jump_threshold_m or angle > cfg.jump_threshold_deg:
            return f"jump of {dist:.2f} m / {angle:.1f} deg from the last sent pose"
        gap_s = (stamp_ns - self._last_sent_stamp) / 1e9
        if gap_s > cfg.invalid_gap_s:
            n_invalid = sum(1 for s, (st, _, _) in self._validity.items()
                            if st != VALID and self._last_sent_stamp < s < stamp_ns)
            if n_invalid:
                return f"relocalized after {gap_s:.2f} s with {n_invalid} invalid results"
        return ""

    def _poll_origin(self, now: float) -> None:
        origin = self.config.geo_origin
        if origin is None:
            return
        status = self.link.status()
        if not status.autopilot_alive:
            return
        if status.autopilot_epoch != self._origin_epoch:
            # A new (or rebooted) autopilot has no origin from us yet.
            self._origin_epoch = status.autopilot_epoch
            self._origin_sends, self._origin_acked, self._origin_last_send = 0, False, None
        if self._origin_acked or self._origin_sends >= self.config.origin_max_sends:
            return
        if self._origin_last_send is not None and now - self._origin_last_send < self.config.origin_period_s:
            return
        msg = set_gps_global_origin_message(origin, status.autopilot_sysid or 0, self._clock_ns() // 1000)
        if self.link.send(msg):
            self._origin_sends += 1
            self._origin_last_send = now
            if self._origin_sends >= self.config.origin_max_sends and not self._origin_acked:
                self._origin_note = (f"SET_GPS_GLOBAL_ORIGIN sent {self._origin_sends} times without a matching "
                                     f"GPS_GLOBAL_ORIGIN reply; stopped")

    def _poll_odometry_streams(self, now: float) -> None:
        """With latency compensation, ask the autopilot for LOCAL_POSITION_NED and ATTITUDE on this link (after
        each (re)appearance, and again every 2 s while none arrive)."""
        if not self.config.latency_compensation:
            return
        status = self.link.status()
        if not status.autopilot_alive:
            return
        age = self.odometry.latest_age_s()
        fresh = age is not None and age < 1.0
        if status.autopilot_epoch == self._odom_epoch and (fresh or (
                self._odom_last_request is not None and now - self._odom_last_request < 2.0)):
            return
        self._odom_epoch = status.autopilot_epoch
        self._odom_last_request = now
        interval_us = 1e6 / self.config.compensation_odometry_rate_hz
        for msg_id in ODOMETRY_STREAM_IDS:
            self.link.send(set_message_interval_message(status.autopilot_sysid or 1, status.autopilot_compid or 1,
                                                        msg_id, interval_us))

    def _on_link_message(self, msg) -> None:
        """Runs on the link thread."""
        if self.config.latency_compensation and self.odometry.on_message(msg):
            return
        if msg.get_type() != "GPS_GLOBAL_ORIGIN" or self.config.geo_origin is None:
            return
        lat_e7, lon_e7, alt_mm = origin_e7(self.config.geo_origin)
        with self._lock:
            same = abs(msg.latitude - lat_e7) <= 1 and abs(msg.longitude - lon_e7) <= 1
            if same and abs(msg.altitude - alt_mm) <= 10:
                self._origin_acked = True
                self._origin_note = "autopilot reports our origin"
            else:
                self._origin_note = (f"autopilot reports a different origin: lat {msg.latitude / 1e7:.7f} "
                                     f"lon {msg.longitude / 1e7:.7f} alt {msg.altitude / 1000:.2f} m")
