"""The MAVLink link to the autopilot: one background thread over pymavlink (MAVLink 2). No rclpy.

What it does and why:
- It never blocks the caller. ``send()`` puts a message into a bounded queue (the oldest entry is dropped and
  counted when full) and wakes the I/O thread; while the link is down messages are dropped and counted right
  away, so nothing ever piles up to be sent late. Each queued message may carry an expiry: a pose that waited
  past its maximum age is dropped at send time instead of reaching the autopilot stale.
- It announces itself with HEARTBEAT at ``heartbeat_rate_hz`` (MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID, component 197 = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY by default).
- It answers TIMESYNC requests (tc1 == 0) with tc1 = ``clock_ns()`` (the clock the pose stamps use) and ts1
  echoed, directly on the I/O thread so the reply's latency stays small; PX4 honours ``time_usec`` only after its
  timesync has converged.
- Problems are states, not exceptions: a malformed connection string ("invalid", never retried), a port in use
  or a missing device ("error", retried with exponential backoff), no autopilot heartbeat within
  ``autopilot_timeout_s`` ("no_autopilot" / "autopilot_lost"; sending continues, because some set-ups send no
  heartbeat back). ``status()`` returns a snapshot for diagnostics.
"""

from __future__ import annotations

import collections
import errno
import os
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

# mavutil picks the MAVLink 1 or 2 dialect from this variable at import time and again in set_dialect().
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

CONNECTION_FORMS = (
    "udpout:HOST:PORT (send to an autopilot / mavlink-router listening there, e.g. PX4 SITL udpout:127.0.0.1:14540)",
    "udpin:HOST:PORT (listen; replies go to whoever sent last)",
    "tcp:HOST:PORT (e.g. ArduPilot SITL tcp:127.0.0.1:5760)",
    "a serial device path such as /dev/ttyTHS1 (baud from the baud setting), or serial:/dev/ttyTHS1",
)

# Link states reported by LinkStatus.state.
CONNECTING = "connecting"
WAITING_FOR_AUTOPILOT = "waiting_for_autopilot"
CONNECTED = "connected"
NO_AUTOPILOT = "no_autopilot"
AUTOPILOT_LOST = "autopilot_lost"
ERROR = "error"
INVALID = "invalid"
CLOSED = "closed"

_AUTOPILOT_NAMES = {
    mavlink2.MAV_AUTOPILOT_PX4: "PX4",
    mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot",
    mavlink2.MAV_AUTOPILOT_GENERIC: "generic",
}


class ConnectionStringError(ValueError):
    """A connection string that can never work (says which forms are accepted)."""


@dataclass(frozen=True)
class ConnectionSpec:
    kind: str  # "udpin", "udpout", "tcp", "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def pymavlink_device(self) -> str:
        if self.kind == "serial":
            return self.device
        return f"{self.kind}:{self.host}:{self.port}"

    def __str__(self) -> str:
        return f"{self.device} @ {self.baud} baud" if self.kind == "serial" else self.pymavlink_device


