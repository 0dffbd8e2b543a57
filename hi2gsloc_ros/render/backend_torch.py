"""Pure-torch Gaussian rasterizer with gsplat 1.5 semantics (the CPU backend of ``render.rasterizer``).

Size: one module because projection, pair generation and the blend's analytic backward share private tensor
layouts that only make sense together (splitting them would export internals).

Runs wherever torch runs (CPU, or CUDA tensors) and is differentiable with autograd w.r.t. means, quats,
scales, opacities, colours/features (and the viewmat). Callers use ``render.rasterizer.render``; this module
does no input validation of its own.

Semantics (gsplat 1.5.3 ``rasterization`` with ``packed=False``, METHOD.md §9):

- Projection: camera-frame mean ``m_c = R m + t``; Gaussians with ``z < near_plane`` or ``z > far_plane`` are
  culled. EWA: ``cov2d = J R Σ Rᵀ Jᵀ`` with the perspective Jacobian at the mean, whose x/z, y/z are clamped
  to the frustum grown by 30 % of the half field of view on each side (gsplat's ``lim_x_pos = (W - cx)/fx +
  0.3·tan_fovx``, ``lim_x_neg = cx/fx + 0.3·tan_fovx``; for a centred principal point this is the classic
  1.3 × tan-fov clamp). ``cov2d += eps2d·I``; conic = inverse; "antialiased" multiplies the opacity by
  ``sqrt(det(cov2d) / det(cov2d + eps2d·I))``.
- Pixel (u, v) has its centre at (u + 0.5, v + 0.5). ``σ = ½(a dx² + c dy²) + b dx dy`` with conic (a, b, c),
  ``α = min(0.999, o·exp(-σ))``; a pair with ``α < 1/255`` is skipped (gsplat also skips ``σ < 0``, which
  cannot happen for the positive-definite conics that survive projection).
- Front-to-back by camera z of the mean; the blending weight is ``w = α·T`` with T the transmittance before
  the Gaussian. gsplat's early stop is exclusive: the first Gaussian whose contribution would bring T to
  ``T·(1 - α) <= 1e-4`` is not blended, nor is anything behind it.
- Footprint: gsplat 1.5 bounds each Gaussian by its opacity-aware box (``sqrt(2 ln(255·o))`` standard
  deviations per axis, capped at 3.33), i.e. by the region where ``α >= 1/255``; every pixel outside that
  region would be skipped by the α test anyway. So the set of contributing pairs is exactly
  "every pixel centre where α >= 1/255", independent of tiling. (gsplat <= 1.4 used a square
  ``ceil(3·sqrt(λ_max))`` radius instead, which cut off a little of the footprint of Gaussians with
  opacity > 0.35 at some pixels; we follow 1.5.3, the version the CUDA backend targets.)

Algorithm (vectorised, no per-pixel Python loop):

1. Cull by camera z (one gather of a packed parameter tensor, skipped when nothing is culled), project,
   cull by the α >= 1/255 region against the image, sort the survivors by depth once.
2. Scanline pair generation: for every Gaussian and every pixel row its region touches, the exact pixel span
   of the ellipse ``σ <= ln(255·o)`` (a quadratic in dx) is computed; pairs are expanded from those spans.
   Pairs come out grouped by Gaussian in depth order, so one *stable* sort of the int32 pixel ids gives
   pixel-major, front-to-back order (a single sort; no boolean compaction of pair arrays; the exact α test
   still decides every pair).
3. log α along a span is a quadratic in the pixel offset, evaluated from three per-row coefficients.
4. Transmittance: float64 cumulative sum of log(1 - α) over the pixel-major pair list, minus each pixel's
   running sum before its first pair; the early stop is a mask on the inclusive transmittance.
5. Blending is a sparse CSR (pixels × Gaussians) times dense (Gaussians × channels) product (MKL on the CPU),
   channels in chunks of at most 64; colour/feature tables are addressed by original index, so they are
   never gathered per render.
6. Steps 3-5 are one autograd node with an analytic backward (``_BlendPairs``); the projection and the
   per-row coefficients stay plain autograd.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from hi2gsloc_ros.render.types import ALPHA_MAX, ALPHA_MIN, SPAN_SLACK, T_MIN

LOG_T_MIN = math.log(T_MIN)
_LOG_ALPHA_MAX = math.log(ALPHA_MAX)
_LOG_ALPHA_MIN = math.log(ALPHA_MIN)
CHANNEL_CHUNK = 64


@dataclass
class TorchRender:
    """What the torch backend returns; ``render.rasterizer.render`` turns it into a ``RenderOutput``.

    images: one [H*W, C_i] blended image per input block; alpha: [H*W]; depth_sum: [H*W] Σ w·z or None;
    gauss_ids: [M] original index of each local (depth-sorted, in-view) Gaussian; pair_pixel: [P] int32,
    pair_gauss: [P] int32 local ids, pair_weight: [P] (pixel-major, front-to-back; weights may be 0).
    """

    images: list[torch.Tensor]
    alpha: torch.Tensor
    depth_sum: torch.Tensor | None
    gauss_ids: torch.Tensor
    pair_pixel: torch.Tensor
    pair_gauss: torch.Tensor
    pair_weight: torch.Tensor


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """quats: [N, 4] (w, x, y, z), any non-zero norm -> [N, 3, 3] rotation matrices (differentiable)."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


