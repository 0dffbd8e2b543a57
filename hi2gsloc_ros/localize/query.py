"""The query image on its way into the stages: input checks, undistortion, scale check, features.

1. The image must be RGB (or grey) uint8 of the camera's size; a distorted ``CameraModel`` is undistorted first
   and the pinhole camera keeps the real K (an off-centre principal point is fine). An image that is mostly
   clipped (over-exposed white or black; ``max_clipped_fraction``) is refused before any stage runs.
2. Scale check (METHOD.md §8: a silent resolution mismatch once gave a 3000 m error): the angular size of one
   fine pixel of the query, 1 / f_fine, is compared with that of the map's training views; because the fine grid
   is built from each image's own K any resolution works as long as the field of view per fine pixel is
   comparable. ``ratio = f_fine(query) / f_fine(training)`` beyond ``max_scale_ratio`` (either way) is refused.
3. Features: the map's extractor on the query -> fine [D, Hf, Wf] + coarse maps and the fine-grid camera.
   Canonical-heading maps (manifest ``extractor.canonical_heading``) hold features of north-up views, so the
   query goes through the same rotation canvas, at the rotation the caller gives (the heading of a pose).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.localize.features import DenseFeatures


@dataclass
class PreparedQuery:
    """A query that passed the input checks. image: [H, W, 3] (or [H, W]) uint8, undistorted; camera: its
    pinhole camera; valid_fine: [Hf, Wf] bool on the localizer's device, False where undistortion left no image
    content (None = all valid)."""

    image: np.ndarray
    camera: PinholeCamera
    valid_fine: torch.Tensor | None


class QueryInput:
    """Checks and prepares query images for one map (see the module docstring).

    extractor: the localizer's FeatureExtractor; training_camera: the map's training camera (None = no scale
    check); erode_px: the validity mask is eroded by this (features next to the black fill are contaminated);
    max_clipped_fraction: share of clipped pixels beyond which an image is refused (1 = no check).
    """

    def __init__(self, extractor, training_camera: PinholeCamera | None, canonical_heading: bool,
                 max_scale_ratio: float, erode_px: int, device: torch.device,
                 max_clipped_fraction: float = 1.0) -> None:
        self.max_clipped_fraction = max_clipped_fraction
        self.extractor = extractor
        self.training_camera = training_camera
        self.canonical_heading = canonical_heading
        self.max_scale_ratio = max_scale_ratio
        self.erode_px = erode_px
        self.device = device

    def prepare(self, image_rgb, camera) -> tuple[PreparedQuery | None, str]:
        """-> (PreparedQuery, "") or (None, the reason the query is refused). Never raises for bad data."""
        if not isinstance(image_rgb, np.ndarray) or image_rgb.dtype != np.uint8 or not (
            image_rgb.ndim == 2 or (image_rgb.ndim == 3 and image_rgb.shape[2] == 3)
        ):
            desc = f"{type(image_rgb).__name__} {getattr(image_rgb, 'shape', '')} {getattr(image_rgb, 'dtype', '')}"
            return None, f"image must be RGB uint8 [H, W, 3] (or grey [H, W]), got {desc.strip()}"
        h, w = image_rgb.shape[:2]
        if not isinstance(camera, (PinholeCamera, CameraModel)):
            return None, f"camera must be a PinholeCamera or CameraModel, got {type(camera).__name__}"
        if (camera.width, camera.height) != (w, h):
            return None, (f"image is {w}x{h} but its camera is {camera.width}x{camera.height}; "
                          "pass the image's own intrinsics")
        original = image_rgb  # the exposure check counts the camera's pixels, not undistortion's black fill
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
        reason = self.scale_check(pinhole) or self.exposure_check(original)
        if reason:
            return None, reason
        if valid is None:
            return PreparedQuery(image_rgb, pinhole, None), ""
        valid_fine, reason = self._valid_on_fine_grid(valid, pinhole)
        if reason:
            return None, reason
        return PreparedQuery(image_rgb, pinhole, valid_fine), ""

    def _valid_on_fine_grid(self, valid: np.ndarray, pinhole: PinholeCamera) -> tuple[torch.Tensor | None, str]:
        """valid [H, W] bool -> [Hf, Wf] bool on the device (once per image: every heading candidate shares it)."""
        import cv2

        try:
            grid = self.extractor.fine_grid(pinhole.width, pinhole.height)
        except ValueError as e:  # FeatureExtractorError: the image cannot be put on the fine grid
            return None, f"feature extraction failed: {e}"
        m = cv2.resize(valid.astype(np.uint8), (grid.resized_w, grid.resized_h), interpolation=cv2.INTER_NEAREST)
        m = m[grid.crop_y : grid.crop_y + grid.height_fine, grid.crop_x : grid.crop_x + grid.width_fine]
        k = 2 * max(1, self.erode_px) + 1
        m = cv2.erode(m, np.ones((k, k), np.uint8))
        return torch.from_numpy(m > 0).to(self.device), ""

    def exposure_check(self, image: np.ndarray) -> str:
        """'' unless more than max_clipped_fraction of the pixels [H, W(, 3)] are clipped white (every channel
        >= 250) or black (every channel <= 5); then the reason. Subsampled 4× per axis: the share is what counts."""
        if self.max_clipped_fraction >= 1.0:
            return ""
        sub = image[::4, ::4]
        lo = sub.max(axis=-1) if sub.ndim == 3 else sub
        hi = sub.min(axis=-1) if sub.ndim == 3 else sub
        white, black = float(np.mean(hi >= 250)), float(np.mean(lo <= 5))
        if white + black > self.max_clipped_fraction:
            what = "over-exposed" if white >= black else "black"
            return (f"image is {what}: {100 * white:.0f} % of pixels clipped white, {100 * black:.0f} % black "
                    f"(limit {100 * self.max_clipped_fraction:.0f} % in all; features.max_clipped_fraction)")
        return ""

    def scale_check(self, camera: PinholeCamera) -> str:
        """'' when the query's fine-pixel angular size is within max_scale_ratio of the map's, else the reason."""
        if self.training_camera is None:
            return ""
        fq = self.extractor.fine_camera(camera)
        ft = self.extractor.fine_camera(self.training_camera)
        ratio = (0.5 * (fq.fx + fq.fy)) / (0.5 * (ft.fx + ft.fy))
        if max(ratio, 1.0 / ratio) > self.max_scale_ratio:
            return (
                f"query scale differs from the map's by {ratio:.2f}x (fine-grid focal {0.5 * (fq.fx + fq.fy):.1f} px "
                f"vs {0.5 * (ft.fx + ft.fy):.1f} px for the map's {self.training_camera.width}x"
                f"{self.training_camera.height} training camera; limit {self.max_scale_ratio:g}x): check the "
                f"query intrinsics/resolution"
            )
        return ""

    def features(self, query: PreparedQuery, rotation_deg: float | None) -> tuple[DenseFeatures | None, str]:
        """Features of a prepared query, rotated by ``rotation_deg`` for the network (None = not rotated)."""
        if self.canonical_heading and rotation_deg is None:
            rotation_deg = 0.0  # the map's features all went through the rotation canvas; so must the query's
        try:
            return self.extractor.extract(query.image, query.camera, rotation_deg), ""
        except ValueError as e:  # FeatureExtractorError: the image cannot be put on the fine grid
            return None, f"feature extraction failed: {e}"
