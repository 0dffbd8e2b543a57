"""Final photometric refinement: sub-pixel 2D-3D correspondences from optical flow between the query image and
the map's RGB render at the current pose, then PnP + RANSAC.

Size: the flow correspondences, the PnP rounds and the localizer's stage wrapper share one config and one
set of masks; the wrapper is short and lives next to what it wraps.

Why: the dense stage matches 1/8-resolution XFeat descriptors (upsampled, smooth), which floors its accuracy
at ~1-4 GSD / ~0.5-1°. The map's Gaussians also carry colour (a photometric 3DGS map), so once the pose is
within a few pixels the RGB render and the query differ by a small, smooth image motion that dense optical flow
recovers to ~0.1 px. Each render pixel with a valid rendered depth lifts to a 3D point; its flow-displaced
position is where that point appears in the query.

Pipeline of ``photometric_correspondences``:
1. Both images -> grey -> local mean/std normalisation (Gaussian window): removes exposure gain, offset, haze and
   (locally) gamma differences between the map and the query; a std floor keeps flat areas flat instead of
   amplifying noise into fake texture.
2. Flow render -> query and back (dense cv2.DISOpticalFlow, the default, or pyramidal LK on the grid points);
   the forward-backward consistency check rejects occlusions, mismatches and drift.
3. Masks: render alpha, valid depth, depth discontinuities (lifting at an edge mixes two surfaces), image
   borders on both sides, texture-less areas (min eigenvalue of the structure tensor of the normalised render).
4. Subsample on a regular grid (``grid_step`` px) to bound PnP cost.

Conventions: pixel (u, v) has its centre at (u + 0.5, v + 0.5) (PinholeCamera). Flow f at render pixel (u, v)
means "the content at render pixel (u, v) is at query pixel (u, v) + f" (OpenCV's calc(I0=render, I1=query):
I0(x) ≈ I1(x + f(x))), so query_uv = (u + 0.5, v + 0.5) + f(u, v) in the same continuous coordinates.
The lift is X_cam = K⁻¹ [u + 0.5, v + 0.5, 1] · z, X_world = inverse(T_cam_world) · X_cam.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import invert_pose, pose_errors
from hi2gsloc_ros.localize.pnp import reprojection_errors, solve_pnp_ransac
from hi2gsloc_ros.localize.result import StageEstimate
from hi2gsloc_ros.render.rasterizer import render_cloud

# render_fn(T_cam_world [4, 4]) -> (rgb [H, W, 3] float in [0, 1] or uint8, depth [H, W], alpha [H, W])
RenderFn = Callable[[np.ndarray], tuple]

_DIS_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}
FLOW_METHODS = ("dis", "lk")
_NORMALISATIONS = ("local", "clahe", "none")


class PhotometricError(ValueError):
    """Bad configuration or arrays of the wrong shape (a caller bug); bad *data* never raises."""


@dataclass
class PhotometricConfig:
    """Parameters of the photometric stage (pixels of the image the camera describes)."""

    # --- the stage in the localizer (PhotometricStage) ---
    enabled: bool = True  # run after the dense iterations (the localizer's ``photometric.enabled``)
    # A jump the flow cannot have produced from a near-correct pose means it locked onto something else: beyond
    # these limits the stage keeps the dense pose. Shift in fine-grid pixels at the scene depth (the coarser of
    # the query's and the map's fine pixels, see PhotometricStage).
    max_shift_gsd: float = 8.0
    max_deg: float = 3.0
    # --- the flow and PnP ---
    # "dis" (dense inverse search + variational refinement) or "lk" (pyramidal Lucas-Kanade on the grid points).
    # On a pure image shift LK has the tighter per-vector tail (p99 0.16-0.19 px vs 0.37-0.51 px), but against
    # maps we did not make DIS gives the better pose. From the dense pose on aukerman_80m_nadir (12 queries,
    # 2026-12-22, flow on a grid reduced up to 4x as then), median TE / AE of LK -> DIS: the map trained by
    # build_map at half resolution 0.61 -> 0.49 GSD, 0.113 -> 0.091°; a map 4x coarser 1.58 -> 1.19 GSD,
    # 0.325 -> 0.239°; the map as fine as the query 0.37 -> 0.35 GSD, 0.076 -> 0.077°. DIS costs per image, LK
    # per point (fine map 176 -> 217 ms). The tracker, on a 100 ms budget, runs LK (TrackingConfig.flow_method).
    method: str = "dis"
    dis_preset: str = "medium"
    dis_finest_scale: int = 0  # 0 = flow at full resolution (the point of this stage is sub-pixel accuracy)
    dis_patch_size: int = 8
    # stride 4 and 12 descent iterations instead of the medium preset's 3 and 25: as accurate (fine 0.35 -> 0.36
    # GSD, trained 0.49 -> 0.42 GSD, Caliterra 0.120 -> 0.096 m from the dense pose) at ~15 % less time
    dis_patch_stride: int = 4
    dis_grad_descent_iterations: int = 12
    dis_variational_iterations: int = 5
    lk_window: int = 15
    lk_levels: int = 3
    normalization: str = "local"  # "local" mean/std, "clahe", or "none"
    norm_sigma_px: float = 6.0  # Gaussian window of the local normalisation
    norm_std_floor: float = 4.0  # grey levels (0..255): below this local std a region counts as flat
    pre_blur_sigma_px: float = 0.7  # a light blur on both sides suppresses sensor noise and aliasing differences
    # Map resolution. A map's render is as blurred as its Gaussians are wide (their projected standard deviation,
    # ``gaussian_footprint_px``; a map trained at a quarter of the query's resolution renders ~2.5-4.5 px wide
    # Gaussians). The flow may run on a working grid reduced until the map's Gaussians are ``target_sigma_px``
    # wide, at most ``max_reduction`` x: cheaper (DIS costs per pixel) but less precise. Measured with DIS from
    # the dense pose (2026-12-22): on the Caliterra map trained at 256 px, 640 px queries, up to 4x 0.320 m /
    # 0.307° -> on the camera's grid 0.113 m / 0.113° (LK 0.317 m -> 0.160 m); on the 4x coarser synthetic map
    # 1.28 -> 1.07 GSD (the stage 78 -> 147 ms). The default is the camera's grid. Every pixel threshold
    # below is in working-grid pixels, the PnP threshold and converge_px in camera pixels x reduction.
    target_sigma_px: float = 1.0
    max_reduction: float = 1.0
    grid_step: int = 4  # one correspondence per grid_step x grid_step cell (camera pixels)
    # At most this many textured grid points are tracked (evenly thinned): LK's cost is per point and PnP gains
    # little beyond a few thousand correspondences with ~0.05 px noise.
    max_points: int = 2500
    border_px: int = 8  # ignore this band at the image borders (both images)
    # render pixels less covered than this are not used (their colour is divided by alpha: a pixel covered 85 %
    # still shows the surface, not a mix with the background)
    min_alpha: float = 0.85
    # Max depth change to the 8 neighbours (edges are not lifted): relative, plus depth_noise_sigmas x the
    # Gaussians' footprint in metres (overlapping Gaussians at slightly different depths make the rendered depth
    # of a valid surface noisy by about their size; a fixed relative step drops most of a coarse map's surface).
    max_depth_step: float = 0.02
    depth_noise_sigmas: float = 3.0
    # min eigenvalue of the structure tensor of the normalised render (3x3 window), for a render as sharp as the
    # working grid (lowered by 1/blur² for a blurrier map, see photometric_correspondences)
    min_eig: float = 0.02
    fb_max_px: float = 0.3  # forward-backward consistency threshold
    max_flow_px: float = 40.0  # flows beyond this are not trusted (the stage assumes a near-correct pose)
    # Enough evidence: at least min_matches flow vectors / min_inliers PnP inliers, lowered in proportion to the
    # grid points a smaller (reduced) working grid has against a 320x240 one (4800 points at grid_step 4), never
    # below min_count_floor.
    min_matches: int = 30
    min_count_floor: int = 12
    pnp_threshold_px: float = 2.0
    pnp_max_iterations: int = 10_000
    pnp_min_iterations: int = 20  # flow matches are ~100 % inliers (see DenseConfig.ransac_min_iterations)
    pnp_confidence: float = 0.9999
    pnp_backend: str = "auto"
    min_inliers: int = 30
    max_iterations: int = 2  # render -> flow -> PnP rounds (rounds after the first need render_fn)
    converge_px: float = 0.05  # stop when the pose moved the inlier points by less than this (mean, px)
    # Converge or refuse: a last round that still moved the points by more than this (mean, px x reduction) and
    # by more than half the round before it did not contract towards a fixed point: the flow does not agree
    # with itself from one render to the next (a wrong lock, a map that does not render what the pose sees), and
    # the stage gives no pose rather than one that may have walked away from its start.
    max_final_move_px: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in FLOW_METHODS:
            raise PhotometricError(f"PhotometricConfig.method must be one of {FLOW_METHODS}, got {self.method!r}")
        if self.dis_preset not in _DIS_PRESETS:
            raise PhotometricError(f"PhotometricConfig.dis_preset must be one of {tuple(_DIS_PRESETS)}, "
                                   f"got {self.dis_preset!r}")
        if self.normalization not in _NORMALISATIONS:
            raise PhotometricError(f"PhotometricConfig.normalization must be one of {_NORMALISATIONS}, "
                                   f"got {self.normalization!r}")
        for name in ("grid_step", "max_iterations", "lk_window", "lk_levels", "max_points"):
            if int(getattr(self, name)) < 1:
                raise PhotometricError(f"PhotometricConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("fb_max_px", "pnp_threshold_px", "norm_sigma_px", "max_flow_px", "target_sigma_px",
                     "max_reduction", "max_final_move_px"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise PhotometricError(f"PhotometricConfig.{name} must be finite and > 0, got {v}")
        if self.max_reduction < 1:
            raise PhotometricError(f"PhotometricConfig.max_reduction must be >= 1, got {self.max_reduction}")


@dataclass
class PhotometricMatches:
    """Correspondences of one render/query pair.

    query_uv [M, 2] float64 query pixels (centre convention +0.5); render_uv [M, 2] the render pixels they come
    from; points3d [M, 3] float64 world points; weights [M] float64 in (0, 1] (1 = perfect forward-backward
    agreement on strong texture). stats: flow statistics (median / p90 flow and fb error over the kept points,
    counts after each mask). reason: why there are (next to) no matches; empty when fine.
    """

    query_uv: np.ndarray
    render_uv: np.ndarray
    points3d: np.ndarray
    weights: np.ndarray
    stats: dict = field(default_factory=dict)
    reason: str = ""

    def __len__(self) -> int:
        return int(self.query_uv.shape[0])


def _empty(reason: str, stats: dict | None = None) -> PhotometricMatches:
    z2 = np.zeros((0, 2))
    return PhotometricMatches(z2, z2.copy(), np.zeros((0, 3)), np.zeros(0), dict(stats or {}), reason)


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor from the rasterizer
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _grey(img: np.ndarray) -> np.ndarray:
    """[H, W, 3] or [H, W] uint8 / float in [0, 1] -> grey [H, W] float32 in 0..255."""
    import cv2

    a = np.asarray(img)
    f: np.ndarray  # float32 [H, W] or [H, W, 3]; cv2 returns its own array type
    if a.dtype == np.uint8:
        f = a.astype(np.float32)
    else:
        f = np.clip(np.nan_to_num(a.astype(np.float32)), 0.0, 1.0) * 255.0
    if f.ndim == 3:
        f = cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)
    return f


def normalize_image(grey: np.ndarray, config: PhotometricConfig, valid: np.ndarray | None = None) -> np.ndarray:
    """grey [H, W] float32 0..255 -> [H, W] float32, photometrically normalised (zero local mean, unit local
    std, clipped to ±4). ``valid`` [H, W] bool: where the image has content; the statistics are taken over it
    only (normalised convolution) so background does not bleed into the border of the content."""
    import cv2

    g: np.ndarray = grey.astype(np.float32)  # cv2 returns its own array type
    if config.pre_blur_sigma_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), config.pre_blur_sigma_px)
    if config.normalization == "none":
        return (g - 128.0) / 64.0
    if config.normalization == "clahe":
        clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8))
        return (clahe.apply(np.clip(g, 0, 255).astype(np.uint8)).astype(np.float32) - 128.0) / 64.0
    s = float(config.norm_sigma_px)
    if valid is None:
        mu = cv2.GaussianBlur(g, (0, 0), s)
        m2 = cv2.GaussianBlur(g * g, (0, 0), s)
    else:
        w = valid.astype(np.float32)
        ws = np.maximum(cv2.GaussianBlur(w, (0, 0), s), 1e-3)
        mu = cv2.GaussianBlur(g * w, (0, 0), s) / ws
        m2 = cv2.GaussianBlur(g * g * w, (0, 0), s) / ws
    var = np.maximum(m2 - mu * mu, 0.0)
    n = (g - mu) / np.sqrt(var + config.norm_std_floor ** 2)
    if valid is not None:
        n = np.where(valid, n, 0.0)
    return np.clip(n, -4.0, 4.0).astype(np.float32)


def _to_u8(n: np.ndarray) -> np.ndarray:
    # DIS and LK take 8-bit images: ±4 normalised units -> 0..255 (32 grey levels per unit std keeps the
    # quantisation step far below the texture contrast).
    return np.clip(np.round(128.0 + 31.0 * n), 0, 255).astype(np.uint8)


def _dis(config: PhotometricConfig):
    import cv2

    d = cv2.DISOpticalFlow_create(_DIS_PRESETS[config.dis_preset])  # type: ignore[attr-defined]  # not in cv2's stubs
    d.setFinestScale(int(config.dis_finest_scale))
    d.setPatchSize(int(config.dis_patch_size))
    d.setPatchStride(int(config.dis_patch_stride))
    d.setGradientDescentIterations(int(config.dis_grad_descent_iterations))
    d.setVariationalRefinementIterations(int(config.dis_variational_iterations))
    d.setUseMeanNormalization(True)
    d.setUseSpatialPropagation(True)
    return d


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample img [H, W, C] at float array-index coordinates x, y [M] (index = pixel centre) -> [M, C]."""
    import cv2

    mx = x.astype(np.float32).reshape(-1, 1)
    my = y.astype(np.float32).reshape(-1, 1)
    out = cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(x), -1)


