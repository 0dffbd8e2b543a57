"""L-G.D: the landmark-guided scene-specific keypoint detector (METHOD.md §3, STDLoc's KpDetector).

A shallow CNN on a dense fine feature map predicts, per pixel, the probability that a map landmark projects
there. It is trained per map on the training views (target 1 at the pixels where visible landmarks project,
0 elsewhere, pixel-wise BCE) and at query time picks the pixels whose features are matched to landmarks.

- ``LandmarkDetector(dim)``: Conv3x3 D->128, SiLU, 128->64, SiLU, 64->32, SiLU, 32->1, Sigmoid (padding 1).
- ``detect_keypoints(score_map, nms_radius, threshold, top_k)``: SuperPoint-style max-pool NMS, threshold, top-k.
- ``train_detector(...)``: AdamW + cosine decay, optional gradient accumulation and random crops.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

log = logging.getLogger(__name__)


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
        return self(features[None].to(device=p.device, dtype=p.dtype))[0, 0]

    @classmethod
    def from_state_dict(cls, state_dict: dict) -> "LandmarkDetector":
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
    x = scores[None, None]

    def pool(t: torch.Tensor) -> torch.Tensor:
        # the square window's max as a row max of column maxes: the same values, ~4x faster for r = 4 at 640 px
        k = 2 * nms_radius + 1
        t = F.max_pool2d(t, kernel_size=(1, k), stride=1, padding=(0, nms_radius))
        return F.max_pool2d(t, kernel_size=(k, 1), stride=1, padding=(nms_radius, 0))

    zeros = torch.zeros_like(x)
    max_mask = x == pool(x)
    for _ in range(2):
        supp_mask = pool(max_mask.float()) > 0
        supp_scores = torch.where(supp_mask, zeros, x)
        new_max_mask = supp_scores == pool(supp_scores)
        max_mask = max_mask | (new_max_mask & ~supp_mask)
    return torch.where(max_mask, x, zeros)[0, 0]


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


def keypoint_recall(pred_uv: torch.Tensor, target_uv: torch.Tensor, radius_px: float = 2.0) -> float:
    """Share of targets [M, 2] with a prediction [K, 2] within radius_px (1.0 when there is no target)."""
    if len(target_uv) == 0:
        return 1.0
    if len(pred_uv) == 0:
        return 0.0
    d = torch.cdist(target_uv.float(), pred_uv.float())  # [M, K]; both are at most a few thousand
    return float((d.min(dim=1).values <= radius_px).float().mean())


def landmark_target(uv: np.ndarray | torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Projected landmark positions uv [M, 2] (continuous pixel coords) -> binary target [H, W] float32 with 1 at
    the pixel containing each in-bounds projection (floor of the continuous coordinate)."""
    uv = torch.as_tensor(np.asarray(uv, dtype=np.float64)).reshape(-1, 2)
    t = torch.zeros(height, width)
    u = torch.floor(uv[:, 0]).long()
    v = torch.floor(uv[:, 1]).long()
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    t[v[ok], u[ok]] = 1.0
    return t


# --- training ------------------------------------------------------------------------------------------------
@dataclass
class DetectorTrainConfig:
    iterations: int = 300  # optimizer steps; STDLoc uses 30k on a GPU, a few hundred suffice for a CPU build
    lr: float = 1e-3
    lr_min: float = 5e-4  # cosine decay end point (STDLoc)
    weight_decay: float = 1e-2  # AdamW default
    grad_accum: int = 1  # samples (crops, or whole views when crop is None) per optimizer step (STDLoc: 8 views)
    # Random square crops of this side (None = whole maps). The net sees 9x9 pixels (four 3x3 convs), so a crop
    # trains the same function as the whole map at a fraction of the cost (640x480 is ~1 MFLOP/px for forward +
    # backward: ~10 s a step on two cores). Each crop is run with a context margin of up to 4 px (clamped at the
    # image edge) and the loss counts only its core, so the crop's artificial borders never enter the loss.
    crop: int | None = 192
    # Share of crops centred (with jitter) on a random landmark pixel of the view; the rest are uniform. Landmark
    # pixels are ~0.5 % of a view: without it most small crops hold no positive at all.
    positive_fraction: float = 0.0
    # BCE weight of positive pixels. STDLoc uses none (1.0); with few iterations the net first only learns the
    # "background everywhere" prior, a weight > 1 reaches the ranking phase sooner.
    pos_weight: float = 1.0
    seed: int = 0
    log_every: int = 50


RECEPTIVE_MARGIN = 4  # four 3x3 convolutions


@dataclass
class DetectorTrainResult:
    detector: LandmarkDetector
    losses: list[float] = field(default_factory=list)  # per optimizer step (mean over the accumulated samples)
    seconds: float = 0.0


