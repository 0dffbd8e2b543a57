"""The sparse stage: an initial pose from keypoint-landmark matches (METHOD.md §4).

Keypoints from L-G.D on the fine map (ablation: XFeat's own keypoint scores), NMS + top-k; descriptors sampled
from the fine map; cosine top-k against the map's landmarks (optionally only those within a prior's radius);
PnP + RANSAC.

Canonical-heading maps: without a full-pose prior the query's heading is unknown, so the stage tries
``heading_candidates`` north-up rotations 90° apart, each screened with XFeat's keypoints and capped RANSAC, up to
the first whose PnP explains ``heading_accept_inlier_ratio`` of its matches (or one far ahead of the others,
``heading_dominance_ratio``); the winner is solved again with the full RANSAC budget, with the configured detector's
keypoints only when the screening was not decisive (a hard view; L-G.D is a CNN pass over the fine map, 0.15 s at
320x240 and 0.9 s at 640x480 on 2 CPU cores, and on decisive views its result was never the better one), and the
features are extracted once more at the heading of the sparse pose for the dense stage. A
full-pose prior gives the heading, unless its PnP explains fewer than ``prior_heading_min_inlier_ratio`` of the
matches (a wrong compass then costs time, not the pose).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import camera_center
from hi2gsloc_ros.localize.config import LocalizerError, SparseConfig
from hi2gsloc_ros.localize.detector import detect_keypoints
from hi2gsloc_ros.localize.features import DenseFeatures, heading_rotation_deg
from hi2gsloc_ros.localize.matching import cosine_topk
from hi2gsloc_ros.localize.pnp import solve_pnp_ransac
from hi2gsloc_ros.localize.query import PreparedQuery, QueryInput
from hi2gsloc_ros.localize.result import StageEstimate

log = logging.getLogger(__name__)


@dataclass
class PosePrior:
    """A pose prior (last pose, GNSS, autopilot estimate): a full pose or a camera position in the map frame,
    and a radius. The sparse stage then only matches landmarks whose horizontal (x, y; the map frame is ENU)
    distance to the prior camera position is at most ``radius_m`` (an aerial camera looks at the ground around
    and below it). radius None = the config's ``sparse.prior_radius_m``; 0 = no restriction."""

    T_cam_world: np.ndarray | None = None
    position: np.ndarray | None = None
    radius_m: float | None = None

    def __post_init__(self) -> None:
        if self.T_cam_world is None and self.position is None:
            raise ValueError("PosePrior needs T_cam_world or position")
        if self.T_cam_world is not None:
            self.T_cam_world = np.asarray(self.T_cam_world, dtype=np.float64)
            if self.T_cam_world.shape != (4, 4) or not np.all(np.isfinite(self.T_cam_world)):
                raise ValueError("PosePrior.T_cam_world must be a finite [4, 4] matrix")
        if self.position is not None:
            self.position = np.asarray(self.position, dtype=np.float64).reshape(-1)
            if self.position.shape != (3,) or not np.all(np.isfinite(self.position)):
                raise ValueError("PosePrior.position must be a finite [3] vector")
        if self.radius_m is not None and not (math.isfinite(self.radius_m) and self.radius_m >= 0):
            raise ValueError(f"PosePrior.radius_m must be finite and >= 0, got {self.radius_m}")

    def center(self) -> np.ndarray:
        """Camera position [3] in the map frame."""
        if self.position is not None:
            return self.position
        assert self.T_cam_world is not None  # __post_init__ requires one of the two
        return camera_center(self.T_cam_world)


@dataclass
class SparseOutput:
    """What the sparse stage hands to the dense stage (also across nodes, in-process).

    estimate: the sparse StageEstimate (T_cam_world None when it failed; reason says why).
    features: the query's DenseFeatures (None when the query was refused before extraction).
    camera: the fine-grid PinholeCamera every stage's pixels refer to (None when refused).
    timings_ms: "features", "sparse".
    query_valid: [Hf, Wf] bool on the features' device, False where undistortion left no image content.
    inlier_points2d / inlier_points3d: [M, 2] / [M, 3] float64, the sparse PnP inliers (for the covariance of a
    sparse-only result).
    refused: True when the query was refused (bad input, scale mismatch): the dense stage then does nothing.
    """

    estimate: StageEstimate
    features: DenseFeatures | None
    camera: PinholeCamera | None
    timings_ms: dict = field(default_factory=dict)
    query_valid: torch.Tensor | None = None
    inlier_points2d: np.ndarray | None = None
    inlier_points3d: np.ndarray | None = None
    refused: bool = False


