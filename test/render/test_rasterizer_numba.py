"""Tests of the numba backend of render.rasterizer (render.backend_numba): parity with the torch backend and the
independent sequential reference of test_rasterizer.py, the gsplat rules (footprint, exclusive early stop,
visibility, antialiased mode, background, near/far culling), blend weights, degenerate sets and the "auto"
backend choice.

Tolerances: the numba backend does its geometry and α / T / weight maths in float64 but reads colour / feature
values as float32 and stores images as float32 (then converts to the input dtype), so on float64 scenes images
agree with the float64 torch backend to ~1e-7 relative (float32 rounding; |values| <= ~4 here -> atol 1e-6),
while alpha, depth, visibility and the blend-weight pairs agree to float64 rounding (the weights themselves are
float32 in ``BlendWeights`` for both backends).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

# numba is part of the dev environment (requirements-dev.txt): imported unconditionally, a missing numba fails here
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.geometry.poses import look_at
from hi2gsloc_ros.render import backend_numba as rn
from hi2gsloc_ros.render import rasterizer as rz
from hi2gsloc_ros.render.rasterizer import RasterizerError, render, render_cloud, resolve_backend

from .test_rasterizer import CAM, EYE4, F64, _cloud, one_gaussian, random_scene, reference_render

IMG_ATOL = 1e-6  # images: float32 rounding of values (|v| <= ~4) and of the stored float32 image
GEO_ATOL = 1e-10  # alpha / depth: float64 on both sides, different summation order


def both(*args, **kw):
    """(torch backend, numba backend) renders of the same call. Depth is the backend's own (the means' depths,
    float64 in both); the surface depth travels as three float32 feature channels in numba
    (test_surface_depth_agrees_to_float32_rounding)."""
    kw.setdefault("depth_mode", "centre")
    return render(*args, backend="cpu", **kw), render(*args, backend="numba", **kw)


def test_surface_depth_agrees_to_float32_rounding():
    means, quats, scales, opac, colors, feats = random_scene(60, seed=21)
    a, b = both(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, features=feats,
                depth_mode="surface")
    assert_same_render(a, b, depth_atol=1e-5)  # depths 3-8: float32 channel values, ~1e-7 relative


def pair_keys(bw, n):
    """BlendWeights -> (sorted unique pair keys pixel * n + gaussian [P], their weights [P]); asserts no pair
    appears twice."""
    key = bw.pixel * n + bw.gaussian
    key_sorted, order = torch.sort(key)
    assert bool((key_sorted[1:] > key_sorted[:-1]).all()), "a (pixel, gaussian) pair appears twice"
    return key_sorted, bw.weight[order]


def assert_same_render(a, b, img_atol=IMG_ATOL, geo_atol=GEO_ATOL, depth_atol=1e-9):
    for name in ("rgb", "features"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert y.dtype == x.dtype and y.shape == x.shape, name
            torch.testing.assert_close(y, x, rtol=0, atol=img_atol, msg=name)
    torch.testing.assert_close(b.alpha, a.alpha, rtol=0, atol=geo_atol)
    assert (a.depth is None) == (b.depth is None)
    if a.depth is not None:
        torch.testing.assert_close(b.depth, a.depth, rtol=0, atol=depth_atol)
    if a.visible is not None:
        assert b.visible.dtype == torch.bool and b.visible.tolist() == a.visible.tolist()
    if a.weights is not None:
        wa, wb = a.weights, b.weights
        assert (wb.height, wb.width) == (wa.height, wa.width)
        assert wb.pixel.dtype == torch.int64 and wb.gaussian.dtype == torch.int64 and wb.weight.dtype == torch.float32
        n = int(torch.cat([wa.gaussian, wb.gaussian, torch.zeros(1, dtype=torch.int64)]).max()) + 1
        ka, va = pair_keys(wa, n)
        kb, vb = pair_keys(wb, n)
        assert torch.equal(kb, ka)  # the same (pixel, gaussian) pairs as sets, exactly
        torch.testing.assert_close(vb, va, rtol=0, atol=1e-5)
        # And the same order: pixel-major, front to back within a pixel (same depth sort on both sides).
        assert torch.equal(wb.pixel, wa.pixel) and torch.equal(wb.gaussian, wa.gaussian)


def scene_with_extras(mode_seed=7):
    """test_rasterizer's reference scene: 40 random Gaussians plus off-frustum giants that reach into the image
    (clamped Jacobian), one behind the camera and one beyond the far plane (50)."""
    means, quats, scales, opac, colors, feats = random_scene(40, seed=mode_seed)
    extra = torch.tensor([[6.0, 0.5, 3.0], [-5.0, -4.0, 2.5], [0.0, 0.0, -2.0], [0.1, 0.0, 60.0]], dtype=F64)
    g = torch.Generator().manual_seed(1)
    means = torch.cat([means, extra])
    quats = torch.cat([quats, torch.tensor([[1.0, 0.2, 0.0, 0.1]] * 4, dtype=F64)])
    scales = torch.cat([scales, torch.tensor([[2.5, 1.0, 1.5]] * 4, dtype=F64)])
    opac = torch.cat([opac, torch.tensor([0.7, 0.8, 0.9, 0.9], dtype=F64)])
    colors = torch.cat([colors, torch.rand(4, 3, generator=g, dtype=F64)])
    feats = torch.cat([feats, torch.randn(4, 5, generator=g, dtype=F64)])
    viewmat = torch.from_numpy(look_at([0.3, -0.2, -0.5], [0.0, 0.1, 5.0], up=[0.0, -1.0, 0.0]))
    return means, quats, scales, opac, colors, feats, viewmat


# ----------------------------------------------------------------------------------- parity and reference
@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_reference_scene_matches_torch_backend_and_sequential_reference(mode):
    means, quats, scales, opac, colors, feats, viewmat = scene_with_extras()
    kw = dict(camera=CAM, viewmat=viewmat, colors=colors, features=feats, visibility=True, blend_weights=True,
              rasterize_mode=mode, far_plane=50.0)
    a, b = both(means, quats, scales, opac, **kw)
    assert 0.3 < float(b.alpha.mean()) < 0.999 and len(b.weights) > 1000
    assert_same_render(a, b)
    ref_vals, ref_alpha, ref_depth, ref_w = reference_render(
        means, quats, scales, opac, torch.cat([colors, feats], 1), CAM, viewmat,
        antialiased=mode == "antialiased", far=50.0)
    torch.testing.assert_close(b.rgb, torch.from_numpy(ref_vals[..., :3]), rtol=0, atol=IMG_ATOL)
    torch.testing.assert_close(b.features, torch.from_numpy(ref_vals[..., 3:]), rtol=0, atol=IMG_ATOL)
    torch.testing.assert_close(b.alpha, torch.from_numpy(ref_alpha), rtol=0, atol=GEO_ATOL)
    torch.testing.assert_close(b.depth, torch.from_numpy(ref_depth), rtol=0, atol=1e-9)
    assert b.visible.tolist() == (ref_w > 0).tolist()
    assert not b.visible[-2] and not b.visible[-1]  # behind the camera, beyond the far plane
    assert b.visible[40] or b.visible[41]  # an off-frustum giant reaches in


@pytest.mark.parametrize("seed", [5, 11])
def test_random_scenes_match_torch_backend(seed):
    means, quats, scales, opac, colors, feats = random_scene(50, seed=seed)
    a, b = both(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, features=feats,
                visibility=True, blend_weights=True)
    assert_same_render(a, b)
    # The weights reproduce the render (BlendWeights is the render's linear map).
    torch.testing.assert_close(b.weights.apply(feats), b.features, rtol=0, atol=IMG_ATOL)
    torch.testing.assert_close(b.weights.apply(torch.ones(50, 1, dtype=F64))[..., 0], b.alpha, rtol=0, atol=1e-6)


def test_many_tiles_partial_tiles_and_many_channels():
    """A 101x77 image (7x5 tiles, the last column and row partial) with 600 Gaussians of very different sizes, so
    footprints straddle tile borders and some span many tiles; 70 feature channels."""
    g = torch.Generator().manual_seed(3)
    means, quats, scales, opac, colors, _ = random_scene(600, seed=21, spread=3.0, scale=(0.01, 0.6),
                                                         opacity=(0.02, 0.99))
    feats = torch.randn(600, 70, generator=g, dtype=F64)
    cam = PinholeCamera(70.0, 66.0, 49.2, 40.1, 101, 77)
    viewmat = torch.from_numpy(look_at([0.2, 0.1, -0.3], [0.0, 0.0, 5.0], up=[0.0, -1.0, 0.0]))
    a, b = both(means, quats, scales, opac, camera=cam, viewmat=viewmat, colors=colors, features=feats,
                visibility=True, blend_weights=True, background=torch.tensor([0.3, 0.6, 0.9], dtype=F64))
    assert_same_render(a, b)
    assert float((a.alpha > 0.99).float().mean()) > 0.2  # plenty of pixels reach the early stop region


def test_dense_opaque_stack_stops_whole_tiles_early():
    """400 large opaque Gaussians over a 40x36 image: every pixel's transmittance falls below 1e-4 after a few
    layers, so the tiles stop before their lists end; the outputs must still match."""
    means, quats, scales, opac, colors, feats = random_scene(400, seed=8, spread=3.0, scale=(0.6, 1.2),
                                                             opacity=(0.9, 0.99))
    cam = PinholeCamera(40.0, 40.0, 20.0, 18.0, 40, 36)
    a, b = both(means, quats, scales, opac, camera=cam, viewmat=EYE4, colors=colors, features=feats,
                visibility=True, blend_weights=True)
    assert float(a.alpha.min()) > 0.998
    assert 0 < int(a.visible.sum()) < 100  # most are entirely hidden behind the stopped pixels
    assert_same_render(a, b)


def test_float32_matches_torch_backend_float32():
    """float32 inputs: the torch backend computes α in float32 (log-α polynomial), numba in float64 from the same
    float32 projection; outputs agree to float32 accuracy (the scene has no pair within float32 rounding of the
    α = 1/255 cut, which would otherwise flip)."""
    s = [x.float() for x in random_scene(60, seed=13)]
    a, b = both(*s[:4], camera=CAM, viewmat=torch.eye(4), colors=s[4], features=s[5], visibility=True,
                blend_weights=True)
    assert b.rgb.dtype == torch.float32 and b.depth.dtype == torch.float32 and b.alpha.dtype == torch.float32
    assert_same_render(a, b, img_atol=2e-5, geo_atol=2e-5, depth_atol=1e-4)


# ------------------------------------------------------------------------------------------- gsplat rules
def test_single_gaussian_footprint_is_the_alpha_cut_region():
    cam = PinholeCamera(100.0, 90.0, 15.3, 12.7, 32, 24)
    z, s, o = 5.0, 0.1, 0.8
    out = render(*one_gaussian((0.0, 0.0, z), s, o), camera=cam, viewmat=EYE4, backend="numba", depth_mode="centre")
    var_x = (cam.fx * s / z) ** 2 + 0.3
    var_y = (cam.fy * s / z) ** 2 + 0.3
    uu, vv = np.meshgrid(np.arange(32) + 0.5 - cam.cx, np.arange(24) + 0.5 - cam.cy)
    a_ref = np.minimum(0.999, o * np.exp(-0.5 * (uu**2 / var_x + vv**2 / var_y)))
    np.testing.assert_allclose(out.alpha.numpy(), np.where(a_ref >= 1 / 255, a_ref, 0.0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.depth.numpy(), np.where(a_ref >= 1 / 255, z, 0.0), rtol=0, atol=1e-12)


def test_antialiased_compensation():
    cam = PinholeCamera(50.0, 50.0, 10.5, 10.5, 21, 21)
    z, s, o = 5.0, 0.04, 0.9
    anti = render(*one_gaussian((0.0, 0.0, z), s, o), camera=cam, viewmat=EYE4, rasterize_mode="antialiased",
                  backend="numba")
    var = (cam.fx * s / z) ** 2
    comp = math.sqrt(var * var / ((var + 0.3) * (var + 0.3)))
    assert float(anti.alpha[10, 10]) == pytest.approx(o * comp, abs=1e-12)
    assert float(anti.alpha[10, 11]) == pytest.approx(o * comp * math.exp(-0.5 / (var + 0.3)), abs=1e-12)


def test_early_stop_is_exclusive_and_final():
    """As in test_rasterizer: T 1 → 0.05 → 0.0025 → 1.25e-4; the 4th would bring T to 6.25e-6 <= 1e-4, so
    neither it nor the faint 5th behind it blends (weights exact to float32 storage of the image)."""
    cam = PinholeCamera(50.0, 50.0, 8.5, 8.5, 17, 17)
    n = 5
    means = torch.tensor([[0.0, 0.0, 3.0 + i] for i in range(n)], dtype=F64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * n, dtype=F64)
    scales = torch.full((n, 3), 0.2, dtype=F64) * means[:, 2:3] / 3.0
    opac = torch.tensor([0.95, 0.95, 0.95, 0.95, 0.01], dtype=F64)
    feats = torch.eye(n, dtype=F64)
    out = render(means, quats, scales, opac, camera=cam, viewmat=EYE4, features=feats, blend_weights=True,
                 visibility=True, backend="numba")
    torch.testing.assert_close(out.features[8, 8], torch.tensor([0.95, 0.95 * 0.05, 0.95 * 0.0025, 0.0, 0.0],
                                                                dtype=F64), rtol=0, atol=1e-7)
    assert float(out.alpha[8, 8]) == pytest.approx(1 - 0.05**3, abs=1e-12)
    centre = out.weights.pixel == 8 * 17 + 8
    assert out.weights.gaussian[centre].tolist() == [0, 1, 2]  # front to back
    ref = reference_render(means, quats, scales, opac, feats, cam, EYE4)
    torch.testing.assert_close(out.features, torch.from_numpy(ref[0]), rtol=0, atol=1e-7)


def test_visibility_excludes_occluded_and_offscreen_gaussians():
    """test_rasterizer's occlusion scene (eps2d = 0, one-pixel Gaussians behind an opaque wall)."""
    cam = PinholeCamera(50.0, 50.0, 10.5, 10.5, 21, 21)
    z = [2.0, 5.0, 5.0, 3.0, 6.0]
    means = torch.tensor([[0.0, 0.0, z[0]], [0.0, 0.0, z[1]], [40.0, 0.0, z[2]], [0.0, 0.0, z[3]],
                          [0.0, 0.0, z[4]]], dtype=F64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 5, dtype=F64)
    scales = torch.tensor([[5.0] * 3] + [[0.1 * zi / 50.0] * 3 for zi in z[1:]], dtype=F64)
    opac = torch.tensor([0.99999, 0.9, 0.9, 0.85, 0.1], dtype=F64)
    out = render(means, quats, scales, opac, camera=cam, viewmat=EYE4, features=torch.eye(5, dtype=F64),
                 eps2d=0.0, visibility=True, backend="numba")
    assert out.visible.tolist() == [True, False, False, True, False]
    torch.testing.assert_close(out.features[10, 10], torch.tensor([0.999, 0, 0, 0.85 * 1e-3, 0], dtype=F64),
                               rtol=0, atol=1e-7)


