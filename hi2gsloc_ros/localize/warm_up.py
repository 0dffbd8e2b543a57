"""Start-up warm-up of a Localizer: what its first image would otherwise pay for, paid once when it is built.

The localizing nodes call ``warm_up_localizer`` in their configure step (nodes.localizer_base), and
benchmarks/gpu_smoke.py measures a first query with and without it (its report gives the numbers). The
first query of a fresh Localizer pays the render backend's set-up (numba's import and kernel load on the CPU;
gsplat's module load, a JIT build of minutes the first time on a machine, on CUDA) and the first passes of the
feature network.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.render.rasterizer import choose_backend, render

WARM_UP_GAUSSIANS = 256
WARM_UP_CAMERA = (520.0, 520.0, 320.0, 240.0, 640, 480)  # fx, fy, cx, cy, width, height when the map has none


def warm_up_localizer(localizer) -> str:
    """Pay, at configure time, what a localizer's first image would otherwise pay: the render backend's set-up
    (gsplat's check, with its JIT build the first time on a machine; numba's kernels), one feature + colour +
    depth render at the map's fine grid on the localizer's device, and one XFeat extraction of an image of the
    map's training camera size (the first convolution passes of a network are slow: allocator, oneDNN/cuDNN
    kernel choice). Raises what they raise (a configured backend that cannot run: RasterizerError). Returns a
    log line with the backend chosen (and why) and the times."""
    dev = localizer.device
    t0 = time.perf_counter()
    choice = choose_backend(localizer.config.render_backend, needs_grad=False, device=dev)
    if choice.name == "numba":
        from hi2gsloc_ros.render.backend_numba import warm_up

        warm_up()
    camera = localizer.training_camera or PinholeCamera(*WARM_UP_CAMERA)
    fine = localizer.extractor.fine_camera(camera)
    g = torch.Generator().manual_seed(0)
    n = WARM_UP_GAUSSIANS
    # A patch of Gaussians 10 focal-length units in front of the camera, spread over the view.
    xy = (torch.rand(n, 2, generator=g) - 0.5) * torch.tensor([fine.width / fine.fx, fine.height / fine.fy]) * 10.0
    means = torch.cat([xy, torch.full((n, 1), 10.0)], dim=1)
    with torch.no_grad():
        render(means.to(dev), torch.randn(n, 4, generator=g).to(dev), torch.full((n, 3), 0.2).to(dev),
               torch.full((n,), 0.5).to(dev), camera=fine, viewmat=torch.eye(4).to(dev),
               colors=torch.rand(n, 3, generator=g).to(dev),
               features=torch.randn(n, localizer.extractor.dim, generator=g).to(dev), depth=True,
               backend=choice.name)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
    render_ms = (time.perf_counter() - t0) * 1e3
    t1 = time.perf_counter()
    image = np.random.default_rng(0).integers(0, 256, (camera.height, camera.width, 3), dtype=np.uint8)
    feats, _, why, _ = localizer.extract(image, camera)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    features_ms = (time.perf_counter() - t1) * 1e3
    extracted = (f"features ({localizer.extractor.name}) at {camera.width}x{camera.height} in {features_ms:.0f} ms"
                 if feats is not None else f"feature extraction refused the warm-up image: {why}")
    return f"render backend {choice.describe()} ready in {render_ms:.0f} ms; {extracted}"
