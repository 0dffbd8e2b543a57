"""A mission-sized synthetic map generated directly as feature Gaussians (no training), and a survey flight over it.

What a map of square kilometres is for the store and the tracker: tens of millions of Gaussians in a grid of
VastGaussian cells, more bytes than the memory budget. Training and fitting such a map would take hours on a CPU;
here the Gaussians are generated as the synthetic scenes' are (flat discs on a height field every ``spacing_m``,
``synthetic.surface``), coloured by deterministic value noise (``synthetic.noise``: texture from 60 m down to
2.5 m, a few pixels at the flight's GSD, so the photometric stage has something to align) with saturated
rectangles ("roofs"), and given float16 features [N, D] that are a smooth function of position (value noise
through a fixed random projection): the right size and layout, not XFeat descriptors, so only the tracking path
(photometric alignment on the RGB render) is meaningful on this map, not a cold relocalization. Written cell by
cell with the real ``MapWriter`` (one cell in memory at a time), with landmarks sampled per cell.

SH degree 1 (coefficients beyond DC zero): the bytes of a map with view-dependent colour; at degree 0 the 10M
Gaussians of the default area would fit in 1.9 GB, under the default 2 GB budget, and nothing would be paged.

The flight (``survey_flight``): two straight legs along the borders between cell rows (each leg sees two rows),
joined by a half circle, at constant altitude and speed, heading along track, nadir camera.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.map.gaussians import GaussianCloud, rgb_to_sh_dc
from hi2gsloc_ros.map.store import Landmarks, MapStore, MapWriter
from hi2gsloc_ros.render.rasterizer import render_cloud
from hi2gsloc_ros.synthetic.noise import fbm, value_noise

# The camera of the map and the flight: 320 x 240, f = 260 px (GSD 0.46 m at 120 m)
CAMERA = PinholeCamera(260.0, 260.0, 160.0, 120.0, 320, 240)


class LargeAreaError(ValueError):
    """A large-area configuration that cannot be generated; the message names the field."""


@dataclass
class LargeAreaConfig:
    size_m: float = 2400.0  # square side; the map spans [-size/2, size/2]^2
    spacing_m: float = 0.75  # one Gaussian every spacing_m: (size / spacing)^2 Gaussians (10.24M by default)
    grid: int = 4  # cells per side (grid^2 cells)
    sh_degree: int = 1
    feature_dim: int = 64
    relief_m: float = 6.0
    roofs_per_km2: float = 250.0
    landmarks_per_cell: int = 2000
    seed: int = 0
    camera: PinholeCamera = field(default_factory=lambda: CAMERA)

    def __post_init__(self) -> None:
        if not (self.size_m > 0 and self.spacing_m > 0 and self.size_m / self.spacing_m >= self.grid):
            raise LargeAreaError(f"size_m {self.size_m} / spacing_m {self.spacing_m} must give >= grid points")
        if self.grid < 1 or self.sh_degree not in (0, 1, 2, 3) or self.feature_dim < 1:
            raise LargeAreaError(f"grid >= 1, sh_degree 0..3, feature_dim >= 1 (got {self.grid}, {self.sh_degree}, "
                                 f"{self.feature_dim})")

    @property
    def points_per_side(self) -> int:
        return int(math.floor(self.size_m / self.spacing_m))

    @property
    def num_gaussians(self) -> int:
        return self.points_per_side ** 2

    def to_dict(self) -> dict:
        d = asdict(self)
        d["camera"] = self.camera.to_dict()
        return d


def terrain_height(config: LargeAreaConfig, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return config.relief_m * fbm(x, y, 300.0, 3, seed=config.seed + 5)


def _cell_ranges(config: LargeAreaConfig, ix: int, iy: int) -> tuple[range, range]:
    n = config.points_per_side
    edges = np.linspace(0, n, config.grid + 1).round().astype(int)
    return range(edges[ix], edges[ix + 1]), range(edges[iy], edges[iy + 1])


def _lattice(config: LargeAreaConfig, idx: range) -> np.ndarray:
    return -config.size_m / 2 + (np.arange(idx.start, idx.stop) + 0.5) * config.spacing_m


def _roofs(config: LargeAreaConfig) -> np.ndarray:
    """[R, 7] rectangles over the whole area: x0, y0, x1, y1, r, g, b (deterministic from the seed)."""
    rng = np.random.default_rng(config.seed + 17)
    count = int(config.roofs_per_km2 * (config.size_m / 1000.0) ** 2)
    c = rng.uniform(-config.size_m / 2, config.size_m / 2, (count, 2))
    half = rng.uniform(2.0, 12.0, (count, 2))
    return np.concatenate([c - half, c + half, rng.uniform(0.0, 1.0, (count, 3))], axis=1)


def _features(config: LargeAreaConfig, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[N, D] float16 unit vectors, a smooth function of position (8 value-noise channels, 3-24 m, through a fixed
    random projection)."""
    w = np.random.default_rng(config.seed + 23).normal(size=(8, config.feature_dim)).astype(np.float32)
    z = np.stack([value_noise(x, y, wl, config.seed + 100 + k) for k, wl in
                  enumerate((3.0, 4.5, 6.0, 9.0, 12.0, 16.0, 20.0, 24.0))], axis=1)
    f = np.tanh(z @ w)
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-6)
    return f.astype(np.float16)


