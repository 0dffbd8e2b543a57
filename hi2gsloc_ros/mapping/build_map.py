"""Build a feature Gaussian map from an existing RGB 3DGS (Inria PLY) + its COLMAP model + the training images.

Size: the build's input validation, the stage sequence and the atomic write of the map directory; each
stage's algorithm lives in its own module.

Stages (each a module of its own; this file only chains them and writes the map directory, DESIGN.md §4):

1. validate   every input before any long work (PLY readable, COLMAP model non-empty with supported cameras,
              an image file for every registered image, output folder free unless ``force``)
2. train      without --gaussians: one model, or per cell (a task each) and merged (``mapping.partition``)
3. views      per training image (a task each, ``build_tasks.extract_view_task``): undistort to pinhole with its
              real K, dense features (``localize.features``) -> the view's float16 fine map in the build folder
4. partition  m x n cells over the ground plane (x, y of the ENU map frame) of the Gaussian means
5. fit        per cell (a task each, ``build_tasks.fit_cell_task``): renders of the cell's Gaussians at the fine
              grid for blend weights + visibility (``render.rasterizer``), the cell's least-squares feature fit
              (``mapping.feature_fitting``) and its C.R-A.S scores (``mapping.landmarks``)
6. landmarks  C.R-A.S selection over the whole map from the cells' scores
7. detector   L-G.D trained on the views' fine maps -> targets at the visible landmarks' projections
8. evaluate   mean cosine of rendered vs. extracted fine features on a few training views (and held-out views)
9. write      through ``MapWriter`` (temporary sibling folder, renamed at the end: never a half-written map)

The tasks run on an executor (``mapping.executor``: this process, a local process pool, or Ray); what they
exchange are files in the build folder ``.<out>.build`` beside the output (removed when the build ends), so the
executors run the same code on the same inputs. A cell is fitted on its own Gaussians (rendered without the other
cells): its normal matrix is bounded by the cell, not the map; with one cell this is the whole-map fit.

Memory: per view only a packed visibility bit-set (N/8 bytes) is kept across stages. The views' fine feature maps
are read from their files, and kept in memory up to ``feature_cache_bytes``.

``build_map(BuildConfig(...))`` is what the CLI (``cli/build_map.py``), the demo and the tests call.
"""

from __future__ import annotations

import datetime as _dt
import functools
import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from hi2gsloc_ros import __version__
from hi2gsloc_ros.geometry.camera import CameraModelError, PinholeCamera
from hi2gsloc_ros.localize.detector import detect_keypoints
from hi2gsloc_ros.localize.features import EXTRACTORS, FeatureExtractorError
from hi2gsloc_ros.map.gaussians import GaussianCloud, GaussianFormatError, read_ply, write_ply
from hi2gsloc_ros.map.store import MapWriter
from hi2gsloc_ros.mapping.build_tasks import (
    BuildError,
    CellFitTask,
    FitViewRef,
    ViewTask,
    _View,
    cached_extractor,
    extract_view,
    extract_view_task,
    fit_cell_task,
    load_fine_map,
    load_undistorted,
)
from hi2gsloc_ros.mapping.detector_training import DetectorTrainConfig, keypoint_recall, landmark_target, train_detector
from hi2gsloc_ros.mapping.executor import EXECUTORS, Executor, ExecutorError, create_executor
from hi2gsloc_ros.mapping.feature_fitting import FeatureFitConfig, render_weights, rendered_feature_cosine
from hi2gsloc_ros.mapping.landmarks import METHODS, LandmarkSamplingConfig, landmarks_from_scores

log = logging.getLogger(__name__)
TOOL = "hi2gsloc-build-map"


