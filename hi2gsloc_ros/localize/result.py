"""The result of localizing one image: what the localizer, the CLI, the nodes, the replay and the MAVLink bridge
exchange. Plain dataclasses, no ROS.

Status semantics (every result carries one, with a human-readable reason):
- "valid": a pose passed the consistency gate; only these are ever published as poses or sent to an autopilot.
- "unreliable": a pose exists but consecutive dense iterates disagree beyond the gate (or another sanity check
  failed); it is reported, never published as a pose.
- "failed": no usable pose (too few matches / inliers, bad input, ...). ``T_cam_world`` may be None.
There is never an identity pose standing in for a failure.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hi2gsloc_ros.geometry.poses import camera_center, qvec_tvec_from_pose

VALID = "valid"
UNRELIABLE = "unreliable"
FAILED = "failed"
STATUSES = (VALID, UNRELIABLE, FAILED)


@dataclass
class StageEstimate:
    """One stage's pose estimate (sparse, or one dense iteration)."""

    name: str  # "sparse" or "dense_1", "dense_2", ...
    T_cam_world: np.ndarray | None  # [4, 4] world-to-camera, or None when the stage produced nothing
    num_matches: int = 0
    num_inliers: int = 0
    reason: str = ""  # why the stage kept the previous pose or produced nothing; empty when fine
    # True when the stage converged, but to a pose beyond its jump limit from the pose it started at (the
    # photometric stage): it kept the previous pose, and the two disagree by more than that pose's own error
    # should be, so the gate does not call the result valid.
    disagrees: bool = False

    def to_dict(self) -> dict:
        d: dict = {"num_matches": int(self.num_matches), "num_inliers": int(self.num_inliers)}
        if self.T_cam_world is not None:
            q, t = qvec_tvec_from_pose(self.T_cam_world)
            d["qvec"] = [float(v) for v in q]
            d["tvec"] = [float(v) for v in t]
        if self.reason:
            d["reason"] = self.reason
        return d


@dataclass
class LocalizationResult:
    status: str
    reason: str
    T_cam_world: np.ndarray | None  # [4, 4] final pose (world = map frame), None when no stage produced one
    sparse: StageEstimate | None = None
    dense: list[StageEstimate] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)  # "features", "sparse", "dense", "total", ...
    # Confidence in [0, 1] derived from inlier counts / ratios (see Localizer docs); 0 for failed results.
    confidence: float = 0.0
    # 6x6 covariance over (x, y, z, rot x, rot y, rot z) of the camera pose in the map frame, or None.
    covariance: np.ndarray | None = None
    # The photometric refinement after the dense iterations (None when disabled or not reached).
    photometric: StageEstimate | None = None

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        if self.status == VALID and self.T_cam_world is None:
            raise ValueError("a valid result must carry a pose")

    @property
    def is_valid(self) -> bool:
        return self.status == VALID

    def camera_position(self) -> np.ndarray | None:
        return None if self.T_cam_world is None else camera_center(self.T_cam_world)

    def to_json_dict(self, name: str) -> dict:
        """The DESIGN.md §3 JSON-lines record for image ``name``."""
        d: dict = {"name": name, "status": self.status, "reason": self.reason}
        if self.T_cam_world is not None:
            q, t = qvec_tvec_from_pose(self.T_cam_world)
            d["qvec"] = [float(v) for v in q]
            d["tvec"] = [float(v) for v in t]
        d["stages"] = {
            "sparse": self.sparse.to_dict() if self.sparse is not None else None,
            "dense": [s.to_dict() for s in self.dense],
        }
        if self.photometric is not None:
            d["stages"]["photometric"] = self.photometric.to_dict()
        d["timings_ms"] = {k: float(v) for k, v in self.timings_ms.items()}
        d["confidence"] = float(self.confidence)
        return d