def cell_cloud(config: LargeAreaConfig, ix: int, iy: int) -> GaussianCloud:
    """The Gaussians of cell (ix, iy) (cells tile the area's lattice without overlap), with features."""
    rx, ry = _cell_ranges(config, ix, iy)
    X, Y = np.meshgrid(_lattice(config, rx), _lattice(config, ry), indexing="ij")
    x, y = X.ravel(), Y.ravel()
    n = x.size
    s = config.seed
    grey = 0.5 + 0.3 * fbm(x, y, 60.0, 4, seed=s + 1) + 0.2 * fbm(x, y, 2.5, 2, seed=s + 4)
    rgb = np.stack([grey + 0.12 * fbm(x, y, 80.0, 2, seed=s + 2), grey,
                    grey - 0.12 * fbm(x, y, 80.0, 2, seed=s + 3)], axis=1)
    x0, x1, y0, y1 = x.min(), x.max(), y.min(), y.max()
    for r in _roofs(config):
        if r[2] < x0 or r[0] > x1 or r[3] < y0 or r[1] > y1:
            continue
        m = (x >= r[0]) & (x <= r[2]) & (y >= r[1]) & (y <= r[3])
        rgb[m] = r[4:7]
    rgb = np.clip(rgb, 0.02, 0.98)
    k = (config.sh_degree + 1) ** 2
    sh = np.zeros((n, k, 3), dtype=np.float32)
    sh[:, 0] = rgb_to_sh_dc(rgb)
    sp = config.spacing_m
    return GaussianCloud(
        means=np.stack([x, y, terrain_height(config, x, y)], axis=1),
        quats=np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (n, 1)),
        log_scales=np.log(np.tile(np.array([0.6 * sp, 0.6 * sp, 0.05], dtype=np.float32), (n, 1))),
        opacity_logits=np.full(n, 6.0, dtype=np.float32),
        sh=sh,
        features=_features(config, x, y),
    )