@dataclass
class BuildConfig:
    """Everything a build needs. Paths are required; the rest has defaults (DESIGN.md §3 CLI options).

    ``feature_fit`` / ``landmarks`` / ``detector`` are overrides merged into the stage configs' defaults
    (``FeatureFitConfig``, ``LandmarkSamplingConfig``, ``DetectorTrainConfig``), hloc style.
    """

    colmap: Path
    images: Path
    out: Path
    gaussians: Path | None = None
    extractor: str = "xfeat"
    fine_long_edge: int = 640
    num_landmarks: int = 16384
    landmark_sampling: str = "cras"
    # Extract every view's features as seen north-up (features.heading_rotation_deg); recorded in the manifest
    # (extractor.canonical_heading) so the localizer does the same. False = as the images are (ablation).
    canonical_heading: bool = True
    detector_iterations: int = 300
    partition_grid: tuple[int, int] = (1, 1)
    device: str = "cpu"
    seed: int = 0
    force: bool = False
    geo_origin: tuple[float, float, float] | None = None  # latitude, longitude, altitude of the map origin
    render_backend: str = "auto"
    feature_fit: dict = field(default_factory=dict)
    landmarks: dict = field(default_factory=dict)
    detector: dict = field(default_factory=dict)
    holdout_every: int = 0  # > 0: every k-th image (by name) is kept out of the build and only used to evaluate
    eval_views: int = 3  # training views re-rendered to report the fit
    feature_cache_bytes: int = 1 << 30
    progress: bool = True
    command: str | None = None  # the command line, recorded in built_by
    # Training the Gaussians from the images when no --gaussians PLY is given (mapping/train_gaussians.py).
    train_iterations: int = 600
    train_long_edge: int = 256  # training resolution (long image edge, px)
    train_workers: int = 1  # older name of ``workers`` (used when workers is left at 1)
    train: dict = field(default_factory=dict)  # further TrainConfig overrides
    # Where the per-cell training, per-view feature and per-cell fitting tasks run (mapping/executor.py):
    # "local" (workers = processes; 1 = in this process) or "ray" (workers = CPUs of a local Ray instance, or
    # the cluster at ray_address).
    executor: str = "local"
    workers: int = 1
    ray_address: str | None = None
    ray_init: dict = field(default_factory=dict)  # further ray.init arguments (e.g. _temp_dir)

    def __post_init__(self) -> None:
        for name in ("colmap", "images", "out"):
            setattr(self, name, Path(getattr(self, name)))
        if self.gaussians is not None:
            self.gaussians = Path(self.gaussians)
        self.partition_grid = tuple(int(g) for g in self.partition_grid)
        if self.workers == 1 and self.train_workers != 1:
            self.workers = self.train_workers

    @classmethod
    def from_dict(cls, d: dict) -> BuildConfig:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise BuildError(f"unknown build option(s) {sorted(unknown)}")
        return cls(**d)


# Detector defaults of a CPU build (DetectorTrainConfig keeps STDLoc's): positives are ~0.5 % of the pixels, and
# with a few hundred steps unweighted BCE mostly learns "background everywhere" (see localize.detector). 64 px crops
# (72 px with context) x 2 per step: 300 steps are ~3 M pixel evaluations.
BUILD_DETECTOR_DEFAULTS = {"pos_weight": 10.0, "lr": 2e-3, "lr_min": 1e-3, "grad_accum": 2, "crop": 64,
                           "positive_fraction": 0.25}


@dataclass
class BuildReport:
    out: Path
    timings_s: dict
    feature_fit: dict
    landmarks: dict
    detector: dict
    evaluation: dict
    num_gaussians: int
    num_views: int


# ------------------------------------------------------------------------------------------------------------
# 1. validation
# ------------------------------------------------------------------------------------------------------------
def parse_grid(text: str) -> tuple[int, int]:
    """'MxN' -> (M, N), both >= 1."""
    try:
        m, n = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise BuildError(f"--partition-grid must look like MxN (e.g. 2x2), got {text!r}") from None
    if m < 1 or n < 1:
        raise BuildError(f"--partition-grid needs M, N >= 1, got {text!r}")
    return m, n


