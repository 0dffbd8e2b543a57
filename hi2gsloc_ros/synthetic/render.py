"""CPU ray caster of the true textured surface (not the Gaussians), with lens distortion, supersampling,
sun illumination (a different time of day than the map's: shading, cast shadows, colour temperature) and
photometric changes.

Rays are marched through the height field: a safe skip while the ray is above the (dilated) per-tile maximum
height, fine steps (at most one grid cell horizontally, 2 m vertically) once it is below, then bisection and one
secant step on the bracketing interval. Everything is vectorised over rays with numpy; only still-active rays
are carried from one step to the next.

Conventions: ``T_cam_world`` is world-to-camera (COLMAP), camera axes are OpenCV optical (x right, y down,
z forward), pixel (u, v) has its centre at (u + 0.5, v + 0.5). The depth map is the camera z of the hit of each
pixel-centre ray, so for a nadir camera at height H over flat ground it is exactly H.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hi2gsloc_ros.geometry.camera import CameraModel, PinholeCamera
from hi2gsloc_ros.synthetic.terrain import HeightField
from hi2gsloc_ros.synthetic.texture import Texture, surface_color

SKY_COLOR = np.array([0.72, 0.80, 0.90], dtype=np.float32)
_CHUNK = 1 << 18  # rays per batch: bounds the working memory to a few hundred MB


class RenderError(ValueError):
    """Bad input to the ray caster (camera, pose, options); the message names it."""


@dataclass(frozen=True)
class Photometric:
    """Photometric changes applied after rendering, in this order: haze (blend towards ``haze_color`` by
    1 - exp(-haze * depth / 100 m)), exposure gain, gamma (out = in ** gamma), vignetting (relative darkening at
    the corners), Gaussian blur (sigma in pixels), Gaussian noise (sigma in [0, 1] intensity units)."""

    gain: float = 1.0
    gamma: float = 1.0
    haze: float = 0.0
    haze_color: tuple[float, float, float] = (0.78, 0.80, 0.84)
    vignette: float = 0.0
    blur_sigma: float = 0.0
    noise_sigma: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.gain <= 0 or self.gamma <= 0:
            raise RenderError(f"photometric gain and gamma must be positive, got gain={self.gain} gamma={self.gamma}")
        for name in ("haze", "vignette", "blur_sigma", "noise_sigma"):
            if getattr(self, name) < 0:
                raise RenderError(f"photometric {name} must be >= 0, got {getattr(self, name)}")

    @property
    def is_identity(self) -> bool:
        values = (self.gain, self.gamma, self.haze, self.vignette, self.blur_sigma, self.noise_sigma)
        return values == (1, 1, 0, 0, 0, 0)

    @classmethod
    def random(cls, rng: np.random.Generator, strength: float = 1.0) -> Photometric:
        """A plausible different-day / different-camera change: +-30 % exposure, gamma 0.8-1.25, light haze,
        vignetting, slight defocus and sensor noise (all scaled by ``strength``)."""
        s = float(strength)
        return cls(
            gain=float(np.exp(rng.uniform(-0.3, 0.3) * s)),
            gamma=float(np.exp(rng.uniform(-0.22, 0.22) * s)),
            haze=float(rng.uniform(0.0, 0.25) * s),
            vignette=float(rng.uniform(0.0, 0.3) * s),
            blur_sigma=float(rng.uniform(0.0, 0.8) * s),
            noise_sigma=float(rng.uniform(0.005, 0.02) * s),
            seed=int(rng.integers(2**31)),
        )

    def apply(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """rgb [H, W, 3] float in [0, 1], depth [H, W] (inf = sky) -> changed rgb [H, W, 3] float32 in [0, 1]."""
        img = np.asarray(rgb, dtype=np.float32).copy()
        if self.haze > 0:
            d = np.where(np.isfinite(depth), depth, 1e4).astype(np.float32)
            a = (1 - np.exp(-self.haze * d / 100.0))[..., None]
            img = img * (1 - a) + np.asarray(self.haze_color, np.float32) * a
        if self.gain != 1:
            img = img * self.gain
        if self.gamma != 1:
            img = np.clip(img, 0, None) ** self.gamma
        if self.vignette > 0:
            h, w = img.shape[:2]
            yy, xx = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
            img = img * (1 - self.vignette * 0.5 * (xx**2 + yy**2))[..., None].astype(np.float32)
        if self.blur_sigma > 0:
            import cv2

            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma, borderType=cv2.BORDER_REFLECT)
        if self.noise_sigma > 0:
            rng = np.random.default_rng(self.seed)
            img = img + rng.normal(0, self.noise_sigma, img.shape).astype(np.float32)
        return np.clip(img, 0, 1).astype(np.float32)


@dataclass(frozen=True)
class Illumination:
    """Sun and sky light on the surface's albedo (the texture, which is what the map's Gaussians carry): the
    light of another time of day. Per pixel-centre hit P with normal n and unit sun direction l, the colour is
    albedo × (ambient · ambient_color + (1 − ambient) · sun_color · max(n·l, 0) · lit(P)) / E_flat, where lit(P)
    is False when the terrain (hills, raised buildings) blocks the sun (a shadow ray marched towards it) and
    E_flat = ambient + (1 − ambient) · sin(elevation) keeps sunlit flat ground at its albedo, so exposure stays
    ``Photometric``'s job. ``sun_azimuth_deg``: direction towards the sun, counter-clockwise from world +x."""

    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 45.0
    ambient: float = 0.35
    sun_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient_color: tuple[float, float, float] = (0.85, 0.93, 1.12)
    shadows: bool = True
    shadow_step_m: float = 0.5

    def __post_init__(self) -> None:
        if not (0.0 < self.sun_elevation_deg <= 90.0):
            raise RenderError(f"sun_elevation_deg must be in (0, 90], got {self.sun_elevation_deg}")
        if not (0.0 <= self.ambient <= 1.0):
            raise RenderError(f"ambient must be in [0, 1], got {self.ambient}")
        if self.shadow_step_m <= 0:
            raise RenderError(f"shadow_step_m must be > 0, got {self.shadow_step_m}")

    @classmethod
    def time_of_day(cls, rng: np.random.Generator) -> Illumination:
        """Low sun from any direction (15-35° elevation: long shadows on the lee slopes) with a warm (evening)
        or cool (morning haze) colour temperature and bluish skylight."""
        warm = bool(rng.integers(2))
        k = float(rng.uniform(0.5, 1.0))
        sun = (1.0 + 0.12 * k, 1.0 - 0.05 * k, 1.0 - 0.35 * k) if warm else (1.0 - 0.12 * k, 1.0, 1.0 + 0.15 * k)
        return cls(sun_azimuth_deg=float(rng.uniform(0.0, 360.0)), sun_elevation_deg=float(rng.uniform(15.0, 35.0)),
                   ambient=float(rng.uniform(0.25, 0.45)), sun_color=sun)

    def sun_direction(self) -> np.ndarray:
        a, e = np.radians(self.sun_azimuth_deg), np.radians(self.sun_elevation_deg)
        return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])

    def factors(self, terrain: HeightField, xyz: np.ndarray) -> np.ndarray:
        """xyz [N, 3] world surface points (nan = no hit) -> RGB light factors [N, 3] (1 where no hit)."""
        out = np.ones((len(xyz), 3), np.float64)
        hit = np.all(np.isfinite(xyz), axis=1)
        if not hit.any():
            return out
        P = xyz[hit]
        n = terrain.normal(P[:, 0], P[:, 1])
        sun = self.sun_direction()
        direct = np.clip(n @ sun, 0.0, None)
        if self.shadows:
            direct = direct * ~self._shadowed(terrain, P + 0.05 * n, sun)
        e_flat = self.ambient + (1 - self.ambient) * float(sun[2])
        light = (self.ambient * np.asarray(self.ambient_color)[None, :]
                 + (1 - self.ambient) * direct[:, None] * np.asarray(self.sun_color)[None, :])
        out[hit] = light / e_flat
        return out

    def _shadowed(self, terrain: HeightField, P: np.ndarray, sun: np.ndarray) -> np.ndarray:
        """[N] True where the terrain rises above the ray P + t·sun (marched in shadow_step_m horizontal steps until
        the ray is above the highest terrain)."""
        horiz = max(float(np.hypot(sun[0], sun[1])), 1e-9)
        dt = self.shadow_step_m / horiz
        shadow = np.zeros(len(P), bool)
        idx = np.arange(len(P))
        t = dt
        while idx.size:
            q = P[idx] + t * sun
            blocked = terrain.height(q[:, 0], q[:, 1]) > q[:, 2]
            shadow[idx[blocked]] = True
            idx = idx[~blocked & (q[:, 2] <= terrain.hmax)]
            t += dt
        return shadow


