"""A flight streamed in real time through the node graph, as a camera driver would publish it, with a MAVLink
stand-in autopilot at the other end of the bridge: what the tracker delivers to an EKF, measured.

- ``continuous_flight``: a camera trajectory over a synthetic scene at a camera rate (racetrack at constant speed,
  heading along track) with the events a flight has: a fast 90° yaw turn, a blind segment (over-exposed images),
  a kidnap (the pose jumps by ``kidnap_m``).
- ``render_flight``: its images, ray cast from the scene's terrain and texture (not from the map), cached.
- ``stream_flight``: the stack (map_server, tracker, mavlink_bridge) in this process, a probe node publishing each
  frame at its wall-clock time with that time as the stamp, a pymavlink listener on loopback as the autopilot.
  Every validity record and every ODOMETRY is kept with its arrival time.
- ``summarize_stream``: rate, intervals between poses the autopilot received, capture -> MAVLink latency, the
  share of intervals PX4 (< 200 ms) and ArduPilot (< 250 ms) fuse, accuracy against ground truth, valid-but-wrong
  poses, re-acquisition after the events, state transitions, confidence vs error (Spearman ρ).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hi2gsloc_ros.geometry.poses import pose_errors
from hi2gsloc_ros.localize.gate import CONFIDENCE_RADIUS_DEG, CONFIDENCE_RADIUS_GSD

NS = 1_000_000_000
WRONG_GSD, WRONG_DEG = 20.0, 5.0  # a valid pose farther off than this is "valid but wrong" (bench_localizer's)


@dataclass
class FlightEvent:
    kind: str  # "yaw_turn" | "blind" | "kidnap"
    start_s: float
    end_s: float


@dataclass
class Flight:
    """poses: [N] T_cam_world [4, 4]; times_s: [N] from the start; blind: [N] bool (over-exposed frames)."""

    rate_hz: float
    poses: list[np.ndarray]
    times_s: np.ndarray
    blind: np.ndarray
    events: list[FlightEvent] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.poses)


def continuous_flight(terrain, extent, altitude: float, tilt_deg: float, rate_hz: float, duration_s: float,
                      speed_mps: float = 8.0, events: bool = True, kidnap_m: float = 200.0, seed: int = 0) -> Flight:
    """A racetrack over the central part of ``extent`` (x0, y0, x1, y1) at ``altitude`` above the terrain, heading
    along track. With ``events``: a 90° yaw turn in 2 s at 20 % of the flight, 3 s blind at 45 %, and at 70 % a
    jump of ``kidnap_m`` (to the point of the track that far away, or the farthest one)."""
    from hi2gsloc_ros.synthetic.flight import view_pose

    x0, y0, x1, y1 = extent
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    ax, ay = 0.3 * (x1 - x0), 0.3 * (y1 - y0)  # ellipse semi-axes: the footprint stays over the map
    n = int(round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    perimeter = math.pi * (3 * (ax + ay) - math.sqrt((3 * ax + ay) * (ax + 3 * ay)))
    phase = 2 * math.pi * speed_mps * t / perimeter + np.random.default_rng(seed).uniform(0, 2 * math.pi)
    ev: list[FlightEvent] = []
    yaw_extra = np.zeros(n)
    blind = np.zeros(n, bool)
    if events:
        t_turn, t_blind, t_kid = 0.2 * duration_s, 0.45 * duration_s, 0.7 * duration_s
        yaw_extra = np.clip((t - t_turn) / 2.0, 0.0, 1.0) * 90.0
        ev.append(FlightEvent("yaw_turn", t_turn, t_turn + 2.0))
        blind = (t >= t_blind) & (t < t_blind + 3.0)
        ev.append(FlightEvent("blind", t_blind, t_blind + 3.0))
        # the phase jump that moves the vehicle by kidnap_m along the chord (or the farthest point)
        k0 = int(np.searchsorted(t, t_kid))
        p0 = np.array([cx + ax * math.cos(phase[k0]), cy + ay * math.sin(phase[k0])])
        cand = phase[k0] + np.linspace(0.2, 2 * math.pi - 0.2, 720)
        d = np.hypot(cx + ax * np.cos(cand) - p0[0], cy + ay * np.sin(cand) - p0[1])
        best = cand[int(np.argmin(np.abs(d - kidnap_m)))] if d.max() >= kidnap_m else cand[int(np.argmax(d))]
        phase[k0:] += best - phase[k0]
        ev.append(FlightEvent("kidnap", t_kid, t_kid))
    poses = []
    for k in range(n):
        x, y = cx + ax * math.cos(phase[k]), cy + ay * math.sin(phase[k])
        track_yaw = math.degrees(math.atan2(ay * math.cos(phase[k]), -ax * math.sin(phase[k])))
        ground = float(terrain.height(np.array([x]), np.array([y]))[0])
        poses.append(view_pose(np.array([x, y, ground]), altitude, track_yaw + yaw_extra[k], tilt_deg))
    return Flight(rate_hz, poses, t, blind, ev)


def render_flight(world, camera, flight: Flight, cache: Path | None = None, supersample: int = 2) -> np.ndarray:
    """[N, H, W, 3] uint8 images of the flight (blind frames over-exposed: gain 6, clipped), cached in ``cache``
    (.npy) when given."""
    if cache is not None and cache.is_file():
        imgs = np.load(cache, mmap_mode="r")
        if imgs.shape[0] == len(flight):
            return imgs
    h, w = camera.height, camera.width
    imgs = np.empty((len(flight), h, w, 3), np.uint8)
    for k, T in enumerate(flight.poses):
        rgb = world.render(camera, T, supersample=supersample).rgb
        if flight.blind[k]:
            rgb = np.clip(rgb.astype(np.float32) * 6.0, 0, 255).astype(np.uint8)
        imgs[k] = rgb
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".tmp.npy")
        np.save(tmp, imgs)
        tmp.rename(cache)  # complete or absent, never half-written
    return imgs


@dataclass
class StreamResult:
    """stamps_ns [N] (capture = publish wall time); records: stamp -> (arrival ns, ValidityRecord); odometry:
    list of dicts (arrival_ns, time_usec, quality, reset_counter) as the stand-in autopilot received them;
    rss_mb: (start, end) of this process; bridge: the bridge's last stats."""

    stamps_ns: list[int]
    records: dict
    odometry: list[dict]
    rss_mb: tuple[float, float]
    duration_s: float
    bridge: dict = field(default_factory=dict)


