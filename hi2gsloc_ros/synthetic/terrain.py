"""Height-field terrain: smooth procedural hills (summed value noise) plus optional buildings as raised flat boxes.

The height field is a regular grid, bilinearly interpolated, so height and gradient are defined everywhere and the
ray caster, the Gaussian sampler and the tests all evaluate the very same surface. Outside the grid the terrain
is mirrored (continuous), so oblique views that look past the area still see ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter

from hi2gsloc_ros.synthetic.layout import SceneLayout
from hi2gsloc_ros.synthetic.noise import fbm


@dataclass
class TerrainConfig:
    """hill_amplitude: peak-to-valley height of the hills (m), 0 = flat; hill_wavelength: size of the largest
    hills (m); resolution: grid spacing (m) — walls of buildings are one grid cell wide; buildings: raise the
    layout's buildings; base_height: mean ground height (m)."""

    hill_amplitude: float = 12.0
    hill_wavelength: float = 180.0
    octaves: int = 4
    resolution: float = 0.25
    buildings: bool = False
    base_height: float = 0.0

    def __post_init__(self) -> None:
        if self.resolution <= 0:
            raise ValueError(f"terrain resolution must be positive, got {self.resolution}")
        if self.hill_amplitude < 0:
            raise ValueError(f"hill_amplitude must be >= 0, got {self.hill_amplitude}")
        if self.hill_wavelength <= 0:
            raise ValueError(f"hill_wavelength must be positive, got {self.hill_wavelength}")