@dataclass
class Projection:
    """In-view Gaussians after culling, sorted front to back (M of them).

    ids [M] int64 original indices; means2d [M, 2] pixels; conics [M, 3] (a, b, c); opac [M] effective
    opacity (compensated in antialiased mode); depths [M] camera z; cov_xx/cov_yy [M] blurred 2D variances
    (detached, for the bounds); s_max [M] = ln(255·o) (detached), the σ level of the α = 1/255 contour.
    """

    ids: torch.Tensor
    means2d: torch.Tensor
    conics: torch.Tensor
    opac: torch.Tensor
    depths: torch.Tensor
    cov_xx: torch.Tensor
    cov_yy: torch.Tensor
    s_max: torch.Tensor


def project_gaussians(
    means: torch.Tensor,  # [N, 3] world
    quats: torch.Tensor,  # [N, 4] wxyz
    scales: torch.Tensor,  # [N, 3] activated
    opacities: torch.Tensor,  # [N] activated
    viewmat: torch.Tensor,  # [4, 4] world-to-camera, OpenCV axes
    fx: float, fy: float, cx: float, cy: float, width: int, height: int,
    near_plane: float, far_plane: float, eps2d: float, antialiased: bool,
) -> Projection:
    R = viewmat[:3, :3]
    t = viewmat[:3, 3]
    # Cull on camera z before anything per-Gaussian is expensive: z needs one dot product per Gaussian.
    z_all = means.detach() @ R[2].detach() + t[2].detach()
    in_range = (z_all >= near_plane) & (z_all <= far_plane)
    idx = torch.nonzero(in_range).squeeze(1)
    if idx.shape[0] == means.shape[0]:
        m, q, s, o = means, quats, scales, opacities  # everything in front (the usual aerial view): no copy
    else:
        # One gather of a packed parameter tensor instead of four separate fancy-indexing passes.
        packed = torch.cat([means, quats, scales, opacities[:, None]], dim=1).index_select(0, idx)
        m, q, s, o = packed[:, 0:3], packed[:, 3:7], packed[:, 7:10], packed[:, 10]

    mc = m @ R.T + t  # [M, 3]
    Mw = quat_to_rotmat(q) * s[:, None, :]  # R_q diag(s): Σ_world = Mw Mwᵀ
    Mc = torch.matmul(R, Mw)  # [M, 3, 3]: Σ_cam = Mc Mcᵀ
    x, y, z = mc.unbind(-1)
    rz = 1.0 / z
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    # The Jacobian is evaluated at the clamped direction so Gaussians far outside the view do not blow up.
    tx = z * torch.clamp(x * rz, -lim_x_neg, lim_x_pos)
    ty = z * torch.clamp(y * rz, -lim_y_neg, lim_y_pos)
    rz2 = rz * rz
    J0 = (fx * rz)[:, None] * Mc[:, 0, :] - (fx * tx * rz2)[:, None] * Mc[:, 2, :]  # row 0 of J·Mc  [M, 3]
    J1 = (fy * rz)[:, None] * Mc[:, 1, :] - (fy * ty * rz2)[:, None] * Mc[:, 2, :]  # row 1 of J·Mc
    cxx = (J0 * J0).sum(-1)
    cxy = (J0 * J1).sum(-1)
    cyy = (J1 * J1).sum(-1)
    det_orig = cxx * cyy - cxy * cxy
    cxx = cxx + eps2d
    cyy = cyy + eps2d
    det = cxx * cyy - cxy * cxy
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)

    if antialiased:
        comp = torch.sqrt(torch.clamp(det_orig / det, min=0.0))
        o = o * comp

    with torch.no_grad():
        det_d = det.detach()
        o_d = o.detach()
        ok = (det_d > 0) & (o_d >= ALPHA_MIN)
        s_max = torch.log(torch.clamp(o_d, min=ALPHA_MIN) * 255.0)
        ex = torch.sqrt(2.0 * s_max * torch.clamp(cxx.detach(), min=0.0))
        ey = torch.sqrt(2.0 * s_max * torch.clamp(cyy.detach(), min=0.0))
        mx = means2d[:, 0].detach()
        my = means2d[:, 1].detach()
        # The α >= 1/255 region must contain at least one pixel centre (u + 0.5, v + 0.5) of the image.
        u_lo = torch.ceil(mx - ex - 0.5 - SPAN_SLACK).clamp(min=0)
        u_hi = torch.floor(mx + ex - 0.5 + SPAN_SLACK).clamp(max=width - 1)
        v_lo = torch.ceil(my - ey - 0.5 - SPAN_SLACK).clamp(min=0)
        v_hi = torch.floor(my + ey - 0.5 + SPAN_SLACK).clamp(max=height - 1)
        ok &= (u_lo <= u_hi) & (v_lo <= v_hi)
        ok &= torch.isfinite(mx) & torch.isfinite(my)
        keep = torch.nonzero(ok).squeeze(1)
        # Front to back; stable so equal depths keep input order (gsplat sorts its keys stably too).
        keep = keep[torch.sort(z.detach()[keep], stable=True).indices]

    inv_det = 1.0 / det
    per_g = torch.stack([means2d[:, 0], means2d[:, 1], cyy * inv_det, -cxy * inv_det, cxx * inv_det, o, z], dim=1)
    per_g = per_g.index_select(0, keep)
    return Projection(
        ids=idx[keep],
        means2d=per_g[:, 0:2],
        conics=per_g[:, 2:5],
        opac=per_g[:, 5],
        depths=per_g[:, 6],
        cov_xx=cxx.detach()[keep],
        cov_yy=cyy.detach()[keep],
        s_max=s_max[keep],
    )


