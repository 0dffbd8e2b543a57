"""Tracking at camera rate: align each frame to the map from a predicted pose; cold relocalization only to start.

A cold relocalization (heading search, sparse PnP, dense iterations, photometric stage) costs seconds on a CPU;
an autopilot's EKF needs poses at ≥ 4–5 Hz. Once a frame has a valid pose, the next frame's pose is predicted
(``MotionModel``: constant velocity from the last valid poses, or the vehicle's own odometry) and the frame is
aligned to the map's RGB render at the prediction (the photometric stage: optical flow → lift with the rendered
depth → PnP, ``tracking.rounds`` times). When that fails, one dense iteration from the prediction (features
rendered and matched coarse-to-fine over the whole image, robust to a prediction tens of pixels off) and the
photometric stage from its pose.

The tracking gate has the promise of the consistency gate — never a wrong pose marked valid:
- the map is visible at the prediction (rendered coverage ≥ ``min_coverage``);
- the final PnP has ≥ ``min_inliers`` inliers explaining ≥ ``min_inlier_ratio`` of its matches;
- the correction from the prediction is what the motion allows: ≤ ``correction_gsd`` ground pixels +
  ``speed_error_mps`` · dt in position and ≤ ``correction_deg`` + ``rate_error_dps`` · dt in rotation, dt the
  time since the last valid pose; with one pose only (no velocity yet) the vehicle's ``max_speed_mps`` and
  ``max_yaw_rate_dps`` replace the velocity errors (a prediction 30 m / 20° off is refused, not "corrected").
Failing it the frame is ``unreliable`` with the reason; ``lost_after`` failures in a row → LOST.

States: INITIALIZING (no pose yet) → TRACKING → LOST (→ INITIALIZING on the next cold attempt). Every (re)start
from a cold pose increments ``reset_counter`` (MAVLink's reset_counter: the EKF resets to the new pose instead of
rejecting the jump). ``Tracker.verify`` compares an independent cold relocalization of a tracked frame with the
tracked pose; a disagreement beyond the gate resets the tracker (one locked onto the wrong place must not
survive).

Map paging ahead of the motion (``PrefetchConfig``): after every valid pose the cells seen from the poses the motion
model predicts over the next ``horizon_s`` seconds are handed to ``MapStore.prefetch``, whose background thread
loads them before the render path needs them (a partitioned map larger than its memory budget is then paged
without a frame waiting for a cell's disk read).

Confidence of a tracked pose = inlier support (``gate.pose_confidence``) × geometry (``gate.covariance_confidence``:
the probability under the calibrated covariance of being within 1 ground pixel and 0.25°) × a state factor (the
first frames after a (re)start count half). Agreement with the prediction is a gate, not a factor: within the
motion limits the size of the correction did not rank the errors (demo flight, 264 tracked poses: Spearman ρ of
the correction vs the error +0.08, of the median reprojection residual −0.11, of the covariance's position σ
+0.28), so multiplying by it only blurred the ranking the covariance gives.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hi2gsloc_ros.geometry.poses import camera_center, invert_pose, pose_errors
from hi2gsloc_ros.localize.config import TrackingConfig
from hi2gsloc_ros.localize.covariance import calibrated_covariance
from hi2gsloc_ros.localize.features import fine_camera, to_rgb_fine
from hi2gsloc_ros.localize.gate import covariance_confidence, pose_confidence, pose_covariance
from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID, LocalizationResult, StageEstimate
from hi2gsloc_ros.localize.sparse import PosePrior

INITIALIZING = "initializing"
TRACKING = "tracking"
LOST = "lost"
STATES = (INITIALIZING, TRACKING, LOST)


def _so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] -> axis-angle vector [3] (radians)."""
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:  # near 180°: the axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        axis *= np.sign(w + (w == 0))
        return angle * axis / max(float(np.linalg.norm(axis)), 1e-12)
    return angle / (2.0 * math.sin(angle)) * w


