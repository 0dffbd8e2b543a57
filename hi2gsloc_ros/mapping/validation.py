"""Input checks that run before any long map-building work, each failing with one clear line.

Building a map takes minutes to hours; an input problem found at the end (a missing image, a PLY in another
frame) wastes all of it. ``validate_build_inputs`` runs every check below in a few seconds:

- ``load_model_checked``: the COLMAP model reads (text or binary), its camera models are supported.
- ``check_model_not_empty``: cameras, registered images and 3D points are present.
- ``check_camera_models``: every camera model is one the project undistorts (PINHOLE, SIMPLE_PINHOLE,
  SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV).
- ``check_images_present``: every model image exists under the image folder (lists the first few missing) and
  a sample of them has the size its camera says.
- ``check_ply_matches_model``: a given 3DGS PLY is in the frame and units of the COLMAP model: the robust
  extent (5–95 % quantile box) and the median of the PLY's Gaussian centres are compared with those of the SfM
  points; a scale ratio beyond ``max_scale_ratio`` (either way) or a median offset beyond ``max_offset`` × the
  SfM extent is an error that says which it is (units vs. frame).

All raise ``InputValidationError`` (a ValueError) with a single-line message naming the input.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hi2gsloc_ros.formats.colmap import ColmapError, ColmapModel, read_model
from hi2gsloc_ros.geometry.camera import COLMAP_CAMERA_MODELS
from hi2gsloc_ros.map.gaussians import GaussianCloud, GaussianFormatError, read_ply

SUPPORTED_CAMERA_MODELS = tuple(COLMAP_CAMERA_MODELS)


class InputValidationError(ValueError):
    """An input of map building is unusable; the one-line message names it and says what is wrong."""


def _one_line(msg: str) -> str:
    return " ".join(str(msg).split())


def load_model_checked(sparse_dir: str | os.PathLike) -> ColmapModel:
    """read_model with its errors turned into one-line InputValidationErrors, then the checks below."""
    try:
        model = read_model(sparse_dir)
    except ColmapError as e:
        raise InputValidationError(_one_line(f"COLMAP model: {e}")) from None
    check_camera_models(model)
    check_model_not_empty(model, where=str(sparse_dir))
    return model


def check_model_not_empty(model: ColmapModel, where: str = "COLMAP model", need_points: bool = True) -> None:
    if not model.cameras:
        raise InputValidationError(f"{where}: the model has no cameras")
    if not model.images:
        raise InputValidationError(f"{where}: the model has no registered images")
    if need_points and not model.points3D:
        raise InputValidationError(f"{where}: the model has no 3D points (needed to initialise and to check "
                                   f"the frame); run COLMAP's point triangulator first")


def check_camera_models(model: ColmapModel) -> None:
    for cid, cam in model.cameras.items():
        if cam.model not in SUPPORTED_CAMERA_MODELS:
            raise InputValidationError(f"camera {cid}: camera model {cam.model} is not supported "
                                       f"(supported: {', '.join(SUPPORTED_CAMERA_MODELS)})")
    for im in model.images.values():
        if im.camera_id not in model.cameras:
            raise InputValidationError(f"image {im.id} ({im.name}) refers to camera {im.camera_id}, which the "
                                       f"model does not have")


def check_images_present(model: ColmapModel, image_dir: str | os.PathLike, max_listed: int = 3,
                         size_samples: int = 3) -> None:
    """Every model image exists in image_dir; the first ``size_samples`` have their camera's size."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise InputValidationError(f"image folder {image_dir} does not exist")
    names = [im.name for im in model.images.values()]
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        listed = ", ".join(missing[:max_listed]) + (", ..." if len(missing) > max_listed else "")
        raise InputValidationError(f"{len(missing)} of {len(names)} images of the COLMAP model are missing from "
                                   f"{image_dir}: {listed}")
    if size_samples <= 0:
        return
    import cv2

    for im in list(model.images.values())[:size_samples]:
        path = image_dir / im.name
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputValidationError(f"{path}: not a readable image")
        cam = model.cameras[im.camera_id]
        if img.shape[:2] != (cam.height, cam.width):
            raise InputValidationError(f"{path}: image is {img.shape[1]}x{img.shape[0]} but its camera "
                                       f"{im.camera_id} is {cam.width}x{cam.height} (images resized after SfM?)")