@dataclass
class Pairs:
    """Gaussian-pixel pairs in generation order: grouped by local Gaussian (front to back), row-major within
    a Gaussian. Each pair lies in one "span row" (one Gaussian, one pixel row, a run of pixels).

    row_g [R] int64 local Gaussian of each span row; row_v [R], row_u0 [R] int64 pixel row and first column;
    pair_row [P] int32 span row of each pair; pair_j [P] int32 offset along the span; pair_pixel [P] int32
    v*W + u; gauss_count [M] int64 pairs per Gaussian; row_len [R] int64 pairs per span row.
    """

    row_g: torch.Tensor
    row_v: torch.Tensor
    row_u0: torch.Tensor
    pair_row: torch.Tensor
    pair_j: torch.Tensor
    pair_pixel: torch.Tensor
    gauss_count: torch.Tensor
    row_len: torch.Tensor


def _expand_rows(counts: torch.Tensor) -> torch.Tensor:
    """counts [R] int32 -> [sum(counts)] int32 with row r repeated counts[r] times (= repeat_interleave of
    arange(R)); a marker scatter plus a cumsum, which is faster than repeat_interleave for many short
    runs. Empty rows share their start with the next row, so markers are added, not set."""
    R = counts.shape[0]
    P = int(counts.sum())
    if P == 0:
        return torch.zeros(0, dtype=torch.int32, device=counts.device)
    starts = (torch.cumsum(counts, 0, dtype=torch.int64) - counts)[1:]
    marks = torch.zeros(P + 1, dtype=torch.int32, device=counts.device)
    marks.index_add_(0, starts, torch.ones(R - 1, dtype=torch.int32, device=counts.device))
    # Rows before the first non-empty one are skipped by starting the count at the first non-empty row.
    first = int(torch.nonzero(counts > 0)[0, 0])
    marks[0] = first
    return torch.cumsum(marks[:P], 0, dtype=torch.int32)


