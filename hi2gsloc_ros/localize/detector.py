"""L-G.D: the landmark-guided scene-specific keypoint detector (METHOD.md §3, STDLoc's KpDetector).

A shallow CNN on a dense fine feature map predicts, per pixel, the probability that a map landmark projects
there. It is trained per map on the training views (target 1 at the pixels where visible landmarks project,
0 elsewhere, pixel-wise BCE) and at query time picks the pixels whose features are matched to landmarks.

- ``LandmarkDetector(dim)``: Conv3x3 D->128, SiLU, 128->64, SiLU, 64->32, SiLU, 32->1, Sigmoid (padding 1).
- ``detect_keypoints(score_map, nms_radius, threshold, top_k)``: SuperPoint-style max-pool NMS, threshold, top-k.
Training (per map, at build time) is in ``mapping.detector_training``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


class DetectorError(ValueError):
    """Bad detector input (shapes, state dict, training data); the message names what is wrong."""


class LandmarkDetector(nn.Module):
    """features [B, D, H, W] -> landmark probability [B, 1, H, W] (same H, W: every conv is 3x3, padding 1)."""

    def __init__(self, dim: int = 64) -> None:
        super().__init__()
        if int(dim) <= 0:
            raise DetectorError(f"feature dimension must be positive, got {dim}")
        self.dim = int(dim)
        # Layer indices (net.0, net.2, net.4, net.6) are the state-dict keys stored in maps: keep this layout.
        self.net = nn.Sequential(
            nn.Conv2d(self.dim, 128, 3, padding=1),
            nn.SiLU(),
            nn.Conv2d(128, 64, 3, padding=1),
            nn.SiLU(),
            nn.Conv2d(64, 32, 3, padding=1),
            nn.SiLU(),
            nn.Conv2d(32, 1, 3, padding=1),
            nn.Sigmoid(),
        )

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """[B, D, H, W] -> pre-sigmoid [B, 1, H, W] (training uses BCE-with-logits, which is stable at 0 and 1)."""
        if x.ndim != 4 or x.shape[1] != self.dim:
            raise DetectorError(f"detector expects features [B, {self.dim}, H, W], got {tuple(x.shape)}")
        return self.net[:-1](x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))

    @torch.no_grad()
    def score_map(self, features: torch.Tensor) -> torch.Tensor:
        """features [D, H, W] (any float dtype) -> scores [H, W] float32 in [0, 1]."""
        p = next(self.parameters())
        # channels-last input: oneDNN's CPU convolutions take 129 instead of 155 ms on a [64, 240, 320] map
        x = features[None].to(device=p.device, dtype=p.dtype).contiguous(memory_format=torch.channels_last)
        return self(x)[0, 0]

    @classmethod
    def from_state_dict(cls, state_dict: dict) -> LandmarkDetector:
        """Rebuild from a saved state dict (dimension read from the first conv), loaded strictly."""
        try:
            w = state_dict["net.0.weight"]
        except (KeyError, TypeError):
            raise DetectorError("detector state dict has no 'net.0.weight' (not an L-G.D state dict)") from None
        det = cls(int(w.shape[1]))
        try:
            det.load_state_dict(state_dict, strict=True)
        except RuntimeError as e:
            raise DetectorError(f"detector state dict does not match the L-G.D architecture: {e}") from e
        return det.eval()


def save_detector(detector: LandmarkDetector, path: str | Path) -> None:
    torch.save({k: v.detach().cpu() for k, v in detector.state_dict().items()}, Path(path))


def load_detector(path: str | Path, device: str | torch.device = "cpu") -> LandmarkDetector:
    try:
        sd = torch.load(Path(path), map_location="cpu", weights_only=True)
    except (OSError, RuntimeError) as e:
        raise DetectorError(f"cannot read detector weights {path}: {e}") from e
    return LandmarkDetector.from_state_dict(sd).to(device)


# --- inference -----------------------------------------------------------------------------------------------
def max_pool_nms(scores: torch.Tensor, nms_radius: int) -> torch.Tensor:
    """SuperPoint's simple_nms: scores [H, W] -> scores with every non-maximum set to 0.

    A pixel survives when it equals the maximum of its (2r+1)^2 window; two refinement passes then revive maxima
    that were only suppressed by an already-suppressed neighbour (SuperGlue's implementation, used by STDLoc).
    Exact ties inside one window all survive, as in the reference.
    """
    if nms_radius < 0:
        raise DetectorError(f"nms_radius must be >= 0, got {nms_radius}")
    if nms_radius == 0:
        return scores.clone()
    k = 2 * nms_radius + 1
    kernel = np.ones((k, k), np.uint8)

    def pool(t: torch.Tensor) -> torch.Tensor:  # t [H, W] -> the max of each pixel's (2r+1)^2 window
        if t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64):
            # cv2's dilation is that max (exact: outside the image counts as -inf, as max_pool2d's padding)
            # at 0.06 ms instead of 1.5 ms for torch's max_pool2d on a 320x240 map; NMS runs per heading candidate
            return torch.from_numpy(cv2.dilate(t.detach().contiguous().numpy(), kernel))
        # the square window's max as a row max of column maxes: the same values, cheaper than a 2-D max-pool
        t = F.max_pool2d(t[None, None], kernel_size=(1, k), stride=1, padding=(0, nms_radius))
        return F.max_pool2d(t, kernel_size=(k, 1), stride=1, padding=(nms_radius, 0))[0, 0]

    x = scores
    zeros = torch.zeros_like(x)
    max_mask = x == pool(x)
    for _ in range(2):
        supp_mask = pool(max_mask.to(x.dtype)) > 0
        supp_scores = torch.where(supp_mask, zeros, x)
        new_max_mask = supp_scores == pool(supp_scores)
        max_mask = max_mask | (new_max_mask & ~supp_mask)
    return torch.where(max_mask, x, zeros)


def detect_keypoints(
    score_map: torch.Tensor,
    nms_radius: int = 4,
    threshold: float = 0.01,
    top_k: int = 2048,
    border: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """score_map [H, W] -> (uv [K, 2] float32 pixel coordinates, pixel centres at +0.5; scores [K]), K <= top_k.

    Keeps NMS maxima with score > threshold, at least ``border`` pixels from the edge, the top_k highest first
    (ties broken by raster order so results are deterministic). The default threshold is low because BCE without
    positive re-weighting keeps probabilities small; the localizer normally relies on top_k.
    """
    if score_map.ndim != 2:
        raise DetectorError(f"score_map must be [H, W], got {tuple(score_map.shape)}")
    s = max_pool_nms(score_map.float(), nms_radius)
    keep = s > threshold
    if border > 0:
        keep[:border] = False
        keep[-border:] = False
        keep[:, :border] = False
        keep[:, -border:] = False
    vy, vx = torch.nonzero(keep, as_tuple=True)  # raster order
    sc = s[vy, vx]
    order = torch.argsort(-sc, stable=True)[: int(top_k)]
    uv = torch.stack([vx[order].float() + 0.5, vy[order].float() + 0.5], dim=-1)
    return uv, sc[order]


__all__ = ["DetectorError", "LandmarkDetector", "detect_keypoints", "load_detector", "max_pool_nms", "save_detector"]
