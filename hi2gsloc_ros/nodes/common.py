"""Node-side plumbing shared by the hi2gsloc nodes: QoS profiles, declared parameters with ranges, a hand-written
approximate-time buffer (message_filters is not available as a wheel), a newest-only worker thread, stage
statistics, a 1 Hz /diagnostics reporter (diagnostic_updater is not available either), the in-process resources
the one-process stack shares, and the standalone ``main`` runner.

Nothing here runs an algorithm: the nodes translate messages to core types and back.
"""

from __future__ import annotations

import collections
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from hi2gsloc_ros.nodes.conversions import OK, camera_info_key, diagnostic_status, stamp_to_ns

T = TypeVar("T")

# ---------------------------------------------------------------------------------------------------- QoS
# INTERFACES.md topic table. Camera topics are best effort (what drivers publish); our outputs are reliable so a
# late subscriber on a loaded link sees every validity record.
SENSOR_QOS = qos_profile_sensor_data


def reliable_qos(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


# Latched: a late subscriber gets the last message; both ends must be transient local (ROS_MAVLINK.md).
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
POSE_QOS = reliable_qos(10)
VALIDITY_QOS = reliable_qos(50)
DIAGNOSTICS_QOS = reliable_qos(10)

DEFAULT_TOPICS = {
    "image": "/camera/image_raw",
    "camera_info": "/camera/camera_info",
    "initial_pose": "/hi2gsloc/initial_pose",
    "sparse_status": "/hi2gsloc/sparse_status",
    "pose": "/hi2gsloc/pose",
    "validity": "/hi2gsloc/validity",
    "map_info": "/hi2gsloc/map_info",
    "prior": "/hi2gsloc/prior",
    "prior_fix": "/hi2gsloc/prior_fix",
    "diagnostics": "/diagnostics",
}


# ------------------------------------------------------------------------------------------------ parameters
@dataclass(frozen=True)
class Param:
    """One declared parameter: name, default (its type fixes the parameter type), description, optional range
    (lo, hi[, step]) for ints and floats; read_only ones only take values at start-up."""

    name: str
    default: Any
    description: str
    range: tuple | None = None
    read_only: bool = True


def declare_params(node, params: Iterable[Param]) -> dict[str, Any]:
    """Declare every parameter with a ParameterDescriptor (description + range) and return their values.

    Values from --params-file / the stack's overrides are validated against the range by rclpy; a value out of
    range raises at declaration, which fails the node's construction with rclpy's message naming the parameter.
    """
    out: dict[str, Any] = {}
    for p in params:
        d = ParameterDescriptor(description=p.description, read_only=p.read_only)
        if p.range is not None:
            lo, hi = p.range[0], p.range[1]
            step = p.range[2] if len(p.range) > 2 else 0
            if isinstance(p.default, bool):
                raise TypeError(f"parameter {p.name}: bools take no range")
            if isinstance(p.default, int):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=int(step))]
            else:
                d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                             step=float(step))]
            d.additional_constraints = f"range [{lo}, {hi}]"
        node.declare_parameter(p.name, p.default, d)
        out[p.name] = node.get_parameter(p.name).value
    return out


def topic_params(*keys: str) -> list[Param]:
    return [Param(f"topics.{k}", DEFAULT_TOPICS[k], f"topic name for {k} (default {DEFAULT_TOPICS[k]})")
            for k in keys]