def generate_large_area(config: LargeAreaConfig, out_dir: str | os.PathLike, progress=None) -> Path:
    """Write the map directory (grid^2 cells, landmarks, no detector) to out_dir; returns it. progress(i, n)."""
    rng = np.random.default_rng(config.seed + 31)
    n_cells = config.grid ** 2
    lm_parts = []
    with MapWriter(out_dir) as w:
        for ix in range(config.grid):
            for iy in range(config.grid):
                cloud = cell_cloud(config, ix, iy)
                half = config.size_m / 2
                step = config.size_m / config.grid
                lo = [-half + ix * step, -half + iy * step, float(cloud.means[:, 2].min())]
                hi = [-half + (ix + 1) * step, -half + (iy + 1) * step, float(cloud.means[:, 2].max())]
                cid = w.add_cell(cloud, lo, hi)
                rows = np.sort(rng.choice(len(cloud), min(config.landmarks_per_cell, len(cloud)), replace=False))
                lm_parts.append((cloud.means[rows], cloud.features[rows], rows, np.full(rows.size, cid)))
                del cloud
                if progress is not None:
                    progress(cid + 1, n_cells)
        pos, feat, gid, cids = (np.concatenate(p) for p in zip(*lm_parts))
        w.set_landmarks(Landmarks(pos, feat, gid, cids, np.ones(len(pos), np.float32)))
        cam = config.camera
        extractor = {"name": "xfeat", "dim": config.feature_dim, "coarse_stride": 8,
                     "fine_long_edge": max(cam.width, cam.height), "input_width": cam.width,
                     "input_height": cam.height, "canonical_heading": False}
        return w.finalize(extractor, [cam], built_by={"tool": "hi2gsloc_ros.synthetic.large_area",
                                                      "config": config.to_dict()},
                          extra={"synthetic_features": "value noise, not XFeat: tracking only"},
                          grid=[config.grid, config.grid])


def nadir_pose(x: float, y: float, z: float, heading_rad: float) -> np.ndarray:
    """T_cam_world [4, 4] of a nadir camera at (x, y, z) whose image top points along heading (ENU, from +x)."""
    f = np.array([math.cos(heading_rad), math.sin(heading_rad), 0.0])
    zc = np.array([0.0, 0.0, -1.0])
    yc = -f
    xc = np.cross(yc, zc)
    R_wc = np.stack([xc, yc, zc], axis=1)
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ np.array([x, y, z])
    return T


def survey_flight(config: LargeAreaConfig, altitude_m: float, speed_mps: float, rate_hz: float,
                  margin_m: float = 100.0) -> tuple[list[tuple[int, np.ndarray]], float]:
    """Frames (stamp_ns, T_cam_world [4, 4]) of the survey flight and its length in metres.

    West to east along y = -size/4, a half circle of radius size/4 (counter-clockwise), east to west along
    y = +size/4; the legs run ``margin_m`` plus the radius clear of the map's edges."""
    r = config.size_m / 4
    x_start = -config.size_m / 2 + margin_m
    x_turn = config.size_m / 2 - margin_m - r
    leg = x_turn - x_start
    if leg <= 0:
        raise LargeAreaError(f"size_m {config.size_m} leaves no straight leg with margin {margin_m} m")
    length = 2 * leg + math.pi * r
    frames = []
    n = int(length / speed_mps * rate_hz) + 1
    for k in range(n):
        s = k * speed_mps / rate_hz
        if s <= leg:
            x, y, h = x_start + s, -r, 0.0
        elif s <= leg + math.pi * r:
            a = (s - leg) / r
            x, y, h = x_turn + r * math.sin(a), -r * math.cos(a), a
        else:
            x, y, h = x_turn - (s - leg - math.pi * r), r, math.pi
        frames.append((int(round(k * 1e9 / rate_hz)), nadir_pose(x, y, altitude_m, h)))
    return frames, length


def render_frames(map_dir: str | os.PathLike, camera: PinholeCamera, poses: list[np.ndarray],
                  budget_bytes: int | None = None) -> np.ndarray:
    """[F, H, W, 3] uint8 RGB renders of the map's Gaussians at the poses (the flight's images)."""
    out = np.empty((len(poses), camera.height, camera.width, 3), dtype=np.uint8)
    with MapStore(map_dir, budget_bytes=budget_bytes, crop_views=True) as store:
        for i, T in enumerate(poses):
            cloud = store.gaussians_for_view(camera, T)
            r = render_cloud(cloud, camera, T, with_rgb=True, with_features=False, backend="numba")
            assert r.rgb is not None
            out[i] = (r.rgb.clamp(0, 1) * 255).round().byte().cpu().numpy()
    return out


__all__ = ["CAMERA", "LargeAreaConfig", "LargeAreaError", "cell_cloud", "generate_large_area", "nadir_pose",
           "render_frames", "survey_flight", "terrain_height"]
