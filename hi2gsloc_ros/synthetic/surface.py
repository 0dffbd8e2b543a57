"""Flat Gaussians sampled on the true surface: the synthetic scene's 3DGS (what a perfectly trained map would be).

Each Gaussian sits on the height field at a regular grid point, is a disc oriented to the surface normal (local
axes: two tangents, then the normal), has a tangential standard deviation of ``scale_factor`` times the sampling
spacing (0.6: neighbours overlap so alpha reaches ~1 everywhere) stretched by the slope so slopes stay covered,
a tiny scale along the normal, the texture's colour averaged over its cell (SH degree 0) and a high opacity.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from hi2gsloc_ros.map.gaussians import GaussianCloud, rgb_to_sh_dc
from hi2gsloc_ros.synthetic.layout import Building
from hi2gsloc_ros.synthetic.terrain import HeightField
from hi2gsloc_ros.synthetic.texture import Texture, facade_color, surface_color


def rotmats_to_quats(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] -> unit quaternions [N, 4] (w, x, y, z), w >= 0 (vectorised Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    n = R.shape[0]
    q = np.empty((n, 4))
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cases = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1).argmax(axis=1)
    for c in range(4):
        m = cases == c
        if not m.any():
            continue
        r = R[m]
        if c == 0:
            s = np.sqrt(tr[m] + 1.0) * 2
            q[m] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                             (r[:, 1, 0] - r[:, 0, 1]) / s], axis=1)
        elif c == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[m] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                             (r[:, 0, 2] + r[:, 2, 0]) / s], axis=1)
        elif c == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[m] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                             (r[:, 1, 2] + r[:, 2, 1]) / s], axis=1)
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[m] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                             (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def surface_grid(extent, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centred sample grid over extent (x0, y0, x1, y1) -> (x [N], y [N]), row-major from the south-west."""
    if spacing <= 0:
        raise ValueError(f"Gaussian spacing must be positive, got {spacing}")
    x0, y0, x1, y1 = extent
    nx = max(1, int(math.floor((x1 - x0) / spacing)))
    ny = max(1, int(math.floor((y1 - y0) / spacing)))
    # Centre the grid in the extent, so the uncovered border strip is the same on every side.
    ox = x0 + 0.5 * ((x1 - x0) - nx * spacing) + 0.5 * spacing
    oy = y0 + 0.5 * ((y1 - y0) - ny * spacing) + 0.5 * spacing
    X, Y = np.meshgrid(ox + np.arange(nx) * spacing, oy + np.arange(ny) * spacing)
    return X.ravel(), Y.ravel()


def cell_colors(texture: Texture, x: np.ndarray, y: np.ndarray, spacing: float, samples: int,
                normals: np.ndarray | None = None, z: np.ndarray | None = None) -> np.ndarray:
    """Texture colour [N, 3] averaged over a samples x samples sub-grid of each spacing-sized cell (box filter,
    the colour a disc of that size should carry); samples = 1 is the point value at (x, y)."""
    if samples < 1:
        raise ValueError(f"colour samples per axis must be >= 1, got {samples}")
    acc = np.zeros((len(x), 3), np.float64)
    offs = ((np.arange(samples) + 0.5) / samples - 0.5) * spacing
    for oy in offs:
        for ox in offs:
            acc += texture.sample(x + ox, y + oy)
    rgb = (acc / samples**2).astype(np.float32)
    if normals is not None and z is not None:  # samples that landed on a wall ramp take the facade colour
        pts = np.stack([x, y, z], axis=1)
        wall = normals[:, 2] < 0.5
        if wall.any():
            rgb[wall] = surface_color(texture, pts[wall], normals[wall])
    return rgb


