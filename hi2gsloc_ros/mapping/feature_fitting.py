"""Feature fitting: give every Gaussian of a frozen RGB 3DGS map a D-dim feature (METHOD.md §1, observation).

With geometry and opacity frozen, the rendered feature at fine pixel p of view i is linear in the per-Gaussian
features: F̂_ip = Σ_j w_ipj f_j, with w the alpha-blending weights the rasterizer reports (``BlendWeights``).
So instead of Feature-3DGS's 30k gradient steps through the rasterizer we solve one sparse linear least-squares
problem over all training views,

    min_f  Σ_i Σ_p || Σ_j w_ipj f_j − y_ip ||²  +  λ ||f||²,

on its normal equations (Σ_i A_iᵀA_i + λI) f = Σ_i A_iᵀ Y_i with Jacobi-preconditioned conjugate gradients,
one CG per feature channel, all D channels advanced together, started at the prior (below) with the unknowns in
space order (``spatial_order``).

Choices, and why:
- Target y_ip = α_ip · F_ip (``TARGET_ALPHA``), the view's L2-normalised fine 2D feature times the render's
  accumulated alpha: the blend of a Gaussian that alone covers a pixel at weight w then asks f = F, not F / w,
  so edge and thin Gaussians do not get inflated features that would dominate other pixels' blends. Where α = 1
  it is exactly the problem above; the rendered map is L2-normalised per pixel before use anyway (STDLoc).
  ``TARGET_PLAIN`` (y = F) is available. Pixels with α < ``min_alpha`` are left out (nothing to fit there).
- The normal matrix Σ_i A_iᵀA_i (N x N, sparse: pairs of Gaussians that share a pixel) is accumulated view by
  view, so each view's blend weights live only while that view is added: memory is bounded by the number of
  overlapping Gaussian pairs of the map, not by views x pixels. ``max_normal_nnz`` caps it with a clear error;
  ``pixel_stride`` subsamples pixels (every s-th row and column; the fine maps are bilinear upsamplings of 1/8
  maps, so s = 2 loses little); the map build picks it for the Gaussians it trains (``mapping.build_map``).
- The views' A_i are stacked in batches and multiplied once per batch (``gram_matrix``, row blocks on the torch
  threads): adding every view's product to the growing AᵀA was O(nnz(AᵀA)) per view.
- λ is relative: λ = ``regularization`` · mean(diag) so the same setting works for any image size or view count.
- Gaussians with no weight in any kept pixel are not constrained; they get the mean feature of their
  ``fill_neighbours`` nearest fitted neighbours in 3D (or zero if nothing was fitted) and are flagged
  (``FitResult.fitted`` is False for them).
- Features are returned float16 (the map's storage format) and float32.
"""

from __future__ import annotations

import logging
import time
import weakref
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.settings import settings_from_dict

log = logging.getLogger(__name__)

TARGET_ALPHA = "alpha"
TARGET_PLAIN = "plain"


class FeatureFittingError(ValueError):
    """Bad input to feature fitting or a problem too large for the configured budget; names what and why."""


@dataclass
class FeatureFitConfig:
    # λ relative to the mean diagonal of AᵀA. Measured on a 17.7k-Gaussian synthetic scene (12 training, 4 held-out
    # views): held-out cosine 0.733-0.737 for any λ in 1e-4..1 with either prior, training 0.918; 1e-2 needs 20 CG
    # iterations instead of 28 (to a residual of 1e-5 from zero, the settings of then). The held-out gap comes
    # from XFeat's view dependence, not from the regulariser.
    regularization: float = 1e-2
    max_iterations: int = 300  # CG iterations (per channel, all channels together)
    # Stop when every channel's ||r|| / ||b|| is below this. Caliterra map (185k Gaussians, 50 views, started at
    # the splat prior): the mean held-out rendered-feature cosine is 0.9002 at the start, 0.9101 after 5
    # iterations, 0.9110 at 1e-2 (~36 iterations) and 0.9112 after 300 (9e-5; 1e-5 was not reached); what is
    # left moves the directions the views barely see, not the renders.
    tolerance: float = 1e-2
    min_alpha: float = 0.05  # pixels with less accumulated alpha are not fitted
    target: str = TARGET_ALPHA  # "alpha" (y = α·F) or "plain" (y = F)
    pixel_stride: int = 1  # fit on every s-th pixel row and column
    max_normal_nnz: int = 150_000_000  # ~1.8 GB at 12 bytes per entry; exceeded -> FeatureFittingError
    # Blend weights (pixel-Gaussian pairs) of several views gathered before one Gram product AᵀA: adding each
    # view's product to the growing normal matrix costs O(nnz(AᵀA)) per view, most of the time on a large map.
    # ~12 bytes per entry held until the product.
    accumulate_batch_entries: int = 16_000_000
    fill_neighbours: int = 4
    # What λ pulls each feature towards: "zero" (plain ridge) or "splat", the blend-weighted mean of the target
    # features over the pixels the Gaussian touches (Σ_p w_pj y_p / Σ_p w_pj): a Gaussian the views barely
    # constrain then keeps the feature of what it covers instead of shrinking to nothing or oscillating.
    prior: str = "splat"

    @classmethod
    def from_dict(cls, d: dict | None) -> FeatureFitConfig:
        """Defaults overridden by ``d`` (hi2gsloc_ros.settings: unknown keys and wrong types are errors)."""
        return settings_from_dict(cls, d, FeatureFittingError, "feature fitting option")