@torch.no_grad()
def generate_pairs(proj: Projection, width: int, height: int) -> Pairs:
    device = proj.means2d.device
    mx = proj.means2d[:, 0].detach()
    my = proj.means2d[:, 1].detach()
    a, b, c = proj.conics.detach().unbind(-1)
    s = proj.s_max
    ey = torch.sqrt(2.0 * s * proj.cov_yy)
    v_lo = torch.ceil(my - ey - 0.5 - SPAN_SLACK).clamp(min=0)
    v_hi = torch.floor(my + ey - 0.5 + SPAN_SLACK).clamp(max=height - 1)
    n_rows = (v_hi - v_lo + 1).clamp(min=0).long()
    M = mx.shape[0]
    row_g = torch.repeat_interleave(torch.arange(M, device=device), n_rows)
    row_start = torch.cumsum(n_rows, 0) - n_rows
    row_v = (v_lo.long() - row_start).index_select(0, row_g) + torch.arange(row_g.shape[0], device=device)

    # Span of the ellipse ½a dx² + b dy dx + ½c dy² <= s in this row: dx = (-b dy ± sqrt(disc)) / a with
    # disc = 2 a s - (ac - b²) dy².
    per_g = torch.stack([mx, my, a, b, c, s], dim=1).index_select(0, row_g)
    mxg, myg, ag, bg, cg, sg = per_g.unbind(-1)
    dy = row_v.to(mx.dtype) + 0.5 - myg
    disc = torch.clamp(2.0 * ag * sg - (ag * cg - bg * bg) * dy * dy, min=0.0)
    half = torch.sqrt(disc) / ag
    centre = mxg - bg * dy / ag
    u0 = torch.ceil(centre - half - 0.5 - SPAN_SLACK).clamp(min=0)
    u1 = torch.floor(centre + half - 0.5 + SPAN_SLACK).clamp(max=width - 1)
    n_pix = (u1 - u0 + 1).clamp(min=0).to(torch.int32)
    row_u0 = u0.long()

    total = int(n_pix.sum(dtype=torch.int64))
    if total >= 2**31:
        raise ValueError(f"{total} Gaussian-pixel pairs exceed int32 indexing; render at a lower resolution")
    # int32 at pair level: half the memory traffic of int64 in the gathers that follow.
    pair_row = _expand_rows(n_pix)
    P = pair_row.shape[0]
    pair_start = (torch.cumsum(n_pix, 0, dtype=torch.int64) - n_pix).to(torch.int32)
    # For the k-th pair: j = k - start(row) and pixel = v*W + u0 + j (1-D gathers: contiguous, streaming).
    k = torch.arange(P, device=device, dtype=torch.int32)
    pair_pixel = ((row_v * width + row_u0).to(torch.int32) - pair_start).index_select(0, pair_row).add_(k)
    pair_j = k.sub_(pair_start.index_select(0, pair_row))
    gauss_count = torch.zeros(M, dtype=torch.int64, device=device).index_add_(0, row_g, n_pix.long())
    return Pairs(row_g, row_v, row_u0, pair_row, pair_j, pair_pixel, gauss_count, n_pix.long())


