"""The dense stage: one render-and-match step from a pose (METHOD.md §5); the localizer runs it n times.

Render features + depth with the map's Gaussians for this view (``MapStore.gaussians_for_view``, paged by cell)
at the query's fine-grid camera and the current pose. The rendered coarse map is the 8×8 average pool of the
rendered fine map over pixels with enough opacity, renormalised (one render gives both levels, and pooling both
sides with the same operator keeps them comparable — the query's coarse map is pooled the same way by default,
``coarse_source="pool"``). Coarse PMM; fine PMM between each matched query cell's 8×8 window and the rendered
cell's window grown by ``fine_margin_px`` (1/8-resolution features are smooth inside a cell, and an un-grown
window pins matches to its border), then sub-pixel refinement of the query position (Gauss-Newton feature
alignment). Rendered pixels are lifted with the rendered depth (K⁻¹[u+0.5, v+0.5, 1]·z, then camera-to-world);
PnP + RANSAC. A step whose render is empty or that finds too few matches/inliers returns no pose and says why.
"""

from __future__ import annotations

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import invert_pose
from hi2gsloc_ros.localize.config import DenseConfig, LocalizerError
from hi2gsloc_ros.localize.features import COARSE_STRIDE, DenseFeatures
from hi2gsloc_ros.localize.matching import coarse_to_fine_matches, l2_normalize, pool_coarse
from hi2gsloc_ros.localize.pnp import solve_pnp_ransac
from hi2gsloc_ros.localize.result import StageEstimate
from hi2gsloc_ros.render.rasterizer import render


class DenseStage:
    """Render-and-match against one map store (anything with ``gaussians_for_view(camera, T_cam_world)``)."""

    def __init__(self, map_store, config: DenseConfig, render_backend: str, pnp_backend: str, seed: int,
                 device: torch.device) -> None:
        self.map_store = map_store
        self.config = config
        self.render_backend = render_backend
        self.pnp_backend = pnp_backend
        self.seed = seed
        self.device = device

    def render_view(self, camera: PinholeCamera, T_cam_world: np.ndarray):
        """Render the map's features and depth at a pose. -> (features [D, H, W], depth [H, W], alpha [H, W],
        number of Gaussians) on the device, or None when no Gaussian is in view."""
        cloud = self.map_store.gaussians_for_view(camera, T_cam_world)
        if cloud is None or len(cloud) == 0:
            return None
        if cloud.features is None:
            raise LocalizerError("the map's Gaussians carry no features (not a feature map)")
        dev = self.device
        out = render(
            torch.from_numpy(np.array(cloud.means)).to(dev),  # copies: a cell's cached arrays are read-only
            torch.from_numpy(np.array(cloud.quats)).to(dev),
            torch.from_numpy(np.ascontiguousarray(cloud.scales(), dtype=np.float32)).to(dev),
            torch.from_numpy(np.ascontiguousarray(cloud.opacities(), dtype=np.float32)).to(dev),
            camera=camera,
            viewmat=torch.from_numpy(np.asarray(T_cam_world, dtype=np.float32)).to(dev),
            features=torch.from_numpy(np.asarray(cloud.features, dtype=np.float32)).to(dev),
            depth=True,
            backend=self.render_backend,
        )
        assert out.features is not None  # rendered with features= (checked not None above), so they come back
        return out.features.permute(2, 0, 1), out.depth, out.alpha, len(cloud)

    def iteration(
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
                reason = f"render is empty: {100 * frac:.1f} % of pixels covered"
                return StageEstimate(name, None, 0, 0, reason), None, None
            rf = l2_normalize(rf, dim=0)
            rc, rvc = pool_coarse(rf, COARSE_STRIDE, valid)
            if cfg.coarse_source == "pool":
                qc, _ = pool_coarse(features.fine, COARSE_STRIDE)
            else:
                qc = features.coarse
            dm = coarse_to_fine_matches(
                features.fine, rf, qc, rc, method=cfg.matcher, temperature=cfg.temperature,
                coarse_threshold=cfg.coarse_threshold, fine_threshold=cfg.fine_threshold, ref_valid_coarse=rvc,
                ref_valid_fine=valid, subpixel=cfg.subpixel, max_matches=cfg.max_matches,
                max_coarse=cfg.max_coarse_matches or None, margin=cfg.fine_margin_px,
            )
            if query_valid is not None and len(dm):
                qi = dm.query_uv.floor().long()
                qi[:, 0].clamp_(0, cam.width - 1)
                qi[:, 1].clamp_(0, cam.height - 1)
                keep = query_valid[qi[:, 1], qi[:, 0]]
                dm.query_uv, dm.ref_uv = dm.query_uv[keep], dm.ref_uv[keep]
                dm.ref_pix, dm.score = dm.ref_pix[keep], dm.score[keep]
            n = len(dm)
            if n < cfg.min_matches:
                reason = f"only {n} dense matches ({dm.num_coarse} coarse) < {cfg.min_matches}"
                return StageEstimate(name, None, n, 0, reason), None, None
            z = depth[dm.ref_pix[:, 1], dm.ref_pix[:, 0]].double().cpu().numpy()
            ref_uv = dm.ref_uv.double().cpu().numpy()
            p2 = dm.query_uv.double().cpu().numpy()
        # Lift rendered pixels: X_cam = K⁻¹ [u, v, 1] · z with u, v the pixel centres (already +0.5).
        Xc = np.stack([(ref_uv[:, 0] - cam.cx) / cam.fx * z, (ref_uv[:, 1] - cam.cy) / cam.fy * z, z], axis=1)
        T_wc = invert_pose(T_cam_world)
        p3 = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
        pnp = solve_pnp_ransac(
            p2, p3, cam, cfg.ransac_threshold_px, cfg.ransac_max_iterations,
            cfg.ransac_min_iterations, cfg.ransac_confidence, self.pnp_backend, self.seed,
        )
        if not pnp.success:
            return StageEstimate(name, None, n, 0, pnp.reason), None, None
        if pnp.num_inliers < cfg.min_inliers:
            reason = f"{pnp.num_inliers} dense inliers < {cfg.min_inliers}"
            return StageEstimate(name, None, n, pnp.num_inliers, reason), None, None
        return StageEstimate(name, pnp.T_cam_world, n, pnp.num_inliers), p2[pnp.inliers], p3[pnp.inliers]
