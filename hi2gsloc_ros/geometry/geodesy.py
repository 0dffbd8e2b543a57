"""WGS84 geodesy for the map's geo origin: geodetic <-> ECEF <-> local ENU, exact both ways, and the two altitude
datums the project meets. numpy only.

Frames and datums
- ``map`` is local ENU in metres: origin at the geo origin's point (its **ellipsoidal** height), axes east,
  north and up along the WGS84 ellipsoid normal there. ``geodetic_to_enu`` / ``enu_to_geodetic`` are exact (through
  ECEF), so a position converted one way and back returns (well under a millimetre over tens of km).
- Ellipsoidal height h (above the WGS84 ellipsoid): sensor_msgs/NavSatFix.altitude (its message definition says
  so). Use ``navsatfix_lla_to_enu`` / ``enu_to_navsatfix_lla``.
- Height above mean sea level H (AMSL): MAVLink GPS_INPUT.alt and SET_GPS_GLOBAL_ORIGIN.altitude. Use
  ``enu_to_gps_input_lla`` / ``gps_input_lla_to_enu`` and ``GeoOrigin.amsl_alt_m``.
- h = H + N, N = the geoid separation (geoid height above the ellipsoid; about -107 m to +85 m worldwide). No
  geoid model ships with the package (it runs offline), so N is one number per origin,
  ``GeoOrigin.geoid_separation_m``, taken as constant over the map (the geoid changes slowly: usually centimetres
  to decimetres over a few km). Its default 0 means "not given": AMSL and ellipsoidal heights are then taken as
  equal, so absolute heights across datums are off by the true N while heights within one datum are unaffected.
  ``datum_note`` gives the sentence a caller logs when it converts across datums on that default.

The map manifest's ``frame.geo_origin`` {latitude, longitude, altitude} carries no datum in the maps written so
far: ``hi2gsloc-build-map --geo-origin LAT,LON,ALT`` writes the given numbers unchanged, and the value is what the
MAVLink bridge hands the autopilot as its EKF origin (SET_GPS_GLOBAL_ORIGIN, AMSL; docs/MAVLINK.md and the config
files document that altitude as AMSL). So a manifest altitude without ``altitude_datum`` is **AMSL**;
``altitude_datum: ellipsoid`` and ``geoid_separation_m`` are read when a manifest states them.

Arrays: ``lla`` [..., 3] = (latitude deg, longitude deg, height m), ``xyz`` / ``enu`` [..., 3] metres, float64.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

WGS84_A = 6378137.0  # semi-major axis (m)
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared, 6.69437999014e-3

ELLIPSOID = "ellipsoid"
AMSL = "amsl"
ALT_DATUMS = (ELLIPSOID, AMSL)
MANIFEST_DEFAULT_DATUM = AMSL  # what a manifest geo origin without altitude_datum means (module docstring)

# Accepted spellings of the manifest keys (both old readers' sets).
_LAT_KEYS = ("lat", "latitude", "lat_deg")
_LON_KEYS = ("lon", "longitude", "lon_deg", "lng")
_ALT_KEYS = ("alt", "altitude", "alt_m", "altitude_m")
_DATUM_KEYS = ("altitude_datum", "alt_datum")


class GeoOriginError(ValueError):
    """A geo origin or geodetic input that cannot be used; the message names the field and the value."""


def _finite(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
        raise GeoOriginError(f"geo origin {name} must be a finite number, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic position of the map origin (WGS84).

    lat_deg, lon_deg: degrees; alt_m: metres in ``alt_datum`` ("amsl" or "ellipsoid"); geoid_separation_m: N =
    ellipsoidal − AMSL height at the origin (m); 0 when not given (see ``datum_note``).
    """

    lat_deg: float
    lon_deg: float
    alt_m: float
    alt_datum: str = AMSL
    geoid_separation_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m", "geoid_separation_m"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        if not -90.0 <= self.lat_deg <= 90.0:
            raise GeoOriginError(f"geo origin latitude {self.lat_deg} is outside [-90, 90] degrees")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise GeoOriginError(f"geo origin longitude {self.lon_deg} is outside [-180, 180] degrees")
        if self.alt_datum not in ALT_DATUMS:
            raise GeoOriginError(f"geo origin altitude datum must be one of {ALT_DATUMS}, got {self.alt_datum!r}")

    @property
    def ellipsoid_alt_m(self) -> float:
        """h of the origin: the ENU frame's zero height."""
        return self.alt_m if self.alt_datum == ELLIPSOID else self.alt_m + self.geoid_separation_m

    @property
    def amsl_alt_m(self) -> float:
        """H of the origin: what SET_GPS_GLOBAL_ORIGIN carries."""
        return self.alt_m if self.alt_datum == AMSL else self.alt_m - self.geoid_separation_m

    @property
    def lla_ellipsoid(self) -> np.ndarray:
        """[3] (lat deg, lon deg, h m)."""
        return np.array([self.lat_deg, self.lon_deg, self.ellipsoid_alt_m])