def refused_output(reason: str, timings: dict | None = None) -> SparseOutput:
    """The SparseOutput of a query refused before or during feature extraction."""
    return SparseOutput(StageEstimate("sparse", None, 0, 0, reason), None, None, dict(timings or {}), refused=True)


def _inlier_ratio(out: SparseOutput) -> float:
    e = out.estimate
    return e.num_inliers / e.num_matches if e.T_cam_world is not None and e.num_matches > 0 else 0.0


def _sparse_rank(out: SparseOutput) -> tuple[int, int, int]:
    """Order of sparse results across heading candidates: a pose beats none, then more inliers, more matches."""
    e = out.estimate
    return (int(e.T_cam_world is not None), int(e.num_inliers), int(e.num_matches))


def _dominant(outputs: list[SparseOutput], min_inliers: int, ratio: float) -> bool:
    """True when one screened heading has >= min_inliers and >= ratio × the inliers of every other (ratio 0: never;
    a single candidate: never, there is nothing to re-rank it against anyway)."""
    if ratio <= 0.0 or len(outputs) < 2:
        return False
    counts = sorted((o.estimate.num_inliers for o in outputs), reverse=True)  # a pose has >= min_inliers
    return counts[0] >= max(min_inliers, 1) and counts[0] >= ratio * max(counts[1], 1)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


