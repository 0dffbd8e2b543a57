"""Backend selection (render.rasterizer.choose_backend / gsplat_status) and the gsplat backend's plumbing, on the
CPU: "auto" follows the tensors' device and falls back with a reason when gsplat's compiled module is missing or
its test render fails; an explicit "gsplat" that cannot run raises RasterizerError; CPU tensors never reach gsplat.
gsplat itself is replaced by test/render/gsplat_stub.py where a working or broken gsplat is what is simulated."""

import logging
import sys

import pytest
import torch

import hi2gsloc_ros.render.backend_gsplat as rg
import hi2gsloc_ros.render.rasterizer as rz
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.render.rasterizer import RasterizerError, choose_backend, gsplat_status, render

from . import gsplat_stub
from .test_rasterizer import CAM, random_scene

CUDA = torch.cuda.is_available()


@pytest.fixture(autouse=True)
def fresh_cache(monkeypatch):
    """Each test checks gsplat anew (the real cache lives for the process)."""
    monkeypatch.setattr(rz, "_GSPLAT", {})


def _scene(n=20, seed=3):
    means, quats, scales, opac, colors, feats = random_scene(n, seed=seed, dtype=torch.float32)
    return means, quats, scales, opac, colors, feats


# ------------------------------------------------------------------------------------------- auto fallback
def test_auto_on_cuda_falls_back_when_gsplat_does_not_import(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "gsplat", None)  # import gsplat -> ImportError
    with caplog.at_level(logging.WARNING, logger="hi2gsloc_ros.render.rasterizer"):
        c = choose_backend("auto", needs_grad=False, device="cuda")
        c2 = choose_backend("auto", needs_grad=True, device="cuda")
    assert c.name == "cpu" and c2.name == "cpu"
    assert "gsplat not usable" in c.reason and "gsplat does not import" in c.reason
    assert "pip install 'gsplat>=1.5,<1.6'" in c.reason
    # Checked once: one log line, however many renders ask.
    assert len([r for r in caplog.records if "gsplat not usable" in r.getMessage()]) == 1


def test_auto_falls_back_when_the_compiled_module_is_missing(monkeypatch):
    calls = gsplat_stub.install(monkeypatch, compiled=None)  # what gsplat leaves when it finds no nvcc
    st = gsplat_status("cuda")
    assert not st.usable and "has no compiled CUDA module" in st.reason and st.diagnostic["gsplat"] == "1.5.3"
    c = choose_backend("auto", needs_grad=False, device="cuda")
    assert c.name == "cpu" and "has no compiled CUDA module" in c.reason
    assert calls == []  # never rendered with


def test_auto_falls_back_when_the_module_build_raises(monkeypatch):
    gsplat_stub.install(monkeypatch)

    class Raising:
        def __getattr__(self, name):
            raise RuntimeError("Error building extension 'gsplat_cuda': nvcc fatal")

    # `from gsplat.cuda._backend import _C` raising, as a failed JIT build does.
    monkeypatch.setattr(sys.modules["gsplat.cuda"], "_backend", Raising(), raising=False)
    monkeypatch.setitem(sys.modules, "gsplat.cuda._backend", Raising())
    c = choose_backend("auto", device="cuda")
    assert c.name == "cpu" and "building or loading its CUDA module failed" in c.reason and "nvcc fatal" in c.reason


def test_gsplat_outside_the_tested_range_is_not_used(monkeypatch):
    gsplat_stub.install(monkeypatch, version="1.6.0")
    st = gsplat_status("cuda")
    assert not st.usable and "outside the tested range >=1.5,<1.6" in st.reason


def test_a_failing_test_render_makes_gsplat_unusable(monkeypatch):
    """The compiled module loads but rendering fails (a wheel built for another GPU, say): not usable, with the
    error. The device check is bypassed so that the one-Gaussian test render runs here, on the CPU."""
    def broken(*args, **kw):
        raise RuntimeError("CUDA error: no kernel image is available for execution on the device")

    gsplat_stub.install(monkeypatch, rasterization=broken)
    monkeypatch.setattr(rg, "cuda_device_problem", lambda device: "")
    usable, reason, diag = rg.check_gsplat(torch.device("cpu"))
    assert not usable and "one-Gaussian test render" in reason and "no kernel image" in reason
    assert "test_render_s" in diag


def test_a_wrong_test_render_makes_gsplat_unusable(monkeypatch):
    def wrong(*args, width, height, **kw):
        return torch.zeros(1, height, width, 4), torch.zeros(1, height, width, 1), {}

    gsplat_stub.install(monkeypatch, rasterization=wrong)
    monkeypatch.setattr(rg, "cuda_device_problem", lambda device: "")
    usable, reason, _ = rg.check_gsplat(torch.device("cpu"))
    assert not usable and "differs from the torch backend" in reason