@dataclass
class RenderResult:
    """rgb [H, W, 3] uint8; depth [H, W] float64 camera z of the pixel-centre ray hit (inf where the ray misses);
    xyz [H, W, 3] float64 world hit points of the pixel-centre rays (nan where missed)."""

    rgb: np.ndarray
    depth: np.ndarray
    xyz: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.depth)


def cast_rays(terrain: HeightField, origin: np.ndarray, dirs: np.ndarray, max_distance: float = 20_000.0) -> np.ndarray:
    """Distances t [N] along unit rays ``origin`` [3] + t * ``dirs`` [N, 3] to the first surface hit (inf: none)."""
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(dirs), np.inf)
    for s in range(0, len(dirs), _CHUNK):
        out[s: s + _CHUNK] = _cast_chunk(terrain, origin, dirs[s: s + _CHUNK], max_distance)
    return out


def _cast_chunk(hf: HeightField, o: np.ndarray, d: np.ndarray, max_distance: float) -> np.ndarray:
    n = len(d)
    dz = d[:, 2]
    dxy = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    down = dz < -1e-12
    # Start where the ray descends through the highest point of the terrain; nothing can be hit before.
    if o[2] > hf.hmax:
        t0 = np.where(down, (o[2] - hf.hmax) / np.where(down, -dz, 1.0), np.inf)
    else:
        t0 = np.zeros(n)
    # A descending ray must hit by the lowest terrain height (the mirrored terrain continues forever).
    t_end = np.where(down, (o[2] - hf.hmin) / np.where(down, -dz, 1.0) + 1e-6, max_distance)
    fine = np.minimum(hf.res / dxy, 2.0 / np.maximum(-dz, 1e-12))
    skip_h = hf.tile_size / dxy

    t = t0.copy()
    t_prev = t0.copy()
    lo = np.full(n, np.nan)
    hi = np.full(n, np.nan)
    idx = np.flatnonzero(np.isfinite(t0))
    first = True
    while idx.size:
        ti = t[idx]
        di = d[idx]
        px = o[0] + ti * di[:, 0]
        py = o[1] + ti * di[:, 1]
        pz = o[2] + ti * di[:, 2]
        f = pz - hf.height(px, py)
        hit = f <= 0
        if hit.any():
            hidx = idx[hit]
            lo[hidx] = t_prev[hidx]
            hi[hidx] = t[hidx]
            if first:  # the ray starts inside the terrain (camera underground): the hit is at its start
                lo[hidx] = hi[hidx]
        gone = ~hit & (ti > t_end[idx])
        keep = ~hit & ~gone
        idx, px, py, pz, ti = idx[keep], px[keep], py[keep], pz[keep], ti[keep]
        if not idx.size:
            break
        m = hf.tile_max_at(px, py)
        above = pz > m + 0.05
        dzi = dz[idx]
        safe = np.minimum(np.where(dzi < -1e-12, (pz - m) / np.maximum(-dzi, 1e-12), np.inf), skip_h[idx])
        step = np.where(above, safe, fine[idx])
        t_prev[idx] = ti
        t[idx] = ti + step
        first = False

    # Refine the brackets [lo, hi] (f(lo) > 0 >= f(hi)) by bisection, then one secant step, which is exact where
    # the surface is planar over the last interval.
    ok = np.flatnonzero(np.isfinite(hi))
    res = np.full(n, np.inf)
    if not ok.size:
        return res
    a, b = lo[ok], hi[ok]
    dk = d[ok]

    def f_at(tt):
        return o[2] + tt * dk[:, 2] - hf.height(o[0] + tt * dk[:, 0], o[1] + tt * dk[:, 1])

    fa, fb = f_at(a), f_at(b)
    for _ in range(10):  # 2 m / 2**10 = 2 mm brackets; the secant step then is exact to well below that
        mid = 0.5 * (a + b)
        fm = f_at(mid)
        pos = fm > 0
        a = np.where(pos, mid, a)
        fa = np.where(pos, fm, fa)
        b = np.where(pos, b, mid)
        fb = np.where(pos, fb, fm)
    denom = fa - fb
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = np.where(denom > 0, a + (b - a) * fa / denom, b)
    res[ok] = np.clip(ts, a, b)
    return res