def _robust_box(xyz: np.ndarray, q: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lo, hi = np.quantile(xyz, q, axis=0), np.quantile(xyz, 1 - q, axis=0)
    return lo, hi, np.median(xyz, axis=0)


def check_ply_matches_model(ply: GaussianCloud | str | os.PathLike, model: ColmapModel,
                            max_scale_ratio: float = 2.0, max_offset: float = 0.5) -> dict:
    """The PLY's Gaussians lie where the SfM points are, at the same scale; returns the measured numbers.

    scale ratio = (diagonal of the PLY centres' 5–95 % box) / (that of the SfM points'); offset = distance of the
    medians / SfM diagonal. Robust statistics, because a trained 3DGS has floaters and SfM has outliers.
    """
    if not isinstance(ply, GaussianCloud):
        try:
            ply = read_ply(ply)
        except (GaussianFormatError, OSError) as e:
            raise InputValidationError(_one_line(f"3DGS PLY {ply}: {e}")) from None
    if len(ply) == 0:
        raise InputValidationError("3DGS PLY: it has no Gaussians")
    if not model.points3D:
        raise InputValidationError("COLMAP model: no 3D points to compare the PLY's frame with")
    means = ply.means.astype(np.float64)
    means = means[np.all(np.isfinite(means), axis=1)]
    sfm = model.points_xyz()
    plo, phi, pmed = _robust_box(means)
    slo, shi, smed = _robust_box(sfm)
    pdiag, sdiag = float(np.linalg.norm(phi - plo)), float(np.linalg.norm(shi - slo))
    if sdiag <= 0:
        raise InputValidationError("COLMAP model: the 3D points span no volume; cannot check the PLY's frame")
    ratio = pdiag / sdiag if pdiag > 0 else 0.0
    offset = float(np.linalg.norm(pmed - smed)) / sdiag
    stats = {"scale_ratio": ratio, "offset": offset, "ply_median": pmed.tolist(), "sfm_median": smed.tolist(),
             "ply_extent": pdiag, "sfm_extent": sdiag}
    if not (1.0 / max_scale_ratio <= ratio <= max_scale_ratio):
        raise InputValidationError(
            f"3DGS PLY and COLMAP model are in different units: the PLY's Gaussians span {pdiag:.4g} (5-95 % box "
            f"diagonal), the SfM points {sdiag:.4g}, a ratio of {ratio:.3g} (allowed {1 / max_scale_ratio:.3g}-"
            f"{max_scale_ratio:.3g}); the PLY must be trained on this model")
    if offset > max_offset:
        raise InputValidationError(
            f"3DGS PLY and COLMAP model are in different frames: the PLY's median centre "
            f"{np.round(pmed, 3).tolist()} is {offset:.3g} × the scene size from the SfM points' "
            f"{np.round(smed, 3).tolist()} (allowed {max_offset:.3g}); the PLY must be in the model's frame")
    return stats


def validate_build_inputs(sparse_dir: str | os.PathLike, image_dir: str | os.PathLike,
                          ply: str | os.PathLike | None = None) -> ColmapModel:
    """All checks for ``hi2gsloc-build-map``; returns the loaded model so it is read only once."""
    model = load_model_checked(sparse_dir)
    check_images_present(model, image_dir)
    if ply is not None:
        check_ply_matches_model(ply, model)
    return model


def check_image_ids(model: ColmapModel, image_ids: Sequence[int]) -> None:
    missing = [int(i) for i in image_ids if int(i) not in model.images]
    if missing:
        raise InputValidationError(f"image ids not in the COLMAP model: {missing[:5]}")
