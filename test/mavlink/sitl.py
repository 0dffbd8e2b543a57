"""ArduPilot SITL (ArduCopter, EKF3) as a test component: a real autopilot to check that it fuses what the bridge
sends.

The binary is ``$ARDUPILOT_SITL`` or ``<repo>/../shared/sitl/arducopter`` (its parameter file ``copter.parm`` beside
it; docs/MAVLINK.md has the build recipe and the commit). :func:`sitl_binary_or_skip_reason` says why the tests
skip when it is absent.

One :class:`ArduPilotSitl` runs one ``arducopter`` process in its own temporary working directory (it writes
``eeprom.bin`` and logs there), talking on loopback UDP only: SERIAL0 ``udpclient`` to our ground-station port
(this harness: parameters, commands, telemetry), SERIAL1 ``udpclient`` to the port the bridge under test listens
on (``bridge_url``), SERIAL2 ``udpclient`` to a port nobody reads (by default it would be a TCP server on all
interfaces). ``-I N`` is picked so its other fixed ports (RC input 5501 + 10 N, IR-lock 9005 + 10 N) are free.
The process is stopped by its PID, always (``close()``, also from ``__exit__`` and on a failed start).

A background thread reads SERIAL0, keeps every message with its arrival time (``messages()``), sends a
ground-station HEARTBEAT at 1 Hz and, after each boot, asks for the telemetry the tests read
(EKF_STATUS_REPORT, LOCAL_POSITION_NED, ATTITUDE, GPS_RAW_INT, GLOBAL_POSITION_INT at 10 Hz, SYS_STATUS at 5 Hz).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SITL = REPO_ROOT.parent / "shared" / "sitl" / "arducopter"

# EKF_STATUS_REPORT.flags bits (MAVLink EKF_STATUS_FLAGS)
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_POS_VERT_AGL = 64
EKF_CONST_POS_MODE = 128
EKF_PRED_POS_HORIZ_REL = 256
EKF_PRED_POS_HORIZ_ABS = 512
EKF_UNINITIALIZED = 1024
EKF_GPS_GLITCH = 32768
# What "fusing an absolute position" means for these tests: attitude, horizontal position relative and absolute,
# vertical absolute, and not in constant-position mode (the EKF's "no aiding" fallback).
EKF_POSITION_FUSED = EKF_ATTITUDE | EKF_POS_HORIZ_REL | EKF_POS_HORIZ_ABS | EKF_POS_VERT_ABS

# The parameters for external navigation (ODOMETRY) as the only position, velocity and yaw source; checked by
# test_sitl_extnav.py and recorded in docs/MAVLINK.md.
EXTNAV_PARAMS = {
    "VISO_TYPE": 1,  # MAVLink
    "VISO_DELAY_MS": 50,
    "EK3_SRC1_POSXY": 6,  # ExternalNav
    "EK3_SRC1_VELXY": 6,
    "EK3_SRC1_POSZ": 6,
    "EK3_SRC1_VELZ": 6,
    "EK3_SRC1_YAW": 6,
    "GPS1_TYPE": 0,  # no GPS: ours is the only position
}
# GPS_INPUT (MAVLink GPS) as the only position source; checked by test_sitl_gps_input.py.
GPS_INPUT_PARAMS = {
    "VISO_TYPE": 0,
    "GPS1_TYPE": 14,  # MAVLink
    "EK3_SRC1_POSXY": 3,  # GPS
    "EK3_SRC1_VELXY": 0,  # GPS_INPUT carries no velocity from us
    "EK3_SRC1_POSZ": 3,
    "EK3_SRC1_VELZ": 0,
    "EK3_SRC1_YAW": 1,  # compass
}

_TELEMETRY_HZ = {
    apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 10.0,
    apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    apm.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    apm.MAVLINK_MSG_ID_GPS_RAW_INT: 10.0,
    apm.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    apm.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
}


def sitl_binary() -> Path:
    return Path(os.environ.get("ARDUPILOT_SITL") or DEFAULT_SITL)


def sitl_binary_or_skip_reason() -> tuple[Path, str]:
    """(binary, "") when it can run, else (binary, the reason the SITL tests skip)."""
    binary = sitl_binary()
    if not binary.is_file():
        return binary, (f"ArduPilot SITL binary not found at {binary}: build it with the recipe in "
                        f"docs/MAVLINK.md (ArduCopter, ./waf configure --board sitl && ./waf copter, copter.parm "
                        f"beside it) and point ARDUPILOT_SITL=/path/to/arducopter at it")
    if not os.access(binary, os.X_OK):
        return binary, f"ArduPilot SITL binary {binary} is not executable"
    if not (binary.parent / "copter.parm").is_file():
        return binary, f"ArduPilot SITL parameter file {binary.parent / 'copter.parm'} not found beside the binary"
    return binary, ""


def _udp_port_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _free_instance() -> int:
    """An ``-I`` instance whose fixed UDP ports (5501 + 10 N RC input, 9005 + 10 N IR-lock) are free."""
    start = os.getpid() % 200 + 20
    for n in list(range(start, 250)) + list(range(20, start)):
        if _udp_port_free(5501 + 10 * n) and _udp_port_free(9005 + 10 * n):
            return n
    raise RuntimeError("no free ArduPilot SITL instance (-I) found between 20 and 250")


def _terminate_with_parent() -> None:
    """In the child before exec: SIGTERM when the test process dies without reaching close() (Linux
    PR_SET_PDEATHSIG), so a killed test run leaves no simulator behind."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except OSError:
        pass