def test_background_and_near_far_culling():
    means, quats, scales, opac, colors, _ = random_scene(12, seed=3)
    bg = torch.tensor([0.2, 0.5, 1.0], dtype=F64)
    plain = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, backend="numba")
    with_bg = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, background=bg,
                     backend="numba")
    torch.testing.assert_close(with_bg.rgb, plain.rgb + (1 - plain.alpha)[..., None] * bg, rtol=0, atol=1e-12)
    g = list(one_gaussian((0.0, 0.0, 0.5), 0.01, 0.9))
    assert float(render(*g, camera=CAM, viewmat=EYE4, near_plane=0.49, backend="numba").alpha.max()) > 0.5
    assert float(render(*g, camera=CAM, viewmat=EYE4, near_plane=0.51, backend="numba").alpha.max()) == 0.0
    assert float(render(*g, camera=CAM, viewmat=EYE4, far_plane=0.49, backend="numba").alpha.max()) == 0.0


# ------------------------------------------------------------------------------------------- degenerate sets
def test_empty_set_renders_zeros():
    z = torch.zeros((0, 3), dtype=F64)
    out = render(z, torch.zeros((0, 4), dtype=F64), z.clone(), torch.zeros(0, dtype=F64), camera=CAM,
                 viewmat=EYE4, colors=z.clone(), features=torch.zeros((0, 4), dtype=F64), visibility=True,
                 blend_weights=True, backend="numba")
    assert out.rgb.shape == (22, 28, 3) and out.features.shape == (22, 28, 4) and out.rgb.dtype == F64
    assert float(out.alpha.abs().max()) == 0.0 and float(out.depth.abs().max()) == 0.0
    assert float(out.rgb.abs().max()) == 0.0 and float(out.features.abs().max()) == 0.0
    assert out.visible.shape == (0,) and len(out.weights) == 0