@dataclass
class FitResult:
    features: np.ndarray  # [N, D] float16 (map storage)
    features_f32: np.ndarray  # [N, D] float32 (the solution, before rounding)
    fitted: np.ndarray  # [N] bool: constrained by at least one pixel (False = filled from neighbours / zero)
    info: dict = field(default_factory=dict)  # iterations, residuals, timings, sizes


class NormalEquations:
    """Accumulates AᵀA [N, N] (scipy csr, float64) and AᵀY [N, D] (float64) view by view.

    AᵀY is updated at once; the views' A_i wait in a batch of ``accumulate_batch_entries`` blend weights and enter
    AᵀA as one Gram product of their stacked rows (``AtA`` adds what is waiting before it answers)."""

    def __init__(self, num_gaussians: int, dim: int, config: FeatureFitConfig | None = None) -> None:
        self.n = int(num_gaussians)
        self.dim = int(dim)
        self.cfg = config or FeatureFitConfig()
        if self.cfg.target not in (TARGET_ALPHA, TARGET_PLAIN):
            raise FeatureFittingError(f"target must be {TARGET_ALPHA!r} or {TARGET_PLAIN!r}, got {self.cfg.target!r}")
        if self.cfg.prior not in ("zero", "splat"):
            raise FeatureFittingError(f"prior must be 'zero' or 'splat', got {self.cfg.prior!r}")
        if self.cfg.pixel_stride < 1:
            raise FeatureFittingError(f"pixel_stride must be >= 1, got {self.cfg.pixel_stride}")
        self._AtA = sp.csr_matrix((self.n, self.n), dtype=np.float64)
        self._waiting: list[sp.csr_matrix] = []  # views' A_i [P_kept, N] not yet in _AtA
        self._waiting_entries = 0
        self.AtY = np.zeros((self.n, self.dim), np.float64)
        self.col_sum = np.zeros(self.n, np.float64)  # Σ_p w_pj: the splat prior's normaliser
        self.YtY = 0.0  # Σ ||y||², for the relative objective
        self.num_views = 0
        self.num_pixels = 0
        self.num_pairs = 0

    def add_view(self, weights, target: torch.Tensor, alpha: torch.Tensor | None = None) -> int:
        """weights: BlendWeights of the view's render at the fine grid (pixel [P], gaussian [P], weight [P],
        height, width; gaussian indexes the N fitted Gaussians); target [D, H, W] the view's fine 2D features;
        alpha [H, W] the render's accumulated alpha (needed for the "alpha" target and ``min_alpha``).
        Returns the number of pixels used."""
        H, W = int(weights.height), int(weights.width)
        if target.ndim != 3 or target.shape[0] != self.dim or tuple(target.shape[1:]) != (H, W):
            raise FeatureFittingError(f"target must be [{self.dim}, {H}, {W}] to match the render, "
                                      f"got {tuple(target.shape)}")
        pix = weights.pixel.detach().cpu().numpy().astype(np.int64)
        gid = weights.gaussian.detach().cpu().numpy().astype(np.int64)
        w = weights.weight.detach().cpu().numpy().astype(np.float64)
        if gid.size and (gid.min() < 0 or gid.max() >= self.n):
            raise FeatureFittingError(f"blend weights refer to Gaussian {int(gid.max())} but only {self.n} are fitted")
        keep_pix = np.ones(H * W, bool)
        s = self.cfg.pixel_stride
        if s > 1:
            grid = np.zeros((H, W), bool)
            grid[s // 2 :: s, s // 2 :: s] = True
            keep_pix &= grid.reshape(-1)
        a = None
        if alpha is not None:
            a = alpha.detach().cpu().reshape(-1).double().numpy()
            if a.shape[0] != H * W:
                raise FeatureFittingError(f"alpha must be [{H}, {W}], got {tuple(alpha.shape)}")
            keep_pix &= a >= self.cfg.min_alpha
        elif self.cfg.target == TARGET_ALPHA:
            raise FeatureFittingError("the 'alpha' target needs the render's alpha map")
        # A view's pixels compressed to the kept ones: rows of A_i.
        row_of = np.full(H * W, -1, np.int64)
        kept = np.flatnonzero(keep_pix)
        row_of[kept] = np.arange(kept.size)
        sel = row_of[pix] >= 0
        rows, gid, w = row_of[pix[sel]], gid[sel], w[sel]
        self.num_views += 1
        if kept.size == 0 or rows.size == 0:
            return 0
        A = sp.csr_matrix((w, (rows, gid)), shape=(kept.size, self.n))
        # Pixel-major copy of the kept pixels only ([P_kept, D]); gathering rows of the [H*W, D] view is one pass.
        Y = target.detach().to("cpu", torch.float32).permute(1, 2, 0).reshape(H * W, self.dim)
        Y = Y[torch.from_numpy(kept)].numpy().astype(np.float64)
        if self.cfg.target == TARGET_ALPHA:
            Y = Y * a[kept, None]
        self.AtY += A.T @ Y
        self.col_sum += np.bincount(gid, weights=w, minlength=self.n)
        self.YtY += float((Y * Y).sum())
        self.num_pixels += int(kept.size)
        self.num_pairs += int(rows.size)
        self._waiting.append(A)
        self._waiting_entries += int(A.nnz)
        if self._waiting_entries >= self.cfg.accumulate_batch_entries:
            self._add_waiting()
        return int(kept.size)

    @property
    def AtA(self) -> sp.csr_matrix:
        """The normal matrix Σ_i A_iᵀA_i [N, N] of every view added so far."""
        self._add_waiting()
        return self._AtA

    def _add_waiting(self) -> None:
        if not self._waiting:
            return
        A = self._waiting[0] if len(self._waiting) == 1 else sp.vstack(self._waiting, format="csr")
        self._waiting, self._waiting_entries = [], 0
        gram = gram_matrix(A)
        self._AtA = gram if self._AtA.nnz == 0 else self._AtA + gram
        if self._AtA.nnz > self.cfg.max_normal_nnz:
            raise FeatureFittingError(
                f"the normal matrix has {self._AtA.nnz} entries after {self.num_views} views, above max_normal_nnz="
                f"{self.cfg.max_normal_nnz} (~{self._AtA.nnz * 12 / 1e9:.1f} GB); partition the map into more cells "
                f"or raise the budget"
            )

    def solve(self, means: np.ndarray | None = None, x0: np.ndarray | None = None) -> FitResult:
        """Solve for f [N, D]. ``means`` [N, 3] (world) orders the unknowns in space for the CG (``spatial_order``)
        and enables the neighbour fill of unconstrained Gaussians. ``x0`` [N, D]: the CG's start (default: the
        prior, the splat mean or zero)."""
        t0 = time.perf_counter()
        M = self.AtA.tocsr()
        diag = M.diagonal()
        fitted = diag > 0
        if not fitted.any():
            raise FeatureFittingError("no Gaussian received any blending weight in the kept pixels; nothing to fit")
        lam = float(self.cfg.regularization) * float(diag[fitted].mean())
        # Unconstrained Gaussians decouple (their rows and columns of AᵀA are zero): solve on the fitted ones only,
        # which in a sparsely covered map is often a fraction of N.
        idx = np.flatnonzero(fitted)
        if means is not None:  # the same system with its unknowns in space order: a permutation of idx
            idx = idx[spatial_order(np.asarray(means)[idx])]
        Mff = M[idx][:, idx].tocsr()
        Msub = Mff + sp.diags(np.full(idx.size, lam), format="csr")
        Msub.sort_indices()
        rhs = self.AtY[idx]
        prior = np.zeros_like(rhs)
        if self.cfg.prior == "splat":
            prior = self.AtY[idx] / self.col_sum[idx, None]
            rhs = rhs + lam * prior
        # Started at the prior: the directions the views barely constrain (two Gaussians always seen together)
        # are where λ holds them, near the prior, so the CG need not walk them there from zero.
        x0_sub = prior if x0 is None else np.asarray(x0, np.float64)[idx]
        Xsub, iters, rel = _block_pcg(Msub, rhs, self.cfg.max_iterations, self.cfg.tolerance, x0_sub)
        # Data term ||A f − y||² relative to ||y||² (0 = perfect fit); the filled rows do not enter it.
        data = float(np.einsum("ij,ij->", Xsub, Mff @ Xsub) - 2 * np.einsum("ij,ij->", Xsub, self.AtY[idx]) + self.YtY)
        X = np.zeros((self.n, self.dim), np.float64)
        X[idx] = Xsub
        del Mff, Msub, Xsub, rhs
        n_filled = 0
        if (~fitted).any() and means is not None:
            X, n_filled = _fill_from_neighbours(np.asarray(means), X, fitted, self.cfg.fill_neighbours)
        info = {
            "num_gaussians": self.n,
            "num_fitted": int(fitted.sum()),
            "num_filled": int(n_filled),
            "views": self.num_views,
            "pixels": self.num_pixels,
            "pairs": self.num_pairs,
            "normal_nnz": int(self.AtA.nnz),
            "lambda": lam,
            "cg_iterations": iters,
            "cg_relative_residual": rel,
            "relative_objective": data / max(self.YtY, 1e-30),
            "solve_s": time.perf_counter() - t0,
        }
        Xf = X.astype(np.float32)
        return FitResult(features=Xf.astype(np.float16), features_f32=Xf, fitted=fitted, info=info)


def spatial_order(means: np.ndarray, bits: int = 16) -> np.ndarray:
    """means [N, 3] -> order [N] int64: indices sorted along a Morton (Z-order) curve of (x, y) on a
    2^bits x 2^bits grid over their bounding box (ties keep their input order).

    Gaussians that share pixels get nearby positions, so the rows of the [N, D] vectors a sparse product of the
    normal matrix reads lie near each other in memory: on the Caliterra map (185k Gaussians, 50M entries) one
    product M @ P went from 4.9 s to 0.86 s (float64, 2 threads) in this order, the training order being random
    in space."""
    xy = np.asarray(means, np.float64).reshape(-1, 3)[:, :2]
    if xy.shape[0] == 0:
        return np.zeros(0, np.int64)
    lo = xy.min(axis=0)
    span = np.maximum(xy.max(axis=0) - lo, 1e-12)
    q = ((xy - lo) / span * ((1 << bits) - 1)).astype(np.uint64)
    code = np.zeros(xy.shape[0], np.uint64)
    for b in range(bits):  # bit b of x to bit 2b, of y to bit 2b + 1
        one = np.uint64(1)
        code |= ((q[:, 0] >> np.uint64(b)) & one) << np.uint64(2 * b)
        code |= ((q[:, 1] >> np.uint64(b)) & one) << np.uint64(2 * b + 1)
    return np.argsort(code, kind="stable")


def _row_blocks(M: sp.csr_matrix, threads: int | None) -> list[tuple[int, int]]:
    """Row spans [r0, r1) of csr M with about equal entry counts, one per thread (default
    ``torch.get_num_threads()``); [] when one thread (or too few rows) should do the whole product."""
    k = max(1, int(threads if threads is not None else torch.get_num_threads()))
    if k == 1 or M.shape[0] < 2 * k:
        return []
    cuts = np.searchsorted(M.indptr, np.linspace(0, M.nnz, k + 1)).clip(0, M.shape[0])
    cuts[0], cuts[-1] = 0, M.shape[0]
    return [(int(r0), int(r1)) for r0, r1 in zip(cuts[:-1], cuts[1:]) if r1 > r0]


def gram_matrix(A: sp.csr_matrix, threads: int | None = None) -> sp.csr_matrix:
    """A [P, N] -> AᵀA [N, N] (csr) on ``threads`` threads (default ``torch.get_num_threads()``).

    Row block r of AᵀA is (Aᵀ)[r] @ A, and a row of Aᵀ with k entries costs about k times a pixel's Gaussian
    count, so Aᵀ is cut into row blocks of equal entry counts, one per thread, each product scipy's own (which
    releases the GIL), and the blocks stacked: the same sums in the same order as the one-thread product."""
    At = A.T.tocsr()
    spans = _row_blocks(At, threads)
    if not spans:
        return (At @ A).tocsr()
    with ThreadPoolExecutor(max_workers=len(spans)) as pool:
        blocks = list(pool.map(lambda span: (At[span[0]:span[1]] @ A).tocsr(), spans))
    return sp.vstack(blocks, format="csr")


def sparse_matmul(M: sp.csr_matrix, threads: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """P [N, D] float64 -> M @ P [N, D] float64 on ``threads`` threads (default ``torch.get_num_threads()``).

    scipy's sparse x dense product runs on one core, and it is most of the conjugate gradient's time. M is cut
    into row blocks of equal entry counts, one per thread, and each block's product is scipy's own (which releases
    the GIL), written into its rows of the result: the same sums in the same order as the one-thread product."""
    M = M.tocsr()
    spans = _row_blocks(M, threads)
    if not spans:
        return M.__matmul__
    blocks = [(r0, r1, M[r0:r1]) for r0, r1 in spans]
    pool = ThreadPoolExecutor(max_workers=len(blocks))

    def matmul(P: np.ndarray) -> np.ndarray:
        out = np.empty((M.shape[0], P.shape[1]), np.float64)

        def run(block):
            r0, r1, Mb = block
            out[r0:r1] = Mb @ P

        list(pool.map(run, blocks))
        return out

    weakref.finalize(matmul, pool.shutdown, wait=False)  # the threads end with the function (one solve)
    return matmul


def _block_pcg(M: sp.csr_matrix, B: np.ndarray, max_iter: int, tol: float, x0: np.ndarray | None,
               matmul: Callable[[np.ndarray], np.ndarray] | None = None):
    """Jacobi-preconditioned CG on M X = B for every column of B [N, D] at once (M SPD).
    Returns (X, iterations, max relative residual). ``matmul``: P -> M @ P (default ``sparse_matmul(M)``, on
    torch's thread count; ``M.__matmul__`` is scipy's single-threaded product, the reference in the tests).

    Every dense update is in place into preallocated [N, D] buffers and column dot products use einsum: with
    N ~ 1e5..1e6 and D = 64 the temporaries of the naive expressions cost more than the sparse products.
    """
    if matmul is None:
        matmul = sparse_matmul(M)
    inv_d = (1.0 / M.diagonal())[:, None]
    X = np.zeros_like(B) if x0 is None else np.array(x0, dtype=np.float64)
    R = B - matmul(X) if x0 is not None else B.copy()
    Z = R * inv_d
    P = Z.copy()
    tmp = np.empty_like(B)
    rz = np.einsum("ij,ij->j", R, Z)
    bnorm = np.sqrt(np.einsum("ij,ij->j", B, B))
    bnorm[bnorm == 0] = 1.0
    rel = float((np.sqrt(np.einsum("ij,ij->j", R, R)) / bnorm).max())
    it = 0
    while it < max_iter and rel > tol:
        MP = matmul(P)
        pmp = np.einsum("ij,ij->j", P, MP)
        active = pmp > 0
        alpha = np.where(active, rz / np.where(active, pmp, 1.0), 0.0)
        np.multiply(P, alpha, out=tmp)
        X += tmp
        MP *= alpha
        R -= MP
        it += 1
        rel = float((np.sqrt(np.einsum("ij,ij->j", R, R)) / bnorm).max())
        if rel <= tol:
            break
        np.multiply(R, inv_d, out=Z)
        rz_new = np.einsum("ij,ij->j", R, Z)
        beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
        P *= beta
        P += Z
        rz = rz_new
    return X, it, rel


def _fill_from_neighbours(means: np.ndarray, X: np.ndarray, fitted: np.ndarray, k: int):
    src = np.flatnonzero(fitted)
    dst = np.flatnonzero(~fitted)
    tree = cKDTree(means[src].astype(np.float64))
    kk = min(max(int(k), 1), src.size)
    _, nn = tree.query(means[dst].astype(np.float64), k=kk)
    nn = nn.reshape(dst.size, kk)
    X = X.copy()
    for c0 in range(0, dst.size, 65536):  # bounded temporaries: [chunk, k, D]
        sl = slice(c0, c0 + 65536)
        X[dst[sl]] = X[src[nn[sl]]].mean(axis=1)
    return X, int(dst.size)


# --- convenience: fit from renders --------------------------------------------------------------------------
@dataclass
class FitView:
    """One training view for fitting: camera_fine (the fine grid's pinhole), T_cam_world [4, 4],
    fine_map [D, Hf, Wf] (L2-normalised fine 2D features)."""

    camera_fine: PinholeCamera
    T_cam_world: np.ndarray
    fine_map: torch.Tensor


def render_weights(cloud, camera: PinholeCamera, T_cam_world: np.ndarray, backend: str = "auto"):
    """Blend weights + visibility + alpha of ``cloud`` (GaussianCloud) from one view: RenderOutput."""
    from hi2gsloc_ros.render.rasterizer import render

    return render(
        torch.from_numpy(cloud.means),
        torch.from_numpy(cloud.quats),
        torch.from_numpy(cloud.scales().astype(np.float32)),
        torch.from_numpy(cloud.opacities().astype(np.float32)),
        camera=camera,
        viewmat=np.asarray(T_cam_world, np.float64),
        depth=False,
        visibility=True,
        blend_weights=True,
        backend=backend,
    )


def fit_features(
    cloud,
    views: Iterable[FitView],
    config: FeatureFitConfig | None = None,
    backend: str = "auto",
    progress: bool = False,
    num_views: int | None = None,
) -> FitResult:
    """Render blend weights for each view (one at a time) and fit features for ``cloud`` (a GaussianCloud).
    The views' fine maps fix D. For pipelines that also need the visibility (C.R-A.S), use ``NormalEquations``
    directly with the same renders, as ``mapping.build_map`` does."""
    cfg = config or FeatureFitConfig()
    ne = None
    it = views
    if progress:
        from tqdm import tqdm

        it = tqdm(views, total=num_views, desc="fit features", unit="view")
    t0 = time.perf_counter()
    for v in it:
        if ne is None:
            ne = NormalEquations(len(cloud), int(v.fine_map.shape[0]), cfg)
        out = render_weights(cloud, v.camera_fine, v.T_cam_world, backend)
        ne.add_view(out.weights, v.fine_map, out.alpha)
    if ne is None:
        raise FeatureFittingError("no training view to fit features from")
    t1 = time.perf_counter()
    res = ne.solve(means=cloud.means)
    res.info["accumulate_s"] = t1 - t0
    return res


def rendered_feature_cosine(weights, features: np.ndarray | torch.Tensor, target: torch.Tensor, alpha=None,
                            min_alpha: float = 0.05) -> float:
    """Mean per-pixel cosine between the rendered (Σ w f, then L2-normalised) and target [D, H, W] features, over
    the pixels with alpha >= min_alpha (all rendered pixels when alpha is None)."""
    f = torch.as_tensor(features if isinstance(features, torch.Tensor) else np.asarray(features, np.float32)).float()
    rendered = weights.apply(f.to(weights.weight.device)).cpu()  # [H, W, D]
    tgt = target.detach().cpu().float().permute(1, 2, 0)
    cos = torch.nn.functional.cosine_similarity(rendered, tgt, dim=-1, eps=1e-8)
    if alpha is not None:
        mask = alpha.detach().cpu() >= min_alpha
    else:
        mask = rendered.abs().sum(-1) > 0
    if not bool(mask.any()):
        return float("nan")
    return float(cos[mask].mean())


__all__ = [
    "FeatureFitConfig",
    "FeatureFittingError",
    "FitResult",
    "FitView",
    "NormalEquations",
    "TARGET_ALPHA",
    "TARGET_PLAIN",
    "fit_features",
    "gram_matrix",
    "render_weights",
    "rendered_feature_cosine",
    "spatial_order",
]