def parse_geo_origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in str(text).split(","))
    except ValueError:
        raise BuildError(f"--geo-origin must be lat,lon,alt, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise BuildError(f"--geo-origin out of range: {text!r}")
    return lat, lon, alt


def validate_inputs(cfg: BuildConfig):
    """Check every input; returns (cloud, colmap model, views, holdout views). Raises BuildError."""
    from hi2gsloc_ros.formats.colmap import ColmapError, read_model

    if cfg.extractor not in EXTRACTORS:
        raise BuildError(f"--extractor {cfg.extractor!r} is unknown; available: {sorted(EXTRACTORS)}")
    if cfg.landmark_sampling not in METHODS:
        raise BuildError(f"--landmark-sampling must be one of {METHODS}, got {cfg.landmark_sampling!r}")
    if cfg.num_landmarks < 1:
        raise BuildError(f"--num-landmarks must be >= 1, got {cfg.num_landmarks}")
    if cfg.detector_iterations < 0:
        raise BuildError(f"--detector-iterations must be >= 0, got {cfg.detector_iterations}")
    if len(cfg.partition_grid) != 2 or min(cfg.partition_grid) < 1:
        raise BuildError(f"--partition-grid needs two values >= 1, got {cfg.partition_grid}")
    if cfg.fine_long_edge < 32:
        raise BuildError(f"--fine-long-edge must be >= 32, got {cfg.fine_long_edge}")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise BuildError(f"--device {cfg.device}: CUDA is not available on this machine")
    if cfg.executor not in EXECUTORS:
        raise BuildError(f"--executor must be one of {EXECUTORS}, got {cfg.executor!r}")
    if cfg.workers < 1:
        raise BuildError(f"--workers must be >= 1, got {cfg.workers}")
    if cfg.ray_address is not None and cfg.executor != "ray":
        raise BuildError("--ray-address needs --executor ray")
    if cfg.geo_origin is not None and len(cfg.geo_origin) != 3:
        raise BuildError(f"geo_origin must be (lat, lon, alt), got {cfg.geo_origin}")
    if cfg.out.exists() and (not cfg.out.is_dir() or any(cfg.out.iterdir())) and not cfg.force:
        raise BuildError(f"--out {cfg.out}: exists and is not empty (use --force to replace it)")
    for key, cls in (("feature_fit", FeatureFitConfig), ("landmarks", LandmarkSamplingConfig),
                     ("detector", DetectorTrainConfig)):
        unknown = set(getattr(cfg, key)) - {f.name for f in fields(cls)}
        if unknown:
            raise BuildError(f"unknown {key} option(s) {sorted(unknown)}")

    cloud = None  # None: the Gaussians are trained from the images (build_map)
    if cfg.gaussians is not None:
        if not cfg.gaussians.is_file():
            raise BuildError(f"--gaussians {cfg.gaussians}: file not found")
        try:
            cloud = read_ply(cfg.gaussians)
        except (GaussianFormatError, OSError, ValueError) as e:
            raise BuildError(f"--gaussians {cfg.gaussians}: unreadable PLY ({_one_line(e)})") from e
        if len(cloud) == 0:
            raise BuildError(f"--gaussians {cfg.gaussians}: the PLY holds no Gaussians")
    else:
        from hi2gsloc_ros.mapping.train_gaussians import TrainConfig

        if cfg.train_iterations < 1 or cfg.train_long_edge < 32:
            raise BuildError(f"training needs --train-iterations >= 1 and --train-long-edge >= 32, got "
                             f"{cfg.train_iterations}, {cfg.train_long_edge}")
        unknown = set(cfg.train) - {f.name for f in fields(TrainConfig)}
        if unknown:
            raise BuildError(f"unknown train option(s) {sorted(unknown)}")
        if cfg.holdout_every > 0 and tuple(cfg.partition_grid) != (1, 1):
            raise BuildError("holdout_every with partitioned training (grid > 1x1) is not supported: hold the "
                             "images out of the COLMAP model instead")

    try:
        model = read_model(cfg.colmap)
    except (ColmapError, CameraModelError, OSError) as e:
        raise BuildError(f"--colmap {cfg.colmap}: {_one_line(e)}") from e
    if not model.images:
        raise BuildError(f"--colmap {cfg.colmap}: empty COLMAP model (no registered images)")
    if not cfg.images.is_dir():
        raise BuildError(f"--images {cfg.images}: folder not found")
    views, missing = [], []
    for im in sorted(model.images.values(), key=lambda im: im.name):
        path = cfg.images / im.name
        if not path.is_file():
            missing.append(im.name)
            continue
        views.append(_View(im.name, path, im.camera_id, model.cameras[im.camera_id], im.T_cam_world))
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise BuildError(f"--images {cfg.images}: {len(missing)} of {len(model.images)} images of the COLMAP model "
                         f"are missing: {', '.join(missing[:5])}{more}")
    if cloud is not None:
        from hi2gsloc_ros.mapping.validation import InputValidationError, check_ply_matches_model

        try:  # a PLY in another unit or frame than the model: refuse before any long work
            check_ply_matches_model(cloud, model)
        except InputValidationError as e:
            raise BuildError(f"--gaussians {cfg.gaussians}: {_one_line(e)}") from e
    _check_image_headers(views)
    holdout: list[_View] = []
    if cfg.holdout_every > 0:
        holdout = [v for i, v in enumerate(views) if i % cfg.holdout_every == cfg.holdout_every - 1]
        views = [v for i, v in enumerate(views) if i % cfg.holdout_every != cfg.holdout_every - 1]
        if not views:
            raise BuildError(f"holdout_every={cfg.holdout_every} leaves no training view")
    return cloud, model, views, holdout


def _check_image_headers(views: list[_View]) -> None:
    """Every image readable and of its camera's size, from the file headers only (no decoding)."""
    try:
        from PIL import Image
    except ImportError:  # Pillow comes with matplotlib; without it sizes are checked when each image is loaded
        return
    bad = []
    for v in views:
        try:
            with Image.open(v.path) as im:
                size = im.size
        except (OSError, ValueError) as e:
            bad.append(f"{v.name} (unreadable: {_one_line(e)})")
            continue
        if size != (v.model.width, v.model.height):
            bad.append(f"{v.name} is {size[0]}x{size[1]}, its camera {v.camera_id} is {v.model.width}x{v.model.height}")
    if bad:
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise BuildError(f"images do not match the COLMAP model: {'; '.join(bad[:3])}{more}")


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


# ------------------------------------------------------------------------------------------------------------
# 2. per-view features (the tasks are in mapping.build_tasks)
# ------------------------------------------------------------------------------------------------------------
class FineMapFiles:
    """The views' fine feature maps by index, [D, Hf, Wf] float16, from their files in the build folder; kept
    in memory up to a byte budget, read again from disk beyond it. A lazy sequence for ``train_detector``."""

    def __init__(self, paths: list[str], cameras_fine: dict[int, PinholeCamera], budget_bytes: int) -> None:
        self.paths = paths
        self.cameras_fine = cameras_fine
        self.budget = int(budget_bytes)
        self.cache: dict[int, torch.Tensor] = {}
        self.cached_bytes = 0
        self.reads = 0

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> torch.Tensor:
        if i in self.cache:
            return self.cache[i]
        fine = load_fine_map(self.paths[i])
        self.reads += 1
        nbytes = fine.numel() * 2
        if self.cached_bytes + nbytes <= self.budget:
            self.cache[i] = fine
            self.cached_bytes += nbytes
        return fine


# ------------------------------------------------------------------------------------------------------------
# 4. partition
# ------------------------------------------------------------------------------------------------------------
def partition_cells(means: np.ndarray, grid: tuple[int, int]) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """means [N, 3] -> (cell id per Gaussian [N] int64, per cell (bounds_min [3], bounds_max [3])).

    m columns along x by equal Gaussian counts, then each column into n rows along y by equal counts
    (VastGaussian-style balanced split: every cell holds ~N/(m·n) Gaussians, so one cell's memory is predictable
    for the map store's paging; a regular grid would leave empty cells over sky or water). Cell id = i·n + j.
    Bounds are the members' min/max (z included); a cell that ends up empty is not possible unless N < m·n,
    which is refused.
    """
    m, n = grid
    N = means.shape[0]
    if N < m * n:
        raise BuildError(f"--partition-grid {m}x{n} needs at least {m * n} Gaussians, the map has {N}")
    cell = np.zeros(N, np.int64)
    order_x = np.argsort(means[:, 0], kind="stable")
    for i, col in enumerate(np.array_split(order_x, m)):
        order_y = col[np.argsort(means[col, 1], kind="stable")]
        for j, members in enumerate(np.array_split(order_y, n)):
            cell[members] = i * n + j
    bounds = []
    for c in range(m * n):
        pts = means[cell == c]
        bounds.append((pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64)))
    return cell, bounds


