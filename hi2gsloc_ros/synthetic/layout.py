"""The land-use layout of a procedural scene: roads, zones (fields, meadows, forest, residential, parking, soil),
buildings, trees and cars. Drawn into the texture (texture.py) and, for buildings, raised in the height field
(terrain.py), so both see the same objects. Deterministic from the seed.

The area is the rectangle [-size_x/2, size_x/2] x [-size_y/2, size_y/2] in map ENU metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ZONE_TYPES = ("field", "meadow", "forest", "residential", "parking", "soil")
_ZONE_PROBS = (0.36, 0.16, 0.12, 0.20, 0.08, 0.08)


@dataclass
class Road:
    points: np.ndarray  # [P, 2] polyline vertices (m)
    width: float  # m
    paved: bool  # asphalt with markings, or a dirt track


@dataclass
class Building:
    center: np.ndarray  # [2]
    half_size: np.ndarray  # [2] half length along (axis, normal)
    angle: float  # rad, orientation of the long axis from +x
    height: float  # m above the ground under it
    roof_color: np.ndarray  # [3] in [0, 1]

    def local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World x, y -> coordinates (u along the long axis, v across) in the building frame."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        dx, dy = x - self.center[0], y - self.center[1]
        return dx * c + dy * s, -dx * s + dy * c

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u, v = self.local(x, y)
        return (np.abs(u) <= self.half_size[0]) & (np.abs(v) <= self.half_size[1])

    def bbox(self) -> tuple[float, float, float, float]:
        r = float(np.hypot(*self.half_size))
        return self.center[0] - r, self.center[1] - r, self.center[0] + r, self.center[1] + r


@dataclass
class SceneLayout:
    size_x: float
    size_y: float
    seed: int
    roads: list[Road] = field(default_factory=list)
    zone_seeds: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # [Z, 2]
    zone_types: list[str] = field(default_factory=list)
    zone_angles: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [Z] rad (crop rows, parking rows)
    zone_periods: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [Z] m (crop row spacing)
    zone_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))  # [Z, 2, 3] two tones
    buildings: list[Building] = field(default_factory=list)
    trees: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # [T, 4] x, y, radius, tone
    cars: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # [C, 7] x, y, angle, r, g, b, length
    sun_dir: np.ndarray = field(default_factory=lambda: np.array([-0.6, -0.8]))  # [2] unit, where light comes from

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return -self.size_x / 2, -self.size_y / 2, self.size_x / 2, self.size_y / 2

    def zone_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Zone index [N] of each point and the distance [N] to the zone border (d2 - d1 of the two nearest
        seeds, halved: the true distance to a Voronoi edge for straight edges)."""
        from scipy.spatial import cKDTree

        shape = np.shape(x)
        pts = np.stack([np.ravel(x), np.ravel(y)], axis=1).astype(np.float64)
        k = min(2, len(self.zone_seeds))
        d, i = cKDTree(self.zone_seeds).query(pts, k=k)
        d = d.reshape(len(pts), k).astype(np.float32)
        idx = i.reshape(len(pts), k)[:, 0].astype(np.int32).reshape(shape)
        d1 = d[:, 0].reshape(shape)
        d2 = (d[:, 1] if k == 2 else np.full(len(pts), np.inf, np.float32)).reshape(shape)
        return idx, (d2 - d1) * 0.5


def _zone_palette(kind: str, rng: np.random.Generator) -> np.ndarray:
    """Two tones [2, 3] per zone: (ground / soil tone, vegetation / pattern tone)."""
    j = lambda c, s=0.06: np.clip(np.asarray(c) + rng.normal(0, s, 3), 0.02, 0.98)  # noqa: E731
    if kind == "field":
        crops = [(0.35, 0.52, 0.20), (0.62, 0.60, 0.30), (0.45, 0.55, 0.25), (0.72, 0.66, 0.38), (0.30, 0.45, 0.18)]
        return np.stack([j((0.48, 0.38, 0.26)), j(crops[rng.integers(len(crops))])])
    if kind == "meadow":
        return np.stack([j((0.36, 0.48, 0.22)), j((0.50, 0.58, 0.30))])
    if kind == "forest":
        return np.stack([j((0.20, 0.30, 0.14)), j((0.28, 0.40, 0.18))])
    if kind == "residential":
        return np.stack([j((0.40, 0.55, 0.28), 0.04), j((0.62, 0.60, 0.55), 0.04)])
    if kind == "parking":
        return np.stack([j((0.33, 0.33, 0.34), 0.03), j((0.85, 0.85, 0.82), 0.02)])
    return np.stack([j((0.55, 0.45, 0.33)), j((0.45, 0.36, 0.26))])  # soil


