"""Frame conversions and covariance handling, against hand-derived expectations and scipy."""

from __future__ import annotations

import datetime
import math

import numpy as np
import pytest

from hi2gsloc_ros.geometry.geodesy import GeoOrigin, GeoOriginError, enu_to_gps_input_lla
from hi2gsloc_ros.geometry.poses import invert_pose, look_at, make_pose, quat_to_rotmat, rotmat_to_quat
from hi2gsloc_ros.mavlink import frames
from hi2gsloc_ros.mavlink.frames import (
    COVARIANCE_DIAGONAL_INDICES,
    ExtrinsicsError,
    extrinsics_T_body_cam,
    pack_covariance_upper_triangle,
    pose_enu_flu_to_ned_frd,
    unpack_covariance_upper_triangle,
)
from hi2gsloc_ros.mavlink.messages import (
    gps_week_and_ms,
    make_vehicle_estimate,
    origin_e7,
    quality_from_confidence,
    set_gps_global_origin_message,
)

from .helpers import euler_zyx_from_wxyz, yaw_pose

FLOORS = dict(min_position_variance=1e-4, min_angle_variance=1e-6, fallback_position_std_m=0.5,
              fallback_angle_std_rad=math.radians(3.0))


def test_facing_east_is_ned_yaw_plus_90():
    p, q = pose_enu_flu_to_ned_frd(yaw_pose(0, 0, 0, 0.0))
    roll, pitch, yaw = euler_zyx_from_wxyz(q)
    assert yaw == pytest.approx(90.0, abs=1e-9)
    assert roll == pytest.approx(0.0, abs=1e-9) and pitch == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("enu_yaw, ned_yaw", [(30.0, 60.0), (90.0, 0.0), (180.0, -90.0), (-45.0, 135.0)])
def test_enu_yaw_to_ned_heading(enu_yaw, ned_yaw):
    _, q = pose_enu_flu_to_ned_frd(yaw_pose(0, 0, 0, enu_yaw))
    assert euler_zyx_from_wxyz(q)[2] == pytest.approx(ned_yaw, abs=1e-9)


def test_position_swap():
    p, _ = pose_enu_flu_to_ned_frd(yaw_pose(1.0, 2.0, 3.0, 10.0))
    np.testing.assert_allclose(p, [2.0, 1.0, -3.0])


def test_quaternion_route_matches_matrix_route_for_a_tilted_pose():
    # Independent route: R_ned_frd = P R_enu_flu F, F = diag(1, -1, -1) (FRD axes in FLU).
    rng = np.random.default_rng(3)
    for _ in range(20):
        q_rand = rng.normal(size=4)
        T = make_pose(quat_to_rotmat(q_rand), rng.normal(size=3))
        _, q = pose_enu_flu_to_ned_frd(T)
        P = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
        expected = P @ T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        np.testing.assert_allclose(quat_to_rotmat(q), expected, atol=1e-12)


def test_nadir_camera_gives_level_vehicle():
    # A camera 50 m up looking straight down with the image top towards north: the vehicle faces north, level.
    T_cam_world = look_at(eye=[10.0, 20.0, 50.0], target=[10.0, 20.0, 0.0], up=[0.0, 1.0, 0.0])
    T_map_cam = invert_pose(T_cam_world)
    est = make_vehicle_estimate(0, T_map_cam, None, extrinsics_T_body_cam("nadir"), **FLOORS)
    roll, pitch, yaw = euler_zyx_from_wxyz(est.q_ned_frd)
    assert roll == pytest.approx(0.0, abs=1e-9)
    assert pitch == pytest.approx(0.0, abs=1e-9)
    assert yaw == pytest.approx(0.0, abs=1e-9)  # north
    np.testing.assert_allclose(est.position_ned, [20.0, 10.0, -50.0], atol=1e-12)
    # Image top towards east -> vehicle heading east = NED yaw +90°.
    T_map_cam = invert_pose(look_at(eye=[0, 0, 30.0], target=[0, 0, 0.0], up=[1.0, 0.0, 0.0]))
    est = make_vehicle_estimate(0, T_map_cam, None, extrinsics_T_body_cam("nadir"), **FLOORS)
    roll, pitch, yaw = euler_zyx_from_wxyz(est.q_ned_frd)
    assert (roll, pitch) == (pytest.approx(0.0, abs=1e-9), pytest.approx(0.0, abs=1e-9))
    assert yaw == pytest.approx(90.0, abs=1e-9)


def test_forward_camera_preset_matches_ros_rpy_and_gives_level_vehicle():
    R = extrinsics_T_body_cam("forward")[:3, :3]
    # REP-103: optical z = body forward, optical x = body right (-y), optical y = body down (-z).
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)
    # Camera looking horizontally north from 5 m: vehicle level, NED yaw 0.
    T_map_cam = invert_pose(look_at(eye=[0, 0, 5.0], target=[0, 100.0, 5.0], up=[0, 0, 1.0]))
    est = make_vehicle_estimate(0, T_map_cam, None, extrinsics_T_body_cam("forward"), **FLOORS)
    roll, pitch, yaw = euler_zyx_from_wxyz(est.q_ned_frd)
    assert (roll, pitch, yaw) == (pytest.approx(0, abs=1e-9), pytest.approx(0, abs=1e-9), pytest.approx(0, abs=1e-9))