class MavlinkListener:
    """A pymavlink endpoint on 127.0.0.1 standing in for the autopilot: counts what the bridge sends and answers
    with an autopilot HEARTBEAT (PX4, quadrotor) once per second, like a flight controller on the link would."""

    def __init__(self):
        from pymavlink import mavutil

        self.mavutil = mavutil
        # Port 0: the OS picks a free port, no race with other programs.
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="common", source_system=1,
                                               source_component=1)
        self.port = self.conn.port.getsockname()[1]
        self.counts: dict[str, int] = {}
        self.odometry: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        mav = self.mavutil.mavlink
        last_hb = 0.0
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is not None and msg.get_type() != "BAD_DATA":
                t = msg.get_type()
                self.counts[t] = self.counts.get(t, 0) + 1
                if t == "ODOMETRY":
                    self.odometry.append({"arrival_ns": time.time_ns(), "time_usec": msg.time_usec,
                                          "xyz": (msg.x, msg.y, msg.z),
                                          "frame_id": msg.frame_id, "quality": msg.quality,
                                          "reset_counter": msg.reset_counter})
            now = time.monotonic()
            if now - last_hb > 1.0 and getattr(self.conn, "last_address", None):
                self.conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0,
                                             mav.MAV_STATE_ACTIVE)
                last_hb = now

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    return float("nan")