def test_a_working_gsplat_passes_the_check(monkeypatch):
    """The check itself accepts a gsplat that renders like the torch backend (the stand-in does, by design)."""
    calls = gsplat_stub.install(monkeypatch)
    monkeypatch.setattr(rg, "cuda_device_problem", lambda device: "")
    usable, reason, diag = rg.check_gsplat(torch.device("cpu"))
    assert usable, reason
    assert calls == [(3, "RGB+ED")] and diag["gsplat"] == "1.5.3" and "matches the torch backend" in reason


@pytest.mark.skipif(CUDA, reason="checks the CPU-only case; a CUDA machine runs the gsplat parity test instead")
def test_no_cuda_device_is_a_reason_even_with_a_working_gsplat(monkeypatch):
    gsplat_stub.install(monkeypatch)
    st = gsplat_status("cuda")
    assert not st.usable and "sees no CUDA device" in st.reason


# ------------------------------------------------------------------------------------------ explicit gsplat
def test_explicit_gsplat_without_cuda_raises_rasterizer_error(monkeypatch):
    means, quats, scales, opac, colors, _ = _scene()
    with pytest.raises(RasterizerError, match="backend 'gsplat' renders CUDA tensors, the tensors are on cpu"):
        render(means, quats, scales, opac, camera=CAM, viewmat=torch.eye(4), colors=colors, backend="gsplat")
    with pytest.raises(RasterizerError, match="backend 'gsplat' renders CUDA tensors"):
        choose_backend("gsplat")
    if not CUDA:
        # A CUDA device asked for on a machine without one: the reason, as a RasterizerError (not an ImportError).
        with pytest.raises(RasterizerError, match="backend 'gsplat' cannot run: "):
            choose_backend("gsplat", device="cuda")
        gsplat_stub.install(monkeypatch)
        rz._GSPLAT.clear()
        with pytest.raises(RasterizerError, match="backend 'gsplat' cannot run: gsplat 1.5.3: torch .* sees no CUDA"):
            choose_backend("gsplat", device="cuda")


# ------------------------------------------------------------------------------------ CPU tensors stay on CPU
def test_cpu_tensors_never_reach_gsplat(monkeypatch):
    """Even where gsplat is usable (simulated: the cache says so for cuda:0), CPU tensors render on the CPU."""
    calls = gsplat_stub.install(monkeypatch)
    ok = rz.GsplatStatus(True, "simulated usable gsplat", {})
    monkeypatch.setattr(rz, "_GSPLAT", {"cuda": ok, "cuda:0": ok})
    means, quats, scales, opac, colors, feats = _scene()
    assert choose_backend("auto", needs_grad=False).name == "numba"
    assert choose_backend("auto", needs_grad=True, device="cpu").name == "cpu"
    assert choose_backend("auto", device="cuda:0").name == "gsplat"  # a CUDA device would get it
    with torch.no_grad():
        render(means, quats, scales, opac, camera=CAM, viewmat=torch.eye(4), colors=colors, features=feats,
               visibility=True)
    params = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac)]
    out = render(*params, camera=CAM, viewmat=torch.eye(4), colors=colors)
    out.rgb.sum().backward()
    with pytest.raises(RasterizerError, match="renders CUDA tensors"):
        render(means, quats, scales, opac, camera=CAM, viewmat=torch.eye(4), colors=colors, backend="gsplat")
    assert calls == []


def test_choice_reasons_name_the_device_and_the_gradient():
    assert choose_backend("auto", needs_grad=True).describe() == (
        "'cpu' on cpu (auto: tensors on the CPU, a gradient may be needed (numba is forward-only))")
    assert choose_backend("auto", needs_grad=False).reason == "auto: tensors on the CPU, no gradient needed"
    assert choose_backend("torch").name == "cpu" and choose_backend("numba").name == "numba"
    with pytest.raises(RasterizerError, match="backend must be one of"):
        choose_backend("vulkan")