def _depth_ok(depth: np.ndarray, max_step: float, noise_m: float = 0.0) -> np.ndarray:
    """[H, W] True where depth is finite, > 0 and within max_step (relative) + noise_m (metres) of its 8
    neighbours."""
    import cv2

    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    # 3x3 max - min (grey dilation / erosion): one pass each instead of eight shifted comparisons. Border
    # pixels see a replicated border, and a 0 (nothing rendered) neighbour makes the min 0, so it is rejected.
    lo = cv2.erode(d, k, borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(d, k, borderType=cv2.BORDER_REPLICATE)
    return (lo > 0) & ((hi - lo) <= max_step * d + noise_m)


def gaussian_footprint_px(cloud, camera: PinholeCamera, T_cam_world: np.ndarray, max_samples: int = 20000) -> float:
    """Median projected standard deviation [camera px] of the map's Gaussians in view: sqrt of the product of
    each Gaussian's two largest axis scales (a flat surface Gaussian's in-surface size) x fx / z, over Gaussians
    in front of the camera, inside the image and at least half opaque (evenly thinned to ``max_samples``).
    0.0 when none qualifies (the caller then aligns at the camera's resolution)."""
    n = len(cloud)
    if n == 0:
        return 0.0
    pick = np.arange(n) if n <= max_samples else np.linspace(0, n - 1, max_samples).astype(int)
    T = np.asarray(T_cam_world, dtype=np.float64)
    Xc = cloud.means[pick].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    z = Xc[:, 2]
    front = z > 1e-3
    u = camera.fx * Xc[:, 0] / np.where(front, z, 1.0) + camera.cx
    v = camera.fy * Xc[:, 1] / np.where(front, z, 1.0) + camera.cy
    sc = np.sort(np.exp(cloud.log_scales[pick]), axis=1)  # the sample's only: a whole map's exp is ~5 ms a call
    keep = front & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height) & (cloud.opacity_logits[pick] >= 0)
    if not keep.any():
        return 0.0
    size = np.sqrt(sc[keep, 1] * sc[keep, 2])
    return float(np.median(size * camera.fx / z[keep]))


