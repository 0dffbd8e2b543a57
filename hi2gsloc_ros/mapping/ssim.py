"""SSIM (Wang et al. 2004) with the 11×11 Gaussian window (σ = 1.5) that 3DGS trains and evaluates with."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

C1 = 0.01 ** 2
C2 = 0.03 ** 2


def _window(size: int, sigma: float, channels: int, dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
    g = g / g.sum()
    w2 = (g[:, None] @ g[None, :]).to(dtype=dtype, device=device)
    return w2.expand(channels, 1, size, size).contiguous()


def ssim_map(a: torch.Tensor, b: torch.Tensor, window_size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """a, b [H, W, C] in [0, 1] -> SSIM map [H, W] (mean over channels; zero padding at the borders, as 3DGS)."""
    if a.shape != b.shape or a.dim() != 3:
        raise ValueError(f"ssim_map needs two [H, W, C] images of the same shape, got {tuple(a.shape)} and "
                         f"{tuple(b.shape)}")
    c = a.shape[2]
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    w = _window(window_size, sigma, c, a.dtype, a.device)
    pad = window_size // 2
    mu_x = F.conv2d(x, w, padding=pad, groups=c)
    mu_y = F.conv2d(y, w, padding=pad, groups=c)
    sxx = F.conv2d(x * x, w, padding=pad, groups=c) - mu_x ** 2
    syy = F.conv2d(y * y, w, padding=pad, groups=c) - mu_y ** 2
    sxy = F.conv2d(x * y, w, padding=pad, groups=c) - mu_x * mu_y
    s = ((2 * mu_x * mu_y + C1) * (2 * sxy + C2)) / ((mu_x ** 2 + mu_y ** 2 + C1) * (sxx + syy + C2))
    return s[0].mean(0)


def ssim(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM of two [H, W, C] images over the pixels where mask [H, W] (bool) is true (all when None)."""
    s = ssim_map(a, b)
    if mask is None:
        return s.mean()
    return s[mask].mean()


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR in dB of [H, W, C] images in [0, 1] over the masked pixels."""
    d = (a - b) ** 2
    mse = float(d[mask].mean() if mask is not None else d.mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)