def _as_camera(camera) -> tuple[PinholeCamera, CameraModel | None]:
    if isinstance(camera, CameraModel):
        return camera.pinhole(), (camera if camera.is_distorted else None)
    if isinstance(camera, PinholeCamera):
        return camera, None
    raise RenderError(f"camera must be a PinholeCamera or CameraModel, got {type(camera).__name__}")


def pixel_rays(camera, T_cam_world: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates uv [N, 2] (of the distorted image for a distorted CameraModel) ->
    (origin [3], unit world directions [N, 3] (nan where undistortion fails), camera-z of each unit dir [N])."""
    pin, dist = _as_camera(camera)
    T = np.asarray(T_cam_world, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RenderError(f"T_cam_world must be a finite 4x4 matrix, got shape {T.shape}")
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if dist is not None:
        uv = dist.undistort_points(uv)  # distorted pixel -> pinhole pixel of the same K
    x = (uv[:, 0] - pin.cx) / pin.fx
    y = (uv[:, 1] - pin.cy) / pin.fy
    inv = 1.0 / np.sqrt(x * x + y * y + 1.0)
    R = T[:3, :3]
    origin = -R.T @ T[:3, 3]
    # World direction = R^T (x, y, 1) / |(x, y, 1)|, written out: numpy's matmul of an [N, 3] by a 3x3 is ~20x
    # slower than these three fused multiply-adds.
    dirs = np.stack([(x * R[0, c] + y * R[1, c] + R[2, c]) * inv for c in range(3)], axis=1)
    return origin, dirs, inv


def render_view(
    terrain: HeightField,
    texture: Texture,
    camera,
    T_cam_world: np.ndarray,
    *,
    supersample: int = 2,
    photometric: Photometric | None = None,
    detail: bool = True,
    illumination: Illumination | None = None,
) -> RenderResult:
    """Render the textured surface for ``camera`` (PinholeCamera, or CameraModel: its distortion is applied by
    casting each distorted pixel's undistorted ray) at pose ``T_cam_world`` [4, 4].

    ``supersample`` s: s x s rays per pixel on a regular sub-grid, box-averaged (anti-aliasing, and it makes
    queries differ from plain point-sampled renders). Depth and xyz come from the pixel-centre rays.
    ``illumination``: sun and sky light of another time of day (None: the albedo, as the map sees it), applied
    before ``photometric``.
    """
    if int(supersample) != supersample or supersample < 1:
        raise RenderError(f"supersample must be a positive integer, got {supersample}")
    s = int(supersample)
    pin, _ = _as_camera(camera)
    w, h = pin.width, pin.height
    vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    centres = np.stack([uu.ravel() + 0.5, vv.ravel() + 0.5], axis=1)
    origin, dirs_c, zc = pixel_rays(camera, T_cam_world, centres)
    ok = np.all(np.isfinite(dirs_c), axis=1)
    t_c = np.full(len(dirs_c), np.inf)
    t_c[ok] = cast_rays(terrain, origin, dirs_c[ok])
    depth = (t_c * zc).reshape(h, w)
    depth[~np.isfinite(depth)] = np.inf
    xyz = origin + np.where(np.isfinite(t_c), t_c, np.nan)[:, None] * dirs_c

    # Sub-pixel rays: intersected with the tangent plane of the pixel-centre hit where the surface is planar
    # across the pixel (exact on planes, sub-millimetre on the hills), and cast in full where it is not
    # (building edges, horizon, misses), so supersampling costs texture look-ups rather than ray marches.
    hit_c = np.isfinite(t_c)
    P = np.where(hit_c[:, None], xyz, 0.0)
    N = terrain.normal(P[:, 0], P[:, 1])
    planar = hit_c & _planar_neighbourhood(xyz.reshape(h, w, 3), N.reshape(h, w, 3), tol=0.02).ravel()
    offsets = (np.arange(s) + 0.5) / s
    acc = np.zeros((h * w, 3), np.float64)
    plane_d = np.einsum("ij,ij->i", P - origin, N)
    for oy in offsets:
        for ox in offsets:
            if s % 2 == 1 and ox == 0.5 and oy == 0.5:
                t, dirs = t_c, dirs_c  # the centre sub-sample is the depth ray: reuse it
            else:
                _, dirs, _ = pixel_rays(camera, T_cam_world, centres + np.array([ox - 0.5, oy - 0.5]))
                dn = np.einsum("ij,ij->i", dirs, N)
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.where(planar & (dn < -1e-6), plane_d / dn, np.nan)
                full = ~(np.isfinite(t) & (t > 0)) & np.all(np.isfinite(dirs), axis=1)
                t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
                if full.any():
                    t[full] = cast_rays(terrain, origin, dirs[full])
            acc += _shade(terrain, texture, origin, dirs, t, detail)
    rgb = (acc / (s * s)).reshape(h, w, 3).astype(np.float32)
    if illumination is not None:  # light at the pixel-centre hit (shadow edges are pixel-sharp, not supersampled)
        rgb = rgb * illumination.factors(terrain, xyz).reshape(h, w, 3).astype(np.float32)
    if photometric is not None and not photometric.is_identity:
        rgb = photometric.apply(rgb, depth)
    img = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return RenderResult(img, depth, xyz.reshape(h, w, 3))


def _planar_neighbourhood(xyz: np.ndarray, normals: np.ndarray, tol: float) -> np.ndarray:
    """[H, W] True where the 4 neighbouring pixel-centre hits lie within ``tol`` metres of this pixel's tangent
    plane (xyz [H, W, 3] with nan for misses, normals [H, W, 3])."""
    pad = np.pad(xyz, ((1, 1), (1, 1), (0, 0)), mode="edge")
    h, w = xyz.shape[:2]
    worst = np.zeros((h, w))
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy: dy + h, dx: dx + w]
        dist = np.abs(np.einsum("hwc,hwc->hw", nb - xyz, normals))
        worst = np.maximum(worst, np.where(np.isfinite(dist), dist, np.inf))
    return worst <= tol


def _shade(terrain: HeightField, texture: Texture, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray,
           detail: bool) -> np.ndarray:
    """Colours [N, 3] of ray hits (surface colour: texture, facades on walls) and misses (sky, a little brighter
    towards the horizon)."""
    out = np.empty((len(t), 3), np.float64)
    hit = np.isfinite(t)
    if hit.any():
        p = origin + t[hit, None] * dirs[hit]
        out[hit] = surface_color(texture, p, terrain.normal(p[:, 0], p[:, 1]), detail=detail)
    miss = ~hit
    if miss.any():
        dz = np.nan_to_num(dirs[miss, 2], nan=0.0)
        out[miss] = SKY_COLOR * (1.0 + 0.15 * (1 - np.clip(dz, 0, 1)))[:, None]
    return out


def with_photometric(result: RenderResult, photometric: Photometric) -> RenderResult:
    """Apply photometric changes to an already rendered (uint8) image; geometry (depth, xyz) is unchanged."""
    rgb = photometric.apply(result.rgb.astype(np.float32) / 255.0, result.depth)
    return replace(result, rgb=np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8))
