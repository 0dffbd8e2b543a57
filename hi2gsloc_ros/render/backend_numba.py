"""Forward-only tile rasterizer compiled with numba (the ``"numba"`` backend of ``render.rasterizer``).

Same semantics as the pure-torch backend (``render.backend_torch``, gsplat 1.5.3, METHOD.md §9), without
autograd: for inference renders (the localizer's dense stage) and map building (visibility and blend weights).
Callers use ``render.rasterizer.render``, which validates the inputs; this module does no validation of its own.

Algorithm (four compiled passes; N Gaussians, K Gaussian-tile entries; pixel p = v*W + u):

1. ``_project`` (``prange`` over Gaussians): ``rasterizer_cpu.project_gaussians`` rewritten per Gaussian in
   float64 with the same formulas and culling order: camera z outside [near, far] culled; EWA covariance with
   the Jacobian at the direction clamped to the frustum grown by 30 % of the half field of view; + eps2d·I;
   antialiased opacity compensation; culled when det <= 0, o < 1/255, or when the opacity-aware α >= 1/255 box
   (``sqrt(2 ln(255·o)·cov)`` per axis, widened by ``SPAN_SLACK``) holds no pixel centre of the image.
2. ``_bin_tiles`` (serial, O(N + K)): each box is mapped to 16×16 tiles; count per tile, prefix sum, fill
   (gsplat's tile intersection). The lists come out in index order.
3. ``_sort_tiles`` (``prange`` over tiles): a stable sort of each tile's list by camera z, which equals one
   global stable depth sort restricted to the tile (what the torch backend and gsplat do); the sorted entries'
   parameters are gathered into one sequential array for the blending.
4. ``_blend_tiles`` (``prange`` over tiles, ``_blend_tile`` each): Gaussian-major front to back; for each pixel
   row of the Gaussian's box inside the tile, the pixel span of the ellipse ``σ <= ln(255·o)`` (widened by
   ``SPAN_SLACK`` as in the torch backend), then per pixel the exact gsplat rules: ``σ < 0`` skipped,
   ``α = min(0.999, o·exp(-σ))``, ``α < 1/255`` skipped, exclusive early stop when ``T·(1 - α) <= 1e-4`` (the
   pixel is then done for every Gaussian behind it), weight ``w = α·T``. Tiles are disjoint, so no two threads
   write the same pixel; a tile stops early once all its pixels are done. Channels are accumulated for any
   channel count in one pass (no chunking).
5. Blend weights: the blending pass counts the blended pairs of every pixel; a prefix sum over pixels gives each
   pixel's slot, and a second blending pass (no channel accumulation) writes (pixel, gaussian, weight) there,
   which is directly pixel-major and front to back within a pixel (the ``BlendWeights`` order).

Precision: geometry and the per-pixel α / T / weight maths are float64 whatever the input dtype; colour / feature
values are read as float32 and accumulated per tile in float64, and images are stored as float32, then converted
to the input dtype. So on float64 inputs alpha, depth, visibility and blend-weight pairs agree with the float64
torch backend to float64 rounding, images to ~1e-7 relative; on float32 inputs everything agrees to float32
accuracy (a pair whose α lies within float32 rounding of 1/255 may be kept by one backend and cut by the other).

Compilation: ``cache=True`` everywhere (compiled once per installation, loaded from ``__pycache__`` next to this
file afterwards). ``_project`` and ``_surface_channels`` have one specialisation per input dtype (float32 /
float64); every other kernel has exactly one. Threads: numba's (``numba.get_num_threads()``); with numba's "omp"
layer the ``OMP_WAIT_POLICY=PASSIVE`` advice of benchmarks/results/rasterizer.md applies here too. The kernels
release the GIL (``nogil``), so renders from several Python threads can run concurrently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch
from numba import njit, prange

from hi2gsloc_ros.render.types import ALPHA_MAX, ALPHA_MIN, SPAN_SLACK, T_MIN

TILE = 16  # gsplat's tile size
# Tiles handed to a thread at a time: small enough to balance uneven tiles (sky vs. ground, a thread of ours
# descheduled by other work on a shared CPU), large enough that the scheduling overhead does not show.
_CHUNK_TILES = 4
# LLVM may fuse multiply-adds, use reciprocals and reassociate inside an expression (ulp-level changes in float64,
# far below the float32 tolerance of the outputs; faster). Not "nnan"/"ninf": comparisons and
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


@njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def _project(means, quats, scales, opacities, viewmat, fx, fy, cx, cy, width, height, near_plane, far_plane,
             eps2d, antialiased):
    """Per-Gaussian projection and culling, ``rasterizer_cpu.project_gaussians`` rewritten per Gaussian in
    float64 (same formulas, same order of the culling tests). means [N, 3], quats [N, 4] wxyz, scales [N, 3],
    opacities [N] (float32 or float64), viewmat [4, 4] float64 ->

    geo [N, 8] float64 (mx, my, conic a, b, c, effective opacity o, camera z, s_max = ln(255·o)), rows [N, 2]
    int32 first/last pixel row and box [N, 4] int32 first/last tile column, first/last tile row of the
    Gaussian's α >= 1/255 pixel box; culled Gaussians (z outside [near, far], det <= 0, o < 1/255, box outside
    the image, non-finite mean) get the empty rows (1, 0) and tiles (1, 0, 1, 0)."""
    N = means.shape[0]
    geo = np.zeros((N, 8))
    rows = np.empty((N, 2), dtype=np.int32)
    box = np.empty((N, 4), dtype=np.int32)
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    V = viewmat
    for i in prange(N):
        rows[i, 0] = 1
        rows[i, 1] = 0
        box[i, 0] = 1
        box[i, 1] = 0
        box[i, 2] = 1
        box[i, 3] = 0
        px = np.float64(means[i, 0])
        py = np.float64(means[i, 1])
        pz = np.float64(means[i, 2])
        z = V[2, 0] * px + V[2, 1] * py + V[2, 2] * pz + V[2, 3]
        if not (z >= near_plane and z <= far_plane):
            continue
        x = V[0, 0] * px + V[0, 1] * py + V[0, 2] * pz + V[0, 3]
        y = V[1, 0] * px + V[1, 1] * py + V[1, 2] * pz + V[1, 3]
        qw = np.float64(quats[i, 0])
        qx = np.float64(quats[i, 1])
        qy = np.float64(quats[i, 2])
        qz = np.float64(quats[i, 3])
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw /= qn
        qx /= qn
        qy /= qn
        qz /= qn
        # Mw = R(q) diag(s): Σ_world = Mw Mwᵀ; Mc = R_view Mw: Σ_cam = Mc Mcᵀ.
        s0 = np.float64(scales[i, 0])
        s1 = np.float64(scales[i, 1])
        s2 = np.float64(scales[i, 2])
        m00 = (1 - 2 * (qy * qy + qz * qz)) * s0
        m01 = 2 * (qx * qy - qw * qz) * s1
        m02 = 2 * (qx * qz + qw * qy) * s2
        m10 = 2 * (qx * qy + qw * qz) * s0
        m11 = (1 - 2 * (qx * qx + qz * qz)) * s1
        m12 = 2 * (qy * qz - qw * qx) * s2
        m20 = 2 * (qx * qz - qw * qy) * s0
        m21 = 2 * (qy * qz + qw * qx) * s1
        m22 = (1 - 2 * (qx * qx + qy * qy)) * s2
        c00 = V[0, 0] * m00 + V[0, 1] * m10 + V[0, 2] * m20
        c01 = V[0, 0] * m01 + V[0, 1] * m11 + V[0, 2] * m21
        c02 = V[0, 0] * m02 + V[0, 1] * m12 + V[0, 2] * m22
        c10 = V[1, 0] * m00 + V[1, 1] * m10 + V[1, 2] * m20
        c11 = V[1, 0] * m01 + V[1, 1] * m11 + V[1, 2] * m21
        c12 = V[1, 0] * m02 + V[1, 1] * m12 + V[1, 2] * m22
        c20 = V[2, 0] * m00 + V[2, 1] * m10 + V[2, 2] * m20
        c21 = V[2, 0] * m01 + V[2, 1] * m11 + V[2, 2] * m21
        c22 = V[2, 0] * m02 + V[2, 1] * m12 + V[2, 2] * m22
        rz = 1.0 / z
        rz2 = rz * rz
        # The Jacobian at the direction clamped to the frustum grown by 30 % of the half field of view.
        tx = z * min(max(x * rz, -lim_x_neg), lim_x_pos)
        ty = z * min(max(y * rz, -lim_y_neg), lim_y_pos)
        ja = fx * rz
        jb = fx * tx * rz2
        jc = fy * rz
        jd = fy * ty * rz2
        j00 = ja * c00 - jb * c20
        j01 = ja * c01 - jb * c21
        j02 = ja * c02 - jb * c22
        j10 = jc * c10 - jd * c20
        j11 = jc * c11 - jd * c21
        j12 = jc * c12 - jd * c22
        cxx = j00 * j00 + j01 * j01 + j02 * j02
        cxy = j00 * j10 + j01 * j11 + j02 * j12
        cyy = j10 * j10 + j11 * j11 + j12 * j12
        det_orig = cxx * cyy - cxy * cxy
        cxx += eps2d
        cyy += eps2d
        det = cxx * cyy - cxy * cxy
        mx = fx * x * rz + cx
        my = fy * y * rz + cy
        o = np.float64(opacities[i])
        if antialiased:
            o *= math.sqrt(max(det_orig / det, 0.0))
        if not (det > 0.0 and o >= ALPHA_MIN):
            continue
        s_max = math.log(max(o, ALPHA_MIN) * 255.0)
        ex = math.sqrt(2.0 * s_max * max(cxx, 0.0))
        ey = math.sqrt(2.0 * s_max * max(cyy, 0.0))
        # The α >= 1/255 region must contain at least one pixel centre (u + 0.5, v + 0.5) of the image.
        u_lo = max(np.ceil(mx - ex - 0.5 - SPAN_SLACK), 0.0)
        u_hi = min(np.floor(mx + ex - 0.5 + SPAN_SLACK), width - 1.0)
        v_lo = max(np.ceil(my - ey - 0.5 - SPAN_SLACK), 0.0)
        v_hi = min(np.floor(my + ey - 0.5 + SPAN_SLACK), height - 1.0)
        if not (u_lo <= u_hi and v_lo <= v_hi and math.isfinite(mx) and math.isfinite(my)):
            continue
        inv_det = 1.0 / det
        geo[i, 0] = mx
        geo[i, 1] = my
        geo[i, 2] = cyy * inv_det
        geo[i, 3] = -cxy * inv_det
        geo[i, 4] = cxx * inv_det
        geo[i, 5] = o
        geo[i, 6] = z
        geo[i, 7] = s_max
        rows[i, 0] = np.int32(v_lo)
        rows[i, 1] = np.int32(v_hi)
        box[i, 0] = np.int32(u_lo) // TILE
        box[i, 1] = np.int32(u_hi) // TILE
        box[i, 2] = np.int32(v_lo) // TILE
        box[i, 3] = np.int32(v_hi) // TILE
    return geo, rows, box


@njit(cache=True, nogil=True)
def _bin_tiles(box, width, height):
    """box [N, 4] int32 tile ranges from ``_project`` -> (tile_start [n_tiles + 1] int64, tile_list [K] int32
    Gaussian indices; tile t = ty * tiles_x + tx owns tile_list[tile_start[t]:tile_start[t + 1]], in index
    order). Count per tile, prefix sum, fill (gsplat's tile intersection without its global sort)."""
    N = box.shape[0]
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    n_tiles = tiles_x * tiles_y
    count = np.zeros(n_tiles + 1, dtype=np.int64)
    for g in range(N):
        for ty in range(box[g, 2], box[g, 3] + 1):
            for tx in range(box[g, 0], box[g, 1] + 1):
                count[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        count[t + 1] += count[t]
    tile_list = np.empty(count[n_tiles], dtype=np.int32)
    cursor = count[:n_tiles].copy()
    for g in range(N):
        for ty in range(box[g, 2], box[g, 3] + 1):
            for tx in range(box[g, 0], box[g, 1] + 1):
                t = ty * tiles_x + tx
                tile_list[cursor[t]] = g
                cursor[t] += 1
    return count, tile_list


@njit(cache=True, parallel=True, nogil=True)
def _sort_tiles(tile_start, tile_list, geo, rows):
    """Sort every tile's list front to back by camera z (geo[:, 6]) in place, and gather the sorted entries'
    parameters: -> ent [K, 8] float64 = geo[tile_list], ent_rows [K, 2] int32 = rows[tile_list].

    The sort is stable and the lists come in index order, so equal depths keep index order: the order of one
    global stable depth sort (what the torch backend and gsplat use) restricted to the tile. The gathered copy
    lets the blending read its Gaussians sequentially instead of one random 64-byte row each (a cache miss per
    tile entry once the set outgrows the cache: a large share of the blending time at 1M Gaussians)."""
    K = tile_list.shape[0]
    ent = np.empty((K, 8))
    ent_rows = np.empty((K, 2), dtype=np.int32)
    for t in prange(tile_start.shape[0] - 1):
        lo = tile_start[t]
        hi = tile_start[t + 1]
        if hi == lo:
            continue
        seg = tile_list[lo:hi].copy()
        z = np.empty(hi - lo)
        for e in range(hi - lo):
            z[e] = geo[seg[e], 6]
        order = np.argsort(z, kind="mergesort")
        for e in range(hi - lo):
            g = seg[order[e]]
            tile_list[lo + e] = g
            for j in range(8):
                ent[lo + e, j] = geo[g, j]
            ent_rows[lo + e, 0] = rows[g, 0]
            ent_rows[lo + e, 1] = rows[g, 1]
    return ent, ent_rows


@njit(cache=True, parallel=True, nogil=True)
def _blend_tiles(ent, ent_rows, tile_start, tile_list, width, height, vals_a, vals_b, out_a, out_b,
                 alpha_out, depth_out, visible, pix_count, pix_start, w_pixel, w_gauss, w_weight, emit):
    """Blend every tile (``prange``; see ``_blend_tile``)."""
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    for t in prange(tiles_x * tiles_y):
        _blend_tile(t, ent, ent_rows, tile_start, tile_list, width, height, vals_a, vals_b, out_a, out_b,
                    alpha_out, depth_out, visible, pix_count, pix_start, w_pixel, w_gauss, w_weight, emit)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _blend_tile(t, ent, ent_rows, tile_start, tile_list, width, height, vals_a, vals_b, out_a, out_b,
                alpha_out, depth_out, visible, pix_count, pix_start, w_pixel, w_gauss, w_weight, emit):
    """Blend tile t (row-major over the 16×16 tile grid). tile_start / tile_list from ``_bin_tiles`` +
    ``_sort_tiles``, ent / ent_rows the sorted entries' parameters from ``_sort_tiles``; vals_a [N, Ca],
    vals_b [N, Cb] float32 per-Gaussian values (Ca, Cb may be 0).

    emit False (the render pass): writes the tile's pixels of out_a [H*W, Ca], out_b [H*W, Cb] float32,
    alpha_out [H*W] (Σ w), depth_out [H*W] (Σ w z / max(Σ w, 1e-10); skipped when of size 0), pix_count [H*W]
    int64 (blended pairs per pixel; skipped when of size 0), and visible [N] uint8 = 1 for each Gaussian with a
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
        mx = ent[e, 0]
        my = ent[e, 1]
        a = ent[e, 2]
        b = ent[e, 3]
        c = ent[e, 4]
        o = ent[e, 5]
        z = ent[e, 6]
        s = ent[e, 7]
        blended = False
        for v in range(max(ent_rows[e, 0], y0), min(ent_rows[e, 1], y1) + 1):
            dy = v + 0.5 - my
            # Span of ½a dx² + b dy dx + ½c dy² <= s in this row (generate_pairs' formula, same slack).
            disc = max(2.0 * a * s - (a * c - b * b) * dy * dy, 0.0)
            half = math.sqrt(disc) / a
            centre = mx - b * dy / a
            fu0 = max(np.ceil(centre - half - 0.5 - SPAN_SLACK), float(x0))
            fu1 = min(np.floor(centre + half - 0.5 + SPAN_SLACK), float(x1))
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
                    w_gauss[slot] = g
                    w_weight[slot] = w
                else:
                    for ch in range(Ca):
                        acc_a[k, ch] += w * vals_a[g, ch]
                    for ch in range(Cb):
                        acc_b[k, ch] += w * vals_b[g, ch]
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


def _values32(x: torch.Tensor) -> np.ndarray:
    """[N, C] tensor -> C-contiguous float32 numpy (no copy for contiguous float32 CPU tensors)."""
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
    N = means.shape[0]

    def arr(x):
        return np.ascontiguousarray(x.detach().cpu().numpy())

    # One specialisation of _project per input dtype (float32 / float64); the viewmat is always float64.
    geo, rows, box = _project(arr(means), arr(quats), arr(scales), arr(opacities),
                              np.ascontiguousarray(viewmat.detach().cpu().numpy(), dtype=np.float64),
                              float(fx), float(fy), float(cx), float(cy), int(width), int(height),
                              float(near_plane), float(far_plane), float(eps2d), bool(antialiased))
    tile_start, tile_list = _bin_tiles(box, int(width), int(height))

    vals = [_values32(b) for b in blocks] + [np.zeros((N, 0), dtype=np.float32)] * (2 - len(blocks))
    outs = [np.empty((n_pix, v.shape[1]), dtype=np.float32) for v in vals]
    alpha = np.empty(n_pix, dtype=np.float64)
    depth_img = np.empty(n_pix if depth else 0, dtype=np.float64)
    vis = np.zeros(N if visibility else 0, dtype=np.uint8)
    pix_count = np.zeros(n_pix if blend_weights else 0, dtype=np.int64)
    no_i64 = np.zeros(0, dtype=np.int64)
    no_f32 = np.zeros(0, dtype=np.float32)
    pixel = gaussian = weight = None
    old_chunk = numba.get_parallel_chunksize()
    numba.set_parallel_chunksize(_CHUNK_TILES)  # for the loops over tiles only (thread-local setting)
    try:
        ent, ent_rows = _sort_tiles(tile_start, tile_list, geo, rows)
        del geo, rows
        _blend_tiles(ent, ent_rows, tile_start, tile_list, int(width), int(height), vals[0], vals[1], outs[0],
                     outs[1], alpha, depth_img, vis, pix_count, no_i64, no_i64, no_i64, no_f32, False)
        if blend_weights:
            pix_start = np.zeros(n_pix, dtype=np.int64)
            np.cumsum(pix_count[:-1], out=pix_start[1:])
            P = int(pix_start[-1] + pix_count[-1])
            pixel = np.empty(P, dtype=np.int64)
            gaussian = np.empty(P, dtype=np.int64)
            weight = np.empty(P, dtype=np.float32)
            _blend_tiles(ent, ent_rows, tile_start, tile_list, int(width), int(height), vals[0][:, :0],
                         vals[1][:, :0], outs[0][:0], outs[1][:0], alpha[:0], depth_img[:0], vis[:0],
                         pix_count[:0], pix_start, pixel, gaussian, weight, True)
    finally:
        numba.set_parallel_chunksize(old_chunk)
    visible = vis.view(bool) if visibility else None
    return NumbaRender(images=outs[:len(blocks)], alpha=alpha, depth=depth_img if depth else None,
                       visible=visible, pixel=pixel, gaussian=gaussian, weight=weight)


def render_numba(means, quats, scales, opacities, *, camera, viewmat, colors, features, depth, visibility,
                 blend_weights, near_plane, far_plane, eps2d, antialiased, background):
    """``render.rasterizer.render`` on the numba backend: validated tensors in (any device; the work runs on the
    CPU), ``RenderOutput`` out on the device and in the dtype of ``means``. Not differentiable."""
    from hi2gsloc_ros.render.types import BlendWeights, RenderOutput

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


@njit(cache=True, parallel=True, nogil=True)
def _surface_channels(means, quats, scales, R, t, slope_max, out):  # pragma: no cover - compiled
    """``rasterizer.surface_depth_channels`` per Gaussian, fused (float64 maths): out [N, 3] = (c, gx, gy)."""
    cx = -(R[0, 0] * t[0] + R[1, 0] * t[1] + R[2, 0] * t[2])  # camera centre C = -Rᵀ t
    cy = -(R[0, 1] * t[0] + R[1, 1] * t[1] + R[2, 1] * t[2])
    cz = -(R[0, 2] * t[0] + R[1, 2] * t[1] + R[2, 2] * t[2])
    for i in prange(means.shape[0]):
        dx, dy, dz = means[i, 0] - cx, means[i, 1] - cy, means[i, 2] - cz  # μ - C = Rᵀ m (world)
        mx = R[0, 0] * dx + R[0, 1] * dy + R[0, 2] * dz  # m: the mean in the camera frame
        my = R[1, 0] * dx + R[1, 1] * dy + R[1, 2] * dz
        mz_raw = R[2, 0] * dx + R[2, 1] * dy + R[2, 2] * dz
        qw, qx, qy, qz = float(quats[i, 0]), float(quats[i, 1]), float(quats[i, 2]), float(quats[i, 3])
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        s0, s1, s2 = float(scales[i, 0]), float(scales[i, 1]), float(scales[i, 2])
        b0 = (r00 * dx + r10 * dy + r20 * dz) / s0  # diag(1/s) Rqᵀ (μ - C)
        b1 = (r01 * dx + r11 * dy + r21 * dz) / s1
        b2 = (r02 * dx + r12 * dy + r22 * dz) / s2
        q = max(b0 * b0 + b1 * b1 + b2 * b2, 1e-30)
        e0, e1, e2 = b0 / s0, b1 / s1, b2 / s2
        wx = r00 * e0 + r01 * e1 + r02 * e2  # Rq diag(1/s²) Rqᵀ (μ - C), world; A m = R w
        wy = r10 * e0 + r11 * e1 + r12 * e2
        wz = r20 * e0 + r21 * e1 + r22 * e2
        ax = R[0, 0] * wx + R[0, 1] * wy + R[0, 2] * wz
        ay = R[1, 0] * wx + R[1, 1] * wy + R[1, 2] * wz
        mz = max(mz_raw, 1e-6)
        lim = slope_max * mz
        gx = min(max(-mz * mz * ax / q, -lim), lim)
        gy = min(max(-mz * mz * ay / q, -lim), lim)
        out[i, 0] = mz_raw - (gx * mx + gy * my) / mz
        out[i, 1] = gx
        out[i, 2] = gy


def surface_channels_numba(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, viewmat: torch.Tensor,
                           slope_max: float) -> torch.Tensor:
    """``rasterizer.surface_depth_channels`` on the CPU in one compiled pass (the torch formula costs ~40 ms per
    200k Gaussians there, this ~5 ms). CPU tensors, no gradient -> [N, 3] in the dtype of ``means``."""
    def arr(x):
        x = x.detach()
        return np.ascontiguousarray(x.numpy() if x.dtype in (torch.float32, torch.float64) else x.double().numpy())

    V = viewmat.detach().double().numpy()
    out = np.empty((means.shape[0], 3), dtype=np.float64)
    _surface_channels(arr(means), arr(quats), arr(scales), np.ascontiguousarray(V[:3, :3]),
                      np.ascontiguousarray(V[:3, 3]), float(slope_max), out)
    return torch.from_numpy(out).to(means.dtype)


def warm_up(float64: bool = False) -> None:
    """Compile (first use after installation; timings in benchmarks/results/rasterizer.md) or load from numba's
    cache every kernel, by rendering a tiny scene with all outputs; ``float64`` also the float64 projection. For node
    start-up, so the first real render does not pay it."""
    dtypes = (torch.float32, torch.float64) if float64 else (torch.float32,)
    g = torch.Generator().manual_seed(0)
    for dtype in dtypes:
        n = 4
        means = torch.cat([torch.rand(n, 2, generator=g) - 0.5, 3.0 + torch.rand(n, 1, generator=g)], 1)
        render_numba_raw(
            means.to(dtype), torch.randn(n, 4, generator=g).to(dtype), torch.full((n, 3), 0.2, dtype=dtype),
            torch.full((n,), 0.5, dtype=dtype), torch.eye(4, dtype=dtype), [torch.rand(n, 3), torch.rand(n, 2)],
            fx=20.0, fy=20.0, cx=8.0, cy=8.0, width=16, height=16, depth=True, visibility=True, blend_weights=True,
            near_plane=0.01, far_plane=1e10, eps2d=0.3, antialiased=False,
        )
        surface_channels_numba(means.to(dtype), torch.randn(n, 4, generator=g).to(dtype),
                               torch.full((n, 3), 0.2, dtype=dtype), torch.eye(4, dtype=dtype), 3.0)