def working_reduction(map_sigma_px: float, config: PhotometricConfig) -> float:
    """How much coarser than the camera's grid the flow runs: the map's Gaussians (``map_sigma_px`` wide in camera
    pixels) become ``target_sigma_px`` wide, within [1, max_reduction]; 1 below a 15 % reduction (not worth the
    resampling)."""
    f = float(np.clip(map_sigma_px / config.target_sigma_px, 1.0, config.max_reduction))
    return 1.0 if f < 1.15 else f


def min_counts(grid_points: int, config: PhotometricConfig) -> tuple[int, int]:
    """(min matches, min inliers) for a working grid with ``grid_points`` candidate points (see the config)."""
    share = min(1.0, grid_points / _REFERENCE_GRID_POINTS)
    lo = int(config.min_count_floor)
    return (max(lo, min(int(config.min_matches), round(config.min_matches * share))),
            max(lo, min(int(config.min_inliers), round(config.min_inliers * share))))


_REFERENCE_GRID_POINTS = 4800  # a 320x240 grid at grid_step 4


def photometric_correspondences(
    query_rgb: np.ndarray,
    rendered_rgb,
    rendered_depth,
    rendered_alpha,
    camera: PinholeCamera,
    T_cam_world: np.ndarray,
    config: PhotometricConfig | None = None,
    query_valid: np.ndarray | None = None,
    map_sigma_px: float = 0.0,
) -> PhotometricMatches:
    """2D-3D correspondences from optical flow between the map render and the query.

    query_rgb [H, W, 3] uint8 (or [H, W] grey); rendered_rgb [H, W, 3] float in [0, 1] or uint8 (numpy or
    torch); rendered_depth [H, W] camera z (0 / non-finite = nothing rendered); rendered_alpha [H, W];
    camera: the PinholeCamera of both images (H = camera.height, W = camera.width); T_cam_world [4, 4]: the
    pose the render was made at. query_valid [H, W] bool | None: False where the query has no content
    (undistortion fill). map_sigma_px: the map's Gaussians' projected size in camera pixels
    (``gaussian_footprint_px``; 0 = unknown: the flow runs at the camera's resolution). -> PhotometricMatches
    (no exception for bad data: an empty result with a reason); its stats carry the working "reduction" and the
    count thresholds "min_matches" / "min_inliers" that fit its grid.
    Raises PhotometricError only for arrays whose shape does not fit the camera.
    """
    import cv2

    cfg = config or PhotometricConfig()
    H, W = int(camera.height), int(camera.width)
    q = np.asarray(query_rgb)
    rgb = _to_numpy(rendered_rgb)
    depth = _to_numpy(rendered_depth).astype(np.float64)
    alpha = _to_numpy(rendered_alpha).astype(np.float32)
    for name, a, nd in (("query_rgb", q, None), ("rendered_rgb", rgb, None), ("rendered_depth", depth, 2),
                        ("rendered_alpha", alpha, 2)):
        if a.shape[:2] != (H, W) or (nd is not None and a.ndim != nd):
            raise PhotometricError(f"{name} has shape {list(a.shape)}, camera is {W}x{H}")
    T = np.asarray(T_cam_world, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return _empty("render pose is not a finite 4x4 matrix")
    sigma = float(map_sigma_px) if math.isfinite(map_sigma_px) and map_sigma_px > 0 else 0.0
    red = working_reduction(sigma, cfg)
    Hw, Ww = max(8, round(H / red)), max(8, round(W / red))
    sx, sy = W / Ww, H / Hw  # camera pixels per working pixel (continuous coordinates scale by these)
    stats: dict = {"reduction": red, "map_sigma_px": sigma}

    # --- masks on the render side (camera grid, then the working grid) --------------------------------------
    covered = np.nan_to_num(alpha) >= cfg.min_alpha
    zmed = float(np.median(depth[covered & np.isfinite(depth) & (depth > 0)])) if covered.any() else 0.0
    noise_m = cfg.depth_noise_sigmas * sigma * zmed / camera.fx  # the Gaussians' footprint in metres
    valid_r = covered & _depth_ok(depth, cfg.max_depth_step, noise_m)
    stats["render_valid_fraction"] = float(valid_r.mean())
    if not valid_r.any():
        return _empty(f"render is empty: no pixel with alpha >= {cfg.min_alpha:.2f} and a valid depth", stats)

    gq: np.ndarray = _grey(q)  # cv2 returns its own array type
    # The render's colour is premultiplied by its alpha (nothing behind the map): where coarse or trained
    # Gaussians leave the cover a little below 1 between them, dividing by alpha restores the surface's colour
    # instead of printing the gaps as dark texture.
    gr: np.ndarray = np.where(covered, _grey(rgb) / np.maximum(np.nan_to_num(alpha), cfg.min_alpha),
                              0.0).astype(np.float32)
    qvalid = None if query_valid is None else np.asarray(query_valid, bool)
    if red > 1.0:
        # Both to the working grid (area averaging: no aliasing). The query is not blurred to the map's blur
        # first: a sharp query against the blurred render gave the better pose (Caliterra from the SfM pose at
        # a 2x grid: 0.144 m vs 0.183 m blurred; on the camera's grid 0.136 m vs 0.247 m).
        gq = cv2.resize(gq, (Ww, Hw), interpolation=cv2.INTER_AREA)
        gr = cv2.resize(gr, (Ww, Hw), interpolation=cv2.INTER_AREA)
        # a working pixel is valid when every camera pixel it covers is (min over its footprint)
        valid_r = cv2.resize(valid_r.astype(np.float32), (Ww, Hw), interpolation=cv2.INTER_AREA) > 0.999
        covered = cv2.resize(covered.astype(np.float32), (Ww, Hw), interpolation=cv2.INTER_AREA) > 0.999
        if qvalid is not None:
            qvalid = cv2.resize(qvalid.astype(np.float32), (Ww, Hw), interpolation=cv2.INTER_AREA) > 0.999
    b = max(2, round(cfg.border_px / red))
    inner = np.zeros((Hw, Ww), bool)
    inner[b:Hw - b, b:Ww - b] = True
    nq = normalize_image(gq, cfg, qvalid)
    nr = normalize_image(gr, cfg, covered)
    # Texture: the min eigenvalue of the structure tensor of the normalised render, so "textured" means the
    # same thing in a dark and in a bright region; flat areas stay at ~0 thanks to the std floor.
    eig = cv2.cornerMinEigenVal(nr, 3, ksize=3)
    # Judged at the map's resolution: the structure tensor of a render blurred by the map's Gaussians (sigma / red
    # working pixels) is ~1/blur² weaker, and a 4x coarser map on the camera's grid kept 200 of ~1000 points (the
    # 40 m test scene) with the fixed threshold.
    blur = max(1.0, sigma / red / cfg.target_sigma_px)
    min_eig = cfg.min_eig / blur ** 2
    textured = eig >= min_eig

    # --- grid of candidate render pixels (working grid) ------------------------------------------------------
    s = max(1, round(cfg.grid_step / red))  # grid_step camera pixels apart, on whichever grid the flow runs
    vv, uu = np.mgrid[s // 2:Hw:s, s // 2:Ww:s]
    uu, vv = uu.ravel(), vv.ravel()
    stats["min_matches"], stats["min_inliers"] = min_counts(int(uu.size), cfg)
    cand = valid_r[vv, uu] & inner[vv, uu]
    stats["grid_points"] = int(uu.size)
    stats["after_render_mask"] = int(cand.sum())
    cand &= textured[vv, uu]
    stats["after_texture"] = int(cand.sum())
    if cand.sum() < 4:
        return _empty(f"render is texture-less: {int(cand.sum())} textured grid points", stats)
    uu, vv = uu[cand], vv[cand]
    if len(uu) > cfg.max_points:  # thin evenly in row-major order, which keeps the spatial spread
        pick = np.unique(np.linspace(0, len(uu) - 1, int(cfg.max_points)).round().astype(int))
        uu, vv = uu[pick], vv[pick]
    stats["tracked"] = int(len(uu))
    eig_c = eig[vv, uu]

    # --- flow render -> query, with a forward-backward check (working grid) ----------------------------------
    ir, iq = _to_u8(nr), _to_u8(nq)
    if cfg.method == "dis":
        dis = _dis(cfg)
        fwd = dis.calc(ir, iq, None)  # I_render(x) ≈ I_query(x + fwd(x))
        bwd = dis.calc(iq, ir, None)  # I_query(y) ≈ I_render(y + bwd(y))
        f = fwd[vv, uu].astype(np.float64)
        xq = uu + f[:, 0]
        yq = vv + f[:, 1]
        bb = _bilinear(bwd, xq, yq).astype(np.float64)
        fb = np.hypot(f[:, 0] + bb[:, 0], f[:, 1] + bb[:, 1])
        tracked = np.ones(len(uu), bool)
    else:
        p0 = np.stack([uu, vv], 1).astype(np.float32).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        win = (int(cfg.lk_window), int(cfg.lk_window))
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(ir, iq, p0, None, winSize=win, maxLevel=int(cfg.lk_levels), criteria=crit)
        p2, st2, _ = cv2.calcOpticalFlowPyrLK(iq, ir, p1, None, winSize=win, maxLevel=int(cfg.lk_levels), criteria=crit)
        p1 = p1.reshape(-1, 2).astype(np.float64)
        p2 = p2.reshape(-1, 2).astype(np.float64)
        tracked = (st1.ravel() == 1) & (st2.ravel() == 1)
        f = p1 - np.stack([uu, vv], 1)
        xq, yq = p1[:, 0], p1[:, 1]
        fb = np.hypot(p2[:, 0] - uu, p2[:, 1] - vv)
    mag = np.hypot(f[:, 0], f[:, 1])
    keep = tracked & np.isfinite(fb) & (fb <= cfg.fb_max_px) & (mag <= cfg.max_flow_px / red)
    stats["after_fb"] = int(keep.sum())
    # Query side: inside the image away from the border, and on query content.
    keep &= (xq >= b) & (xq <= Ww - 1 - b) & (yq >= b) & (yq <= Hw - 1 - b)
    if qvalid is not None:
        xi = np.clip(np.round(xq), 0, Ww - 1).astype(int)
        yi = np.clip(np.round(yq), 0, Hw - 1).astype(int)
        keep &= qvalid[yi, xi]
    stats["after_query_mask"] = int(keep.sum())
    if keep.sum() < 4:
        reason = f"only {int(keep.sum())} consistent flow vectors (of {len(uu)} textured grid points)"
        return _empty(reason, stats)
    uu, vv, f, fb, eig_c = uu[keep], vv[keep], f[keep], fb[keep], eig_c[keep]
    mag = mag[keep]
    stats.update(
        flow_median_px=float(np.median(mag)), flow_p90_px=float(np.percentile(mag, 90)),
        fb_median_px=float(np.median(fb)), fb_p90_px=float(np.percentile(fb, 90)),
    )

    # --- lift the render pixels -------------------------------------------------------------------------------
    # working pixel centres in the project's continuous coordinates, scaled to the camera's grid
    ur = (uu + 0.5) * sx
    vr = (vv + 0.5) * sy
    z = depth[np.clip(vr.astype(int), 0, H - 1), np.clip(ur.astype(int), 0, W - 1)]  # the camera pixel it lies in
    Xc = np.stack([(ur - camera.cx) / camera.fx * z, (vr - camera.cy) / camera.fy * z, z], axis=1)
    T_wc = invert_pose(T)
    p3 = Xc @ T_wc[:3, :3].T + T_wc[:3, 3]
    query_uv = np.stack([ur + f[:, 0] * sx, vr + f[:, 1] * sy], axis=1)
    render_uv = np.stack([ur, vr], axis=1)
    # Weight: forward-backward agreement times texture strength (saturating), both in (0, 1].
    w = (1.0 / (1.0 + (fb / (0.5 * cfg.fb_max_px)) ** 2)) * (eig_c / (eig_c + min_eig))
    ok = np.isfinite(z) & (z > 0)
    return PhotometricMatches(query_uv[ok], render_uv[ok], p3[ok], w[ok], stats)


def _mean_motion_px(T_a: np.ndarray, T_b: np.ndarray, p3: np.ndarray, camera: PinholeCamera) -> float:
    """Mean image displacement [px] of points p3 [N, 3] between poses T_a and T_b."""
    if len(p3) == 0:
        return float("inf")
    ua = _project(T_a, p3, camera)
    ub = _project(T_b, p3, camera)
    return float(np.mean(np.hypot(ua[:, 0] - ub[:, 0], ua[:, 1] - ub[:, 1])))


def _project(T: np.ndarray, p3: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    Xc = p3 @ T[:3, :3].T + T[:3, 3]
    z = np.maximum(Xc[:, 2], 1e-9)
    return np.stack([camera.fx * Xc[:, 0] / z + camera.cx, camera.fy * Xc[:, 1] / z + camera.cy], axis=1)


def refine_pose_photometric(
    query_rgb: np.ndarray,
    camera: PinholeCamera,
    T_init: np.ndarray,
    *,
    rendered: tuple | None = None,
    render_fn: RenderFn | None = None,
    config: PhotometricConfig | None = None,
    query_valid: np.ndarray | None = None,
    name: str = "photometric",
    deadline_s: float | None = None,
) -> tuple[StageEstimate, dict]:
    """Refine T_init [4, 4] (world-to-camera) by flow against the map's RGB render, PnP + RANSAC on the result.

    query_rgb [H, W, 3] uint8 on ``camera``'s grid. rendered: (rgb, depth, alpha[, map_sigma_px]) rendered at
    T_init on the same grid; or render_fn(T) -> the same tuple, called at T_init and again after each pose update
    (up to config.max_iterations rounds; without render_fn only one round is possible). map_sigma_px: the map's
    Gaussians' size in the view (``gaussian_footprint_px``; absent = align at the camera's resolution).
    query_valid [H, W] bool | None. With several rounds the stage converges or refuses: a last round that still
    moves the points by more than ``max_final_move_px`` gives no pose. deadline_s: a ``time.perf_counter()`` time;
    a round after the first starts only when another round as long as the first ends before it (the first round
    always runs; info["stopped_by_deadline"] says whether rounds were left out).

    -> (StageEstimate(name, T or None, num_matches, num_inliers, reason), info). T is None (with the reason)
    when the first round finds no pose; a failure in a later round keeps the previous round's pose and says so
    in the reason. info: "rounds" (per-round stats), "inlier_points2d" [M, 2] / "inlier_points3d" [M, 3] of the
    final round (for covariance / gate), "rms_reproj_px", "delta_t_m" / "delta_deg" (final vs T_init),
    "timings_ms". Never raises for bad data (render errors become a reason).
    """
    cfg = config or PhotometricConfig()
    t_start = time.perf_counter()
    info: dict = {"rounds": [], "timings_ms": {}}
    T0 = np.asarray(T_init, dtype=np.float64)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        return StageEstimate(name, None, 0, 0, "initial pose is not a finite 4x4 matrix"), info
    if rendered is None and render_fn is None:
        raise PhotometricError("refine_pose_photometric needs rendered=(rgb, depth, alpha) or render_fn")
    T = T0
    best: StageEstimate | None = None
    rounds = int(cfg.max_iterations) if render_fn is not None else 1
    for k in range(rounds):
        rinfo: dict = {}
        tr = time.perf_counter()
        if k > 0 and deadline_s is not None and tr + (tr - t_start) / k > deadline_s:
            info["stopped_by_deadline"] = True
            break
        try:
            if k == 0 and rendered is not None:
                img = rendered
            else:
                # rendered or render_fn is given (checked above), and later rounds run only with render_fn
                assert render_fn is not None
                img = render_fn(T)
        except (ValueError, RuntimeError) as e:  # a render failure ends refinement, not the process
            img = None
            rinfo["reason"] = f"render failed: {type(e).__name__}: {e}"
        rinfo["render_ms"] = (time.perf_counter() - tr) * 1e3
        if img is None:
            reason = rinfo.get("reason", "render returned nothing")
            info["rounds"].append(rinfo)
            if best is None:
                return StageEstimate(name, None, 0, 0, reason), _finish(info, t_start, T0, None)
            best.reason = f"round {k + 1}: {reason}; kept round {k}"
            break
        tf = time.perf_counter()
        sigma = float(img[3]) if len(img) > 3 and img[3] is not None else 0.0
        m = photometric_correspondences(query_rgb, img[0], img[1], img[2], camera, T, cfg, query_valid, sigma)
        rinfo["flow_ms"] = (time.perf_counter() - tf) * 1e3
        rinfo.update(m.stats)
        rinfo["num_matches"] = len(m)
        red = float(m.stats.get("reduction", 1.0))
        min_m = int(m.stats.get("min_matches", cfg.min_matches))
        min_i = int(m.stats.get("min_inliers", cfg.min_inliers))
        fail = ""
        pnp = None
        if len(m) < min_m:
            fail = m.reason or f"only {len(m)} photometric matches < {min_m}"
        else:
            tp = time.perf_counter()
            pnp = solve_pnp_ransac(m.query_uv, m.points3d, camera, cfg.pnp_threshold_px * red,
                                   cfg.pnp_max_iterations, cfg.pnp_min_iterations, cfg.pnp_confidence,
                                   cfg.pnp_backend, cfg.seed)
            rinfo["pnp_ms"] = (time.perf_counter() - tp) * 1e3
            if not pnp.success:
                fail = pnp.reason
            elif pnp.num_inliers < min_i:
                fail = f"{pnp.num_inliers} photometric inliers < {min_i}"
        if fail:
            rinfo["reason"] = fail
            info["rounds"].append(rinfo)
            if best is None:
                return StageEstimate(name, None, len(m), 0 if pnp is None else pnp.num_inliers, fail), \
                    _finish(info, t_start, T0, None)
            best.reason = f"round {k + 1}: {fail}; kept round {k}"
            break
        assert pnp is not None and pnp.T_cam_world is not None  # no failure: the PnP ran and found a pose
        p2, p3 = m.query_uv[pnp.inliers], m.points3d[pnp.inliers]
        err = reprojection_errors(pnp.T_cam_world, p2, p3, camera)
        moved = _mean_motion_px(T, pnp.T_cam_world, p3, camera)
        rinfo.update(num_inliers=pnp.num_inliers, rms_reproj_px=float(np.sqrt(np.mean(err ** 2))), moved_px=moved)
        info["rounds"].append(rinfo)
        T = pnp.T_cam_world
        best = StageEstimate(name, T.copy(), len(m), pnp.num_inliers)
        info["inlier_points2d"], info["inlier_points3d"] = p2, p3
        info["inlier_weights"] = m.weights[pnp.inliers]
        info["rms_reproj_px"] = rinfo["rms_reproj_px"]
        # Converged: re-rendering would move the points by less than the flow's own noise.
        if moved < cfg.converge_px * red:
            break
    # max_iterations >= 1 (PhotometricConfig checks it) and every round returns, breaks with best set, or sets it
    assert best is not None
    moves = [r["moved_px"] for r in info["rounds"] if "moved_px" in r]
    if len(moves) >= 2 and len(moves) == len(info["rounds"]):
        limit = cfg.max_final_move_px * float(info["rounds"][-1].get("reduction", 1.0))
        if moves[-1] > limit and moves[-1] > 0.5 * moves[-2]:
            why = (f"did not converge: round {len(moves)} moved the points {moves[-1]:.2f} px (> {limit:.2f} px and "
                   f"> half of round {len(moves) - 1}'s {moves[-2]:.2f} px)")
            return StageEstimate(name, None, best.num_matches, best.num_inliers, why), _finish(info, t_start, T0, None)
    return best, _finish(info, t_start, T0, best.T_cam_world)


def _finish(info: dict, t_start: float, T0: np.ndarray, T: np.ndarray | None) -> dict:
    info["timings_ms"]["total"] = (time.perf_counter() - t_start) * 1e3
    if T is not None:
        dt, dr = pose_errors(T, T0)
        info["delta_t_m"], info["delta_deg"] = dt, dr
    return info


class PhotometricStage:
    """The photometric stage of the localizer: ``refine_pose_photometric`` against the map's RGB render at the
    fine grid, with a jump limit (a jump the flow cannot have produced from a near-correct pose means it locked
    onto something else; the stage then gives no pose and the caller keeps the dense pose).

    map_store: anything with ``gaussians_for_view(camera, T_cam_world)``; gsd_fn(T_cam_world, camera) -> metres
    per fine pixel at the scene below the camera (the jump limit is in those pixels).
    """

    def __init__(self, map_store, config: PhotometricConfig, render_backend: str, device,
                 gsd_fn: Callable[[np.ndarray, PinholeCamera], float]) -> None:
        self.map_store = map_store
        self.config = config
        self.render_backend = render_backend
        self.device = device
        self.gsd_fn = gsd_fn

    def run(self, image_fine: np.ndarray, camera: PinholeCamera, T_cam_world: np.ndarray,
            query_valid: np.ndarray | None = None, *, overrides: dict | None = None,
            max_shift_m: float | None = None, max_deg: float | None = None, coverage_out: list | None = None,
            deadline_s: float | None = None) -> tuple[StageEstimate, np.ndarray | None, np.ndarray | None]:
        """image_fine [Hf, Wf, 3] uint8 on the fine grid of ``camera``. -> (StageEstimate "photometric",
        inlier 2D [M, 2], 3D [M, 3]); the estimate has no pose (and a reason) when it fails or jumps too far.

        The tracker overrides some settings (``overrides``: PhotometricConfig fields, e.g. rounds and points) and
        the jump limits (``max_shift_m``, ``max_deg``: what the motion since the last pose allows);
        ``coverage_out``: gets the share of pixels the first render covers (alpha > 0.5) appended; ``deadline_s``:
        see ``refine_pose_photometric``."""
        cfg = self.config
        if overrides:
            cfg = dataclasses.replace(cfg, **overrides)
        footprint: list[float] = []

        def render_rgb(T):
            cloud = self.map_store.gaussians_for_view(camera, T)
            if cloud is None or len(cloud) == 0:
                if coverage_out is not None and not coverage_out:
                    coverage_out.append(0.0)
                raise ValueError("no map Gaussians in view")
            out = render_cloud(cloud, camera, T, with_rgb=True, with_features=False, device=self.device,
                               backend=self.render_backend)
            alpha = out.alpha.cpu().numpy()
            if coverage_out is not None and not coverage_out:
                coverage_out.append(float((alpha > 0.5).mean()))
            assert out.rgb is not None and out.depth is not None  # with_rgb=True; depth is render's default
            if not footprint:  # the map's resolution in this view, once per query (the pose changes by pixels)
                footprint.append(gaussian_footprint_px(cloud, camera, T))
            return out.rgb.cpu().numpy(), out.depth.cpu().numpy(), alpha, footprint[0]

        try:
            st, info = refine_pose_photometric(image_fine, camera, T_cam_world, render_fn=render_rgb, config=cfg,
                                               query_valid=query_valid, deadline_s=deadline_s)
        except (ValueError, RuntimeError, PhotometricError) as e:  # never let this stage end the query
            return StageEstimate("photometric", None, 0, 0, f"{type(e).__name__}: {e}"), None, None
        if st.T_cam_world is None:
            return st, None, None
        limit_m = cfg.max_shift_gsd * self.gsd_fn(T_cam_world, camera) if max_shift_m is None else max_shift_m
        limit_deg = cfg.max_deg if max_deg is None else max_deg
        if info["delta_t_m"] > limit_m or info["delta_deg"] > limit_deg:
            return StageEstimate("photometric", None, st.num_matches, st.num_inliers,
                                 f"photometric moved {info['delta_t_m']:.2f} m / {info['delta_deg']:.2f} deg "
                                 f"(limits {limit_m:.2f} m / {limit_deg:.2f} deg): kept the previous pose",
                                 disagrees=True), None, None
        return st, info["inlier_points2d"], info["inlier_points3d"]
