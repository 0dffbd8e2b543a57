"""Forward-only tile rasterizer compiled with numba (the ``"numba"`` backend of ``core.rasterizer``).

Same semantics as the pure-torch backend (``core.rasterizer_cpu``, gsplat 1.5.3, METHOD.md §9), without
autograd: for inference renders (the localizer's dense stage) and map building (visibility and blend weights).
Callers use ``core.rasterizer.render``, which validates the inputs; this module does no validation of its own.

Algorithm:

1. Projection and culling: ``rasterizer_cpu.project_gaussians`` under ``torch.no_grad`` (the very same code as
   the torch backend: z culling, EWA with the clamped Jacobian, eps2d, antialiased compensation, the opacity-aware
   α >= 1/255 region test against the image, one stable depth sort).
2. Tile binning (``_bin_tiles``, serial, O(M + pairs of Gaussian × tile)): each Gaussian's α >= 1/255 pixel box
   (``sqrt(2 ln(255·o)·cov)`` per axis, as the torch backend) is mapped to 16×16 tiles; count per tile, prefix
   sum, fill. The Gaussians are visited in depth order, so every tile's list is front to back without a sort.
3. Blending (``_blend_tiles``, ``prange`` over tiles): per tile, Gaussian-major front to back; for each pixel row
   of the Gaussian's box inside the tile, the exact pixel span of the ellipse ``σ <= ln(255·o)`` (widened by
   ``_SPAN_SLACK`` as in the torch backend), then per pixel the exact gsplat rules: ``σ < 0`` skipped,
   ``α = min(0.999, o·exp(-σ))``, ``α < 1/255`` skipped, exclusive early stop when ``T·(1 - α) <= 1e-4`` (the
   pixel is then done for every Gaussian behind), weight ``w = α·T``. Tiles are disjoint, so no two threads
   write the same pixel; a tile stops early once all its pixels are done.
4. Blend weights: the blending pass counts the blended pairs of every pixel; a prefix sum over pixels gives each
   pixel's slot, and a second pass (same loop, no channel accumulation) writes (pixel, gaussian, weight) there,
   which is directly pixel-major and front to back within a pixel (the ``BlendWeights`` order).

Precision: geometry and the per-pixel α / T / weight maths are float64 whatever the input dtype (the per-Gaussian
parameters come from the projection in the input dtype); colour / feature values are read as float32 and
accumulated per tile in float64, then stored in the input dtype. So float64 inputs agree with the float64 torch
backend to ~1e-7 relative (the float32 rounding of the values), and every kernel has exactly one compiled
specialisation (``cache=True``: compiled once per installation, loaded from ``__pycache__`` afterwards).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch
from numba import njit, prange

from .rasterizer_cpu import _SPAN_SLACK, ALPHA_MAX, ALPHA_MIN, T_MIN, project_gaussians

TILE = 16  # gsplat's tile size
# Tiles handed to a thread at a time: small enough to balance uneven tiles (sky vs. ground, a thread of ours
# descheduled by other work on a shared CPU), large enough that the scheduling overhead does not show.
_CHUNK_TILES = 4
# LLVM may fuse multiply-adds, use reciprocals and reassociate inside an expression (ulp-level changes in float64,
# far below the float32 tolerance of the outputs; measured 15 % faster). Not "nnan"/"ninf": comparisons and
# min() keep their IEEE meaning. error_model "numpy": a division by zero would give inf instead of raising (the
# conic's a is > 0 for every projected Gaussian); it drops the zero checks from the inner loop.
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@dataclass
class NumbaRender:
    """What ``render_numba_raw`` returns (numpy, pixel p = v*W + u).

    images: one [H*W, C_i] float32 array per value block; alpha [H*W] float64 (Σ w); depth [H*W] float64
    (Σ w z / max(Σ w, 1e-10)) or None; visible [N] bool or None; pixel [P] int64, gaussian [P] int64 (original
    index), weight [P] float32 or all three None (pixel-major, front to back)."""

    images: list
    alpha: np.ndarray
    depth: np.ndarray | None
    visible: np.ndarray | None
    pixel: np.ndarray | None
    gaussian: np.ndarray | None
    weight: np.ndarray | None


@njit(cache=True, nogil=True)
def _bin_tiles(geo, width, height):
    """geo [M, 10] float64, one row per depth-sorted Gaussian: (mx, my, conic a, b, c, opacity, camera z,
    s_max = ln(255·o), cov_xx, cov_yy) -> (rows [M, 2] int32 first/last pixel row of its α >= 1/255 box (empty
    as (1, 0)), tile_start [n_tiles + 1] int64, tile_list [K] int32 local Gaussians, front to back within each
    tile; tile t = ty * tiles_x + tx owns tile_list[tile_start[t]:tile_start[t + 1]])."""
    M = geo.shape[0]
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    n_tiles = tiles_x * tiles_y
    rows = np.empty((M, 2), dtype=np.int32)
    box = np.empty((M, 4), dtype=np.int32)  # tile x0, x1, y0, y1 (empty when x0 > x1)
    count = np.zeros(n_tiles + 1, dtype=np.int64)
    for g in range(M):
        mx = geo[g, 0]
        my = geo[g, 1]
        s = geo[g, 7]
        # The α >= 1/255 region's box, exactly as project_gaussians / generate_pairs compute it.
        ex = math.sqrt(2.0 * s * max(geo[g, 8], 0.0))
        ey = math.sqrt(2.0 * s * max(geo[g, 9], 0.0))
        u_lo = max(np.ceil(mx - ex - 0.5 - _SPAN_SLACK), 0.0)
        u_hi = min(np.floor(mx + ex - 0.5 + _SPAN_SLACK), width - 1.0)
        v_lo = max(np.ceil(my - ey - 0.5 - _SPAN_SLACK), 0.0)
        v_hi = min(np.floor(my + ey - 0.5 + _SPAN_SLACK), height - 1.0)
        if not (u_lo <= u_hi and v_lo <= v_hi):
            rows[g, 0] = 1
            rows[g, 1] = 0
            box[g, 0] = 1
            box[g, 1] = 0
            box[g, 2] = 1
            box[g, 3] = 0
            continue
        rows[g, 0] = np.int32(v_lo)
        rows[g, 1] = np.int32(v_hi)
        box[g, 0] = np.int32(u_lo) // TILE
        box[g, 1] = np.int32(u_hi) // TILE
        box[g, 2] = np.int32(v_lo) // TILE
        box[g, 3] = np.int32(v_hi) // TILE
        for ty in range(box[g, 2], box[g, 3] + 1):
            for tx in range(box[g, 0], box[g, 1] + 1):
                count[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        count[t + 1] += count[t]
    tile_list = np.empty(count[n_tiles], dtype=np.int32)
    cursor = count[:n_tiles].copy()
    for g in range(M):  # depth order: each tile's list comes out front to back
        for ty in range(box[g, 2], box[g, 3] + 1):
            for tx in range(box[g, 0], box[g, 1] + 1):
                t = ty * tiles_x + tx
                tile_list[cursor[t]] = g
                cursor[t] += 1
    return rows, count, tile_list


@njit(cache=True, parallel=True, nogil=True)
def _blend_tiles(geo, rows, tile_start, tile_list, ids, width, height, vals_a, vals_b, out_a, out_b,
                 alpha_out, depth_out, visible, pix_count, pix_start, w_pixel, w_gauss, w_weight, emit):
    """Blend every tile (``prange``; see ``_blend_tile``)."""
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    for t in prange(tiles_x * tiles_y):
        _blend_tile(t, geo, rows, tile_start, tile_list, ids, width, height, vals_a, vals_b, out_a, out_b,
                    alpha_out, depth_out, visible, pix_count, pix_start, w_pixel, w_gauss, w_weight, emit)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _blend_tile(t, geo, rows, tile_start, tile_list, ids, width, height, vals_a, vals_b, out_a, out_b,
                alpha_out, depth_out, visible, pix_count, pix_start, w_pixel, w_gauss, w_weight, emit):
    """Blend tile t (row-major over the 16×16 tile grid). geo/rows/tile_start/tile_list from ``_bin_tiles``;
    ids [M] int64 original index of each local Gaussian; vals_a [N, Ca], vals_b [N, Cb] float32 values by
    original index (Ca, Cb may be 0).

    emit False (the render pass): writes the tile's pixels of out_a [H*W, Ca], out_b [H*W, Cb] float32,
    alpha_out [H*W] (Σ w), depth_out [H*W] (Σ w z / max(Σ w, 1e-10); skipped when of size 0), pix_count [H*W]
    int64 (blended pairs per pixel; skipped when of size 0), and visible [M] uint8 = 1 for each Gaussian with a
    weight > 0 here (skipped when of size 0).
    emit True: writes the blended pairs of pixel p to w_pixel / w_gauss / w_weight [pix_start[p]:], front to
    back (pix_start [H*W] int64 from the render pass's pix_count); the other outputs are not touched."""
    tiles_x = (width + TILE - 1) // TILE
    x0 = (t % tiles_x) * TILE
    y0 = (t // tiles_x) * TILE
    x1 = min(x0 + TILE, width) - 1
    y1 = min(y0 + TILE, height) - 1
    tw = x1 - x0 + 1
    n_px = tw * (y1 - y0 + 1)
    Ca = vals_a.shape[1]
    Cb = vals_b.shape[1]
    want_vis = visible.shape[0] > 0
    T = np.ones(TILE * TILE)  # transmittance before the next Gaussian, per tile pixel k = ly * TILE + lx
    done = np.zeros(TILE * TILE, dtype=np.bool_)
    cnt = np.zeros(TILE * TILE, dtype=np.int64)
    nacc = 0 if emit else TILE * TILE
    acc_a = np.zeros((nacc, Ca))  # float64 accumulators, stored to the float32 outputs at the end
    acc_b = np.zeros((nacc, Cb))
    wsum = np.zeros(nacc)
    zsum = np.zeros(nacc)
    n_done = 0
    for e in range(tile_start[t], tile_start[t + 1]):
        if n_done == n_px:
            break  # every pixel of the tile has stopped: nothing behind can blend
        g = tile_list[e]
        mx = geo[g, 0]
        my = geo[g, 1]
        a = geo[g, 2]
        b = geo[g, 3]
        c = geo[g, 4]
        o = geo[g, 5]
        z = geo[g, 6]
        s = geo[g, 7]
        gid = ids[g]
        blended = False
        for v in range(max(rows[g, 0], y0), min(rows[g, 1], y1) + 1):
            dy = v + 0.5 - my
            # Span of ½a dx² + b dy dx + ½c dy² <= s in this row (generate_pairs' formula, same slack).
            disc = max(2.0 * a * s - (a * c - b * b) * dy * dy, 0.0)
            half = math.sqrt(disc) / a
            centre = mx - b * dy / a
            fu0 = max(np.ceil(centre - half - 0.5 - _SPAN_SLACK), float(x0))
            fu1 = min(np.floor(centre + half - 0.5 + _SPAN_SLACK), float(x1))
            if fu0 > fu1:
                continue
            krow = (v - y0) * TILE - x0
            for u in range(int(fu0), int(fu1) + 1):
                k = krow + u
                if done[k]:
                    continue
                dx = u + 0.5 - mx
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                if sigma < 0.0:
                    continue
                alpha = min(ALPHA_MAX, o * math.exp(-sigma))
                if alpha < ALPHA_MIN:
                    continue
                Tk = T[k]
                next_T = Tk * (1.0 - alpha)
                if next_T <= T_MIN:  # exclusive early stop: this pair and everything behind it are out
                    done[k] = True
                    n_done += 1
                    continue
                w = alpha * Tk
                T[k] = next_T
                if emit:
                    p = v * width + u
                    slot = pix_start[p] + cnt[k]
                    w_pixel[slot] = p
                    w_gauss[slot] = gid
                    w_weight[slot] = w
                else:
                    for ch in range(Ca):
                        acc_a[k, ch] += w * vals_a[gid, ch]
                    for ch in range(Cb):
                        acc_b[k, ch] += w * vals_b[gid, ch]
                    wsum[k] += w
                    zsum[k] += w * z
                cnt[k] += 1
                blended = True
        if blended and want_vis:
            visible[g] = 1  # several threads may store the same 1: a benign race on a byte
    if emit:
        return
    want_depth = depth_out.shape[0] > 0
    want_count = pix_count.shape[0] > 0
    for ly in range(y1 - y0 + 1):
        for lx in range(tw):
            k = ly * TILE + lx
            p = (y0 + ly) * width + x0 + lx
            for ch in range(Ca):
                out_a[p, ch] = acc_a[k, ch]
            for ch in range(Cb):
                out_b[p, ch] = acc_b[k, ch]
            alpha_out[p] = wsum[k]
            if want_depth:
                # gsplat "ED": Σ w z / max(Σ w, 1e-10), 0 where nothing was blended.
                depth_out[p] = zsum[k] / max(wsum[k], 1e-10)
            if want_count:
                pix_count[p] = cnt[k]


def _values32(x: torch.Tensor | None) -> np.ndarray:
    """[N, C] tensor -> C-contiguous float32 numpy (no copy for contiguous float32 CPU tensors); None -> [0, 0]."""
    if x is None:
        return np.zeros((0, 0), dtype=np.float32)
    return np.ascontiguousarray(x.detach().to(device="cpu", dtype=torch.float32).numpy())


def render_numba_raw(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    viewmat: torch.Tensor,  # [4, 4]
    blocks: list,  # at most two [N, C_i] value tensors
    *,
    fx: float, fy: float, cx: float, cy: float, width: int, height: int,
    depth: bool, visibility: bool, blend_weights: bool, near_plane: float, far_plane: float, eps2d: float,
    antialiased: bool,
) -> NumbaRender:
    """The numba render on CPU tensors, numpy out (see ``NumbaRender``)."""
    if len(blocks) > 2:
        raise ValueError("render_numba_raw blends at most two value blocks")
    n_pix = width * height
    with torch.no_grad():
        proj = project_gaussians(
            means.detach(), quats.detach(), scales.detach(), opacities.detach(), viewmat.detach(),
            fx, fy, cx, cy, width, height, near_plane, far_plane, eps2d, antialiased,
        )
        geo_t = torch.stack(
            [proj.means2d[:, 0], proj.means2d[:, 1], proj.conics[:, 0], proj.conics[:, 1], proj.conics[:, 2],
             proj.opac, proj.depths, proj.s_max, proj.cov_xx, proj.cov_yy], dim=1,
        )
    geo = np.ascontiguousarray(geo_t.to(torch.float64).numpy())
    ids = np.ascontiguousarray(proj.ids.numpy().astype(np.int64, copy=False))
    rows, tile_start, tile_list = _bin_tiles(geo, width, height)

    vals = [_values32(b) for b in blocks] + [np.zeros((0, 0), dtype=np.float32)] * (2 - len(blocks))
    outs = [np.empty((n_pix, v.shape[1]), dtype=np.float32) for v in vals]
    alpha = np.empty(n_pix, dtype=np.float64)
    depth_img = np.empty(n_pix if depth else 0, dtype=np.float64)
    M = geo.shape[0]
    vis_local = np.zeros(M if visibility else 0, dtype=np.uint8)
    pix_count = np.zeros(n_pix if blend_weights else 0, dtype=np.int64)
    no_i64 = np.zeros(0, dtype=np.int64)
    no_f32 = np.zeros(0, dtype=np.float32)
    old_chunk = numba.get_parallel_chunksize()
    numba.set_parallel_chunksize(_CHUNK_TILES)
    try:
        _blend_tiles(geo, rows, tile_start, tile_list, ids, width, height, vals[0], vals[1], outs[0], outs[1],
                     alpha, depth_img, vis_local, pix_count, no_i64, no_i64, no_i64, no_f32, False)
        pixel = gaussian = weight = None
        if blend_weights:
            pix_start = np.zeros(n_pix, dtype=np.int64)
            np.cumsum(pix_count[:-1], out=pix_start[1:])
            P = int(pix_start[-1] + pix_count[-1]) if n_pix else 0
            pixel = np.empty(P, dtype=np.int64)
            gaussian = np.empty(P, dtype=np.int64)
            weight = np.empty(P, dtype=np.float32)
            _blend_tiles(geo, rows, tile_start, tile_list, ids, width, height, vals[0][:, :0], vals[1][:, :0],
                         outs[0][:0], outs[1][:0], alpha[:0], depth_img[:0], vis_local[:0], pix_count[:0],
                         pix_start, pixel, gaussian, weight, True)
    finally:
        numba.set_parallel_chunksize(old_chunk)
    visible = None
    if visibility:
        visible = np.zeros(means.shape[0], dtype=bool)
        visible[ids[vis_local.view(bool)]] = True
    return NumbaRender(images=outs[:len(blocks)], alpha=alpha, depth=depth_img if depth else None,
                       visible=visible, pixel=pixel, gaussian=gaussian, weight=weight)


def render_numba(means, quats, scales, opacities, *, camera, viewmat, colors, features, depth, visibility,
                 blend_weights, near_plane, far_plane, eps2d, antialiased, background):
    """``core.rasterizer.render`` on the numba backend: validated tensors in (any device; the work runs on the
    CPU), ``RenderOutput`` out on the device and in the dtype of ``means``. Not differentiable."""
    from .rasterizer import BlendWeights, RenderOutput

    dev, dtype = means.device, means.dtype
    H, W = int(camera.height), int(camera.width)

    def cpu(x):
        return None if x is None else x.detach().cpu()

    blocks = [x for x in (cpu(colors), cpu(features)) if x is not None]
    r = render_numba_raw(
        cpu(means), cpu(quats), cpu(scales), cpu(opacities), cpu(viewmat), blocks,
        fx=float(camera.fx), fy=float(camera.fy), cx=float(camera.cx), cy=float(camera.cy), width=W, height=H,
        depth=depth, visibility=visibility, blend_weights=blend_weights, near_plane=near_plane,
        far_plane=far_plane, eps2d=eps2d, antialiased=antialiased,
    )

    def out(x, shape):
        return torch.from_numpy(x).reshape(shape).to(device=dev, dtype=dtype)

    alpha = out(r.alpha, (H, W))
    images = list(r.images)
    rgb = feats = None
    if colors is not None:
        rgb = out(images.pop(0), (H, W, 3))
        if background is not None:
            rgb = rgb + (1.0 - alpha)[..., None] * background.detach().to(dev)
    if features is not None:
        feats = out(images.pop(0), (H, W, features.shape[1]))
    depth_img = out(r.depth, (H, W)) if depth else None
    visible = torch.from_numpy(r.visible).to(dev) if visibility else None
    weights = None
    if blend_weights:
        weights = BlendWeights(pixel=torch.from_numpy(r.pixel).to(dev), gaussian=torch.from_numpy(r.gaussian).to(dev),
                               weight=torch.from_numpy(r.weight).to(dev), height=H, width=W)
    return RenderOutput(rgb=rgb, features=feats, depth=depth_img, alpha=alpha, visible=visible, weights=weights)
