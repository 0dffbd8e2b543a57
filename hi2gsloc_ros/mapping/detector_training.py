"""Training the L-G.D landmark detector of a map (METHOD.md §3, STDLoc's KpDetector training), at build time.

Targets: 1 at the pixels where visible landmarks project on a training view, 0 elsewhere; pixel-wise BCE on the
detector's output over the view's fine feature map; AdamW + cosine decay, optional gradient accumulation and
random crops. The model and its query-time use are in ``localize.detector``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from hi2gsloc_ros.localize.detector import DetectorError, LandmarkDetector

log = logging.getLogger(__name__)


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
    # backward). Each crop is run with a context margin of up to 4 px (clamped at the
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
                    f"view {i}: features must be [{dim}, H, W] with target [H, W], got {tuple(f.shape)} and "
                    f"{tuple(t.shape)}"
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
