"""The Hi²-GSLoc localizer: it only chains the stages (METHOD.md §4–6); each stage lives in its own module.

For one query image (all poses ``T_cam_world``, world = map frame):
1. ``query``: input checks, undistortion, scale check against the map, features on the fine grid.
2. ``sparse``: L-G.D keypoints, landmark matching, PnP + RANSAC (heading search on canonical-heading maps).
3. ``dense``, up to ``dense.num_iterations`` times: render features + depth at the current pose, coarse-to-fine
   matching, PnP. An iteration that fails keeps the previous pose and records why; once an iteration's step is
   within ``dense.converged_gsd`` / ``dense.converged_deg`` the loop stops (the photometric stage takes over).
4. ``photometric``: optical flow between the query and the map's RGB render at the refined pose, PnP; a jump
   beyond a few map pixels is refused.
5. ``gate``: rotation change between consecutive iterates (sparse, dense_1..n, photometric) > 20° → unreliable;
   the last dense iterate explaining < 30 % of its matches → unreliable; too few inliers → failed. Confidence and
   a 6×6 covariance come from the final PnP.

Timings (ms) are reported per stage: features, sparse, dense_1..n, dense (sum), photometric, gate, total.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import camera_center, rotation_angle_deg
from hi2gsloc_ros.localize.config import LocalizerConfig, LocalizerError
from hi2gsloc_ros.localize.covariance import calibrated_covariance
from hi2gsloc_ros.localize.dense import DenseStage
from hi2gsloc_ros.localize.detector import LandmarkDetector
from hi2gsloc_ros.localize.features import (
    DenseFeatures,
    create_extractor,
    fine_camera,
    fine_grid_for,
    heading_rotation_deg,
)
from hi2gsloc_ros.localize.gate import consistency_gate, covariance_confidence, pose_confidence, pose_covariance
from hi2gsloc_ros.localize.photometric import PhotometricStage
from hi2gsloc_ros.localize.query import QueryInput
from hi2gsloc_ros.localize.result import FAILED, VALID, LocalizationResult, StageEstimate
from hi2gsloc_ros.localize.sparse import PosePrior, SparseOutput, SparseStage, refused_output

__all__ = ["Localizer", "LocalizerConfig", "LocalizerError", "PosePrior", "SparseOutput"]

log = logging.getLogger(__name__)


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
        name = cfg.features.extractor or info.get("name") or "xfeat"
        long_edge = int(cfg.features.fine_long_edge or info.get("fine_long_edge") or 640)
        self.extractor = create_extractor(name, device=self.device, fine_long_edge=long_edge)

        lm = map_store.landmarks()
        positions = np.asarray(lm.positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
            raise LocalizerError(f"map has no usable landmarks (positions shape {positions.shape})")
        # copy: the store shares read-only arrays
        feats = torch.as_tensor(np.array(lm.features, dtype=np.float32)).to(self.device)
        if feats.ndim != 2 or feats.shape[0] != len(positions):
            raise LocalizerError(f"landmark features {tuple(feats.shape)} do not match {len(positions)} positions")
        if feats.shape[1] != self.extractor.dim:
            raise LocalizerError(
                f"landmark features are {feats.shape[1]}-D but extractor {name!r} gives {self.extractor.dim}-D"
            )
        self.landmark_positions = positions  # [L, 3] float64
        self.landmark_features = feats / feats.norm(dim=1, keepdim=True).clamp_min(1e-12)  # [L, D]

        self.detector = None
        self.detector_name = cfg.sparse.detector
        if cfg.sparse.detector == "lgd":
            state = map_store.detector_state()
            if state is None:
                # Not silently wrong, only weaker: XFeat's keypoints still find landmark-matchable pixels.
                log.warning("map has no L-G.D detector; using XFeat keypoint scores instead")
                self.detector_name = "xfeat"
            else:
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

        cfg = self.config
        self.query_input = QueryInput(self.extractor, self.training_camera, self.canonical_heading,
                                      cfg.features.max_scale_ratio, cfg.sparse.nms_radius, self.device,
                                      cfg.features.max_clipped_fraction)
        self.sparse = SparseStage(self.query_input, self.landmark_positions, self.landmark_features, self.detector,
                                  cfg.sparse, cfg.pnp_backend, cfg.seed)
        self.dense = DenseStage(map_store, cfg.dense, cfg.render_backend, cfg.pnp_backend, cfg.seed, self.device)
        self.photometric = PhotometricStage(map_store, cfg.photometric, cfg.render_backend, self.device, self.gsd_at)

    # ------------------------------------------------------------------------------------------------ stages
    def scale_check(self, camera: PinholeCamera) -> str:
        """'' when the query's fine-pixel angular size is within the configured ratio of the map's, else why."""
        return self.query_input.scale_check(camera)

    def extract(self, image_rgb: np.ndarray, camera, T_cam_world: np.ndarray | None = None
                ) -> tuple[DenseFeatures | None, torch.Tensor | None, str, float]:
        """Input checks + features. -> (features, query validity [Hf, Wf] | None, reason, ms).
        T_cam_world: the (approximate) pose whose heading turns the image north-up for a canonical-heading map;
        None = heading unknown (the image then goes through the rotation canvas unrotated)."""
        t0 = _now()
        query, reason = self.query_input.prepare(image_rgb, camera)
        if query is None:
            return None, None, reason, _ms(t0)
        rotation = heading_rotation_deg(T_cam_world) if self.canonical_heading and T_cam_world is not None else None
        feats, reason = self.query_input.features(query, rotation)
        return feats, None if feats is None else query.valid_fine, reason, _ms(t0)

    def keypoints(
        self, features: DenseFeatures, query_valid: torch.Tensor | None = None, extractor_keypoints: bool = False
    ):
        """See SparseStage.keypoints."""
        return self.sparse.keypoints(features, query_valid, extractor_keypoints)

    def localize_sparse(self, image_rgb: np.ndarray, camera, prior: PosePrior | None = None) -> SparseOutput:
        """image_rgb [H, W, 3] uint8 taken by ``camera`` (PinholeCamera or CameraModel, size W x H) -> SparseOutput.
        Never raises for bad data: a refused or failed query comes back with estimate.T_cam_world None and a
        reason (see localize.sparse for the heading search)."""
        t0 = _now()
        query, reason = self.query_input.prepare(image_rgb, camera)
        if query is None:
            return refused_output(reason, {"features": _ms(t0)})
        return self.sparse.localize(query, prior, t0)

    def sparse_output_from_pose(
        self, image_rgb: np.ndarray, camera, T_cam_world: np.ndarray, name: str = "sparse",
        num_matches: int = 0, num_inliers: int = 0,
    ) -> SparseOutput:
        """A SparseOutput whose initial pose comes from elsewhere (the sparse node over a topic, a tracker, a test):
        features are extracted here, the estimate is ``T_cam_world`` with the given counts. Lets the dense
        refiner run without the in-process handoff."""
        feats, qvalid, reason, t_feat = self.extract(image_rgb, camera, T_cam_world)
        if feats is None:
            return refused_output(reason, {"features": t_feat})
        est = StageEstimate(name, np.asarray(T_cam_world, dtype=np.float64).copy(), int(num_matches), int(num_inliers))
        return SparseOutput(est, feats, feats.camera_fine, {"features": t_feat, "sparse": 0.0}, qvalid)

    def render_view(self, camera: PinholeCamera, T_cam_world: np.ndarray):
        """See DenseStage.render_view."""
        return self.dense.render_view(camera, T_cam_world)

    def refine_dense(self, sparse: SparseOutput) -> LocalizationResult:
        """Dense iterations from the sparse pose, the photometric stage, then the gate. -> LocalizationResult
        (never raises for bad data)."""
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
        for i in range(cfg.dense.num_iterations):
            ti = _now()
            name = f"dense_{i + 1}"
            try:
                st, q2, q3 = self.dense.iteration(sparse.features, T, name, sparse.query_valid)
            except (ValueError, RuntimeError) as e:  # a render/matching error ends refinement, not the process
                log.warning("%s failed: %s: %s", name, type(e).__name__, e)
                st, q2, q3 = StageEstimate(name, None, 0, 0, f"{type(e).__name__}: {e}"), None, None
            dense.append(st)
            converged = False
            if st.T_cam_world is not None:
                converged = self._dense_converged(T, st.T_cam_world, sparse.features.camera_fine)
                T, p2, p3 = st.T_cam_world, q2, q3
            timings[name] = _ms(ti)
            dense_total += timings[name]
            if converged:
                break
        timings["dense"] = dense_total

        photo = None
        if (cfg.photometric.enabled and sparse.features.image_fine is not None
                and any(d.T_cam_world is not None for d in dense)):
            tp = _now()
            qv = None if sparse.query_valid is None else sparse.query_valid.cpu().numpy()
            photo, q2, q3 = self.photometric.run(sparse.features.image_fine, sparse.features.camera_fine, T, qv)
            if photo.T_cam_world is not None:
                T, p2, p3 = photo.T_cam_world, q2, q3
            timings["photometric"] = _ms(tp)

        tg = _now()
        # the photometric pose is checked by the gate like one more iterate (rotation change, inliers)
        chain = dense + ([photo] if photo is not None else [])
        gate = cfg.gate
        decision = consistency_gate(
            est, chain, max_rotation_deg=gate.rotation_deg, max_translation_m=gate.translation_m or None,
            min_sparse_inliers=cfg.sparse.min_inliers, min_dense_inliers=cfg.dense.min_inliers,
            dense_expected=cfg.dense.num_iterations > 0, min_dense_inlier_ratio=gate.min_dense_inlier_ratio,
        )
        final = ([est] + [d for d in chain if d.T_cam_world is not None])[-1]
        cov = None
        gsd = 0.0
        if p2 is not None and len(p2) >= 4:
            # 2D and 3D inliers come as a pair from every stage; a SparseOutput with features has its camera
            assert p3 is not None and sparse.camera is not None
            cov = pose_covariance(
                T, p2, p3, sparse.camera, pixel_sigma_floor=gate.pixel_sigma_floor,
                position_sigma_floor_m=gate.position_sigma_floor_m,
                rotation_sigma_floor_deg=gate.rotation_sigma_floor_deg,
            )
            gsd = self.gsd_at(T, sparse.camera)
            cov = calibrated_covariance(cov, gsd, "cold", cfg.covariance)
        conf = 0.0
        if decision.status == VALID:
            min_inl = cfg.dense.min_inliers if final is not est else cfg.sparse.min_inliers
            conf = pose_confidence(final.num_inliers, final.num_matches, min_inl, gate.confidence_count_scale)
            conf *= covariance_confidence(cov, gsd)
        timings["gate"] = _ms(tg)
        timings["total"] = timings.get("features", 0.0) + timings.get("sparse", 0.0) + _ms(t0)
        return LocalizationResult(decision.status, decision.reason, T, est, dense, timings, conf, cov, photo)

    def _dense_converged(self, T_before: np.ndarray, T_after: np.ndarray, camera: PinholeCamera) -> bool:
        """True when a dense iteration's step (camera centre and rotation) is within dense.converged_gsd ground
        pixels and dense.converged_deg; never with converged_gsd 0 (all num_iterations run)."""
        cfg = self.config.dense
        if cfg.converged_gsd <= 0:
            return False
        step_m = float(np.linalg.norm(camera_center(T_after) - camera_center(T_before)))
        return (step_m <= cfg.converged_gsd * self.gsd_at(T_after, camera)
                and rotation_angle_deg(T_before[:3, :3], T_after[:3, :3]) <= cfg.converged_deg)

    def gsd_at(self, T_cam_world: np.ndarray, camera: PinholeCamera) -> float:
        """Metres per fine pixel at the map's median ground height below the camera (for pixel-scaled limits).
        The pixel is the coarser of the query's and the map's fine pixels: a 640 px query against a map fitted at
        320 px is only as precise as the map (its dense pose is a few map pixels off, not query pixels)."""
        c = camera_center(T_cam_world)
        ground_z = float(np.median(self.landmark_positions[:, 2])) if len(self.landmark_positions) else 0.0
        fx = camera.fx if self.map_fine_fx is None else min(camera.fx, self.map_fine_fx)
        return max(abs(c[2] - ground_z), 1.0) / fx

    def localize(self, image_rgb: np.ndarray, camera, prior: PosePrior | None = None) -> LocalizationResult:
        """Sparse + dense + photometric + gate for one image (see localize_sparse for the arguments)."""
        return self.refine_dense(self.localize_sparse(image_rgb, camera, prior))
