"""MavlinkLink over real loopback UDP/TCP with pymavlink as the autopilot."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from hi2gsloc_ros.mavlink import link as link_mod
from hi2gsloc_ros.mavlink.link import (
    ConnectionStringError,
    LinkConfig,
    MavlinkLink,
    parse_connection_string,
)

from .helpers import FakeAutopilot, free_tcp_port, free_udp_port, mavlink2, mavutil


def wait_for(cond, timeout: float = 3.0, period: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(period)
    return cond()


@pytest.fixture
def autopilot():
    ap = FakeAutopilot()
    yield ap
    ap.close()


def make_link(url: str, **kw) -> MavlinkLink:
    kw.setdefault("reconnect_min_s", 0.1)
    kw.setdefault("reconnect_max_s", 0.4)
    kw.setdefault("system_id", 7)
    return MavlinkLink(LinkConfig(connection=url, **kw))


def test_parse_connection_strings():
    assert parse_connection_string("udpout:127.0.0.1:14540").pymavlink_device == "udpout:127.0.0.1:14540"
    assert parse_connection_string("udp:0.0.0.0:14550").kind == "udpin"
    assert parse_connection_string("tcp:localhost:5760").port == 5760
    s = parse_connection_string("/dev/ttyTHS1", baud=57600)
    assert (s.kind, s.device, s.baud) == ("serial", "/dev/ttyTHS1", 57600)
    assert parse_connection_string("serial:/dev/ttyACM0").device == "/dev/ttyACM0"
    for bad, match in [
        ("", "empty MAVLink connection string"),
        ("udpout:127.0.0.1", "needs HOST:PORT"),
        ("udpin:127.0.0.1:abc", "'abc' is not a number"),
        ("udpin:127.0.0.1:70000", "outside 1..65535"),
        ("udp2:127.0.0.1:14540", "unsupported MAVLink connection string"),
        ("ttyUSB0", "unsupported MAVLink connection string"),
    ]:
        with pytest.raises(ConnectionStringError, match=match):
            parse_connection_string(bad)


def test_heartbeat_rate_and_ids(autopilot):
    link = make_link(autopilot.url)
    link.start()
    try:
        hbs = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.2:
            for m in autopilot.collect(0.1, types={"HEARTBEAT"}):
                hbs.append((time.monotonic(), m))
    finally:
        link.close()
    assert len(hbs) in (3, 4), f"expected ~1 Hz over 3.2 s, got {len(hbs)} heartbeats"
    gaps = [b[0] - a[0] for a, b in zip(hbs, hbs[1:])]
    assert all(0.85 < g < 1.15 for g in gaps), gaps
    for _, m in hbs:
        assert m.get_srcSystem() == 7
        assert m.get_srcComponent() == 197
        assert m.type == 18 and m.autopilot == 8
    assert autopilot.conn.WIRE_PROTOCOL_VERSION == "2.0"


def test_timesync_answered_with_our_clock_and_ts1_echoed(autopilot):
    fixed_ns = 1_765_000_000_123_456_789
    link = MavlinkLink(LinkConfig(connection=autopilot.url), clock_ns=lambda: fixed_ns)
    link.start()
    try:
        autopilot.wait_for_peer()
        autopilot.conn.mav.timesync_send(0, 424242)
        replies = autopilot.collect(2.0, types={"TIMESYNC"}, until=lambda ms: bool(ms))
        assert replies, "no TIMESYNC reply"
        assert replies[0].tc1 == fixed_ns
        assert replies[0].ts1 == 424242
        # A TIMESYNC that is itself a reply (tc1 != 0) is not answered.
        autopilot.conn.mav.timesync_send(5, 99)
        assert not autopilot.collect(0.4, types={"TIMESYNC"})
        assert link.status().timesync_answered == 1
    finally:
        link.close()


def test_autopilot_seen_then_lost(autopilot):
    link = make_link(autopilot.url, autopilot_timeout_s=0.5)
    link.start()
    try:
        assert wait_for(lambda: link.status().state == link_mod.WAITING_FOR_AUTOPILOT)
        autopilot.wait_for_peer()
        autopilot.heartbeat()
        assert wait_for(lambda: link.status().state == link_mod.CONNECTED), link.status().message
        s = link.status()
        assert (s.autopilot_sysid, s.autopilot_compid, s.autopilot_name) == (1, 1, "PX4")
        assert s.autopilot_epoch == 1
        assert wait_for(lambda: link.status().state == link_mod.AUTOPILOT_LOST, timeout=2.0)
        assert "no heartbeat from autopilot sysid 1" in link.status().message
        autopilot.heartbeat()  # it comes back (e.g. rebooted): a new epoch
        assert wait_for(lambda: link.status().state == link_mod.CONNECTED)
        assert link.status().autopilot_epoch == 2
    finally:
        link.close()


def test_no_autopilot_listening_is_reported_and_sending_continues():
    port = free_udp_port()  # nobody listens there
    link = make_link(f"udpout:127.0.0.1:{port}", autopilot_timeout_s=0.3)
    link.start()
    try:
        assert wait_for(lambda: link.status().state == link_mod.NO_AUTOPILOT)
        assert "no autopilot heartbeat within 0.3 s" in link.status().message
        msg = mavlink2.MAVLink_vision_position_estimate_message(1, 0, 0, 0, 0, 0, 0, [0.0] * 21, 0)
        assert link.send(msg) is True
        assert wait_for(lambda: link.status().sent.get("VISION_POSITION_ESTIMATE") == 1)
    finally:
        link.close()


def test_port_in_use_is_an_error_state_and_recovers_when_freed():
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))
    port = blocker.getsockname()[1]
    link = make_link(f"udpin:127.0.0.1:{port}")
    link.start()
    try:
        assert wait_for(lambda: link.status().state == link_mod.ERROR)
        s = link.status()
        assert f"UDP port 127.0.0.1:{port} is already in use" in s.message and "retrying in" in s.message
        assert link.send(mavlink2.MAVLink_timesync_message(0, 1)) is False  # dropped, not queued
        assert link.status().link_down_dropped == 1
        blocker.close()
        assert wait_for(lambda: link.status().is_open, timeout=3.0), link.status().message
    finally:
        blocker.close()
        link.close()


@pytest.mark.parametrize("url", ["udpout:127.0.0.1", "bogus:1:2", "udpin:127.0.0.1:99999"])
def test_wrong_connection_string_is_reported_not_raised(url):
    link = make_link(url)
    link.start()
    try:
        s = link.status()
        assert s.state == link_mod.INVALID
        assert "connection string" in s.message
        assert link.send(mavlink2.MAVLink_timesync_message(0, 1)) is False
        time.sleep(0.2)
        assert link.status().state == link_mod.INVALID  # no pointless retries
    finally:
        link.close()
    assert link.status().state == link_mod.CLOSED


def test_missing_serial_device_is_an_error_state():
    link = make_link("/dev/ttyDOESNOTEXIST0")
    link.start()
    try:
        assert wait_for(lambda: link.status().state == link_mod.ERROR)
        assert "/dev/ttyDOESNOTEXIST0" in link.status().message
    finally:
        link.close()


def test_queue_is_bounded_drops_oldest_and_expires_stale(autopilot):
    # Park the link thread inside a message listener so queued messages cannot drain.
    entered, release = threading.Event(), threading.Event()

    def listener(msg):
        if msg.get_type() == "HEARTBEAT":
            entered.set()
            release.wait(5.0)

    link = MavlinkLink(LinkConfig(connection=autopilot.url, queue_size=4), on_message=listener)
    link.start()
    try:
        autopilot.wait_for_peer()
        autopilot.heartbeat()
        assert entered.wait(3.0)
        for i in range(10):
            assert link.send(mavlink2.MAVLink_vision_position_estimate_message(i, 0, 0, 0, 0, 0, 0, [0.0] * 21, 0))
        expired = mavlink2.MAVLink_vision_position_estimate_message(99, 0, 0, 0, 0, 0, 0, [0.0] * 21, 0)
        link.send(expired, expires_at=time.monotonic() - 1.0)
        s = link.status()
        assert s.queue_dropped == 7  # 11 offered to a queue of 4
        release.set()
        got = autopilot.collect(1.0, types={"VISION_POSITION_ESTIMATE"})
        assert [m.usec for m in got] == [7, 8, 9]  # the newest ones, the expired one never sent
        assert link.status().expired_dropped == 1
    finally:
        release.set()
        link.close()


def test_tcp_link_reconnects_after_the_peer_closes():
    port = free_tcp_port()
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", port))
    server.listen(2)
    server.settimeout(3.0)
    link = make_link(f"tcp:127.0.0.1:{port}")
    link.start()
    try:
        c1, _ = server.accept()
        c1.settimeout(3.0)
        assert c1.recv(1) == b"\xfd"  # a MAVLink 2 frame (the first heartbeat)
        c1.close()
        c2, _ = server.accept()  # the link noticed the close and connected again
        c2.close()
        assert wait_for(lambda: link.status().reconnects >= 1)
        # A close with unread data arrives as a reset (RST) instead of EOF; both mean the peer went away.
        err = link.status().last_error
        assert "closed by the peer" in err or "reset by peer" in err, err
    finally:
        link.close()
        server.close()


def test_tcp_refused_is_an_error_state():
    port = free_tcp_port()
    link = make_link(f"tcp:127.0.0.1:{port}")
    link.start()
    try:
        assert wait_for(lambda: link.status().state == link_mod.ERROR)
        assert "refused" in link.status().message.lower()
    finally:
        link.close()


def test_close_stops_the_thread_and_is_idempotent(autopilot):
    link = make_link(autopilot.url)
    link.start()
    thread = link._thread
    assert thread.is_alive()
    t0 = time.monotonic()
    link.close()
    assert time.monotonic() - t0 < 1.0
    assert not thread.is_alive()
    link.close()
    assert link.send(mavlink2.MAVLink_timesync_message(0, 1)) is False


def test_pymavlink_is_mavlink2():
    assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == "2.0"


def test_udpin_replies_to_whoever_sent_and_reports_silence():
    port = free_udp_port()
    link = make_link(f"udpin:127.0.0.1:{port}", autopilot_timeout_s=0.3)
    link.start()
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                    dialect="common")
    try:
        assert wait_for(lambda: link.status().state == link_mod.NO_AUTOPILOT)
        assert "nothing arrived" in link.status().message
        assert link.status().no_peer_dropped >= 1  # the heartbeat had nowhere to go
        ap.mav.heartbeat_send(mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
        assert wait_for(lambda: link.status().state == link_mod.CONNECTED)
        assert link.status().autopilot_name == "ArduPilot"
        hb = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
        assert hb is not None and hb.get_srcComponent() == 197
    finally:
        ap.close()
        link.close()