# ------------------------------------------------------------------------------------------------------------
# the pipeline
# ------------------------------------------------------------------------------------------------------------
def _train_gaussians(cfg: BuildConfig, model, views: list, executor: Executor) -> GaussianCloud:
    """RGB Gaussians trained from the training views (no --gaussians): one model (in this process), or
    VastGaussian-style cells trained independently as executor tasks and merged seamlessly for a grid > 1x1.
    Checkpoints live beside the output folder, so an interrupted build resumes its training instead of starting
    over."""
    from hi2gsloc_ros.mapping.partition import CellTrainConfig, merge_cells, plan_partition, train_cell
    from hi2gsloc_ros.mapping.train_gaussians import TrainConfig, train

    ckpt_root = cfg.out.parent / f".{cfg.out.name}.train"
    tc = TrainConfig.for_budget(cfg.train_iterations, **{
        "long_edge": cfg.train_long_edge, "device": cfg.device, "backend": cfg.render_backend,
        "progress": cfg.progress, "seed": cfg.seed, "checkpoint_dir": str(ckpt_root / "single"), **cfg.train})
    if tuple(cfg.partition_grid) == (1, 1):
        ids = [model.image_by_name(v.name).id for v in views]
        return train(model, cfg.images, tc, image_ids=ids).cloud
    plans = plan_partition(model, tuple(cfg.partition_grid))
    # Each cell checkpoints into its own folder under out_dir; one progress bar over the cells, none per cell.
    tc = tc.replace(checkpoint_dir=None, progress=False)
    cell_cfg = CellTrainConfig(str(cfg.colmap), str(cfg.images), str(ckpt_root / "cells"), tc,
                               num_threads=executor.threads_per_task)
    paths = executor.map(functools.partial(train_cell, config=cell_cfg), plans, desc="train cells", unit="cell",
                         progress=cfg.progress)
    return GaussianCloud.concat(merge_cells([read_ply(p) for p in paths], plans))


