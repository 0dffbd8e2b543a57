import json
import math

import numpy as np
import pytest

from hi2gsloc_ros.evaluation.metrics import (
    FrameEval,
    MetricsConfig,
    compute_metrics,
    match_stamps,
    percentiles,
    threshold_key,
)
from hi2gsloc_ros.evaluation.plots import write_plots
from hi2gsloc_ros.evaluation.report import summary_text, write_report_md
from hi2gsloc_ros.formats.tum import TumError, format_stamp_ns, parse_stamp_ns, read_tum, tum_line, write_tum
from hi2gsloc_ros.geometry.poses import axis_angle_to_rotmat, invert_pose, look_at, make_pose, pose_errors

GT = look_at(np.array([0.0, 0.0, 50.0]), np.array([0.0, 0.0, 0.0]), up=(0.0, 1.0, 0.0))


def perturbed(te_m: float, ae_deg: float) -> np.ndarray:
    """GT moved by exactly te_m (camera centre along world x) and rotated by exactly ae_deg (about the optical
    axis, which keeps the centre where it is)."""
    C = invert_pose(GT)
    R = C[:3, :3] @ axis_angle_to_rotmat(np.array([0.0, 0.0, math.radians(ae_deg)]))
    return invert_pose(make_pose(R, C[:3, 3] + np.array([te_m, 0.0, 0.0])))


def frame(i, status, te=None, ae=None, gt=True, timings=None):
    T = perturbed(te, ae) if te is not None else None
    return FrameEval(1_000_000_000 * i, status, "", T, GT if gt else None, timings or {})


def test_perturbed_errors_are_exact():
    te, ae = pose_errors(perturbed(0.3, 7.0), GT)
    assert te == pytest.approx(0.3, abs=1e-9)
    assert ae == pytest.approx(7.0, abs=1e-6)


def hand_made_frames():
    # valid: TE 0.01/0.03/0.10/3.0 m, AE 0.5/0.5/1.5/20°; unreliable with a pose: 0.5 m/30°; failed without pose;
    # one valid frame without ground truth (ignored by accuracy, counted in the status counts).
    return [
        frame(0, "valid", 0.01, 0.5, timings={"total": 100.0, "sparse": 40.0}),
        frame(1, "valid", 0.03, 0.5, timings={"total": 200.0, "sparse": 50.0}),
        frame(2, "valid", 0.10, 1.5, timings={"total": 300.0, "sparse": 60.0}),
        frame(3, "valid", 3.0, 20.0, timings={"total": 400.0}),
        frame(4, "unreliable", 0.5, 30.0, timings={"total": 500.0}),
        frame(5, "failed", timings={"total": 50.0}),
        frame(6, "valid", 0.01, 0.1, gt=False),
    ]


def test_compute_metrics_exact_values():
    m = compute_metrics(hand_made_frames(), MetricsConfig(gsd_m=0.05))
    c = m["counts"]
    assert (c["frames"], c["valid"], c["unreliable"], c["failed"]) == (7, 5, 1, 1)
    assert c["with_pose"] == 6 and c["with_ground_truth"] == 6
    # valid-but-wrong: TE > 20 GSD = 1 m or AE > 5°: only frame 3. The unreliable frame (0.5 m, 30°) is wrong,
    # so the gate rejected nothing that was right.
    assert c["valid_but_wrong"] == 1
    assert c["rejected_but_right"] == 0
    assert m["valid_but_wrong_thresholds"]["te_m"] == pytest.approx(1.0)

    unf, fil = m["unfiltered"], m["filtered"]
    assert unf["n"] == 5 and fil["n"] == 4
    assert unf["median_te_m"] == pytest.approx(0.10, abs=1e-9)  # of 0.01, 0.03, 0.10, 3.0, 0.5
    assert unf["median_ae_deg"] == pytest.approx(1.5, abs=1e-6)
    assert fil["median_te_m"] == pytest.approx((0.03 + 0.10) / 2, abs=1e-9)
    assert fil["median_ae_deg"] == pytest.approx(1.0, abs=1e-6)
    assert fil["median_te_gsd"] == pytest.approx(0.065 / 0.05, abs=1e-7)

    # 5 m/10°: frames 0,1,2 (frame 3 has 20°, frame 4 30°); over the 6 GT frames unfiltered, over 4 valid filtered.
    r = unf["recall"][threshold_key(5.0, 10.0)]
    assert r["count"] == 3 and r["recall"] == pytest.approx(3 / 6)
    r = fil["recall"][threshold_key(5.0, 10.0)]
    assert r["count"] == 3 and r["recall"] == pytest.approx(3 / 4) and r["recall_of_all_frames"] == pytest.approx(0.5)
    # 0.05 m/1°: frames 0, 1.  0.02 m/2°: frame 0.  0.05 m/5°: frames 0, 1.
    assert fil["recall"]["0.05m_1deg"]["count"] == 2
    assert fil["recall"]["0.02m_2deg"]["count"] == 1
    assert unf["recall"]["0.05m_5deg"]["count"] == 2
    # GSD = 5 cm: 5 GSD/1° = 0.25 m/1°: frames 0, 1;  1 GSD/0.2° = 0.05 m/0.2°: none (AE 0.5°).
    assert fil["recall_gsd"]["5gsd_1deg"]["count"] == 2
    assert fil["recall_gsd"]["1gsd_0.2deg"]["count"] == 0

    lat = m["latency_ms"]
    assert lat["total"]["n"] == 6
    assert lat["total"]["p50"] == pytest.approx(250.0)  # of 50, 100, 200, 300, 400, 500
    assert lat["sparse"]["p50"] == pytest.approx(50.0) and lat["sparse"]["max"] == pytest.approx(60.0)
    assert any("no ground truth" in n for n in m["notes"])  # frame 6
    json.dumps(m)  # JSON-serialisable as is