def train_detector(
    feature_maps: Sequence[torch.Tensor],
    target_maps: Sequence[torch.Tensor],
    iterations: int | None = None,
    lr: float | None = None,
    config: DetectorTrainConfig | None = None,
    device: str | torch.device = "cpu",
    detector: LandmarkDetector | None = None,
    progress: bool = False,
) -> DetectorTrainResult:
    """Train L-G.D on views: feature_maps[i] [D, H_i, W_i] (fine maps; float16 is fine, cast per sample) and
    target_maps[i] [H_i, W_i] in {0, 1}. Sequences may be lazy (only ``len`` and indexing are used), so a caller
    can re-extract features on demand instead of holding every map. Explicit ``iterations`` / ``lr`` override
    ``config``. Returns the trained detector (eval mode, on ``device``) with the loss history."""
    cfg = DetectorTrainConfig() if config is None else DetectorTrainConfig(**vars(config))
    if iterations is not None:
        cfg.iterations = int(iterations)
    if lr is not None:
        cfg.lr = float(lr)
    n = len(feature_maps)
    if n == 0 or n != len(target_maps):
        raise DetectorError(f"need the same non-zero number of feature and target maps, got {n} and {len(target_maps)}")
    if cfg.iterations < 0 or cfg.grad_accum < 1:
        raise DetectorError(f"iterations must be >= 0 and grad_accum >= 1, got {cfg.iterations}, {cfg.grad_accum}")
    if cfg.crop is not None and cfg.crop < 1:
        raise DetectorError(f"crop must be >= 1 or None, got {cfg.crop}")
    dim = int(feature_maps[0].shape[0])
    if detector is None:
        # Seeded initialisation for reproducible builds, without touching the caller's global RNG state.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            detector = LandmarkDetector(dim)
    if detector.dim != dim:
        raise DetectorError(f"detector takes {detector.dim}-D features but the maps are {dim}-D")
    det = detector.to(device).train()
    gen = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.AdamW(det.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    eta_min = min(cfg.lr_min, cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.iterations, 1), eta_min=eta_min)
    pos_weight = torch.tensor(float(cfg.pos_weight), device=device)
    positives: dict[int, torch.Tensor] = {}  # view -> [P, 2] (y, x) of its landmark pixels, found once
    losses: list[float] = []
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.iterations, desc="train L-G.D", unit="it")
    for it in range(cfg.iterations):
        opt.zero_grad(set_to_none=True)
        total = 0.0
        for _ in range(cfg.grad_accum):
            i = int(torch.randint(n, (1,), generator=gen))
            f, t = feature_maps[i], target_maps[i]
            if f.ndim != 3 or f.shape[0] != dim or tuple(t.shape) != tuple(f.shape[1:]):
                raise DetectorError(
                    f"view {i}: features must be [{dim}, H, W] with target [H, W], got {tuple(f.shape)} and {tuple(t.shape)}"
                )
            if i not in positives:
                positives[i] = torch.nonzero(t > 0.5)
            window, core = _sample_window(t.shape, cfg, positives[i], gen)
            (wy0, wy1, wx0, wx1), (cy0, cy1, cx0, cx1) = window, core
            x = f[None, :, wy0:wy1, wx0:wx1].to(device=device, dtype=torch.float32)
            y = t[None, None, cy0:cy1, cx0:cx1].to(device=device, dtype=torch.float32)
            logits = det.logits(x)[:, :, cy0 - wy0 : cy1 - wy0, cx0 - wx0 : cx1 - wx0]
            loss = F.binary_cross_entropy_with_logits(logits, y, pos_weight=pos_weight)
            (loss / cfg.grad_accum).backward()
            total += float(loss.detach())
        opt.step()
        sched.step()
        losses.append(total / cfg.grad_accum)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
        if cfg.log_every and (it % cfg.log_every == 0 or it == cfg.iterations - 1):
            log.info("L-G.D step %d/%d loss %.5f lr %.2e", it + 1, cfg.iterations, losses[-1], sched.get_last_lr()[0])
    if bar is not None:
        bar.close()
    return DetectorTrainResult(det.eval(), losses, time.perf_counter() - t0)


def _sample_window(shape, cfg: DetectorTrainConfig, pos: torch.Tensor, gen: torch.Generator):
    """-> (context window (y0, y1, x0, x1), loss core (y0, y1, x0, x1)) inside an H x W map."""
    H, W = int(shape[0]), int(shape[1])
    if cfg.crop is None:
        return (0, H, 0, W), (0, H, 0, W)
    ch, cw = min(cfg.crop, H), min(cfg.crop, W)
    use_pos = len(pos) > 0 and float(torch.rand(1, generator=gen)) < cfg.positive_fraction
    if use_pos:
        py, px = (int(v) for v in pos[int(torch.randint(len(pos), (1,), generator=gen))])
        # Jittered so the positive is anywhere in the core, not always at its centre.
        y0 = py - int(torch.randint(ch, (1,), generator=gen))
        x0 = px - int(torch.randint(cw, (1,), generator=gen))
        y0, x0 = min(max(y0, 0), H - ch), min(max(x0, 0), W - cw)
    else:
        y0 = int(torch.randint(H - ch + 1, (1,), generator=gen))
        x0 = int(torch.randint(W - cw + 1, (1,), generator=gen))
    m = RECEPTIVE_MARGIN
    window = (max(y0 - m, 0), min(y0 + ch + m, H), max(x0 - m, 0), min(x0 + cw + m, W))
    return window, (y0, y0 + ch, x0, x0 + cw)


__all__ = [
    "DetectorError",
    "DetectorTrainConfig",
    "DetectorTrainResult",
    "LandmarkDetector",
    "detect_keypoints",
    "keypoint_recall",
    "landmark_target",
    "load_detector",
    "max_pool_nms",
    "save_detector",
    "train_detector",
]