def test_extrinsics_translation_moves_the_body_not_the_camera():
    # Camera 0.2 m forward and 0.1 m below the body origin, nadir; vehicle facing east at (5, 0, 10).
    T_body_cam = extrinsics_T_body_cam("nadir", xyz=[0.2, 0.0, -0.1])
    T_map_body = yaw_pose(5.0, 0.0, 10.0, 0.0)
    T_map_cam = T_map_body @ T_body_cam
    est = make_vehicle_estimate(0, T_map_cam, None, T_body_cam, **FLOORS)
    np.testing.assert_allclose(est.T_map_body, T_map_body, atol=1e-12)
    np.testing.assert_allclose(frames.body_pose_from_camera(T_map_cam, T_body_cam)[:3, 3], [5.0, 0.0, 10.0], atol=1e-12)


def test_custom_extrinsics_and_errors():
    q = rotmat_to_quat(frames.R_BODY_CAM_NADIR)
    np.testing.assert_allclose(extrinsics_T_body_cam("custom", quat_wxyz=q)[:3, :3], frames.R_BODY_CAM_NADIR,
                               atol=1e-12)
    with pytest.raises(ExtrinsicsError, match="unknown extrinsics preset 'down'"):
        extrinsics_T_body_cam("down")
    with pytest.raises(ExtrinsicsError, match="needs a quaternion"):
        extrinsics_T_body_cam("custom")
    with pytest.raises(ExtrinsicsError, match="quaternion must be 4 finite numbers"):
        extrinsics_T_body_cam("custom", quat_wxyz=[0, 0, 0, 0])
    with pytest.raises(ExtrinsicsError, match="xyz must be 3 finite numbers"):
        extrinsics_T_body_cam("nadir", xyz=[0, 0])


def test_covariance_layout_and_rotation():
    # ENU camera covariance, camera at the body origin (no lever arm): variances of x/y and rotX/rotY swap.
    C = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) * 1e-2
    C[0, 1] = C[1, 0] = 0.005  # x-y (ENU) stays x-y (NED)
    C[0, 2] = C[2, 0] = 0.003  # ENU x-z becomes NED y-(-z): -0.003 at NED (1, 2)
    T_body_cam = extrinsics_T_body_cam("nadir")
    T_map_cam = yaw_pose(0, 0, 10, 0.0) @ T_body_cam
    est = make_vehicle_estimate(0, T_map_cam, C, T_body_cam, **FLOORS)
    packed = pack_covariance_upper_triangle(est.covariance_ned)
    assert len(packed) == 21
    assert [packed[i] for i in COVARIANCE_DIAGONAL_INDICES] == pytest.approx([0.02, 0.01, 0.03, 0.05, 0.04, 0.06])
    assert packed[1] == pytest.approx(0.005)  # (0, 1)
    assert packed[7] == pytest.approx(-0.003)  # (1, 2): row 1 starts at index 6
    assert packed[2] == pytest.approx(0.0)  # (0, 2)
    np.testing.assert_allclose(unpack_covariance_upper_triangle(packed), est.covariance_ned)


def test_covariance_lever_arm():
    # Yaw uncertainty (rot Z, 0.01 rad²) with the body 1 m east of the camera: body gets 0.01 m² along north
    # (ENU y) -> NED x, plus the x-yaw coupling.
    C = np.zeros((6, 6))
    C[5, 5] = 0.01
    C[0, 0] = C[1, 1] = C[2, 2] = 1e-6
    T_body_cam = extrinsics_T_body_cam("custom", xyz=[-1.0, 0.0, 0.0], quat_wxyz=[1, 0, 0, 0])
    T_map_cam = make_pose(np.eye(3), [0.0, 0.0, 0.0])  # body faces east, camera 1 m behind it
    est = make_vehicle_estimate(0, T_map_cam, C, T_body_cam, **FLOORS)
    np.testing.assert_allclose(est.T_map_body[:3, 3], [1.0, 0.0, 0.0], atol=1e-12)
    assert est.covariance_map[1, 1] == pytest.approx(1e-6 + 0.01)  # ENU north
    assert est.covariance_ned[0, 0] == pytest.approx(1e-6 + 0.01)  # NED north
    assert est.covariance_ned[1, 1] == pytest.approx(1e-4)  # east variance 1e-6 floored to 1e-4
    # Moving along north when yawing positively (ENU, CCW) -> NED north with NED yaw = -ENU yaw: negative.
    assert est.covariance_ned[0, 5] == pytest.approx(-0.01)