def datum_note(origin: GeoOrigin, to_datum: str) -> str:
    """The sentence to log when positions about ``origin`` are converted to heights in ``to_datum`` with N at its
    default 0; "" when no note is needed (same datum, or N given)."""
    if to_datum not in ALT_DATUMS:
        raise GeoOriginError(f"altitude datum must be one of {ALT_DATUMS}, got {to_datum!r}")
    if origin.alt_datum == to_datum or origin.geoid_separation_m != 0.0:
        return ""
    return (f"geo origin altitude is {origin.alt_datum} but {to_datum} heights are needed, and no geoid separation "
            f"is given (no geoid model offline): taken as 0 m, so absolute heights may be off by up to ~100 m; set "
            f"geoid_separation_m (ellipsoidal - AMSL height at the origin) to correct them")


# --------------------------------------------------------------------------------------------- exact WGS84
def _lla_array(lla, name: str = "lla") -> np.ndarray:
    a = np.asarray(lla, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise GeoOriginError(f"{name} must have shape [..., 3] (lat deg, lon deg, height m), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GeoOriginError(f"{name} must be finite, got {a.tolist()}")
    return a


def geodetic_to_ecef(lla) -> np.ndarray:
    """(lat deg, lon deg, ellipsoidal height m) [..., 3] -> ECEF metres [..., 3]."""
    a = _lla_array(lla)
    lat, lon, h = np.radians(a[..., 0]), np.radians(a[..., 1]), a[..., 2]
    s = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    return np.stack([(n + h) * np.cos(lat) * np.cos(lon),
                     (n + h) * np.cos(lat) * np.sin(lon),
                     (n * (1.0 - WGS84_E2) + h) * s], axis=-1)


def ecef_to_geodetic(xyz) -> np.ndarray:
    """ECEF metres [..., 3] -> (lat deg, lon deg, ellipsoidal height m) [..., 3].

    Fixed-point iteration on the latitude, lat = atan2(z + e² N(lat) sin(lat), p); each step shrinks the error by
    about e² (0.0067), so 10 steps reach machine precision for any point outside the earth's core; the height
    formula p cos(lat) + z sin(lat) − a √(1 − e² sin² lat) stays well-conditioned at the poles.
    """
    x = np.asarray(xyz, dtype=np.float64)
    if x.shape[-1:] != (3,) or not np.all(np.isfinite(x)):
        raise GeoOriginError(f"ECEF positions must be finite with shape [..., 3], got shape {x.shape}")
    X, Y, Z = x[..., 0], x[..., 1], x[..., 2]
    p = np.hypot(X, Y)
    lon = np.arctan2(Y, X)
    lat = np.arctan2(Z, p * (1.0 - WGS84_E2))
    for _ in range(10):
        s = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
        lat = np.arctan2(Z + WGS84_E2 * n * s, p)
    s, c = np.sin(lat), np.cos(lat)
    h = p * c + Z * s - WGS84_A * np.sqrt(1.0 - WGS84_E2 * s * s)
    return np.stack([np.degrees(lat), np.degrees(lon), h], axis=-1)


def enu_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """R [3, 3] with rows east, north, up at (lat, lon): enu = R @ (ecef − ecef_origin)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def ecef_to_enu(xyz, origin: GeoOrigin) -> np.ndarray:
    """ECEF [..., 3] -> ENU about ``origin`` [..., 3]."""
    d = np.asarray(xyz, dtype=np.float64) - geodetic_to_ecef(origin.lla_ellipsoid)
    return d @ enu_rotation(origin.lat_deg, origin.lon_deg).T


def enu_to_ecef(enu, origin: GeoOrigin) -> np.ndarray:
    """ENU about ``origin`` [..., 3] -> ECEF [..., 3]."""
    e = np.asarray(enu, dtype=np.float64)
    if e.shape[-1:] != (3,) or not np.all(np.isfinite(e)):
        raise GeoOriginError(f"ENU positions must be finite with shape [..., 3], got {e.tolist()}")
    return geodetic_to_ecef(origin.lla_ellipsoid) + e @ enu_rotation(origin.lat_deg, origin.lon_deg)


def geodetic_to_enu(lla_ellipsoid, origin: GeoOrigin) -> np.ndarray:
    """(lat, lon, ellipsoidal height) [..., 3] -> ENU metres about ``origin`` [..., 3] (exact)."""
    return ecef_to_enu(geodetic_to_ecef(lla_ellipsoid), origin)


def enu_to_geodetic(enu, origin: GeoOrigin) -> np.ndarray:
    """ENU metres about ``origin`` [..., 3] -> (lat, lon, ellipsoidal height) [..., 3] (exact)."""
    return ecef_to_geodetic(enu_to_ecef(enu, origin))


# ------------------------------------------------------------------------------------- per-consumer datums
def navsatfix_lla_to_enu(lla_ellipsoid, origin: GeoOrigin) -> np.ndarray:
    """sensor_msgs/NavSatFix (latitude, longitude, altitude above the ellipsoid) [..., 3] -> ENU [..., 3]."""
    return geodetic_to_enu(lla_ellipsoid, origin)


def enu_to_navsatfix_lla(enu, origin: GeoOrigin) -> np.ndarray:
    """ENU [..., 3] -> NavSatFix (latitude, longitude, altitude above the ellipsoid) [..., 3]."""
    return enu_to_geodetic(enu, origin)


def enu_to_gps_input_lla(enu, origin: GeoOrigin) -> np.ndarray:
    """ENU [..., 3] -> MAVLink GPS_INPUT (lat deg, lon deg, alt m AMSL) [..., 3]: the exact ellipsoidal position,
    height lowered by the origin's N (constant over the map)."""
    lla = enu_to_geodetic(enu, origin)
    lla[..., 2] -= origin.geoid_separation_m
    return lla


def gps_input_lla_to_enu(lla_amsl, origin: GeoOrigin) -> np.ndarray:
    """MAVLink GPS_INPUT (lat deg, lon deg, alt m AMSL) [..., 3] -> ENU [..., 3]; inverse of
    ``enu_to_gps_input_lla``."""
    lla = np.array(_lla_array(lla_amsl, "lla_amsl"), dtype=np.float64)
    lla[..., 2] += origin.geoid_separation_m
    return geodetic_to_enu(lla, origin)


# ----------------------------------------------------------------------------------------- manifest reader
def _pick(d: Mapping, names: tuple[str, ...]) -> Any:
    for k in names:
        if d.get(k) is not None:
            return d[k]
    return None


def geo_origin_from_mapping(g: Any, where: str = "geo_origin", geoid_separation_m: float = 0.0) -> GeoOrigin | None:
    """A geo origin as written in a manifest or a parameter file, or None when ``g`` is None or names neither
    latitude nor longitude.

    Accepts a mapping with lat/lon/alt (or latitude/longitude/altitude, lat_deg/lon_deg/alt_m, lng, altitude_m)
    and optional altitude_datum ("amsl" | "ellipsoid", default amsl) and geoid_separation_m (default the
    argument), or a list [lat, lon] / [lat, lon, alt]. A missing altitude is 0. Raises GeoOriginError naming
    ``where``.
    """
    if g is None:
        return None
    try:
        if isinstance(g, Mapping):
            lat, lon, alt = _pick(g, _LAT_KEYS), _pick(g, _LON_KEYS), _pick(g, _ALT_KEYS)
            if lat is None and lon is None:
                return None
            if lat is None or lon is None:
                raise GeoOriginError(f"needs both latitude and longitude, got {dict(g)!r}")
            datum = _pick(g, _DATUM_KEYS)
            return GeoOrigin(lat, lon, 0.0 if alt is None else alt,
                             MANIFEST_DEFAULT_DATUM if datum is None else str(datum).lower(),
                             geoid_separation_m if g.get("geoid_separation_m") is None else g["geoid_separation_m"])
        if isinstance(g, (list, tuple)) and len(g) in (2, 3):
            return GeoOrigin(g[0], g[1], g[2] if len(g) == 3 else 0.0, MANIFEST_DEFAULT_DATUM, geoid_separation_m)
    except GeoOriginError as e:
        raise GeoOriginError(f"{where}: {e}") from None
    raise GeoOriginError(f"{where}: must be a mapping lat/lon/alt or a [lat, lon, alt] list, got {g!r}")


def geo_origin_from_manifest(manifest: Mapping, where: str = "map manifest",
                             geoid_separation_m: float = 0.0) -> GeoOrigin | None:
    """The map's optional geo origin: ``frame.geo_origin`` (DESIGN.md §4), or a top-level ``geo_origin``; None
    when the manifest has none. ``geoid_separation_m`` applies when the manifest states none. Raises
    GeoOriginError naming ``where`` on a malformed one."""
    if not isinstance(manifest, Mapping):
        raise GeoOriginError(f"{where}: the manifest is not a mapping")
    frame = manifest.get("frame")
    g = frame.get("geo_origin") if isinstance(frame, Mapping) else None
    if g is None:
        g = manifest.get("geo_origin")
    return geo_origin_from_mapping(g, f"{where} geo_origin", geoid_separation_m)


__all__ = ["ALT_DATUMS", "AMSL", "ELLIPSOID", "MANIFEST_DEFAULT_DATUM", "WGS84_A", "WGS84_E2", "WGS84_F",
           "GeoOrigin", "GeoOriginError", "datum_note", "ecef_to_enu", "ecef_to_geodetic", "enu_rotation",
           "enu_to_ecef", "enu_to_geodetic", "enu_to_gps_input_lla", "enu_to_navsatfix_lla", "geo_origin_from_manifest",
           "geo_origin_from_mapping", "geodetic_to_ecef", "geodetic_to_enu", "gps_input_lla_to_enu",
           "navsatfix_lla_to_enu"]
