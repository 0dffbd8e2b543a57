"""Tests of render.rasterizer: analytic footprints, blending order, gsplat semantics (against an independent
sequential reference written here), validation, blend weights, visibility and gradients."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at, quat_to_rotmat
from hi2gsloc_ros.render.rasterizer import (
    BlendWeights,
    RasterizerError,
    gsplat_available,
    render,
    render_cloud,
    resolve_backend,
    sh_to_rgb,
)
from hi2gsloc_ros.render.types import SH_C0

F64 = torch.float64
EYE4 = torch.eye(4, dtype=F64)


def one_gaussian(pos, scale, opacity, dtype=F64):
    means = torch.tensor([pos], dtype=dtype)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=dtype)
    scales = torch.full((1, 3), float(scale), dtype=dtype)
    opac = torch.tensor([opacity], dtype=dtype)
    return means, quats, scales, opac


def random_scene(n, seed, dtype=F64, spread=2.0, depth=(3.0, 8.0), scale=(0.05, 0.4), opacity=(0.05, 0.95)):
    g = torch.Generator().manual_seed(seed)
    z = depth[0] + (depth[1] - depth[0]) * torch.rand(n, generator=g, dtype=F64)
    xy = (torch.rand(n, 2, generator=g, dtype=F64) - 0.5) * 2 * spread * z[:, None] / 4
    means = torch.cat([xy, z[:, None]], 1)
    quats = torch.randn(n, 4, generator=g, dtype=F64)
    scales = scale[0] + (scale[1] - scale[0]) * torch.rand(n, 3, generator=g, dtype=F64)
    opac = opacity[0] + (opacity[1] - opacity[0]) * torch.rand(n, generator=g, dtype=F64)
    colors = torch.rand(n, 3, generator=g, dtype=F64)
    feats = torch.randn(n, 5, generator=g, dtype=F64)
    return [x.to(dtype) for x in (means, quats, scales, opac, colors, feats)]


def reference_render(means, quats, scales, opac, values, camera, viewmat, eps2d=0.3, antialiased=False,
                     near=0.01, far=1e10, depth_mode="centre"):
    """Sequential gsplat 1.5 semantics in numpy float64, independent of the implementation under test:
    every Gaussian is evaluated at every pixel, front to back, with the exclusive early stop. depth_mode
    "surface": each Gaussian's depth at a pixel is its density maximum along the ray, linearised at its mean
    (from Σ⁻¹ by inversion; see render.rasterizer.surface_depth_channels), the slope clamped at 3 × its depth.
    Returns (values [H, W, D], alpha [H, W], depth [H, W], total weight per Gaussian [N])."""
    means, quats, scales, opac, values = (np.asarray(x, dtype=np.float64) for x in (means, quats, scales, opac,
                                                                                    values))
    V = np.asarray(viewmat, dtype=np.float64)
    H, W = camera.height, camera.width
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    px, py = u.ravel(), v.ravel()
    items = []
    for i in range(len(means)):
        mc = V[:3, :3] @ means[i] + V[:3, 3]
        if mc[2] < near or mc[2] > far:
            continue
        R = quat_to_rotmat(quats[i])
        cov_c = V[:3, :3] @ (R @ np.diag(scales[i] ** 2) @ R.T) @ V[:3, :3].T
        x, y, z = mc
        tanx, tany = 0.5 * W / fx, 0.5 * H / fy
        tx = z * min((W - cx) / fx + 0.3 * tanx, max(-(cx / fx + 0.3 * tanx), x / z))
        ty = z * min((H - cy) / fy + 0.3 * tany, max(-(cy / fy + 0.3 * tany), y / z))
        J = np.array([[fx / z, 0, -fx * tx / z**2], [0, fy / z, -fy * ty / z**2]])
        cov2 = J @ cov_c @ J.T
        det0 = np.linalg.det(cov2)
        cov2 = cov2 + eps2d * np.eye(2)
        o = opac[i] * (math.sqrt(max(det0 / np.linalg.det(cov2), 0.0)) if antialiased else 1.0)
        if o < 1 / 255:
            continue
        conic = np.linalg.inv(cov2)
        zpix = np.full(H * W, z)
        if depth_mode == "surface":
            A = np.linalg.inv(cov_c)
            grad = np.clip(-z * z * (A @ mc)[:2] / (mc @ A @ mc), -3 * z, 3 * z)  # dz / d(normalised x, y)
            zpix = z + grad[0] * ((px - cx) / fx - x / z) + grad[1] * ((py - cy) / fy - y / z)
        items.append((z, i, fx * x / z + cx, fy * y / z + cy, conic, o, zpix))
    items.sort(key=lambda it: it[0])
    T = np.ones(H * W)
    done = np.zeros(H * W, bool)
    acc = np.zeros((H * W, values.shape[1]))
    dep = np.zeros(H * W)
    wsum = np.zeros(len(means))
    for _z, i, mx, my, conic, o, zpix in items:
        dx, dy = mx - px, my - py
        sigma = 0.5 * (conic[0, 0] * dx * dx + conic[1, 1] * dy * dy) + conic[0, 1] * dx * dy
        alpha = np.minimum(0.999, o * np.exp(-sigma))
        take = ~done & (sigma >= 0) & (alpha >= 1 / 255)
        next_T = T * (1 - alpha)
        stop = take & (next_T <= 1e-4)
        done |= stop
        blend = take & ~stop
        w = np.where(blend, alpha * T, 0.0)
        acc += w[:, None] * values[i]
        dep += w * zpix
        wsum[i] += w.sum()
        T = np.where(blend, next_T, T)
    alpha_img = 1 - T
    depth_img = np.where(alpha_img > 0, dep / np.maximum(alpha_img, 1e-10), 0.0)
    return acc.reshape(H, W, -1), alpha_img.reshape(H, W), depth_img.reshape(H, W), wsum


CAM = PinholeCamera(40.0, 42.0, 13.3, 10.8, 28, 22)


# ---------------------------------------------------------------------------------------------------- footprint
def test_single_isotropic_gaussian_matches_hand_computed_footprint():
    cam = PinholeCamera(100.0, 90.0, 15.3, 12.7, 32, 24)
    z, s, o = 5.0, 0.1, 0.8
    out = render(*one_gaussian((0.0, 0.0, z), s, o), camera=cam, viewmat=EYE4, backend="cpu")
    # At the optical axis the Jacobian is diag(fx/z, fy/z): cov2d = diag((fx s/z)², (fy s/z)²) + eps2d·I.
    var_x = (cam.fx * s / z) ** 2 + 0.3
    var_y = (cam.fy * s / z) ** 2 + 0.3
    for u, v in [(15, 12), (16, 13), (12, 12), (15, 8), (19, 16), (10, 17), (22, 12), (0, 0)]:
        dx, dy = u + 0.5 - cam.cx, v + 0.5 - cam.cy
        alpha = min(0.999, o * math.exp(-0.5 * (dx * dx / var_x + dy * dy / var_y)))
        expected = alpha if alpha >= 1 / 255 else 0.0
        assert float(out.alpha[v, u]) == pytest.approx(expected, abs=1e-12), (u, v)
        assert float(out.depth[v, u]) == (pytest.approx(z, abs=1e-12) if expected > 0 else 0.0)
    # The footprint is exactly the α >= 1/255 region: count its pixels by hand.
    uu, vv = np.meshgrid(np.arange(32) + 0.5 - cam.cx, np.arange(24) + 0.5 - cam.cy)
    a_ref = np.minimum(0.999, o * np.exp(-0.5 * (uu**2 / var_x + vv**2 / var_y)))
    np.testing.assert_allclose(out.alpha.numpy(), np.where(a_ref >= 1 / 255, a_ref, 0.0), rtol=0, atol=1e-12)
    assert int((out.alpha > 0).sum()) == int((a_ref >= 1 / 255).sum())


def test_principal_point_shift_moves_the_footprint_exactly():
    g = one_gaussian((0.05, -0.03, 4.0), 0.12, 0.7)
    cam_a = PinholeCamera(60.0, 60.0, 14.2, 11.6, 32, 26)
    cam_b = PinholeCamera(60.0, 60.0, 14.2 + 3, 11.6 + 2, 32, 26)
    a = render(*g, camera=cam_a, viewmat=EYE4, backend="cpu").alpha
    b = render(*g, camera=cam_b, viewmat=EYE4, backend="cpu").alpha
    assert float(a.max()) > 0.5
    torch.testing.assert_close(b[2:, 3:], a[:-2, :-3], rtol=0, atol=1e-12)
    assert float(b[:2].abs().max()) == 0.0 and float(b[:, :3].abs().max()) == 0.0


def test_antialiased_mode_scales_opacity_by_the_blur_compensation():
    cam = PinholeCamera(50.0, 50.0, 10.5, 10.5, 21, 21)
    z, s, o = 5.0, 0.04, 0.9  # a small Gaussian: 0.4 px std, where the compensation is strong
    g = one_gaussian((0.0, 0.0, z), s, o)
    classic = render(*g, camera=cam, viewmat=EYE4, backend="cpu")
    anti = render(*g, camera=cam, viewmat=EYE4, rasterize_mode="antialiased", backend="cpu")
    var = (cam.fx * s / z) ** 2
    comp = math.sqrt(var * var / ((var + 0.3) * (var + 0.3)))
    assert float(classic.alpha[10, 10]) == pytest.approx(o, abs=1e-12)
    assert float(anti.alpha[10, 10]) == pytest.approx(o * comp, abs=1e-12)
    dx = 1.0
    assert float(anti.alpha[10, 11]) == pytest.approx(o * comp * math.exp(-0.5 * dx * dx / (var + 0.3)), abs=1e-12)


# ------------------------------------------------------------------------------------------- order and depth
@pytest.mark.parametrize("swap", [False, True])
def test_near_gaussian_occludes_far_one_and_depth_is_the_weighted_mean(swap):
    cam = PinholeCamera(50.0, 50.0, 10.5, 10.5, 21, 21)
    means = torch.tensor([[0.0, 0.0, 4.0], [0.0, 0.0, 6.0]], dtype=F64)
    scales = torch.tensor([[0.3] * 3, [0.45] * 3], dtype=F64)
    opac = torch.tensor([0.6, 0.9], dtype=F64)
    colors = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=F64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=F64)
    order = [1, 0] if swap else [0, 1]
    out = render(means[order], quats[order], scales[order], opac[order], camera=cam, viewmat=EYE4,
                 colors=colors[order], backend="cpu")
    a1, a2 = 0.6, 0.9  # both centred on pixel (10, 10): σ = 0 there
    w1, w2 = a1, a2 * (1 - a1)
    torch.testing.assert_close(out.rgb[10, 10], torch.tensor([w1, w2, 0.0], dtype=F64), rtol=0, atol=1e-12)
    assert float(out.alpha[10, 10]) == pytest.approx(w1 + w2, abs=1e-12)
    assert float(out.depth[10, 10]) == pytest.approx((4.0 * w1 + 6.0 * w2) / (w1 + w2), abs=1e-12)


def test_background_is_added_with_the_final_transmittance():
    means, quats, scales, opac, colors, _ = random_scene(12, seed=3)
    bg = torch.tensor([0.2, 0.5, 1.0], dtype=F64)
    plain = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, backend="cpu")
    with_bg = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, background=bg,
                     backend="cpu")
    torch.testing.assert_close(with_bg.rgb, plain.rgb + (1 - plain.alpha)[..., None] * bg, rtol=0, atol=1e-12)


def test_early_stop_is_exclusive_and_final():
    """Opaque stack on one pixel: T goes 1 → 0.05 → 0.0025 → 1.25e-4; the 4th would bring T to 6.25e-6 <=
    1e-4, so neither it nor anything behind it (even the faint 5th, which alone would keep T > 1e-4) blends."""
    cam = PinholeCamera(50.0, 50.0, 8.5, 8.5, 17, 17)
    n = 5
    means = torch.tensor([[0.0, 0.0, 3.0 + i] for i in range(n)], dtype=F64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * n, dtype=F64)
    scales = torch.full((n, 3), 0.2, dtype=F64) * means[:, 2:3] / 3.0  # same on-screen size for all
    opac = torch.tensor([0.95, 0.95, 0.95, 0.95, 0.01], dtype=F64)
    feats = torch.eye(n, dtype=F64)  # feature k = indicator of Gaussian k: the render shows each weight
    out = render(means, quats, scales, opac, camera=cam, viewmat=EYE4, features=feats, blend_weights=True,
                 visibility=True, backend="cpu")
    w = out.features[8, 8]
    torch.testing.assert_close(w, torch.tensor([0.95, 0.95 * 0.05, 0.95 * 0.0025, 0.0, 0.0], dtype=F64),
                               rtol=0, atol=1e-12)
    assert float(out.alpha[8, 8]) == pytest.approx(1 - 0.05**3, abs=1e-12)
    centre = out.weights.pixel == 8 * 17 + 8
    assert sorted(out.weights.gaussian[centre].tolist()) == [0, 1, 2]
    ref = reference_render(means, quats, scales, opac, feats, cam, EYE4)
    torch.testing.assert_close(out.features, torch.from_numpy(ref[0]), rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------- against the reference
@pytest.mark.parametrize("mode, depth_mode", [("classic", "surface"), ("antialiased", "surface"),
                                              ("classic", "centre")])
def test_random_scene_matches_sequential_reference(mode, depth_mode):
    means, quats, scales, opac, colors, feats = random_scene(40, seed=7)
    # A few Gaussians far outside the frustum but big enough to reach into the image exercise the clamped
    # Jacobian; one behind the camera and one beyond the far plane must vanish.
    extra = torch.tensor([[6.0, 0.5, 3.0], [-5.0, -4.0, 2.5], [0.0, 0.0, -2.0], [0.1, 0.0, 60.0]], dtype=F64)
    means = torch.cat([means, extra])
    quats = torch.cat([quats, torch.tensor([[1.0, 0.2, 0.0, 0.1]] * 4, dtype=F64)])
    scales = torch.cat([scales, torch.tensor([[2.5, 1.0, 1.5]] * 4, dtype=F64)])
    opac = torch.cat([opac, torch.tensor([0.7, 0.8, 0.9, 0.9], dtype=F64)])
    colors = torch.cat([colors, torch.rand(4, 3, dtype=F64)])
    feats = torch.cat([feats, torch.randn(4, 5, dtype=F64)])
    viewmat = torch.from_numpy(look_at([0.3, -0.2, -0.5], [0.0, 0.1, 5.0], up=[0.0, -1.0, 0.0]))
    vals = torch.cat([colors, feats], 1)
    out = render(means, quats, scales, opac, camera=CAM, viewmat=viewmat, colors=colors, features=feats,
                 visibility=True, blend_weights=True, rasterize_mode=mode, far_plane=50.0, backend="cpu",
                 depth_mode=depth_mode)
    ref_vals, ref_alpha, ref_depth, ref_w = reference_render(means, quats, scales, opac, vals, CAM, viewmat,
                                                             antialiased=mode == "antialiased", far=50.0,
                                                             depth_mode=depth_mode)
    assert 0.3 < float(out.alpha.mean()) < 0.999
    torch.testing.assert_close(out.rgb, torch.from_numpy(ref_vals[..., :3]), rtol=0, atol=1e-10)
    torch.testing.assert_close(out.features, torch.from_numpy(ref_vals[..., 3:]), rtol=0, atol=1e-10)
    torch.testing.assert_close(out.alpha, torch.from_numpy(ref_alpha), rtol=0, atol=1e-10)
    torch.testing.assert_close(out.depth, torch.from_numpy(ref_depth), rtol=0, atol=1e-9)
    assert out.visible.tolist() == (ref_w > 0).tolist()
    assert not out.visible[-2] and not out.visible[-1]  # behind the camera, beyond the far plane
    assert out.visible[40] or out.visible[41]  # at least one off-frustum giant reaches in


def test_float32_agrees_with_float64():
    s64 = random_scene(30, seed=11)
    s32 = [x.float() for x in s64]
    a = render(*s64[:4], camera=CAM, viewmat=EYE4, colors=s64[4], backend="cpu")
    b = render(*s32[:4], camera=CAM, viewmat=EYE4, colors=s32[4], backend="cpu")
    assert b.rgb.dtype == torch.float32
    torch.testing.assert_close(b.rgb.double(), a.rgb, rtol=0, atol=2e-5)
    torch.testing.assert_close(b.depth.double(), a.depth, rtol=0, atol=1e-4)


def _disc_plane(tilt_rad, jitter=0.0, n=72, seed=0):
    """n x n flat discs one unit apart on the plane z = 0 (σ 0.6, opacity 0.95: a synthetic map's ground),
    centres moved along the normal by U(-jitter, jitter), seen from 100 units at tilt_rad off the normal.
    -> (cloud tensors, camera, viewmat, true depth of the plane per pixel [H, W])."""
    g = np.arange(n) - n / 2 + 0.5
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    z = np.random.default_rng(seed).uniform(-jitter, jitter, x.size) if jitter else np.zeros(x.size)
    k = x.size
    cloud = (torch.tensor(np.stack([x, y, z], axis=1), dtype=F64), torch.tensor([[1.0, 0, 0, 0]] * k, dtype=F64),
             torch.tensor([[0.6, 0.6, 0.01]] * k, dtype=F64), torch.full((k,), 0.95, dtype=F64))
    cam = PinholeCamera(140.0, 140.0, 27.0, 21.0, 56, 44)
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    R = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]]) @ np.diag([1.0, -1.0, -1.0])
    axis = R.T @ np.array([0.0, 0.0, 1.0])
    centre = -axis * (100.0 / -axis[2])
    V = np.eye(4)
    V[:3, :3], V[:3, 3] = R, -R @ centre
    u, v = np.meshgrid(np.arange(56) + 0.5, np.arange(44) + 0.5)
    rays = np.stack([(u - 27.0) / 140.0, (v - 21.0) / 140.0, np.ones_like(u)], axis=-1) @ R  # world, camera z = 1
    return cloud, cam, torch.from_numpy(V), -centre[2] / rays[..., 2]


@pytest.mark.parametrize("backend", ["cpu", "numba"])
def test_surface_depth_puts_a_surface_seen_at_an_angle_on_its_plane(backend):
    """Why the surface depth is the default: blending the depths of the disc centres puts a plane seen 46° off
    its normal 0.76 disc spacings nearer the camera than it is; the surface depth puts it on the plane."""
    cloud, cam, V, truth = _disc_plane(0.8)
    err = {}
    for mode in ("centre", "surface"):
        out = render(*cloud, camera=cam, viewmat=V, depth_mode=mode, backend=backend)
        solid = out.alpha.numpy() > 0.85
        assert solid.mean() > 0.95
        err[mode] = out.depth.numpy()[solid] - truth[solid]
    assert np.median(err["centre"]) < -0.6
    assert abs(np.median(err["surface"])) < 0.01 and np.percentile(np.abs(err["surface"]), 90) < 0.02
    # features and colours are unchanged by the three extra channels the surface depth is rendered with
    feats = torch.randn(len(cloud[0]), 5, dtype=F64)
    a = render(*cloud, camera=cam, viewmat=V, features=feats, depth_mode="centre", backend=backend)
    b = render(*cloud, camera=cam, viewmat=V, features=feats, backend=backend)
    torch.testing.assert_close(b.features, a.features, rtol=0, atol=1e-12)
    torch.testing.assert_close(b.alpha, a.alpha, rtol=0, atol=0)


def test_bad_depth_mode_raises():
    with pytest.raises(RasterizerError, match="depth_mode must be one of"):
        render(*one_gaussian((0.0, 0.0, 4.0), 0.1, 0.5), camera=CAM, viewmat=EYE4, depth_mode="median")


# ------------------------------------------------------------------------------ weights and visibility
def test_blend_weights_reproduce_the_render_and_define_visibility():
    means, quats, scales, opac, colors, feats = random_scene(50, seed=5)
    out = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, features=feats,
                 visibility=True, blend_weights=True, backend="cpu")
    bw = out.weights
    assert isinstance(bw, BlendWeights) and (bw.height, bw.width) == (CAM.height, CAM.width)
    assert bw.pixel.dtype == torch.int64 and bw.gaussian.dtype == torch.int64 and bw.weight.dtype == torch.float32
    assert bool((bw.weight > 0).all())
    # Pixel-major, front to back within a pixel.
    assert bool((bw.pixel[1:] >= bw.pixel[:-1]).all())
    torch.testing.assert_close(bw.apply(feats), out.features, rtol=0, atol=1e-6)
    torch.testing.assert_close(bw.apply(colors), out.rgb, rtol=0, atol=1e-6)
    torch.testing.assert_close(bw.apply(torch.ones(50, 1, dtype=F64))[..., 0], out.alpha, rtol=0, atol=1e-6)
    in_weights = torch.zeros(50, dtype=torch.bool)
    in_weights[bw.gaussian] = True
    assert out.visible.tolist() == in_weights.tolist()
    assert 0 < int(out.visible.sum()) < 50


def test_visibility_excludes_occluded_and_offscreen_gaussians():
    """With eps2d = 0 and 0.1 px standard deviation, the small Gaussians cover exactly one pixel (the centre),
    so visibility there is decided by the transmittance alone: wall (α 0.999) → T 1e-3; G3 (α 0.85) → T
    1.5e-4; G1 (α 0.9) would bring T to 1.5e-5 <= 1e-4: stop, so neither G1 nor the faint G4 behind it blends.
    An occluded Gaussian with a normal (eps2d = 0.3) fringe would get weight at its faint edge pixels and
    count as visible: visibility is "any weight > 0", as in gsplat."""
    cam = PinholeCamera(50.0, 50.0, 10.5, 10.5, 21, 21)
    z = [2.0, 5.0, 5.0, 3.0, 6.0]
    means = torch.tensor([[0.0, 0.0, z[0]], [0.0, 0.0, z[1]], [40.0, 0.0, z[2]], [0.0, 0.0, z[3]],
                          [0.0, 0.0, z[4]]], dtype=F64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 5, dtype=F64)
    scales = torch.tensor([[5.0] * 3] + [[0.1 * zi / 50.0] * 3 for zi in z[1:]], dtype=F64)
    opac = torch.tensor([0.99999, 0.9, 0.9, 0.85, 0.1], dtype=F64)
    feats = torch.eye(5, dtype=F64)
    out = render(means, quats, scales, opac, camera=cam, viewmat=EYE4, features=feats, eps2d=0.0,
                 visibility=True, backend="cpu")
    assert out.visible.tolist() == [True, False, False, True, False]
    torch.testing.assert_close(out.features[10, 10], torch.tensor([0.999, 0, 0, 0.85 * 1e-3, 0], dtype=F64),
                               rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------ degenerate sets
def test_empty_set_renders_zeros():
    z = torch.zeros((0, 3), dtype=F64)
    out = render(z, torch.zeros((0, 4), dtype=F64), z.clone(), torch.zeros(0, dtype=F64), camera=CAM,
                 viewmat=EYE4, colors=z.clone(), features=torch.zeros((0, 4), dtype=F64), visibility=True,
                 blend_weights=True, backend="cpu")
    assert out.rgb.shape == (22, 28, 3) and out.features.shape == (22, 28, 4)
    assert float(out.alpha.abs().max()) == 0.0 and float(out.depth.abs().max()) == 0.0
    assert out.visible.shape == (0,) and len(out.weights) == 0


def test_all_behind_camera_renders_zeros():
    means, quats, scales, opac, colors, _ = random_scene(20, seed=2)
    means = means * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    out = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, visibility=True,
                 backend="cpu")
    assert float(out.alpha.abs().max()) == 0.0 and float(out.rgb.abs().max()) == 0.0
    assert float(out.depth.abs().max()) == 0.0 and not bool(out.visible.any())


def test_near_plane_culls_on_camera_z():
    g = list(one_gaussian((0.0, 0.0, 0.5), 0.01, 0.9))
    assert float(render(*g, camera=CAM, viewmat=EYE4, near_plane=0.49, backend="cpu").alpha.max()) > 0.5
    assert float(render(*g, camera=CAM, viewmat=EYE4, near_plane=0.51, backend="cpu").alpha.max()) == 0.0


# -------------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "name, bad, match",
    [
        ("means", torch.tensor([[0.0, float("nan"), 4.0]]), "means contains 1 NaN/inf"),
        ("scales", torch.tensor([[0.1, float("inf"), 0.1]]), "scales contains 1 NaN/inf"),
        ("scales", torch.tensor([[0.1, 0.0, 0.1]]), "scales must be > 0"),
        ("scales", torch.tensor([[0.1, -0.2, 0.1]]), "scales must be > 0"),
        ("opacities", torch.tensor([1.5]), r"opacities must be activated values in \[0, 1\]"),
        ("opacities", torch.tensor([float("nan")]), "opacities contains 1 NaN/inf"),
        ("quats", torch.tensor([[0.0, 0.0, 0.0, 0.0]]), "quats contains zero-norm rows"),
        ("quats", torch.tensor([[1.0, 0.0, 0.0]]), r"quats must have shape \[1, 4\], got \[1, 3\]"),
        ("means", torch.tensor([0.0, 0.0, 4.0]), r"means must have shape \[\*, 3\]"),
        ("opacities", torch.tensor([[0.5]]), r"opacities must have shape \[1\]"),
        ("colors", torch.tensor([[0.5, float("nan"), 0.1]]), "colors contains 1 NaN/inf"),
        ("colors", torch.tensor([[0.5, 0.1]]), r"colors must have shape \[1, 3\]"),
        ("features", torch.tensor([[0.5, float("inf")]]), "features contains 1 NaN/inf"),
        ("viewmat", torch.full((4, 4), float("nan")), "viewmat contains 16 NaN/inf"),
        ("viewmat", torch.eye(3), r"viewmat must have shape \[4, 4\]"),
        ("viewmat", 2 * torch.eye(4), "viewmat bottom row"),
        ("means", torch.tensor([[0, 0, 4]]), "means must be floating point"),
    ],
)
def test_bad_inputs_raise_rasterizer_error_naming_the_tensor(name, bad, match):
    args = dict(zip(("means", "quats", "scales", "opacities"), one_gaussian((0.0, 0.0, 4.0), 0.1, 0.5,
                                                                            dtype=torch.float32)))
    kw = dict(camera=CAM, viewmat=torch.eye(4), colors=None, features=None)
    if name in args:
        args[name] = bad
    else:
        kw[name] = bad
    with pytest.raises(RasterizerError, match=match):
        render(args["means"], args["quats"], args["scales"], args["opacities"], backend="cpu", **kw)


def test_huge_finite_values_are_not_mistaken_for_nan():
    """The finiteness check sums each input once; a sum that overflows (values near float32's maximum, all
    finite) is recounted exactly and passes."""
    args = one_gaussian((0.0, 0.0, 4.0), 0.1, 0.5, dtype=torch.float32)
    features = torch.tensor([[3e38, 3e38, -1.0]])
    assert not torch.isfinite(features.sum())
    out = render(*args, camera=CAM, viewmat=torch.eye(4), features=features, backend="cpu")
    assert out.features is not None and out.features.shape[-1] == 3


def test_bad_options_raise():
    g = one_gaussian((0.0, 0.0, 4.0), 0.1, 0.5)
    with pytest.raises(RasterizerError, match="backend must be one of"):
        render(*g, camera=CAM, viewmat=EYE4, backend="vulkan")
    with pytest.raises(RasterizerError, match="rasterize_mode must be one of"):
        render(*g, camera=CAM, viewmat=EYE4, rasterize_mode="mip")
    with pytest.raises(RasterizerError, match="near_plane must be finite and > 0"):
        render(*g, camera=CAM, viewmat=EYE4, near_plane=0.0)
    with pytest.raises(RasterizerError, match="camera must be a PinholeCamera"):
        render(*g, camera=(1, 2), viewmat=EYE4)
    with pytest.raises(RasterizerError, match="background is only used with colors"):
        render(*g, camera=CAM, viewmat=EYE4, background=[0.0, 0.0, 0.0])
    rot = torch.eye(4, dtype=F64)
    rot[0, 0] = 1.5
    with pytest.raises(RasterizerError, match="viewmat rotation block is not orthonormal"):
        render(*g, camera=CAM, viewmat=rot)


def test_auto_backend_follows_the_device():
    assert resolve_backend("torch") == "cpu"
    assert resolve_backend("auto") == "cpu"  # CPU tensors (the default device) never go to gsplat
    assert resolve_backend("auto", device="cuda") == ("gsplat" if gsplat_available("cuda") else "cpu")


# -------------------------------------------------------------------------------------------- gradients
def test_gradcheck_tiny_scene():
    cam = PinholeCamera(12.0, 12.0, 4.3, 3.6, 9, 7)
    g = torch.Generator().manual_seed(0)
    means = torch.tensor([[0.0, 0.0, 3.0], [0.3, -0.2, 3.5], [-0.4, 0.3, 4.0]], dtype=F64)
    quats = torch.randn(3, 4, generator=g, dtype=F64)
    scales = torch.tensor([[0.5, 0.3, 0.4], [0.4, 0.6, 0.3], [0.7, 0.5, 0.6]], dtype=F64)
    opac = torch.tensor([0.5, 0.7, 0.6], dtype=F64)
    colors = torch.rand(3, 3, generator=g, dtype=F64)
    feats = torch.randn(3, 2, generator=g, dtype=F64)
    wr, wd, wf = torch.rand(7, 9, 3, generator=g, dtype=F64), torch.rand(7, 9, generator=g, dtype=F64), \
        torch.rand(7, 9, 2, generator=g, dtype=F64)

    def f(m, q, s, o, c, ft):
        out = render(m, q, s, o, camera=cam, viewmat=EYE4, colors=c, features=ft, backend="cpu")
        return (out.rgb * wr).sum() + (out.depth * wd).sum() + (out.features * wf).sum() + out.alpha.sum()

    inputs = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, colors, feats)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradients_reach_every_parameter_float32():
    means, quats, scales, opac, colors, feats = random_scene(30, seed=9, dtype=torch.float32)
    params = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, colors, feats)]
    out = render(*params[:4], camera=CAM, viewmat=torch.eye(4), colors=params[4], features=params[5],
                 visibility=True, backend="cpu")
    loss = out.rgb.sum() + out.features.square().sum() + out.depth.sum()
    loss.backward()
    vis = out.visible
    for name, p in zip(("means", "quats", "scales", "opacities", "colors", "features"), params):
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
        gnorm = p.grad.reshape(p.shape[0], -1).abs().sum(1)
        assert bool((gnorm[vis] > 0).all()), name  # every rendered Gaussian gets a gradient
        assert float(gnorm[~vis].sum()) == 0.0, name  # and nothing else does


@pytest.mark.parametrize("n, z", [(0, 4.0), (2, -4.0)])
def test_backward_through_an_empty_render_gives_zero_gradients(n, z):
    """A training view that sees nothing (empty set, or everything behind the camera) must not crash."""
    means = torch.tensor([[0.0, 0.0, z], [0.3, 0.1, z]])[:n].requires_grad_(True)
    params = [means, torch.tensor([[1.0, 0, 0, 0]] * n).reshape(n, 4).requires_grad_(True),
              torch.full((n, 3), 0.1).requires_grad_(True), torch.full((n,), 0.5).requires_grad_(True),
              torch.rand(n, 3).requires_grad_(True), torch.rand(n, 70).requires_grad_(True)]
    out = render(*params[:4], camera=CAM, viewmat=torch.eye(4), colors=params[4], features=params[5],
                 backend="cpu")
    (out.rgb.sum() + out.features.sum() + out.depth.sum() + out.alpha.sum()).backward()
    for p in params:
        assert p.grad is not None and p.grad.shape == p.shape and float(p.grad.abs().sum()) == 0.0


# ------------------------------------------------------------------------------------------ render_cloud
def _cloud(n, degree, seed=0, with_features=True):
    rng = np.random.default_rng(seed)
    K = (degree + 1) ** 2
    return SimpleNamespace(
        means=np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(3, 6, n)].astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        log_scales=np.log(rng.uniform(0.05, 0.3, (n, 3))).astype(np.float32),
        opacity_logits=rng.normal(size=n).astype(np.float32),
        sh=rng.normal(scale=0.5, size=(n, K, 3)).astype(np.float32),
        features=rng.normal(size=(n, 4)).astype(np.float16) if with_features else None,
    )


def test_render_cloud_matches_render_with_activated_parameters():
    cloud = _cloud(25, degree=0)
    T = look_at([0.0, 0.0, -0.5], [0.0, 0.0, 5.0], up=[0.0, -1.0, 0.0])
    out = render_cloud(cloud, CAM, T, visibility=True, backend="cpu")
    colors = np.clip(0.5 + SH_C0 * cloud.sh[:, 0], 0.0, None)
    ref = render(torch.from_numpy(cloud.means), torch.from_numpy(cloud.quats),
                 torch.from_numpy(np.exp(cloud.log_scales)),
                 torch.sigmoid(torch.from_numpy(cloud.opacity_logits)), camera=CAM, viewmat=T,
                 colors=torch.from_numpy(colors), features=torch.from_numpy(cloud.features.astype(np.float32)),
                 backend="cpu")
    torch.testing.assert_close(out.rgb, ref.rgb, rtol=0, atol=1e-6)
    torch.testing.assert_close(out.features, ref.features, rtol=0, atol=1e-6)
    assert out.features.dtype == torch.float32 and out.visible.shape == (25,)
    no_rgb = render_cloud(cloud, CAM, T, with_rgb=False, with_features=False, backend="cpu")
    assert no_rgb.rgb is None and no_rgb.features is None
    torch.testing.assert_close(no_rgb.alpha, ref.alpha, rtol=0, atol=1e-6)


def test_sh_degree_one_colour_is_view_dependent():
    sh = torch.zeros(1, 4, 3, dtype=F64)
    sh[0, 0] = torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    sh[0, 3] = torch.tensor([1.0, 0.0, 0.0], dtype=F64)  # the x-basis coefficient (basis -C1·x)
    d = torch.tensor([[0.6, 0.0, 0.8]], dtype=F64)
    rgb = sh_to_rgb(sh, d, degree=1)
    C1 = 0.4886025119029199
    torch.testing.assert_close(rgb[0], torch.tensor([max(0.0, 0.5 + SH_C0 * 0.1 - C1 * 0.6), 0.5 + SH_C0 * 0.2,
                                                     0.5 + SH_C0 * 0.3], dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(sh_to_rgb(sh, d, degree=0)[0], 0.5 + SH_C0 * sh[0, 0], rtol=0, atol=1e-12)
    with pytest.raises(RasterizerError, match="SH degree 2 needs 9 coefficients"):
        sh_to_rgb(sh, d, degree=2)
    # Through render_cloud: the colour uses the direction from the camera centre to the Gaussian.
    cloud = _cloud(1, degree=1, with_features=False)
    cloud.means[:] = [[0.0, 0.0, 4.0]]
    cloud.log_scales[:] = np.log(0.3)
    cloud.opacity_logits[:] = 10.0
    out = render_cloud(cloud, CAM, np.eye(4), backend="cpu", dtype=F64)
    c = sh_to_rgb(torch.from_numpy(cloud.sh).double(), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64), 1)[0]
    centre = out.rgb[10, 13] / out.alpha[10, 13]
    torch.testing.assert_close(centre, c, rtol=0, atol=1e-6)


# -------------------------------------------------------------------------------------------- gsplat parity
@pytest.mark.skipif(not gsplat_available("cuda"), reason="needs a CUDA device where gsplat's compiled module loads "
                                                         "and renders (render.rasterizer.gsplat_status says why not)")
@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_gsplat_backend_matches_cpu_backend(mode):
    """Tolerances: the scene keeps T > 1e-3 everywhere, so the early stop never triggers and both backends
    compute the same float32 sums: |Δ| <= 1e-4 at 99.9 % of pixels; <= 5e-3 anywhere (a pair whose α sits
    within float rounding of 1/255 may be kept by one backend and skipped by the other). The early stop, poses
    with Gaussians behind the camera, backgrounds, 64/70 channels, N = 0 and gradients are benchmarks/gpu_smoke.py's
    checks (the same comparison, more scenes)."""
    means, quats, scales, opac, colors, feats = random_scene(300, seed=1, dtype=torch.float32,
                                                             opacity=(0.05, 0.4))
    feats = torch.randn(300, 40)
    cam = PinholeCamera(60.0, 62.0, 33.0, 24.5, 64, 48)
    kw = dict(camera=cam, viewmat=torch.eye(4), colors=colors, features=feats, visibility=True, rasterize_mode=mode)
    a = render(means, quats, scales, opac, backend="cpu", blend_weights=True, **kw)
    b = render(means.cuda(), quats.cuda(), scales.cuda(), opac.cuda(), backend="gsplat",
               **{**kw, "colors": colors.cuda(), "features": feats.cuda()})
    assert float(a.alpha.min()) < 0.999 and float((1 - a.alpha).min()) > 1e-3
    for x, y in ((a.rgb, b.rgb), (a.features, b.features), (a.alpha, b.alpha)):
        d = (x - y.cpu()).abs()
        assert float(torch.quantile(d.flatten().float(), 0.999)) <= 1e-4
        assert float(d.max()) <= 5e-3
    solid = a.alpha > 0.05
    rel = ((a.depth - b.depth.cpu()).abs() / a.depth.clamp(min=1e-6))[solid]
    assert float(torch.quantile(rel, 0.999)) <= 1e-4
    # Visibility may differ only for Gaussians whose whole contribution is a few threshold pairs.
    total = torch.zeros(300).index_add_(0, a.weights.gaussian, a.weights.weight)
    differ = a.visible != b.visible.cpu()
    assert float(total[differ].max(dim=0).values) < 5e-3 if bool(differ.any()) else True
