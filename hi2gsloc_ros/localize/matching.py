"""Feature matching for both localization stages (METHOD.md §4, §5).

- ``cosine_topk``: keypoint descriptors against landmark features (sparse stage), chunked so the similarity
  matrix never exceeds ``chunk_size × M`` floats.
- ``pmm_matches`` / ``mnn_matches``: probabilistic mutual matching P = softmax_rows(M/τ) ⊙ softmax_cols(M/τ)
  followed by mutual nearest neighbours on P (Hi²-GSLoc), and plain mutual nearest neighbours on M (ablation).
  Both accept batched similarity matrices [..., N, M] (the fine stage matches many windows at once).
- ``coarse_to_fine_matches``: coarse PMM between two 1/s feature maps, then for each coarse match PMM between the
  s×s fine window of the query cell and the reference cell's window grown by a margin, then sub-pixel
  refinement of the query-side position (Gauss-Newton feature alignment by default).

All inputs are torch tensors; descriptors are re-normalised here (cheap, and callers may pass float16 maps).
Pixel coordinates follow the project convention: the centre of pixel (x, y) is (x + 0.5, y + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

MATCHERS = ("pmm", "mnn")
SUBPIXEL_METHODS = ("gauss_newton", "quadratic", "softargmax", "none")
# Similarity written into masked-out (invalid) entries: below any cosine (>= -1), so it can never be anyone's
# nearest neighbour, and after /τ (0.1) its softmax weight is exp(-20) of a cosine-0 entry's; finite (-inf would
# turn a fully masked row's softmax into NaN) and close enough to the cosines that PMM's one-exp logsumexp applies.
_MASKED_SIM = -2.0
# pmm_log_probabilities takes both logsumexps from one exp(s − max) while the spread of s = sim/τ is within this:
# exp(−80) ≈ 1.8e-35 is still a normal float32 (> 1.2e-38), so no entry underflows and both sums are exact.
_ONE_EXP_RANGE = 80.0


def l2_normalize(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """x / max(‖x‖, 1e-12) along ``dim`` (F.normalize's definition), as float32, in the layout x has. Along the
    dim that is contiguous in memory (rows [N, D]; the rasterizer's channel-last maps seen as [D, H, W])
    F.normalize is fastest; across it (a strided reduction, a channel-first [D, H, W] map) the sum of squares and
    one rsqrt is 3× faster on the CPU than a norm and a division (64×240×320: 4.8 ms instead of 13.7 ms;
    F.normalize 17.6 ms)."""
    x = x.float()
    if x.stride(dim) == 1:
        return torch.nn.functional.normalize(x, dim=dim, eps=1e-12)
    return x * torch.rsqrt((x * x).sum(dim=dim, keepdim=True).clamp_min(1e-24))


@dataclass
class Matches:
    """Index pairs. idx_a [P] int64 into the first set, idx_b [P] int64 into the second, score [P] float32
    (cosine similarity, or the PMM probability for ``pmm_matches``). ``batch`` [P] int64 for batched inputs."""

    idx_a: torch.Tensor
    idx_b: torch.Tensor
    score: torch.Tensor
    batch: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.idx_a.numel())


def cosine_topk(
    query: torch.Tensor,
    ref: torch.Tensor,
    k: int = 1,
    min_similarity: float | None = None,
    ratio: float | None = None,
    chunk_size: int = 1024,
) -> Matches:
    """For each query descriptor, its k most similar reference descriptors.

    query: [N, D], ref: [M, D] (any float dtype; normalised here). k: candidates per query (each becomes its own
    correspondence; RANSAC picks). min_similarity: drop pairs with cosine below it. ratio: Lowe's test on the
    descriptor *distance* d = sqrt(2 - 2·cos) of the best vs second best reference (kept if d1 < ratio·d2);
    when set, it decides for all k candidates of that query. chunk_size: queries per block, bounding memory to
    chunk_size × M floats (1024 × 16384 × 4 B = 64 MiB).
    Returns Matches with idx_a = query index, idx_b = ref index, score = cosine, ordered by query then rank.
    """
    if query.ndim != 2 or ref.ndim != 2 or query.shape[1] != ref.shape[1]:
        raise ValueError(
            f"expected query [N, D] and ref [M, D] with equal D, got {tuple(query.shape)} and {tuple(ref.shape)}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    dev = query.device
    n, m = query.shape[0], ref.shape[0]
    if n == 0 or m == 0:
        e = torch.zeros(0, dtype=torch.long, device=dev)
        return Matches(e, e.clone(), torch.zeros(0, device=dev))
    k_eff = min(k, m)
    k_search = min(max(k_eff, 2 if ratio is not None else 1), m)
    refn = l2_normalize(ref.to(dev))
    qa, rb, sc = [], [], []
    for s in range(0, n, chunk_size):
        q = l2_normalize(query[s : s + chunk_size])
        sim = q @ refn.T  # [chunk, M]
        vals, idx = sim.topk(k_search, dim=1)
        keep = torch.ones_like(vals[:, :k_eff], dtype=torch.bool)
        if ratio is not None and k_search >= 2:
            d = torch.sqrt((2.0 - 2.0 * vals[:, :2]).clamp_min(0.0))
            keep &= (d[:, :1] < ratio * d[:, 1:2])
        vals, idx = vals[:, :k_eff], idx[:, :k_eff]
        if min_similarity is not None:
            keep &= vals >= min_similarity
        rows = torch.arange(s, s + q.shape[0], device=dev)[:, None].expand_as(idx)
        qa.append(rows[keep])
        rb.append(idx[keep])
        sc.append(vals[keep])
    return Matches(torch.cat(qa), torch.cat(rb), torch.cat(sc))


def _mutual_argmax(score: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """score [B, N, M] -> (b, i, j) [P] of entries that are the maximum of both their row and their column.

    The row maxima by max(dim=2) and the column maxima's values by amax(dim=1): CPU torch's max/argmax with
    indices over a non-last dim walks the tensor strided (a [4800, 4700] coarse matrix: 118 ms for max(dim=1),
    11 ms for amax(dim=1)). An entry is mutual when it equals its column's maximum; of rows that tie exactly for
    a column's maximum (measure zero for real similarities) each counts."""
    best = score.max(dim=2)  # values, indices [B, N]
    col_max = score.amax(dim=1)  # [B, M]
    mutual = best.values == torch.gather(col_max, 1, best.indices)
    b, ii = torch.nonzero(mutual, as_tuple=True)
    return b, ii, best.indices[b, ii]


def _as_batched(sim: torch.Tensor) -> tuple[torch.Tensor, bool]:
    if sim.ndim == 2:
        return sim[None], False
    if sim.ndim == 3:
        return sim, True
    raise ValueError(f"similarity must be [N, M] or [B, N, M], got shape {tuple(sim.shape)}")


def pmm_log_probabilities(sim: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """log P for P = softmax_rows(sim/τ) ⊙ softmax_cols(sim/τ); sim [..., N, M] -> [..., N, M].

    Computed in the log domain (2·sim/τ − logsumexp_rows − logsumexp_cols): no underflow for small τ, and
    argmax/mutual tests are the same on log P as on P.
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    s = sim.float() / temperature
    hi = s.amax(dim=(-2, -1), keepdim=True)
    if bool((hi - s.amin(dim=(-2, -1), keepdim=True) <= _ONE_EXP_RANGE).all()):
        # one exp for both sums (see _ONE_EXP_RANGE): 20 instead of 91 ms on a [4800, 4700] coarse matrix
        e = torch.exp(s - hi)
        lse_r = e.sum(dim=-1, keepdim=True).log_().add_(hi)
        lse_c = e.sum(dim=-2, keepdim=True).log_().add_(hi)
        del e
    else:
        lse_r = torch.logsumexp(s, dim=-1, keepdim=True)
        lse_c = torch.logsumexp(s, dim=-2, keepdim=True)
    return s.mul_(2.0).sub_(lse_r).sub_(lse_c)  # in place: s is this function's own temporary


def pmm_matches(sim: torch.Tensor, temperature: float = 0.1, min_prob: float = 0.0) -> Matches:
    """Probabilistic mutual matching on sim [N, M] or [B, N, M] (cosine similarities).

    Keeps (i, j) when j = argmax_j P[i, :] and i = argmax_i P[:, j], and P[i, j] >= min_prob. score = P[i, j].
    A smaller τ sharpens both softmaxes (P of a clear match -> 1, of an ambiguous one -> 0.5·0.5 or less), so
    min_prob rejects ambiguous pairs that plain MNN would keep.
    """
    s, batched = _as_batched(sim)
    logp = pmm_log_probabilities(s, temperature)
    b, i, j = _mutual_argmax(logp)
    p = logp[b, i, j].exp()
    keep = p >= min_prob
    b, i, j, p = b[keep], i[keep], j[keep], p[keep]
    return Matches(i, j, p, b if batched else None)


def mnn_matches(sim: torch.Tensor, min_similarity: float | None = None) -> Matches:
    """Plain mutual nearest neighbours on sim [N, M] or [B, N, M] (the ablation of PMM). score = cosine."""
    s, batched = _as_batched(sim)
    b, i, j = _mutual_argmax(s)
    v = s[b, i, j].float()
    if min_similarity is not None:
        keep = v >= min_similarity
        b, i, j, v = b[keep], i[keep], j[keep], v[keep]
    return Matches(i, j, v, b if batched else None)


def mutual_matches(sim: torch.Tensor, method: str = "pmm", temperature: float = 0.1, threshold: float = 0.0) -> Matches:
    """Dispatch: method "pmm" (threshold = min probability) or "mnn" (threshold = min cosine)."""
    if method == "pmm":
        return pmm_matches(sim, temperature, threshold)
    if method == "mnn":
        return mnn_matches(sim, threshold if threshold > 0 else None)
    raise ValueError(f"unknown matcher {method!r}; expected one of {MATCHERS}")


@dataclass
class DenseMatches:
    """Fine correspondences between a query and a reference (rendered) feature map, fine-grid pixels.

    query_uv [P, 2] float32: sub-pixel query positions (x, y), pixel centres at +0.5.
    ref_uv [P, 2] float32: reference pixel centres (x + 0.5, y + 0.5).
    ref_pix [P, 2] int64: the reference integer pixel (x, y), for depth look-up without interpolation.
    score [P] float32: the fine-window match score (PMM probability, or cosine for MNN).
    num_coarse: number of coarse matches the fine stage started from.
    """

    query_uv: torch.Tensor
    ref_uv: torch.Tensor
    ref_pix: torch.Tensor
    score: torch.Tensor
    num_coarse: int = 0

    def __len__(self) -> int:
        return int(self.query_uv.shape[0])


# The 5 samples of one Gauss-Newton step of _refine_subpixel (offsets in px): the point and its ±0.5 px neighbours.
_GN_STENCIL = ((0.0, 0.0), (0.5, 0.0), (-0.5, 0.0), (0.0, 0.5), (0.0, -0.5))


def _hat_weights(u: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    """Linear-interpolation weights [P, 3] of the pixels base, base + 1, base + 2 for a sample at u [P]
    (0 <= u - base < 2)."""
    k = torch.arange(3, dtype=u.dtype, device=u.device)
    return (1.0 - (u[:, None] - base[:, None] - k[None]).abs()).clamp_min(0.0)


def _bilinear_stencil(fine_rows: torch.Tensor, h: int, w: int, x: torch.Tensor, y: torch.Tensor,
                      offsets: tuple[tuple[float, float], ...] = ((0.0, 0.0),)) -> torch.Tensor:
    """A fine map as rows fine_rows [H·W, D] (pixel (x, y) is row y·W + x) sampled at the continuous pixel
    coordinates (x + dx, y + dy) for each (dx, dy) in ``offsets`` (|dx|, |dy| <= 0.5), x, y [P] with centres at
    +0.5 -> [S, P, D], S = len(offsets). The convention of grid_sample(align_corners=False, padding_mode="border"):
    each sample position − 0.5 is clamped to [0, W − 1], then bilinear. All samples of a point lie in one 3×3
    pixel block, so the block is gathered once (9 row gathers instead of 4 per sample: 3× faster than separate
    bilinear samples for the 5-point stencil) and each sample is a weighted sum of its 9 rows (one bmm)."""
    ix, iy = x.float() - 0.5, y.float() - 0.5
    bx = (ix - 0.5).clamp(0.0, w - 1.0).floor()  # the block's first column/row: floor of the lowest sample
    by = (iy - 0.5).clamp(0.0, h - 1.0).floor()
    k = torch.arange(3, device=x.device)
    cols = (bx.long()[:, None] + k[None]).clamp(max=w - 1)  # [P, 3]; a clamped column only ever has weight 0
    rws = (by.long()[:, None] + k[None]).clamp(max=h - 1)
    block = fine_rows[(rws[:, :, None] * w + cols[:, None, :]).reshape(-1)].reshape(x.numel(), 9, -1)  # [P, 9, D]
    weights = torch.stack([
        (_hat_weights((iy + dy).clamp(0.0, h - 1.0), by)[:, :, None]
         * _hat_weights((ix + dx).clamp(0.0, w - 1.0), bx)[:, None, :]).reshape(-1, 9)
        for dx, dy in offsets], dim=1)  # [P, S, 9]
    return torch.bmm(weights, block).transpose(0, 1)  # [S, P, D]


def _refine_subpixel(
    query_fine: torch.Tensor, xq: torch.Tensor, yq: torch.Tensor, ref_feat: torch.Tensor, method: str,
    temperature: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sub-pixel offsets (dx, dy) [P] of the query position (xq + 0.5, yq + 0.5) where ref_feat [P, D] fits best.

    - "gauss_newton" (default): minimise ||f_q(x + δ) − f_ref||² over δ, f_q bilinearly interpolated, Jacobian by
      central differences (±0.5 px), 3 Gauss-Newton steps, |δ| <= 1 px per axis. This aligns the feature vectors
      themselves (Lucas-Kanade style), so an exact match stays exactly at δ = 0 and a fractional shift of a smooth
      map is recovered to ~0.02 px (test_matching). Preferred because it is unbiased where the similarity peak
      is asymmetric.
    - "quadratic": per axis, the vertex of the parabola through the cosine similarities at offsets -1, 0, +1,
      clamped to ±0.5 px. Cheap, but biased by up to ~0.2 px when the similarity peak is not symmetric.
    - "softargmax": the softmax(sim/τ)-weighted mean offset over the 3×3 patch; smooth but biased toward the
      centre.
    Offsets along an axis at the image border stay 0 for "quadratic" (no neighbour on one side).
    """
    d, h, w = query_fine.shape
    p = xq.numel()
    zero = torch.zeros(p, device=query_fine.device)
    if method == "none" or p == 0:
        return zero, zero.clone()
    if method == "gauss_newton":
        x0 = xq.float() + 0.5
        y0 = yq.float() + 0.5
        target = l2_normalize(ref_feat)
        rows = query_fine.reshape(d, -1).T.float().contiguous()  # [H·W, D]
        dx, dy = torch.zeros(p, device=query_fine.device), torch.zeros(p, device=query_fine.device)
        for _ in range(3):
            f = _bilinear_stencil(rows, h, w, x0 + dx, y0 + dy, _GN_STENCIL)  # the point and its ±0.5 px neighbours
            f0, jx, jy = f[0], f[1] - f[2], f[3] - f[4]  # [P, D] each
            r = target - f0
            # the 2×2 normal equations JᵀJ δ = Jᵀr per point, J = [jx, jy], solved in closed form (Cramer),
            # with 1e-6 on the diagonal for a flat window
            a11, a12, a22 = (jx * jx).sum(1) + 1e-6, (jx * jy).sum(1), (jy * jy).sum(1) + 1e-6
            b1, b2 = (jx * r).sum(1), (jy * r).sum(1)
            det = a11 * a22 - a12 * a12
            dx = (dx + (a22 * b1 - a12 * b2) / det).clamp(-1.0, 1.0)
            dy = (dy + (a11 * b2 - a12 * b1) / det).clamp(-1.0, 1.0)
        return dx, dy
    offs = torch.tensor([-1, 0, 1], device=query_fine.device)
    xs = (xq[:, None, None] + offs[None, None, :]).clamp(0, w - 1)  # [P, 1, 3]
    ys = (yq[:, None, None] + offs[None, :, None]).clamp(0, h - 1)  # [P, 3, 1]
    patch = query_fine[:, ys, xs]  # [D, P, 3, 3]
    patch = l2_normalize(patch, dim=0)
    sim = torch.einsum("dpij,pd->pij", patch, l2_normalize(ref_feat))  # [P, 3 (y), 3 (x)]
    if method == "softargmax":
        wgt = torch.softmax(sim.reshape(p, 9) / temperature, dim=1).reshape(p, 3, 3)
        dx = (wgt.sum(dim=1) * offs.float()).sum(dim=1)
        dy = (wgt.sum(dim=2) * offs.float()).sum(dim=1)
    elif method == "quadratic":

        def vertex(sm, s0, sp, inside):
            den = sm - 2.0 * s0 + sp
            ok = inside & (den < -1e-9)
            off = torch.where(ok, 0.5 * (sm - sp) / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(den))
            return off.clamp(-0.5, 0.5)

        dx = vertex(sim[:, 1, 0], sim[:, 1, 1], sim[:, 1, 2], (xq > 0) & (xq < w - 1))
        dy = vertex(sim[:, 0, 1], sim[:, 1, 1], sim[:, 2, 1], (yq > 0) & (yq < h - 1))
    else:
        raise ValueError(f"unknown sub-pixel method {method!r}; expected one of {SUBPIXEL_METHODS}")
    return dx, dy


def coarse_to_fine_matches(
    query_fine: torch.Tensor,
    ref_fine: torch.Tensor,
    query_coarse: torch.Tensor,
    ref_coarse: torch.Tensor,
    *,
    method: str = "pmm",
    temperature: float = 0.1,
    coarse_threshold: float = 0.0,
    fine_threshold: float = 0.0,
    ref_valid_coarse: torch.Tensor | None = None,
    ref_valid_fine: torch.Tensor | None = None,
    subpixel: str = "gauss_newton",
    max_matches: int | None = None,
    max_coarse: int | None = None,
    margin: int = 4,
    window_chunk: int = 128,
) -> DenseMatches:
    """Coarse-to-fine dense matching (METHOD.md §5).

    query_fine [D, Hq, Wq], ref_fine [D, Hr, Wr]: fine maps; query_coarse [D, hq, wq], ref_coarse [D, hr, wr]:
    the coarse maps, one cell per s×s fine window with s = Hq // hq (the same ratio on both sides; fine rows or
    columns beyond s·h are ignored). ref_valid_coarse [hr, wr] / ref_valid_fine [Hr, Wr] bool: reference cells /
    pixels allowed to match (rendered with enough opacity and a valid depth).
    method: "pmm" (thresholds are minimum probabilities) or "mnn" (thresholds are minimum cosines).
    subpixel: refinement of the query position ("gauss_newton", "quadratic", "softargmax", "none"; see
    _refine_subpixel).
    max_matches: keep at most this many fine matches, best score first (bounds the PnP cost).
    max_coarse: at most this many coarse matches go to the fine stage (its cost is linear in them): beyond it, the
    best-scored one in each b×b block of query cells, b the smallest side that leaves at most max_coarse, so the
    windows stay spread over the image. None = all.
    margin: the reference window is the matched cell grown by this many fine pixels per side (s + 2·margin
    square; 0 = STDLoc's plain s×s window). Must cover the residual misalignment after the coarse match (up
    to half a cell): default 4 = s / 2.
    window_chunk: coarse matches processed per block in the fine stage (memory: chunk × s² × (s + 2m)² floats;
    128 windows of 64 × 256 similarities stay in the CPU's cache through PMM: 260 ms instead of 340 ms for 512
    on a 320 px demo query, the same matches).
    """
    if method not in MATCHERS:
        raise ValueError(f"unknown matcher {method!r}; expected one of {MATCHERS}")
    if subpixel not in SUBPIXEL_METHODS:
        raise ValueError(f"unknown sub-pixel method {subpixel!r}; expected one of {SUBPIXEL_METHODS}")
    for name, t in (("query_fine", query_fine), ("ref_fine", ref_fine), ("query_coarse", query_coarse),
                    ("ref_coarse", ref_coarse)):
        if t.ndim != 3:
            raise ValueError(f"{name} must be [D, H, W], got shape {tuple(t.shape)}")
    d, hq, wq = query_coarse.shape
    _, hr, wr = ref_coarse.shape
    s = query_fine.shape[1] // hq
    if s < 1 or ref_fine.shape[1] // hr != s or query_fine.shape[2] // wq != s or ref_fine.shape[2] // wr != s:
        raise ValueError(
            "fine/coarse size ratio must be the same integer on both sides and axes: query "
            f"{tuple(query_fine.shape[1:])}/{(hq, wq)}, ref {tuple(ref_fine.shape[1:])}/{(hr, wr)}"
        )
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    dev = query_fine.device
    empty = DenseMatches(
        torch.zeros(0, 2, device=dev), torch.zeros(0, 2, device=dev), torch.zeros(0, 2, dtype=torch.long, device=dev),
        torch.zeros(0, device=dev), 0,
    )

    # Coarse: all query cells against the valid reference cells.
    qc = l2_normalize(query_coarse.reshape(d, -1).T)  # [hq·wq, D]
    rc_all = l2_normalize(ref_coarse.reshape(d, -1).T)  # [hr·wr, D]
    if ref_valid_coarse is not None:
        rc_ids = torch.nonzero(ref_valid_coarse.reshape(-1), as_tuple=True)[0]
    else:
        rc_ids = torch.arange(hr * wr, device=dev)
    if rc_ids.numel() == 0:
        return empty
    coarse = mutual_matches(qc @ rc_all[rc_ids].T, method, temperature, coarse_threshold)
    if len(coarse) == 0:
        return empty
    cq = coarse.idx_a
    cr = rc_ids[coarse.idx_b]
    if max_coarse is not None and len(cq) > max_coarse:
        keep = _best_per_block(cq, coarse.score, wq, hq, max_coarse)
        cq, cr = cq[keep], cr[keep]

    # Fine: PMM between the s×s query window of each coarse pair and the reference window of the matched cell
    # grown by `margin` px on every side. Why grown: fine maps from a 1/8 network (XFeat) are smooth inside a
    # cell, so when the true match of a query pixel lies outside an s×s reference window (the render is off by a
    # few px, which is what refinement must correct) the in-window argmax sticks to the window border and the
    # fine stage merely reproduces the coarse cell offset. With the margin the true match is inside the search
    # window; mutual NN discards border pixels that are nobody's true match.
    # as rows [H·W, D]: a window gather then reads whole feature vectors (contiguous) instead of D strided planes
    qn = l2_normalize(query_fine, dim=0).reshape(d, -1).T.contiguous()  # [Hq·Wq, D]
    rn = l2_normalize(ref_fine, dim=0).reshape(d, -1).T.contiguous()
    Wq_f, Hr_f, Wr_f = query_fine.shape[2], ref_fine.shape[1], ref_fine.shape[2]
    side = s + 2 * margin
    ar_s = torch.arange(s, device=dev)
    ar_w = torch.arange(side, device=dev) - margin
    q_ox, q_oy = ar_s.repeat(s), ar_s.repeat_interleave(s)  # window-local index i = dy·s + dx
    r_ox, r_oy = ar_w.repeat(side), ar_w.repeat_interleave(side)  # index j = (dy + m)·side + (dx + m)
    rvalid_flat = ref_valid_fine.reshape(-1) if ref_valid_fine is not None else None
    out_q, out_r, out_s = [], [], []
    for c0 in range(0, len(cq), window_chunk):
        bq, br = cq[c0 : c0 + window_chunk], cr[c0 : c0 + window_chunk]
        qx = (bq % wq)[:, None] * s + q_ox[None]  # [B, s²]
        qy = (bq // wq)[:, None] * s + q_oy[None]
        rx = (br % wr)[:, None] * s + r_ox[None]  # [B, side²]
        ry = (br // wr)[:, None] * s + r_oy[None]
        r_in = (rx >= 0) & (rx < Wr_f) & (ry >= 0) & (ry < Hr_f)
        r_idx = ry.clamp(0, Hr_f - 1) * Wr_f + rx.clamp(0, Wr_f - 1)
        if rvalid_flat is not None:
            r_in &= rvalid_flat[r_idx]
        fq = qn[qy * Wq_f + qx]  # [B, s², D]
        fr = rn[r_idx].transpose(1, 2)  # [B, D, side²]
        sim = (fq @ fr).masked_fill_(~r_in[:, None, :], _MASKED_SIM)  # [B, s², side²]
        fm = mutual_matches(sim, method, temperature, fine_threshold)
        if len(fm):
            assert fm.batch is not None  # sim is batched [B, s², side²], so the matches carry their batch index
            ok = r_in[fm.batch, fm.idx_b]
            fm = Matches(fm.idx_a[ok], fm.idx_b[ok], fm.score[ok], fm.batch[ok])
        if len(fm) == 0:
            continue
        out_q.append(torch.stack([qx[fm.batch, fm.idx_a], qy[fm.batch, fm.idx_a]], 1))
        out_r.append(torch.stack([rx[fm.batch, fm.idx_b], ry[fm.batch, fm.idx_b]], 1))
        out_s.append(fm.score.float())
    if not out_q:
        return DenseMatches(empty.query_uv, empty.ref_uv, empty.ref_pix, empty.score, len(cq))
    pq = torch.cat(out_q)
    pr = torch.cat(out_r)
    sc = torch.cat(out_s)
    if max_matches is not None and len(sc) > max_matches:
        top = sc.topk(max_matches).indices
        pq, pr, sc = pq[top], pr[top], sc[top]
    ref_feat = ref_fine[:, pr[:, 1], pr[:, 0]].T  # [P, D]
    dx, dy = _refine_subpixel(query_fine, pq[:, 0], pq[:, 1], ref_feat, subpixel, temperature)
    query_uv = torch.stack([pq[:, 0].float() + 0.5 + dx, pq[:, 1].float() + 0.5 + dy], 1)
    ref_uv = pr.float() + 0.5
    return DenseMatches(query_uv, ref_uv, pr, sc, len(cq))


def _best_per_block(cells: torch.Tensor, score: torch.Tensor, w: int, h: int, budget: int) -> torch.Tensor:
    """Indices into ``cells`` [N] (coarse query cells, row-major in a w×h grid; each at most once, the coarse matches
    are mutual) of the best-``score``d one in each b×b block of cells, b >= 2 the smallest side that leaves at most
    ``budget`` blocks (a budget below the number of cells in one block side still ends, at b = max(w, h))."""
    order = torch.argsort(score, descending=True)
    cx, cy = cells[order] % w, cells[order] // w
    b = 2
    while True:
        block = (cy // b) * ((w + b - 1) // b) + cx // b
        blocks, inverse = torch.unique(block, return_inverse=True)
        if len(blocks) <= budget or b >= max(w, h):
            break
        b += 1
    rank = torch.arange(len(order), device=cells.device)
    first = torch.full((len(blocks),), len(order), dtype=torch.long, device=cells.device)
    first.scatter_reduce_(0, inverse, rank, reduce="amin")  # the best (first in score order) of each block
    return order[first]


def pool_coarse(
    fine: torch.Tensor, factor: int = 8, valid: torch.Tensor | None = None, min_valid_fraction: float = 0.5
):
    """Coarse map by factor×factor average pooling of a fine map, renormalised per cell.

    fine [D, H, W] -> coarse [D, H//factor, W//factor]; with valid [H, W] bool, only valid pixels are averaged and
    the second return value is the coarse validity [H//f, W//f] (valid fraction >= min_valid_fraction), else None.
    Used for the rendered side (one render at the fine camera gives both levels) and, for consistency, the query.
    """
    d, h, w = fine.shape
    hc, wc = h // factor, w // factor
    f = fine[:, : hc * factor, : wc * factor].float()
    v = None if valid is None else valid[: hc * factor, : wc * factor].float()
    fv = f if v is None else f * v  # keeps f's layout
    if fv.stride(0) == 1:
        # channel-last storage (a render's [H, W, D] seen as [D, H, W]): sums over the window's rows and columns
        # of whole feature vectors (3 ms for 64×240×320; avg_pool2d takes 14-22 ms on this layout)
        num = fv.permute(1, 2, 0).reshape(hc, factor, wc, factor, d).sum(3).sum(1).permute(2, 0, 1) / factor ** 2
    else:
        num = torch.nn.functional.avg_pool2d(fv[None], factor)[0]
    if v is None:
        return l2_normalize(num, dim=0), None
    frac = torch.nn.functional.avg_pool2d(v[None, None], factor)[0, 0]
    return l2_normalize(num, dim=0), frac >= min_valid_fraction
