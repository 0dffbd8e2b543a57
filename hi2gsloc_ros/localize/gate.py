"""Consistency gate, confidence and pose covariance (METHOD.md §6).

The gate decides the status of a localization from its stage estimates:
- "failed": the sparse stage produced no pose, or the final supporting stage has too few inliers, or dense
  refinement was configured but none of its iterations produced a pose (the sparse pose is then unverified and,
  in practice, usually wrong: the render at that pose could not be matched).
- "unreliable": a pose exists but the rotation between two consecutive iterates (sparse -> dense_1 -> ... ->
  dense_n, iterations that produced no pose skipped) exceeds ``max_rotation_deg`` (Hi²-GSLoc: 20°), using the
  clamped-trace angle of ``geometry.rotation_angle_deg``. Optionally also a camera-centre jump beyond
  ``max_translation_m``. Or a stage converged beyond its jump limit from the pose before it
  (``StageEstimate.disagrees``: the photometric stage a few GSD or degrees away from the dense pose).
- "valid" otherwise.
Every decision carries a reason string.

``pose_confidence`` maps the final inlier count and inlier ratio to [0, 1]; ``pose_covariance`` gives a 6×6
covariance of the camera pose in the map frame from the Gauss-Newton Hessian of the final PnP's reprojection
error; ``covariance_confidence`` is the probability, under the calibrated covariance, that the pose is within
``CONFIDENCE_RADIUS_GSD`` ground pixels and ``CONFIDENCE_RADIUS_DEG`` of the truth. A published confidence is
the product of the two (inlier support × geometry): the count and ratio say whether the solution is supported at
all, the covariance says how well the supporting points constrain it (few or clustered points, a coarse ground
resolution widen it). Among well-supported poses neither ranks sub-GSD errors, which come from the map
(benchmarks/results/tracking.md, ρ); what the product separates is a weak pose from a strong one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import camera_center, rotation_angle_deg
from hi2gsloc_ros.localize.result import FAILED, UNRELIABLE, VALID, StageEstimate


@dataclass
class GateDecision:
    status: str  # "valid" | "unreliable" | "failed"
    reason: str
    # Rotation change in degrees between each pair of consecutive iterates that both had a pose.
    rotation_changes_deg: list[float] = field(default_factory=list)
    translation_changes_m: list[float] = field(default_factory=list)
    final_stage: str = ""  # name of the stage whose pose is final ("sparse", "dense_3", ...)

    @property
    def max_rotation_change_deg(self) -> float:
        return max(self.rotation_changes_deg, default=0.0)


def consistency_gate(
    sparse: StageEstimate | None,
    dense: list[StageEstimate],
    *,
    max_rotation_deg: float = 20.0,
    max_translation_m: float | None = None,
    min_sparse_inliers: int = 4,
    min_dense_inliers: int = 4,
    dense_expected: bool = True,
    min_dense_inlier_ratio: float = 0.0,
) -> GateDecision:
    """Status of a localization from its stages (see module doc).

    sparse: the sparse stage; dense: the dense iterations in order (entries with T_cam_world None kept the
    previous pose). dense_expected: False for a sparse-only configuration (0 dense iterations), where the
    inlier check alone decides.
    """
    if sparse is None or sparse.T_cam_world is None:
        why = sparse.reason if sparse is not None and sparse.reason else "no sparse estimate"
        return GateDecision(FAILED, f"sparse stage produced no pose: {why}")
    if sparse.num_inliers < min_sparse_inliers:
        return GateDecision(FAILED, f"sparse stage has {sparse.num_inliers} inliers < {min_sparse_inliers}",
                            final_stage="sparse")

    iterates = [sparse] + [d for d in dense if d.T_cam_world is not None]
    final = iterates[-1]
    if dense_expected and len(iterates) == 1:
        reasons = "; ".join(f"{d.name}: {d.reason}" for d in dense if d.reason) or "no dense iterations ran"
        return GateDecision(FAILED, f"dense refinement produced no pose, sparse pose unverified ({reasons})",
                            final_stage="sparse")
    min_final = min_dense_inliers if final is not sparse else min_sparse_inliers
    if final.num_inliers < min_final:
        return GateDecision(FAILED, f"{final.name} has {final.num_inliers} inliers < {min_final}",
                            final_stage=final.name)

    # A dense iterate whose PnP explains only a small share of its matches has locked onto a wrong pose (on the
    # benchmark scenes of 2026-12-12, a 166°-flipped pose whose iterates agreed within 17° explained well under a
    # fifth of its matches, correct poses a third or more).
    last_dense = next((d for d in reversed(dense) if d.T_cam_world is not None and d.name.startswith("dense")), None)
    if last_dense is not None and min_dense_inlier_ratio > 0 and last_dense.num_matches > 0:
        ratio = last_dense.num_inliers / last_dense.num_matches
        if ratio < min_dense_inlier_ratio:
            return GateDecision(UNRELIABLE, f"{last_dense.name} explains only {ratio:.0%} of its matches "
                                            f"(< {min_dense_inlier_ratio:.0%})", final_stage=final.name)

    # A stage that converged far from the pose it started at and was refused for it (the photometric stage beyond
    # its jump limit) is evidence against that pose: 640x480 queries on a 320 px map (2026-12-22), a dense pose
    # 2.6 m / 1.7° off whose photometric stage converged 2.5 m / 1.65° away (towards the truth) would otherwise
    # have been valid. The recorded benchmarks have no such refusal on a valid pose (the 12-scene matrix and the
    # families of 2026-12-22: the photometric stage accepted on every query).
    disagreeing = next((d for d in dense if d.disagrees), None)
    if disagreeing is not None:
        return GateDecision(UNRELIABLE, f"{disagreeing.name} disagrees with {final.name}: {disagreeing.reason}",
                            final_stage=final.name)

    rot, trans = [], []
    worst_rot, worst_trans = None, None
    for a, b in zip(iterates[:-1], iterates[1:]):
        T_a, T_b = a.T_cam_world, b.T_cam_world
        assert T_a is not None and T_b is not None  # iterates holds only stages that produced a pose (above)
        th = rotation_angle_deg(T_a[:3, :3], T_b[:3, :3])
        dt = float(np.linalg.norm(camera_center(T_a) - camera_center(T_b)))
        rot.append(th)
        trans.append(dt)
        if th > max_rotation_deg and worst_rot is None:
            worst_rot = (a.name, b.name, th)
        if max_translation_m is not None and dt > max_translation_m and worst_trans is None:
            worst_trans = (a.name, b.name, dt)
    if worst_rot is not None:
        name_a, name_b, th = worst_rot
        return GateDecision(UNRELIABLE,
                            f"rotation changed by {th:.1f} deg between {name_a} and {name_b} "
                            f"(> {max_rotation_deg:g} deg)", rot, trans, final.name)
    if worst_trans is not None:
        name_a, name_b, dt = worst_trans
        return GateDecision(UNRELIABLE,
                            f"camera moved {dt:.2f} m between {name_a} and {name_b} (> {max_translation_m:g} m)",
                            rot, trans, final.name)
    if len(iterates) == 1:
        reason = f"sparse only ({sparse.num_inliers} inliers)"
    else:
        reason = (f"consistent: max rotation change {max(rot):.2f} deg over {len(iterates) - 1} steps, "
                  f"{final.name} {final.num_inliers} inliers")
    return GateDecision(VALID, reason, rot, trans, final.name)


def pose_confidence(
    num_inliers: int, num_matches: int, min_inliers: int = 4, count_scale: float = 50.0, good_ratio: float = 0.5
) -> float:
    """Confidence in [0, 1] = count term × ratio term.

    count term = 1 − exp(−(n − min_inliers) / count_scale): 0 at the minimum, 0.63 at min + 50, ~1 beyond
    min + 200 inliers (RANSAC on a few hundred inliers is reliable). ratio term = min(1, ratio / good_ratio) with
    ratio = inliers / matches: a pose supported by half of the matches or more gets the full ratio term; a
    pose found among mostly outliers is scaled down linearly. 0 for fewer than min_inliers.
    """
    if num_inliers < min_inliers or num_matches <= 0:
        return 0.0
    count = 1.0 - math.exp(-(num_inliers - min_inliers) / count_scale)
    ratio = min(1.0, (num_inliers / num_matches) / good_ratio)
    return float(np.clip(count * ratio, 0.0, 1.0))


# A pose counts as right, for its confidence, when it is within this many ground pixels and degrees of the truth.
CONFIDENCE_RADIUS_GSD = 1.0
CONFIDENCE_RADIUS_DEG = 0.25


def _chi2_3_cdf(x: float) -> float:
    """P(χ² with 3 degrees of freedom ≤ x), closed form: erf(√(x/2)) − √(2x/π) e^(−x/2)."""
    if x <= 0:
        return 0.0
    return float(math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0))


def covariance_confidence(covariance: np.ndarray | None, gsd_m: float) -> float:
    """P(position error ≤ CONFIDENCE_RADIUS_GSD · gsd_m) × P(rotation error ≤ CONFIDENCE_RADIUS_DEG) in [0, 1],
    each for an isotropic Gaussian with the mean variance of the 6×6 ``covariance``'s position (m²) / rotation
    (rad²) block: a χ² with 3 degrees of freedom at radius² / (trace / 3). No covariance, or a non-finite one:
    0.5 (the geometry is unknown, neither trusted nor refused)."""
    if covariance is None:
        return 0.5
    C = np.asarray(covariance, dtype=np.float64)
    if C.shape != (6, 6) or not np.all(np.isfinite(C)) or gsd_m <= 0:
        return 0.5
    var_pos = max(float(np.trace(C[:3, :3])) / 3.0, 1e-18)
    var_rot = max(float(np.trace(C[3:, 3:])) / 3.0, 1e-18)
    p_pos = _chi2_3_cdf((CONFIDENCE_RADIUS_GSD * gsd_m) ** 2 / var_pos)
    p_rot = _chi2_3_cdf(math.radians(CONFIDENCE_RADIUS_DEG) ** 2 / var_rot)
    return float(np.clip(p_pos * p_rot, 0.0, 1.0))


def reprojection_jacobian(
    T_cam_world: np.ndarray, points3d: np.ndarray, camera: PinholeCamera
) -> tuple[np.ndarray, np.ndarray]:
    """Projections [N, 2] and their Jacobian [N, 2, 6] w.r.t. the camera pose in the map frame.

    Parameters (δc, δθ): camera centre C' = C + δc and orientation R_world_cam' = Exp(δθ) R_world_cam (a
    rotation about map-frame axes), the convention of ROS PoseWithCovariance. With X_c = R_cw (X − C):
    ∂X_c/∂δc = −R_cw, ∂X_c/∂δθ = R_cw [X − C]×.
    """
    T = np.asarray(T_cam_world, dtype=np.float64)
    R_cw = T[:3, :3]
    C = camera_center(T)
    d = np.asarray(points3d, dtype=np.float64) - C  # [N, 3]
    Xc = d @ R_cw.T
    x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    zi = 1.0 / z
    uv = np.stack([camera.fx * x * zi + camera.cx, camera.fy * y * zi + camera.cy], axis=1)
    dpi = np.zeros((len(d), 2, 3))
    dpi[:, 0, 0] = camera.fx * zi
    dpi[:, 0, 2] = -camera.fx * x * zi * zi
    dpi[:, 1, 1] = camera.fy * zi
    dpi[:, 1, 2] = -camera.fy * y * zi * zi
    skew = np.zeros((len(d), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -d[:, 2], d[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = d[:, 2], -d[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -d[:, 1], d[:, 0]
    dX = np.concatenate([np.broadcast_to(-R_cw, (len(d), 3, 3)), R_cw[None] @ skew], axis=2)  # [N, 3, 6]
    return uv, dpi @ dX


def pose_covariance(
    T_cam_world: np.ndarray,
    points2d: np.ndarray,
    points3d: np.ndarray,
    camera: PinholeCamera,
    *,
    pixel_sigma_floor: float = 0.5,
    position_sigma_floor_m: float = 0.01,
    rotation_sigma_floor_deg: float = 0.01,
) -> np.ndarray:
    """6×6 covariance of (x, y, z, rot x, rot y, rot z) of the camera pose in the map frame (metres², rad²).

    points2d [N, 2] / points3d [N, 3]: the final PnP's inliers. Cov = σ² (JᵀJ)⁻¹ with J the reprojection
    Jacobian (``reprojection_jacobian``) and σ² = max(Σ r² / (2N − 6), pixel_sigma_floor²) the residual
    variance (floored: with exact synthetic matches it would be 0, and real sub-pixel matching is not better
    than ~0.5 px). Directions the points do not constrain get a huge variance (a tiny ridge keeps the inverse
    finite). Finally the diagonal gets the floors added (never a zero or over-confident covariance for a filter
    that will fuse it). Fewer than 4 points: a diagonal of 1e6 (unknown).
    """
    p2 = np.asarray(points2d, dtype=np.float64)
    p3 = np.asarray(points3d, dtype=np.float64)
    floors = np.array([position_sigma_floor_m] * 3 + [math.radians(rotation_sigma_floor_deg)] * 3) ** 2
    if len(p2) < 4:
        return np.diag(np.full(6, 1e6))
    uv, J = reprojection_jacobian(T_cam_world, p3, camera)
    r = (uv - p2).reshape(-1)
    Jm = J.reshape(-1, 6)
    dof = max(len(r) - 6, 1)
    sigma2 = max(float(r @ r) / dof, pixel_sigma_floor**2)
    H = Jm.T @ Jm
    ridge = 1e-12 * max(float(np.trace(H)), 1e-12)
    cov = sigma2 * np.linalg.inv(H + ridge * np.eye(6))
    cov = 0.5 * (cov + cov.T) + np.diag(floors)
    return cov