def test_all_behind_camera_renders_zeros():
    means, quats, scales, opac, colors, feats = random_scene(20, seed=2)
    means = means * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    out = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, features=feats,
                 visibility=True, blend_weights=True, backend="numba")
    assert float(out.alpha.abs().max()) == 0.0 and float(out.rgb.abs().max()) == 0.0
    assert float(out.depth.abs().max()) == 0.0 and not bool(out.visible.any()) and len(out.weights) == 0


def test_alpha_and_depth_only_and_no_depth():
    means, quats, scales, opac, colors, _ = random_scene(30, seed=4)
    a, b = both(means, quats, scales, opac, camera=CAM, viewmat=EYE4)
    assert b.rgb is None and b.features is None and b.visible is None and b.weights is None
    assert_same_render(a, b)
    c = render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, depth=False, backend="numba")
    assert c.depth is None
    torch.testing.assert_close(c.alpha, a.alpha, rtol=0, atol=GEO_ATOL)


def test_render_cloud_with_numba_backend():
    cloud = _cloud(25, degree=1)
    T = look_at([0.0, 0.0, -0.5], [0.0, 0.0, 5.0], up=[0.0, -1.0, 0.0])
    a = render_cloud(cloud, CAM, T, visibility=True, backend="cpu")
    b = render_cloud(cloud, CAM, T, visibility=True, backend="numba")
    # float32 scene: same float32 tolerance as test_float32_matches_torch_backend_float32.
    assert_same_render(a, b, img_atol=2e-5, geo_atol=2e-5, depth_atol=1e-4)


