"""Ground textures: a baked base image over the area plus resolution-free procedural detail.

``Texture.sample(x, y)`` is the one colour function of a scene: the ray caster colours hit points with it and the
Gaussian sampler colours Gaussians with it. The base image (row 0 = north, column 0 = west, pixel centres at
x0 + (i + 0.5) * px, y1 - (j + 0.5) * py) is either painted procedurally from a SceneLayout (roads, crop rows at
varying orientations, roofs with shadows, shaded trees, cars, gravel) or an orthomosaic stretched over the area.
On top, value noise at 4-25 cm wavelengths (amplitude per material) gives texture at GSDs finer than the base,
so a keypoint network finds structure at 1-5 cm per pixel as well as at 20 cm.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hi2gsloc_ros.synthetic.layout import ZONE_TYPES, SceneLayout
from hi2gsloc_ros.synthetic.noise import fbm, value_noise
from hi2gsloc_ros.synthetic.terrain import _reflect

NEUTRAL_GROUND = np.array([0.47, 0.44, 0.37], dtype=np.float32)  # fill for transparent orthomosaic pixels
DETAIL_WAVELENGTHS = (0.04, 0.1, 0.25)  # m
DETAIL_WEIGHTS = (0.35, 0.35, 0.3)
# Speckles (pebbles, tufts, litter): (cell size m, blob radius range m, probability per cell).
SPECKLE_SCALES = ((0.25, (0.02, 0.06), 0.35), (0.9, (0.06, 0.16), 0.3))


class TextureError(ValueError):
    """A texture image is missing or unusable; the message names the file."""


def _speckles(x, y, seed: int) -> np.ndarray:
    """Sparse small blobs (pebbles, tufts of grass, litter) [...] in [-1.6, 1.4]: at most one per grid cell of each
    scale, at a hashed position, radius and brightness. Noise alone has no distinctive points; these give a keypoint
    detector corner-like structure at 1-5 cm per pixel, where the baked base image is only a smooth gradient."""
    from hi2gsloc_ros.synthetic.noise import _hash01

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    out = np.zeros(x.shape, np.float32)
    for k, (cell, (r0, r1), prob) in enumerate(SPECKLE_SCALES):
        ix = np.floor(x / cell).astype(np.int64)
        iy = np.floor(y / cell).astype(np.int64)
        s = seed * 97 + 7 * k + 1
        present = _hash01(ix, iy, s) < prob
        r = r0 + (r1 - r0) * _hash01(ix, iy, s + 1)
        # Centres keep a radius' distance from the cell border, so a blob never needs the neighbouring cells.
        cx = (ix + _hash01(ix, iy, s + 2) * (1 - 2 * r / cell)) * cell + r
        cy = (iy + _hash01(ix, iy, s + 3) * (1 - 2 * r / cell)) * cell + r
        bright = _hash01(ix, iy, s + 4) * 1.5 - 0.8
        d = np.hypot(x - cx, y - cy) / r
        blob = np.clip((1.0 - d) / 0.4, 0, 1)
        out += np.where(present, bright * blob * blob * (3 - 2 * blob), 0).astype(np.float32)
    return out


class Texture:
    """rgb [H, W, 3] float32 in [0, 1]; extent (x0, y0, x1, y1) metres; detail_amp [H, W] float32 (relative
    luminance amplitude of the fine detail); opaque [H, W] bool or None (orthomosaic coverage)."""

    def __init__(self, rgb: np.ndarray, extent, detail_amp: np.ndarray | float = 0.1, opaque: np.ndarray | None = None,
                 seed: int = 0, name: str = "procedural"):
        self.rgb = np.ascontiguousarray(rgb, dtype=np.float32)
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise TextureError(f"texture rgb must be [H, W, 3], got {self.rgb.shape}")
        self.h, self.w = self.rgb.shape[:2]
        self.extent = tuple(float(v) for v in extent)
        x0, y0, x1, y1 = self.extent
        if not (x1 > x0 and y1 > y0):
            raise TextureError(f"texture extent must have x1 > x0 and y1 > y0, got {self.extent}")
        self.px = (x1 - x0) / self.w
        self.py = (y1 - y0) / self.h
        amp = np.asarray(detail_amp, dtype=np.float32)
        self.detail_amp = np.full((self.h, self.w), float(amp), np.float32) if amp.ndim == 0 else amp
        if self.detail_amp.shape != (self.h, self.w):
            raise TextureError(f"detail_amp must be [H, W] = {(self.h, self.w)}, got {self.detail_amp.shape}")
        self.opaque = opaque
        self.seed = int(seed)
        self.name = name
        # Colour and detail amplitude side by side, so one bilinear gather serves both (memory-bound look-ups).
        self._rgba = np.ascontiguousarray(np.concatenate([self.rgb, self.detail_amp[..., None]], axis=2))

    @property
    def resolution(self) -> float:
        """Metres per base pixel (the larger of the two axes)."""
        return max(self.px, self.py)

    def _pixel_coords(self, x, y):
        x0, y0, x1, y1 = self.extent
        x = _reflect(np.asarray(x, dtype=np.float64), x0, x1)
        y = _reflect(np.asarray(y, dtype=np.float64), y0, y1)
        return (x - x0) / self.px - 0.5, (y1 - y) / self.py - 0.5  # continuous column, row (pixel centres at ints)

    def _bilinear(self, arr: np.ndarray, fu: np.ndarray, fv: np.ndarray) -> np.ndarray:
        h, w = arr.shape[:2]
        fu = np.clip(fu, 0, w - 1)
        fv = np.clip(fv, 0, h - 1)
        i = np.minimum(fu.astype(np.int64), w - 2) if w > 1 else np.zeros(fu.shape, np.int64)
        j = np.minimum(fv.astype(np.int64), h - 2) if h > 1 else np.zeros(fv.shape, np.int64)
        a = (fu - i).astype(np.float32)
        b = (fv - j).astype(np.float32)
        i1 = np.minimum(i + 1, w - 1)
        j1 = np.minimum(j + 1, h - 1)
        if arr.ndim == 3:
            a, b = a[..., None], b[..., None]
        return (arr[j, i] * (1 - a) + arr[j, i1] * a) * (1 - b) + (arr[j1, i] * (1 - a) + arr[j1, i1] * a) * b

    def base_color(self, x, y) -> np.ndarray:
        """Bilinear base colour [..., 3] (no fine detail), mirrored outside the extent."""
        fu, fv = self._pixel_coords(x, y)
        return self._bilinear(self.rgb, fu, fv)

    def _noise(self, x, y) -> np.ndarray:
        """Relative luminance detail [...] in about [-1, 1]: value noise plus speckles."""
        n = sum(w * value_noise(x, y, wl, self.seed * 31 + 101 + k)
                for k, (wl, w) in enumerate(zip(DETAIL_WAVELENGTHS, DETAIL_WEIGHTS)))
        # Speckles at 2.5x the noise contrast: they must read as distinct blobs, not as more noise.
        return n + 2.5 * _speckles(x, y, self.seed)

    def detail(self, x, y) -> np.ndarray:
        """Fine-detail luminance factor [...] (about 1 +- detail_amp)."""
        fu, fv = self._pixel_coords(x, y)
        return 1.0 + self._bilinear(self.detail_amp, fu, fv) * self._noise(x, y)

    def sample(self, x, y, detail: bool = True) -> np.ndarray:
        """Colour [..., 3] float32 in [0, 1] at world x, y (any shape)."""
        fu, fv = self._pixel_coords(x, y)
        rgba = self._bilinear(self._rgba, fu, fv)
        rgb = rgba[..., :3]
        if detail:
            rgb = rgb * (1.0 + rgba[..., 3] * self._noise(x, y))[..., None]
        return np.clip(rgb, 0.0, 1.0).astype(np.float32)

    def is_opaque(self, x, y) -> np.ndarray:
        """True where the source image had coverage (always True for procedural textures)."""
        if self.opaque is None:
            return np.ones(np.shape(x), bool)
        fu, fv = self._pixel_coords(x, y)
        i = np.clip(np.round(fu).astype(np.int64), 0, self.w - 1)
        j = np.clip(np.round(fv).astype(np.int64), 0, self.h - 1)
        return self.opaque[j, i]


# --------------------------------------------------------------------------------------------------------------
# Surface colour (ground texture, or a facade on walls)
# --------------------------------------------------------------------------------------------------------------
WALL_NORMAL_Z = 0.5  # surfaces steeper than 60 degrees are walls (hills never are; building walls always are)
_FACADES = np.array([(0.80, 0.75, 0.65), (0.85, 0.85, 0.82), (0.60, 0.60, 0.62), (0.62, 0.36, 0.28)], np.float32)


def facade_color(texture: Texture, x, y, z, nx, ny) -> np.ndarray:
    """Wall colour [N, 3] at points (x, y, z) [N] with horizontal outward normal direction (nx, ny) [N]: a
    plaster / brick tone varying by neighbourhood, with rows of windows every 3 m and columns every 2.6 m along
    the wall, plus the texture's fine detail. Oblique views see something wall-like instead of stretched roofs."""
    x, y, z = (np.asarray(v, dtype=np.float64) for v in (x, y, z))
    norm = np.maximum(np.hypot(nx, ny), 1e-12)
    along = (-np.asarray(ny) * x + np.asarray(nx) * y) / norm
    pick = np.clip(((value_noise(x, y, 25.0, texture.seed + 313) + 1) * 2).astype(int), 0, 3)
    col = _FACADES[pick]
    window = (np.abs(np.mod(z, 3.0) - 1.7) < 0.6) & (np.abs(np.mod(along, 2.6) - 1.3) < 0.6)
    col = np.where(window[:, None], np.array([0.18, 0.22, 0.27], np.float32), col)
    n = sum(w * value_noise(along, z, wl, texture.seed * 31 + 101 + k)
            for k, (wl, w) in enumerate(zip(DETAIL_WAVELENGTHS, DETAIL_WEIGHTS)))
    return np.clip(col * (1 + 0.08 * n)[:, None], 0, 1).astype(np.float32)


