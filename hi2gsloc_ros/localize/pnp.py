"""Absolute pose (PnP) with RANSAC: poselib first, OpenCV as the fallback.

Pixel convention: ``points2d`` use the project's convention (PinholeCamera): the centre of pixel (u, v) is at
(u + 0.5, v + 0.5) and ``camera.cx, cy`` live in the same continuous coordinates.
- poselib uses COLMAP's convention, which is the same one, so points and K go in unchanged.
- OpenCV puts pixel centres at integers. We subtract 0.5 from the points *and* from cx, cy. (Since the
  projection is affine in (u, v) the two shifts cancel exactly; we do both so the numbers OpenCV sees are the
  ones it expects, and so a future change of only one side cannot silently break it.)

Degenerate input (fewer than 4 finite correspondences, coincident or collinear 3D points, collinear image
points, NaN/inf) produces a ``PnPResult`` with ``T_cam_world=None`` and a reason; no exception escapes for bad
*data* (only for arrays of the wrong shape, which is a caller bug), and no identity pose ever stands in for a
failure.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import make_pose

log = logging.getLogger(__name__)

try:  # poselib is a hard dependency in setup.py, but keep the OpenCV path usable without it.
    import poselib  # type: ignore

    HAVE_POSELIB = True
except ImportError:  # pragma: no cover - exercised only where poselib is missing
    poselib = None
    HAVE_POSELIB = False

BACKENDS = ("auto", "poselib", "opencv")
MIN_POINTS = 4  # P3P needs 3 + 1 to disambiguate; fewer is degenerate by definition.


@dataclass
class PnPResult:
    """Outcome of one PnP + RANSAC solve.

    T_cam_world: [4, 4] world-to-camera pose, or None when no pose was found (``reason`` says why).
    inliers: [N] bool over the *input* correspondences (False for rows dropped as non-finite).
    num_inliers: inliers.sum().
    reason: empty on success; otherwise a human-readable reason.
    backend: "poselib" or "opencv" (which one produced the pose), "" when none ran.
    """

    T_cam_world: np.ndarray | None
    inliers: np.ndarray
    num_inliers: int
    reason: str = ""
    backend: str = ""

    @property
    def success(self) -> bool:
        return self.T_cam_world is not None


def _failure(n: int, reason: str, backend: str = "") -> PnPResult:
    return PnPResult(None, np.zeros(n, dtype=bool), 0, reason, backend)


def reprojection_errors(
    T_cam_world: np.ndarray, points2d: np.ndarray, points3d: np.ndarray, camera: PinholeCamera
) -> np.ndarray:
    """Pixel reprojection error [N] of points3d [N, 3] against points2d [N, 2]; +inf for points behind the
    camera (z <= 1e-9) so that they can never count as inliers."""
    T = np.asarray(T_cam_world, dtype=np.float64)
    Xc = np.asarray(points3d, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    z = Xc[:, 2]
    ok = z > 1e-9
    zs = np.where(ok, z, 1.0)
    u = camera.fx * Xc[:, 0] / zs + camera.cx
    v = camera.fy * Xc[:, 1] / zs + camera.cy
    err = np.hypot(u - points2d[:, 0], v - points2d[:, 1])
    return np.where(ok, err, np.inf)


def _spread_degeneracy(pts: np.ndarray, what: str, scale_eps: float) -> str:
    """'' when pts [N, d] span at least a 2-D affine subspace, else a reason (coincident / collinear)."""
    c = pts - pts.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    if s[0] <= scale_eps:
        return f"{what} are all coincident"
    if s[1] <= 1e-6 * s[0]:
        return f"{what} are collinear"
    return ""


def _check_inputs(points2d: np.ndarray, points3d: np.ndarray) -> tuple[np.ndarray, str]:
    """-> (finite-row mask [N], degeneracy reason or '')."""
    finite = np.isfinite(points2d).all(axis=1) & np.isfinite(points3d).all(axis=1)
    n_ok = int(finite.sum())
    if n_ok < MIN_POINTS:
        dropped = len(finite) - n_ok
        extra = f" ({dropped} non-finite dropped)" if dropped else ""
        return finite, f"too few correspondences for PnP: {n_ok} < {MIN_POINTS}{extra}"
    p3 = points3d[finite]
    p2 = points2d[finite]
    reason = _spread_degeneracy(p3, "3D points", 1e-9 * max(1.0, float(np.abs(p3).max())))
    if not reason:
        reason = _spread_degeneracy(p2, "image points", 1e-9)
    return finite, reason


def _solve_poselib(p2, p3, camera, threshold_px, max_iterations, min_iterations, confidence, seed):
    cam = {
        "model": "PINHOLE",
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)],
    }
    ransac = {
        "max_reproj_error": float(threshold_px),
        "max_iterations": int(max_iterations),
        "min_iterations": int(min(min_iterations, max_iterations)),
        "success_prob": float(confidence),
        "seed": int(seed),
    }
    pose, info = poselib.estimate_absolute_pose(p2, p3, cam, ransac, {})
    if int(info.get("num_inliers", 0)) == 0:
        return None
    return make_pose(np.asarray(pose.R), np.asarray(pose.t))


def _solve_opencv(p2, p3, camera, threshold_px, max_iterations, confidence, seed):
    import cv2

    # OpenCV: integer pixel centres -> shift both the points and the principal point by -0.5 (see module doc).
    K = camera.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    img = np.ascontiguousarray(p2 - 0.5, dtype=np.float64)
    obj = np.ascontiguousarray(p3, dtype=np.float64)
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj,
        img,
        K,
        None,
        iterationsCount=int(max_iterations),
        reprojectionError=float(threshold_px),
        confidence=float(confidence),
        flags=cv2.SOLVEPNP_AP3P,
    )
    if not ok or inl is None or len(inl) < MIN_POINTS:
        return None
    idx = inl.ravel()
    # LM on the inliers, then once more on the re-evaluated inlier set: RANSAC's minimal-sample pose is not
    # least-squares optimal, and the refined pose can pick up inliers the minimal one missed.
    for _ in range(2):
        rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        T = make_pose(R, tvec.ravel())
        err = reprojection_errors(T, p2, p3, camera)
        new_idx = np.flatnonzero(err < threshold_px)
        if len(new_idx) < MIN_POINTS:
            break
        idx = new_idx
    R, _ = cv2.Rodrigues(rvec)
    return make_pose(R, tvec.ravel())


def solve_pnp_ransac(
    points2d: np.ndarray,
    points3d: np.ndarray,
    camera: PinholeCamera,
    threshold_px: float = 12.0,
    max_iterations: int = 100_000,
    min_iterations: int = 1_000,
    confidence: float = 0.99999,
    backend: str = "auto",
    seed: int = 0,
) -> PnPResult:
    """Robust absolute pose from 2D-3D correspondences.

    points2d: [N, 2] pixels, centres at +0.5 (project convention). points3d: [N, 3] world (map) coordinates.
    camera: the undistorted pinhole camera the pixels belong to.
    threshold_px: RANSAC inlier threshold; max/min_iterations bound RANSAC (OpenCV has no minimum: ignored there);
    confidence: RANSAC success probability. backend: "auto" (poselib, OpenCV if poselib is missing or fails),
    "poselib" or "opencv". seed: RANSAC seed, so results are reproducible.
    Returns a PnPResult; inliers are re-evaluated on the final pose for both backends (same definition:
    reprojection error < threshold_px and positive depth).
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown PnP backend {backend!r}; expected one of {BACKENDS}")
    p2_all = np.asarray(points2d, dtype=np.float64)
    p3_all = np.asarray(points3d, dtype=np.float64)
    if p2_all.ndim != 2 or p2_all.shape[1] != 2 or p3_all.ndim != 2 or p3_all.shape[1] != 3:
        raise ValueError(f"expected points2d [N, 2] and points3d [N, 3], got {p2_all.shape} and {p3_all.shape}")
    if len(p2_all) != len(p3_all):
        raise ValueError(f"points2d and points3d differ in length: {len(p2_all)} vs {len(p3_all)}")
    n = len(p2_all)
    if n < MIN_POINTS:
        return _failure(n, f"too few correspondences for PnP: {n} < {MIN_POINTS}")
    finite, reason = _check_inputs(p2_all, p3_all)
    if reason:
        return _failure(n, reason)
    p2 = p2_all[finite]
    p3 = p3_all[finite]

    order = ["poselib", "opencv"] if backend == "auto" else [backend]
    if backend == "auto" and not HAVE_POSELIB:
        order = ["opencv"]
    T = None
    used = ""
    errors: list[str] = []
    for name in order:
        try:
            if name == "poselib":
                if not HAVE_POSELIB:
                    errors.append("poselib is not installed")
                    continue
                T = _solve_poselib(p2, p3, camera, threshold_px, max_iterations, min_iterations, confidence, seed)
            else:
                T = _solve_opencv(p2, p3, camera, threshold_px, max_iterations, confidence, seed)
        except Exception as exc:  # a solver crash on odd data must not take the localizer down
            log.warning("PnP backend %s raised %s: %s", name, type(exc).__name__, exc)
            errors.append(f"{name} raised {type(exc).__name__}: {exc}")
            T = None
        if T is not None and np.all(np.isfinite(T)):
            used = name
            break
        if T is not None:
            errors.append(f"{name} returned a non-finite pose")
            T = None
        else:
            errors.append(f"{name} found no pose")
    if T is None:
        return _failure(n, "PnP RANSAC found no pose (" + "; ".join(errors) + ")")

    err = reprojection_errors(T, p2, p3, camera)
    inl_local = err < threshold_px
    num = int(inl_local.sum())
    if num < MIN_POINTS:
        return _failure(n, f"PnP pose has only {num} inliers within {threshold_px:g} px", used)
    deg = _spread_degeneracy(p3[inl_local], "inlier 3D points", 1e-9 * max(1.0, float(np.abs(p3).max())))
    if deg:
        return _failure(n, f"PnP pose rejected: {deg}", used)
    inliers = np.zeros(n, dtype=bool)
    inliers[np.flatnonzero(finite)[inl_local]] = True
    return PnPResult(T, inliers, num, "", used)