def row_coefficients(proj: Projection, pairs: Pairs) -> torch.Tensor:
    """[R, 3] coefficients (c0, c1, c2) of log α along each span row: at the pair j pixels into the row,
    log α = c0 + c1 j + c2 j² (= log o - σ). Differentiable w.r.t. the projection."""
    g = torch.cat([proj.means2d, proj.conics, proj.opac[:, None]], dim=1).index_select(0, pairs.row_g)  # [R, 6]
    mx, my, a, b, c, o = g.unbind(-1)
    dtype = mx.dtype
    dy = pairs.row_v.to(dtype) + 0.5 - my
    d0 = pairs.row_u0.to(dtype) + 0.5 - mx
    # σ(d0 + j) = ½a(d0 + j)² + b(d0 + j)dy + ½c dy²
    s0 = 0.5 * (a * d0 * d0 + c * dy * dy) + b * d0 * dy
    s1 = a * d0 + b * dy
    s2 = 0.5 * a
    return torch.stack([torch.log(o) - s0, -s1, -s2], dim=1)


@dataclass
class PairLayout:
    """Index structure of one render's pairs (none of it differentiable).

    pair_row [P] int32, pair_j [P] int32, row_len [R] int64 (generation order, see ``Pairs``);
    perm [P] int64 (pixel-major position -> generation position); pix [P] int32 pixel of each pixel-major pair
    (sorted); crow [n_pix + 1] int32 CSR row pointers over pixels; col [P] int32 local Gaussian and col_orig [P]
    int32 original Gaussian index of each pixel-major pair; crow_t [M + 1] int32, col_t [P] int32: the
    transposed (Gaussian-major) CSR = generation order; ids [M] int64 original index of each local Gaussian;
    n_pix, n_orig: matrix sizes.
    """

    pair_row: torch.Tensor
    pair_j: torch.Tensor
    row_len: torch.Tensor
    perm: torch.Tensor
    pix: torch.Tensor
    crow: torch.Tensor
    col: torch.Tensor
    col_orig: torch.Tensor
    crow_t: torch.Tensor
    col_t: torch.Tensor
    ids: torch.Tensor
    n_pix: int
    n_orig: int