class SparseStage:
    """Landmark matching + PnP against one map's landmarks.

    landmark_positions: [L, 3] float64 (map frame); landmark_features: [L, D] unit rows on the device;
    detector: the map's LandmarkDetector (None = XFeat keypoint scores).
    """

    def __init__(self, query_input: QueryInput, landmark_positions: np.ndarray, landmark_features: torch.Tensor,
                 detector, config: SparseConfig, pnp_backend: str, seed: int) -> None:
        self.query_input = query_input
        self.landmark_positions = landmark_positions
        self.landmark_features = landmark_features
        self.detector = detector
        self.config = config
        self.pnp_backend = pnp_backend
        self.seed = seed

    def landmark_subset(self, prior: PosePrior | None) -> tuple[np.ndarray | None, str]:
        """Indices of the landmarks allowed by the prior (None = all), or a reason when too few remain."""
        if prior is None:
            return None, ""
        radius = prior.radius_m if prior.radius_m is not None else self.config.prior_radius_m
        if not radius:
            return None, ""
        c = prior.center()
        d = np.hypot(self.landmark_positions[:, 0] - c[0], self.landmark_positions[:, 1] - c[1])
        idx = np.flatnonzero(d <= radius)
        if len(idx) < self.config.min_prior_landmarks:
            return None, (
                f"only {len(idx)} landmarks within {radius:g} m (horizontal) of the prior position "
                f"({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}); need {self.config.min_prior_landmarks}"
            )
        return idx, ""

    def keypoints(self, features: DenseFeatures, query_valid: torch.Tensor | None = None,
                  extractor_keypoints: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (uv [K, 2] fine-grid pixels with centres at +0.5, scores [K]) from the configured detector
        (``extractor_keypoints``: from the extractor's own keypoint scores instead, whatever is configured)."""
        cfg = self.config
        if self.detector is not None and not extractor_keypoints:
            score = self.detector.score_map(features.fine)
        else:
            if features.keypoint_scores is None:
                raise LocalizerError(
                    f"extractor {self.query_input.extractor.name!r} has no keypoint scores for detector 'xfeat'")
            score = features.keypoint_scores
        score = score.float()
        if query_valid is not None:
            score = torch.where(query_valid, score, torch.zeros_like(score))
        return detect_keypoints(score, cfg.nms_radius, cfg.score_threshold, cfg.max_keypoints, cfg.keypoint_border_px)

    def from_features(
        self, features: DenseFeatures, prior: PosePrior | None = None, query_valid: torch.Tensor | None = None,
        timings_ms: dict | None = None, extractor_keypoints: bool = False, max_ransac_iterations: int | None = None,
    ) -> SparseOutput:
        """The sparse stage on already extracted features; ``extractor_keypoints``: see ``keypoints``;
        ``max_ransac_iterations``: a lower cap than the configured one (heading screening)."""
        cfg = self.config
        timings = dict(timings_ms or {})
        t0 = time.perf_counter()
        cam = features.camera_fine

        def done(estimate, p2=None, p3=None):
            timings["sparse"] = _ms(t0)
            return SparseOutput(estimate, features, cam, timings, query_valid, p2, p3)

        subset, reason = self.landmark_subset(prior)
        if reason:
            return done(StageEstimate("sparse", None, 0, 0, reason))
        uv, _scores = self.keypoints(features, query_valid, extractor_keypoints)
        if len(uv) < 4:
            return done(StageEstimate("sparse", None, 0, 0, f"only {len(uv)} keypoints detected"))
        desc = features.sample(uv)
        lm_feats = self.landmark_features
        if subset is not None:
            lm_feats = lm_feats[torch.as_tensor(subset, device=lm_feats.device)]
        ratio = cfg.match_ratio if cfg.match_ratio < 1.0 else None
        m = cosine_topk(desc, lm_feats, k=cfg.top_k, min_similarity=cfg.match_min_similarity, ratio=ratio)
        if len(m) < 4:
            return done(StageEstimate("sparse", None, len(m), 0, f"only {len(m)} keypoint-landmark matches"))
        lm_idx = m.idx_b.cpu().numpy()
        if subset is not None:
            lm_idx = subset[lm_idx]
        p2 = uv[m.idx_a.to(uv.device)].double().cpu().numpy()
        p3 = self.landmark_positions[lm_idx]
        max_iter = cfg.ransac_max_iterations
        if max_ransac_iterations is not None:
            max_iter = min(max_iter, max_ransac_iterations)
        pnp = solve_pnp_ransac(
            p2, p3, cam, cfg.ransac_threshold_px, max_iter,
            min(cfg.ransac_min_iterations, max_iter), cfg.ransac_confidence, self.pnp_backend, self.seed,
        )
        if not pnp.success:
            return done(StageEstimate("sparse", None, len(m), 0, pnp.reason))
        if pnp.num_inliers < cfg.min_inliers:
            return done(StageEstimate(
                "sparse", None, len(m), pnp.num_inliers,
                f"sparse PnP has {pnp.num_inliers} inliers < {cfg.min_inliers} ({len(m)} matches)",
            ))
        return done(StageEstimate("sparse", pnp.T_cam_world, len(m), pnp.num_inliers), p2[pnp.inliers], p3[pnp.inliers])

    def localize(self, query: PreparedQuery, prior: PosePrior | None, t0: float) -> SparseOutput:
        """The sparse stage of a prepared query (heading search on canonical-heading maps, see the module
        docstring). ``t0``: perf_counter at the start of the query (the features' timing includes preparation)."""
        qi = self.query_input
        if not qi.canonical_heading:
            feats, reason = qi.features(query, None)
            if feats is None:  # features() gives a reason exactly when it gives no features
                return refused_output(reason, {"features": _ms(t0)})
            return self.from_features(feats, prior, query.valid_fine, {"features": _ms(t0)})
        n = self.config.heading_candidates
        searched = [360.0 * k / n for k in range(n)]
        if prior is not None and prior.T_cam_world is not None:
            first = self._at_headings(query, prior, [heading_rotation_deg(prior.T_cam_world)], t0)
            # no matches at all (no landmark within the prior's radius, no keypoints) does not depend on heading
            if (first.refused or first.estimate.num_matches == 0
                    or _inlier_ratio(first) >= self.config.prior_heading_min_inlier_ratio):
                return first
            log.info("prior heading rejected (%s inliers of %s matches): searching %d headings",
                     first.estimate.num_inliers, first.estimate.num_matches, n)
            out = self._at_headings(query, prior, searched, time.perf_counter())
            out.timings_ms = {k: out.timings_ms.get(k, 0.0) + first.timings_ms.get(k, 0.0)
                              for k in ("features", "sparse")}
            return out
        return self._at_headings(query, prior, searched, t0)

    def _at_headings(self, query: PreparedQuery, prior: PosePrior | None, rotations: list[float], t0: float
                     ) -> SparseOutput:
        """The sparse stage of a prepared query at the given north-up rotations (see localize)."""
        qi, cfg = self.query_input, self.config
        # Screening: the candidates are ranked with the extractor's own keypoints (free with the features; L-G.D
        # is a CNN pass over the fine map) and capped RANSAC; then full RANSAC runs on the winner only (with the
        # configured detector's keypoints when the screening was not decisive), and the better of the two results
        # is kept. A wrong heading gets a small fraction of the right one's inliers.
        screen = len(rotations) > 1
        kps = screen and qi.extractor.has_keypoint_scores
        t_feat, t_sparse, best, best_rotation = _ms(t0), 0.0, None, None
        screened: list[tuple[float, SparseOutput]] = []  # (rotation, its screening output, with its features)
        accepted = False
        for rotation in rotations:
            tf = time.perf_counter()
            feats, reason = qi.features(query, rotation)
            t_feat += _ms(tf)
            if feats is None:  # features() gives a reason exactly when it gives no features
                return refused_output(reason, {"features": t_feat})
            out = self.from_features(feats, prior, query.valid_fine, extractor_keypoints=kps,
                                     max_ransac_iterations=cfg.heading_screen_ransac_iterations if screen else None)
            screened.append((rotation, out))
            t_sparse += out.timings_ms["sparse"]
            if best is None or _sparse_rank(out) > _sparse_rank(best):
                best, best_rotation = out, rotation
            if (screen and out.estimate.num_inliers >= cfg.min_inliers
                    and _inlier_ratio(out) >= cfg.heading_accept_inlier_ratio):
                accepted = True
                break  # a heading that explains this much is the right one (a wrong one explains very little)
        decisive = accepted or _dominant([o for _, o in screened], cfg.min_inliers, cfg.heading_dominance_ratio)
        if screen and not decisive and cfg.heading_rescreen_ransac_iterations > cfg.heading_screen_ransac_iterations:
            # No candidate explained enough: a hard view, where the right heading's inlier ratio may be so low
            # that the capped RANSAC missed its consensus. Rank them again with the larger budget.
            best = None
            for rotation, first in screened:
                assert first.features is not None  # from_features' outputs carry the features they were given
                out = self.from_features(first.features, prior, query.valid_fine, extractor_keypoints=kps,
                                         max_ransac_iterations=cfg.heading_rescreen_ransac_iterations)
                t_sparse += out.timings_ms["sparse"]
                if best is None or _sparse_rank(out) > _sparse_rank(best):
                    best, best_rotation = out, rotation
        assert best is not None and best_rotation is not None  # rotations is never empty
        if screen:
            assert best.features is not None  # from_features' outputs carry the features they were given
            # On a decisive screening the configured detector would cost its CNN pass for nothing: measured on 19
            # procedural queries at 320x240 and 7 at 640x480 (2026-12-22), the screening winner's pose was the one
            # kept every time, and taking it without L-G.D gave the same final poses.
            out = self.from_features(best.features, prior, best.query_valid, extractor_keypoints=kps and decisive)
            t_sparse += out.timings_ms["sparse"]
            if _sparse_rank(out) >= _sparse_rank(best) or best.estimate.T_cam_world is None:
                best = out
        timings = {"features": t_feat, "sparse": t_sparse}
        if best.estimate.T_cam_world is None:
            best.timings_ms = timings
            return best
        # re-extract at the found heading: the candidates are up to 180°/n off, the pose a few degrees at most
        rotation = heading_rotation_deg(best.estimate.T_cam_world)
        if abs(math.remainder(rotation - best_rotation, 360.0)) < 1.0:
            return SparseOutput(best.estimate, best.features, best.camera, timings, best.query_valid,
                                best.inlier_points2d, best.inlier_points3d)
        tf = time.perf_counter()
        feats, reason = qi.features(query, rotation)
        timings["features"] += _ms(tf)
        if feats is None:  # features() gives a reason exactly when it gives no features
            return refused_output(reason, timings)
        return SparseOutput(best.estimate, feats, feats.camera_fine, timings, query.valid_fine, best.inlier_points2d,
                            best.inlier_points3d)