def _so3_exp(w: np.ndarray) -> np.ndarray:
    """Axis-angle vector [3] -> rotation [3, 3] (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


class MotionModel:
    """Predicts the camera pose at a stamp from the last valid poses (constant linear and angular velocity of the
    camera in the map frame), or from vehicle odometry when the caller gives it.

    Poses are ``T_cam_world`` [4, 4]; stamps are integer nanoseconds.
    """

    # The velocity is taken between the newest pose and the newest one at least this much older: two poses a
    # millisecond apart (a camera driver that stamps at publication and publishes a late frame at once after the
    # one before) give a velocity that is their noise over 1 ms, and a prediction 100 ms later 100x that noise
    # off (in a streamed run: tens of metres, the map out of view, the tracker LOST).
    MIN_VELOCITY_BASELINE_S = 0.05
    HISTORY = 8  # poses kept (enough to reach the baseline at 30 Hz and beyond)

    def __init__(self, max_prediction_s: float = 2.0) -> None:
        self.max_prediction_s = max_prediction_s
        self._poses: list[tuple[int, np.ndarray]] = []  # (stamp_ns, T_world_cam), oldest first

    def reset(self) -> None:
        self._poses.clear()

    def update(self, stamp_ns: int, T_cam_world: np.ndarray) -> None:
        T_wc = invert_pose(np.asarray(T_cam_world, dtype=np.float64))
        if self._poses and stamp_ns <= self._poses[-1][0]:
            return  # an older pose (a late cold result) does not move the model backwards
        self._poses = (self._poses + [(int(stamp_ns), T_wc)])[-self.HISTORY:]

    @property
    def last_stamp_ns(self) -> int | None:
        return self._poses[-1][0] if self._poses else None

    @property
    def has_velocity(self) -> bool:
        return self.velocity() is not None

    def velocity(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(linear m/s [3], angular rad/s [3]) in the map frame between the newest pose and the newest one at
        least MIN_VELOCITY_BASELINE_S older (at most max_prediction_s), or None when there is no such pose."""
        if len(self._poses) < 2:
            return None
        t1, B = self._poses[-1]
        for t0, A in reversed(self._poses[:-1]):
            dt = (t1 - t0) * 1e-9
            if dt > self.max_prediction_s:
                return None
            if dt >= self.MIN_VELOCITY_BASELINE_S:
                return (B[:3, 3] - A[:3, 3]) / dt, _so3_log(B[:3, :3] @ A[:3, :3].T) / dt
        return None

    def predict(self, stamp_ns: int, odometry: tuple[np.ndarray, np.ndarray] | None = None,
                max_age_s: float | None = None) -> np.ndarray | None:
        """T_cam_world [4, 4] predicted at ``stamp_ns``, or None when there is no pose or it is older than
        ``max_prediction_s``. odometry: (T_odom_cam at the last pose's stamp, T_odom_cam at ``stamp_ns``), the
        camera's poses in any odometry frame (e.g. the autopilot's local frame composed with the extrinsics):
        their relative motion replaces the constant-velocity model. ``max_age_s``: another limit than
        ``max_prediction_s`` (the catch-up's first step)."""
        if not self._poses:
            return None
        t1, T_wc = self._poses[-1]
        dt = (stamp_ns - t1) * 1e-9
        if dt > (self.max_prediction_s if max_age_s is None else max_age_s):
            return None
        if odometry is not None:
            O_last, O_now = (np.asarray(o, dtype=np.float64) for o in odometry)
            return invert_pose(T_wc @ invert_pose(O_last) @ O_now)
        vel = self.velocity()
        P = T_wc.copy()
        if vel is not None and dt > 0:
            v, w = vel
            P[:3, :3] = _so3_exp(w * dt) @ T_wc[:3, :3]
            P[:3, 3] = T_wc[:3, 3] + v * dt
        return invert_pose(P)


