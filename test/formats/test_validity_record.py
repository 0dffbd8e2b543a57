"""The validity record's one encoder and decoder: round trips, the exact wire strings, named errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hi2gsloc_ros.formats.validity_record import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    ValidityRecord,
    ValidityRecordError,
    level_of_status,
)
from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.localize.result import LocalizationResult, StageEstimate

T = look_at(np.array([3.0, 4.0, 50.0]), np.array([3.5, 4.0, 0.0]), up=np.array([0.0, 1.0, 0.0]))

RECORDS = [
    ValidityRecord("valid", "", 0.8, 40, 50, {"total": 3.0, "queue": 1.25}, "dense"),
    ValidityRecord("unreliable", "iterates disagree by 31.2 deg", 0.25, 30, 80, {"dense": 12.5}, "dense"),
    ValidityRecord("failed", "no camera info received on /camera/camera_info", 0.0, 0, 0, {}, "input"),
    ValidityRecord.with_pose("unreliable", "gate", T_cam_world=T, confidence=0.5, inliers=9, matches=11),
    ValidityRecord("failed", "written by a tool without confidence", None),
]


@pytest.mark.parametrize("record", RECORDS, ids=lambda r: f"{r.status}-{r.stage or 'nostage'}")
def test_round_trip(record):
    pairs = record.to_key_values()
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in pairs)
    back = ValidityRecord.from_key_values(pairs, message=record.message, level=record.level)
    expected_reason = record.reason or record.status  # an empty reason travels as the status name
    assert back == ValidityRecord(record.status, expected_reason, record.confidence, record.inliers, record.matches,
                                  record.timings_ms, record.stage, record.qvec, record.tvec)
    assert back.to_key_values() == pairs  # decoding and re-encoding never changes a byte


def test_wire_strings_are_the_documented_layout():
    r = ValidityRecord.with_pose("valid", "", T_cam_world=T, confidence=0.123456789, inliers=5, matches=9,
                                 timings_ms={"a": 1.23456, "b": 2}, stage="dense")
    pairs = r.to_key_values()
    assert [k for k, _ in pairs] == ["status", "confidence", "inliers", "matches", "timings_ms", "stage", "qvec",
                                     "tvec"]
    d = dict(pairs)
    assert d["confidence"] == "0.123457" and d["inliers"] == "5" and d["timings_ms"] == '{"a":1.235,"b":2.0}'
    # qvec/tvec keep full float precision: the pose comes back bit-exact.
    back = ValidityRecord.from_key_values(pairs)
    np.testing.assert_array_equal(back.T_cam_world[:3, 3], r.T_cam_world[:3, 3])
    assert json.loads(d["qvec"]) == list(r.qvec)
    assert (r.level, r.message) == (LEVEL_OK, "valid")


def test_from_result_takes_the_last_stage_and_extra_timings():
    res = LocalizationResult("valid", "", T, StageEstimate("sparse", T, 10, 9), [StageEstimate("dense_1", T, 50, 40)],
                             {"total": 3.0}, 0.8)
    r = ValidityRecord.from_result(res, {"queue": 1.0})
    assert (r.status, r.inliers, r.matches, r.stage, r.confidence) == ("valid", 40, 50, "dense", 0.8)
    assert r.timings_ms == {"total": 3.0, "queue": 1.0}
    np.testing.assert_allclose(r.T_cam_world, T, atol=1e-12)
    sparse_only = LocalizationResult("failed", "too few inliers", None, StageEstimate("sparse", None, 7, 3))
    r = ValidityRecord.from_result(sparse_only)
    assert (r.inliers, r.matches, r.qvec, r.T_cam_world) == (3, 7, None, None)


def test_level_gives_the_status_of_a_record_without_one():
    assert ValidityRecord.from_key_values([("confidence", "0.5")], level=LEVEL_WARN).status == "unreliable"
    r = ValidityRecord.from_key_values([], message="no pose", level=LEVEL_ERROR)
    assert (r.status, r.reason, r.confidence, r.timings_ms) == ("failed", "no pose", None, {})
    assert [level_of_status(s) for s in ("valid", "unreliable", "failed")] == [0, 1, 2]


@pytest.mark.parametrize("pairs, level, match", [
    ([("status", "maybe")], None, "status 'maybe' is not one of"),
    ([("status", "valid")], LEVEL_ERROR, "level 2 contradicts status 'valid'"),
    ([("confidence", "0.5")], 3, "no status key and no level"),
    ([("status", "valid"), ("confidence", "high")], None, "confidence 'high' is not a number"),
    ([("status", "valid"), ("inliers", "3.5")], None, "inliers '3.5' is not an integer"),
    ([("status", "valid"), ("timings_ms", "{total: 3}")], None, "timings_ms .* is not JSON"),
    ([("status", "valid"), ("timings_ms", "[1, 2]")], None, "timings_ms must be a JSON object of numbers"),
    ([("status", "valid"), ("qvec", "[1, 0, 0, 0]")], None, "tvec is missing"),
    ([("status", "valid"), ("qvec", "[1, 0, 0]"), ("tvec", "[0, 0, 0]")], None, "qvec must be a JSON list of 4"),
    ([("status", "valid"), ("tvec", "[0, NaN, 0]"), ("qvec", "[1, 0, 0, 0]")], None,
     "tvec must be a JSON list of 3 finite"),
    ([("status", "valid"), ("status", "failed")], None, "key 'status' appears twice"),
    ([("status",)], None, r"must be a \(key, value\) pair"),
])
def test_malformed_records_raise_a_named_error(pairs, level, match):
    with pytest.raises(ValidityRecordError, match=match):
        ValidityRecord.from_key_values(pairs, level=level)


def test_keys_of_other_writers_are_ignored():
    # The replay's estimates bag adds te_m / ae_deg to its records.
    r = ValidityRecord.from_key_values([("status", "valid"), ("te_m", "0.3"), ("te_m", "0.4")], level=LEVEL_OK)
    assert r.status == "valid"


def test_invalid_records_cannot_be_built():
    with pytest.raises(ValidityRecordError, match="unknown status 'maybe'"):
        ValidityRecord("maybe")
    with pytest.raises(ValidityRecordError, match="qvec and tvec come together"):
        ValidityRecord("valid", qvec=(1.0, 0.0, 0.0, 0.0))
