"""The Hi²-GSLoc localizer: sparse initial pose, dense iterative refinement, consistency gate (METHOD.md §4–6).

Pipeline for one query image (all poses ``T_cam_world``, world = map frame):
1. Camera: a distorted ``CameraModel`` is undistorted first (``undistort_image``); the pinhole camera keeps the
   real K (principal point off-centre is fine). Scale check against the map's training camera (below).
2. Features: the map's extractor (manifest) on the query → fine [D, Hf, Wf] + coarse maps and the fine-grid
   camera ``camera_fine`` built from the query's own K. Every pixel of every later stage is on this fine grid.
   Canonical-heading maps (manifest ``extractor.canonical_heading``, the default of build_map): the map's
   features are those of north-up views, so the query is extracted rotated north-up too — at the heading of a
   full-pose prior, or else at ``heading_candidates`` rotations 90° apart, each screened with XFeat's keypoints
   and capped RANSAC; the configured detector then runs on the winner, and the features are extracted once more
   at the heading of the sparse pose for the dense stage.
3. Sparse: keypoints from L-G.D on the fine map (ablation: XFeat's own keypoint scores), NMS + top-k;
   descriptors sampled from the fine map; cosine top-k against the map's landmarks (optionally only those
   within the prior radius); PnP + RANSAC (12 px, 0.99999, 1000–100000 iterations by default).
4. Dense, n times (default 3): render features + depth with the map's Gaussians for this view
   (``MapStore.gaussians_for_view``, paged by cell) at ``camera_fine`` and the current pose; the rendered coarse
   map is the 8×8 average pool of the rendered fine map over pixels with enough opacity, renormalised (one
   render gives both levels, and pooling both sides with the same operator keeps them comparable — the query's
   coarse map is pooled the same way by default, ``coarse_source="pool"``); coarse PMM; fine PMM between each matched
   query cell's 8×8 window and the rendered cell's window grown by ``fine_margin_px`` (4 px: 1/8-resolution
   features are smooth inside a cell, and an un-grown window pins matches to its border), then sub-pixel
   refinement of the query position (Gauss-Newton feature alignment); rendered pixels lifted with the rendered depth
   (K⁻¹[u+0.5, v+0.5, 1]·z, then camera-to-world); PnP + RANSAC (8 px, 100–1000 iterations). An iteration whose
   render is empty or that finds too few matches/inliers keeps the previous pose and records why.
5. Photometric refinement (``localize.photometric``): LK flow between the query and the map's RGB render at the
   refined pose, lifted with the rendered depth, PnP; a jump beyond a few map pixels is refused.
6. Gate (``localize.gate.consistency_gate``): rotation change between consecutive iterates (sparse, dense_1..n,
   photometric) > 20° → unreliable; the last dense iterate explaining < 30 % of its matches → unreliable; too
   few inliers → failed. Confidence and a 6×6 covariance come from the final PnP.

Scale check (METHOD.md §8: a silent resolution mismatch once gave a 3000 m error): the angular size of one fine
pixel of the query, 1 / f_fine, is compared with that of the map's training views. Because the fine grid is
built from each image's own K, any resolution works as long as the field of view per fine pixel is comparable;
``ratio = f_fine(query) / f_fine(training)`` beyond ``max_scale_ratio`` (either way) is refused with a reason.

Timings (ms) are reported per stage: features, sparse, dense_1..n, dense (sum), photometric, gate, total.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.localize.features import COARSE_STRIDE, DenseFeatures, create_extractor, fine_camera, fine_grid_for, heading_rotation_deg, sample_features
from hi2gsloc_ros.localize.gate import consistency_gate, pose_confidence, pose_covariance
from hi2gsloc_ros.geometry.poses import camera_center, invert_pose
from hi2gsloc_ros.localize.matching import MATCHERS, SUBPIXEL_METHODS, coarse_to_fine_matches, cosine_topk, pool_coarse
from hi2gsloc_ros.localize.pnp import BACKENDS as PNP_BACKENDS
from hi2gsloc_ros.localize.pnp import solve_pnp_ransac
from hi2gsloc_ros.localize.result import FAILED, VALID, LocalizationResult, StageEstimate

log = logging.getLogger(__name__)

DETECTORS = ("lgd", "xfeat")
COARSE_SOURCES = ("pool", "extractor")


class LocalizerError(ValueError):
    """The localizer cannot be set up (bad configuration or an unusable map); the message names the cause."""


@dataclass
class LocalizerConfig:
    """Localizer settings. Defaults follow METHOD.md (STDLoc / Hi²-GSLoc settings) unless noted.

    Every field is a scalar so that the ROS nodes can expose each as a parameter (``localizer.<name>``).
    """

    # --- features -----------------------------------------------------------------------------------------
    extractor: str = ""  # dense extractor name; "" = the one the map was built with (manifest)
    fine_long_edge: int = 0  # fine-grid long edge in px (matching/render resolution); 0 = the map's (else 640)
    device: str = "cpu"  # torch device; Localizer(device=...) overrides
    # --- sparse stage -------------------------------------------------------------------------------------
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
    sparse_ransac_threshold_px: float = 12.0
    sparse_ransac_confidence: float = 0.99999
    sparse_ransac_min_iterations: int = 1000
    sparse_ransac_max_iterations: int = 100000
    min_sparse_inliers: int = 12
    # Maps built with canonical_heading (features of north-up views): without a full-pose prior the query's
    # heading is unknown, so the sparse stage tries this many north-up rotations (360°/n apart; XFeat matches
    # well within ±45°) and keeps the one with the most PnP inliers; the dense stage then uses the heading of
    # that pose.
    heading_candidates: int = 4
    # RANSAC iterations per heading candidate while ranking them: the right heading's inlier ratio is high (RANSAC
    # stops early), a wrong one's is near 0 and would run to sparse_ransac_max_iterations (1 s each at 640 px)
    heading_screen_ransac_iterations: int = 5000
    # A full-pose prior's heading is trusted only if its sparse PnP explains at least this share of the matches
    # (the right heading: ~0.9; a heading 90° or more off: ~0.1); below it, the heading search runs as without
    # a prior. A wrong compass must not turn into a failed or wrong pose.
    prior_heading_min_inlier_ratio: float = 0.3
    # --- dense stage --------------------------------------------------------------------------------------
    num_dense_iterations: int = 3
    matcher: str = "pmm"  # "pmm" (probabilistic mutual matching) or "mnn" (plain mutual NN, ablation)
    temperature: float = 0.1  # PMM softmax temperature τ
    coarse_threshold: float = 0.0  # min PMM probability (or min cosine for "mnn") of a coarse match
    fine_threshold: float = 0.0  # the same inside the fine windows
    subpixel: str = "gauss_newton"  # query-side sub-pixel refinement, see matching._refine_subpixel
    fine_margin_px: int = 4  # rendered-side fine window = the matched 8×8 cell grown by this (see matching)
    coarse_source: str = "pool"  # query coarse map: "pool" (8×8 pool of the fine map, like the render) or "extractor"
    max_dense_matches: int = 8000  # best-scored fine matches kept for PnP (bounds RANSAC cost)
    min_render_alpha: float = 0.5  # rendered pixels with less accumulated opacity are not matched
    min_render_valid_fraction: float = 0.02  # fewer valid rendered pixels -> the render counts as empty
    min_dense_matches: int = 12  # fewer fine matches -> keep the previous pose (STDLoc: 3)
    dense_ransac_threshold_px: float = 8.0
    dense_ransac_confidence: float = 0.9999
    dense_ransac_min_iterations: int = 100
    dense_ransac_max_iterations: int = 1000
    min_dense_inliers: int = 20
    min_dense_inlier_ratio: float = 0.3  # gate: the last dense iterate's inliers / matches below this -> unreliable
    render_backend: str = "auto"  # rasterizer backend: "auto" (gsplat / numba / torch), "cpu", "numba", "gsplat"
    # --- photometric refinement (localize/photometric.py): after the dense iterations, align the query with the map's
    # RGB render at the refined pose (optical flow -> lifted with rendered depth -> PnP). XFeat's 1/8 descriptors
    # are too smooth for sub-pixel accuracy; the RGB render is not. Its pose enters the consistency gate as one
    # more iterate, and a jump beyond the limits below is treated as a wrong lock (the stage keeps the dense pose).
    photometric: bool = True
    photometric_iterations: int = 2  # render -> flow -> PnP rounds
    photometric_max_shift_gsd: float = 8.0  # max camera-centre change, in fine-grid pixels at the scene depth
    photometric_max_deg: float = 3.0
    # --- gate, confidence, covariance ---------------------------------------------------------------------
    gate_rotation_deg: float = 20.0  # Hi²-GSLoc's consistency threshold between consecutive iterates
    gate_translation_m: float = 0.0  # optional camera-centre jump threshold; 0 = off (the paper uses rotation only)
    max_scale_ratio: float = 4.0  # refuse queries whose fine-pixel angular size differs more from the map's
    pixel_sigma_floor: float = 0.5  # px, floor of the residual std used for the covariance
    position_sigma_floor_m: float = 0.05
    rotation_sigma_floor_deg: float = 0.02
    confidence_count_scale: float = 50.0  # see gate.pose_confidence
    # --- misc ---------------------------------------------------------------------------------------------
    pnp_backend: str = "auto"  # "auto" (poselib, OpenCV fallback), "poselib", "opencv"
    seed: int = 0  # RANSAC seed (reproducible results)

    def __post_init__(self) -> None:
        def one_of(name, allowed):
            v = getattr(self, name)
            if v not in allowed:
                raise LocalizerError(f"LocalizerConfig.{name} must be one of {allowed}, got {v!r}")

        one_of("detector", DETECTORS)
        one_of("matcher", MATCHERS)
        one_of("subpixel", SUBPIXEL_METHODS)
        one_of("coarse_source", COARSE_SOURCES)
        one_of("pnp_backend", PNP_BACKENDS)
        one_of("render_backend", ("auto", "cpu", "torch", "numba", "gsplat"))
        positive = ("temperature", "sparse_ransac_threshold_px", "dense_ransac_threshold_px", "max_keypoints", "top_k",
                    "sparse_ransac_max_iterations", "dense_ransac_max_iterations", "max_dense_matches")
        for name in positive:
            if not getattr(self, name) > 0:
                raise LocalizerError(f"LocalizerConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.prior_heading_min_inlier_ratio <= 1.0:
            raise LocalizerError(f"prior_heading_min_inlier_ratio must be in [0, 1], got {self.prior_heading_min_inlier_ratio}")
        if self.heading_candidates < 1 or self.heading_screen_ransac_iterations < 1:
            raise LocalizerError(f"heading_candidates and heading_screen_ransac_iterations must be >= 1, got "
                                 f"{self.heading_candidates}, {self.heading_screen_ransac_iterations}")
        non_negative = ("num_dense_iterations", "nms_radius", "keypoint_border_px", "prior_radius_m", "fine_long_edge",
                        "gate_translation_m", "min_sparse_inliers", "min_dense_inliers", "min_dense_matches", "fine_margin_px")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise LocalizerError(f"LocalizerConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.sparse_ransac_confidence < 1 or not 0 < self.dense_ransac_confidence < 1:
            raise LocalizerError("LocalizerConfig.*_ransac_confidence must be in (0, 1)")
        if not 0 < self.gate_rotation_deg <= 180:
            raise LocalizerError(f"LocalizerConfig.gate_rotation_deg must be in (0, 180], got {self.gate_rotation_deg}")
        if not self.max_scale_ratio >= 1:
            raise LocalizerError(f"LocalizerConfig.max_scale_ratio must be >= 1, got {self.max_scale_ratio}")
        if not 0 <= self.min_render_alpha < 1:
            raise LocalizerError(f"LocalizerConfig.min_render_alpha must be in [0, 1), got {self.min_render_alpha}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "LocalizerConfig":
        """Defaults overridden by ``d``; unknown keys are an error; numbers are coerced to the field's type
        (YAML and ROS give ints for floats, and e.g. 3.0 for an int is accepted when integral)."""
        d = dict(d or {})
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise LocalizerError(f"unknown LocalizerConfig key(s) {unknown}; known: {sorted(known)}")
        defaults = cls()
        kw = {}
        for k, v in d.items():
            ref = getattr(defaults, k)
            try:
                if isinstance(ref, bool):
                    if not isinstance(v, bool):
                        raise TypeError
                elif isinstance(ref, int):
                    if isinstance(v, bool) or float(v) != int(float(v)):
                        raise TypeError
                    v = int(float(v))
                elif isinstance(ref, float):
                    if isinstance(v, bool):
                        raise TypeError
                    v = float(v)
                elif isinstance(ref, str):
                    if not isinstance(v, str):
                        raise TypeError
            except (TypeError, ValueError):
                raise LocalizerError(f"LocalizerConfig.{k} must be a {type(ref).__name__}, got {v!r}") from None
            kw[k] = v
        return cls(**kw)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class PosePrior:
    """A pose prior (last pose, GNSS, autopilot estimate): a full pose or a camera position in the map frame,
    and a radius. The sparse stage then only matches landmarks whose horizontal (x, y; the map frame is ENU)
    distance to the prior camera position is at most ``radius_m`` (an aerial camera looks at the ground around
    and below it). radius None = the config's ``prior_radius_m``; 0 = no restriction."""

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
        return self.position if self.position is not None else camera_center(self.T_cam_world)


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


