"""Types and constants shared by the rasterizer and its backends (no backend imports this package's others).

Blending follows gsplat 1.5.3: a Gaussian contributes where its alpha ≥ ALPHA_MIN (1/255), alpha is clamped at
ALPHA_MAX, and a pixel stops when its transmittance would fall below T_MIN.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

ALPHA_MIN = 1.0 / 255.0  # gsplat ALPHA_THRESHOLD
ALPHA_MAX = 0.999
T_MIN = 1e-4  # transmittance at which a pixel is done (exclusive)
# Pixel-span bounds are computed in floating point; widen them a hair and let the exact α test decide, so no
# pair with α >= 1/255 is lost to rounding at the ellipse boundary.
SPAN_SLACK = 1e-3

# Real spherical-harmonics basis constants of 3DGS / gsplat (degree 0..3), evaluated at the unit viewing
# direction from the camera centre to the Gaussian. RGB = 0.5 + SH_C0 * f_dc for degree 0.
SH_C0 = 0.28209479177387814


class RasterizerError(ValueError):
    """Bad input to the rasterizer; the message names the offending tensor or argument."""


@dataclass
class BlendWeights:
    """Sparse blending weights of one render: rendered channel at pixel p = Σ weight · value[gaussian].

    pixel [P] int64 (v * width + u), gaussian [P] int64 (index into the rendered set), weight [P] float32 > 0.
    Sorted by pixel, front to back within a pixel.
    """

    pixel: torch.Tensor
    gaussian: torch.Tensor
    weight: torch.Tensor
    height: int
    width: int

    def __len__(self) -> int:
        return int(self.pixel.shape[0])

    def apply(self, values: torch.Tensor) -> torch.Tensor:
        """values [N, D] per-Gaussian -> [H, W, D] blended map (Σ_j w_pj values_j), the render's linear map."""
        out = torch.zeros((self.height * self.width, values.shape[1]), dtype=values.dtype, device=values.device)
        out.index_add_(0, self.pixel, values[self.gaussian] * self.weight.to(values.dtype)[:, None])
        return out.reshape(self.height, self.width, values.shape[1])


@dataclass
class RenderOutput:
    """rgb [H, W, 3] | None; features [H, W, D] | None; depth [H, W] | None; alpha [H, W];
    visible [N] bool | None (blending weight > 0 at some pixel); weights BlendWeights | None."""

    rgb: torch.Tensor | None
    features: torch.Tensor | None
    depth: torch.Tensor | None
    alpha: torch.Tensor
    visible: torch.Tensor | None
    weights: BlendWeights | None



_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def sh_to_rgb(sh: torch.Tensor, dirs: torch.Tensor | None, degree: int) -> torch.Tensor:
    """sh [N, K, 3] coefficients, dirs [N, 3] viewing directions (camera -> Gaussian, any norm; unused for
    degree 0), degree 0..3 with (degree+1)² <= K -> RGB [N, 3] = Σ basis·coeff + 0.5, clamped at 0 (3DGS)."""
    if not 0 <= degree <= 3 or (degree + 1) ** 2 > sh.shape[1]:
        raise RasterizerError(f"SH degree {degree} needs {(degree + 1) ** 2} coefficients, sh has {sh.shape[1]}")
    rgb = SH_C0 * sh[:, 0]
    if degree > 0:
        if dirs is None:
            raise RasterizerError(f"SH degree {degree} needs the viewing directions, dirs is None")
        d = dirs / dirs.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        x, y, z = (d[:, i:i + 1] for i in range(3))
        rgb = rgb - _SH_C1 * y * sh[:, 1] + _SH_C1 * z * sh[:, 2] - _SH_C1 * x * sh[:, 3]
        if degree > 1:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            rgb = (rgb + _SH_C2[0] * xy * sh[:, 4] + _SH_C2[1] * yz * sh[:, 5]
                   + _SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6] + _SH_C2[3] * xz * sh[:, 7]
                   + _SH_C2[4] * (xx - yy) * sh[:, 8])
            if degree > 2:
                rgb = (rgb + _SH_C3[0] * y * (3 * xx - yy) * sh[:, 9] + _SH_C3[1] * xy * z * sh[:, 10]
                       + _SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11]
                       + _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
                       + _SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13] + _SH_C3[5] * z * (xx - yy) * sh[:, 14]
                       + _SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15])
    return torch.clamp(rgb + 0.5, min=0.0)