def test_metrics_without_ground_truth_or_gsd():
    frames = [frame(i, "valid", 0.01, 0.1, gt=False) for i in range(3)]
    m = compute_metrics(frames)
    assert m["unfiltered"] is None and m["filtered"] is None
    assert m["counts"]["valid"] == 3 and m["counts"]["valid_but_wrong"] is None
    assert any("no ground truth matched any frame" in n for n in m["notes"])
    assert any("GSD unknown" in n for n in m["notes"])
    assert "no ground truth" in summary_text(m)


def test_metrics_without_gsd_uses_metric_wrong_threshold():
    frames = [frame(0, "valid", 0.9, 0.1), frame(1, "valid", 1.1, 0.1)]
    m = compute_metrics(frames, MetricsConfig(wrong_te_m=1.0))
    assert m["counts"]["valid_but_wrong"] == 1
    assert "recall_gsd" not in m["filtered"]


def test_empty_flight():
    m = compute_metrics([])
    assert m["counts"]["frames"] == 0 and m["latency_ms"] == {}


def test_percentiles():
    p = percentiles([1.0, 2.0, 3.0, 4.0, float("nan")])
    assert p["n"] == 4 and p["p50"] == pytest.approx(2.5) and p["p90"] == pytest.approx(3.7)
    assert percentiles([])["p50"] is None


def test_match_stamps():
    ref = [300, 100, 200]
    idx = match_stamps([100, 149, 151, 260, 299, 1000], ref, tolerance_ns=40)
    assert idx.tolist() == [1, -1, -1, 0, 0, -1]
    assert match_stamps([5], [], 10).tolist() == [-1]


def test_bad_frame_status():
    with pytest.raises(ValueError, match="status must be one of"):
        FrameEval(0, "ok")


@pytest.mark.parametrize("stamp_ns", [0, 1, 999_999_999, 1_700_000_000_123_456_789])
def test_stamp_text_round_trip(stamp_ns):
    assert parse_stamp_ns(format_stamp_ns(stamp_ns)) == stamp_ns


def test_parse_stamp_forms():
    assert parse_stamp_ns("12") == 12_000_000_000
    assert parse_stamp_ns("1.5") == 1_500_000_000
    assert parse_stamp_ns("1.0000000005") == 1_000_000_001  # tenth decimal rounds
    assert parse_stamp_ns("1e-3") == 1_000_000
    with pytest.raises(ValueError, match="not a timestamp"):
        parse_stamp_ns("abc")


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    stamps = [1_700_000_000_000_000_001 + i * 33_333_333 for i in range(5)]
    poses = [make_pose(axis_angle_to_rotmat(rng.normal(size=3)), rng.normal(size=3) * 100) for _ in stamps]
    p = write_tum(tmp_path / "t.tum", stamps, poses)
    s2, P2 = read_tum(p)
    assert s2.tolist() == stamps
    np.testing.assert_allclose(P2, np.array(poses), atol=1e-8)
    # TUM order: t, position, then qx qy qz qw
    parts = tum_line(0, make_pose(np.eye(3), [1, 2, 3])).split()
    assert parts == ["0.000000000", "1.000000000", "2.000000000", "3.000000000", "0.000000000", "0.000000000",
                     "0.000000000", "1.000000000"]


def test_tum_errors(tmp_path):
    with pytest.raises(TumError, match="does not exist"):
        read_tum(tmp_path / "missing.tum")
    bad = tmp_path / "bad.tum"
    bad.write_text("# header\n1.0 1 2 3 0 0 0 1\n2.0 1 2 3 0 0 0\n")
    with pytest.raises(TumError, match=r"bad.tum:3: expected 8 values"):
        read_tum(bad)
    bad.write_text("1.0 1 2 3 0 0 0 0\n")
    with pytest.raises(TumError, match=r"bad.tum:1: quaternion must be finite and non-zero"):
        read_tum(bad)


def test_plots_and_report_files(tmp_path):
    frames = hand_made_frames()
    m = compute_metrics(frames, MetricsConfig(gsd_m=0.05))
    plots = write_plots(tmp_path, frames, gsd_m=0.05)
    assert set(plots) == {"trajectory_top", "trajectory_3d", "errors_over_time", "error_histograms", "latency"}
    for f in plots.values():
        data = (tmp_path / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    md = write_report_md(tmp_path, m, plots, {"mode": "test", "bag": "/x/y"}).read_text()
    for f in plots.values():
        assert f"]({f})" in md  # relative links
    assert "| 5 | 1 | 1 | 1 | 0 | 7 |" in md  # valid, unreliable, failed, valid-but-wrong, rejected-but-right
    assert "recall 5m / 10°" in md
    text = summary_text(m)
    assert "valid 5, unreliable 1, failed 1" in text and "median TE" in text
