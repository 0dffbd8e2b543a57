"""Camera flights over a synthetic area: lawnmower training flights (dense overlap, for the map) and held-out
query flights (between the training lines or through random waypoints), with exact poses.

A view is placed by the ground point it looks at (``target``), its height above the ground there
(``altitude``), its ``yaw`` (ENU heading of the image-top direction, 0 = east, counter-clockwise) and its
``tilt`` from nadir towards that heading. So GSD at the image centre of a nadir view is altitude / fx.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hi2gsloc_ros.geometry.poses import camera_center, look_at
from hi2gsloc_ros.synthetic.terrain import HeightField

YAW_MODES = ("along_track", "fixed", "random")
QUERY_PATTERNS = ("between_lines", "random")


class FlightError(ValueError):
    """Impossible flight parameters; the message names the parameter."""


@dataclass
class View:
    """One camera view: world-to-camera pose [4, 4] and how it was placed."""

    name: str
    T_cam_world: np.ndarray
    target: np.ndarray  # [3] ground point on the optical axis
    altitude: float  # m above the ground at target
    yaw_deg: float
    tilt_deg: float

    @property
    def position(self) -> np.ndarray:
        return camera_center(self.T_cam_world)


def view_pose(target_xyz: np.ndarray, altitude: float, yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """World-to-camera pose [4, 4] of a camera ``altitude`` m above ``target_xyz`` (measured vertically),
    optical axis through the target, tilted ``tilt_deg`` from nadir towards heading ``yaw_deg``, image top towards
    the heading."""
    if not 0 <= tilt_deg < 80:
        raise FlightError(f"tilt_deg must be in [0, 80), got {tilt_deg}")
    if altitude <= 0:
        raise FlightError(f"altitude must be positive, got {altitude}")
    yaw, tilt = math.radians(yaw_deg), math.radians(tilt_deg)
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    forward = math.cos(tilt) * np.array([0.0, 0.0, -1.0]) + math.sin(tilt) * heading
    target = np.asarray(target_xyz, dtype=np.float64)
    eye = target - forward * (altitude / math.cos(tilt))
    return look_at(eye, target, up=heading)


def footprint_offsets(camera, altitude: float, yaw_deg: float, tilt_deg: float, n: int = 5) -> np.ndarray:
    """Ground offsets [n*n, 2] from the target of an n x n pixel grid of a view over flat ground (for margins)."""
    from hi2gsloc_ros.synthetic.render import pixel_rays

    T = view_pose(np.zeros(3), altitude, yaw_deg, tilt_deg)
    pin = camera.pinhole() if hasattr(camera, "pinhole") else camera
    us = np.linspace(0, pin.width, n)
    vs = np.linspace(0, pin.height, n)
    uv = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
    origin, dirs, _ = pixel_rays(pin, T, uv)
    t = np.where(dirs[:, 2] < -1e-6, -origin[2] / np.minimum(dirs[:, 2], -1e-6), np.nan)
    if not np.all(np.isfinite(t)) or np.any(t > 50 * altitude):
        raise FlightError(f"tilt_deg={tilt_deg}: part of the image looks above the horizon; reduce the tilt")
    return (origin + t[:, None] * dirs)[:, :2]


def _region(extent, margins: np.ndarray) -> tuple[float, float, float, float]:
    """The area shrunk by margins (mx, my), keeping at least 10 % of it so a flight always exists."""
    x0, y0, x1, y1 = extent
    mx = min(margins[0], 0.45 * (x1 - x0))
    my = min(margins[1], 0.45 * (y1 - y0))
    return x0 + mx, y0 + my, x1 - mx, y1 - my


def _margins(camera, altitude: float, tilt_deg: float, yaws: list[float]) -> np.ndarray:
    off = np.concatenate([footprint_offsets(camera, altitude, y, tilt_deg) for y in yaws])
    return np.abs(off).max(axis=0)


def _grid_counts(n: int, width: float, height: float, along: float, across: float) -> tuple[int, int]:
    """(views per line, lines) >= n with along-/across-track spacings in the ratio of the footprint."""
    best = None
    for lines in range(1, n + 1):
        per = int(math.ceil(n / lines))
        sx = width / max(per - 1, 1)
        sy = height / max(lines - 1, 1)
        # Spacing ratio error in log space: equal relative overlap along and across track.
        err = abs(math.log((sx + 1e-9) / along) - math.log((sy + 1e-9) / across)) if per > 1 and lines > 1 else 9.0
        err += 0.01 * (per * lines - n)
        if best is None or err < best[0]:
            best = (err, per, lines)
    return best[1], best[2]


def _lawnmower_grid(camera, extent, n_views: int, altitude: float, tilt_deg: float, yaw_mode: str):
    """(region, views per line, lines, spacing along x, spacing along y) of a lawnmower flight."""
    yaws = [0.0, 180.0] if yaw_mode != "random" else list(np.arange(0, 360, 45.0))
    region = _region(extent, _margins(camera, altitude, tilt_deg, yaws))
    rx0, ry0, rx1, ry1 = region
    fp = footprint_offsets(camera, altitude, 0.0, tilt_deg)
    along, across = np.ptp(fp[:, 0]), np.ptp(fp[:, 1])
    per, lines = _grid_counts(n_views, rx1 - rx0, ry1 - ry0, along, across)
    return region, per, lines, (rx1 - rx0) / max(per - 1, 1), (ry1 - ry0) / max(lines - 1, 1)


def lawnmower_overlap(camera, extent, n_views: int, altitude: float, tilt_deg: float = 0.0,
                      yaw_mode: str = "along_track") -> tuple[float, float]:
    """(along-track, across-track) overlap fractions of consecutive views / neighbouring lines of the lawnmower
    flight that ``lawnmower_views`` plans (1 - spacing / footprint; negative means gaps)."""
    _, per, lines, sx, sy = _lawnmower_grid(camera, extent, n_views, altitude, tilt_deg, yaw_mode)
    fp = footprint_offsets(camera, altitude, 0.0, tilt_deg)
    along = 1 - sx / np.ptp(fp[:, 0]) if per > 1 else 0.0
    across = 1 - sy / np.ptp(fp[:, 1]) if lines > 1 else 0.0
    return float(along), float(across)


def lawnmower_views(
    terrain: HeightField,
    camera,
    extent,
    n_views: int,
    altitude: float,
    tilt_deg: float = 0.0,
    yaw_mode: str = "along_track",
    rng: np.random.Generator | None = None,
    prefix: str = "train",
    yaw_jitter_deg: float = 0.0,
    altitude_jitter: float = 0.0,
) -> list[View]:
    """A serpentine lawnmower flight of ``n_views`` views over ``extent`` (x0, y0, x1, y1); lines run along x.

    Along- and across-track spacings follow the footprint's aspect (equal relative overlap); ``altitude_jitter``:
    relative random altitude change per view. yaw_mode: along_track (0 or 180 degrees by line direction), fixed (0),
    random.
    """
    if n_views < 1:
        raise FlightError(f"the number of views must be >= 1, got {n_views}")
    if yaw_mode not in YAW_MODES:
        raise FlightError(f"yaw_mode must be one of {YAW_MODES}, got {yaw_mode!r}")
    rng = rng or np.random.default_rng(0)
    (rx0, ry0, rx1, ry1), per, lines, sx, sy = _lawnmower_grid(camera, extent, n_views, altitude, tilt_deg, yaw_mode)
    targets, line_dir = [], []
    for li in range(lines):
        y = ry0 + li * sy if lines > 1 else 0.5 * (ry0 + ry1)
        xs = rx0 + np.arange(per) * sx if per > 1 else np.array([0.5 * (rx0 + rx1)])
        forward = li % 2 == 0
        for x in (xs if forward else xs[::-1]):
            targets.append((float(x), float(y)))
            line_dir.append(0.0 if forward else 180.0)
    keep = np.unique(np.round(np.linspace(0, len(targets) - 1, n_views)).astype(int))
    views = []
    for k, i in enumerate(keep):
        tx, ty = targets[i]
        yaw, alt = _yaw_altitude(yaw_mode, line_dir[i], rng, yaw_jitter_deg, altitude, altitude_jitter)
        views.append(_make_view(terrain, f"{prefix}_{k:04d}", tx, ty, alt, yaw, tilt_deg))
    return views


def random_waypoint_views(
    terrain: HeightField,
    camera,
    extent,
    n_views: int,
    altitude: float,
    tilt_deg: float = 0.0,
    yaw_mode: str = "along_track",
    rng: np.random.Generator | None = None,
    prefix: str = "query",
    n_waypoints: int = 6,
    yaw_jitter_deg: float = 0.0,
    altitude_jitter: float = 0.0,
) -> list[View]:
    """``n_views`` views equally spaced along a path through random waypoints (time order = path order)."""
    if n_views < 1:
        raise FlightError(f"the number of views must be >= 1, got {n_views}")
    if yaw_mode not in YAW_MODES:
        raise FlightError(f"yaw_mode must be one of {YAW_MODES}, got {yaw_mode!r}")
    rng = rng or np.random.default_rng(0)
    region = _region(extent, _margins(camera, altitude, tilt_deg, list(np.arange(0, 360, 45.0))))
    rx0, ry0, rx1, ry1 = region
    wps = rng.uniform([rx0, ry0], [rx1, ry1], (max(2, n_waypoints), 2))
    seg = np.diff(wps, axis=0)
    lens = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(lens)])
    views = []
    for k, s in enumerate(np.linspace(0, cum[-1], n_views)):
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        f = (s - cum[i]) / max(lens[i], 1e-9)
        tx, ty = wps[i] + f * seg[i]
        heading = math.degrees(math.atan2(seg[i][1], seg[i][0]))
        yaw, alt = _yaw_altitude(yaw_mode, heading, rng, yaw_jitter_deg, altitude, altitude_jitter)
        views.append(_make_view(terrain, f"{prefix}_{k:04d}", tx, ty, alt, yaw, tilt_deg))
    return views


def _yaw_altitude(yaw_mode: str, track_yaw: float, rng: np.random.Generator, yaw_jitter_deg: float,
                  altitude: float, altitude_jitter: float) -> tuple[float, float]:
    """Yaw (degrees) by mode plus Gaussian jitter, and altitude with a uniform relative jitter."""
    yaw = track_yaw if yaw_mode == "along_track" else 0.0 if yaw_mode == "fixed" else float(rng.uniform(0, 360))
    if yaw_jitter_deg > 0:
        yaw += float(rng.normal(0, yaw_jitter_deg))
    if altitude_jitter > 0:
        altitude *= 1 + float(rng.uniform(-altitude_jitter, altitude_jitter))
    return yaw, altitude


def _make_view(terrain: HeightField, name: str, tx: float, ty: float, altitude: float, yaw: float, tilt: float) -> View:
    target = np.array([tx, ty, float(terrain.height(np.array([tx]), np.array([ty]))[0])])
    yaw = (yaw + 180.0) % 360.0 - 180.0
    return View(name, view_pose(target, altitude, yaw, tilt), target, float(altitude), float(yaw), float(tilt))


def query_views(
    terrain: HeightField,
    camera,
    extent,
    n_train: int,
    n_query: int,
    altitude: float,
    tilt_deg: float = 0.0,
    pattern: str = "between_lines",
    yaw_mode: str = "along_track",
    rng: np.random.Generator | None = None,
    yaw_jitter_deg: float = 8.0,
    altitude_jitter: float = 0.05,
) -> list[View]:
    """Held-out query views: between the training lines (a lawnmower of the same geometry shifted by half a line
    and half a view spacing, n_query views along it) or along random waypoints; yaw jittered, altitude varied."""
    if pattern not in QUERY_PATTERNS:
        raise FlightError(f"query pattern must be one of {QUERY_PATTERNS}, got {pattern!r}")
    rng = rng or np.random.default_rng(1)
    if pattern == "random":
        return random_waypoint_views(terrain, camera, extent, n_query, altitude, tilt_deg, yaw_mode, rng,
                                     yaw_jitter_deg=yaw_jitter_deg, altitude_jitter=altitude_jitter)
    # The training flight's grid: query lines run halfway between its lines, views at half-spacing offsets.
    (rx0, ry0, rx1, ry1), _, lines, _, sy = _lawnmower_grid(camera, extent, n_train, altitude, tilt_deg, yaw_mode)
    line_ys = [ry0 + (li + 0.5) * sy for li in range(lines - 1)] if lines > 1 else [0.5 * (ry0 + ry1)]
    per = int(math.ceil(n_query / len(line_ys)))
    xs = rx0 + (np.arange(per) + 0.5) * (rx1 - rx0) / per
    out: list[View] = []
    for li, y in enumerate(line_ys):
        forward = li % 2 == 0
        for x in (xs if forward else xs[::-1]):
            if len(out) == n_query:
                break
            yaw, alt = _yaw_altitude(yaw_mode, 0.0 if forward else 180.0, rng, yaw_jitter_deg, altitude,
                                     altitude_jitter)
            out.append(_make_view(terrain, f"query_{len(out):04d}", float(x), float(y), alt, yaw, tilt_deg))
    return out