@dataclass
class PrefetchConfig:
    """Background paging of the map ahead of the motion (``MapStore.prefetch``; ignored for a store without it).

    After each valid pose the tracker requests the cells in view from the poses its motion model predicts at
    now, now + horizon_s / steps, ..., now + horizon_s, nearest in time first. The horizon should cover a cell's
    load time at the vehicle's speed with room to spare (the store's ``load_log`` has the load times)."""

    enabled: bool = True
    horizon_s: float = 4.0
    steps: int = 8

    def __post_init__(self) -> None:
        if not (math.isfinite(self.horizon_s) and self.horizon_s >= 0):
            raise ValueError(f"prefetch.horizon_s must be finite and >= 0, got {self.horizon_s}")
        if self.steps < 1:
            raise ValueError(f"prefetch.steps must be >= 1, got {self.steps}")


@dataclass
class TrackedFrame:
    """What the tracker made of one frame. result: the LocalizationResult (its sparse estimate is the prediction,
    named "prediction", for tracked frames); state: the tracker state after this frame; mode: "track" or "cold";
    reset_counter: incremented on every (re)start from a cold pose; correction_m / correction_deg: tracked pose vs
    prediction (None for cold frames)."""

    result: LocalizationResult
    state: str
    mode: str
    reset_counter: int
    correction_m: float | None = None
    correction_deg: float | None = None


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