# ------------------------------------------------------------------------------------------- backend choice
def test_auto_backend_picks_numba_without_grad_and_torch_with_grad(monkeypatch):
    assert resolve_backend("auto", needs_grad=False) == "numba"
    assert resolve_backend("auto", needs_grad=True) == "cpu"
    assert resolve_backend("auto") == "cpu"  # unknown: a gradient may be needed
    # numba runs on the CPU only: CUDA tensors get gsplat or the torch backend
    assert resolve_backend("auto", needs_grad=False, device="cuda") in ("gsplat", "cpu")
    assert resolve_backend("numba") == "numba"

    calls = []
    real = rn.render_numba

    def spy(*args, **kw):
        calls.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(rn, "render_numba", spy)
    means, quats, scales, opac, colors, _ = random_scene(20, seed=6, dtype=torch.float32)
    out = render(means, quats, scales, opac, camera=CAM, viewmat=torch.eye(4), colors=colors)
    assert calls == [1] and not out.rgb.requires_grad
    params = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac)]
    out = render(*params, camera=CAM, viewmat=torch.eye(4), colors=colors)
    assert calls == [1] and out.rgb.requires_grad  # torch backend: differentiable
    out.rgb.sum().backward()
    assert params[0].grad is not None
    with torch.no_grad():
        render(*params, camera=CAM, viewmat=torch.eye(4), colors=colors)
    assert calls == [1, 1]  # no gradient wanted: numba again