class _BlendPairs(torch.autograd.Function):
    """All pair-level work in one autograd node: per-row log-α coefficients and per-Gaussian values in,
    blended images and the pair weights out. The backward is analytic (as in gsplat), so autograd keeps no
    pair-sized temporaries besides what is saved here.

    Forward (pairs in generation order g, pixel-major order p = perm applied):
      α_g = exp(min(c0 + c1 j + c2 j², log 0.999)), 0 where below log(1/255)   (the gsplat skip; σ >= 0 always
      holds here since the conic is positive definite, so gsplat's σ < 0 guard never fires)
      α_p = α_g[perm];  T_k = Π_{i<k, same pixel} (1 - α_i) via a float64 running sum of log(1 - α)
      alive_k = T_k (1 - α_k) > 1e-4 (exclusive stop, final since T only decreases);  w_k = α_k T_k alive_k
      out = W F with W the (pixel, Gaussian) CSR of w.
    Backward, with g_k = dL/dw_k = <dL/dout[pixel_k], F[col_k]> (sampled_addmm):
      dL/dα_k = alive_k (g_k T_k - S_k / (1 - α_k)),  S_k = Σ_{j > k, same pixel} g_j w_j
      (the stop mask is piecewise constant and treated as such, like gsplat), then through exp and the
      polynomial to the per-row coefficients by segment sums over each row's pairs.

    Inputs: layout (PairLayout), coef [R, 3], aux [M, A] per local Gaussian (ones, depth), then channel blocks
    [N, C_i] per original Gaussian (blended through the original ids, so no per-render gather of big feature
    tables). Outputs: aux image [n_pix, A], one [n_pix, C_i] image per block, w [P] (pixel-major; not
    differentiable).
    """

    @staticmethod
    def forward(ctx, layout, coef, aux, *blocks):
        L = layout
        dtype = coef.dtype
        c = coef.T.contiguous().index_select(1, L.pair_row)  # [3, P]: rows stay contiguous for what follows
        j = L.pair_j.to(dtype)
        log_a = c[2].mul_(j).add_(c[1]).mul_(j).add_(c[0])
        del c, j
        skip = log_a < _LOG_ALPHA_MIN
        # α = 0.999 where clamped: no gradient through α there (as in gsplat). Only needed for a backward.
        clamped = log_a > _LOG_ALPHA_MAX if ctx.needs_input_grad[1] else None
        alpha_g = log_a.clamp_(max=_LOG_ALPHA_MAX).exp_().masked_fill_(skip, 0.0)
        del skip, log_a
        alpha = alpha_g.index_select(0, L.perm)
        del alpha_g
        log1m = torch.log1p(-alpha)
        cs = torch.cumsum(log1m, 0, dtype=torch.float64)
        before = _before_segments(cs, L.crow, L.n_pix)  # [n_pix] running sum before each pixel's first pair
        # log T after the pair: the running sum reaches ~-1e6 over the whole list, hence float64 until the
        # per-pixel difference, which is small.
        log_t = cs.sub_(before.index_select(0, L.pix)).to(dtype)
        del cs, before
        alive = log_t > LOG_T_MIN
        T_alive = log_t.sub_(log1m).exp_().masked_fill_(~alive, 0.0)  # T before the pair; 0 once done
        del log_t, log1m, alive
        w = alpha * T_alive
        outs = [_chunked_mm(_csr(L.crow, L.col, w, (L.n_pix, aux.shape[0])), aux, L.n_pix)]
        if blocks:
            W_orig = _csr(L.crow, L.col_orig, w, (L.n_pix, L.n_orig))
            outs += [_chunked_mm(W_orig, b, L.n_pix) for b in blocks]
        ctx.layout = L
        ctx.save_for_backward(aux, alpha, T_alive, w, clamped, *blocks)
        ctx.mark_non_differentiable(w)
        return (*outs, w)

    @staticmethod
    def backward(ctx, g_aux, *g_rest):
        L = ctx.layout
        aux, alpha, T_alive, w, clamped, *blocks = ctx.saved_tensors
        g_blocks_out = g_rest[:-1]  # the last gradient belongs to w, which is not differentiable
        dtype = alpha.dtype
        M = aux.shape[0]
        values = [aux] + list(blocks)
        g_outs = [g_aux] + list(g_blocks_out)
        g_outs = [torch.zeros((L.n_pix, v.shape[1]), dtype=dtype, device=w.device) if g is None else g.contiguous()
                  for v, g in zip(values, g_outs)]
        need_w = ctx.needs_input_grad[1]
        need_vals = ctx.needs_input_grad[2:]
        g_vals: list[torch.Tensor | None] = [None] * len(values)
        if any(need_vals):
            w_t = torch.empty_like(w).scatter_(0, L.perm, w)  # transposed (Gaussian-major) = generation order
            W_t = _csr(L.crow_t, L.col_t, w_t, (M, L.n_pix))
            for i, (v, g) in enumerate(zip(values, g_outs)):
                if not need_vals[i]:
                    continue
                g_local = _chunked_mm(W_t, g, M)  # [M, C] per local Gaussian
                if i == 0:
                    g_vals[i] = g_local
                else:
                    g_vals[i] = torch.zeros_like(v).index_copy_(0, L.ids, g_local)
        g_coef = None
        if need_w:
            # g_k = dL/dw_k: (g_out Fᵀ) sampled at W's sparsity pattern, summed over all images.
            g_w = torch.zeros_like(w)
            if w.shape[0]:
                for v, g, col, n_cols in zip(values, g_outs, [L.col] + [L.col_orig] * len(blocks),
                                             [M] + [L.n_orig] * len(blocks)):
                    g_w += _sampled_dot(g, v, L, col, n_cols)
            gw = g_w * w
            csg = torch.cumsum(gw, 0, dtype=torch.float64)
            total = _segment_totals(csg, L.crow, L.n_pix)  # [n_pix] running sum at each pixel's last pair
            behind = total.index_select(0, L.pix).sub_(csg).to(dtype)  # S_k
            del csg, total, gw
            g_alpha = g_w.mul_(T_alive).sub_(behind.div_(1.0 - alpha).masked_fill_(T_alive == 0, 0.0))
            del behind
            # dα/dlog α = α (skipped pairs have α = 0), except where α was clamped to 0.999.
            g_log_a = torch.empty_like(g_alpha).scatter_(0, L.perm, g_alpha.mul_(alpha))
            g_log_a.masked_fill_(clamped, 0.0)
            j = L.pair_j.to(dtype)
            g_pairs = torch.stack([g_log_a, g_log_a * j, g_log_a * j * j], dim=1)  # [P, 3]
            if L.row_len.shape[0] == 0:
                g_coef = torch.zeros((0, 3), dtype=dtype, device=w.device)
            elif g_pairs.shape[0] == 0:
                g_coef = torch.zeros((L.row_len.shape[0], 3), dtype=dtype, device=w.device)
            else:
                g_coef = torch.segment_reduce(g_pairs, "sum", lengths=L.row_len, axis=0)
        return (None, g_coef, *g_vals)