def sample_surface_gaussians(
    terrain: HeightField,
    texture: Texture,
    extent,
    spacing: float,
    *,
    opacity: float = 0.95,
    scale_factor: float = 0.6,
    normal_scale_ratio: float = 0.01,
    color_samples: int = 2,
    buildings: list[Building] | None = None,
    depth_jitter: float = 0.0,
    seed: int = 0,
) -> GaussianCloud:
    """Flat Gaussians on the surface over ``extent`` every ``spacing`` metres (about area / spacing^2 of them),
    plus wall Gaussians for ``buildings`` (the raised ones; see wall_gaussians), appended after the ground.

    depth_jitter: each ground Gaussian is moved along its normal by a uniform random amount in ±depth_jitter ×
    spacing (seeded). Why: neighbouring discs overlap and are nearly opaque, so alpha compositing shows the one
    nearest the camera; on a slope that is always the uphill one, which shifts the rendered texture towards the
    slope by a good part of a disc (0.64 px median at 80 m over the procedural scene, measured against the
    ray-cast images) — a map bias that every pose estimate inherits. Random depths make the front disc random:
    at 0.75 × spacing the shift drops to 0.15 px; the parallax the jitter adds is random, not a bias. The front
    disc of a jittered stack is the highest one, though, so the rendered surface would lie above the true one
    (0.35 × spacing at 0.75, nadir): every disc is lowered by that amount (``jitter_front_offset``) and the
    rendered surface lies on the true one."""
    if not 0 < opacity < 1:
        raise ValueError(f"opacity must be in (0, 1), got {opacity}")
    if depth_jitter < 0:
        raise ValueError(f"depth_jitter must be >= 0, got {depth_jitter}")
    x, y = surface_grid(extent, spacing)
    z = terrain.height(x, y)
    hx, hy = terrain.gradient(x, y)
    n = np.stack([-hx, -hy, np.ones_like(hx)], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    offset = np.zeros((len(x), 3))
    if depth_jitter > 0:
        u = np.random.default_rng(seed).uniform(-depth_jitter, depth_jitter, (len(x), 1))
        front = jitter_front_offset(depth_jitter, scale_factor, opacity, normal_scale_ratio)
        offset = n * ((u - front) * spacing)
    # Tangent 1: +x projected into the tangent plane (never degenerate: the normal is never horizontal on a
    # height field); tangent 2 completes a right-handed frame with the normal as the local z axis.
    ex = np.array([1.0, 0.0, 0.0])
    t1 = ex - (n @ ex)[:, None] * n
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    R = np.stack([t1, t2, n], axis=2)  # columns = local axes in world
    quats = rotmats_to_quats(R)
    stretch1 = np.minimum(np.sqrt(1 + hx**2), 4.0)
    stretch2 = np.minimum(np.sqrt(1 + hy**2), 4.0)
    scales = np.stack([scale_factor * spacing * stretch1, scale_factor * spacing * stretch2,
                       np.full_like(hx, normal_scale_ratio * spacing)], axis=1)
    rgb = cell_colors(texture, x, y, spacing, color_samples, normals=n, z=z)
    ground = GaussianCloud(
        means=np.stack([x, y, z], axis=1) + offset,
        quats=quats,
        log_scales=np.log(scales),
        opacity_logits=np.full(len(x), math.log(opacity / (1 - opacity))),
        sh=rgb_to_sh_dc(rgb)[:, None, :],
    )
    if not buildings:
        return ground
    walls = wall_gaussians(terrain, texture, buildings, spacing, opacity=opacity, scale_factor=scale_factor,
                           normal_scale_ratio=normal_scale_ratio)
    x0, y0, x1, y1 = extent
    wm = walls.means
    inside = (wm[:, 0] >= x0) & (wm[:, 0] <= x1) & (wm[:, 1] >= y0) & (wm[:, 1] <= y1)
    return GaussianCloud.concat([ground, walls.subset(np.flatnonzero(inside))])


@functools.lru_cache(maxsize=16)
def jitter_front_offset(depth_jitter: float, scale_factor: float = 0.6, opacity: float = 0.95,
                        normal_scale_ratio: float = 0.01) -> float:
    """Where the rendered surface of discs jittered by U(-depth_jitter, depth_jitter) × spacing along their normal
    lies, in spacings above the plane of their unjittered centres (> 0: nearer the camera). Measured, not derived
    (alpha compositing of the overlapping discs decides it): the median rendered depth of a 48 × 48 patch of such
    discs on a plane, seen from straight above with this package's rasterizer. 0 without jitter."""
    if depth_jitter <= 0:
        return 0.0
    import torch

    from hi2gsloc_ros.geometry.camera import PinholeCamera
    from hi2gsloc_ros.render.rasterizer import render

    n, height_m, f = 48, 100.0, 140.0  # unit spacing; 1.4 px per spacing, about a synthetic map's 1.4 GSD
    g = np.arange(n) - n / 2 + 0.5
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    z = np.random.default_rng(0).uniform(-depth_jitter, depth_jitter, x.size)
    k = x.size
    out = render(torch.tensor(np.stack([x, y, z], axis=1), dtype=torch.float64),
                 torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(k, 4),
                 torch.tensor([[scale_factor, scale_factor, normal_scale_ratio]], dtype=torch.float64).expand(k, 3),
                 torch.full((k,), float(opacity), dtype=torch.float64),
                 camera=PinholeCamera(f, f, 32.0, 32.0, 64, 64),
                 viewmat=torch.tensor([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, height_m], [0, 0, 0, 1.0]],
                                      dtype=torch.float64), backend="cpu")
    solid = out.alpha > 0.85
    return float(height_m - torch.median(out.depth[solid]))