def track_frame(localizer, image_rgb: np.ndarray, camera, T_pred: np.ndarray, dt_s: float,
                velocity_known: bool = True) -> tuple[LocalizationResult, float | None, float | None]:
    """Align one frame to the map from the predicted pose ``T_pred`` [4, 4] (``dt_s`` since the last valid pose)
    and apply the tracking gate. ``velocity_known``: the prediction extrapolates a measured velocity (else it is
    the last pose itself, and the gate allows what the vehicle's top speed and yaw rate allow).
    -> (result, correction_m, correction_deg); never raises for bad data."""
    cfg = localizer.config
    tc: TrackingConfig = cfg.tracking
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    prediction = StageEstimate("prediction", np.asarray(T_pred, dtype=np.float64).copy(), 0, 0)

    def out(status, reason, T=None, dense=(), photo=None, conf=0.0, cov=None):
        timings["total"] = _ms(t0)
        return LocalizationResult(status, reason, T, prediction, list(dense), timings, conf, cov, photo)

    query, reason = localizer.query_input.prepare(image_rgb, camera)
    if query is None:
        return out(FAILED, reason), None, None
    if query.image.ndim != 3:
        return out(FAILED, "tracking needs an RGB image (the photometric stage aligns colour)"), None, None
    grid = localizer.extractor.fine_grid(query.camera.width, query.camera.height)
    cam = fine_camera(query.camera, grid)
    image_fine = to_rgb_fine(query.image, grid)
    qvalid = None if query.valid_fine is None else query.valid_fine.cpu().numpy()
    timings["features"] = _ms(t0)

    gsd = localizer.gsd_at(T_pred, cam)
    speed = tc.speed_error_mps if velocity_known else tc.max_speed_mps
    rate = tc.rate_error_dps if velocity_known else tc.max_yaw_rate_dps
    limit_m = tc.correction_gsd * gsd + speed * max(dt_s, 0.0)
    limit_deg = tc.correction_deg + rate * max(dt_s, 0.0)
    coverage: list[float] = []
    deadline = t0 + tc.step_budget_ms * 1e-3 if tc.step_budget_ms > 0 else None

    def run_photometric(T_from):
        tp = time.perf_counter()
        st, p2, p3 = localizer.photometric.run(
            image_fine, cam, T_from, qvalid, max_shift_m=limit_m, max_deg=limit_deg, coverage_out=coverage,
            overrides={"max_iterations": tc.rounds, "max_points": tc.max_points, "converge_px": tc.converge_px,
                       "method": tc.flow_method},
            deadline_s=deadline)
        timings["photometric"] = timings.get("photometric", 0.0) + _ms(tp)
        return st, p2, p3

    photo, p2, p3 = run_photometric(T_pred)
    if coverage and coverage[0] < tc.min_coverage:
        return out(UNRELIABLE, f"map not visible at the prediction: {100 * coverage[0]:.0f} % of the image covered "
                               f"< {100 * tc.min_coverage:.0f} %", photo=photo), None, None
    dense: list[StageEstimate] = []
    if photo.T_cam_world is None and tc.dense_fallback:
        td = time.perf_counter()
        feats, qv, reason, t_feat = localizer.extract(image_rgb, camera, T_pred)
        timings["features"] += t_feat
        if feats is not None:
            try:
                st, q2, q3 = localizer.dense.iteration(feats, T_pred, "dense_1", qv)
            except (ValueError, RuntimeError) as e:  # a render/matching error fails this frame, not the process
                st = StageEstimate("dense_1", None, 0, 0, f"{type(e).__name__}: {e}")
            dense.append(st)
            timings["dense"] = _ms(td) - t_feat
            if st.T_cam_world is not None:
                fb_m, fb_deg = (float(x) for x in pose_errors(st.T_cam_world, T_pred))
                if fb_m > limit_m or fb_deg > limit_deg:
                    # refused whatever the photometric stage would make of it: no render there (a pose far off
                    # would page the map around it in on demand, evicting the cells the flight needs)
                    why = (f"tracking gate: the dense fallback moved {fb_m:.2f} m / {fb_deg:.2f} deg from the "
                           f"prediction (motion allows {limit_m:.2f} m / {limit_deg:.2f} deg)")
                    return out(UNRELIABLE, why, dense=dense, photo=photo), fb_m, fb_deg
                photo, q2b, q3b = run_photometric(st.T_cam_world)
                p2, p3 = (q2b, q3b) if photo.T_cam_world is not None else (q2, q3)
    final = photo if photo.T_cam_world is not None else None
    if final is None and dense and dense[-1].T_cam_world is not None:
        final = dense[-1]
    if final is None or final.T_cam_world is None:
        why = photo.reason or "photometric stage produced no pose"
        if dense:
            why += f"; dense fallback: {dense[-1].reason or 'no pose'}"
        return out(UNRELIABLE, f"tracking failed: {why}", dense=dense, photo=photo), None, None
    T = final.T_cam_world
    dt_m, dr_deg = pose_errors(T, T_pred)
    dt_m, dr_deg = float(dt_m), float(dr_deg)
    if dt_m > limit_m or dr_deg > limit_deg:
        return out(UNRELIABLE, f"tracking gate: moved {dt_m:.2f} m / {dr_deg:.2f} deg from the prediction (motion "
                               f"allows {limit_m:.2f} m / {limit_deg:.2f} deg)", dense=dense, photo=photo), dt_m, dr_deg
    min_inl = max(tc.min_inliers, 4)
    ratio = final.num_inliers / max(final.num_matches, 1)
    if final.num_inliers < min_inl or ratio < tc.min_inlier_ratio:
        why = (f"tracking gate: {final.num_inliers} inliers of {final.num_matches} matches (need {min_inl} and "
               f"{100 * tc.min_inlier_ratio:.0f} %)")
        return out(UNRELIABLE, why, dense=dense, photo=photo), dt_m, dr_deg
    g = cfg.gate
    cov = None
    gsd = localizer.gsd_at(T, cam)
    if p2 is not None and len(p2) >= 4:
        cov = pose_covariance(T, p2, p3, cam, pixel_sigma_floor=g.pixel_sigma_floor,
                              position_sigma_floor_m=g.position_sigma_floor_m,
                              rotation_sigma_floor_deg=g.rotation_sigma_floor_deg)
        cov = calibrated_covariance(cov, gsd, "tracking", cfg.covariance)
    conf = pose_confidence(final.num_inliers, final.num_matches, min_inl, g.confidence_count_scale)
    conf *= covariance_confidence(cov, gsd)
    reason = (f"tracked: {final.name} {final.num_inliers}/{final.num_matches} inliers, corrected the prediction by "
              f"{dt_m:.2f} m / {dr_deg:.2f} deg")
    return out(VALID, reason, T, dense, photo, float(conf), cov), dt_m, dr_deg