def parse_connection_string(connection: str, baud: int = 921600) -> ConnectionSpec:
    """Validate a connection string; raise ConnectionStringError naming what is wrong."""
    s = (connection or "").strip()
    if not s:
        raise ConnectionStringError("empty MAVLink connection string; use one of: " + "; ".join(CONNECTION_FORMS))
    if s.startswith("serial:"):
        s = s[len("serial:"):]
        if not s:
            raise ConnectionStringError("serial: needs a device path, e.g. serial:/dev/ttyTHS1")
    if s.startswith("/") or s.upper().startswith("COM"):
        if int(baud) <= 0:
            raise ConnectionStringError(f"serial baud rate must be positive, got {baud}")
        return ConnectionSpec("serial", device=s, baud=int(baud))
    scheme, sep, rest = s.partition(":")
    if not sep or scheme not in ("udpin", "udpout", "udp", "tcp"):
        raise ConnectionStringError(
            f"unsupported MAVLink connection string {connection!r}; use one of: " + "; ".join(CONNECTION_FORMS)
        )
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host:
        raise ConnectionStringError(f"connection string {connection!r} needs HOST:PORT after '{scheme}:'")
    try:
        port = int(port_s)
    except ValueError:
        raise ConnectionStringError(f"connection string {connection!r}: port {port_s!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise ConnectionStringError(f"connection string {connection!r}: port {port} is outside 1..65535")
    # pymavlink's plain "udp:" listens, like udpin.
    return ConnectionSpec("udpin" if scheme == "udp" else scheme, host=host, port=port)


@dataclass
class LinkConfig:
    connection: str = "udpout:127.0.0.1:14540"
    baud: int = 921600
    system_id: int = 1  # onboard components normally share the autopilot's system id
    component_id: int = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY  # 197
    heartbeat_rate_hz: float = 1.0
    autopilot_timeout_s: float = 3.0  # no autopilot HEARTBEAT for this long -> "no_autopilot"/"autopilot_lost"
    queue_size: int = 32
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 5.0

    def validate(self) -> None:
        if not 1 <= int(self.system_id) <= 255:
            raise ValueError(f"system_id must be in 1..255, got {self.system_id}")
        if not 1 <= int(self.component_id) <= 255:
            raise ValueError(f"component_id must be in 1..255, got {self.component_id}")
        if not self.heartbeat_rate_hz > 0:
            raise ValueError(f"heartbeat_rate_hz must be > 0, got {self.heartbeat_rate_hz}")
        if not self.autopilot_timeout_s > 0:
            raise ValueError(f"autopilot_timeout_s must be > 0, got {self.autopilot_timeout_s}")
        if int(self.queue_size) < 1:
            raise ValueError(f"queue_size must be >= 1, got {self.queue_size}")
        if not 0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise ValueError("need 0 < reconnect_min_s <= reconnect_max_s")


@dataclass
class LinkStatus:
    """Snapshot of the link for diagnostics."""

    state: str
    message: str
    connection: str
    autopilot_seen: bool = False  # a heartbeat from an autopilot was ever received
    autopilot_alive: bool = False  # ... and the last one is younger than autopilot_timeout_s
    autopilot_sysid: int | None = None
    autopilot_compid: int | None = None
    autopilot_name: str = ""
    heartbeat_age_s: float | None = None
    autopilot_epoch: int = 0  # +1 each time the autopilot (re)appears (e.g. after a reboot)
    sent: dict[str, int] = field(default_factory=dict)  # per message type, actually written to the link
    sent_total: int = 0
    queue_dropped: int = 0  # oldest entries pushed out of the full queue
    expired_dropped: int = 0  # waited past their expiry in the queue
    link_down_dropped: int = 0  # send() while the link was not open
    no_peer_dropped: int = 0  # udpin: written before any peer had sent us a packet
    send_errors: int = 0
    reconnects: int = 0
    timesync_answered: int = 0
    received: int = 0
    last_error: str = ""

    @property
    def is_open(self) -> bool:
        return self.state in (WAITING_FOR_AUTOPILOT, CONNECTED, NO_AUTOPILOT, AUTOPILOT_LOST)


class MavlinkLink:
    """Background MAVLink endpoint. ``start()``, ``send()`` from any thread, ``status()``, ``close()``.

    ``clock_ns`` is the clock of the pose stamps (ROS time in the node), used for TIMESYNC replies.
    ``on_message(msg)`` is called on the link thread for every received message; it must be quick and must not
    call back into the link's blocking parts (``send()`` is fine). Its exceptions are caught and reported.
    """

    def __init__(
        self,
        config: LinkConfig,
        clock_ns: Callable[[], int] = time.time_ns,
        on_message: Callable[[object], None] | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self._clock_ns = clock_ns
        self._on_message = on_message
        self._lock = threading.Lock()
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._spec: ConnectionSpec | None = None
        self._closed = False
        # state (guarded by _lock)
        self._state = CONNECTING
        self._message = "starting"
        self._opened_at: float | None = None
        self._last_hb_mono: float | None = None
        self._ap_sysid = None
        self._ap_compid = None
        self._ap_name = ""
        self._ap_epoch = 0
        self._sent: dict[str, int] = collections.Counter()
        self._counts = collections.Counter()
        self._last_error = ""
        try:
            self._spec = parse_connection_string(config.connection, config.baud)
        except ConnectionStringError as e:
            self._state, self._message, self._last_error = INVALID, str(e), str(e)

    # ------------------------------------------------------------------ public API
    def start(self) -> None:
        if self._thread is not None or self._closed:
            return
        self._thread = threading.Thread(target=self._run, name="mavlink-link", daemon=True)
        self._thread.start()

    def send(self, msg, expires_at: float | None = None) -> bool:
        """Queue ``msg`` (a pymavlink message object) for sending; never blocks.

        ``expires_at``: time.monotonic() after which the message is dropped instead of sent. Returns False when
        the message was dropped right away because the link is not open.
        """
        with self._lock:
            if self._conn is None or self._closed:
                self._counts["link_down_dropped"] += 1
                return False
            if len(self._queue) >= self.config.queue_size:
                self._queue.popleft()
                self._counts["queue_dropped"] += 1
            self._queue.append((msg, expires_at))
        self._wake()
        return True

    def status(self) -> LinkStatus:
        now = time.monotonic()
        with self._lock:
            state, message = self._state, self._message
            age = None if self._last_hb_mono is None else now - self._last_hb_mono
            alive = age is not None and age <= self.config.autopilot_timeout_s
            if self._conn is not None and state not in (CLOSED, INVALID, ERROR):
                conn = str(self._spec)
                timeout = self.config.autopilot_timeout_s
                if alive:
                    state = CONNECTED
                    message = (f"{self._ap_name} autopilot sysid {self._ap_sysid} comp {self._ap_compid} on {conn}, "
                               f"heartbeat {age:.1f} s ago")
                elif age is not None:
                    state = AUTOPILOT_LOST
                    message = (f"no heartbeat from autopilot sysid {self._ap_sysid} for {age:.1f} s "
                               f"(timeout {timeout:g} s) on {conn}; still sending")
                elif now - (self._opened_at or now) < timeout:
                    state = WAITING_FOR_AUTOPILOT
                    message = f"link open on {conn}, waiting for an autopilot heartbeat"
                elif self._spec.kind == "udpin" and self._counts["received"] == 0:
                    state = NO_AUTOPILOT
                    message = (f"listening on {conn} for {timeout:g} s and nothing arrived: nothing can be sent "
                               f"until the autopilot (or a router) sends to this port")
                else:
                    state = NO_AUTOPILOT
                    message = (f"no autopilot heartbeat within {timeout:g} s on {conn}: is the autopilot running "
                               f"and routed to this port? still sending")
            return LinkStatus(
                state=state,
                message=message,
                connection=self.config.connection,
                autopilot_seen=age is not None,
                autopilot_alive=alive,
                autopilot_sysid=self._ap_sysid,
                autopilot_compid=self._ap_compid,
                autopilot_name=self._ap_name,
                heartbeat_age_s=age,
                autopilot_epoch=self._ap_epoch,
                sent=dict(self._sent),
                sent_total=sum(self._sent.values()),
                queue_dropped=self._counts["queue_dropped"],
                expired_dropped=self._counts["expired_dropped"],
                link_down_dropped=self._counts["link_down_dropped"],
                no_peer_dropped=self._counts["no_peer_dropped"],
                send_errors=self._counts["send_errors"],
                reconnects=self._counts["reconnects"],
                timesync_answered=self._counts["timesync_answered"],
                received=self._counts["received"],
                last_error=self._last_error,
            )

    def close(self, timeout: float = 3.0) -> None:
        """Stop the thread and close the connection; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout)
        self._close_conn()
        with self._lock:
            self._state, self._message = CLOSED, "closed"
            self._queue.clear()
        for s in (self._wake_r, self._wake_w):
            try:
                s.close()
            except OSError:
                pass

    def __enter__(self) -> MavlinkLink:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ thread
    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass  # buffer full (a wake-up is pending anyway) or closed

    def _set_state(self, state: str, message: str, error: str | None = None) -> None:
        with self._lock:
            self._state, self._message = state, message
            if error is not None:
                self._last_error = error

    def _run(self) -> None:
        if self._spec is None:  # invalid connection string: nothing to retry
            return
        backoff = self.config.reconnect_min_s
        first = True
        while not self._stop.is_set():
            if self._conn is None:
                try:
                    conn = self._open()
                except Exception as e:  # noqa: BLE001 - any failure to open is a state, never a crash
                    err = f"cannot open {self._spec}: {_describe(e)}"
                    self._set_state(ERROR, f"{err}; retrying in {backoff:.1f} s", err)
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.config.reconnect_max_s)
                    continue
                with self._lock:
                    self._conn = conn
                    self._opened_at = time.monotonic()
                    self._state, self._message = WAITING_FOR_AUTOPILOT, "open"
                    if not first:
                        self._counts["reconnects"] += 1
                first = False
                next_heartbeat = 0.0
            try:
                next_heartbeat = self._service_once(next_heartbeat)
                backoff = self.config.reconnect_min_s
            except Exception as e:  # noqa: BLE001 - I/O failure: report, close, reopen with backoff
                err = f"link I/O error on {self._spec}: {_describe(e)}"
                self._close_conn()
                self._set_state(ERROR, f"{err}; reconnecting in {backoff:.1f} s", err)
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.config.reconnect_max_s)

    def _open(self):
        spec = self._spec
        if spec.kind == "udpin":
            # pymavlink binds with SO_REUSEADDR, which on Linux can silently share a port with another program
            # that also set it; probe without it first so a port in use is reported instead.
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                probe.bind((spec.host, spec.port))
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise OSError(e.errno,
                                  f"UDP port {spec.host}:{spec.port} is already in use by another program") from e
                raise
            finally:
                probe.close()
        elif spec.kind in ("udpout", "tcp"):
            # pymavlink resolves udpout hosts inside write() and swallows the error; resolve here to report it.
            socket.getaddrinfo(spec.host, spec.port)
        elif spec.kind == "serial":
            try:
                import serial  # noqa: F401
            except ImportError:
                raise RuntimeError("serial connections need pyserial (pip install pyserial)") from None
        conn = mavutil.mavlink_connection(
            spec.pymavlink_device,
            baud=spec.baud or 115200,
            source_system=int(self.config.system_id),
            source_component=int(self.config.component_id),
            dialect="common",
            autoreconnect=False,
            retries=0,  # one attempt; our loop retries with backoff and stays responsive to close()
        )
        if getattr(conn, "WIRE_PROTOCOL_VERSION", "") != "2.0":
            conn.close()
            raise RuntimeError("pymavlink loaded the MAVLink 1 dialect; set MAVLINK20=1 before importing pymavlink")
        return conn

    def _close_conn(self) -> None:
        with self._lock:
            conn, self._conn = self._conn, None
            self._queue.clear()
        if conn is not None:
            try:
                conn.close()
            except Exception:  # noqa: BLE001 - closing a broken port must not raise
                pass

    def _write(self, msg) -> None:
        """Pack and write one message on the I/O thread (the only writer, so sequence numbers stay ordered)."""
        conn = self._conn
        if self._spec.kind == "udpin" and not getattr(conn, "clients", None):
            # Listening and nobody has sent us anything yet: there is no address to send to.
            with self._lock:
                self._counts["no_peer_dropped"] += 1
            return
        try:
            conn.mav.send(msg)
        except (OSError, ValueError) as e:
            with self._lock:
                self._counts["send_errors"] += 1
            raise ConnectionError(f"sending {msg.get_type()} failed: {_describe(e)}") from e
        with self._lock:
            self._sent[msg.get_type()] += 1

    def _service_once(self, next_heartbeat: float) -> float:
        now = time.monotonic()
        if now >= next_heartbeat:
            self._write(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink2.MAV_STATE_ACTIVE, 3))
            # Keep the long-run rate exact, but after a stall (or the first one) restart from now, no catching up.
            period = 1.0 / self.config.heartbeat_rate_hz
            next_heartbeat += period
            if next_heartbeat <= now:
                next_heartbeat = now + period
        while True:
            with self._lock:
                item = self._queue.popleft() if self._queue else None
            if item is None:
                break
            msg, expires_at = item
            if expires_at is not None and time.monotonic() > expires_at:
                with self._lock:
                    self._counts["expired_dropped"] += 1
                continue
            self._write(msg)
        conn = self._conn
        fd = getattr(conn, "fd", None)
        timeout = min(max(next_heartbeat - time.monotonic(), 0.0), 0.25)
        waits = [self._wake_r] + ([fd] if fd is not None else [])
        readable, _, _ = select.select(waits, [], [], timeout if fd is not None else min(timeout, 0.01))
        if self._wake_r in readable:
            try:
                while self._wake_r.recv(4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        if fd is None or fd in readable:
            self._receive(conn)
        return next_heartbeat

    def _receive(self, conn) -> None:
        if self._spec.kind == "tcp":
            # pymavlink's TCP recv() reports a closed peer only by printing; detect EOF ourselves.
            if conn.port.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b"":
                raise ConnectionError("TCP connection closed by the peer")
        for _ in range(256):  # bounded so a flood cannot starve sending
            msg = conn.recv_msg()
            if msg is None:
                return
            self._handle(msg)

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        with self._lock:
            self._counts["received"] += 1
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT":
            is_self = src_sys == self.config.system_id and src_comp == self.config.component_id
            if msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and msg.type != mavlink2.MAV_TYPE_GCS and not is_self:
                now = time.monotonic()
                with self._lock:
                    was_alive = (self._last_hb_mono is not None
                                 and now - self._last_hb_mono <= self.config.autopilot_timeout_s)
                    if not was_alive or self._ap_sysid != src_sys:
                        self._ap_epoch += 1
                    self._last_hb_mono = now
                    self._ap_sysid, self._ap_compid = src_sys, src_comp
                    self._ap_name = _AUTOPILOT_NAMES.get(msg.autopilot, f"autopilot type {msg.autopilot}")
        elif mtype == "TIMESYNC" and msg.tc1 == 0:
            # A request: answer with our clock, echo theirs (PX4 pairs reply and request by ts1).
            self._write(mavlink2.MAVLink_timesync_message(int(self._clock_ns()), msg.ts1))
            with self._lock:
                self._counts["timesync_answered"] += 1
        if self._on_message is not None:
            try:
                self._on_message(msg)
            except Exception as e:  # noqa: BLE001 - a listener bug must not kill the link
                with self._lock:
                    self._last_error = f"message listener failed on {mtype}: {_describe(e)}"


def _describe(e: BaseException) -> str:
    text = str(e) or type(e).__name__
    return text if type(e).__name__ in text else f"{type(e).__name__}: {text}"
