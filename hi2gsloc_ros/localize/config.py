"""Settings of the localizer, one section per stage (hloc-style: each stage owns its small config).

``LocalizerConfig.from_dict`` is the one way to build it from a dict, a YAML file (``hi2gsloc-localize --config``)
or the ROS parameters (``localizer.<section>.<field>``, e.g. ``localizer.dense.num_iterations``). Defaults follow
METHOD.md (STDLoc / Hi²-GSLoc settings) unless noted.

The flat keys of earlier releases (``num_dense_iterations``, ``min_sparse_inliers``, ...; ``LEGACY_FLAT_KEYS``)
are still accepted by ``from_dict`` and as ROS parameters, with a warning naming the new key.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from hi2gsloc_ros.localize.covariance import CovarianceConfig
from hi2gsloc_ros.localize.matching import MATCHERS, SUBPIXEL_METHODS
from hi2gsloc_ros.localize.photometric import FLOW_METHODS, PhotometricConfig
from hi2gsloc_ros.localize.pnp import BACKENDS as PNP_BACKENDS
from hi2gsloc_ros.settings import settings_from_dict, settings_to_dict

log = logging.getLogger(__name__)

DETECTORS = ("lgd", "xfeat")
COARSE_SOURCES = ("pool", "extractor")
RENDER_BACKENDS = ("auto", "cpu", "torch", "numba", "gsplat")


class LocalizerError(ValueError):
    """The localizer cannot be set up (bad configuration or an unusable map); the message names the cause."""


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise LocalizerError(message)


@dataclass
class FeaturesConfig:
    """The query's dense features (``localize.features``) and the scale check against the map."""

    extractor: str = ""  # dense extractor name; "" = the one the map was built with (manifest)
    fine_long_edge: int = 0  # fine-grid long edge in px (matching/render resolution); 0 = the map's (else 640)
    # refuse queries whose fine-pixel angular size differs more than this (either way) from the map's
    max_scale_ratio: float = 4.0
    # refuse queries with more than this share of clipped pixels (all channels >= 250 or <= 5: over-exposed,
    # lens covered) before any stage runs: nothing in them can be matched, and a cold relocalization of one
    # costs seconds the next usable frame then waits for. 1 = off.
    max_clipped_fraction: float = 0.6

    def __post_init__(self) -> None:
        _check(self.fine_long_edge >= 0, f"features.fine_long_edge must be >= 0, got {self.fine_long_edge}")
        _check(self.max_scale_ratio >= 1, f"features.max_scale_ratio must be >= 1, got {self.max_scale_ratio}")
        _check(0 < self.max_clipped_fraction <= 1,
               f"features.max_clipped_fraction must be in (0, 1], got {self.max_clipped_fraction}")


