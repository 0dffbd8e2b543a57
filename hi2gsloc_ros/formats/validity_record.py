"""The per-image validity record of ``/hi2gsloc/validity``: its one encoder and its one decoder. No rclpy.

On the wire the record is a diagnostic_msgs/DiagnosticArray with one DiagnosticStatus (``nodes.conversions``
wraps and unwraps that message; the replay and the MAVLink bridge decode through it):

- header.stamp = the image stamp, header.frame_id = the image frame (both outside this record);
- status[0].level = ``level_of_status(status)``: 0 OK (valid), 1 WARN (unreliable), 2 ERROR (failed);
- status[0].message = the reason, or the status name when the reason is empty (``ValidityRecord.message``);
- status[0].values, in this order (``to_key_values``):

  ============  ====================================================================================
  key           value
  ============  ====================================================================================
  status        "valid" | "unreliable" | "failed"
  confidence    float, ``%.6g`` (absent only in records written by other tools)
  inliers       int, inliers of the last stage that ran
  matches       int, matches of that stage
  timings_ms    JSON object, compact separators, each value rounded to 0.001 ms
  stage         which step decided ("dense", "input", "pairing", ...)
  qvec, tvec    JSON lists (full float precision), COLMAP world-to-camera in ``map``; present exactly when
                a pose exists, also for unreliable results (evaluation scores them; never published as poses)
  tracking      the tracker's state after this image ("initializing" | "tracking" | "lost"); only in
                records of the tracker node (stage "track" or "cold")
  reset_counter int, incremented by the tracker on every (re)start from a cold pose (MAVLink's
                reset_counter); with ``tracking``
  ============  ====================================================================================

Decoding is strict about what is present (a value that does not parse, an unknown status, a status that
contradicts the level, a duplicated key, qvec without tvec) and lenient about what is absent (inliers, matches,
timings_ms, stage default to empty), so a record from a minimal writer still reads.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from hi2gsloc_ros.geometry.poses import pose_from_qvec_tvec, qvec_tvec_from_pose
from hi2gsloc_ros.localize.result import FAILED, STATUSES, UNRELIABLE, VALID, LocalizationResult

# diagnostic_msgs/DiagnosticStatus levels (OK, WARN, ERROR, STALE) as plain ints: this layer has no ROS types.
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR, LEVEL_STALE = 0, 1, 2, 3
LEVEL_OF_STATUS = {VALID: LEVEL_OK, UNRELIABLE: LEVEL_WARN, FAILED: LEVEL_ERROR}
STATUS_OF_LEVEL = {v: k for k, v in LEVEL_OF_STATUS.items()}

KEYS = ("status", "confidence", "inliers", "matches", "timings_ms", "stage", "qvec", "tvec", "tracking",
        "reset_counter")
TRACKING_STATES = ("initializing", "tracking", "lost")


class ValidityRecordError(ValueError):
    """A validity record that cannot be encoded or decoded; the message names the key and the value."""


def level_of_status(status: str) -> int:
    """The DiagnosticStatus level (0 / 1 / 2) a record of ``status`` carries."""
    try:
        return LEVEL_OF_STATUS[status]
    except KeyError:
        raise ValidityRecordError(f"unknown status {status!r}; expected one of {STATUSES}") from None


def _float_text(v: float) -> str:
    return f"{float(v):.6g}"


def _json_text(v) -> str:
    return json.dumps(v, separators=(",", ":"))


@dataclass(frozen=True)
class ValidityRecord:
    """What one validity record says about one image.

    ``confidence`` None means the record carried none (a foreign writer); the encoder then omits the key.
    ``qvec`` [4] (w, x, y, z) and ``tvec`` [3]: the estimate as COLMAP T_cam_world, both or neither.
    """

    status: str
    reason: str = ""
    confidence: float | None = 0.0
    inliers: int = 0
    matches: int = 0
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    stage: str = ""
    qvec: tuple[float, float, float, float] | None = None
    tvec: tuple[float, float, float] | None = None
    tracking_state: str = ""  # "" = not from the tracker
    reset_counter: int | None = None

    def __post_init__(self) -> None:
        level_of_status(self.status)
        if self.tracking_state not in ("", *TRACKING_STATES):
            raise ValidityRecordError(f"tracking state {self.tracking_state!r} is not one of {TRACKING_STATES}")
        if (self.qvec is None) != (self.tvec is None):
            raise ValidityRecordError("qvec and tvec come together: one of them is missing")
        if self.qvec is not None and self.tvec is not None and (len(self.qvec) != 4 or len(self.tvec) != 3):
            raise ValidityRecordError(f"qvec needs 4 values and tvec 3, got {len(self.qvec)} and {len(self.tvec)}")

    # ---------------------------------------------------------------------------------------- derived
    @property
    def level(self) -> int:
        return LEVEL_OF_STATUS[self.status]

    @property
    def message(self) -> str:
        """DiagnosticStatus.message: the reason, or the status name when there is none (never empty)."""
        return self.reason or self.status

    @property
    def T_cam_world(self) -> np.ndarray | None:
        """[4, 4] world-to-camera from qvec/tvec, or None when the record carries no pose."""
        if self.qvec is None or self.tvec is None:
            return None
        return pose_from_qvec_tvec(np.asarray(self.qvec, dtype=np.float64), np.asarray(self.tvec, dtype=np.float64))

    # ---------------------------------------------------------------------------------------- builders
    @classmethod
    def with_pose(cls, status: str, reason: str = "", *, T_cam_world: np.ndarray | None = None,
                  **fields) -> ValidityRecord:
        """A record whose qvec/tvec come from ``T_cam_world`` [4, 4] (world-to-camera) when one is given."""
        if T_cam_world is not None:
            q, t = qvec_tvec_from_pose(T_cam_world)
            fields["qvec"] = tuple(float(v) for v in q)
            fields["tvec"] = tuple(float(v) for v in t)
        return cls(status, reason, **fields)

    @classmethod
    def from_result(cls, result: LocalizationResult, extra_timings: Mapping[str, float] | None = None,
                    stage: str = "dense", tracking_state: str = "", reset_counter: int | None = None
                    ) -> ValidityRecord:
        """The record of a localizer result: counts of its last stage (dense if any ran, else photometric for a
        tracked frame, else sparse), its timings plus ``extra_timings`` (node-side queue / transport times), its
        pose when it has one, and the tracker's state and reset counter for the tracker's records."""
        last = result.dense[-1] if result.dense else (result.photometric or result.sparse)
        if stage == "track" and result.photometric is not None and result.photometric.T_cam_world is not None:
            last = result.photometric  # a tracked pose is the photometric stage's (after a dense fallback too)
        timings = dict(result.timings_ms)
        timings.update(extra_timings or {})
        return cls.with_pose(result.status, result.reason, T_cam_world=result.T_cam_world,
                             confidence=float(result.confidence),
                             inliers=int(last.num_inliers) if last is not None else 0,
                             matches=int(last.num_matches) if last is not None else 0,
                             timings_ms=timings, stage=stage, tracking_state=tracking_state,
                             reset_counter=reset_counter)

    # ------------------------------------------------------------------------------------------ encode
    def to_key_values(self) -> list[tuple[str, str]]:
        """The (key, value) strings of DiagnosticStatus.values, in wire order (see the module docstring)."""
        kv = [("status", self.status)]
        if self.confidence is not None:
            kv.append(("confidence", _float_text(self.confidence)))
        kv += [
            ("inliers", str(int(self.inliers))),
            ("matches", str(int(self.matches))),
            ("timings_ms", _json_text({str(k): round(float(v), 3) for k, v in self.timings_ms.items()})),
            ("stage", str(self.stage)),
        ]
        if self.qvec is not None and self.tvec is not None:
            kv += [("qvec", _json_text([float(v) for v in self.qvec])),
                   ("tvec", _json_text([float(v) for v in self.tvec]))]
        if self.tracking_state:
            kv.append(("tracking", self.tracking_state))
        if self.reset_counter is not None:
            kv.append(("reset_counter", str(int(self.reset_counter))))
        return kv

    # ------------------------------------------------------------------------------------------ decode
    @classmethod
    def from_key_values(cls, pairs: Iterable[tuple[str, str]], *, message: str | None = None,
                        level: int | None = None) -> ValidityRecord:
        """Decode DiagnosticStatus.values (``pairs`` of strings); ``message`` (DiagnosticStatus.message) becomes
        the reason, ``level`` (0..3) is checked against the status, or gives it when the record has no status key.
        Raises ValidityRecordError naming the key on a malformed record. Keys not listed in ``KEYS`` are kept by
        the caller's message but ignored here (evaluation adds te_m / ae_deg, for instance)."""
        vals: dict[str, str] = {}
        for pair in pairs:
            try:
                k, v = pair
            except (TypeError, ValueError):
                raise ValidityRecordError(f"a record entry must be a (key, value) pair, got {pair!r}") from None
            k, v = str(k), str(v)
            if k in vals and k in KEYS:
                raise ValidityRecordError(f"key {k!r} appears twice ({vals[k]!r}, {v!r})")
            vals[k] = v

        if "status" in vals:
            status = vals["status"]
            if status not in STATUSES:
                raise ValidityRecordError(f"status {status!r} is not one of {STATUSES}")
            if level is not None and int(level) != LEVEL_OF_STATUS[status]:
                raise ValidityRecordError(f"level {int(level)} contradicts status {status!r} "
                                          f"(expected level {LEVEL_OF_STATUS[status]})")
        elif level is not None and int(level) in STATUS_OF_LEVEL:
            status = STATUS_OF_LEVEL[int(level)]
        else:
            raise ValidityRecordError(f"no status key and no level that names one (level {level!r})")

        def number(key: str, kind, default):
            if key not in vals:
                return default
            try:
                return kind(vals[key])
            except ValueError:
                raise ValidityRecordError(f"{key} {vals[key]!r} is not {'an integer' if kind is int else 'a number'}"
                                          ) from None

        timings: dict[str, float] = {}
        if "timings_ms" in vals:
            try:
                t = json.loads(vals["timings_ms"])
            except json.JSONDecodeError as e:
                raise ValidityRecordError(f"timings_ms {vals['timings_ms']!r} is not JSON: {e}") from None
            if not isinstance(t, dict) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                  for x in t.values()):
                raise ValidityRecordError(f"timings_ms must be a JSON object of numbers, got {vals['timings_ms']!r}")
            timings = {str(k): float(x) for k, x in t.items()}

        def vector(key: str, n: int):
            if key not in vals:
                return None
            try:
                v = json.loads(vals[key])
            except json.JSONDecodeError as e:
                raise ValidityRecordError(f"{key} {vals[key]!r} is not JSON: {e}") from None
            if (not isinstance(v, list) or len(v) != n
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                               for x in v)):
                raise ValidityRecordError(f"{key} must be a JSON list of {n} finite numbers, got {vals[key]!r}")
            return tuple(float(x) for x in v)

        qvec, tvec = vector("qvec", 4), vector("tvec", 3)
        if (qvec is None) != (tvec is None):
            raise ValidityRecordError(f"{'tvec' if tvec is None else 'qvec'} is missing: qvec and tvec come together")
        return cls(status=status, reason="" if message is None else str(message),
                   confidence=number("confidence", float, None), inliers=number("inliers", int, 0),
                   matches=number("matches", int, 0), timings_ms=timings, stage=vals.get("stage", ""),
                   qvec=qvec, tvec=tvec, tracking_state=vals.get("tracking", ""),
                   reset_counter=number("reset_counter", int, None))


__all__ = ["KEYS", "TRACKING_STATES", "LEVEL_ERROR", "LEVEL_OF_STATUS", "LEVEL_OK", "LEVEL_STALE", "LEVEL_WARN",
           "STATUS_OF_LEVEL", "ValidityRecord", "ValidityRecordError", "level_of_status"]