def _sampled_dot(g: torch.Tensor, v: torch.Tensor, L: PairLayout, col: torch.Tensor, n_cols: int) -> torch.Tensor:
    """[P] with entry k = <g[pix_k], v[col_k]>: g [n_pix, C] image gradient, v [n_cols, C] per-Gaussian values.
    A few channels: two gathers (pix is sorted, so the first streams); many: sampled_addmm, which never
    materialises the [P, C] gathers."""
    C = v.shape[1]
    if C == 0:
        return torch.zeros(L.pix.shape[0], dtype=g.dtype, device=g.device)
    if C <= 4:
        return (g.index_select(0, L.pix) * v.index_select(0, col)).sum(1)
    pattern = _csr(L.crow, col, torch.zeros(L.pix.shape[0], dtype=g.dtype, device=g.device), (L.n_pix, n_cols))

    def chunk(i: int) -> torch.Tensor:
        return torch.sparse.sampled_addmm(
            pattern, g[:, i:i + CHANNEL_CHUNK].contiguous(), v[:, i:i + CHANNEL_CHUNK].T.contiguous()
        ).values()

    out = chunk(0)
    for i in range(CHANNEL_CHUNK, C, CHANNEL_CHUNK):
        out = out + chunk(i)
    return out


def _before_segments(cs: torch.Tensor, crow: torch.Tensor, n_pix: int) -> torch.Tensor:
    """cs [P] inclusive running sum, crow [n_pix + 1] -> [n_pix] running sum before each pixel's first entry."""
    if cs.shape[0] == 0:
        return cs.new_zeros(n_pix)
    first = crow[:-1].long()
    return cs.index_select(0, (first - 1).clamp(min=0)).masked_fill_(first == 0, 0.0)


