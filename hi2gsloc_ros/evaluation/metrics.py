"""Accuracy, reliability and latency metrics of a replayed flight.

Everything here is plain numpy over per-frame records, so the same numbers come out whether the frames were
localized in-process or through the ROS graph.

Definitions (the ones metrics.json and report.md use):
- TE: distance in metres between the estimated and the ground-truth camera centres; AE: rotation angle in degrees
  between the two camera orientations (clamped-trace formula, ``geometry.poses.pose_errors``).
- "unfiltered": every frame's estimate that has a pose, whatever its status (what the localizer produced before
  the consistency gate had its say). Recall = share of the frames with ground truth whose estimate is within
  both thresholds; a frame without a pose counts as a miss.
- "filtered": only the frames the gate accepted (status valid). Recall = share of the valid frames with ground
  truth within both thresholds (the paper's "after the gate" column); ``recall_of_all_frames`` divides the same
  count by every frame with ground truth instead (how much of the flight got a good pose out).
- valid-but-wrong: a valid frame whose error exceeds ``wrong_te_gsd`` GSD (or ``wrong_te_m`` metres when no GSD
  is known) or ``wrong_ae_deg`` degrees: the failures the gate should have caught and did not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hi2gsloc_ros.geometry.poses import pose_errors
from hi2gsloc_ros.localize.result import FAILED, STATUSES, UNRELIABLE, VALID

# (metres, degrees): the paper's four columns (500 cm/10°, 200 cm/5°, 5 cm/5°, 2 cm/2°) plus a few in between
# that separate "roughly right" from "good enough to fly on" for aerial scenes.
DEFAULT_METRIC_THRESHOLDS: tuple[tuple[float, float], ...] = (
    (5.0, 10.0),
    (2.0, 5.0),
    (0.5, 2.0),
    (0.25, 2.0),
    (0.05, 5.0),
    (0.05, 1.0),
    (0.02, 2.0),
)
# (multiples of the ground sampling distance, degrees): scale-free thresholds for synthetic and aerial scenes.
DEFAULT_GSD_THRESHOLDS: tuple[tuple[float, float], ...] = ((5.0, 1.0), (2.0, 0.5), (1.0, 0.2))
LATENCY_PERCENTILES = (50, 90, 99)


@dataclass
class FrameEval:
    """One replayed frame: what the localizer said and, where known, the ground truth."""

    stamp_ns: int
    status: str
    reason: str = ""
    T_cam_world: np.ndarray | None = None  # [4, 4] estimate (world-to-camera), None when no stage gave a pose
    T_gt_cam_world: np.ndarray | None = None  # [4, 4] ground truth, None when none matched this stamp
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"frame {self.stamp_ns}: status must be one of {STATUSES}, got {self.status!r}")

    def errors(self) -> tuple[float, float] | None:
        """(TE m, AE deg), or None when the pose or the ground truth is missing."""
        if self.T_cam_world is None or self.T_gt_cam_world is None:
            return None
        return pose_errors(self.T_cam_world, self.T_gt_cam_world)


@dataclass
class MetricsConfig:
    metric_thresholds: tuple[tuple[float, float], ...] = DEFAULT_METRIC_THRESHOLDS
    gsd_thresholds: tuple[tuple[float, float], ...] = DEFAULT_GSD_THRESHOLDS
    gsd_m: float | None = None  # ground sampling distance of the map (metres per pixel), None when unknown
    wrong_te_gsd: float = 20.0  # valid-but-wrong: TE above this many GSD ...
    wrong_te_m: float = 1.0  # ... or above this many metres when the GSD is unknown ...
    wrong_ae_deg: float = 5.0  # ... or AE above this many degrees

    def __post_init__(self) -> None:
        if self.gsd_m is not None and not (np.isfinite(self.gsd_m) and self.gsd_m > 0):
            raise ValueError(f"gsd_m must be a positive number, got {self.gsd_m!r}")


def threshold_key(te: float, ae: float, unit: str = "m") -> str:
    """Stable JSON key of a threshold pair, e.g. '0.05m_1deg' or '2gsd_0.5deg'."""
    return f"{te:g}{unit}_{ae:g}deg"


def recall(te: np.ndarray, ae: np.ndarray, te_max: float, ae_max: float) -> int:
    """How many of the (te, ae) pairs are within both thresholds (inclusive). NaN counts as a miss."""
    te = np.asarray(te, dtype=np.float64)
    ae = np.asarray(ae, dtype=np.float64)
    return int(np.count_nonzero((te <= te_max) & (ae <= ae_max)))


def percentiles(values, qs=LATENCY_PERCENTILES) -> dict[str, float | int | None]:
    """p50/p90/p99 (linear interpolation), mean and count of a list of numbers; None when empty."""
    v = np.asarray(list(values), dtype=np.float64)
    v = v[np.isfinite(v)]
    out: dict[str, float | int | None] = {"n": int(v.size)}
    for q in qs:
        out[f"p{q}"] = float(np.percentile(v, q)) if v.size else None
    out["mean"] = float(v.mean()) if v.size else None
    out["max"] = float(v.max()) if v.size else None
    return out


def _median(v: np.ndarray) -> float | None:
    return float(np.median(v)) if v.size else None


def frame_errors(frames: list[FrameEval]) -> tuple[np.ndarray, np.ndarray]:
    """TE [N] and AE [N] per frame, NaN where the pose or the ground truth is missing."""
    te = np.full(len(frames), np.nan)
    ae = np.full(len(frames), np.nan)
    for i, f in enumerate(frames):
        e = f.errors()
        if e is not None:
            te[i], ae[i] = e
    return te, ae


def _accuracy_block(te: np.ndarray, ae: np.ndarray, denominators: dict[str, int], cfg: MetricsConfig) -> dict:
    """Medians and recalls of the given errors (all finite); recall fractions over each named denominator."""
    block: dict = {
        "n": int(te.size),
        "median_te_m": _median(te),
        "median_ae_deg": _median(ae),
        "mean_te_m": float(te.mean()) if te.size else None,
        "mean_ae_deg": float(ae.mean()) if ae.size else None,
    }
    if cfg.gsd_m is not None:
        block["median_te_gsd"] = None if block["median_te_m"] is None else block["median_te_m"] / cfg.gsd_m

    def fractions(count: int) -> dict[str, float | None]:
        return {name: (count / d if d else None) for name, d in denominators.items()}

    block["recall"] = {}
    for te_max, ae_max in cfg.metric_thresholds:
        c = recall(te, ae, te_max, ae_max)
        block["recall"][threshold_key(te_max, ae_max)] = {"count": c, **fractions(c)}
    if cfg.gsd_m is not None:
        block["recall_gsd"] = {}
        for k_gsd, ae_max in cfg.gsd_thresholds:
            c = recall(te, ae, k_gsd * cfg.gsd_m, ae_max)
            block["recall_gsd"][threshold_key(k_gsd, ae_max, "gsd")] = {"count": c, **fractions(c)}
    return block


def compute_metrics(frames: list[FrameEval], cfg: MetricsConfig | None = None) -> dict:
    """The metrics.json dictionary for a list of frames (see the module docstring for the definitions).

    Metrics that need ground truth (or a GSD) are replaced by None with an explanation in ``notes`` when it is
    missing, so the caller can always write the file.
    """
    cfg = cfg or MetricsConfig()
    notes: list[str] = []
    n = len(frames)
    status = np.array([f.status for f in frames], dtype=object)
    has_pose = np.array([f.T_cam_world is not None for f in frames], dtype=bool)
    has_gt = np.array([f.T_gt_cam_world is not None for f in frames], dtype=bool)
    valid = status == VALID if n else np.zeros(0, dtype=bool)
    te, ae = frame_errors(frames)

    counts = {
        "frames": n,
        VALID: int(np.count_nonzero(valid)),
        UNRELIABLE: int(np.count_nonzero(status == UNRELIABLE)) if n else 0,
        FAILED: int(np.count_nonzero(status == FAILED)) if n else 0,
        "with_pose": int(np.count_nonzero(has_pose)),
        "with_ground_truth": int(np.count_nonzero(has_gt)),
        "valid_but_wrong": None,
    }
    wrong_te = cfg.wrong_te_gsd * cfg.gsd_m if cfg.gsd_m is not None else cfg.wrong_te_m
    out: dict = {
        "counts": counts,
        "gsd_m": cfg.gsd_m,
        "valid_but_wrong_thresholds": {
            "te_m": wrong_te,
            "te_gsd": cfg.wrong_te_gsd if cfg.gsd_m is not None else None,
            "ae_deg": cfg.wrong_ae_deg,
        },
        "unfiltered": None,
        "filtered": None,
    }
    if cfg.gsd_m is None:
        notes.append(
            f"GSD unknown: GSD recalls skipped, valid-but-wrong uses {cfg.wrong_te_m:g} m instead of "
            f"{cfg.wrong_te_gsd:g} GSD (give --gsd or a map/scene that records it)"
        )

    n_gt = int(np.count_nonzero(has_gt))
    if n_gt == 0:
        notes.append("no ground truth matched any frame: accuracy metrics skipped (poses are still written)")
    else:
        if n_gt < n:
            notes.append(f"{n - n_gt} of {n} frames had no ground truth within the stamp tolerance and are ignored "
                         "by the accuracy metrics")
        est = has_pose & has_gt
        out["unfiltered"] = _accuracy_block(te[est], ae[est], {"recall": n_gt}, cfg)
        acc = valid & has_gt
        out["filtered"] = _accuracy_block(
            te[acc], ae[acc], {"recall": int(np.count_nonzero(acc)), "recall_of_all_frames": n_gt}, cfg
        )
        wrong = acc & ((te > wrong_te) | (ae > cfg.wrong_ae_deg))
        counts["valid_but_wrong"] = int(np.count_nonzero(wrong))
        # The other side of the gate: poses it rejected although they were within the wrong-thresholds.
        rejected_ok = (~valid) & est & (te <= wrong_te) & (ae <= cfg.wrong_ae_deg)
        counts["rejected_but_right"] = int(np.count_nonzero(rejected_ok))

    stages: dict[str, list[float]] = {}
    for f in frames:
        for k, v in f.timings_ms.items():
            stages.setdefault(k, []).append(float(v))
    out["latency_ms"] = {k: percentiles(v) for k, v in sorted(stages.items())}
    out["notes"] = notes
    return out


def match_stamps(query_ns, ref_ns, tolerance_ns: int) -> np.ndarray:
    """Index into ``ref_ns`` of the nearest reference stamp for each query stamp, -1 when none is within the
    tolerance (inclusive). ``ref_ns`` need not be sorted."""
    q = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    r = np.asarray(ref_ns, dtype=np.int64).reshape(-1)
    out = np.full(q.size, -1, dtype=np.int64)
    if r.size == 0 or q.size == 0:
        return out
    order = np.argsort(r, kind="stable")
    rs = r[order]
    pos = np.searchsorted(rs, q)
    lo = np.clip(pos - 1, 0, rs.size - 1)
    hi = np.clip(pos, 0, rs.size - 1)
    d_lo = np.abs(q - rs[lo])
    d_hi = np.abs(rs[hi] - q)
    best = np.where(d_hi < d_lo, hi, lo)
    d = np.minimum(d_lo, d_hi)
    ok = d <= int(tolerance_ns)
    out[ok] = order[best[ok]]
    return out
