"""C.R-A.S: consistent render-aware landmark sampling (METHOD.md §2).

Two steps, both with memory bounded independently of the number of views and of the map size:

1. Significance. For every training view i and every Gaussian j that the view's render actually uses
   (rasterizer ``visibility``: some pixel has alpha-blending weight > 0 from j) and whose centre projects inside
   the fine grid, score(i, j) = cosine(f_j, F_i(u_j, v_j)) with F_i the view's fine 2D feature map sampled
   bilinearly at j's projected centre. S(j) = mean of score(i, j) over those views. ``SignificanceAccumulator``
   adds one view at a time (a running sum and count per Gaussian), so no view's map has to outlive its turn.
2. Selection. Q anchors are drawn at random (seeded) among the eligible Gaussians (those with at least one
   score); each anchor, in draw order, is replaced by the highest-S Gaussian among its k nearest eligible
   neighbours in 3D that is not already taken (STDLoc: k = 32). Neighbours come from a ``scipy.spatial.cKDTree``
   queried in batches of anchors, never from an anchor x N distance matrix (STDLoc's 65 GB at 1M Gaussians).
   An anchor whose k neighbours are all taken yields nothing and the next anchor is drawn; if the anchors run out
   first (only in maps with fewer than ~k*Q eligible Gaussians) the remaining slots take the highest-S untaken
   eligible Gaussians. ``method="random"`` (the ablation) takes Q uniformly random eligible Gaussians.

Q defaults to 16,384 (the paper) and is clamped to the number of eligible Gaussians.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.localize.features import sample_features
from hi2gsloc_ros.settings import settings_from_dict

METHODS = ("cras", "random")


class LandmarkError(ValueError):
    """Bad input to landmark sampling (shapes, method, no eligible Gaussian); the message says which."""


@dataclass
class LandmarkSamplingConfig:
    num_landmarks: int = 16384  # Q; clamped to the number of eligible Gaussians
    method: str = "cras"  # "cras" | "random" (ablation)
    k: int = 32  # neighbours per anchor (STDLoc)
    seed: int = 0
    batch_size: int = 8192  # anchors per KD-tree query: memory is batch_size * k indices
    near: float = 0.01  # Gaussians closer than this to the camera plane are not scored (matches the rasterizer)

    @classmethod
    def from_dict(cls, d: dict | None) -> LandmarkSamplingConfig:
        """Defaults overridden by ``d`` (hi2gsloc_ros.settings: unknown keys and wrong types are errors)."""
        return settings_from_dict(cls, d, LandmarkError, "landmark sampling option")


class SignificanceAccumulator:
    """Running per-Gaussian cosine scores over training views.

    means [N, 3] float (world), features [N, D] (float16 or float32; normalised here, per view, on the fly so a
    1M x 64 map is not copied to float32 as a whole).
    """

    def __init__(self, means: np.ndarray, features: np.ndarray, near: float = 0.01) -> None:
        means = np.asarray(means)
        features = np.asarray(features)
        if means.ndim != 2 or means.shape[1] != 3:
            raise LandmarkError(f"means must be [N, 3], got {means.shape}")
        if features.ndim != 2 or features.shape[0] != means.shape[0]:
            raise LandmarkError(f"features must be [N={means.shape[0]}, D], got {features.shape}")
        self.means = means
        self.features = features
        self.near = float(near)
        n = means.shape[0]
        self.score_sum = np.zeros(n, np.float64)
        self.count = np.zeros(n, np.int32)
        self.num_views = 0

    def add_view(
        self,
        visible: np.ndarray | torch.Tensor,
        fine_map: torch.Tensor,
        camera_fine: PinholeCamera,
        T_cam_world: np.ndarray,
    ) -> int:
        """visible [N] bool (the rasterizer's render visibility of this view); fine_map [D, Hf, Wf] (the view's
        fine 2D features; any float dtype); camera_fine its grid's camera; T_cam_world [4, 4].
        Returns how many Gaussians got a score from this view."""
        vis = visible.detach().cpu().numpy() if isinstance(visible, torch.Tensor) else np.asarray(visible)
        if vis.shape != (self.means.shape[0],):
            raise LandmarkError(f"visible must be [N={self.means.shape[0]}], got {vis.shape}")
        D, H, W = fine_map.shape
        if D != self.features.shape[1]:
            raise LandmarkError(f"fine map has {D} channels but the Gaussian features are {self.features.shape[1]}-D")
        if (W, H) != (camera_fine.width, camera_fine.height):
            raise LandmarkError(f"fine map is {W}x{H} but camera_fine is {camera_fine.width}x{camera_fine.height}")
        self.num_views += 1
        idx = np.flatnonzero(vis)
        if idx.size == 0:
            return 0
        T = np.asarray(T_cam_world, np.float64)
        pc = self.means[idx].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        front = z > self.near
        zs = np.where(front, z, 1.0)
        u = camera_fine.fx * pc[:, 0] / zs + camera_fine.cx
        v = camera_fine.fy * pc[:, 1] / zs + camera_fine.cy
        ok = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx, u, v = idx[ok], u[ok], v[ok]
        if idx.size == 0:
            return 0
        uv = torch.from_numpy(np.stack([u, v], 1)).float().to(fine_map.device)
        F_uv = sample_features(fine_map.float(), uv).cpu()  # [M, D]
        f = torch.from_numpy(self.features[idx].astype(np.float32))
        cos = torch.nn.functional.cosine_similarity(f, F_uv, dim=1, eps=1e-8).numpy()
        self.score_sum[idx] += cos
        self.count[idx] += 1
        return int(idx.size)

    @property
    def eligible(self) -> np.ndarray:
        """[N] bool: scored in at least one view."""
        return self.count > 0

    def significance(self) -> np.ndarray:
        """[N] float32 mean score; NaN for Gaussians never scored."""
        with np.errstate(invalid="ignore", divide="ignore"):
            s = self.score_sum / self.count
        return np.where(self.count > 0, s, np.nan).astype(np.float32)


def select_landmarks(
    means: np.ndarray,
    significance: np.ndarray,
    num_landmarks: int = 16384,
    method: str = "cras",
    k: int = 32,
    seed: int = 0,
    batch_size: int = 8192,
    anchor_order: np.ndarray | None = None,
) -> np.ndarray:
    """means [N, 3], significance [N] (NaN = not eligible) -> selected Gaussian indices [Q'] int64 into means,
    Q' = min(num_landmarks, #eligible), in selection order. See the module docstring for the rule.
    ``anchor_order`` (indices into means, all eligible) replaces the seeded random anchor draw (for tests and
    for callers with their own anchor policy)."""
    means = np.asarray(means)
    sig = np.asarray(significance, dtype=np.float64)
    if means.ndim != 2 or means.shape[1] != 3 or sig.shape != (means.shape[0],):
        raise LandmarkError(f"means must be [N, 3] and significance [N], got {means.shape} and {sig.shape}")
    if method not in METHODS:
        raise LandmarkError(f"unknown landmark sampling method {method!r}; choose one of {METHODS}")
    if num_landmarks < 1 or k < 1 or batch_size < 1:
        raise LandmarkError(f"num_landmarks, k and batch_size must be >= 1, got {num_landmarks}, {k}, {batch_size}")
    eligible = np.flatnonzero(np.isfinite(sig))
    if eligible.size == 0:
        raise LandmarkError("no Gaussian is eligible for landmarks (none is visible and in bounds in any view)")
    q = min(int(num_landmarks), eligible.size)
    rng = np.random.default_rng(seed)
    if method == "random":
        return np.sort(rng.choice(eligible, size=q, replace=False)).astype(np.int64)

    pts = means[eligible].astype(np.float64)
    s = sig[eligible]
    tree = cKDTree(pts)
    kk = min(int(k), eligible.size)
    taken = np.zeros(eligible.size, bool)
    chosen: list[int] = []
    if anchor_order is None:
        anchors = rng.permutation(eligible.size)  # draw order; a prefix of it is "Q random anchors"
    else:
        local = np.full(means.shape[0], -1, np.int64)
        local[eligible] = np.arange(eligible.size)
        anchors = local[np.asarray(anchor_order, np.int64)]
        if np.any(anchors < 0):
            raise LandmarkError("anchor_order contains Gaussians that are not eligible (NaN significance)")
    for b0 in range(0, anchors.size, batch_size):
        if len(chosen) >= q:
            break
        batch = anchors[b0 : b0 + batch_size]
        _, nn = tree.query(pts[batch], k=kk)  # [B, kk] local indices, nearest first
        nn = nn.reshape(len(batch), kk)
        # Candidates in descending significance; stable so equal scores keep the nearer neighbour first.
        order = np.argsort(-s[nn], axis=1, kind="stable")
        cand = np.take_along_axis(nn, order, axis=1)
        for row in cand:
            free = row[~taken[row]]
            if free.size:
                taken[free[0]] = True
                chosen.append(int(free[0]))
                if len(chosen) >= q:
                    break
    if len(chosen) < q:  # every remaining anchor's neighbourhood was exhausted: top up by significance
        rest = np.flatnonzero(~taken)
        rest = rest[np.argsort(-s[rest], kind="stable")][: q - len(chosen)]
        chosen.extend(int(r) for r in rest)
    return eligible[np.asarray(chosen, np.int64)]


def select_landmarks_bruteforce(
    means: np.ndarray, significance: np.ndarray, num_landmarks: int, k: int = 32, seed: int = 0
) -> np.ndarray:
    """Reference for tests: the C.R-A.S rule with a full distance matrix (small maps only)."""
    sig = np.asarray(significance, np.float64)
    eligible = np.flatnonzero(np.isfinite(sig))
    q = min(int(num_landmarks), eligible.size)
    rng = np.random.default_rng(seed)
    pts = np.asarray(means, np.float64)[eligible]
    s = sig[eligible]
    anchors = rng.permutation(eligible.size)
    d = np.linalg.norm(pts[anchors][:, None] - pts[None], axis=-1)
    kk = min(k, eligible.size)
    taken = np.zeros(eligible.size, bool)
    chosen: list[int] = []
    for row_d in d:
        nn = np.argsort(row_d, kind="stable")[:kk]
        best = None
        for c in nn[np.argsort(-s[nn], kind="stable")]:
            if not taken[c]:
                best = c
                break
        if best is not None:
            taken[best] = True
            chosen.append(int(best))
        if len(chosen) >= q:
            break
    if len(chosen) < q:
        rest = np.flatnonzero(~taken)
        chosen.extend(int(r) for r in rest[np.argsort(-s[rest], kind="stable")][: q - len(chosen)])
    return eligible[np.asarray(chosen, np.int64)]


@dataclass
class ViewForScoring:
    """One training view for C.R-A.S: visible [N] bool, fine_map [D, Hf, Wf], camera_fine, T_cam_world [4, 4]."""

    visible: np.ndarray | torch.Tensor
    fine_map: torch.Tensor
    camera_fine: PinholeCamera
    T_cam_world: np.ndarray


def sample_landmarks(
    means: np.ndarray,
    features: np.ndarray,
    views: Iterable[ViewForScoring],
    config: LandmarkSamplingConfig | None = None,
    cell_ids: np.ndarray | None = None,
    cell_rows: np.ndarray | None = None,
    progress: bool = False,
    num_views: int | None = None,
):
    """The whole C.R-A.S stage: score over ``views`` (consumed one at a time; a generator keeps one view's
    fine map alive at once), then select. means [N, 3], features [N, D] (the fitted Gaussian features),
    cell_ids [N] optional partition cell of each Gaussian (0 when None), cell_rows [N] optional row of each
    Gaussian in its cell's PLY (the map format's ``gaussian_ids``; the index into ``means`` when None).

    Returns (Landmarks, info): Landmarks(positions [Q, 3] f32, features [Q, D] f16, gaussian_ids [Q] int64,
    cell_ids [Q] int64, scores [Q] f32 significance) and info, a dict of counts and timings; info["indices"]
    holds the selected indices into ``means``.
    """
    cfg = config or LandmarkSamplingConfig()
    t0 = time.perf_counter()
    acc = SignificanceAccumulator(means, features, near=cfg.near)
    it = views
    if progress:
        from tqdm import tqdm

        it = tqdm(views, total=num_views, desc="C.R-A.S scores", unit="view")
    for v in it:
        acc.add_view(v.visible, v.fine_map, v.camera_fine, v.T_cam_world)
    t1 = time.perf_counter()
    lm, info = landmarks_from_scores(means, features, acc.score_sum, acc.count, cfg, cell_ids, cell_rows)
    info.update(views=int(acc.num_views), scoring_s=t1 - t0)
    return lm, info


def landmarks_from_scores(
    means: np.ndarray,
    features: np.ndarray,
    score_sum: np.ndarray,
    count: np.ndarray,
    config: LandmarkSamplingConfig | None = None,
    cell_ids: np.ndarray | None = None,
    cell_rows: np.ndarray | None = None,
):
    """The selection step of C.R-A.S over the whole map from the scores (``SignificanceAccumulator.score_sum``
    / ``count`` [N], summed over views, e.g. gathered from per-cell scoring tasks). Arguments and result as
    ``sample_landmarks`` (without its "views" and "scoring_s")."""
    from hi2gsloc_ros.map.store import Landmarks  # the map format owns the dataclass

    cfg = config or LandmarkSamplingConfig()
    count = np.asarray(count)
    with np.errstate(invalid="ignore", divide="ignore"):
        sig = np.where(count > 0, np.asarray(score_sum, np.float64) / count, np.nan).astype(np.float32)
    t1 = time.perf_counter()
    idx = select_landmarks(means, sig, cfg.num_landmarks, cfg.method, cfg.k, cfg.seed, cfg.batch_size)
    t2 = time.perf_counter()
    cells = np.zeros(len(means), np.int64) if cell_ids is None else np.asarray(cell_ids, np.int64)
    rows = np.arange(len(means), dtype=np.int64) if cell_rows is None else np.asarray(cell_rows, np.int64)
    lm = Landmarks(
        positions=np.asarray(means, np.float32)[idx],
        features=np.asarray(features)[idx].astype(np.float16),
        gaussian_ids=rows[idx],
        cell_ids=cells[idx],
        scores=sig[idx].astype(np.float32),
    )
    info = {
        "method": cfg.method,
        "requested": int(cfg.num_landmarks),
        "selected": int(idx.size),
        "eligible": int((count > 0).sum()),
        "mean_score_selected": float(np.mean(sig[idx])),
        "mean_score_eligible": float(np.nanmean(sig)),
        "selection_s": t2 - t1,
        "indices": idx,
    }
    return lm, info


__all__ = [
    "LandmarkError",
    "LandmarkSamplingConfig",
    "METHODS",
    "SignificanceAccumulator",
    "ViewForScoring",
    "landmarks_from_scores",
    "sample_landmarks",
    "select_landmarks",
    "select_landmarks_bruteforce",
]