def surface_color(texture: Texture, points: np.ndarray, normals: np.ndarray, detail: bool = True) -> np.ndarray:
    """The scene's colour [N, 3] of surface points [N, 3] with unit normals [N, 3]: the ground texture, or a
    facade where the surface is a wall. The ray caster and the Gaussian sampler both colour through here."""
    out = texture.sample(points[:, 0], points[:, 1], detail=detail)
    wall = normals[:, 2] < WALL_NORMAL_Z
    if wall.any():
        p, n = points[wall], normals[wall]
        out[wall] = facade_color(texture, p[:, 0], p[:, 1], p[:, 2], n[:, 0], n[:, 1])
    return out


# --------------------------------------------------------------------------------------------------------------
# Orthomosaic textures
# --------------------------------------------------------------------------------------------------------------
def image_extent(path: str | Path, longer_side: float) -> tuple[float, float]:
    """(size_x, size_y) in metres of an image stretched with its aspect ratio kept, longer side = longer_side."""
    h, w = _read_image(path).shape[:2]
    s = float(longer_side) / max(h, w)
    return w * s, h * s


def _read_image(path: str | Path) -> np.ndarray:
    import cv2

    p = Path(path)
    if not p.is_file():
        raise TextureError(f"texture image {p} does not exist")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise TextureError(f"texture image {p} cannot be decoded")
    return img


