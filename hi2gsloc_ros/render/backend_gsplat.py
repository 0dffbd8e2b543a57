"""gsplat (CUDA) backend of ``render.rasterizer.render``; imported only when that backend is asked about.

Two things live here: ``check_gsplat`` (can gsplat render on this device at all?) and ``render_gsplat``.

``check_gsplat`` is what ``rasterizer.choose_backend`` runs once per CUDA device. ``import gsplat`` alone proves
nothing: gsplat 1.5 loads its compiled part (``gsplat.cuda._backend._C``) on first use, JIT-compiles it there for
minutes when no prebuilt module exists, and leaves it ``None`` when no CUDA compiler is found, after which every
render fails with ``'NoneType' object has no attribute ...``. So the check imports gsplat, checks the version
against the tested range, loads (or builds) the compiled module, and renders one Gaussian on the device, compared
with the pure-torch backend. Any failure is a reason string, never an exception.

``render_gsplat`` conventions are those of the CPU backend (``render.backend_torch``); inputs are validated and
are on a CUDA device (``render`` guarantees both, so CPU tensors never reach gsplat):

- One ``gsplat.rasterization`` call per render: colours, features, the visibility probe (below) and, with render
  mode "RGB+ED", the expected camera-z depth all go in as channels of one value tensor, so there is one
  projection, one tile intersection and one sort; gsplat then rasterizes the channels 32 at a time itself.
- The background is added here as ``(1 - alpha)·bg`` (what gsplat does inside), so no channel padding of
  backgrounds is involved.
- Visibility ("blending weight > 0 at some pixel") is not reported by gsplat directly. Radii > 0 only says
  the Gaussian's box meets the image, and the ``means2d`` gradient trick of METHOD.md §2 misses Gaussians whose
  gradient vanishes by symmetry or clamping. One extra channel of ones rides along and its sum is
  backpropagated to those ones alone: the gradient w.r.t. Gaussian j's value is exactly Σ_p w_pj (a sum of
  non-negative terms), so ``grad > 0`` is the weight > 0 set, with no cancellation.
- Blend weights (the sparse per-pair list) are not exposed by gsplat; ``render`` sends a render that asks for
  them to the pure-torch backend on the same device, so weights, visibility and alpha come from one rasterizer.
- float32 inside (gsplat's only dtype); outputs are cast back to the dtype of ``means``.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import torch

from hi2gsloc_ros.render.types import RenderOutput

TESTED_VERSIONS = ((1, 5), (1, 6))  # [lower, upper): setup.py's cuda extra says the same (gsplat>=1.5,<1.6)
CHANNEL_CHUNK = 32  # gsplat's default channel_chunk: channels rasterized per kernel launch after one projection
TEST_RENDER_ATOL = 1e-4  # one Gaussian, float32 both sides: sums of a handful of terms


def _version_tuple(version: str) -> tuple[int, int]:
    parts = (version.split("+")[0].split(".") + ["0", "0"])[:2]
    return int(parts[0]), int("".join(c for c in parts[1] if c.isdigit()) or 0)


def cuda_device_problem(device: torch.device) -> str:
    """'' when ``device`` is a CUDA device that torch can use, else why not."""
    if device.type != "cuda":
        return f"gsplat renders on CUDA devices only, the tensors are on {device}"
    if not torch.cuda.is_available():
        return (f"torch {torch.__version__} sees no CUDA device (built for CUDA {torch.version.cuda or 'none'}: "
                f"a CPU-only torch, or no driver)")
    index = 0 if device.index is None else device.index
    if index >= torch.cuda.device_count():
        return f"{device} does not exist ({torch.cuda.device_count()} CUDA device(s))"
    return ""


def check_gsplat(device: torch.device) -> tuple[bool, str, dict[str, Any]]:
    """(usable, reason, diagnostic) for gsplat on ``device``. reason says why not, or what was checked when usable;
    diagnostic holds versions and timings (for logs and /diagnostics). Never raises."""
    diag: dict[str, Any] = {"device": str(device), "torch": torch.__version__, "torch_cuda": torch.version.cuda}
    try:
        import gsplat
    except Exception as e:  # noqa: BLE001 - ImportError, or a broken install raising anything at import
        return False, (f"gsplat does not import ({type(e).__name__}: {e}); install it with "
                       f"pip install 'gsplat>=1.5,<1.6'"), diag
    version = str(getattr(gsplat, "__version__", "unknown"))
    diag["gsplat"] = version
    try:
        vt = _version_tuple(version)
    except ValueError:
        return False, f"gsplat version {version!r} cannot be read; the tested range is >=1.5,<1.6", diag
    if not TESTED_VERSIONS[0] <= vt < TESTED_VERSIONS[1]:
        return False, (f"gsplat {version} is outside the tested range >=1.5,<1.6 (1.6 changed rasterization()); "
                       f"install pip install 'gsplat>=1.5,<1.6'"), diag
    t0 = time.perf_counter()
    try:
        # Loads the prebuilt module, or JIT-compiles it with nvcc (minutes the first time, cached afterwards).
        from gsplat.cuda._backend import _C
    except Exception as e:  # noqa: BLE001 - a failed JIT build raises whatever the compiler driver raised
        diag["module_load_s"] = round(time.perf_counter() - t0, 3)
        return False, f"gsplat {version}: building or loading its CUDA module failed: {type(e).__name__}: {e}", diag
    diag["module_load_s"] = round(time.perf_counter() - t0, 3)
    if _C is None:
        return False, (f"gsplat {version} has no compiled CUDA module: no prebuilt one, and it found no CUDA "
                       f"toolkit (nvcc) to build one (set CUDA_HOME, or install a gsplat wheel built for this "
                       f"torch/CUDA)"), diag
    problem = cuda_device_problem(device)
    if problem:
        return False, f"gsplat {version}: {problem}", diag
    if device.type == "cuda":
        diag["device_name"] = torch.cuda.get_device_name(device)
        major, minor = torch.cuda.get_device_capability(device)
        diag["capability"] = f"sm_{major}{minor}"
    t0 = time.perf_counter()
    try:
        error = _test_render(gsplat, device)
    except Exception as e:  # noqa: BLE001 - e.g. "no kernel image is available for execution on the device"
        error = f"{type(e).__name__}: {e}"
    diag["test_render_s"] = round(time.perf_counter() - t0, 3)
    if error:
        return False, f"gsplat {version}: the one-Gaussian test render on {device} failed: {error}", diag
    where = f"{diag.get('device_name', device)} ({diag.get('capability', '?')})"
    return True, (f"gsplat {version} on {device} = {where}, CUDA {torch.version.cuda}: module loaded in "
                  f"{diag['module_load_s']:.1f} s, one-Gaussian test render matches the torch backend"), diag


def _test_render(gsplat, device: torch.device) -> str:
    """Render one Gaussian (RGB + expected depth) on ``device`` with gsplat and with the torch backend; '' when
    they agree within TEST_RENDER_ATOL, else what differs."""
    from hi2gsloc_ros.render.backend_torch import render_torch

    def t(x):
        return torch.tensor(x, dtype=torch.float32, device=device)

    m, q, s, o = t([[0.05, -0.02, 2.0]]), t([[0.9, 0.1, 0.2, 0.3]]), t([[0.2, 0.1, 0.05]]), t([0.8])
    c = t([[0.2, 0.5, 0.9]])
    W, H, fx, fy, cx, cy = 16, 12, 20.0, 21.0, 8.0, 6.0
    out, alphas, _ = gsplat.rasterization(
        m, q, s, o, c, viewmats=torch.eye(4, device=device)[None], Ks=t([[fx, 0.0, cx], [0.0, fy, cy],
                                                                       [0.0, 0.0, 1.0]])[None],
        width=W, height=H, render_mode="RGB+ED", packed=False, rasterize_mode="classic")
    ref = render_torch(m, q, s, o, torch.eye(4, device=device), [c], fx=fx, fy=fy, cx=cx, cy=cy, width=W, height=H,
                       depth=True, near_plane=0.01, far_plane=1e10, eps2d=0.3, antialiased=False)
    assert ref.depth_sum is not None  # asked for above
    ref_alpha = ref.alpha.reshape(H, W)
    got = {"rgb": out[0, ..., :3], "alpha": alphas[0, ..., 0], "depth": out[0, ..., 3]}
    want = {"rgb": ref.images[0].reshape(H, W, 3), "alpha": ref_alpha,
            "depth": (ref.depth_sum / ref.alpha.clamp(min=1e-10)).reshape(H, W)}
    if float(ref_alpha.max()) < 0.5:
        return "the torch reference of the test render is empty (a bug in the test render)"
    for k in got:
        if got[k].shape != want[k].shape:
            return f"{k} has shape {list(got[k].shape)}, expected {list(want[k].shape)}"
        err = float((got[k].float() - want[k]).abs().max())
        if not err <= TEST_RENDER_ATOL:  # also catches NaN
            return f"{k} differs from the torch backend by {err:.3g} (> {TEST_RENDER_ATOL})"
    return ""


def render_gsplat(means, quats, scales, opacities, *, camera, viewmat, colors, features, depth, visibility,
                  near_plane, far_plane, eps2d, antialiased, background) -> RenderOutput:
    """means [N, 3], quats [N, 4], scales [N, 3], opacities [N], viewmat [4, 4], colors [N, 3] | None,
    features [N, D] | None, background [3] | None, all on one CUDA device (validated by ``render``) -> RenderOutput
    (rgb [H, W, 3], features [H, W, D], depth [H, W], alpha [H, W], visible [N] as asked; weights None)."""
    import gsplat

    dev, dtype = means.device, means.dtype
    n = int(means.shape[0])
    H, W = int(camera.height), int(camera.width)
    blocks = [x for x in (colors, features) if x is not None]
    widths = [int(x.shape[1]) for x in blocks]

    if n == 0:
        # Nothing to rasterize (gsplat's kernels are not asked to handle an empty set): zero images that are
        # still part of the autograd graph, so a training step on an empty view backpropagates zeros.
        zero = sum((x.sum() for x in (means, quats, scales, opacities, *blocks)), means.new_zeros(())) * 0.0
        imgs = [zero + means.new_zeros((H, W, w)) for w in widths]
        alpha = zero + means.new_zeros((H, W))
        rgb = imgs.pop(0) if colors is not None else None
        if rgb is not None and background is not None:
            rgb = rgb + background
        return RenderOutput(rgb=rgb, features=imgs.pop(0) if features is not None else None,
                            depth=alpha.clone() if depth else None, alpha=alpha,
                            visible=torch.zeros(0, dtype=torch.bool, device=dev) if visibility else None,
                            weights=None)

    def f32(x):
        return x.to(torch.float32)

    wants_grad = torch.is_grad_enabled() and any(
        x.requires_grad for x in (means, quats, scales, opacities, viewmat, *blocks) if x is not None)
    probe = torch.ones((n, 1), dtype=torch.float32, device=dev, requires_grad=True) if visibility else None
    values = [f32(x) for x in blocks]
    if probe is not None:
        values.append(probe)
    if not values:  # alpha and/or depth alone: one channel of ones carries them
        values.append(torch.ones((n, 1), dtype=torch.float32, device=dev))
    K = torch.tensor(camera.K, dtype=torch.float32, device=dev)
    # The probe needs a graph even under no_grad (a localizer's renders); the images are detached again below.
    with torch.enable_grad() if probe is not None else contextlib.nullcontext():
        out, alphas, _meta = gsplat.rasterization(
            f32(means), f32(quats), f32(scales), f32(opacities), torch.cat(values, dim=1),
            viewmats=f32(viewmat)[None], Ks=K[None], width=W, height=H, near_plane=float(near_plane),
            far_plane=float(far_plane), eps2d=float(eps2d), rasterize_mode="antialiased" if antialiased else "classic",
            packed=False, tile_size=16, channel_chunk=CHANNEL_CHUNK, render_mode="RGB+ED" if depth else "RGB",
        )
        img, alpha = out[0], alphas[0, ..., 0]  # [H, W, X], [H, W]
        visible = None
        if probe is not None:
            # Only the probe is differentiated (retain_graph: the caller may still backpropagate the images).
            (grad,) = torch.autograd.grad(img[..., sum(widths)].sum(), probe, retain_graph=wants_grad,
                                          allow_unused=True)
            visible = (grad[:, 0] > 0) if grad is not None else torch.zeros(n, dtype=torch.bool, device=dev)
            if not wants_grad:  # the graph was only the probe's
                img, alpha = img.detach(), alpha.detach()

    images, start = [], 0
    for w in widths:
        images.append(img[..., start:start + w].to(dtype))
        start += w
    rgb = images.pop(0) if colors is not None else None
    feats = images.pop(0) if features is not None else None
    alpha = alpha.to(dtype)
    if rgb is not None and background is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * background
    depth_img = img[..., -1].to(dtype) if depth else None
    return RenderOutput(rgb=rgb, features=feats, depth=depth_img, alpha=alpha, visible=visible, weights=None)