class Tracker:
    """The state machine around one Localizer (see the module docstring). Thread-safe: ``track`` and
    ``relocalize`` may run in different threads (the node runs the cold path beside the tracking path).

    Frame by frame, synchronously: ``process(image, camera, stamp_ns)``. The pieces, for callers that run the
    cold path elsewhere: ``predict`` → ``track`` while TRACKING; ``relocalize`` (cold) otherwise; ``verify``
    with a cold result of a frame that was tracked.
    """

    def __init__(self, localizer, prefetch: PrefetchConfig | None = None) -> None:
        """prefetch: background map paging (default ``PrefetchConfig()``, on; ``PrefetchConfig(enabled=False)``
        turns it off)."""
        self.localizer = localizer
        self.config: TrackingConfig = localizer.config.tracking
        self.prefetch = prefetch if prefetch is not None else PrefetchConfig()
        self.motion = MotionModel(self.config.max_prediction_s)
        self.state = INITIALIZING
        self.reset_counter = 0
        self.failures = 0
        self.frames_since_reset = 0
        self.transitions: list[tuple[int, str, str]] = []  # (stamp_ns, new state, why)
        self._lock = threading.RLock()
        self._last_verify_request_ns: int | None = None
        self._tracked: dict[int, np.ndarray] = {}  # stamp -> tracked pose, for verification (bounded)
        self._last_valid: tuple[int, np.ndarray] | None = None  # (stamp, T_cam_world): the cold path's heading hint

    # ------------------------------------------------------------------------------------------------ state
    def _set_state(self, stamp_ns: int, state: str, why: str) -> None:
        if state != self.state:
            self.state = state
            self.transitions.append((int(stamp_ns), state, why))
            del self.transitions[:-100]

    def reset(self, stamp_ns: int, why: str) -> None:
        """Forget the pose (LOST): the next frames go to cold relocalization."""
        with self._lock:
            self.motion.reset()
            self.failures = 0
            self._tracked.clear()
            self._last_valid = None  # a pose the verifier contradicted is no hint
            self._set_state(stamp_ns, LOST, why)

    def predict(self, stamp_ns: int, odometry=None) -> np.ndarray | None:
        """The predicted pose at ``stamp_ns`` while TRACKING, else None (see MotionModel.predict)."""
        with self._lock:
            if self.state != TRACKING:
                return None
            T = self.motion.predict(stamp_ns, odometry)
            if T is None:
                self._set_state(stamp_ns, LOST, f"last pose older than {self.config.max_prediction_s:g} s")
            return T

    # ----------------------------------------------------------------------------------------------- paging
    def predicted_cells(self, stamp_ns: int, camera) -> list[int]:
        """Map cells in view from the poses predicted over the prefetch horizon after ``stamp_ns`` (the stamp of
        the last valid pose), nearest in time first; [] without a pose."""
        store = self.localizer.map_store
        horizon = self.prefetch.horizon_s
        with self._lock:
            poses = [self.motion.predict(int(stamp_ns + k * horizon / self.prefetch.steps * 1e9),
                                         max_age_s=horizon + 1e-6) for k in range(self.prefetch.steps + 1)]
        ids: dict[int, None] = {}
        for T in poses:
            if T is not None:
                ids.update(dict.fromkeys(store.cells_in_view(camera, T)))
        return list(ids)

    def _prefetch_ahead(self, stamp_ns: int, camera) -> None:
        store = self.localizer.map_store
        if not self.prefetch.enabled or not hasattr(store, "prefetch"):
            return
        store.prefetch(self.predicted_cells(stamp_ns, camera))

    def close(self) -> None:
        """Withdraw this tracker's prefetch request (the store, which others may share, stays open)."""
        store = self.localizer.map_store
        if self.prefetch.enabled and hasattr(store, "prefetch") and not getattr(store, "_closed", False):
            store.prefetch([])

    # --------------------------------------------------------------------------------------------- tracking
    def track(self, image_rgb: np.ndarray, camera, stamp_ns: int, T_pred: np.ndarray) -> TrackedFrame:
        """Track one frame from ``T_pred`` (from ``predict``) and update the state."""
        last = self.motion.last_stamp_ns
        dt = 0.0 if last is None else max(0.0, (stamp_ns - last) * 1e-9)
        result, dm, dd = track_frame(self.localizer, image_rgb, camera, T_pred, dt, self.motion.has_velocity)
        with self._lock:
            if self.state != TRACKING:  # reset by the verifier while this frame was being tracked
                result = LocalizationResult(UNRELIABLE, f"tracker reset while tracking this frame: "
                                            f"{self.transitions[-1][2] if self.transitions else ''}",
                                            result.T_cam_world, result.sparse, result.dense, result.timings_ms,
                                            0.0, result.covariance, result.photometric)
            elif result.status == VALID and result.T_cam_world is not None:  # a valid result carries a pose
                self.failures = 0
                self.frames_since_reset += 1
                if self.frames_since_reset <= self.config.warmup_frames:
                    result.confidence *= 0.5
                self.motion.update(stamp_ns, result.T_cam_world)
                self._tracked[int(stamp_ns)] = result.T_cam_world.copy()
                self._last_valid = (int(stamp_ns), result.T_cam_world.copy())
                while len(self._tracked) > 64:
                    self._tracked.pop(next(iter(self._tracked)))
            else:
                self.failures += 1
                if self.failures >= self.config.lost_after:
                    self.motion.reset()
                    self._set_state(stamp_ns, LOST, f"{self.failures} frames failed tracking: {result.reason}")
            frame = TrackedFrame(result, self.state, "track", self.reset_counter, dm, dd)
        if frame.result.status == VALID and frame.state == TRACKING:
            self._prefetch_ahead(stamp_ns, camera)
        return frame

    def relocalize(self, image_rgb: np.ndarray, camera, stamp_ns: int, prior=None,
                   catch_up: Callable[[int], list] | None = None) -> TrackedFrame:
        """Cold relocalization of one frame; a valid pose (re)starts tracking from it.

        catch_up(after_stamp_ns) -> [(stamp_ns, image, camera), ...] in stamp order: the frames that arrived
        after ``after_stamp_ns`` (the caller buffers them while the cold path runs, which takes seconds). The
        tracker tracks through them, ``catch_up_step_s`` apart, up to the newest, before it declares TRACKING:
        the present is then predicted from a pose a fraction of a second old, not seconds old. A catch-up frame
        that fails tracking leaves the tracker LOST (the cold pose itself stays valid: it passed the gate)."""
        with self._lock:
            if self.state == LOST:
                self._set_state(stamp_ns, INITIALIZING, "cold relocalization")
            if prior is None:
                prior = self._heading_hint(stamp_ns)
        result = self.localizer.localize(image_rgb, camera, prior)
        with self._lock:
            if result.status == VALID and result.T_cam_world is not None:
                self._last_valid = (int(stamp_ns), result.T_cam_world.copy())
            newer = self.motion.last_stamp_ns
            start = (result.status == VALID and result.T_cam_world is not None and self.state != TRACKING
                     and (newer is None or stamp_ns > newer))
            if start:
                self.motion.reset()
                self.motion.update(stamp_ns, result.T_cam_world)
                self.failures = 0
                self.frames_since_reset = 0
                result.confidence *= 0.5  # one pose, no motion yet: the first poses count less
        if not start:
            return TrackedFrame(result, self.state, "cold", self.reset_counter)
        why = self._catch_up(stamp_ns, catch_up) if catch_up is not None else ""
        with self._lock:
            if why:
                self.motion.reset()
                self._set_state(stamp_ns, LOST, why)
            else:
                self.reset_counter += 1
                self._set_state(stamp_ns, TRACKING, "cold relocalization valid")
            frame = TrackedFrame(result, self.state, "cold", self.reset_counter)
            last = self.motion.last_stamp_ns
        if frame.state == TRACKING and last is not None:
            self._prefetch_ahead(last, camera)
        return frame

    def _heading_hint(self, stamp_ns: int) -> PosePrior | None:
        """The last valid pose as a heading-only prior (no landmark radius) when it is at most heading_hint_s
        old; the sparse stage tries its heading first and searches all candidates when it explains too little."""
        last, max_age_s = self._last_valid, self.config.heading_hint_s
        if last is None or max_age_s <= 0 or abs(stamp_ns - last[0]) > max_age_s * 1e9:
            return None
        return PosePrior(T_cam_world=last[1], radius_m=0.0)

    def start_from_pose(self, stamp_ns: int, T_cam_world: np.ndarray, camera=None, why: str = "known pose") -> None:
        """(Re)start tracking from a pose known by other means than a cold relocalization (a surveyed take-off
        pose, an external fix): TRACKING from ``T_cam_world`` [4, 4] at ``stamp_ns``, reset_counter incremented as
        after a cold start. With ``camera``, the cells ahead are prefetched at once."""
        T = np.asarray(T_cam_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"start_from_pose: T_cam_world must be a finite 4x4 matrix, got shape {T.shape}")
        with self._lock:
            self.motion.reset()
            self.motion.update(stamp_ns, T)
            self.failures = 0
            self.frames_since_reset = 0
            self._tracked.clear()
            self.reset_counter += 1
            self._set_state(stamp_ns, TRACKING, why)
        if camera is not None:
            self._prefetch_ahead(stamp_ns, camera)

    def _catch_up(self, stamp_ns: int, frames_after: Callable[[int], list]) -> str:
        """Track from the cold pose at ``stamp_ns`` through the frames that came since (see relocalize). A step is
        at least ``catch_up_step_s``, 1.5× the measured time of a tracking step and a third of the lag to the
        newest frame ahead, at most ``catch_up_max_step_s`` and twice the last step that succeeded, so the lag
        shrinks on every step and the steps grow back gradually after a short one. The first step, with no
        velocity yet, is the shortest. A step that fails the tracking gate is retried from the same pose at half
        the length (a turn or an acceleration the constant-velocity prediction missed), down to
        ``catch_up_step_s``; every try passes the gate on its own. -> "" when caught up, else why not."""
        cfg = self.config
        last, cost_s, last_ok_s = int(stamp_ns), 0.0, cfg.catch_up_max_step_s
        step_s: float | None = None  # set to the retry length after a failed step
        failed_at: int | None = None  # the frame a failed step reached: its retry takes an earlier one
        failed_reason = ""
        for _step in range(cfg.catch_up_max_steps):
            frames = [f for f in frames_after(last) if f[0] > last and (failed_at is None or f[0] < failed_at)]
            if not frames:
                return "" if failed_at is None else f"catch-up after the cold pose failed: {failed_reason}"
            if step_s is None:
                # a third of the remaining lag shrinks it geometrically; 1.5x the cost of a step keeps the catch-up
                # faster than real time when the lag is small
                lag_s = (frames[-1][0] - last) * 1e-9
                step_s = min(max(1.5 * cost_s, lag_s / 3.0), cfg.catch_up_max_step_s, 2.0 * last_ok_s)
                step_s = max(step_s, cfg.catch_up_step_s)
                if not self.motion.has_velocity:
                    # No velocity yet: the prediction is the cold pose itself, right only over a short step (at
                    # 8 m/s a third of a 9 s lag is 24 m off, beyond what the alignment pulls in); the velocity it
                    # gives carries the longer steps after it.
                    step_s = cfg.catch_up_step_s
            target = last + int(step_s * 1e9)
            s, image, camera = next((f for f in frames if f[0] >= target), frames[-1])
            # a step may have to bridge a gap (frames a busy process never received): up to catch_up_max_gap_s,
            # gated by what the motion allows over it
            T_pred = self.motion.predict(s, max_age_s=cfg.catch_up_max_gap_s)
            if T_pred is None:
                return f"catch-up: no prediction {(s - last) * 1e-9:.2f} s after the last pose"
            t0 = time.perf_counter()
            r, _, _ = track_frame(self.localizer, image, camera, T_pred, (s - last) * 1e-9, self.motion.has_velocity)
            dt = time.perf_counter() - t0
            cost_s = dt if cost_s == 0.0 else 0.5 * (cost_s + dt)
            taken_s = (s - last) * 1e-9
            if r.status != VALID or r.T_cam_world is None:
                if taken_s <= cfg.catch_up_step_s * 1.001 or s == frames[0][0]:
                    return f"catch-up after the cold pose failed: {r.reason}"
                # retry from the same pose on an earlier frame, half as far
                step_s, failed_at, failed_reason = max(0.5 * taken_s, cfg.catch_up_step_s), s, r.reason
                continue
            self.motion.update(s, r.T_cam_world)
            last, last_ok_s, step_s, failed_at = s, taken_s, None, None
        return f"catch-up did not reach the newest frame in {cfg.catch_up_max_steps} steps"

    def process(self, image_rgb: np.ndarray, camera, stamp_ns: int, prior=None, odometry=None) -> TrackedFrame:
        """One frame, synchronously: tracked while TRACKING, cold otherwise (a frame whose tracking fails is not
        relocalized cold in the same call; the next frames are, once LOST)."""
        T_pred = self.predict(stamp_ns, odometry)
        if T_pred is not None:
            return self.track(image_rgb, camera, stamp_ns, T_pred)
        return self.relocalize(image_rgb, camera, stamp_ns, prior)

    # ----------------------------------------------------------------------------------------- verification
    def wants_verification(self, stamp_ns: int) -> bool:
        """True when a tracked frame at ``stamp_ns`` should be verified by a cold relocalization now."""
        with self._lock:
            if self.state != TRACKING or int(stamp_ns) not in self._tracked:
                return False
            last = self._last_verify_request_ns
            if last is not None and (stamp_ns - last) * 1e-9 < self.config.verify_period_s:
                return False
            self._last_verify_request_ns = int(stamp_ns)
            return True

    def verify(self, stamp_ns: int, cold: LocalizationResult) -> str:
        """Compare a cold relocalization of the tracked frame ``stamp_ns`` with its tracked pose. -> "" when they
        agree (or the cold pose is not valid: no evidence), else the reason the tracker was reset."""
        with self._lock:
            T_tr = self._tracked.get(int(stamp_ns))
            if T_tr is None or cold.status != VALID or cold.T_cam_world is None or self.state != TRACKING:
                return ""
            cam_c = camera_center(T_tr)
            ground = float(np.median(self.localizer.landmark_positions[:, 2]))
            fx = self.localizer.map_fine_fx or 1.0
            gsd = max(abs(cam_c[2] - ground), 1.0) / fx
            dt_m, dr_deg = (float(x) for x in pose_errors(cold.T_cam_world, T_tr))
            if dt_m <= self.config.verify_max_gsd * gsd and dr_deg <= self.config.verify_max_deg:
                return ""
            why = (f"verifier: the cold relocalization is {dt_m:.2f} m / {dr_deg:.2f} deg from the tracked pose "
                   f"(limits {self.config.verify_max_gsd * gsd:.2f} m / {self.config.verify_max_deg} deg)")
            self.reset(stamp_ns, why)
            return why


__all__ = ["INITIALIZING", "LOST", "STATES", "TRACKING", "MotionModel", "PrefetchConfig", "TrackedFrame", "Tracker",
           "TrackingConfig", "track_frame"]
