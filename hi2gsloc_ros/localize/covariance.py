"""Calibrated pose covariance: the Gauss-Newton covariance of the final PnP made honest for a filter.

``gate.pose_covariance`` is σ² (JᵀJ)⁻¹ of the final PnP's inliers: with ~1000 inliers at 0.5 px it says a few
centimetres, while the poses are off by a fraction of a ground pixel in a way the residuals do not show (the map's
own bias: its Gaussians, their fitted features and rendered depth, not the matching noise). Measured on the
benchmarks (benchmarks/bench_covariance.py, results in benchmarks/results/covariance.md) the published raw
covariance had a median NEES of 10-35 (6 expected) and a vertical error/σ of 2.5-6 (2026-12-17): an EKF fusing it
would have trusted the pose far too much. Most of that was the map's vertical bias, which the surface depth
removed (``render.rasterizer``): on 2026-12-22 the raw covariance floored by the node had a median NEES of 1.3-2.1
and the constants below (fitted before) are conservative (2σ coverage 95-100 %). A refit then drives every floor
to its minimum at inflation 1 and would need an inflation below 1 to tighten further; the model does not go below
the Hessian's covariance (it only adds uncertainty), so the constants stay.

The model, per kind of pose ("cold": a cold relocalization, sparse + dense + photometric; "tracking": a tracked
frame, photometric from the prediction):

    C = inflation² · C_raw + diag(σ_floor²)
    σ_floor = (h·gsd, h·gsd, v·gsd, rp, rp, yaw)   (x, y, z in metres; rotations about the map axes in radians)

gsd = metres per fine pixel at the ground below the camera (``Localizer.gsd_at``): the errors scale with it
(0.3 m at 80 m, 0.6 m at 150 m for the same pixel error). The inflation keeps the Hessian's shape and
correlations (a weak geometry, few inliers, still widens the covariance), the floor is the map bias the
residuals cannot see, separately for the horizontal and the vertical axes (a nadir camera measures height
through the image scale, worse than the position). The constants are fitted by bench_covariance.py on some
scenes and checked on others (the defaults below; see covariance.md for which scenes and the figures).

Raising variances (a positive inflation of a PSD matrix plus a positive diagonal) keeps C symmetric positive
definite, and C grows monotonically with C_raw and with gsd. No ROS here (layer 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

KINDS = ("cold", "tracking")
MODEL_FIELDS = ("inflation", "horizontal_gsd", "vertical_gsd", "roll_pitch_deg", "yaw_deg")


@dataclass(frozen=True)
class CovarianceModel:
    """Constants of one kind of pose. inflation: factor on the Hessian standard deviations (variances ×
    inflation²); horizontal_gsd / vertical_gsd: floor standard deviation of x, y / z in ground pixels (× gsd);
    roll_pitch_deg / yaw_deg: floor standard deviation of the rotations about the map's x, y / z axes."""

    inflation: float
    horizontal_gsd: float
    vertical_gsd: float
    roll_pitch_deg: float
    yaw_deg: float

    def __post_init__(self) -> None:
        for name in MODEL_FIELDS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"covariance.{name} must be a finite number > 0, got {v!r}")

    def floor_sigmas(self, gsd_m: float) -> np.ndarray:
        """[6] floor standard deviations (m, m, m, rad, rad, rad) at ground sample distance ``gsd_m``."""
        h, v = self.horizontal_gsd * gsd_m, self.vertical_gsd * gsd_m
        rp, y = math.radians(self.roll_pitch_deg), math.radians(self.yaw_deg)
        return np.array([h, h, v, rp, rp, y])


@dataclass(frozen=True)
class CovarianceConfig:
    """Calibration of the published pose covariance (``localize.covariance``): a CovarianceModel per kind of pose,
    as flat ``<kind>_<constant>`` fields (one key each in config/hi2gsloc.yaml and as node parameters). The
    defaults are fitted by benchmarks/bench_covariance.py (see benchmarks/results/covariance.md: fit and check
    scenes, figures). enabled False: the raw Gauss-Newton covariance is published (over-confident; comparisons
    only)."""

    enabled: bool = True
    # fitted on procedural_80m_nadir, aukerman_80m_tilt30, seneca_150m_nadir (40 cold poses)
    cold_inflation: float = 1.0
    cold_horizontal_gsd: float = 0.268
    cold_vertical_gsd: float = 0.37
    cold_roll_pitch_deg: float = 0.071
    cold_yaw_deg: float = 0.001  # the Hessian's yaw σ (~0.02°) already covers the yaw errors
    # fitted on the procedural_150m_nadir and aukerman_150m_tilt30 flights (106 tracked poses)
    tracking_inflation: float = 1.0
    tracking_horizontal_gsd: float = 0.325
    tracking_vertical_gsd: float = 0.567
    tracking_roll_pitch_deg: float = 0.085
    tracking_yaw_deg: float = 0.006

    def __post_init__(self) -> None:
        for kind in KINDS:
            self.model(kind)  # validates the constants, naming the field

    def model(self, kind: str) -> CovarianceModel:
        if kind not in KINDS:
            raise ValueError(f"covariance kind must be one of {KINDS}, got {kind!r}")
        kw = {name: getattr(self, f"{kind}_{name}") for name in MODEL_FIELDS}
        try:
            return CovarianceModel(**kw)
        except ValueError as e:
            raise ValueError(str(e).replace("covariance.", f"covariance.{kind}_", 1)) from None


def calibrated_covariance(raw_cov: np.ndarray, gsd_m: float, kind: str,
                          config: CovarianceConfig | None = None) -> np.ndarray:
    """The covariance to publish [6, 6] over (x, y, z, rot x, rot y, rot z) of the camera pose in the map frame
    (m², rad²; rotations about the map axes, the ROS PoseWithCovariance convention).

    raw_cov [6, 6]: ``gate.pose_covariance`` of the final PnP (symmetric positive semi-definite); gsd_m: metres per
    fine pixel at the ground (``Localizer.gsd_at``); kind: "cold" or "tracking". Bad input -> ValueError naming it.
    """
    cfg = config if config is not None else CovarianceConfig()
    model = cfg.model(kind)
    C = np.asarray(raw_cov, dtype=np.float64)
    if C.shape != (6, 6):
        raise ValueError(f"raw covariance must be 6x6, got shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError("raw covariance has non-finite entries")
    g = float(gsd_m)
    if not math.isfinite(g) or g <= 0:
        raise ValueError(f"gsd_m must be a finite number > 0, got {gsd_m!r}")
    C = 0.5 * (C + C.T)
    scale = max(float(np.max(np.abs(np.diag(C)))), 1e-300)
    if float(np.min(np.linalg.eigvalsh(C))) < -1e-9 * scale:
        raise ValueError("raw covariance is not positive semi-definite")
    if not cfg.enabled:
        return C
    return model.inflation**2 * C + np.diag(model.floor_sigmas(g) ** 2)