# ---------------------------------------------------------------------------------------- stamp pairing
class StampBuffer(Generic[T]):
    """Bounded, thread-safe buffer of items keyed by stamp (ns) for approximate-time pairing.

    ``put`` evicts the oldest item beyond ``capacity`` and returns the evicted (stamp, item) pairs so the caller
    can account for them; ``pop_nearest`` removes and returns the item whose stamp is nearest within ``slop_ns``.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError("StampBuffer capacity must be >= 1")
        self.capacity = int(capacity)
        self._items: collections.OrderedDict[int, T] = collections.OrderedDict()
        self._lock = threading.Lock()

    def put(self, stamp_ns: int, item: T) -> list[tuple[int, T]]:
        evicted = []
        with self._lock:
            self._items[int(stamp_ns)] = item
            while len(self._items) > self.capacity:
                evicted.append(self._items.popitem(last=False))
        return evicted

    def pop_nearest(self, stamp_ns: int, slop_ns: int) -> tuple[int, T] | None:
        with self._lock:
            if not self._items:
                return None
            best = min(self._items, key=lambda s: abs(s - stamp_ns))
            if abs(best - stamp_ns) > slop_ns:
                return None
            return best, self._items.pop(best)

    def nearest(self, stamp_ns: int, slop_ns: int) -> tuple[int, T] | None:
        """The (stamp, item) nearest to ``stamp_ns`` within ``slop_ns``, left in the buffer; None if none."""
        with self._lock:
            if not self._items:
                return None
            best = min(self._items, key=lambda s: abs(s - stamp_ns))
            return None if abs(best - stamp_ns) > slop_ns else (best, self._items[best])

    def pop_older_than(self, stamp_ns: int) -> list[tuple[int, T]]:
        with self._lock:
            old = [s for s in self._items if s < stamp_ns]
            return [(s, self._items.pop(s)) for s in old]

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


class CameraInfoCache:
    """Camera infos for pairing with images. Drivers either publish an info per image (same stamp) or once
    (latched); both work: an image takes the info nearest in stamp within ``slop``; if none is that close but the
    calibration never changed, the single known calibration is reused (it is the camera's, whatever its stamp).
    When calibrations changed, an image with no info within slop gets the latest info stamped before it
    (sample and hold), so an image is never paired with a calibration published after it."""

    def __init__(self, history: int = 16):
        self._versions: collections.deque = collections.deque(maxlen=history)  # (stamp_ns, key, msg)
        self._distinct = 0
        self._lock = threading.Lock()

    def put(self, msg) -> None:
        key = camera_info_key(msg)
        s = stamp_to_ns(msg.header.stamp)
        with self._lock:
            if not self._versions or self._versions[-1][1] != key:
                self._distinct += 1
            self._versions.append((s, key, msg))

    @property
    def changed(self) -> bool:
        return self._distinct > 1

    def lookup(self, stamp_ns: int, slop_ns: int):
        with self._lock:
            if not self._versions:
                return None
            s, _, msg = min(self._versions, key=lambda v: abs(v[0] - stamp_ns))
            if abs(s - stamp_ns) <= slop_ns or self._distinct == 1:
                return msg
            before = [v for v in self._versions if v[0] <= stamp_ns]
            return before[-1][2] if before else None

    def clear(self) -> None:
        with self._lock:
            self._versions.clear()
            self._distinct = 0


# ---------------------------------------------------------------------------------------- worker thread
class LatestOnlyWorker(Generic[T]):
    """One worker thread with a one-slot queue: processing always takes the newest submitted item.

    Subscription callbacks only ``submit``; a new item replaces a pending one, and ``submit`` returns the
    replaced (stale) item so the node can count the drop and publish its validity record. The handler's
    exceptions are passed to ``on_error`` and never end the thread. ``try_submit`` is ``submit`` that returns
    (accepted, replaced) instead of raising once the worker is stopped (a callback racing with cleanup).
    """

    def __init__(self, name: str, handler: Callable[[T], None], on_error: Callable[[T, BaseException], None]):
        self._handler = handler
        self._on_error = on_error
        self._pending: T | None = None
        self._has_pending = False
        self._cv = threading.Condition()
        self._stop = False
        self.busy = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: T) -> T | None:
        with self._cv:
            if self._stop:
                raise RuntimeError("worker is stopped")
            dropped = self._pending if self._has_pending else None
            self._pending, self._has_pending = item, True
            self._cv.notify()
        return dropped

    def try_submit(self, item: T) -> tuple[bool, T | None]:
        try:
            return True, self.submit(item)
        except RuntimeError:
            return False, None

    def take_pending(self) -> T | None:
        """Remove and return the pending item (e.g. on deactivate, to account for it)."""
        with self._cv:
            item = self._pending if self._has_pending else None
            self._pending, self._has_pending = None, False
            return item

    def idle(self) -> bool:
        with self._cv:
            return not self._has_pending and not self.busy

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._has_pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                item, self._pending, self._has_pending = self._pending, None, False
                self.busy = True
            try:
                self._handler(item)
            except BaseException as e:  # noqa: BLE001 - a failed image must not end localization
                try:
                    self._on_error(item, e)
                except Exception:  # noqa: BLE001
                    pass
            finally:
                with self._cv:
                    self.busy = False
                    self._cv.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cv:
            while self._has_pending or self.busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def stop(self, timeout: float = 30.0) -> T | None:
        """Stop after the current item (which finishes: a half-done pose is never published); returns the
        pending item that will not be processed."""
        with self._cv:
            self._stop = True
            item = self._pending if self._has_pending else None
            self._pending, self._has_pending = None, False
            self._cv.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        return item


# ------------------------------------------------------------------------------------------------ statistics
class StageStats:
    """Counters, event rates and per-stage latencies over a sliding window, for /diagnostics."""

    def __init__(self, window_s: float = 10.0, max_samples: int = 512):
        self.window_s = float(window_s)
        self.counts: collections.Counter = collections.Counter()
        self._events: dict[str, collections.deque] = collections.defaultdict(
            lambda: collections.deque(maxlen=max_samples))
        self._lat: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=max_samples))
        self._lock = threading.Lock()
        self.last_status = ""
        self.last_reason = ""
        self.last_level = OK

    def count(self, what: str, n: int = 1) -> None:
        with self._lock:
            self.counts[what] += n
            self._events[what].append(time.monotonic())

    def latency(self, stage: str, ms: float) -> None:
        with self._lock:
            self._lat[stage].append((time.monotonic(), float(ms)))

    def set_last(self, status: str, reason: str, level: bytes) -> None:
        with self._lock:
            self.last_status, self.last_reason, self.last_level = status, reason, level

    def rate_hz(self, what: str) -> float:
        now = time.monotonic()
        with self._lock:
            ev = [t for t in self._events.get(what, ()) if now - t <= self.window_s]
        return len(ev) / self.window_s

    def latency_summary(self) -> dict[str, float]:
        now = time.monotonic()
        out: dict[str, float] = {}
        with self._lock:
            items = {k: [v for t, v in d if now - t <= self.window_s] for k, d in self._lat.items()}
        for k, vals in items.items():
            if vals:
                vals.sort()
                out[f"{k}_ms_p50"] = vals[len(vals) // 2]
                out[f"{k}_ms_max"] = vals[-1]
        return out


# ------------------------------------------------------------------------------------------------ diagnostics
class DiagnosticsReporter:
    """Publishes /diagnostics at ``period_s`` (about 1 Hz) with one status per registered check, named
    "<node>: <check>". A check is a callable returning (level, message, values dict). Created with a plain
    (unmanaged) publisher so an unconfigured or failed lifecycle node still reports why. ``hardware_id``: a
    callable giving the statuses' hardware_id (the MAVLink bridge names its connection); default the node name."""

    def __init__(self, node, period_s: float = 1.0, topic: str = "/diagnostics",
                 hardware_id: Callable[[], str] | None = None):
        self._node = node
        self._hardware_id = hardware_id or node.get_name
        self._checks: dict[str, Callable[[], tuple[bytes, str, dict]]] = {}
        self._pub = node.create_publisher(DiagnosticArray, topic, DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish_now)
        self._lock = threading.Lock()

    def register(self, check: str, fn: Callable[[], tuple[bytes, str, dict]]) -> None:
        self._checks[check] = fn

    def statuses(self) -> list[DiagnosticStatus]:
        out = []
        for check, fn in list(self._checks.items()):
            name = f"{self._node.get_name()}: {check}"
            try:
                level, message, values = fn()
            except Exception as e:  # noqa: BLE001 - a broken check must not silence the others
                level, message, values = DiagnosticStatus.ERROR, f"diagnostic check failed: {e}", {}
            out.append(diagnostic_status(name, level, message, values, hardware_id=str(self._hardware_id())))
        return out

    def publish_now(self) -> None:
        with self._lock:
            arr = DiagnosticArray()
            arr.header.stamp = self._node.get_clock().now().to_msg()
            arr.status = self.statuses()
            try:
                self._pub.publish(arr)
            except Exception:  # noqa: BLE001 - context shutting down
                pass

    def destroy(self) -> None:
        self._node.destroy_timer(self._timer)
        self._node.destroy_publisher(self._pub)


def stats_check(stats: StageStats, extra: Callable[[], dict] | None = None) -> Callable[[], tuple[bytes, str, dict]]:
    """The standard 'processing' check: last status and reason, rates, drops, stage latencies."""

    def fn():
        values: dict[str, Any] = {k: v for k, v in sorted(stats.counts.items())}
        values.update({f"{k}_rate_hz": round(stats.rate_hz(k), 3) for k in sorted(stats.counts)})
        values.update({k: round(v, 2) for k, v in stats.latency_summary().items()})
        values["last_status"] = stats.last_status
        values["last_reason"] = stats.last_reason
        if extra is not None:
            values.update(extra())
        msg = stats.last_reason or stats.last_status or "no input yet"
        return stats.last_level, msg, values

    return fn


# ----------------------------------------------------------------------------- in-process shared resources
class SparseHandoff:
    """In-process handoff of SparseOutput (pose + dense features) from the sparse localizer to the dense refiner
    when both run in one process, keyed by image stamp, so the refiner does not recompute the features.

    The topic interface is unchanged: the refiner still pairs /hi2gsloc/initial_pose with an image; it only
    looks here first. Bounded: the oldest entries are dropped (and the refiner then falls back to recomputing).
    """

    def __init__(self, capacity: int = 4):
        self._buf: StampBuffer = StampBuffer(capacity)

    def put(self, stamp_ns: int, sparse_output: Any, frame_id: str) -> None:
        self._buf.put(stamp_ns, (sparse_output, frame_id))

    def take(self, stamp_ns: int) -> tuple[Any, str] | None:
        """(SparseOutput, image frame_id) for the image stamp, removed from the handoff, or None."""
        hit = self._buf.pop_nearest(stamp_ns, 0)
        return None if hit is None else hit[1]

    def __len__(self) -> int:
        return len(self._buf)


@dataclass
class SharedResources:
    """What the one-process stack shares between its nodes: the MapStore (loaded once by map_server), one
    Localizer (one extractor and detector in memory), and the sparse->dense handoff. Standalone nodes get None
    and build their own."""

    map_store: Any = None
    localizer: Any = None
    handoff: SparseHandoff = field(default_factory=SparseHandoff)
    lock: threading.Lock = field(default_factory=threading.Lock)
    map_dir: str = ""

    def get_localizer(self, factory: Callable[[], Any]) -> Any:
        with self.lock:
            if self.localizer is None:
                self.localizer = factory()
            return self.localizer


# ---------------------------------------------------------------------------------------------- lifecycle
# The interpreter's GIL switch interval in a process that runs a localizing node (default 5 ms). The cold path
# and the tracking path release the GIL at every torch/numba/OpenCV call, and the executor thread (image and
# camera-info callbacks, validity records, timers) takes it each time and keeps it until it blocks or the
# interval runs out: with the default, a cold relocalization took 22 s instead of 3 s in a 30 Hz stream, and the
# tracking path lost every other frame at 10 Hz. Measured with benchmarks/bench_tracking.py on the 2-core CPU,
# procedural_150m_nadir: 10 Hz 163 -> 225 valid poses of 400, latency p90 242 -> 229 ms; 30 Hz 1 -> 62 valid.
GIL_SWITCH_INTERVAL_S = 0.0005


def shorten_gil_switch_interval() -> None:
    """Set the process's GIL switch interval to GIL_SWITCH_INTERVAL_S unless it is already shorter (process-wide:
    called by every localizing node, standalone or in the stack)."""
    if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S:
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


def spin_until(executor, stop: threading.Event, period_s: float = 0.1) -> None:
    """Spin ``executor`` in this thread until ``stop`` is set or its context shuts down. For an executor that
    another thread will shut down: rclpy's ``Executor.shutdown`` destroys the executor's guard conditions while a
    thread inside ``spin()`` may be building its next wait set (AttributeError "'NoneType' object has no attribute
    'handle'", seen in a test teardown); set ``stop``, join this thread, then shut the executor down."""
    while not stop.is_set() and executor.context.ok():
        executor.spin_once(timeout_sec=period_s)


def shutdown_executor(executor, timeout_s: float = 5.0) -> None:
    """Shut down an executor whose spin thread has ended (``spin_until``). A MultiThreadedExecutor's thread pool
    finishes the callbacks it still runs first: each ends by triggering the executor's guard condition, which
    ``Executor.shutdown`` destroys (rclpy 7.1 neither waits for the pool nor stops it; otherwise InvalidHandle in
    guard_condition.trigger, printed by rclpy as "The following exception was never retrieved")."""
    pool = getattr(executor, "_executor", None)
    if pool is not None:
        pool.shutdown(wait=True)
    executor.shutdown(timeout_sec=timeout_s)


def run_node_main(node_factory: Callable[[], Any], args: list[str] | None = None) -> int:
    """Standalone runner: init, create the node, configure + activate it when it is a lifecycle node with
    ``autostart`` true, spin a MultiThreadedExecutor, shut down cleanly on Ctrl-C. Returns the exit code."""
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

    rclpy.init(args=args)
    node = None
    try:
        try:
            node = node_factory()
        except Exception as e:  # e.g. a parameter value outside its declared range, or of the wrong type
            import sys

            print(f"error: cannot create the node: {type(e).__name__}: {e}", file=sys.stderr)
            return 2
        if isinstance(node, LifecycleNode) and node.get_parameter("autostart").value:
            # autostart asked for a working node: a failed transition ends the process (exit code 1, the
            # reason logged), so a launch file's respawn or a shell user sees it at once.
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                node.get_logger().fatal(f"configure failed: {getattr(node, 'error', '') or 'see the log above'}")
                return 1
            if node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                node.get_logger().fatal("activate failed")
                return 1
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            shutdown = getattr(node, "release", None)
            if shutdown is not None:
                shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def ms_since(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


def finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


class ReleasingLifecycleNode(LifecycleNode):
    """The lifecycle transitions the hi2gsloc nodes share: deactivate stops processing (``_active``), cleanup and
    shutdown call ``release()`` (the subclass frees its resources there); ``state`` names the current state for
    diagnostics. Subclasses implement on_configure / on_activate and release()."""

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False
        self.state = "inactive"
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        self.state = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release()
        self.state = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def release(self) -> None:  # pragma: no cover - every subclass overrides it
        raise NotImplementedError

    def _stop_processing(self) -> None:
        """The first half of every release(): stop taking work, stop the worker thread, drop the subscriptions
        (subclasses keep them in ``_subs`` and their worker in ``_worker``)."""
        self._active = False
        if getattr(self, "_worker", None) is not None:
            self._worker.stop()
            self._worker = None
        for s in getattr(self, "_subs", []):
            self.destroy_subscription(s)
        self._subs = []