def _executor_for(cfg: BuildConfig) -> Executor:
    try:
        return create_executor(cfg.executor, workers=cfg.workers, address=cfg.ray_address, init_kwargs=cfg.ray_init)
    except ExecutorError as e:
        raise BuildError(str(e)) from e


def build_map(cfg: BuildConfig, on_stage: Callable[[str], None] | None = None,
              executor: Executor | None = None) -> BuildReport:
    """Run the whole build; returns a report (also recorded in the manifest's built_by / extra).
    ``executor``: where the tasks run (default: the one ``cfg.executor`` names, closed at the end; one given is
    left open). Raises BuildError for bad inputs (before long work), MapError / FeatureFittingError /
    ExecutorError / ... for failures later; in every failure case no map appears at ``cfg.out``."""
    t_all = time.perf_counter()
    if on_stage is not None:
        on_stage("validate")
    log.info("build-map: validate")
    cloud, model, views, holdout = validate_inputs(cfg)
    own = executor is None
    ex = _executor_for(cfg) if executor is None else executor
    work = cfg.out.parent / f".{cfg.out.name}.build"  # the tasks' files; removed when the build ends
    if work.exists():
        shutil.rmtree(work)
    try:
        return _build(cfg, on_stage, ex, work, t_all, cloud, model, views, holdout)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if own:
            ex.close()