def _reflect(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Mirror coordinates into [lo, hi] (period 2 * (hi - lo)); continuous, identity inside."""
    if v.size == 0 or (v.min() >= lo and v.max() <= hi):  # the common case, at a fraction of the cost of mod
        return v
    span = hi - lo
    w = np.mod(v - lo, 2 * span)
    return lo + np.where(w > span, 2 * span - w, w)


class HeightField:
    """heights [ny, nx] float64 at x = x0 + i * res, y = y0 + j * res (row j, column i)."""

    def __init__(self, heights: np.ndarray, x0: float, y0: float, res: float, tile_size: float = 8.0):
        self.heights = np.ascontiguousarray(heights, dtype=np.float64)
        if self.heights.ndim != 2 or min(self.heights.shape) < 2:
            raise ValueError(f"heights must be a 2-D grid of at least 2x2, got shape {self.heights.shape}")
        self.x0, self.y0, self.res = float(x0), float(y0), float(res)
        self.ny, self.nx = self.heights.shape
        self.x1 = self.x0 + (self.nx - 1) * self.res
        self.y1 = self.y0 + (self.ny - 1) * self.res
        self.hmin = float(self.heights.min())
        self.hmax = float(self.heights.max())
        # Max height per tile, dilated by one tile: any point within tile_size (horizontally) of a point in a tile
        # lies below that tile's value, which lets the ray caster skip empty space safely.
        self.tile_cells = max(1, int(round(tile_size / self.res)))
        self.tile_size = self.tile_cells * self.res
        tny = -(-(self.ny - 1) // self.tile_cells)
        tnx = -(-(self.nx - 1) // self.tile_cells)
        pad = np.pad(self.heights, ((0, tny * self.tile_cells + 1 - self.ny), (0, tnx * self.tile_cells + 1 - self.nx)),
                     mode="edge")
        tmax = np.full((tny, tnx), -np.inf)
        for dj in range(self.tile_cells + 1):  # include the shared edge row/column of each tile
            for di in range(self.tile_cells + 1):
                tmax = np.maximum(tmax, pad[dj: dj + tny * self.tile_cells: self.tile_cells,
                                            di: di + tnx * self.tile_cells: self.tile_cells][:tny, :tnx])
        self.tile_max = maximum_filter(tmax, size=3, mode="nearest")

    def _cell(self, x: np.ndarray, y: np.ndarray):
        x = _reflect(np.asarray(x, dtype=np.float64), self.x0, self.x1)
        y = _reflect(np.asarray(y, dtype=np.float64), self.y0, self.y1)
        gx = (x - self.x0) / self.res
        gy = (y - self.y0) / self.res
        i = np.clip(np.floor(gx).astype(np.int64), 0, self.nx - 2)
        j = np.clip(np.floor(gy).astype(np.int64), 0, self.ny - 2)
        return i, j, gx - i, gy - j, x, y

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height [same shape as x] at world x, y (mirrored outside the grid)."""
        i, j, fx, fy, _, _ = self._cell(x, y)
        h = self.heights.ravel()
        k = j * self.nx + i
        h00, h10, h01, h11 = h[k], h[k + 1], h[k + self.nx], h[k + self.nx + 1]
        return (h00 * (1 - fx) + h10 * fx) * (1 - fy) + (h01 * (1 - fx) + h11 * fx) * fy

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy) of the bilinear surface (in the mirrored frame's orientation outside the grid)."""
        i, j, fx, fy, _, _ = self._cell(x, y)
        h = self.heights.ravel()
        k = j * self.nx + i
        h00, h10, h01, h11 = h[k], h[k + 1], h[k + self.nx], h[k + self.nx + 1]
        dx = ((h10 - h00) * (1 - fy) + (h11 - h01) * fy) / self.res
        dy = ((h01 - h00) * (1 - fx) + (h11 - h10) * fx) / self.res
        return dx, dy

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Unit upward normals [..., 3]."""
        dx, dy = self.gradient(x, y)
        n = np.stack([-dx, -dy, np.ones_like(dx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def tile_max_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Upper bound of the height within ``tile_size`` (horizontal) of each point."""
        x = _reflect(np.asarray(x, dtype=np.float64), self.x0, self.x1)
        y = _reflect(np.asarray(y, dtype=np.float64), self.y0, self.y1)
        ti = np.clip(((x - self.x0) / self.tile_size).astype(np.int64), 0, self.tile_max.shape[1] - 1)
        tj = np.clip(((y - self.y0) / self.tile_size).astype(np.int64), 0, self.tile_max.shape[0] - 1)
        return self.tile_max[tj, ti]


def make_terrain(layout: SceneLayout, config: TerrainConfig | None = None) -> HeightField:
    """Hills from fractal value noise over the layout's area (+ buildings when ``config.buildings``)."""
    cfg = config or TerrainConfig()
    x0, y0, x1, y1 = layout.extent
    nx = int(math.ceil((x1 - x0) / cfg.resolution)) + 1
    ny = int(math.ceil((y1 - y0) / cfg.resolution)) + 1
    xs = x0 + np.arange(nx) * cfg.resolution
    ys = y0 + np.arange(ny) * cfg.resolution
    X, Y = np.meshgrid(xs, ys)
    heights = np.full((ny, nx), float(cfg.base_height))
    if cfg.hill_amplitude > 0:
        n = fbm(X, Y, cfg.hill_wavelength, cfg.octaves, layout.seed * 17 + 3, gain=0.45).astype(np.float64)
        # Rescaled so the peak-to-valley range over the area is exactly hill_amplitude, centred on base_height.
        heights += cfg.hill_amplitude * ((n - n.min()) / max(1e-12, float(np.ptp(n))) - 0.5)
    if cfg.buildings:
        for b in layout.buildings:
            bx0, by0, bx1, by1 = b.bbox()
            i0, i1 = max(0, int((bx0 - x0) / cfg.resolution) - 1), min(nx, int((bx1 - x0) / cfg.resolution) + 2)
            j0, j1 = max(0, int((by0 - y0) / cfg.resolution) - 1), min(ny, int((by1 - y0) / cfg.resolution) + 2)
            if i0 >= i1 or j0 >= j1:
                continue
            # Fractional coverage of each grid node's cell (4 x 4 sub-samples): walls become straight ramps one
            # cell wide instead of a staircase, whose teeth a grazing ray could slip through between samples.
            xw, yw = X[j0:j1, i0:i1], Y[j0:j1, i0:i1]
            offs = (np.arange(4) + 0.5) / 4 - 0.5
            cover = np.mean([b.contains(xw + ox * cfg.resolution, yw + oy * cfg.resolution)
                             for oy in offs for ox in offs], axis=0)
            if not cover.any():
                continue
            block = heights[j0:j1, i0:i1]
            roof = float(block[cover > 0].max()) + b.height  # flat roof above the highest ground under it
            heights[j0:j1, i0:i1] = block + cover * (roof - block)
    return HeightField(heights, x0, y0, cfg.resolution)


def flat_terrain(size_x: float, size_y: float, height: float = 0.0, resolution: float = 1.0) -> HeightField:
    """A flat plane at ``height`` over the area centred at the origin (for tests and calibration)."""
    nx = int(math.ceil(size_x / resolution)) + 1
    ny = int(math.ceil(size_y / resolution)) + 1
    return HeightField(np.full((ny, nx), float(height)), -size_x / 2, -size_y / 2, resolution)
