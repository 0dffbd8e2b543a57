"""Calibrated pose covariance (localize/covariance.py): PSD, monotone in the raw covariance and the GSD, one model
per kind, clear errors on bad input; the raw input is a real gate.pose_covariance of a PnP on a synthetic view."""

import dataclasses
import math

import numpy as np
import pytest

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.localize.covariance import (
    KINDS,
    MODEL_FIELDS,
    CovarianceConfig,
    CovarianceModel,
    calibrated_covariance,
)
from hi2gsloc_ros.localize.gate import pose_covariance
from hi2gsloc_ros.settings import settings_from_dict

CAM = PinholeCamera(300.0, 300.0, 160.0, 120.0, 320, 240)
T0 = look_at(np.array([0.0, 0.0, 80.0]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
GSD = 80.0 / CAM.fx


def _raw(n: int = 300, noise_px: float = 0.7, seed: int = 0) -> np.ndarray:
    """pose_covariance [6, 6] of T0 from n ground points seen with noise_px of pixel noise."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-3, 3, n)]
    Xc = X @ T0[:3, :3].T + T0[:3, 3]
    uv = np.stack([CAM.fx * Xc[:, 0] / Xc[:, 2] + CAM.cx, CAM.fy * Xc[:, 1] / Xc[:, 2] + CAM.cy], 1)
    return pose_covariance(T0, uv + rng.normal(0, noise_px, uv.shape), X, CAM)


def _is_psd_difference(big: np.ndarray, small: np.ndarray) -> bool:
    return float(np.min(np.linalg.eigvalsh(big - small))) >= -1e-15


@pytest.mark.parametrize("kind", KINDS)
def test_symmetric_positive_definite_and_above_floor(kind):
    raw = _raw()
    C = calibrated_covariance(raw, GSD, kind)
    model = CovarianceConfig().model(kind)
    assert C.shape == (6, 6)
    np.testing.assert_allclose(C, C.T, atol=0)
    assert float(np.min(np.linalg.eigvalsh(C))) > 0
    # every variance at least the floor and at least the inflated raw variance
    assert np.all(np.diag(C) >= model.floor_sigmas(GSD) ** 2)
    assert np.all(np.diag(C) >= model.inflation**2 * np.diag(raw) * (1 - 1e-12))
    # the calibrated covariance is never below the raw one (it only adds uncertainty)
    assert _is_psd_difference(C, raw)


def test_formula_and_correlations_kept():
    model = CovarianceModel(inflation=2.0, horizontal_gsd=0.5, vertical_gsd=1.5, roll_pitch_deg=0.05, yaw_deg=0.02)
    cfg = CovarianceConfig(cold_inflation=2.0, cold_horizontal_gsd=0.5, cold_vertical_gsd=1.5,
                           cold_roll_pitch_deg=0.05, cold_yaw_deg=0.02)
    assert cfg.model("cold") == model
    raw = _raw()
    C = calibrated_covariance(raw, 0.4, "cold", cfg)
    floor = np.array([0.2, 0.2, 0.6, math.radians(0.05), math.radians(0.05), math.radians(0.02)]) ** 2
    np.testing.assert_allclose(C, 4.0 * raw + np.diag(floor), rtol=1e-12)
    # off-diagonal terms (position-rotation coupling of the PnP) scale with the inflation, not dropped
    np.testing.assert_allclose(C[0, 4], 4.0 * raw[0, 4], rtol=1e-12)


def test_monotone_in_gsd_and_raw_covariance():
    raw = _raw()
    for kind in KINDS:
        small, big = calibrated_covariance(raw, 0.3, kind), calibrated_covariance(raw, 0.6, kind)
        assert _is_psd_difference(big, small)
        assert np.all(np.diag(big)[:3] > np.diag(small)[:3])
        # a weaker geometry (fewer points, more noise) gives a covariance at least as large
        weaker = _raw(n=30, noise_px=2.0, seed=1)
        raw_bigger = raw + weaker  # raw + a PSD matrix
        assert _is_psd_difference(calibrated_covariance(raw_bigger, 0.3, kind), small)


def test_kinds_use_their_own_model():
    cold = CovarianceModel(inflation=1.0, horizontal_gsd=1.0, vertical_gsd=1.0, roll_pitch_deg=0.1, yaw_deg=0.1)
    track = CovarianceModel(inflation=3.0, horizontal_gsd=0.2, vertical_gsd=0.4, roll_pitch_deg=0.02, yaw_deg=0.01)
    cfg = CovarianceConfig(**{f"{k}_{n}": getattr(m, n) for k, m in (("cold", cold), ("tracking", track))
                              for n in MODEL_FIELDS})
    raw = _raw()
    np.testing.assert_allclose(calibrated_covariance(raw, GSD, "cold", cfg), raw + np.diag(cold.floor_sigmas(GSD) ** 2))
    np.testing.assert_allclose(calibrated_covariance(raw, GSD, "tracking", cfg),
                               9.0 * raw + np.diag(track.floor_sigmas(GSD) ** 2))
    with pytest.raises(ValueError, match="kind must be one of"):
        calibrated_covariance(raw, GSD, "sparse", cfg)


def test_disabled_returns_the_raw_covariance():
    raw = _raw()
    np.testing.assert_allclose(calibrated_covariance(raw, GSD, "cold", CovarianceConfig(enabled=False)), raw)


@pytest.mark.parametrize(
    "raw, gsd, match",
    [
        (np.eye(3), 0.3, "must be 6x6"),
        (np.full((6, 6), np.nan), 0.3, "non-finite"),
        (np.diag([1.0, 1.0, -1.0, 1.0, 1.0, 1.0]), 0.3, "not positive semi-definite"),
        (np.eye(6), 0.0, "gsd_m must be a finite number > 0"),
        (np.eye(6), -0.2, "gsd_m must be a finite number > 0"),
        (np.eye(6), float("nan"), "gsd_m must be a finite number > 0"),
    ],
)
def test_bad_input_is_a_clear_error(raw, gsd, match):
    with pytest.raises(ValueError, match=match):
        calibrated_covariance(raw, gsd, "cold")


@pytest.mark.parametrize("name", ["inflation", "horizontal_gsd", "vertical_gsd", "roll_pitch_deg", "yaw_deg"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("inf"), True])
def test_bad_constants_are_a_clear_error(name, value):
    kw = {"inflation": 1.0, "horizontal_gsd": 1.0, "vertical_gsd": 1.0, "roll_pitch_deg": 0.1, "yaw_deg": 0.1}
    kw[name] = value
    with pytest.raises(ValueError, match=f"covariance.{name} must be a finite number > 0"):
        CovarianceModel(**kw)


def test_config_from_a_settings_dict():
    """The shape a LocalizerConfig section takes from config/hi2gsloc.yaml: flat keys, the others at their
    defaults; frozen."""
    cfg = settings_from_dict(CovarianceConfig, {"tracking_inflation": 2.5})
    assert cfg.model("tracking").inflation == 2.5
    assert cfg.model("cold") == CovarianceConfig().model("cold")
    assert cfg.tracking_horizontal_gsd == CovarianceConfig().tracking_horizontal_gsd
    with pytest.raises(ValueError, match="unknown"):
        settings_from_dict(CovarianceConfig, {"tracking_inflaton": 2.5})
    with pytest.raises(ValueError, match="covariance.cold_inflation must be a finite number > 0"):
        settings_from_dict(CovarianceConfig, {"cold_inflation": -1.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.enabled = False  # type: ignore[misc]