# ----------------------------------------------------------------------------------------- gsplat plumbing
def test_gsplat_backend_renders_everything_in_one_call(monkeypatch):
    """render_gsplat called directly (render() keeps CPU tensors away from it) with the stand-in: colours, 70
    feature channels, the visibility probe and depth go in one rasterization call (one projection; gsplat chunks
    the channels itself); the outputs match the CPU backend's."""
    calls = gsplat_stub.install(monkeypatch)
    means, quats, scales, opac, colors, _ = _scene(40, seed=4)
    feats = torch.randn(40, 70)
    bg = torch.tensor([0.1, 0.2, 0.3])
    kw = dict(camera=CAM, viewmat=torch.eye(4), colors=colors, features=feats, visibility=True, background=bg,
              near_plane=0.01, far_plane=1e10, eps2d=0.3)
    a = render(means, quats, scales, opac, backend="cpu", depth_mode="centre", **kw)  # gsplat's own "ED" depth
    with torch.no_grad():
        b = rg.render_gsplat(means, quats, scales, opac, depth=True, antialiased=False, **kw)
    assert calls == [(3 + 70 + 1, "RGB+ED")]
    for x, y in ((a.rgb, b.rgb), (a.features, b.features), (a.alpha, b.alpha), (a.depth, b.depth)):
        torch.testing.assert_close(y, x, rtol=0, atol=1e-5)
        assert not y.requires_grad  # the probe's graph does not leak into a no-grad render
    assert b.visible.tolist() == a.visible.tolist() and b.weights is None
    # Depth and alpha alone: one channel of ones carries them.
    calls.clear()
    c = rg.render_gsplat(means, quats, scales, opac, camera=CAM, viewmat=torch.eye(4), colors=None, features=None,
                         depth=True, visibility=False, near_plane=0.01, far_plane=1e10, eps2d=0.3, antialiased=False,
                         background=None)
    assert calls == [(1, "RGB+ED")] and c.rgb is None and c.features is None and c.visible is None
    torch.testing.assert_close(c.depth, a.depth, rtol=0, atol=1e-5)


def test_gsplat_backend_gradients_and_the_probe(monkeypatch):
    """With inputs that require grad, the visibility probe's backward keeps the graph: the caller's loss
    backpropagates to every parameter, as through the CPU backend."""
    gsplat_stub.install(monkeypatch)
    means, quats, scales, opac, colors, _ = _scene(30, seed=9)
    a_params = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, colors)]
    b_params = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, colors)]
    common = dict(camera=CAM, viewmat=torch.eye(4), features=None, visibility=True, near_plane=0.01, far_plane=1e10,
                  eps2d=0.3, background=None)
    a = render(*a_params[:4], colors=a_params[4], backend="cpu", depth_mode="centre", **common)
    b = rg.render_gsplat(*b_params[:4], colors=b_params[4], depth=True, antialiased=False, **common)
    (a.rgb.sum() + a.depth.sum()).backward()
    (b.rgb.sum() + b.depth.sum()).backward()
    for pa, pb in zip(a_params, b_params):
        torch.testing.assert_close(pb.grad, pa.grad, rtol=1e-4, atol=1e-5)
    assert b.visible.tolist() == a.visible.tolist()


def test_gsplat_backend_empty_set(monkeypatch):
    calls = gsplat_stub.install(monkeypatch)
    z = torch.zeros(0, 3, requires_grad=True)
    params = [z, torch.zeros(0, 4, requires_grad=True), torch.zeros(0, 3, requires_grad=True),
              torch.zeros(0, requires_grad=True), torch.zeros(0, 3, requires_grad=True)]
    cam = PinholeCamera(20.0, 20.0, 8.0, 6.0, 16, 12)
    out = rg.render_gsplat(*params[:4], camera=cam, viewmat=torch.eye(4), colors=params[4],
                           features=torch.zeros(0, 64), depth=True, visibility=True, near_plane=0.01,
                           far_plane=1e10, eps2d=0.3, antialiased=False, background=torch.tensor([0.5, 0.5, 0.5]))
    assert calls == [] and out.rgb.shape == (12, 16, 3) and out.features.shape == (12, 16, 64)
    assert float(out.rgb.detach().min()) == 0.5 and float(out.alpha.detach().abs().max()) == 0.0
    assert out.visible.shape == (0,)
    (out.rgb.sum() + out.depth.sum()).backward()
    assert all(p.grad is not None and p.grad.shape == p.shape for p in params)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device: blend weights on gsplat tensors run the torch backend "
                                     "there (benchmarks/gpu_smoke.py checks it on the first GPU)")
def test_blend_weights_on_cuda_come_from_one_rasterizer():
    means, quats, scales, opac, colors, _ = _scene(50)
    dev = [x.cuda() for x in (means, quats, scales, opac, colors)]
    out = render(*dev[:4], camera=CAM, viewmat=torch.eye(4), colors=dev[4], visibility=True, blend_weights=True)
    seen = torch.zeros(50, dtype=torch.bool, device="cuda")
    seen[out.weights.gaussian] = True
    assert torch.equal(seen, out.visible)
    torch.testing.assert_close(out.weights.apply(torch.ones(50, 1, device="cuda"))[..., 0], out.alpha, rtol=0,
                               atol=1e-5)
