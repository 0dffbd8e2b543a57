"""SIFT + PnP baseline for the Caliterra benchmark (structure-based localization without a Gaussian map).

Database: SIFT (OpenCV) re-detected in every training image at full resolution; a keypoint inherits the 3D point
of the COLMAP POINTS2D observation (a triangulated SIFT keypoint of the same image) within ``assoc_px`` pixels,
so the database is exactly the SfM model's tracks, with OpenCV descriptors. Query: SIFT on the query image,
matched against every training image with Lowe's ratio test (0.8), 2D-3D correspondences pooled from the
``top_images`` training images with the most matches (retrieval by match count, as an oracle-free stand-in for
image retrieval), keypoints undistorted with the query's camera model, PnP + RANSAC (``localize.pnp``, poselib
LO-RANSAC) on the undistorted pinhole camera.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from hi2gsloc_ros.formats.colmap import ColmapModel
from hi2gsloc_ros.geometry.camera import CameraModel
from hi2gsloc_ros.localize.pnp import solve_pnp_ransac


@dataclass
class SiftConfig:
    num_features: int = 8000
    contrast_threshold: float = 0.01  # the aerial images are low-contrast; OpenCV's 0.04 finds ~500 keypoints
    assoc_px: float = 1.5
    ratio: float = 0.8
    top_images: int = 8
    ransac_threshold_px: float = 4.0  # at 1000 px; COLMAP's mean reprojection error is 0.45 px
    min_inliers: int = 12


@dataclass
class SiftDatabase:
    descriptors: list[np.ndarray] = field(default_factory=list)  # per training image [K_i, 128] float32
    xyz: list[np.ndarray] = field(default_factory=list)  # per training image [K_i, 3]
    names: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def size(self) -> int:
        return int(sum(len(d) for d in self.descriptors))


def _sift(cfg: SiftConfig):
    return cv2.SIFT_create(nfeatures=cfg.num_features, contrastThreshold=cfg.contrast_threshold)


def detect(gray: np.ndarray, cfg: SiftConfig) -> tuple[np.ndarray, np.ndarray]:
    """-> uv [K, 2] pixels in the project convention (centre of pixel (u, v) at u + 0.5), descriptors [K, 128]."""
    kp, des = _sift(cfg).detectAndCompute(gray, None)
    if des is None:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    return np.array([k.pt for k in kp], dtype=np.float64) + 0.5, des.astype(np.float32)


def build_database(model: ColmapModel, image_dir, image_ids, cfg: SiftConfig) -> SiftDatabase:
    t0 = time.perf_counter()
    db = SiftDatabase()
    for iid in image_ids:
        im = model.images[iid]
        gray = cv2.imread(str(image_dir / im.name), cv2.IMREAD_GRAYSCALE)
        uv, des = detect(gray, cfg)
        has = im.point3D_ids >= 0
        has &= np.isin(im.point3D_ids, np.fromiter(model.points3D.keys(), dtype=np.int64))
        if not has.any() or not len(uv):
            continue
        d, j = cKDTree(im.xys[has]).query(uv)
        ok = d < cfg.assoc_px
        pids = im.point3D_ids[has][j[ok]]
        db.descriptors.append(des[ok])
        db.xyz.append(np.array([model.points3D[int(p)].xyz for p in pids]).reshape(-1, 3))
        db.names.append(im.name)
    db.seconds = time.perf_counter() - t0
    return db


@dataclass
class SiftResult:
    T_cam_world: np.ndarray | None
    num_matches: int
    num_inliers: int
    seconds: float
    reason: str = ""


def localize(rgb_or_gray: np.ndarray, camera: CameraModel, db: SiftDatabase, cfg: SiftConfig) -> SiftResult:
    t0 = time.perf_counter()
    gray = rgb_or_gray if rgb_or_gray.ndim == 2 else cv2.cvtColor(rgb_or_gray, cv2.COLOR_RGB2GRAY)
    uv, des = detect(gray, cfg)
    if len(uv) < cfg.min_inliers:
        return SiftResult(None, 0, 0, time.perf_counter() - t0, "too few query keypoints")
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    per_image = []
    for d_db, x_db in zip(db.descriptors, db.xyz):
        if len(d_db) < 2:
            continue
        knn = matcher.knnMatch(des, d_db, k=2)
        q_idx, t_idx = [], []
        for pair in knn:
            if len(pair) == 2 and pair[0].distance < cfg.ratio * pair[1].distance:
                q_idx.append(pair[0].queryIdx)
                t_idx.append(pair[0].trainIdx)
        per_image.append((len(q_idx), np.array(q_idx, dtype=np.int64), x_db[np.array(t_idx, dtype=np.int64)]))
    per_image.sort(key=lambda r: -r[0])
    chosen = per_image[: cfg.top_images]
    if not chosen or sum(c[0] for c in chosen) < cfg.min_inliers:
        return SiftResult(None, 0, 0, time.perf_counter() - t0, "too few ratio-test matches")
    q_idx = np.concatenate([c[1] for c in chosen])
    p3 = np.concatenate([c[2] for c in chosen])
    p2 = camera.undistort_points(uv[q_idx])
    res = solve_pnp_ransac(p2, p3, camera.pinhole(), threshold_px=cfg.ransac_threshold_px)
    n_in, T = int(res.num_inliers), res.T_cam_world
    if T is None or n_in < cfg.min_inliers:
        return SiftResult(None, len(p2), n_in, time.perf_counter() - t0, "PnP failed or too few inliers")
    return SiftResult(T, len(p2), n_in, time.perf_counter() - t0)