@dataclass
class SparseConfig:
    """Keypoints, landmark matching and PnP for the initial pose (``localize.sparse``)."""

    detector: str = "lgd"  # "lgd" (the map's landmark-guided detector) or "xfeat" (XFeat keypoints, ablation)
    nms_radius: int = 4
    score_threshold: float = 0.0  # keep NMS maxima with score > this; 0 relies on max_keypoints (STDLoc)
    max_keypoints: int = 2048
    keypoint_border_px: int = 4  # no keypoints this close to the fine-grid border
    top_k: int = 1  # landmark candidates per keypoint (each one a correspondence for RANSAC)
    match_min_similarity: float = 0.0  # drop keypoint-landmark pairs with a lower cosine
    match_ratio: float = 1.0  # Lowe ratio on descriptor distance; 1.0 = off
    prior_radius_m: float = 0.0  # default radius of a PosePrior without its own radius; 0 = no restriction
    min_prior_landmarks: int = 16  # fewer landmarks within the prior radius -> failed (the prior is wrong)
    ransac_threshold_px: float = 12.0
    ransac_confidence: float = 0.99999
    ransac_min_iterations: int = 1000
    ransac_max_iterations: int = 100000
    min_inliers: int = 12
    # Maps built with canonical_heading (features of north-up views): without a full-pose prior the query's
    # heading is unknown, so the sparse stage tries this many north-up rotations (360°/n apart; XFeat matches
    # well within ±45°) and keeps the one with the most PnP inliers; the dense stage then uses that heading.
    heading_candidates: int = 4
    # RANSAC iterations per heading candidate while ranking them: the right heading's inlier ratio is high (RANSAC
    # stops early), a wrong one's is near 0 and runs to this cap (~14 µs per iteration with ~1600 matches, so a
    # wrong heading costs 14 ms at 1000, 70 ms at 5000). 1000 P3P samples miss a heading that explains
    # heading_accept_inlier_ratio (0.3) of its matches with probability (1 − 0.3³)¹⁰⁰⁰ ≈ 1e-12; the winner is
    # then solved again with the full RANSAC. Demo frames: the same 20 poses as with 5000, sparse 455 → 323 ms.
    heading_screen_ransac_iterations: int = 1000
    # When no candidate reaches heading_accept_inlier_ratio (a hard view: the right heading may explain only ~10 %,
    # which 1000 samples find with 63 % probability, 5000 with 99.3 %) every candidate is ranked again with this
    # budget (the screening before 2026-12-22; <= heading_screen_ransac_iterations: no second ranking). Seneca's
    # post-kidnap frames without a prior: a right pose lost and two wrong headings picked (the gate refused them)
    # with the cap alone.
    heading_rescreen_ransac_iterations: int = 5000
    # A full-pose prior's heading is trusted only if its sparse PnP explains at least this share of the matches
    # (the right heading explains most, a heading 90° or more off very few); below it, the heading search runs as
    # without a prior. A wrong compass must not turn into a failed or wrong pose.
    prior_heading_min_inlier_ratio: float = 0.3
    # The heading search stops at the first candidate whose screening PnP explains at least this share of the
    # matches (measured on the demo flight: the right heading 0.6-0.75, the wrong ones 0.06-0.09), instead of
    # screening all of them; 1.0 = always screen every candidate and keep the best.
    heading_accept_inlier_ratio: float = 0.3
    # When no candidate reaches heading_accept_inlier_ratio but the best one's screening PnP has at least
    # min_inliers and this many times the inliers of the runner-up, it is taken without the re-ranking: a wrong
    # heading's inliers are chance agreements, so a candidate this far ahead has found the consensus, and 5000
    # more samples per candidate would only confirm it. 640x480 queries on a 640 px grid (2026-12-22): the right
    # heading 245-289 inliers of 2048 matches (12-14 %, below the accept ratio), the wrong ones 21-53; the
    # re-ranking cost 450 ms. 0 = off (always re-rank).
    heading_dominance_ratio: float = 4.0

    def __post_init__(self) -> None:
        _check(self.detector in DETECTORS, f"sparse.detector must be one of {DETECTORS}, got {self.detector!r}")
        for name in ("ransac_threshold_px", "max_keypoints", "top_k", "ransac_max_iterations"):
            _check(getattr(self, name) > 0, f"sparse.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("nms_radius", "keypoint_border_px", "prior_radius_m", "min_inliers"):
            _check(getattr(self, name) >= 0, f"sparse.{name} must be >= 0, got {getattr(self, name)!r}")
        _check(0 < self.ransac_confidence < 1,
               f"sparse.ransac_confidence must be in (0, 1), got {self.ransac_confidence}")
        for name in ("prior_heading_min_inlier_ratio", "heading_accept_inlier_ratio"):
            _check(0.0 <= getattr(self, name) <= 1.0, f"sparse.{name} must be in [0, 1], got {getattr(self, name)}")
        _check(self.heading_dominance_ratio == 0.0 or self.heading_dominance_ratio >= 1.0,
               f"sparse.heading_dominance_ratio must be 0 (off) or >= 1, got {self.heading_dominance_ratio}")
        _check(self.heading_candidates >= 1 and self.heading_screen_ransac_iterations >= 1
               and self.heading_rescreen_ransac_iterations >= 1,
               f"sparse.heading_candidates, sparse.heading_screen_ransac_iterations and "
               f"sparse.heading_rescreen_ransac_iterations must be >= 1, got {self.heading_candidates}, "
               f"{self.heading_screen_ransac_iterations}, {self.heading_rescreen_ransac_iterations}")


@dataclass
class DenseConfig:
    """Render-and-match iterations (``localize.dense``)."""

    num_iterations: int = 3  # at most; fewer once an iteration's step is within converged_gsd / converged_deg
    # Stop iterating once the last iteration moved the camera by <= converged_gsd ground pixels and rotated it by
    # <= converged_deg: the pose is then inside the photometric stage's capture range, and further iterations stay
    # at the dense stage's own noise floor (ablation of 2026-12-12, benchmarks/results/localizer.md: with the
    # photometric stage, 1 iteration was as accurate as 3, at half the time). 0 = always num_iterations.
    converged_gsd: float = 3.0
    converged_deg: float = 1.0
    matcher: str = "pmm"  # "pmm" (probabilistic mutual matching) or "mnn" (plain mutual NN, ablation)
    temperature: float = 0.1  # PMM softmax temperature τ
    coarse_threshold: float = 0.0  # min PMM probability (or min cosine for "mnn") of a coarse match
    fine_threshold: float = 0.0  # the same inside the fine windows
    subpixel: str = "gauss_newton"  # query-side sub-pixel refinement, see matching._refine_subpixel
    fine_margin_px: int = 4  # rendered-side fine window = the matched 8×8 cell grown by this (see matching)
    coarse_source: str = "pool"  # query coarse map: "pool" (8×8 pool of the fine map, like the render) or "extractor"
    max_matches: int = 8000  # best-scored fine matches kept for PnP (bounds RANSAC cost)
    # Coarse matches sent to the fine stage, at most (the best per block of query cells beyond it, spread over the
    # image; 0 = all): a speed knob for large grids, off by default because it costs accuracy on a real map. A
    # 320x240 query has 40x30 cells and ~1000 mutual coarse matches; a 640x480 query on a 640 px map ~4000, whose
    # fine windows (64 x 256 similarities each) take 1.2-1.5 s per dense iteration on 2 CPU cores. With 1500
    # (2026-12-22): the synthetic 640x480 scene 4.3-4.7 -> 3.1 s per query at the same accuracy, but Caliterra
    # (two map builds, 10 queries each) 4.7-6.6 -> 4.5-4.6 s per query and 0.100 / 0.131 m -> 0.130 / 0.154 m
    # median, the first dense iteration's median 0.26 / 0.23 -> 0.34 / 0.30 m (fewer windows, a worse start for
    # the photometric stage).
    max_coarse_matches: int = 0
    min_render_alpha: float = 0.5  # rendered pixels with less accumulated opacity are not matched
    min_render_valid_fraction: float = 0.02  # fewer valid rendered pixels -> the render counts as empty
    min_matches: int = 12  # fewer fine matches -> keep the previous pose (STDLoc: 3)
    ransac_threshold_px: float = 8.0
    ransac_confidence: float = 0.9999
    # Dense matches are ~99 % inliers, so RANSAC's own stopping rule ends after a few samples; the floor only
    # guards against a lucky early stop. 20 instead of 100: the same 20 demo poses, 40 ms less per iteration
    # (each sample scores all ~8000 matches).
    ransac_min_iterations: int = 20
    ransac_max_iterations: int = 1000
    min_inliers: int = 20

    def __post_init__(self) -> None:
        _check(self.matcher in MATCHERS, f"dense.matcher must be one of {MATCHERS}, got {self.matcher!r}")
        _check(self.subpixel in SUBPIXEL_METHODS,
               f"dense.subpixel must be one of {SUBPIXEL_METHODS}, got {self.subpixel!r}")
        _check(self.coarse_source in COARSE_SOURCES,
               f"dense.coarse_source must be one of {COARSE_SOURCES}, got {self.coarse_source!r}")
        for name in ("temperature", "ransac_threshold_px", "ransac_max_iterations", "max_matches"):
            _check(getattr(self, name) > 0, f"dense.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("num_iterations", "min_inliers", "min_matches", "fine_margin_px", "converged_gsd",
                     "converged_deg", "max_coarse_matches"):
            _check(getattr(self, name) >= 0, f"dense.{name} must be >= 0, got {getattr(self, name)!r}")
        _check(0 < self.ransac_confidence < 1,
               f"dense.ransac_confidence must be in (0, 1), got {self.ransac_confidence}")
        _check(0 <= self.min_render_alpha < 1, f"dense.min_render_alpha must be in [0, 1), got {self.min_render_alpha}")


@dataclass
class GateConfig:
    """Consistency gate, confidence and covariance (``localize.gate``)."""

    rotation_deg: float = 20.0  # Hi²-GSLoc's consistency threshold between consecutive iterates
    translation_m: float = 0.0  # optional camera-centre jump threshold; 0 = off (the paper uses rotation only)
    min_dense_inlier_ratio: float = 0.3  # the last dense iterate's inliers / matches below this -> unreliable
    pixel_sigma_floor: float = 0.5  # px, floor of the residual std used for the covariance
    position_sigma_floor_m: float = 0.05
    rotation_sigma_floor_deg: float = 0.02
    confidence_count_scale: float = 50.0  # see gate.pose_confidence

    def __post_init__(self) -> None:
        _check(0 < self.rotation_deg <= 180, f"gate.rotation_deg must be in (0, 180], got {self.rotation_deg}")
        _check(self.translation_m >= 0, f"gate.translation_m must be >= 0, got {self.translation_m}")


@dataclass
class TrackingConfig:
    """Tracking between cold relocalizations (``localize.tracking``)."""

    rounds: int = 2  # photometric render -> flow -> PnP rounds from the prediction
    dense_fallback: bool = True  # one dense iteration from the prediction when the photometric stage fails
    min_coverage: float = 0.5  # share of the fine grid the map's render covers at the prediction
    min_inliers: int = 40
    min_inlier_ratio: float = 0.3
    correction_gsd: float = 10.0  # allowed correction of the prediction, in ground pixels at the scene depth ...
    speed_error_mps: float = 5.0  # ... plus this error of the predicted velocity times the time since the last pose
    correction_deg: float = 3.0
    rate_error_dps: float = 60.0
    # Without a velocity yet (one pose after a cold relocalization) the prediction is that pose: the correction
    # may then be what the vehicle's top speed and yaw rate allow over dt
    max_speed_mps: float = 20.0
    max_yaw_rate_dps: float = 90.0
    max_prediction_s: float = 2.0  # a last pose older than this is not tracked from (LOST)
    lost_after: int = 3  # consecutive failed frames -> LOST
    # After a cold relocalization (seconds late), the frames that came meanwhile are tracked at least this far
    # apart (and 1.5x a tracking step's measured time), at most catch_up_max_steps of them, to reach the present
    # before tracking declares itself (see Tracker)
    catch_up_step_s: float = 0.25
    # A catch-up step predicts with constant velocity over its length: on a curving flight 2 s steps were off by
    # 17 m / 16 deg (the demo flight after a 9 s cold relocalization), 1 s steps stay within the tracking gate.
    catch_up_max_step_s: float = 1.0
    catch_up_max_steps: int = 100
    catch_up_max_gap_s: float = 4.0  # a catch-up step may bridge a gap this long (frames never received)
    # The photometric stage while tracking: fewer points and an earlier stop than a cold query's (the prediction
    # is within a pixel or two: one round usually converges, and ~1000 flow vectors pin the pose)
    max_points: int = 1000
    converge_px: float = 0.25
    # LK's cost is per tracked point, so max_points bounds the step's time; DIS (the cold stage's method) costs a
    # dense flow of the whole working grid either way
    flow_method: str = "lk"
    # A second round starts only if one more round as long as the first ends within this budget from the step's
    # start (one camera period at 10 Hz; 0 = no budget). A step that overruns the frame period makes the next
    # frame's gap, and so its correction and its rounds, larger: in the node 130 ms steps settled into 350-450 ms
    # steps at 0.4 s gaps, every pose older than the bridge's age limit.
    step_budget_ms: float = 100.0
    warmup_frames: int = 2  # frames after a (re)start whose confidence is halved
    # A cold relocalization within this time of the last valid pose tries that pose's heading first on a
    # canonical-heading map (one heading instead of the search over all candidates: ~0.5 s less on the CPU); when
    # that heading explains too few matches the full search runs as without it. 0 = off.
    heading_hint_s: float = 30.0
    # Independent verification: a cold relocalization of a tracked frame every verify_period_s; a valid cold
    # pose farther than verify_max_gsd ground pixels / verify_max_deg from the tracked one resets the tracker.
    verify_period_s: float = 10.0
    verify_max_gsd: float = 10.0
    verify_max_deg: float = 3.0

    def __post_init__(self) -> None:
        for name in ("rounds", "lost_after", "min_inliers", "catch_up_max_steps", "max_points"):
            _check(getattr(self, name) >= 1, f"tracking.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("min_coverage", "min_inlier_ratio"):
            _check(0.0 <= getattr(self, name) <= 1.0, f"tracking.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("correction_gsd", "speed_error_mps", "correction_deg", "rate_error_dps", "max_prediction_s",
                     "catch_up_step_s", "catch_up_max_step_s", "max_speed_mps", "max_yaw_rate_dps", "converge_px",
                     "step_budget_ms",
                     "catch_up_max_gap_s", "heading_hint_s",
                     "verify_period_s", "verify_max_gsd", "verify_max_deg"):
            v = float(getattr(self, name))
            _check(math.isfinite(v) and v >= 0, f"tracking.{name} must be finite and >= 0, got {v}")
        _check(self.flow_method in FLOW_METHODS,
               f"tracking.flow_method must be one of {FLOW_METHODS}, got {self.flow_method!r}")


@dataclass
class LocalizerConfig:
    """All settings of the Localizer: shared ones at the top, one section per stage."""

    device: str = "cpu"  # torch device; Localizer(device=...) overrides
    render_backend: str = "auto"  # rasterizer backend: "auto" (gsplat / numba / torch), "cpu", "numba", "gsplat"
    pnp_backend: str = "auto"  # "auto" (poselib, OpenCV fallback), "poselib", "opencv"
    seed: int = 0  # RANSAC seed (reproducible results)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    sparse: SparseConfig = field(default_factory=SparseConfig)
    dense: DenseConfig = field(default_factory=DenseConfig)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # the published covariance: the PnP Hessian's calibrated against measured errors (bench_covariance.py)
    covariance: CovarianceConfig = field(default_factory=CovarianceConfig)

    def __post_init__(self) -> None:
        _check(self.pnp_backend in PNP_BACKENDS, f"pnp_backend must be one of {PNP_BACKENDS}, got {self.pnp_backend!r}")
        _check(self.render_backend in RENDER_BACKENDS,
               f"render_backend must be one of {RENDER_BACKENDS}, got {self.render_backend!r}")

    @classmethod
    def from_dict(cls, d: dict | None) -> LocalizerConfig:
        """Defaults overridden by ``d`` (nested sections; the legacy flat keys are accepted with a warning);
        unknown keys are an error naming the known ones."""
        return settings_from_dict(cls, nest_legacy_keys(d), LocalizerError)

    def to_dict(self) -> dict:
        return settings_to_dict(self)


# The flat keys of earlier releases -> (section, field) of the nested config.
LEGACY_FLAT_KEYS: dict[str, tuple[str, str]] = {
    "extractor": ("features", "extractor"),
    "fine_long_edge": ("features", "fine_long_edge"),
    "max_scale_ratio": ("features", "max_scale_ratio"),
    **{k: ("sparse", k) for k in ("detector", "nms_radius", "score_threshold", "max_keypoints", "keypoint_border_px",
                                  "top_k", "match_min_similarity", "match_ratio", "prior_radius_m",
                                  "min_prior_landmarks", "heading_candidates", "heading_screen_ransac_iterations",
                                  "prior_heading_min_inlier_ratio")},
    "sparse_ransac_threshold_px": ("sparse", "ransac_threshold_px"),
    "sparse_ransac_confidence": ("sparse", "ransac_confidence"),
    "sparse_ransac_min_iterations": ("sparse", "ransac_min_iterations"),
    "sparse_ransac_max_iterations": ("sparse", "ransac_max_iterations"),
    "min_sparse_inliers": ("sparse", "min_inliers"),
    "num_dense_iterations": ("dense", "num_iterations"),
    **{k: ("dense", k) for k in ("matcher", "temperature", "coarse_threshold", "fine_threshold", "subpixel",
                                 "fine_margin_px", "coarse_source", "min_render_alpha", "min_render_valid_fraction")},
    "max_dense_matches": ("dense", "max_matches"),
    "min_dense_matches": ("dense", "min_matches"),
    "dense_ransac_threshold_px": ("dense", "ransac_threshold_px"),
    "dense_ransac_confidence": ("dense", "ransac_confidence"),
    "dense_ransac_min_iterations": ("dense", "ransac_min_iterations"),
    "dense_ransac_max_iterations": ("dense", "ransac_max_iterations"),
    "min_dense_inliers": ("dense", "min_inliers"),
    "min_dense_inlier_ratio": ("gate", "min_dense_inlier_ratio"),
    "photometric_iterations": ("photometric", "max_iterations"),
    "photometric_max_shift_gsd": ("photometric", "max_shift_gsd"),
    "photometric_max_deg": ("photometric", "max_deg"),
    "gate_rotation_deg": ("gate", "rotation_deg"),
    "gate_translation_m": ("gate", "translation_m"),
    **{k: ("gate", k) for k in ("pixel_sigma_floor", "position_sigma_floor_m", "rotation_sigma_floor_deg",
                                "confidence_count_scale")},
}


def nest_legacy_keys(d: dict | None) -> dict | None:
    """``d`` with legacy flat keys moved into their sections (a warning per key). ``photometric: true/false``
    (the old on/off switch) becomes ``photometric.enabled``. A key given both ways is an error."""
    if not isinstance(d, dict):
        return d
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    if isinstance(out.get("photometric"), bool):
        out["photometric"] = {"enabled": out["photometric"]}
        log.warning("localizer setting 'photometric' (on/off) is now 'photometric.enabled'")
    for old, (section, name) in LEGACY_FLAT_KEYS.items():
        if old not in out:
            continue
        sec = out.setdefault(section, {})
        if not isinstance(sec, dict):
            continue  # settings_from_dict reports the malformed section
        if name in sec:
            raise LocalizerError(f"localizer setting {old!r} and its new name '{section}.{name}' are both given")
        sec[name] = out.pop(old)
        log.warning("localizer setting %r is now '%s.%s'", old, section, name)
    return out