def test_explicit_numba_backend_refuses_a_gradient():
    means, quats, scales, opac, colors, _ = random_scene(5, seed=6, dtype=torch.float32)
    with pytest.raises(RasterizerError, match="backend 'numba' is forward-only"):
        render(means, quats, scales, opac, camera=CAM, viewmat=torch.eye(4), colors=colors.requires_grad_(True),
               backend="numba")


def test_compiled_specialisations_stay_few():
    """float32 and float64 inputs and every output combination share one compiled blending kernel; only the
    projection is specialised per input dtype (compile time and the numba cache stay small)."""
    for dtype in (torch.float32, torch.float64):
        means, quats, scales, opac, colors, feats = random_scene(10, seed=1, dtype=dtype)
        render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, colors=colors, features=feats,
               visibility=True, blend_weights=True, backend="numba")
        render(means, quats, scales, opac, camera=CAM, viewmat=EYE4, depth=False, backend="numba")
    for kernel in (rn._bin_tiles, rn._sort_tiles, rn._blend_tiles):
        assert len(kernel.signatures) == 1, kernel
    assert len(rn._project.signatures) == 2


def test_warm_up_loads_every_kernel():
    rn.warm_up(float64=True)
    assert len(rn._blend_tiles.signatures) == 1 and len(rn._project.signatures) == 2


def test_without_numba_auto_falls_back_to_torch_and_numba_raises(monkeypatch):
    monkeypatch.setattr(rz, "numba_available", lambda: False)
    assert resolve_backend("auto", needs_grad=False) == "cpu"
    means, quats, scales, opac, colors, _ = random_scene(5, seed=6, dtype=torch.float32)
    with pytest.raises(RasterizerError, match="needs the numba package"):
        render(means, quats, scales, opac, camera=CAM, viewmat=torch.eye(4), colors=colors, backend="numba")
