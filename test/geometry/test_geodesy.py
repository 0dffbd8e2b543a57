"""WGS84 geodesy: exact round trips, the datums of GPS_INPUT (AMSL) and NavSatFix (ellipsoidal), the manifest
reader. Tolerances are for float64."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hi2gsloc_ros.geometry.geodesy import (
    WGS84_A,
    WGS84_E2,
    GeoOrigin,
    GeoOriginError,
    datum_note,
    ecef_to_geodetic,
    enu_to_geodetic,
    enu_to_gps_input_lla,
    enu_to_navsatfix_lla,
    geo_origin_from_manifest,
    geodetic_to_ecef,
    geodetic_to_enu,
    gps_input_lla_to_enu,
    navsatfix_lla_to_enu,
)

ORIGINS = [GeoOrigin(47.397742, 8.545594, 488.0), GeoOrigin(-33.9, 151.2, 20.0, "ellipsoid"),
           GeoOrigin(78.2, 15.6, 5.0, "amsl", 31.0), GeoOrigin(0.0, -179.99, 0.0)]
M_PER_DEG = 111_320.0


def _enu_cloud(seed: int, n: int = 500, half_km: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    enu = rng.uniform(-half_km * 1000, half_km * 1000, (n, 3))
    enu[:, 2] = rng.uniform(-200.0, 500.0, n)
    return enu


def test_wgs84_constants():
    assert WGS84_E2 == pytest.approx(6.69437999014e-3, rel=1e-12)


@pytest.mark.parametrize("origin", ORIGINS, ids=lambda o: f"{o.lat_deg},{o.lon_deg},{o.alt_datum}")
def test_geodetic_enu_round_trip_below_a_millimetre(origin):
    enu = _enu_cloud(1)
    lla = enu_to_geodetic(enu, origin)
    assert lla.shape == (500, 3)
    np.testing.assert_allclose(geodetic_to_enu(lla, origin), enu, rtol=0, atol=1e-3)
    # and from the geodetic side: points a few km around the origin come back to < 1 mm
    lla0 = origin.lla_ellipsoid + np.array([[0.02, -0.03, 120.0], [-0.025, 0.02, -50.0], [0.0, 0.0, 0.0]])
    back = enu_to_geodetic(geodetic_to_enu(lla0, origin), origin)
    d_deg = (back[:, :2] - lla0[:, :2] + 180.0) % 360.0 - 180.0  # longitudes come back in [-180, 180]
    assert np.abs(d_deg).max() * M_PER_DEG < 1e-3
    assert np.abs(back[:, 2] - lla0[:, 2]).max() < 1e-3


def test_ecef_round_trip_everywhere_including_the_poles():
    lla = np.array([[90.0, 0.0, 100.0], [-89.999999, 45.0, -30.0], [0.0, 180.0, 8848.0], [45.0, -90.0, 1e5]])
    back = ecef_to_geodetic(geodetic_to_ecef(lla))
    np.testing.assert_allclose(back[:, 0], lla[:, 0], atol=1e-10)
    np.testing.assert_allclose(back[:, 2], lla[:, 2], atol=1e-6)
    np.testing.assert_allclose(back[1:, 1], lla[1:, 1], atol=1e-10)  # longitude is arbitrary at a pole


def test_enu_axes_and_scale_at_the_origin():
    o = GeoOrigin(47.0, 8.0, 400.0, "ellipsoid")
    lat = math.radians(47.0)
    n_radius = WGS84_A / math.sqrt(1 - WGS84_E2 * math.sin(lat) ** 2)  # prime vertical radius
    e = geodetic_to_enu([47.0, 8.0 + 1e-3, 400.0], o)
    assert e[0] == pytest.approx((n_radius + 400.0) * math.cos(lat) * math.radians(1e-3), rel=1e-6)
    assert abs(e[1]) < 0.01 and abs(e[2]) < 0.01
    up = geodetic_to_enu([47.0, 8.0, 410.0], o)
    np.testing.assert_allclose(up, [0.0, 0.0, 10.0], atol=1e-9)  # up is the ellipsoid normal
    north = geodetic_to_enu([47.001, 8.0, 400.0], o)
    assert north[1] == pytest.approx(111.19, rel=2e-3) and north[2] == pytest.approx(-(111.19 ** 2) / 2 / 6.37e6,
                                                                                     rel=0.05)  # curvature drop


@pytest.mark.parametrize("origin", ORIGINS, ids=lambda o: f"{o.lat_deg},{o.lon_deg},{o.alt_datum}")
def test_gps_input_altitude_is_amsl_and_round_trips(origin):
    enu = _enu_cloud(2, n=50)
    lla_amsl = enu_to_gps_input_lla(enu, origin)
    np.testing.assert_allclose(gps_input_lla_to_enu(lla_amsl, origin), enu, rtol=0, atol=1e-3)
    lla_h = enu_to_navsatfix_lla(enu, origin)
    np.testing.assert_allclose(lla_h[:, 2] - lla_amsl[:, 2], origin.geoid_separation_m, atol=1e-9)  # h = H + N
    np.testing.assert_array_equal(lla_h[:, :2], lla_amsl[:, :2])
    # At the origin itself: GPS_INPUT gives the origin's AMSL height, NavSatFix its ellipsoidal height.
    assert enu_to_gps_input_lla([0.0, 0.0, 0.0], origin)[2] == pytest.approx(origin.amsl_alt_m, abs=1e-6)
    assert enu_to_navsatfix_lla([0.0, 0.0, 0.0], origin)[2] == pytest.approx(origin.ellipsoid_alt_m, abs=1e-6)


def test_navsatfix_heights_are_ellipsoidal_against_an_amsl_origin():
    o = GeoOrigin(47.0, 8.0, 400.0, "amsl", geoid_separation_m=48.5)  # h of the origin = 448.5
    np.testing.assert_allclose(navsatfix_lla_to_enu([47.0, 8.0, 458.5], o), [0.0, 0.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(gps_input_lla_to_enu([47.0, 8.0, 410.0], o), [0.0, 0.0, 10.0], atol=1e-9)
    assert (o.ellipsoid_alt_m, o.amsl_alt_m) == (448.5, 400.0)
    e = GeoOrigin(47.0, 8.0, 448.5, "ellipsoid", geoid_separation_m=48.5)
    assert (e.ellipsoid_alt_m, e.amsl_alt_m) == (448.5, 400.0)


def test_datum_note_only_when_crossing_datums_without_a_separation():
    assert datum_note(GeoOrigin(1.0, 2.0, 3.0), "amsl") == ""
    assert datum_note(GeoOrigin(1.0, 2.0, 3.0, "amsl", 20.0), "ellipsoid") == ""
    note = datum_note(GeoOrigin(1.0, 2.0, 3.0), "ellipsoid")
    assert "taken as 0 m" in note and "geoid_separation_m" in note
    with pytest.raises(GeoOriginError, match="altitude datum must be one of"):
        datum_note(GeoOrigin(1.0, 2.0, 3.0), "egm96")


def test_manifest_reader_keys_and_default_datum():
    m = {"frame": {"geo_origin": {"latitude": 47.1, "longitude": 8.5, "altitude": 420.0}}}
    assert geo_origin_from_manifest(m) == GeoOrigin(47.1, 8.5, 420.0, "amsl", 0.0)  # what build_map writes
    assert geo_origin_from_manifest({"frame": {"geo_origin": {"lat": 1, "lon": 2, "alt": 3}}}) == GeoOrigin(1, 2, 3)
    assert geo_origin_from_manifest({"geo_origin": [1.0, 2.0]}) == GeoOrigin(1.0, 2.0, 0.0)  # top level, no alt
    assert geo_origin_from_manifest({"frame": {"geo_origin": None}}) is None
    assert geo_origin_from_manifest({"frame": {"name": "map"}}) is None
    stated = {"frame": {"geo_origin": {"latitude": 1, "longitude": 2, "altitude": 50, "altitude_datum": "Ellipsoid",
                                       "geoid_separation_m": 12.0}}}
    o = geo_origin_from_manifest(stated, geoid_separation_m=99.0)
    assert (o.alt_datum, o.geoid_separation_m, o.amsl_alt_m) == ("ellipsoid", 12.0, 38.0)
    assert geo_origin_from_manifest(m, geoid_separation_m=48.0).geoid_separation_m == 48.0


@pytest.mark.parametrize("manifest, match", [
    ({"frame": {"geo_origin": {"latitude": 47.1}}}, "needs both latitude and longitude"),
    ({"frame": {"geo_origin": {"latitude": 95.0, "longitude": 0.0}}}, "latitude 95.0 is outside"),
    ({"frame": {"geo_origin": {"latitude": 1.0, "longitude": 2.0, "altitude": float("nan")}}},
     "alt_m must be a finite number"),
    ({"frame": {"geo_origin": {"latitude": 1.0, "longitude": 2.0, "altitude_datum": "msl"}}}, "datum must be one of"),
    ({"frame": {"geo_origin": "47,8,400"}}, "must be a mapping lat/lon/alt"),
    ([1, 2, 3], "the manifest is not a mapping"),
])
def test_manifest_reader_names_what_is_wrong(manifest, match):
    with pytest.raises(GeoOriginError, match=match):
        geo_origin_from_manifest(manifest, "m/map.yaml")


def test_bad_inputs_are_named():
    with pytest.raises(GeoOriginError, match=r"shape \[\.\.\., 3\]"):
        geodetic_to_enu([1.0, 2.0], ORIGINS[0])
    with pytest.raises(GeoOriginError, match="must be finite"):
        geodetic_to_enu([float("nan"), 2.0, 3.0], ORIGINS[0])
    with pytest.raises(GeoOriginError, match="ENU positions must be finite"):
        enu_to_gps_input_lla([0.0, float("inf"), 0.0], ORIGINS[0])
    with pytest.raises(GeoOriginError, match="geoid_separation_m must be a finite number"):
        GeoOrigin(1.0, 2.0, 3.0, "amsl", float("nan"))