def wall_gaussians(terrain: HeightField, texture: Texture, buildings: list[Building], spacing: float, *,
                   opacity: float = 0.95, scale_factor: float = 0.6, normal_scale_ratio: float = 0.01) -> GaussianCloud:
    """Vertical flat Gaussians on the four walls of each raised building, every ``spacing`` metres along and up,
    facing outwards, coloured like the ray caster colours walls (facade_color). The height field samples the
    walls only as one-cell ramps, so without these an oblique view of the map would see no walls."""
    means, normals = [], []
    sz = []
    for b in buildings:
        c, s_ = math.cos(b.angle), math.sin(b.angle)
        axes = np.array([[c, s_], [-s_, c]])  # rows: long axis, short axis (world xy)
        roof = float(terrain.height(b.center[:1], b.center[1:])[0])
        for k in range(4):
            a, sign = divmod(k, 2)
            n2 = axes[a] * (1 if sign == 0 else -1)  # outward normal of this wall
            t2 = axes[1 - a]
            half_len, half_dep = b.half_size[1 - a], b.half_size[a]
            m = max(1, int(math.floor(2 * half_len / spacing)))
            along = (np.arange(m) + 0.5 - m / 2) * (2 * half_len / m)
            base = b.center + n2 * half_dep + along[:, None] * t2  # [m, 2] points on the wall's foot line
            out = base + n2 * (2 * terrain.res)  # just outside the (at most ~1.5 cells wide) wall ramp: ground
            g = terrain.height(out[:, 0], out[:, 1])
            for p, g0 in zip(base, g):
                h = roof - g0
                if h <= spacing * 0.25:
                    continue
                nz = max(1, int(math.floor(h / spacing)))
                zs = g0 + (np.arange(nz) + 0.5) * (h / nz)
                means.append(np.column_stack([np.full(nz, p[0]), np.full(nz, p[1]), zs]))
                normals.append(np.tile([n2[0], n2[1], 0.0], (nz, 1)))
                sz.append(np.full(nz, h / nz))
    if not means:
        return GaussianCloud.empty()
    P = np.concatenate(means)
    N = np.concatenate(normals)
    dz = np.concatenate(sz)
    up = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    t1 = np.cross(up, N)  # horizontal, along the wall; (t1, up, N) is right-handed
    quats = rotmats_to_quats(np.stack([t1, up, N], axis=2))
    scales = np.stack([np.full(len(P), scale_factor * spacing), scale_factor * dz,
                       np.full(len(P), normal_scale_ratio * spacing)], axis=1)
    rgb = facade_color(texture, P[:, 0], P[:, 1], P[:, 2], N[:, 0], N[:, 1])
    return GaussianCloud(means=P, quats=quats, log_scales=np.log(scales),
                         opacity_logits=np.full(len(P), math.log(opacity / (1 - opacity))),
                         sh=rgb_to_sh_dc(rgb)[:, None, :])


def default_spacing(size_x: float, size_y: float, target_count: int = 150_000) -> float:
    """Spacing (m) that puts about ``target_count`` Gaussians on the area."""
    return math.sqrt(size_x * size_y / target_count)
