"""The map build's distributable tasks (``mapping.executor`` runs them; ``mapping.build_map`` chains them).

Each task is a top-level function of one small, picklable spec (paths, poses, settings) and returns a small
result; its bulky inputs and outputs are files in the build folder, written atomically:

- ``extract_view_task(ViewTask)``: one training image -> undistorted, dense features (north-up when
  ``canonical_heading``), the fine map saved as float16 ``views/view_XXXXX.npy`` [D, Hf, Wf].
- ``fit_cell_task(CellFitTask)``: one cell's Gaussians (``cells/cell_XXX.ply``) -> renders every view's blend
  weights of those Gaussians at the fine grid, fits their features (``feature_fitting.NormalEquations``; the
  cell is fitted on its own, its normal matrix bounded by the cell), then scores them for C.R-A.S
  (``landmarks.SignificanceAccumulator``) -> ``cells/cell_XXX.fit.npz`` (features [Nc, D] float16, fitted [Nc],
  C.R-A.S score sums and counts [Nc], packed per-view visibility [V, ceil(Nc / 8)]).

Landmark selection over the whole map (a KD-tree over the scored Gaussians) and the detector stay in the driver:
they are small next to these.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.localize.features import DenseFeatureExtractor, create_extractor, heading_rotation_deg
from hi2gsloc_ros.map.gaussians import read_ply
from hi2gsloc_ros.mapping.feature_fitting import FeatureFitConfig, NormalEquations, render_weights
from hi2gsloc_ros.mapping.landmarks import SignificanceAccumulator


class BuildError(ValueError):
    """An input of the map build is invalid (the message names it); raised before any long work starts where it
    can be known up front (``build_map.validate_inputs``), else by the task that reads it."""


@dataclass
class _View:
    name: str
    path: Path
    camera_id: int
    model: Any  # CameraModel
    T_cam_world: np.ndarray


def load_undistorted(view: _View) -> tuple[np.ndarray, PinholeCamera]:
    """The view's image, RGB uint8 [H, W, 3], undistorted to its pinhole camera (same K)."""
    bgr = cv2.imread(str(view.path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise BuildError(f"{view.path}: not a readable image")
    if bgr.shape[:2] != (view.model.height, view.model.width):
        raise BuildError(f"{view.path}: image is {bgr.shape[1]}x{bgr.shape[0]} but its COLMAP camera "
                              f"{view.camera_id} is {view.model.width}x{view.model.height}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return view.model.undistort_image(rgb)


def extract_view(extractor: DenseFeatureExtractor, img: np.ndarray, cam: PinholeCamera, T_cam_world: np.ndarray,
                 canonical_heading: bool):
    """The features of a posed view; canonical_heading: as seen north-up (``features.heading_rotation_deg``), so
    that views flown in opposite directions give one descriptor per ground point to fit."""
    rotation = heading_rotation_deg(T_cam_world) if canonical_heading else None
    return extractor.extract(img, cam, rotation)


_EXTRACTORS: dict[tuple, DenseFeatureExtractor] = {}


def cached_extractor(name: str, device: str, fine_long_edge: int) -> DenseFeatureExtractor:
    """One extractor (network weights loaded once) per process and setting: a worker runs many view tasks."""
    key = (name, str(device), int(fine_long_edge))
    if key not in _EXTRACTORS:
        _EXTRACTORS[key] = create_extractor(name, device=device, fine_long_edge=fine_long_edge)
    return _EXTRACTORS[key]


def save_atomic(path: str | os.PathLike, save) -> None:
    """``save(tmp_path)`` then rename onto ``path``: a killed task leaves no file that looks complete."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        save(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------------------
# per view: features
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewTask:
    index: int
    view: _View
    out_path: str  # views/view_XXXXX.npy
    extractor: str
    device: str
    fine_long_edge: int
    canonical_heading: bool


@dataclass(frozen=True)
class ViewResult:
    index: int
    path: str  # the fine map, float16 [D, Hf, Wf]
    camera_fine: PinholeCamera  # the fine grid's pinhole
    camera_undistorted: PinholeCamera  # the image's undistorted pinhole
    seconds: float


def extract_view_task(task: ViewTask) -> ViewResult:
    t0 = time.perf_counter()
    extractor = cached_extractor(task.extractor, task.device, task.fine_long_edge)
    img, cam = load_undistorted(task.view)
    feats = extract_view(extractor, img, cam, task.view.T_cam_world, task.canonical_heading)
    fine = feats.fine.detach().to("cpu", torch.float16).numpy()
    save_atomic(task.out_path, lambda p: _save_npy(p, fine))
    return ViewResult(task.index, task.out_path, feats.camera_fine, cam, time.perf_counter() - t0)


def _save_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, array)


def load_fine_map(path: str | os.PathLike) -> torch.Tensor:
    """A view's fine map file -> [D, Hf, Wf] float16 tensor."""
    return torch.from_numpy(np.load(path))


# ------------------------------------------------------------------------------------------------------------
# per cell: feature fitting and C.R-A.S scores
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitViewRef:
    path: str  # the view's fine map file
    camera_fine: PinholeCamera
    T_cam_world: np.ndarray  # [4, 4]


@dataclass(frozen=True)
class CellFitTask:
    cell: int
    cloud_path: str  # the cell's RGB Gaussians (PLY)
    views: tuple[FitViewRef, ...]
    fit: FeatureFitConfig
    landmark_near: float
    render_backend: str
    out_path: str  # cells/cell_XXX.fit.npz


@dataclass(frozen=True)
class CellFitResult:
    cell: int
    path: str
    info: dict  # FitResult.info plus the task's timings


def fit_cell_task(task: CellFitTask) -> CellFitResult:
    t0 = time.perf_counter()
    cloud = read_ply(task.cloud_path)
    n = len(cloud)
    ne: NormalEquations | None = None
    visible_bits = np.zeros((len(task.views), (n + 7) // 8), np.uint8)
    t_render = 0.0
    for k, v in enumerate(task.views):
        fine = load_fine_map(v.path)
        if ne is None:
            ne = NormalEquations(n, int(fine.shape[0]), task.fit)
        t1 = time.perf_counter()
        out = render_weights(cloud, v.camera_fine, v.T_cam_world, task.render_backend)
        t_render += time.perf_counter() - t1
        ne.add_view(out.weights, fine, out.alpha)
        visible_bits[k] = np.packbits(out.visible.cpu().numpy())
        del out, fine
    if ne is None:
        raise BuildError(f"cell {task.cell}: no training view to fit features from")
    t_acc = time.perf_counter() - t0
    fit = ne.solve(means=cloud.means)
    t_fit = time.perf_counter() - t0 - t_acc
    acc = SignificanceAccumulator(cloud.means, fit.features, near=task.landmark_near)
    for k, v in enumerate(task.views):
        vis = np.unpackbits(visible_bits[k], count=n).astype(bool)
        if vis.any():
            acc.add_view(vis, load_fine_map(v.path), v.camera_fine, v.T_cam_world)
    save_atomic(task.out_path, lambda p: _save_npz(p, features=fit.features, fitted=fit.fitted,
                                                    score_sum=acc.score_sum, score_count=acc.count,
                                                    visible_bits=visible_bits))
    info = {**fit.info, "render_s": t_render, "accumulate_s": t_acc - t_render, "scoring_s":
            time.perf_counter() - t0 - t_acc - t_fit, "task_s": time.perf_counter() - t0}
    return CellFitResult(task.cell, task.out_path, info)


def _save_npz(path: Path, **arrays) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)


__all__ = ["BuildError", "CellFitResult", "CellFitTask", "FitViewRef", "ViewResult", "ViewTask",
           "cached_extractor", "extract_view", "extract_view_task", "fit_cell_task", "load_fine_map",
           "load_undistorted", "save_atomic"]