def stream_flight(map_dir: Path, camera, images: np.ndarray, rate_hz: float, *, domain_id: int = 90,
                  profile: str = "px4", localizer: dict | None = None, loops: int = 1, settle_s: float = 8.0,
                  rss_every_s: float | None = None, tracker: dict | None = None) -> StreamResult:
    """Publish ``images`` [N, H, W, 3] at ``rate_hz`` in real time (``loops`` times: a soak) into the one-process
    stack with the MAVLink bridge sending to a pymavlink listener. ``camera``: the images' PinholeCamera."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import CameraInfo, Image

    from hi2gsloc_ros.formats.image_codec import encode_image_rgb8
    from hi2gsloc_ros.nodes.common import SENSOR_QOS, VALIDITY_QOS, spin_until
    from hi2gsloc_ros.nodes.conversions import ns_to_stamp, stamp_to_ns, validity_record_from_msg
    from hi2gsloc_ros.nodes.stack import Stack

    listener = MavlinkListener()
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    stack = Stack(None, context=ctx, params={
        "nodes": ["map_server", "tracker", "mavlink_bridge"],
        "/**": {"map_dir": str(map_dir), "localizer": localizer or {}},
        "mavlink_bridge": {"connection": f"udpout:127.0.0.1:{listener.port}", "profile": profile,
                           "jump_threshold_m": 50.0},
        **({"tracker": tracker} if tracker else {}),
    })
    probe = rclpy.create_node("stream_probe", context=ctx)
    records: dict[int, tuple[int, object]] = {}
    lock = threading.Lock()

    def on_validity(msg):
        arrival = time.time_ns()
        with lock:
            records[stamp_to_ns(msg.header.stamp)] = (arrival, validity_record_from_msg(msg))

    probe.create_subscription(DiagnosticArray, "/hi2gsloc/validity", on_validity, VALIDITY_QOS)
    img_pub = probe.create_publisher(Image, "/camera/image_raw", SENSOR_QOS)
    info_pub = probe.create_publisher(CameraInfo, "/camera/camera_info", SENSOR_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(probe)
    stop_spin = threading.Event()
    spin = threading.Thread(target=spin_until, args=(ex, stop_spin), daemon=True)
    stamps: list[int] = []
    rss_trace: list[tuple[float, float]] = []
    try:
        stack.start()
        spin.start()
        end = time.monotonic() + 10
        while img_pub.get_subscription_count() < 1 and time.monotonic() < end:
            time.sleep(0.05)
        encoded = [encode_image_rgb8(np.ascontiguousarray(im)) for im in images]
        h, w = images.shape[1:3]
        info = CameraInfo(width=int(w), height=int(h), distortion_model="plumb_bob", d=[0.0] * 5,
                          k=[camera.fx, 0.0, camera.cx - 0.5, 0.0, camera.fy, camera.cy - 0.5, 0.0, 0.0, 1.0],
                          r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                          p=[camera.fx, 0.0, camera.cx - 0.5, 0.0, 0.0, camera.fy, camera.cy - 0.5, 0.0, 0.0, 0.0,
                             1.0, 0.0])
        rss0 = _rss_mb()
        t0 = time.monotonic()
        n = len(images)
        last_rss = t0
        for k in range(n * loops):
            target = t0 + k / rate_hz
            while True:
                left = target - time.monotonic()
                if left <= 0:
                    break
                time.sleep(min(left, 0.005))
            stamp = time.time_ns()
            enc, step, data = encoded[k % n]
            msg = Image(height=int(h), width=int(w), encoding=enc, is_bigendian=0, step=step, data=data)
            msg.header.stamp = ns_to_stamp(stamp)
            msg.header.frame_id = "camera_optical"
            info.header = msg.header
            info_pub.publish(info)
            img_pub.publish(msg)
            stamps.append(stamp)
            if rss_every_s and time.monotonic() - last_rss >= rss_every_s:
                rss_trace.append((time.monotonic() - t0, _rss_mb()))
                last_rss = time.monotonic()
        duration = time.monotonic() - t0
        end = time.monotonic() + settle_s
        while time.monotonic() < end:
            with lock:
                if all(s in records for s in stamps):
                    break
            time.sleep(0.05)
        time.sleep(0.5)  # the last ODOMETRY on the loopback
        rss1 = _rss_mb()
        tracker_node = stack.nodes.get("tracker")
        tracker_transitions = list(tracker_node.tracker.transitions) if tracker_node and tracker_node.tracker else []
        bridge_node = stack.nodes.get("mavlink_bridge")
        bstats = {}
        if bridge_node is not None and getattr(bridge_node, "_bridge", None) is not None:
            s = bridge_node._bridge.stats()
            bstats = {"poses_sent": s.poses_sent, "dropped": dict(s.dropped), "max_age_ms": s.max_age_ms,
                      "reset_counter": s.reset_counter, "resets": s.resets}
    finally:
        stack.stop()
        stop_spin.set()
        if spin.is_alive():
            spin.join(5.0)
        ex.shutdown(timeout_sec=2.0)
        probe.destroy_node()
        rclpy.try_shutdown(context=ctx)
        listener.close()
    with lock:
        recs = dict(records)
    result = StreamResult(stamps, recs, list(listener.odometry), (rss0, rss1), duration, bstats)
    result.bridge["rss_trace_mb"] = rss_trace
    result.bridge["tracker_transitions"] = [(s, state, why[:160]) for s, state, why in tracker_transitions]
    return result


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 5:
        return None
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    if ra.std() == 0 or rb.std() == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def summarize_stream(res: StreamResult, flight: Flight, gsd_m: float, loops: int = 1) -> dict:
    """The figures of one streamed flight (see the module docstring). Ground truth of frame k is
    flight.poses[k % len(flight)]."""
    n = len(flight)
    stamps = res.stamps_ns
    gt = {s: flight.poses[k % n] for k, s in enumerate(stamps)}
    t_of = {s: flight.times_s[k % n] + (k // n) * n / flight.rate_hz for k, s in enumerate(stamps)}
    recs = res.records
    statuses = {"valid": 0, "unreliable": 0, "failed": 0, "missing": 0}
    modes: dict[str, int] = {}
    errs, confs, wrong = [], [], []
    for s in stamps:
        if s not in recs:
            statuses["missing"] += 1
            continue
        _arr, r = recs[s]
        statuses[r.status] += 1
        modes[f"{r.stage}:{r.status}"] = modes.get(f"{r.stage}:{r.status}", 0) + 1
        if r.status == "valid":
            te, ae = pose_errors(r.T_cam_world, gt[s])
            errs.append((te / gsd_m, ae))
            confs.append(r.confidence or 0.0)
            if te / gsd_m > WRONG_GSD or ae > WRONG_DEG:
                wrong.append({"t_s": round(t_of[s], 2), "te_gsd": round(te / gsd_m, 2), "ae_deg": round(ae, 2),
                              "stage": r.stage, "reason": r.reason})
    e = np.array(errs).reshape(-1, 2)
    # what the autopilot got: ODOMETRY in arrival order, with its capture stamp
    od = sorted(res.odometry, key=lambda m: m["arrival_ns"])
    cap = np.array([m["time_usec"] * 1000 for m in od], dtype=np.int64)
    arr = np.array([m["arrival_ns"] for m in od], dtype=np.int64)
    lat_ms = (arr - cap) / 1e6 if len(od) else np.array([])
    iv_ms = np.diff(cap) / 1e6 if len(cap) > 1 else np.array([])
    span_s = (cap[-1] - cap[0]) / 1e9 if len(cap) > 1 else 0.0
    # state transitions, in stamp order
    transitions = []
    prev = None
    for s in stamps:
        if s in recs and recs[s][1].tracking_state and recs[s][1].tracking_state != prev:
            prev = recs[s][1].tracking_state
            transitions.append((round(t_of[s], 2), prev))
    # re-acquisition after each event: cold relocalizations started from the event's end to the first valid pose
    reacq = []
    for ev in flight.events:
        if ev.kind == "yaw_turn":
            continue
        for loop in range(loops):
            off = loop * n / flight.rate_hz
            after = [s for s in stamps if t_of[s] >= ev.end_s + off and s in recs]
            first_valid = next((s for s in after if recs[s][1].status == "valid"
                                and pose_errors(recs[s][1].T_cam_world, gt[s])[0] / gsd_m <= WRONG_GSD), None)
            if first_valid is None:
                reacq.append({"event": ev.kind, "loop": loop, "reacquired": False})
                continue
            colds = [s for s in after if s <= first_valid and recs[s][1].stage == "cold"]
            reacq.append({"event": ev.kind, "loop": loop, "reacquired": True,
                          "after_s": round(t_of[first_valid] - ev.end_s - off, 2),
                          "cold_relocalizations": len(colds)})
    cold_latency_s = [round((recs[s][0] - s) / 1e9, 2) for s in stamps if s in recs and recs[s][1].stage == "cold"]
    # sustained rate: poses the autopilot got per 1 s window, over the windows the tracker spent TRACKING throughout
    t0 = stamps[0] if stamps else 0
    state_at = [((s - t0) / 1e9, recs[s][1].tracking_state) for s in stamps if s in recs]
    windows, tracked_windows = [], []
    if len(cap):
        for w0 in np.arange(0.0, (stamps[-1] - t0) / 1e9 - 1.0, 1.0):
            n_w = int(np.sum((cap >= t0 + w0 * 1e9) & (cap < t0 + (w0 + 1.0) * 1e9)))
            windows.append(n_w)
            in_w = [st for ts, st in state_at if w0 <= ts < w0 + 1.0]
            if in_w and all(st == "tracking" for st in in_w):
                tracked_windows.append(n_w)
    raw = {"odometry": [[round((c - t0) / 1e9, 4), round((a_ - t0) / 1e9, 4), m["quality"], m["reset_counter"]]
                        for c, a_, m in zip(cap, arr, od)],
           "records": [[round((s - t0) / 1e9, 3), recs[s][1].status, recs[s][1].stage, recs[s][1].tracking_state]
                       for s in stamps if s in recs]}
    # confidence vs error: ρ < 0 means higher confidence goes with lower error; and calibration: the confidence is
    # P(within CONFIDENCE_RADIUS_GSD and _DEG) under the covariance, so its mean should match the share observed
    rho = _spearman(np.array(confs), e[:, 0]) if len(e) else None
    within = (e[:, 0] <= CONFIDENCE_RADIUS_GSD) & (e[:, 1] <= CONFIDENCE_RADIUS_DEG) if len(e) else np.zeros(0, bool)
    return {
        "frames": len(stamps), "duration_s": round(res.duration_s, 1), "camera_hz": flight.rate_hz,
        "statuses": statuses, "modes": modes,
        "pose_rate_hz": round(len(od) / span_s, 2) if span_s else 0.0,
        "sustained_rate_hz": float(np.median(tracked_windows)) if tracked_windows else None,
        "share_time_tracking": round(len(tracked_windows) / len(windows), 3) if windows else None,
        "valid_rate_hz": round(statuses["valid"] / res.duration_s, 2) if res.duration_s else 0.0,
        "interval_ms_p50": _pct(iv_ms, 50), "interval_ms_p90": _pct(iv_ms, 90),
        "share_intervals_lt_200ms": _share(iv_ms, 200.0), "share_intervals_lt_250ms": _share(iv_ms, 250.0),
        "latency_ms_p50": _pct(lat_ms, 50), "latency_ms_p90": _pct(lat_ms, 90), "latency_ms_max": _pct(lat_ms, 100),
        "odometry_received": len(od),
        "median_te_gsd": _pct(e[:, 0], 50) if len(e) else None, "p90_te_gsd": _pct(e[:, 0], 90) if len(e) else None,
        "median_ae_deg": _pct(e[:, 1], 50) if len(e) else None,
        "valid_but_wrong": len(wrong), "wrong": wrong[:10],
        "reacquisition": reacq, "transitions": transitions[:40], "cold_latency_s": cold_latency_s[:20],
        "confidence_error_spearman": None if rho is None else round(rho, 3),
        "confidence_mean": round(float(np.mean(confs)), 3) if confs else None,
        "share_within_confidence_radius": round(float(np.mean(within)), 3) if len(within) else None,
        "rss_mb_start": round(res.rss_mb[0], 1), "rss_mb_end": round(res.rss_mb[1], 1),
        "bridge": {k: v for k, v in res.bridge.items() if k not in ("rss_trace_mb", "tracker_transitions")},
        "tracker_transitions": [(round((s - stamps[0]) / 1e9, 2), state, why)
                                for s, state, why in res.bridge.get("tracker_transitions", [])][:40],
        "rss_trace_mb": [(round(a, 1), round(b, 1)) for a, b in res.bridge.get("rss_trace_mb", [])],
        "raw": raw,
    }


def _pct(v: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(v, q)), 2) if len(v) else None


def _share(v: np.ndarray, limit: float) -> float | None:
    return round(float(np.mean(v < limit)), 3) if len(v) else None


__all__ = ["Flight", "FlightEvent", "MavlinkListener", "StreamResult", "continuous_flight", "render_flight",
           "stream_flight", "summarize_stream"]
