"""summarize_stream: the figures that `make demo` and bench_tracking report, from a hand-made stream.

The streamed run itself needs the node graph (bench_tracking, `make demo`); the figures it reports come from this
function alone, so every one of them is checked here against values worked out by hand.
"""

import numpy as np
import pytest

from hi2gsloc_ros.evaluation.stream import Flight, FlightEvent, StreamResult, summarize_stream
from hi2gsloc_ros.formats.validity_record import ValidityRecord
from hi2gsloc_ros.geometry.poses import make_pose

GSD = 0.5  # m per ground pixel
RATE = 10.0
T0 = 1_000_000_000_000  # capture stamp of frame 0, ns


def _pose_at(x: float) -> np.ndarray:
    """T_cam_world of a nadir camera at (x, 0, 100) (its centre; rotation identity)."""
    return make_pose(np.eye(3), -np.array([x, 0.0, 100.0]))


def _stream():
    """20 frames at 10 Hz. Frames 0-4 tracked, 0.5 GSD off; 5-7 blind (failed); 8 cold, 0.2 GSD off; 9-13
    tracked, 2 GSD off (outside the 1 GSD confidence radius); frame 14 valid but 40 GSD off (wrong); 15-19
    tracked, 0.1 GSD off. Confidence falls with the error except for the wrong pose. The autopilot received the
    valid poses except the wrong one 50 ms after capture, the one of frame 3 at 120 ms (still before frame 4:
    the bridge sends in capture order)."""
    n = 20
    times = np.arange(n) / RATE
    truth = [_pose_at(4.0 * k) for k in range(n)]
    flight = Flight(RATE, truth, times, np.isin(np.arange(n), [5, 6, 7]),
                    [FlightEvent("blind", 0.5, 0.8), FlightEvent("yaw_turn", 1.0, 1.2)])
    plan = {k: ("tracking", "track", 0.5, 0.9) for k in range(5)}
    plan.update({k: ("lost", "track", None, 0.0) for k in (5, 6, 7)})
    plan[8] = ("tracking", "cold", 0.2, 0.95)
    plan.update({k: ("tracking", "track", 2.0, 0.6) for k in range(9, 14)})
    plan[14] = ("tracking", "track", 40.0, 0.99)
    plan.update({k: ("tracking", "track", 0.1, 0.97) for k in range(15, 20)})
    stamps = [T0 + int(k * 1e9 / RATE) for k in range(n)]
    records, odometry = {}, []
    for k, (state, stage, err_gsd, conf) in plan.items():
        s = stamps[k]
        if err_gsd is None:
            rec = ValidityRecord("failed", "over-exposed", 0.0, stage=stage, tracking_state=state)
        else:
            rec = ValidityRecord.with_pose("valid", "ok", T_cam_world=_pose_at(4.0 * k + err_gsd * GSD),
                                           confidence=conf, stage=stage, tracking_state=state)
            if k != 14:
                odometry.append({"arrival_ns": s + (120_000_000 if k == 3 else 50_000_000), "time_usec": s // 1000,
                                 "quality": round(1 + 99 * conf), "reset_counter": 1})
        records[s] = (s + 60_000_000, rec)
    return flight, StreamResult(stamps, records, odometry, (100.0, 101.0), 2.0, {})


def test_summary_figures_match_the_hand_count():
    flight, res = _stream()
    s = summarize_stream(res, flight, GSD)
    assert s["frames"] == 20 and s["statuses"] == {"valid": 17, "unreliable": 0, "failed": 3, "missing": 0}
    assert s["modes"] == {"track:valid": 16, "track:failed": 3, "cold:valid": 1}
    # the wrong pose (40 GSD > 20) is counted, with its time and stage
    assert s["valid_but_wrong"] == 1
    assert s["wrong"][0]["t_s"] == pytest.approx(1.4) and s["wrong"][0]["stage"] == "track"
    # 16 ODOMETRY: intervals 100 ms except over the blind gap (4 -> 8: 400 ms) and the wrong pose (13 -> 15: 200 ms)
    assert s["odometry_received"] == 16
    assert s["interval_ms_p50"] == pytest.approx(100.0)
    assert s["share_intervals_lt_200ms"] == pytest.approx(13 / 15, abs=1e-3)
    assert s["share_intervals_lt_250ms"] == pytest.approx(14 / 15, abs=1e-3)
    assert s["latency_ms_p50"] == pytest.approx(50.0) and s["latency_ms_max"] == pytest.approx(120.0)
    # accuracy over the 17 valid poses: 5 × 0.5, 1 × 0.2, 5 × 2, 1 × 40, 5 × 0.1 GSD -> median 0.5
    assert s["median_te_gsd"] == pytest.approx(0.5, abs=1e-6)
    # the blind segment ends at 0.8 s; frame 8 (cold, right) is the first valid pose after it
    blind = [r for r in s["reacquisition"] if r["event"] == "blind"]
    assert blind == [{"event": "blind", "loop": 0, "reacquired": True, "after_s": 0.0, "cold_relocalizations": 1}]
    assert all(r["event"] != "yaw_turn" for r in s["reacquisition"])
    assert [st for _t, st in s["transitions"]] == ["tracking", "lost", "tracking"]


def test_confidence_ranking_and_calibration():
    flight, res = _stream()
    s = summarize_stream(res, flight, GSD)
    # ranks: higher confidence with lower error except the wrong pose (highest confidence, largest error)
    rho = s["confidence_error_spearman"]
    assert rho is not None and -1.0 < rho < -0.3
    confs = [0.9] * 5 + [0.95] + [0.6] * 5 + [0.99] + [0.97] * 5
    assert s["confidence_mean"] == pytest.approx(np.mean(confs), abs=1e-3)
    # within 1 GSD (and 0.25°: rotations are exact here): the 0.5, 0.2 and 0.1 GSD poses, 11 of 17
    assert s["share_within_confidence_radius"] == pytest.approx(11 / 17, abs=1e-3)