def test_variance_floor_and_fallback():
    T = make_pose(np.eye(3), [0, 0, 0])
    tiny = np.diag([1e-12] * 6)
    est = make_vehicle_estimate(0, T, tiny, np.eye(4), **FLOORS)
    np.testing.assert_allclose(np.diag(est.covariance_ned), [1e-4] * 3 + [1e-6] * 3)
    for unknown in (None, np.zeros((6, 6)), np.full((6, 6), np.nan)):
        est = make_vehicle_estimate(0, T, unknown, np.eye(4), **FLOORS)
        np.testing.assert_allclose(np.diag(est.covariance_ned), [0.25] * 3 + [math.radians(3.0) ** 2] * 3)


def test_quality_mapping():
    assert quality_from_confidence(0.0) == 1
    assert quality_from_confidence(1.0) == 100
    assert quality_from_confidence(0.5) == 51  # 50.5 rounds half up
    assert quality_from_confidence(2.0) == 100 and quality_from_confidence(-1.0) == 1
    assert quality_from_confidence(None) == 0 and quality_from_confidence(float("nan")) == 0


def _enu_to_geodetic_via_ecef(lat0, lon0, alt0, e, n, u):
    """Independent reference: ENU -> ECEF -> geodetic (Bowring iteration), WGS84."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    phi, lam = math.radians(lat0), math.radians(lon0)
    N = a / math.sqrt(1 - e2 * math.sin(phi) ** 2)
    x0 = (N + alt0) * math.cos(phi) * math.cos(lam)
    y0 = (N + alt0) * math.cos(phi) * math.sin(lam)
    z0 = (N * (1 - e2) + alt0) * math.sin(phi)
    dx = -math.sin(lam) * e - math.sin(phi) * math.cos(lam) * n + math.cos(phi) * math.cos(lam) * u
    dy = math.cos(lam) * e - math.sin(phi) * math.sin(lam) * n + math.cos(phi) * math.sin(lam) * u
    dz = math.cos(phi) * n + math.sin(phi) * u
    x, y, z = x0 + dx, y0 + dy, z0 + dz
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1 - e2))
    for _ in range(10):
        N = a / math.sqrt(1 - e2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - N
        lat = math.atan2(z, p * (1 - e2 * N / (N + h)))
    return math.degrees(lat), math.degrees(lon), h


@pytest.mark.parametrize("enu", [(100.0, 200.0, 10.0), (-2500.0, 1800.0, -40.0)])
def test_gps_input_position_matches_an_independent_ecef_route(enu):
    origin = GeoOrigin(47.397742, 8.545594, 488.0)  # AMSL, geoid separation not given: heights taken as equal
    lat, lon, alt = enu_to_gps_input_lla(enu, origin)
    lat_r, lon_r, alt_r = _enu_to_geodetic_via_ecef(47.397742, 8.545594, 488.0, *enu)
    m_per_deg = 111_320.0
    assert abs(lat - lat_r) * m_per_deg < 1e-4  # both exact: 0.1 mm, far inside a degE7 (1 cm)
    assert abs(lon - lon_r) * m_per_deg * math.cos(math.radians(lat)) < 1e-4
    assert alt == pytest.approx(alt_r, abs=1e-4)
    # And the scale is right at all: 200 m north is about 0.0018 degrees at this latitude.
    if enu[1] == 200.0:
        assert lat - 47.397742 == pytest.approx(200.0 / 111_180.0, rel=2e-3)
    # With a geoid separation the AMSL height of the same point is lower by it, the position is the same.
    lat2, lon2, alt2 = enu_to_gps_input_lla(enu, GeoOrigin(47.397742, 8.545594, 488.0, "amsl", 48.0))
    assert alt2 == pytest.approx(alt, abs=1e-3) and abs(lat2 - lat) * m_per_deg < 0.02


def test_gps_week():
    t = datetime.datetime(2026, 12, 12, 6, 30, 0, tzinfo=datetime.timezone.utc)
    unix_us = int(t.timestamp()) * 1_000_000
    gps_s = (t - datetime.datetime(1980, 1, 6, tzinfo=datetime.timezone.utc)).total_seconds() + 18
    week, ms = gps_week_and_ms(unix_us)
    assert week == int(gps_s // 604800)
    assert ms == int((gps_s % 604800) * 1000)
    assert gps_week_and_ms(5_000_000) == (0, 0)  # simulated clock near 0


def test_set_gps_global_origin_carries_the_amsl_altitude():
    with pytest.raises(GeoOriginError, match="latitude 95"):
        GeoOrigin(95.0, 0.0, 0.0)
    amsl = GeoOrigin(47.397742, 8.545594, 488.25)
    assert origin_e7(amsl) == (473977420, 85455940, 488250)
    # An origin given as an ellipsoidal height is sent as h - N.
    ellipsoidal = GeoOrigin(47.397742, 8.545594, 536.25, "ellipsoid", geoid_separation_m=48.0)
    m = set_gps_global_origin_message(ellipsoidal, 1, 5)
    assert (m.target_system, m.latitude, m.longitude, m.altitude, m.time_usec) == (1, 473977420, 85455940, 488250, 5)