class SitlError(RuntimeError):
    pass


class ArduPilotSitl:
    """One ArduCopter SITL process. ``start()``, then ``set_params`` / ``reboot`` / ``wait_*``, and ``close()``."""

    def __init__(self, binary: Path | None = None, speedup: int = 1) -> None:
        self.binary = Path(binary or sitl_binary())
        self.defaults = self.binary.parent / "copter.parm"
        self.speedup = speedup
        self.workdir = Path(tempfile.mkdtemp(prefix="ardupilot_sitl_"))
        self.gcs_port = _free_udp_port()
        self.bridge_port = _free_udp_port()
        self.spare_port = _free_udp_port()
        self.instance = _free_instance()
        self.proc: subprocess.Popen | None = None
        self.conn = None
        self._lock = threading.Lock()
        self._messages: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.target_system = 1

    @property
    def bridge_url(self) -> str:
        """The connection the bridge under test uses: it listens, SITL's SERIAL1 sends to it."""
        return f"udpin:127.0.0.1:{self.bridge_port}"

    # ------------------------------------------------------------------ process
    def start(self, timeout: float = 30.0) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}", source_system=255,
                                               source_component=190, dialect="ardupilotmega")
        self._log = open(self.workdir / "arducopter.log", "w")  # noqa: SIM115 - closed in close()
        cmd = [str(self.binary), "--model", "+", "--speedup", str(self.speedup), "--defaults", str(self.defaults),
               "-I", str(self.instance),
               "--serial0", f"udpclient:127.0.0.1:{self.gcs_port}",
               "--serial1", f"udpclient:127.0.0.1:{self.bridge_port}",
               "--serial2", f"udpclient:127.0.0.1:{self.spare_port}"]
        try:
            self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdout=self._log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True,
                                         preexec_fn=_terminate_with_parent)
            self._thread = threading.Thread(target=self._run, name="sitl-gcs", daemon=True)
            self._thread.start()
            self.wait_for(lambda: self.messages("HEARTBEAT"), timeout, "the SITL heartbeat")
            self._request_telemetry()
            self.wait_for(lambda: self.messages("EKF_STATUS_REPORT"), timeout, "EKF_STATUS_REPORT telemetry")
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop the process by its PID (TERM, then KILL) and remove its working directory; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(5.0)
        if self.conn is not None:
            self.conn.close()
            self.conn = None
        log = getattr(self, "_log", None)
        if log is not None:
            log.close()
            self._log = None
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> ArduPilotSitl:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_alive(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            tail = ""
            try:
                tail = (self.workdir / "arducopter.log").read_text()[-1500:]
            except OSError:
                pass
            raise SitlError(f"arducopter exited (rc {None if self.proc is None else self.proc.returncode}); "
                            f"its output ends:\n{tail}")

    # ------------------------------------------------------------------ reader thread
    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(apm.MAV_TYPE_GCS, apm.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_hb = now + 1.0
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            while msg is not None:
                self._handle(msg)
                msg = self.conn.recv_match(blocking=False)

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        if mtype == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.autopilot == apm.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self.target_system = msg.get_srcSystem()
        with self._lock:
            self._messages.append((time.monotonic(), msg))

    def _request_telemetry(self) -> None:
        """Streams on SERIAL0 are set per boot: ask again after each one."""
        for msg_id, hz in _TELEMETRY_HZ.items():
            self.conn.mav.command_long_send(self.target_system, 1, apm.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            msg_id, 1e6 / hz, 0, 0, 0, 0, 0)

    # ------------------------------------------------------------------ queries
    def messages(self, mtype: str | None = None, since: float = 0.0) -> list[tuple[float, object]]:
        """(arrival time.monotonic(), message) received at or after ``since``, of ``mtype`` (all when None)."""
        with self._lock:
            return [(t, m) for t, m in self._messages if t >= since and (mtype is None or m.get_type() == mtype)]

    def sim_time_ratio(self, since: float) -> float | None:
        """SITL's own clock (ATTITUDE.time_boot_ms) against ours since ``since``: 1.0 = it keeps real time; below
        1 it was starved of CPU (speedup 1 is a target, not a guarantee, on a loaded machine)."""
        msgs = self.messages("ATTITUDE", since)
        if len(msgs) < 2 or msgs[-1][0] - msgs[0][0] < 1.0:
            return None
        (t0, m0), (t1, m1) = msgs[0], msgs[-1]
        return (m1.time_boot_ms - m0.time_boot_ms) / 1000.0 / (t1 - t0)

    def statustexts(self, since: float = 0.0) -> list[str]:
        return [m.text for _, m in self.messages("STATUSTEXT", since)]

    def latest(self, mtype: str):
        msgs = self.messages(mtype, time.monotonic() - 1.0)
        return msgs[-1][1] if msgs else None

    def wait_for(self, condition, timeout: float, what: str, poll=None):
        """Wait until ``condition()`` is truthy (returns it); calls ``poll()`` meanwhile; SitlError naming ``what``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self._check_alive()
            if poll is not None:
                poll()
            v = condition()
            if v:
                return v
            time.sleep(0.02)
        raise SitlError(f"timed out after {timeout:g} s waiting for {what}; STATUSTEXT so far: "
                        f"{self.statustexts()[-15:]}")

    def wait_statustext(self, pattern: str, since: float, timeout: float, poll=None) -> str:
        rx = re.compile(pattern)
        return self.wait_for(lambda: next((t for t in self.statustexts(since) if rx.search(t)), None), timeout,
                             f"STATUSTEXT matching {pattern!r}", poll)

    # ------------------------------------------------------------------ parameters and commands
    def get_param(self, name: str, timeout: float = 3.0) -> float:
        since = time.monotonic()
        for _attempt in range(3):
            self.conn.mav.param_request_read_send(self.target_system, 1, name.encode(), -1)
            try:
                self.wait_for(lambda: self._param_value(name, since) is not None, timeout / 3, f"parameter {name}")
                return float(self._param_value(name, since))
            except SitlError:
                continue
        raise SitlError(f"SITL does not answer for parameter {name} (unknown name?)")

    def _param_value(self, name: str, since: float):
        for _, m in reversed(self.messages("PARAM_VALUE", since)):
            if m.param_id == name:
                return m.param_value
        return None

    def set_params(self, params: dict, timeout: float = 5.0) -> None:
        """PARAM_SET each one and wait for the PARAM_VALUE echo with the new value (SITL saves it to eeprom.bin)."""
        for name, value in params.items():
            since = time.monotonic()
            for _attempt in range(3):
                self.conn.mav.param_set_send(self.target_system, 1, name.encode(), float(value),
                                             apm.MAV_PARAM_TYPE_REAL32)
                try:
                    self.wait_for(lambda n=name, s=since, w=float(value): (v := self._param_value(n, s)) is not None
                                  and abs(v - w) < 1e-6,
                                  timeout / 3, f"PARAM_VALUE {name} = {value}")
                    break
                except SitlError:
                    continue
            else:
                raise SitlError(f"SITL did not accept {name} = {value} (last echo: {self._param_value(name, since)})")

    def reboot(self, timeout: float = 30.0) -> float:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (1 = reboot autopilot): it restarts under the same PID with the saved
        parameters. Waits for its "ArduPilot Ready" and its telemetry again; returns the time.monotonic() the
        reboot was asked for (STATUSTEXT after it belong to the new boot)."""
        for _attempt in range(5):
            since = time.monotonic()
            self.conn.mav.command_long_send(self.target_system, 1, apm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0,
                                            1, 0, 0, 0, 0, 0, 0)
            ack = self.wait_for(lambda s=since: next((m for _, m in self.messages("COMMAND_ACK", s)
                                                      if m.command == apm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN), None),
                                5.0, "COMMAND_ACK of the reboot")
            if ack.result == apm.MAV_RESULT_ACCEPTED:
                break
            time.sleep(1.0)  # e.g. refused while still initialising
        else:
            raise SitlError(f"SITL refused to reboot (COMMAND_ACK result {ack.result})")
        self.wait_statustext("ArduPilot Ready", since, timeout)
        self._request_telemetry()
        self.wait_for(lambda: self.messages("EKF_STATUS_REPORT", time.monotonic() - 0.5), timeout,
                      "EKF_STATUS_REPORT telemetry after the reboot")
        return since


@contextlib.contextmanager
def configured_sitl(binary: Path, params: dict) -> Iterator[ArduPilotSitl]:
    """A started SITL with ``params`` set and rebooted into, EKF3 active; stopped by PID afterwards (also when the
    set-up or the test fails)."""
    s = ArduPilotSitl(binary)
    s.start()
    try:
        s.set_params(params)
        since = s.reboot()
        s.wait_statustext("EKF3 active", since, 30.0)
        yield s
    finally:
        s.close()


# ---------------------------------------------------------------------------------------------- feeding poses
def ned_of_enu(p_enu) -> tuple[float, float, float]:
    """(e, n, u) -> (n, e, -u): where LOCAL_POSITION_NED should put a pose we send in the map's ENU."""
    e, n, u = (float(v) for v in p_enu)
    return n, e, -u


def feed_poses(bridge, duration_s: float, pose_at, *, rate_hz: float = 10.0, latency_s: float = 0.04,
               status: str = "valid", confidence: float = 0.8, covariance=None, T_body_cam=None) -> list:
    """Feed the bridge like the tracker does for ``duration_s``: every 1/rate_hz an image "captured" ``latency_s``
    ago gets its pose (``pose_at(t)`` -> T_map_body [4, 4] at time ``t`` s since the start, camera pose from
    ``T_body_cam``) and its validity record; with ``status`` other than valid only the record is sent (as the
    localizer publishes no pose then). Polls the bridge in between. Returns [(time.monotonic() of the capture,
    T_map_body, outcome)]."""
    out = []
    start = time.monotonic()
    next_t = start
    while time.monotonic() - start < duration_s:
        now = time.monotonic()
        if now >= next_t:
            next_t += 1.0 / rate_hz
            stamp_ns = time.time_ns() - int(latency_s * 1e9)
            t_capture = now - latency_s
            T_body = pose_at(t_capture - start)
            if status == "valid":
                T_cam = T_body if T_body_cam is None else T_body @ T_body_cam
                bridge.on_pose(stamp_ns, T_cam, covariance)
            outcome = bridge.on_validity(stamp_ns, status, confidence, 0)
            out.append((t_capture, T_body, outcome))
        bridge.poll()
        time.sleep(min(0.01, max(next_t - time.monotonic(), 0.0)))
    return out