def _no_data_mask(img: np.ndarray) -> np.ndarray:
    """[H, W] True where an orthomosaic has no imagery: alpha < 50 %, or saturated white connected to the image
    border (exporters often fill the outside with opaque white; white roofs inside the mosaic are kept)."""
    import cv2

    no_data = img[:, :, 3] < 0.5 if img.shape[2] == 4 else np.zeros(img.shape[:2], bool)
    white = np.all(img[:, :, :3] >= 0.97, axis=2) | no_data
    n, labels = cv2.connectedComponents(white.astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    border = border[border > 0]
    return no_data | np.isin(labels, border)


def texture_from_image(path: str | Path, extent, seed: int = 0, detail_amplitude: float = 0.08) -> Texture:
    """An orthomosaic (PNG/JPEG, RGB or RGBA, 8 or 16 bit) stretched over extent = (x0, y0, x1, y1).

    Pixels without imagery (transparent, or white fill around the mosaic, see _no_data_mask) become neutral ground
    with soft tonal noise, and are reported by ``Texture.is_opaque`` so flights can be kept over the imagery.
    """
    img = _read_image(path)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img.astype(np.float32) / scale
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    rgb = np.ascontiguousarray(img[:, :, 2::-1][:, :, :3])  # BGR(A) -> RGB
    no_data = _no_data_mask(img)
    opaque = None
    if no_data.any():
        opaque = ~no_data
        x0, y0, x1, y1 = extent
        h, w = rgb.shape[:2]
        X, Y = np.meshgrid(np.linspace(x0, x1, w), np.linspace(y1, y0, h))
        fill = NEUTRAL_GROUND[None, None] * (1 + 0.08 * fbm(X, Y, 15.0, 3, seed + 7)[..., None])
        rgb = np.where(no_data[..., None], fill, rgb).astype(np.float32)
    return Texture(rgb, extent, detail_amplitude, opaque, seed, name=str(path))


# --------------------------------------------------------------------------------------------------------------
# Procedural painting
# --------------------------------------------------------------------------------------------------------------
_DETAIL = {"field": 0.10, "meadow": 0.16, "forest": 0.16, "residential": 0.12, "parking": 0.14, "soil": 0.18}


def _smoothstep(e0: float, e1: float, v: np.ndarray) -> np.ndarray:
    t = np.clip((v - e0) / (e1 - e0), 0, 1)
    return t * t * (3 - 2 * t)


def _window(extent, px, shape, bx0, by0, bx1, by1):
    """Pixel slices (rows, cols) of the base image covering the world box, or None when outside."""
    x0, y0, x1, y1 = extent
    h, w = shape
    c0, c1 = max(0, int((bx0 - x0) / px)), min(w, int(math.ceil((bx1 - x0) / px)) + 1)
    r0, r1 = max(0, int((y1 - by1) / px)), min(h, int(math.ceil((y1 - by0) / px)) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    return slice(r0, r1), slice(c0, c1)


def _baked_fbm(xs: np.ndarray, ys: np.ndarray, wavelength: float, octaves: int, seed: int) -> np.ndarray:
    """fbm on the pixel grid (xs [W], ys [H]) -> [H, W], evaluated on a grid of a quarter of the finest
    wavelength and upsampled: the baked base only needs smooth noise, not the exact point function."""
    import cv2

    step = wavelength / 2 ** (octaves - 1) / 4
    px = abs(float(xs[1] - xs[0])) if len(xs) > 1 else step
    if step <= 2 * px:
        X, Y = np.meshgrid(xs, ys)
        return fbm(X, Y, wavelength, octaves, seed)
    f = step / px
    cw, ch = max(2, int(len(xs) / f) + 2), max(2, int(len(ys) / f) + 2)
    cx = np.linspace(xs[0], xs[-1], cw)
    cy = np.linspace(ys[0], ys[-1], ch)
    CX, CY = np.meshgrid(cx, cy)
    coarse = fbm(CX, CY, wavelength, octaves, seed).astype(np.float32)
    return cv2.resize(coarse, (len(xs), len(ys)), interpolation=cv2.INTER_LINEAR)


def procedural_texture(layout: SceneLayout, resolution: float = 0.2) -> Texture:
    """Paint the layout at ``resolution`` metres per pixel (400 m at 0.2 m: 2000 x 2000)."""
    if resolution <= 0:
        raise TextureError(f"texture resolution must be positive, got {resolution}")
    x0, y0, x1, y1 = layout.extent
    w = max(2, int(round((x1 - x0) / resolution)))
    h = max(2, int(round((y1 - y0) / resolution)))
    px = (x1 - x0) / w
    seed = layout.seed
    xs = (x0 + (np.arange(w) + 0.5) * px).astype(np.float32)
    ys = (y1 - (np.arange(h) + 0.5) * ((y1 - y0) / h)).astype(np.float32)
    X, Y = np.meshgrid(xs, ys)

    # Zones, with slightly warped borders so fields are not perfect polygons.
    wx = X + 3.0 * _baked_fbm(xs, ys, 35.0, 1, seed + 11)
    wy = Y + 3.0 * _baked_fbm(xs, ys, 35.0, 1, seed + 12)
    zone, border = layout.zone_of(wx, wy)
    ztype = np.array([ZONE_TYPES.index(t) for t in layout.zone_types], np.int32)[zone]
    c0 = layout.zone_colors[zone, 0].astype(np.float32)
    c1 = layout.zone_colors[zone, 1].astype(np.float32)
    ang = layout.zone_angles[zone].astype(np.float32)
    u = X * np.cos(ang) + Y * np.sin(ang)
    v = -X * np.sin(ang) + Y * np.cos(ang)
    low = _baked_fbm(xs, ys, 45.0, 3, seed + 21)
    mid = _baked_fbm(xs, ys, 5.0, 3, seed + 22)
    fine = _baked_fbm(xs, ys, 1.2, 2, seed + 23)

    img = np.empty((h, w, 3), np.float32)
    amp = np.zeros((h, w), np.float32)
    for k, kind in enumerate(ZONE_TYPES):
        m = ztype == k
        if not m.any():
            continue
        a, b = c0[m], c1[m]
        if kind == "field":
            per = layout.zone_periods[zone[m]].astype(np.float32)
            rows = 0.5 + 0.5 * np.cos(2 * np.pi * v[m] / per)
            cover = np.clip(0.75 + 0.6 * mid[m] + 0.2 * fine[m], 0, 1)
            t = _smoothstep(0.25, 0.75, rows) * cover
            col = a * (1 - t[:, None]) + b * t[:, None]
            # Tractor lanes every ~24 m across the rows: straight features at the zone's orientation.
            lane = np.abs(np.mod(u[m], 24.0) - 12.0) < 0.25
            col[lane] = a[lane] * 1.08
        elif kind == "meadow":
            t = np.clip(0.5 + 0.6 * mid[m] + 0.3 * fine[m], 0, 1)
            col = a * (1 - t[:, None]) + b * t[:, None]
        elif kind == "forest":
            t = np.clip(0.5 + 0.5 * fine[m], 0, 1)
            col = a * (1 - t[:, None]) + b * t[:, None]
        elif kind == "residential":
            col = a * (1 + 0.1 * mid[m])[:, None]
            path = np.abs(np.mod(u[m], 30.0) - 15.0) < 1.2  # garden paths / driveways
            col[path] = b[path]
        elif kind == "parking":
            bay = (np.abs(np.mod(u[m], 2.6) - 1.3) > 1.2) & (np.abs(np.mod(v[m], 14.0) - 7.0) > 1.5) & \
                  (np.abs(np.mod(v[m], 14.0) - 7.0) < 6.5)
            col = a * (1 + 0.15 * fine[m])[:, None]
            col[bay] = b[bay]
        else:  # soil with tyre tracks
            t = np.clip(0.5 + 0.7 * mid[m], 0, 1)
            col = a * (1 - t[:, None]) + b * t[:, None]
            track = np.abs(np.mod(v[m], 9.0) - 4.5) < 0.3
            col[track] *= 0.85
        img[m] = col
        amp[m] = _DETAIL[kind]
    img *= (1 + 0.12 * low + 0.05 * fine)[..., None]

    # Zone borders: hedges / field margins.
    hedge = _smoothstep(1.2, 0.4, border)
    img = img * (1 - 0.35 * hedge[..., None]) + np.array([0.22, 0.30, 0.15], np.float32) * 0.35 * hedge[..., None]

    _paint_roads(layout, (x0, y0, x1, y1), px, X, Y, img, amp, mid, fine)
    _paint_buildings(layout, (x0, y0, x1, y1), px, X, Y, img, amp, fine)
    _paint_trees(layout, (x0, y0, x1, y1), px, X, Y, img, amp)
    _paint_cars(layout, (x0, y0, x1, y1), px, X, Y, img)
    return Texture(np.clip(img, 0, 1), (x0, y0, x1, y1), amp, None, seed, name="procedural")


def _paint_roads(layout, extent, px, X, Y, img, amp, mid, fine) -> None:
    for road in layout.roads:
        along = 0.0
        for a, b in zip(road.points[:-1], road.points[1:]):
            L = float(np.hypot(*(b - a)))
            d = (b - a) / L
            n_pieces = max(1, int(math.ceil(L / 25.0)))  # short pieces so each is painted in a small window
            for k in range(n_pieces):
                p0 = a + d * (L * k / n_pieces)
                p1 = a + d * (L * (k + 1) / n_pieces)
                join = k == 0 and along > 0  # a polyline vertex: round join closes the wedge of the bend
                _paint_road_piece(road, p0, p1, along + L * k / n_pieces, join, extent, px, X, Y, img, amp, mid,
                                  fine)
            along += L


def _paint_road_piece(road, a, b, along, join, extent, px, X, Y, img, amp, mid, fine) -> None:
    r = road.width / 2 + 0.7
    win = _window(extent, px, X.shape, min(a[0], b[0]) - r, min(a[1], b[1]) - r, max(a[0], b[0]) + r,
                  max(a[1], b[1]) + r)
    if win is None:
        return
    x, y = X[win], Y[win]
    L = float(np.hypot(*(b - a)))
    d = (b - a) / L
    t_raw = (x - a[0]) * d[0] + (y - a[1]) * d[1]
    t = np.clip(t_raw, 0, L)
    lat = np.hypot(x - (a[0] + t * d[0]), y - (a[1] + t * d[1]))
    # Pieces paint only their own span (no round caps at piece ends, which would draw arcs of edge line).
    inside = (lat < road.width / 2 + 0.6) & (t_raw <= L) & ((t_raw >= 0) | join)
    if not inside.any():
        return
    sub, asub = img[win], amp[win]
    lt, tt = lat[inside], t[inside] + along
    edge = _smoothstep(road.width / 2 + 0.6, road.width / 2 - 0.1, lt)  # soft verge
    if road.paved:
        col = np.array([0.30, 0.30, 0.31], np.float32) * (1 + 0.08 * fine[win][inside])[:, None]
        white = (np.abs(lt - (road.width / 2 - 0.35)) < 0.08) | ((lt < 0.07) & (np.mod(tt, 9.0) < 4.5))
        col[white] = (0.88, 0.88, 0.85)
        asub[inside] = np.where(edge > 0.5, 0.06, asub[inside])
    else:
        col = np.array([0.58, 0.50, 0.38], np.float32) * (1 + 0.12 * mid[win][inside])[:, None]
        rut = np.abs(lt - road.width / 4) < 0.25
        col[rut] *= 0.85
        asub[inside] = np.where(edge > 0.5, 0.2, asub[inside])
    sub[inside] = sub[inside] * (1 - edge[:, None]) + col * edge[:, None]


def _paint_buildings(layout, extent, px, X, Y, img, amp, fine) -> None:
    sun = layout.sun_dir
    for bd in layout.buildings:
        L = bd.height * 0.7  # shadow length for a sun about 55 degrees high
        bx0, by0, bx1, by1 = bd.bbox()
        win = _window(extent, px, X.shape, min(bx0, bx0 - sun[0] * L), min(by0, by0 - sun[1] * L),
                      max(bx1, bx1 - sun[0] * L), max(by1, by1 - sun[1] * L))
        if win is None:
            continue
        x, y = X[win], Y[win]
        shadow = np.zeros(x.shape, bool)
        for f in np.linspace(0, 1, 8):  # union of shifted footprints = the cast shadow polygon
            shadow |= bd.contains(x + sun[0] * L * f, y + sun[1] * L * f)
        sub = img[win]
        sub[shadow] *= 0.55
        roof = bd.contains(x, y)
        if roof.any():
            uu, vv = bd.local(x, y)
            # Gable roof look: the half facing the sun is brighter, ridge and eaves darker.
            n_side = np.array([-math.sin(bd.angle), math.cos(bd.angle)])
            lit = np.where(vv >= 0, 1.0, -1.0) * float(n_side @ sun)
            shade = 1.0 + 0.18 * lit
            ridge = np.abs(vv) < 0.15
            eave = (np.abs(vv) > bd.half_size[1] - 0.3) | (np.abs(uu) > bd.half_size[0] - 0.3)
            tiles = 1.0 + 0.06 * np.cos(2 * np.pi * vv / 0.35) + 0.05 * fine[win]
            col = bd.roof_color[None, None, :] * (shade * tiles)[..., None]
            col = np.where((ridge | eave)[..., None], col * 0.75, col)
            sub[roof] = col[roof]
            amp[win][roof] = 0.05
        img[win] = sub


def _paint_trees(layout, extent, px, X, Y, img, amp) -> None:
    sun = layout.sun_dir
    seed = layout.seed
    for tx, ty, r, tone in layout.trees:
        sx, sy = tx - sun[0] * r * 1.3, ty - sun[1] * r * 1.3  # shadow centre, away from the sun
        win = _window(extent, px, X.shape, min(tx, sx) - r - 1, min(ty, sy) - r - 1, max(tx, sx) + r + 1,
                      max(ty, sy) + r + 1)
        if win is None:
            continue
        x, y = X[win], Y[win]
        sub = img[win]
        ds = np.hypot(x - sx, y - sy) / r
        sub *= (1 - 0.45 * _smoothstep(1.05, 0.8, ds))[..., None]
        dx, dy = x - tx, y - ty
        rr = np.hypot(dx, dy) / r
        lumpy = 1 + 0.15 * value_noise(dx, dy, r * 0.6, seed + int(tone * 1e6))  # irregular crown outline
        alpha = _smoothstep(1.0, 0.85, rr / lumpy)
        if not alpha.any():
            img[win] = sub
            continue
        light = 0.78 + 0.32 * np.clip((dx * sun[0] + dy * sun[1]) / r, -1, 1) * np.sqrt(np.clip(1 - rr ** 2, 0, 1))
        clumps = 1 + 0.18 * value_noise(x, y, 0.7, seed + 77)
        base = np.array([0.16 + 0.10 * tone, 0.30 + 0.12 * tone, 0.12 + 0.05 * tone], np.float32)
        col = base[None, None, :] * (light * clumps)[..., None]
        sub[:] = sub * (1 - alpha[..., None]) + col * alpha[..., None]
        img[win] = sub
        amp[win] = np.where(alpha > 0.5, 0.2, amp[win])


def _paint_cars(layout, extent, px, X, Y, img) -> None:
    for cx, cy, a, r, g, b, length in layout.cars:
        win = _window(extent, px, X.shape, cx - 3, cy - 3, cx + 3, cy + 3)
        if win is None:
            continue
        x, y = X[win], Y[win]
        c, s = math.cos(a), math.sin(a)
        u = (x - cx) * c + (y - cy) * s
        v = -(x - cx) * s + (y - cy) * c
        body = (np.abs(u) < length / 2) & (np.abs(v) < 0.9)
        glass = body & (np.abs(u - 0.15 * length) < 0.12 * length)
        sub = img[win]
        sub[body] = (r, g, b)
        sub[glass] = (0.12, 0.14, 0.16)
        img[win] = sub
