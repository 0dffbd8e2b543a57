"""A stand-in for the gsplat package, for the CPU tests of what happens around gsplat: backend selection when its
compiled module is missing or its test render fails, and the plumbing of ``render.backend_gsplat`` (one call, the
channel layout, depth, background, the visibility probe). It is the one place where faking the missing component
is the point: no GPU is lent to these tests. gsplat's own kernels are compared with the CPU backend by
test_rasterizer.py's parity test and benchmarks/gpu_smoke.py, on a CUDA machine.

``install(monkeypatch, ...)`` puts the modules ``gsplat``, ``gsplat.cuda`` and ``gsplat.cuda._backend`` into
``sys.modules``; ``rasterization`` follows gsplat 1.5's signature and output layout ([C, H, W, X], [C, H, W, 1],
meta), computed with the pure-torch backend, and records each call's (channels, render_mode).
"""

from __future__ import annotations

import sys
import types

import torch

from hi2gsloc_ros.render.backend_torch import render_torch


def rasterization_with_torch(calls: list):
    def rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01,
                      far_plane=1e10, eps2d=0.3, rasterize_mode="classic", packed=True, tile_size=16,
                      render_mode="RGB", channel_chunk=32, **kw):
        assert not kw, f"arguments the backend does not use: {sorted(kw)}"
        assert viewmats.shape == (1, 4, 4) and Ks.shape == (1, 3, 3) and colors.dtype == torch.float32
        assert render_mode in ("RGB", "RGB+ED") and not packed
        calls.append((int(colors.shape[1]), render_mode))
        K = Ks[0]
        r = render_torch(means, quats, scales, opacities, viewmats[0], [colors], fx=float(K[0, 0]),
                         fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), width=width, height=height,
                         depth=render_mode.endswith("ED"), near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
                         antialiased=rasterize_mode == "antialiased")
        out = r.images[0]
        if render_mode == "RGB+ED":
            out = torch.cat([out, (r.depth_sum / r.alpha.clamp(min=1e-10))[:, None]], dim=1)
        return out.reshape(1, height, width, -1), r.alpha.reshape(1, height, width, 1), {}

    return rasterization


def install(monkeypatch, *, version: str = "1.5.3", compiled: object | None = object(), rasterization=None,
            calls: list | None = None) -> list:
    """Install the stand-in; compiled=None is gsplat without its compiled module (no nvcc found). Returns the
    list of recorded rasterization calls."""
    calls = [] if calls is None else calls
    pkg = types.ModuleType("gsplat")
    pkg.__version__ = version
    pkg.rasterization = rasterization or rasterization_with_torch(calls)
    cuda = types.ModuleType("gsplat.cuda")
    backend = types.ModuleType("gsplat.cuda._backend")
    backend._C = compiled
    pkg.cuda = cuda
    cuda._backend = backend
    monkeypatch.setitem(sys.modules, "gsplat", pkg)
    monkeypatch.setitem(sys.modules, "gsplat.cuda", cuda)
    monkeypatch.setitem(sys.modules, "gsplat.cuda._backend", backend)
    return calls