def _polyline(rng: np.random.Generator, sx: float, sy: float, bends: int) -> np.ndarray:
    """A road crossing the whole area (and beyond, so it does not end inside) with gentle bends."""
    r = 0.75 * math.hypot(sx, sy)
    ang = rng.uniform(0, math.pi)
    off = rng.uniform(-0.35, 0.35, 2) * np.array([sx, sy])
    d = np.array([math.cos(ang), math.sin(ang)])
    n = np.array([-d[1], d[0]])
    ts = np.linspace(-r, r, bends + 2)
    wiggle = np.concatenate([[0.0], rng.normal(0, 0.04 * r, bends), [0.0]])
    return off + ts[:, None] * d + wiggle[:, None] * n


def _road_distance(roads: list[Road], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distance [N] of each point to the nearest road edge (negative inside a road)."""
    best = np.full(np.shape(x), np.inf, dtype=np.float32)
    for road in roads:
        for a, b in zip(road.points[:-1], road.points[1:]):
            ab = b - a
            t = np.clip(((x - a[0]) * ab[0] + (y - a[1]) * ab[1]) / float(ab @ ab), 0, 1)
            d = np.hypot(x - (a[0] + t * ab[0]), y - (a[1] + t * ab[1])) - road.width / 2
            best = np.minimum(best, d.astype(np.float32))
    return best


def generate_layout(size_x: float, size_y: float, seed: int, zone_size: float = 60.0) -> SceneLayout:
    """A random layout for the area; ``zone_size`` is the typical zone diameter in metres."""
    if size_x <= 0 or size_y <= 0:
        raise ValueError(f"area size must be positive, got {size_x} x {size_y}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5CE7E]))
    lay = SceneLayout(float(size_x), float(size_y), int(seed))
    sun = rng.uniform(0, 2 * math.pi)
    lay.sun_dir = np.array([math.cos(sun), math.sin(sun)])

    # Roads: main paved roads crossing the area, plus dirt tracks.
    n_main = max(1, int(round(math.sqrt(size_x * size_y) / 180)))
    for _ in range(n_main):
        lay.roads.append(Road(_polyline(rng, size_x, size_y, 3), float(rng.uniform(6, 9)), True))
    for _ in range(max(1, n_main)):
        lay.roads.append(Road(_polyline(rng, size_x, size_y, 4), float(rng.uniform(2.5, 4)), False))

    # Zones: jittered grid of Voronoi seeds (beyond the area edge too, so border zones are not huge).
    nx = max(1, int(math.ceil(size_x / zone_size))) + 2
    ny = max(1, int(math.ceil(size_y / zone_size))) + 2
    gx, gy = np.meshgrid((np.arange(nx) - (nx - 1) / 2) * zone_size, (np.arange(ny) - (ny - 1) / 2) * zone_size)
    seeds = np.stack([gx.ravel(), gy.ravel()], 1) + rng.uniform(-0.4, 0.4, (gx.size, 2)) * zone_size
    lay.zone_seeds = seeds
    lay.zone_types = [ZONE_TYPES[i] for i in rng.choice(len(ZONE_TYPES), len(seeds), p=_ZONE_PROBS)]
    lay.zone_angles = rng.uniform(0, math.pi, len(seeds))
    lay.zone_periods = rng.uniform(0.7, 2.5, len(seeds))
    lay.zone_colors = np.stack([_zone_palette(k, rng) for k in lay.zone_types])

    half = np.array([size_x / 2, size_y / 2])
    margin = 10.0  # objects slightly outside the area keep the area's border looking like the inside

    def candidates(n: int) -> np.ndarray:
        return rng.uniform(-half - margin, half + margin, (n, 2))

    area = (size_x + 2 * margin) * (size_y + 2 * margin)
    # Buildings: in residential zones on a jittered grid aligned with the zone, away from roads.
    pts = candidates(int(area / 250))
    zone, border = lay.zone_of(pts[:, 0], pts[:, 1])
    road_d = _road_distance(lay.roads, pts[:, 0], pts[:, 1])
    roofs = np.array([(0.62, 0.30, 0.22), (0.35, 0.35, 0.38), (0.50, 0.42, 0.36), (0.72, 0.72, 0.70),
                      (0.55, 0.25, 0.20), (0.28, 0.30, 0.34)])
    placed: list[Building] = []
    for p, z, b, rd in zip(pts, zone, border, road_d):
        if lay.zone_types[z] != "residential" or b < 6 or rd < 6:
            continue
        hs = np.array([rng.uniform(4, 10), rng.uniform(3.5, 6.5)])
        if any(np.hypot(*(p - q.center)) < np.hypot(*hs) + np.hypot(*q.half_size) + 2 for q in placed):
            continue
        ang = float(lay.zone_angles[z] + rng.choice([0, math.pi / 2]) + rng.normal(0, 0.05))
        color = np.clip(roofs[rng.integers(len(roofs))] + rng.normal(0, 0.04, 3), 0.05, 0.95)
        placed.append(Building(p, hs, ang, float(rng.uniform(4, 12)), color))
    lay.buildings = placed

    # Trees: dense in forest, scattered in residential / meadow, rows along roads.
    pts = candidates(int(area / 6))
    zone, border = lay.zone_of(pts[:, 0], pts[:, 1])
    road_d = _road_distance(lay.roads, pts[:, 0], pts[:, 1])
    keep_prob = np.array([{"forest": 0.9, "residential": 0.10, "meadow": 0.04, "field": 0.002,
                           "parking": 0.01, "soil": 0.01}[lay.zone_types[z]] for z in zone])
    keep_prob = np.where((road_d > 1.5) & (road_d < 5.0), np.maximum(keep_prob, 0.25), keep_prob)
    keep = (rng.uniform(size=len(pts)) < keep_prob) & (road_d > 1.0)
    in_bldg = np.zeros(len(pts), bool)
    for bd in placed:
        in_bldg |= bd.contains(pts[:, 0], pts[:, 1]) | (np.hypot(*(pts - bd.center).T) < np.hypot(*bd.half_size) + 1)
    keep &= ~in_bldg
    tp = pts[keep]
    lay.trees = np.column_stack([tp, rng.uniform(1.5, 4.5, len(tp)), rng.uniform(0, 1, len(tp))])

    # Cars: on paved roads and in parking lots.
    cars = []
    for road in lay.roads:
        if not road.paved:
            continue
        for a, b in zip(road.points[:-1], road.points[1:]):
            L = float(np.hypot(*(b - a)))
            d = (b - a) / L
            n = np.array([-d[1], d[0]])
            for t in rng.uniform(0, L, int(L / 40)):
                side = rng.choice([-1, 1]) * road.width / 4
                c = a + t * d + side * n
                cars.append([c[0], c[1], math.atan2(d[1], d[0]), *rng.uniform(0.1, 0.9, 3), rng.uniform(3.8, 5)])
    pts = candidates(int(area / 30))
    zone, _ = lay.zone_of(pts[:, 0], pts[:, 1])
    for p, z in zip(pts, zone):
        if lay.zone_types[z] == "parking" and rng.uniform() < 0.5:
            cars.append([p[0], p[1], lay.zone_angles[z] + math.pi / 2, *rng.uniform(0.1, 0.9, 3), rng.uniform(3.8, 5)])
    lay.cars = np.array(cars, dtype=np.float64).reshape(-1, 7)
    return lay


def road_distance(layout: SceneLayout, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return _road_distance(layout.roads, x, y)