def _inlier_ratio(out: SparseOutput) -> float:
    e = out.estimate
    return e.num_inliers / e.num_matches if e.T_cam_world is not None and e.num_matches > 0 else 0.0


def _sparse_rank(out: SparseOutput) -> tuple[int, int, int]:
    """Order of sparse results across heading candidates: a pose beats none, then more inliers, more matches."""
    e = out.estimate
    return (int(e.T_cam_world is not None), int(e.num_inliers), int(e.num_matches))


def _now() -> float:
    return time.perf_counter()


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


class Localizer:
    """Localizes query images against one map (see the module docstring).

    map_store: a map.store.MapStore (or anything with the same methods: landmarks(), detector_state(),
    training_camera, extractor_info, gaussians_for_view(camera, T_cam_world)).
    Raises LocalizerError when the map cannot be used (no landmarks, feature dimension mismatch, ...).
    """

    def __init__(self, map_store, config: LocalizerConfig | None = None, device: str | None = None) -> None:
        self.config = config if config is not None else LocalizerConfig()
        self.map_store = map_store
        self.device = torch.device(device if device else self.config.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise LocalizerError(f"device {str(self.device)!r} requested but CUDA is not available")
        cfg = self.config

        info = dict(map_store.extractor_info or {})
        name = cfg.extractor or info.get("name") or "xfeat"
        long_edge = int(cfg.fine_long_edge or info.get("fine_long_edge") or 640)
        self.extractor = create_extractor(name, device=self.device, fine_long_edge=long_edge)

        lm = map_store.landmarks()
        positions = np.asarray(lm.positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
            raise LocalizerError(f"map has no usable landmarks (positions shape {positions.shape})")
        feats = torch.as_tensor(np.array(lm.features, dtype=np.float32)).to(self.device)  # copy: the store shares read-only arrays
        if feats.ndim != 2 or feats.shape[0] != len(positions):
            raise LocalizerError(f"landmark features {tuple(feats.shape)} do not match {len(positions)} positions")
        if feats.shape[1] != self.extractor.dim:
            raise LocalizerError(
                f"landmark features are {feats.shape[1]}-D but extractor {name!r} gives {self.extractor.dim}-D"
            )
        self.landmark_positions = positions  # [L, 3] float64
        self.landmark_features = feats / feats.norm(dim=1, keepdim=True).clamp_min(1e-12)  # [L, D]

        self.detector = None
        self.detector_name = cfg.detector
        if cfg.detector == "lgd":
            state = map_store.detector_state()
            if state is None:
                # Not silently wrong, only weaker: XFeat's keypoints still find landmark-matchable pixels.
                log.warning("map has no L-G.D detector; using XFeat keypoint scores instead")
                self.detector_name = "xfeat"
            else:
                from hi2gsloc_ros.localize.detector import LandmarkDetector

                self.detector = LandmarkDetector.from_state_dict(state).to(self.device).eval()
                if self.detector.dim != self.extractor.dim:
                    raise LocalizerError(
                        f"map detector takes {self.detector.dim}-D features, extractor gives {self.extractor.dim}-D"
                    )
        self.training_camera: PinholeCamera | None = getattr(map_store, "training_camera", None)
        # focal length of the map's own fine grid (the resolution its features were fitted at), None if unknown
        self.map_fine_fx: float | None = None
        if self.training_camera is not None and info.get("fine_long_edge"):
            tc = self.training_camera
            self.map_fine_fx = fine_camera(tc, fine_grid_for(tc.width, tc.height, int(info["fine_long_edge"]))).fx
        # the map's features are those of north-up views (build_map canonical_heading): extract queries likewise
        self.canonical_heading = bool(info.get("canonical_heading", False))

    # ------------------------------------------------------------------------------------------------- input
    def _prepare_camera(self, image_rgb, camera) -> tuple[np.ndarray | None, PinholeCamera | None, np.ndarray | None, str]:
        """-> (undistorted image, pinhole camera, validity mask [H, W] bool or None, reason if refused)."""
        if not isinstance(image_rgb, np.ndarray) or image_rgb.dtype != np.uint8 or not (
            image_rgb.ndim == 2 or (image_rgb.ndim == 3 and image_rgb.shape[2] == 3)
        ):
            desc = f"{type(image_rgb).__name__} {getattr(image_rgb, 'shape', '')} {getattr(image_rgb, 'dtype', '')}"
            return None, None, None, f"image must be RGB uint8 [H, W, 3] (or grey [H, W]), got {desc.strip()}"
        h, w = image_rgb.shape[:2]
        if not isinstance(camera, (PinholeCamera, CameraModel)):
            return None, None, None, f"camera must be a PinholeCamera or CameraModel, got {type(camera).__name__}"
        if (camera.width, camera.height) != (w, h):
            return None, None, None, (
                f"image is {w}x{h} but its camera is {camera.width}x{camera.height}; pass the image's own intrinsics"
            )
        valid = None
        if isinstance(camera, CameraModel):
            if camera.is_distorted:
                image_rgb, pinhole = camera.undistort_image(image_rgb)
                # Pixels whose source lies outside the distorted image are black fill, not scene content.
                ones = np.full((h, w), 255, np.uint8)
                valid = camera.undistort_image(ones)[0] > 127
            else:
                pinhole = camera.pinhole()
        else:
            pinhole = camera
        reason = self.scale_check(pinhole)
        if reason:
            return None, None, None, reason
        return image_rgb, pinhole, valid, ""

    def scale_check(self, camera: PinholeCamera) -> str:
        """'' when the query's fine-pixel angular size is within max_scale_ratio of the map's, else the reason."""
        if self.training_camera is None:
            return ""
        fq = self.extractor.fine_camera(camera)
        ft = self.extractor.fine_camera(self.training_camera)
        ratio = (0.5 * (fq.fx + fq.fy)) / (0.5 * (ft.fx + ft.fy))
        if max(ratio, 1.0 / ratio) > self.config.max_scale_ratio:
            return (
                f"query scale differs from the map's by {ratio:.2f}x (fine-grid focal {0.5 * (fq.fx + fq.fy):.1f} px "
                f"vs {0.5 * (ft.fx + ft.fy):.1f} px for the map's {self.training_camera.width}x"
                f"{self.training_camera.height} training camera; limit {self.config.max_scale_ratio:g}x): check the "
                f"query intrinsics/resolution"
            )
        return ""

    def _refused(self, reason: str, timings: dict | None = None) -> SparseOutput:
        return SparseOutput(StageEstimate("sparse", None, 0, 0, reason), None, None, dict(timings or {}), refused=True)

    # ------------------------------------------------------------------------------------------------ sparse
    def extract(self, image_rgb: np.ndarray, camera, T_cam_world: np.ndarray | None = None
                ) -> tuple[DenseFeatures | None, torch.Tensor | None, str, float]:
        """Undistort + scale check + features. -> (features, query validity [Hf, Wf] | None, reason, ms).
        T_cam_world: the (approximate) pose whose heading turns the image north-up for a canonical-heading map;
        None = heading unknown (the image then goes through the rotation canvas unrotated)."""
        t0 = _now()
        img, pinhole, qvalid, reason = self._prepare(image_rgb, camera)
        if reason:
            return None, None, reason, _ms(t0)
        rotation = heading_rotation_deg(T_cam_world) if self.canonical_heading and T_cam_world is not None else None
        feats, reason = self._features(img, pinhole, rotation)
        return feats, None if feats is None else qvalid, reason, _ms(t0)

    def _prepare(self, image_rgb, camera) -> tuple[np.ndarray | None, PinholeCamera | None, torch.Tensor | None, str]:
        """_prepare_camera, then its validity mask on the fine grid (once per image: every heading candidate's
        features share it). -> (undistorted image, pinhole camera, query validity [Hf, Wf] | None, reason)."""
        img, pinhole, valid, reason = self._prepare_camera(image_rgb, camera)
        if reason or valid is None:
            return img, pinhole, None, reason
        import cv2

        try:
            grid = self.extractor.fine_grid(pinhole.width, pinhole.height)
        except ValueError as e:  # FeatureExtractorError: the image cannot be put on the fine grid
            return None, None, None, f"feature extraction failed: {e}"
        m = cv2.resize(valid.astype(np.uint8), (grid.resized_w, grid.resized_h), interpolation=cv2.INTER_NEAREST)
        m = m[grid.crop_y : grid.crop_y + grid.height_fine, grid.crop_x : grid.crop_x + grid.width_fine]
        # Erode by the NMS radius: features next to the black fill are contaminated by it.
        k = 2 * max(1, self.config.nms_radius) + 1
        m = cv2.erode(m, np.ones((k, k), np.uint8))
        return img, pinhole, torch.from_numpy(m > 0).to(self.device), ""

    def _features(self, img: np.ndarray, pinhole: PinholeCamera, rotation_deg: float | None
                  ) -> tuple[DenseFeatures | None, str]:
        """Features of a prepared (undistorted) image, rotated by ``rotation_deg`` for the network (None = not)."""
        if self.canonical_heading and rotation_deg is None:
            rotation_deg = 0.0  # the map's features all went through the rotation canvas; so must the query's
        try:
            return self.extractor.extract(img, pinhole, rotation_deg), ""
        except ValueError as e:  # FeatureExtractorError: the image cannot be put on the fine grid
            return None, f"feature extraction failed: {e}"

    def _landmark_subset(self, prior: PosePrior | None) -> tuple[np.ndarray | None, str]:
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

    def keypoints(self, features: DenseFeatures, query_valid: torch.Tensor | None = None, extractor_keypoints: bool = False):
        """-> (uv [K, 2] fine-grid pixels with centres at +0.5, scores [K]) from the configured detector
        (``extractor_keypoints``: from the extractor's own keypoint scores instead, whatever is configured)."""
        cfg = self.config
        if self.detector is not None and not extractor_keypoints:
            score = self.detector.score_map(features.fine)
        else:
            if features.keypoint_scores is None:
                raise LocalizerError(f"extractor {self.extractor.name!r} has no keypoint scores for detector 'xfeat'")
            score = features.keypoint_scores
        score = score.float()
        if query_valid is not None:
            score = torch.where(query_valid, score, torch.zeros_like(score))
        from hi2gsloc_ros.localize.detector import detect_keypoints

        return detect_keypoints(score, cfg.nms_radius, cfg.score_threshold, cfg.max_keypoints, cfg.keypoint_border_px)

    def localize_sparse(self, image_rgb: np.ndarray, camera, prior: PosePrior | None = None) -> SparseOutput:
        """image_rgb [H, W, 3] uint8 taken by ``camera`` (PinholeCamera or CameraModel, size W x H) -> SparseOutput.

        For a canonical-heading map the query is tried at ``heading_candidates`` north-up rotations (only the
        prior's heading when the prior is a full pose, unless its PnP explains fewer than
        ``prior_heading_min_inlier_ratio`` of the matches); the best pose's heading then gives the features the
        dense stage uses. Never raises for bad data: a refused or failed query comes back with
        estimate.T_cam_world None and a reason.
        """
        cfg = self.config
        t0 = _now()
        img, pinhole, qvalid, reason = self._prepare(image_rgb, camera)
        if reason:
            return self._refused(reason, {"features": _ms(t0)})
        if not self.canonical_heading:
            feats, reason = self._features(img, pinhole, None)
            if reason:
                return self._refused(reason, {"features": _ms(t0)})
            return self.sparse_from_features(feats, prior, qvalid, {"features": _ms(t0)})
        n = self.config.heading_candidates
        searched = [360.0 * k / n for k in range(n)]
        if prior is not None and prior.T_cam_world is not None:
            first = self._sparse_at_headings(img, pinhole, qvalid, prior, [heading_rotation_deg(prior.T_cam_world)], t0)
            # no matches at all (no landmark within the prior's radius, no keypoints) does not depend on heading
            if first.refused or first.estimate.num_matches == 0 or _inlier_ratio(first) >= cfg.prior_heading_min_inlier_ratio:
                return first
            log.info("prior heading rejected (%s inliers of %s matches): searching %d headings",
                     first.estimate.num_inliers, first.estimate.num_matches, n)
            out = self._sparse_at_headings(img, pinhole, qvalid, prior, searched, _now())
            out.timings_ms = {k: out.timings_ms.get(k, 0.0) + first.timings_ms.get(k, 0.0) for k in ("features", "sparse")}
            return out
        return self._sparse_at_headings(img, pinhole, qvalid, prior, searched, t0)

    def _sparse_at_headings(self, img, pinhole, qvalid, prior, rotations: list[float], t0: float) -> SparseOutput:
        """The sparse stage of a prepared image at the given north-up rotations (see localize_sparse)."""
        cfg = self.config
        # Screening: the candidates are ranked with the extractor's own keypoints (free with the features; L-G.D
        # is a CNN pass over the fine map) and capped RANSAC; then the configured detector and full RANSAC run on
        # the winner only, and the better of the two results is kept. A wrong heading gets ~10 % of the right
        # one's inliers (27-35 against 241 on a procedural benchmark query).
        screen = len(rotations) > 1
        kps = screen and self.extractor.has_keypoint_scores
        t_feat, t_sparse, best, best_rotation = _ms(t0), 0.0, None, None
        for rotation in rotations:
            tf = _now()
            feats, reason = self._features(img, pinhole, rotation)
            t_feat += _ms(tf)
            if reason:
                return self._refused(reason, {"features": t_feat})
            out = self.sparse_from_features(feats, prior, qvalid, extractor_keypoints=kps,
                                            max_ransac_iterations=cfg.heading_screen_ransac_iterations if screen else None)
            t_sparse += out.timings_ms["sparse"]
            if best is None or _sparse_rank(out) > _sparse_rank(best):
                best, best_rotation = out, rotation
        if screen:
            out = self.sparse_from_features(best.features, prior, best.query_valid)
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
        tf = _now()
        feats, reason = self._features(img, pinhole, rotation)
        timings["features"] += _ms(tf)
        if reason:
            return self._refused(reason, timings)
        return SparseOutput(best.estimate, feats, feats.camera_fine, timings, qvalid, best.inlier_points2d,
                            best.inlier_points3d)

    def sparse_from_features(
        self, features: DenseFeatures, prior: PosePrior | None = None, query_valid: torch.Tensor | None = None,
        timings_ms: dict | None = None, extractor_keypoints: bool = False, max_ransac_iterations: int | None = None,
    ) -> SparseOutput:
        """The sparse stage on already extracted features (see localize_sparse); ``extractor_keypoints``: see
        ``keypoints``; ``max_ransac_iterations``: a lower cap than the configured one (heading screening)."""
        cfg = self.config
        timings = dict(timings_ms or {})
        t0 = _now()
        cam = features.camera_fine

        def done(estimate, p2=None, p3=None):
            timings["sparse"] = _ms(t0)
            return SparseOutput(estimate, features, cam, timings, query_valid, p2, p3)

        subset, reason = self._landmark_subset(prior)
        if reason:
            return done(StageEstimate("sparse", None, 0, 0, reason))
        uv, _scores = self.keypoints(features, query_valid, extractor_keypoints)
        if len(uv) < 4:
            return done(StageEstimate("sparse", None, 0, 0, f"only {len(uv)} keypoints detected"))
        desc = sample_features(features.fine, uv.to(features.fine.device))
        lm_feats = self.landmark_features if subset is None else self.landmark_features[torch.as_tensor(subset, device=self.device)]
        ratio = cfg.match_ratio if cfg.match_ratio < 1.0 else None
        m = cosine_topk(desc, lm_feats, k=cfg.top_k, min_similarity=cfg.match_min_similarity, ratio=ratio)
        if len(m) < 4:
            return done(StageEstimate("sparse", None, len(m), 0, f"only {len(m)} keypoint-landmark matches"))
        lm_idx = m.idx_b.cpu().numpy()
        if subset is not None:
            lm_idx = subset[lm_idx]
        p2 = uv[m.idx_a.to(uv.device)].double().cpu().numpy()
        p3 = self.landmark_positions[lm_idx]
        max_iter = cfg.sparse_ransac_max_iterations
        if max_ransac_iterations is not None:
            max_iter = min(max_iter, max_ransac_iterations)
        pnp = solve_pnp_ransac(
            p2, p3, cam, cfg.sparse_ransac_threshold_px, max_iter,
            min(cfg.sparse_ransac_min_iterations, max_iter), cfg.sparse_ransac_confidence, cfg.pnp_backend, cfg.seed,
        )
        if not pnp.success:
            return done(StageEstimate("sparse", None, len(m), 0, pnp.reason))
        if pnp.num_inliers < cfg.min_sparse_inliers:
            return done(StageEstimate(
                "sparse", None, len(m), pnp.num_inliers,
                f"sparse PnP has {pnp.num_inliers} inliers < {cfg.min_sparse_inliers} ({len(m)} matches)",
            ))
        return done(StageEstimate("sparse", pnp.T_cam_world, len(m), pnp.num_inliers), p2[pnp.inliers], p3[pnp.inliers])

    def sparse_output_from_pose(
        self, image_rgb: np.ndarray, camera, T_cam_world: np.ndarray, name: str = "sparse",
        num_matches: int = 0, num_inliers: int = 0,
    ) -> SparseOutput:
        """A SparseOutput whose initial pose comes from elsewhere (the sparse node over a topic, a tracker, a test):
        features are extracted here, the estimate is ``T_cam_world`` with the given counts. Lets the dense
        refiner run without the in-process handoff."""
        feats, qvalid, reason, t_feat = self.extract(image_rgb, camera, T_cam_world)
        if reason:
            return self._refused(reason, {"features": t_feat})
        est = StageEstimate(name, np.asarray(T_cam_world, dtype=np.float64).copy(), int(num_matches), int(num_inliers))
        return SparseOutput(est, feats, feats.camera_fine, {"features": t_feat, "sparse": 0.0}, qvalid)

    # ------------------------------------------------------------------------------------------------- dense
    def render_view(self, camera: PinholeCamera, T_cam_world: np.ndarray):
        """Render the map's features and depth at a pose. -> (features [D, H, W], depth [H, W], alpha [H, W],
        number of Gaussians) on the localizer's device, or None when no Gaussian is in view."""
        from hi2gsloc_ros.render.rasterizer import render

        cloud = self.map_store.gaussians_for_view(camera, T_cam_world)
        if cloud is None or len(cloud) == 0:
            return None
        if cloud.features is None:
            raise LocalizerError("the map's Gaussians carry no features (not a feature map)")
        dev = self.device
        out = render(
            torch.from_numpy(cloud.means).to(dev),
            torch.from_numpy(cloud.quats).to(dev),
            torch.from_numpy(np.ascontiguousarray(cloud.scales(), dtype=np.float32)).to(dev),
            torch.from_numpy(np.ascontiguousarray(cloud.opacities(), dtype=np.float32)).to(dev),
            camera=camera,
            viewmat=torch.from_numpy(np.asarray(T_cam_world, dtype=np.float32)).to(dev),
            features=torch.from_numpy(np.asarray(cloud.features, dtype=np.float32)).to(dev),
            depth=True,
            backend=self.config.render_backend,
        )
        return out.features.permute(2, 0, 1), out.depth, out.alpha, len(cloud)

    def dense_iteration(
        self, features: DenseFeatures, T_cam_world: np.ndarray, name: str, query_valid: torch.Tensor | None = None
    ) -> tuple[StageEstimate, np.ndarray | None, np.ndarray | None]:
        """One render-and-match step at ``T_cam_world``. -> (StageEstimate with the new pose or None + reason,
        inlier points2d [M, 2], inlier points3d [M, 3])."""
        cfg = self.config
        cam = features.camera_fine
        with torch.inference_mode():
            rendered = self.render_view(cam, T_cam_world)
            if rendered is None:
                return StageEstimate(name, None, 0, 0, "render is empty: no map Gaussians in view"), None, None
            rf, depth, alpha, _n = rendered
            valid = (alpha > cfg.min_render_alpha) & (depth > 0) & torch.isfinite(depth)
            frac = float(valid.float().mean())
            if frac < cfg.min_render_valid_fraction:
                return StageEstimate(name, None, 0, 0, f"render is empty: {100 * frac:.1f} % of pixels covered"), None, None
            rf = rf / rf.norm(dim=0, keepdim=True).clamp_min(1e-12)
            rc, rvc = pool_coarse(rf, COARSE_STRIDE, valid)
            if cfg.coarse_source == "pool":
                qc, _ = pool_coarse(features.fine, COARSE_STRIDE)
            else:
                qc = features.coarse
            dm = coarse_to_fine_matches(
                features.fine, rf, qc, rc, method=cfg.matcher, temperature=cfg.temperature,
                coarse_threshold=cfg.coarse_threshold, fine_threshold=cfg.fine_threshold, ref_valid_coarse=rvc,
                ref_valid_fine=valid, subpixel=cfg.subpixel, max_matches=cfg.max_dense_matches,
                margin=cfg.fine_margin_px,
            )
            if query_valid is not None and len(dm):
                qi = dm.query_uv.floor().long()
                qi[:, 0].clamp_(0, cam.width - 1)
                qi[:, 1].clamp_(0, cam.height - 1)
                keep = query_valid[qi[:, 1], qi[:, 0]]
                dm.query_uv, dm.ref_uv, dm.ref_pix, dm.score = dm.query_uv[keep], dm.ref_uv[keep], dm.ref_pix[keep], dm.score[keep]
            n = len(dm)
            if n < cfg.min_dense_matches:
                return StageEstimate(name, None, n, 0, f"only {n} dense matches ({dm.num_coarse} coarse) < {cfg.min_dense_matches}"), None, None
            z = depth[dm.ref_pix[:, 1], dm.ref_pix[:, 0]].double().cpu().numpy()
            ref_uv = dm.ref_uv.double().cpu().numpy()
            p2 = dm.query_uv.double().cpu().numpy()
        # Lift rendered pixels: X_cam = K⁻¹ [u, v, 1] · z with u, v the pixel centres (already +0.5).
        Xc = np.stack([(ref_uv[:, 0] - cam.cx) / cam.fx * z, (ref_uv[:, 1] - cam.cy) / cam.fy * z, z], axis=1)
        T_wc = invert_pose(T_cam_world)
        p3 = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
        pnp = solve_pnp_ransac(
            p2, p3, cam, cfg.dense_ransac_threshold_px, cfg.dense_ransac_max_iterations,
            cfg.dense_ransac_min_iterations, cfg.dense_ransac_confidence, cfg.pnp_backend, cfg.seed,
        )
        if not pnp.success:
            return StageEstimate(name, None, n, 0, pnp.reason), None, None
        if pnp.num_inliers < cfg.min_dense_inliers:
            return StageEstimate(name, None, n, pnp.num_inliers, f"{pnp.num_inliers} dense inliers < {cfg.min_dense_inliers}"), None, None
        return StageEstimate(name, pnp.T_cam_world, n, pnp.num_inliers), p2[pnp.inliers], p3[pnp.inliers]

    def refine_dense(self, sparse: SparseOutput) -> LocalizationResult:
        """Dense iterations from the sparse pose, then the gate. -> LocalizationResult (never raises for bad data)."""
        cfg = self.config
        t0 = _now()
        timings = dict(sparse.timings_ms)
        est = sparse.estimate
        if sparse.refused or est.T_cam_world is None or sparse.features is None:
            timings["total"] = sum(timings.get(k, 0.0) for k in ("features", "sparse"))
            why = est.reason or "sparse stage produced no pose"
            return LocalizationResult(FAILED, why, None, est, [], timings)

        T = est.T_cam_world
        p2, p3 = sparse.inlier_points2d, sparse.inlier_points3d
        dense: list[StageEstimate] = []
        dense_total = 0.0
        for i in range(cfg.num_dense_iterations):
            ti = _now()
            name = f"dense_{i + 1}"
            try:
                st, q2, q3 = self.dense_iteration(sparse.features, T, name, sparse.query_valid)
            except (ValueError, RuntimeError) as e:  # a render/matching error ends refinement, not the process
                log.warning("%s failed: %s: %s", name, type(e).__name__, e)
                st, q2, q3 = StageEstimate(name, None, 0, 0, f"{type(e).__name__}: {e}"), None, None
            dense.append(st)
            if st.T_cam_world is not None:
                T, p2, p3 = st.T_cam_world, q2, q3
            timings[name] = _ms(ti)
            dense_total += timings[name]
        timings["dense"] = dense_total

        photo = None
        if cfg.photometric and sparse.features.image_fine is not None and any(d.T_cam_world is not None for d in dense):
            tp = _now()
            photo, q2, q3 = self.photometric_stage(sparse.features, T, sparse.query_valid)
            if photo.T_cam_world is not None:
                T, p2, p3 = photo.T_cam_world, q2, q3
            timings["photometric"] = _ms(tp)

        tg = _now()
        # the photometric pose is checked by the gate like one more iterate (rotation change, inliers)
        chain = dense + ([photo] if photo is not None else [])
        decision = consistency_gate(
            est, chain, max_rotation_deg=cfg.gate_rotation_deg,
            max_translation_m=cfg.gate_translation_m or None,
            min_sparse_inliers=cfg.min_sparse_inliers, min_dense_inliers=cfg.min_dense_inliers,
            dense_expected=cfg.num_dense_iterations > 0, min_dense_inlier_ratio=cfg.min_dense_inlier_ratio,
        )
        final = ([est] + [d for d in chain if d.T_cam_world is not None])[-1]
        cov = None
        if p2 is not None and len(p2) >= 4:
            cov = pose_covariance(
                T, p2, p3, sparse.camera, pixel_sigma_floor=cfg.pixel_sigma_floor,
                position_sigma_floor_m=cfg.position_sigma_floor_m, rotation_sigma_floor_deg=cfg.rotation_sigma_floor_deg,
            )
        conf = 0.0
        if decision.status == VALID:
            min_inl = cfg.min_dense_inliers if final is not est else cfg.min_sparse_inliers
            conf = pose_confidence(final.num_inliers, final.num_matches, min_inl, cfg.confidence_count_scale)
        timings["gate"] = _ms(tg)
        timings["total"] = timings.get("features", 0.0) + timings.get("sparse", 0.0) + _ms(t0)
        return LocalizationResult(decision.status, decision.reason, T, est, dense, timings, conf, cov, photo)

    def photometric_stage(
        self, features: DenseFeatures, T_cam_world: np.ndarray, query_valid: torch.Tensor | None = None
    ) -> tuple[StageEstimate, np.ndarray | None, np.ndarray | None]:
        """Photometric refinement at the fine grid. -> (StageEstimate "photometric", inlier 2D [M, 2], 3D [M, 3]);
        the estimate has no pose (and a reason) when it fails or jumps beyond the configured limits."""
        from hi2gsloc_ros.localize.photometric import PhotometricConfig, PhotometricError, refine_pose_photometric
        from hi2gsloc_ros.render.rasterizer import render_cloud

        cfg = self.config
        cam = features.camera_fine

        def render_rgb(T):
            cloud = self.map_store.gaussians_for_view(cam, T)
            if cloud is None or len(cloud) == 0:
                raise ValueError("no map Gaussians in view")
            out = render_cloud(cloud, cam, T, with_rgb=True, with_features=False, device=self.device,
                               backend=cfg.render_backend)
            return out.rgb.cpu().numpy(), out.depth.cpu().numpy(), out.alpha.cpu().numpy()

        qv = None if query_valid is None else query_valid.cpu().numpy()
        try:
            st, info = refine_pose_photometric(
                features.image_fine, cam, T_cam_world, render_fn=render_rgb,
                config=PhotometricConfig(max_iterations=cfg.photometric_iterations), query_valid=qv,
            )
        except (ValueError, RuntimeError, PhotometricError) as e:  # never let this stage end the query
            return StageEstimate("photometric", None, 0, 0, f"{type(e).__name__}: {e}"), None, None
        if st.T_cam_world is None:
            return st, None, None
        # a jump the flow cannot have produced from a near-correct pose means it locked onto something else
        gsd = self._gsd_at(T_cam_world, cam)
        if info["delta_t_m"] > cfg.photometric_max_shift_gsd * gsd or info["delta_deg"] > cfg.photometric_max_deg:
            return StageEstimate("photometric", None, st.num_matches, st.num_inliers,
                                 f"photometric moved {info['delta_t_m']:.2f} m / {info['delta_deg']:.2f} deg "
                                 f"(limits {cfg.photometric_max_shift_gsd * gsd:.2f} m / {cfg.photometric_max_deg} deg): "
                                 f"kept the dense pose"), None, None
        return st, info["inlier_points2d"], info["inlier_points3d"]

    def _gsd_at(self, T_cam_world: np.ndarray, camera: PinholeCamera) -> float:
        """Metres per fine pixel at the map's median ground height below the camera (for pixel-scaled limits).
        The pixel is the coarser of the query's and the map's fine pixels: a 640 px query against a map fitted at
        320 px is only as precise as the map (its dense pose is a few map pixels off, not query pixels)."""
        from hi2gsloc_ros.geometry.poses import camera_center

        c = camera_center(T_cam_world)
        ground_z = float(np.median(self.landmark_positions[:, 2])) if len(self.landmark_positions) else 0.0
        fx = camera.fx if self.map_fine_fx is None else min(camera.fx, self.map_fine_fx)
        return max(abs(c[2] - ground_z), 1.0) / fx

    def localize(self, image_rgb: np.ndarray, camera, prior: PosePrior | None = None) -> LocalizationResult:
        """Sparse + dense + gate for one image (see localize_sparse for the arguments)."""
        return self.refine_dense(self.localize_sparse(image_rgb, camera, prior))