def _build(cfg: BuildConfig, on_stage, executor: Executor, work: Path, t_all: float, cloud, model, views,
           holdout) -> BuildReport:
    timings: dict[str, float] = {}

    def stage(name: str):
        if on_stage is not None:
            on_stage(name)
        log.info("build-map: %s", name)
        return time.perf_counter()

    t = t_all
    fit_overrides = dict(cfg.feature_fit)
    if cloud is None:
        timings["validate"] = time.perf_counter() - t
        t = stage("train-gaussians")
        cloud = _train_gaussians(cfg, model, views, executor)
        timings["train_gaussians"] = time.perf_counter() - t
        t = time.perf_counter()
        # Gaussians trained here vary at the training resolution: a fit on a fine grid k times finer samples
        # every k-th fine pixel (still at least one sample per training pixel; the fine features are themselves
        # bilinear upsamplings of a 1/8 grid). On Caliterra (640 px fine grid, 256 px training): stride 2, the
        # normal equations 4x cheaper, the held-out feature cosine unchanged (0.9110 both).
        fit_overrides.setdefault("pixel_stride", max(1, cfg.fine_long_edge // cfg.train_long_edge))
    try:
        extractor = cached_extractor(cfg.extractor, cfg.device, cfg.fine_long_edge)
    except FeatureExtractorError as e:
        raise BuildError(f"--extractor {cfg.extractor}: {e}") from e
    fit_cfg = FeatureFitConfig.from_dict(fit_overrides)
    lm_cfg = LandmarkSamplingConfig.from_dict(
        {"num_landmarks": cfg.num_landmarks, "method": cfg.landmark_sampling, "seed": cfg.seed, **cfg.landmarks}
    )
    det_cfg = DetectorTrainConfig(**{**BUILD_DETECTOR_DEFAULTS, "iterations": cfg.detector_iterations,
                                     "seed": cfg.seed, **cfg.detector})
    N = len(cloud)
    timings["validate"] = time.perf_counter() - t
    log.info("build-map: %d Gaussians, %d training views, %d held out, executor %s", N, len(views), len(holdout),
             executor.info())

    # 2. views: dense features of every training view, one task each, into the build folder.
    t = stage("features")
    view_tasks = [ViewTask(i, v, str(work / "views" / f"view_{i:05d}.npy"), cfg.extractor, cfg.device,
                           cfg.fine_long_edge, cfg.canonical_heading) for i, v in enumerate(views)]
    view_results = executor.map(extract_view_task, view_tasks, desc="features", unit="view", progress=cfg.progress)
    cameras_fine = {r.index: r.camera_fine for r in view_results}
    undistorted_cams: dict[int, PinholeCamera] = {}
    for r in view_results:
        undistorted_cams.setdefault(views[r.index].camera_id, r.camera_undistorted)
    source = FineMapFiles([r.path for r in view_results], cameras_fine, cfg.feature_cache_bytes)
    timings["features"] = time.perf_counter() - t

    # 3. partition the Gaussians; 4. per cell: blend weights, feature fit, C.R-A.S scores (one task each).
    t = stage("partition")
    cell_of, bounds = partition_cells(cloud.means, cfg.partition_grid)
    cell_row = np.zeros(N, np.int64)
    members = []
    (work / "cells").mkdir(parents=True, exist_ok=True)
    for c in range(len(bounds)):
        idx = np.flatnonzero(cell_of == c)
        cell_row[idx] = np.arange(idx.size)
        members.append(idx)
        cell_ply = work / "cells" / f"cell_{c:03d}.ply"
        write_ply(cell_ply, cloud.subset(idx))  # atomic (temporary file, then renamed)
    timings["partition"] = time.perf_counter() - t

    t = stage("fit")
    refs = tuple(FitViewRef(source.paths[i], cameras_fine[i], views[i].T_cam_world) for i in range(len(views)))
    cell_tasks = [CellFitTask(c, str(work / "cells" / f"cell_{c:03d}.ply"), refs, fit_cfg, lm_cfg.near,
                              cfg.render_backend, str(work / "cells" / f"cell_{c:03d}.fit.npz"))
                  for c in range(len(bounds))]
    cell_results = executor.map(fit_cell_task, cell_tasks, desc="fit cells", unit="cell", progress=cfg.progress)
    features = np.zeros((N, extractor.dim), np.float16)
    fitted = np.zeros(N, bool)
    score_sum = np.zeros(N, np.float64)
    score_count = np.zeros(N, np.int64)
    visible_bits: list[list[np.ndarray]] = [[] for _ in views]  # [view][cell] packed bits of the cell's members
    for c, r in enumerate(cell_results):
        with np.load(r.path) as z:
            features[members[c]] = z["features"]
            fitted[members[c]] = z["fitted"]
            score_sum[members[c]] = z["score_sum"]
            score_count[members[c]] = z["score_count"]
            for i, bits in enumerate(z["visible_bits"]):
                visible_bits[i].append(bits)
    fit_info = _fit_report([r.info for r in cell_results], fitted)
    timings["fit_cells"] = time.perf_counter() - t  # wall time of the stage; the task times below are sums
    timings["render_weights"] = fit_info["render_s"]
    timings["accumulate"] = fit_info["accumulate_s"]
    timings["fit_solve"] = fit_info["solve_s"]
    log.info("build-map: fitted %d/%d Gaussians in %d cell(s), CG %d iterations, relative objective %.4f",
             fit_info["num_fitted"], N, len(bounds), fit_info["cg_iterations"], fit_info["relative_objective"])

    def visible(i: int) -> np.ndarray:
        vis = np.zeros(N, bool)
        for c, bits in enumerate(visible_bits[i]):
            vis[members[c]] = np.unpackbits(bits, count=members[c].size).astype(bool)
        return vis

    t = stage("landmarks")
    landmarks, lm_info = landmarks_from_scores(cloud.means, features, score_sum, score_count, lm_cfg,
                                               cell_ids=cell_of, cell_rows=cell_row)
    lm_info.update(views=len(views), scoring_s=fit_info["scoring_s"])
    lm_index = lm_info.pop("indices")
    timings["landmarks"] = time.perf_counter() - t + fit_info["scoring_s"]

    t = stage("detector")
    targets, target_uv = [], []
    for i in range(len(views)):
        cf = cameras_fine[i]
        uv = _project_visible(landmarks.positions, visible(i)[lm_index], cf, views[i].T_cam_world)
        target_uv.append(uv)
        targets.append(landmark_target(uv, cf.width, cf.height))
    det = train_detector(source, targets, config=det_cfg, device=cfg.device, progress=cfg.progress)
    det_info = _detector_report(det, source, target_uv, det_cfg)
    timings["detector"] = time.perf_counter() - t

    t = stage("evaluate")
    evaluation = _evaluate_fit(cfg, cloud, features, views, holdout, source, extractor, fit_cfg.min_alpha)
    timings["evaluate"] = time.perf_counter() - t

    t = stage("write")
    fine_cams = {views[i].camera_id: cameras_fine[i] for i in range(len(views))}
    cam_ids = sorted(undistorted_cams)
    first_fine = fine_cams[cam_ids[0]]
    extractor_info = {**extractor.info(), "input_width": int(first_fine.width), "input_height": int(first_fine.height),
                      "canonical_heading": bool(cfg.canonical_heading)}
    frame = {"name": "map", "convention": "ENU", "units": "m", "geo_origin": None}
    if cfg.geo_origin is not None:
        lat, lon, alt = (float(v) for v in cfg.geo_origin)
        frame["geo_origin"] = {"latitude": lat, "longitude": lon, "altitude": alt}
    built_by = {
        "tool": TOOL,
        "version": __version__,
        "command": cfg.command or "hi2gsloc_ros.mapping.build_map.build_map()",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "timings_s": {k: round(float(v), 3) for k, v in timings.items()},
        "executor": executor.info(),
        "inputs": {"gaussians": str(cfg.gaussians), "colmap": str(cfg.colmap), "images": str(cfg.images)},
        "settings": _plain_settings(cfg, fit_cfg, lm_cfg, det_cfg),
    }
    extra = {
        "fine_cameras": [fine_cams[c].to_dict() for c in cam_ids],
        "camera_ids": cam_ids,
        "training_images": [v.name for v in views],
        "heldout_images": [v.name for v in holdout],
        "feature_fit": fit_info,
        "landmarks": lm_info,
        "evaluation": evaluation,
    }
    with MapWriter(cfg.out, overwrite=cfg.force) as writer:
        for c in range(len(bounds)):
            sub = cloud.subset(members[c])
            cell_cloud = GaussianCloud(sub.means, sub.quats, sub.log_scales, sub.opacity_logits, sub.sh,
                                       features=features[members[c]])
            writer.add_cell(cell_cloud, *bounds[c])
        writer.set_landmarks(landmarks)
        writer.set_detector({k: v.detach().cpu() for k, v in det.detector.state_dict().items()}, det_info)
        timings["write"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_all
        built_by["timings_s"] = {k: round(float(v), 3) for k, v in timings.items()}
        out = writer.finalize(
            extractor=extractor_info,
            cameras=[undistorted_cams[c] for c in cam_ids],
            frame=frame,
            built_by=built_by,
            extra=extra,
            grid=list(cfg.partition_grid),
        )
    log.info("build-map: wrote %s in %.1f s", out, timings["total"])
    return BuildReport(out, timings, fit_info, lm_info, det_info, evaluation, N, len(views))


def _fit_report(cells: list[dict], fitted: np.ndarray) -> dict:
    """The cells' fit infos -> one map-wide summary (sums of counts and task seconds, worst CG) + per cell."""
    summed = ("num_gaussians", "num_fitted", "num_filled", "pixels", "pairs", "normal_nnz", "solve_s", "render_s",
              "accumulate_s", "scoring_s")
    out: dict = {k: sum(c[k] for c in cells) for k in summed}
    out["views"] = max(c["views"] for c in cells)
    out["cg_iterations"] = max(c["cg_iterations"] for c in cells)
    out["cg_relative_residual"] = max(c["cg_relative_residual"] for c in cells)
    w = np.array([c["pixels"] for c in cells], np.float64)
    rel = np.array([c["relative_objective"] for c in cells])
    out["relative_objective"] = float((w * rel).sum() / max(w.sum(), 1.0))  # pixel-weighted over the cells
    out["num_fitted"] = int(fitted.sum())
    out["cells"] = cells
    return out


def _project_visible(positions: np.ndarray, vis: np.ndarray, cam: PinholeCamera, T: np.ndarray) -> np.ndarray:
    """Landmarks positions [L, 3], vis [L] bool -> uv [M, 2] of the visible ones that project in front, in bounds."""
    p = positions[vis].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    p = p[p[:, 2] > 1e-6]
    uv = np.stack([cam.fx * p[:, 0] / p[:, 2] + cam.cx, cam.fy * p[:, 1] / p[:, 2] + cam.cy], 1)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    return uv[ok]


def _detector_report(det, source: FineMapFiles, target_uv: list[np.ndarray], det_cfg: DetectorTrainConfig,
                     max_views: int = 5) -> dict:
    """Loss history summary + recall of the visible landmarks' pixels (detected within 2 / 4 fine px, top 2048)."""
    rec2, rec4, nk, base2 = [], [], [], []
    gen = torch.Generator().manual_seed(0)
    for i in range(min(max_views, len(source))):
        fine = source[i]
        score = det.detector.score_map(fine)
        uv, _ = detect_keypoints(score, nms_radius=4, threshold=0.0, top_k=2048)
        tgt = torch.from_numpy(target_uv[i]).float()
        rec2.append(keypoint_recall(uv, tgt, 2.0))
        rec4.append(keypoint_recall(uv, tgt, 4.0))
        nk.append(len(uv))
        # Chance level: as many uniformly random pixels as detections (what recall means depends on density).
        H, W = fine.shape[1:]
        rnd = torch.rand(len(uv), 2, generator=gen) * torch.tensor([float(W), float(H)])
        base2.append(keypoint_recall(rnd, tgt, 2.0))
    losses = det.losses
    k = max(1, min(10, len(losses)))
    return {
        "architecture": "STDLoc KpDetector (conv3x3 D-128-64-32-1, SiLU, sigmoid)",
        "input": "fine feature map",
        "dim": int(det.detector.dim),
        "iterations": len(losses),
        "loss_first": float(np.mean(losses[:k])) if losses else None,
        "loss_last": float(np.mean(losses[-k:])) if losses else None,
        "train_seconds": round(float(det.seconds), 3),
        "train_recall_2px": float(np.mean(rec2)) if rec2 else None,
        "train_recall_4px": float(np.mean(rec4)) if rec4 else None,
        "chance_recall_2px": float(np.mean(base2)) if base2 else None,
        "mean_keypoints": float(np.mean(nk)) if nk else None,
        "mean_targets": float(np.mean([len(u) for u in target_uv])),
        "config": asdict(det_cfg),
    }


def _evaluate_fit(cfg, cloud, features, views, holdout, source, extractor, min_alpha) -> dict:
    """Mean per-pixel cosine, rendered (normalised) vs extracted fine features, on a few training views and on
    the held-out views."""
    res: dict = {"train_views": [], "heldout_views": []}
    n_eval = min(cfg.eval_views, len(views))
    idx = np.linspace(0, len(views) - 1, n_eval).round().astype(int) if cfg.eval_views > 0 else []
    for i in sorted(set(int(j) for j in idx)):
        fine = source[i]
        out = render_weights(cloud, source.cameras_fine[i], views[i].T_cam_world, cfg.render_backend)
        res["train_views"].append(
            {"name": views[i].name,
             "cosine": rendered_feature_cosine(out.weights, features, fine, out.alpha, min_alpha)}
        )
    for v in holdout:
        img, cam = load_undistorted(v)
        feats = extract_view(extractor, img, cam, v.T_cam_world, cfg.canonical_heading)
        out = render_weights(cloud, feats.camera_fine, v.T_cam_world, cfg.render_backend)
        res["heldout_views"].append(
            {"name": v.name, "cosine": rendered_feature_cosine(out.weights, features, feats.fine, out.alpha, min_alpha)}
        )
    for key in ("train_views", "heldout_views"):
        vals = [r["cosine"] for r in res[key] if np.isfinite(r["cosine"])]
        res[f"mean_cosine_{key.split('_')[0]}"] = float(np.mean(vals)) if vals else None
    return res


def _plain_settings(cfg: BuildConfig, fit_cfg, lm_cfg, det_cfg) -> dict:
    return {
        "extractor": cfg.extractor,
        "fine_long_edge": cfg.fine_long_edge,
        "num_landmarks": cfg.num_landmarks,
        "landmark_sampling": cfg.landmark_sampling,
        "detector_iterations": cfg.detector_iterations,
        "partition_grid": list(cfg.partition_grid),
        "device": cfg.device,
        "seed": cfg.seed,
        "feature_fit": asdict(fit_cfg),
        "landmarks": asdict(lm_cfg),
        "detector": asdict(det_cfg),
    }


__all__ = ["BuildConfig", "BuildError", "BuildReport", "build_map", "parse_geo_origin", "parse_grid",
           "partition_cells", "validate_inputs"]