def _segment_totals(cs: torch.Tensor, crow: torch.Tensor, n_pix: int) -> torch.Tensor:
    """cs [P] inclusive running sum, crow [n_pix + 1] -> [n_pix] running sum at each pixel's last entry
    (pixels without entries get the value before them, never used)."""
    if cs.shape[0] == 0:
        return cs.new_zeros(n_pix)
    last = crow[1:].long() - 1
    return cs.index_select(0, last.clamp(min=0)).masked_fill_(last < 0, 0.0)


def _chunked_mm(W, F: torch.Tensor, n_rows: int) -> torch.Tensor:
    """W [n_rows, K] sparse CSR @ F [K, C] dense, CHANNEL_CHUNK columns at a time (bounds temporaries)."""
    if F.shape[1] == 0 or F.shape[0] == 0:
        return F.new_zeros((n_rows, F.shape[1]))
    if F.shape[1] <= CHANNEL_CHUNK:
        return W @ F.contiguous()
    return torch.cat([W @ F[:, i:i + CHANNEL_CHUNK].contiguous() for i in range(0, F.shape[1], CHANNEL_CHUNK)], 1)


def _csr(crow, col, values, size):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta" and invariant-check notices
        return torch.sparse_csr_tensor(crow, col, values, size=size, check_invariants=False)


def render_torch(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    viewmat: torch.Tensor,  # [4, 4]
    blocks: list[torch.Tensor],  # per-Gaussian values to blend, each [N, C_i] in the dtype of means
    *,
    fx: float, fy: float, cx: float, cy: float, width: int, height: int,
    depth: bool, near_plane: float, far_plane: float, eps2d: float, antialiased: bool,
) -> TorchRender:
    device = means.device
    n_pix = width * height
    if n_pix >= 2**31:
        raise ValueError(f"image of {width}x{height} pixels is too large for int32 pixel ids")
    proj = project_gaussians(
        means, quats, scales, opacities, viewmat, fx, fy, cx, cy, width, height,
        near_plane, far_plane, eps2d, antialiased,
    )
    pairs = generate_pairs(proj, width, height)
    coef = row_coefficients(proj, pairs)  # [R, 3]

    with torch.no_grad():
        # Pairs are generated front to back, so a stable sort by pixel gives pixel-major, front-to-back order.
        pix_sorted, perm = torch.sort(pairs.pair_pixel, stable=True)
        col = pairs.row_g.to(torch.int32).index_select(0, pairs.pair_row).index_select(0, perm)
        col_orig = proj.ids.to(torch.int32).index_select(0, col) if blocks else col
        counts = torch.bincount(pix_sorted, minlength=n_pix)
        crow = torch.zeros(n_pix + 1, dtype=torch.int32, device=device)
        torch.cumsum(counts, 0, out=crow[1:])
        crow_t = torch.zeros(proj.ids.shape[0] + 1, dtype=torch.int32, device=device)
        torch.cumsum(pairs.gauss_count, 0, out=crow_t[1:])
    layout = PairLayout(
        pair_row=pairs.pair_row, pair_j=pairs.pair_j, row_len=pairs.row_len, perm=perm, pix=pix_sorted,
        crow=crow, col=col, col_orig=col_orig, crow_t=crow_t, col_t=pairs.pair_pixel, ids=proj.ids,
        n_pix=n_pix, n_orig=means.shape[0],
    )
    aux = torch.ones_like(proj.depths)[:, None]
    if depth:
        aux = torch.cat([aux, proj.depths[:, None]], dim=1)
    aux_img, *images, weight = _BlendPairs.apply(layout, coef, aux, *blocks)
    return TorchRender(
        images=images,
        alpha=aux_img[:, 0],
        depth_sum=aux_img[:, 1] if depth else None,
        gauss_ids=proj.ids,
        pair_pixel=pix_sorted,
        pair_gauss=col,
        pair_weight=weight,
    )
