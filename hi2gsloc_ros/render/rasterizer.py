"""Render a set of 3D Gaussians from a pinhole camera: RGB, N-channel features, expected depth, alpha,
per-Gaussian visibility and (optionally) the sparse per-pixel blending weights.

One entry point, ``render``; three backends with the same conventions (gsplat 1.5.3, METHOD.md §9):

- ``"cpu"`` (alias ``"torch"``): pure torch (``render.backend_torch``), differentiable with autograd, runs on the
  tensors' device.
- ``"numba"``: forward-only compiled tile kernel on the CPU (``render.backend_numba``), imported lazily; several
  times faster than "cpu", no autograd (asking it for a gradient raises).
- ``"gsplat"``: ``gsplat.rasterization`` on CUDA tensors (``render.backend_gsplat``), imported lazily; a render
  that asks for blend weights runs the torch backend on the same device (weights, visibility and alpha then come
  from one rasterizer).
- ``"auto"`` follows the tensors' device: on CUDA, gsplat when ``gsplat_status`` found it usable there (checked
  once: compiled module loads, a one-Gaussian render matches), else the torch backend on that device; on the
  CPU, numba when no gradient is needed (grad mode off, or no input requires grad) and numba imports, else cpu.
  CPU tensors never go to gsplat (``choose_backend`` gives the choice with its reason).

Conventions: ``viewmat`` is world-to-camera (``T_cam_world``) in OpenCV axes (x right, y down, z forward);
the camera is a ``PinholeCamera`` with its real principal point; the centre of pixel (u, v) is
(u + 0.5, v + 0.5). Depth is ``Σ w·z / Σ w`` (0 where the accumulated alpha is 0) with, per Gaussian, z = the
camera z where the pixel's ray meets the Gaussian's density maximum (``depth_mode="surface"``, the default: see
``surface_depth_channels``), or the camera z of its mean (``"centre"``: gsplat's "ED"). With frozen geometry, a
rendered channel is linear in the per-Gaussian values: ``out[p] = Σ_j w_pj f_j`` with the weights of
``BlendWeights`` (what feature fitting by least squares needs).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.render.types import BlendWeights, RasterizerError, RenderOutput, sh_to_rgb

__all__ = ["BackendChoice", "BlendWeights", "GsplatStatus", "RasterizerError", "RenderOutput", "choose_backend",
           "gsplat_available", "gsplat_status", "numba_available", "render", "render_cloud", "resolve_backend",
           "sh_to_rgb"]

log = logging.getLogger(__name__)

_BACKENDS = ("auto", "cpu", "torch", "gsplat", "numba")
_MODES = ("classic", "antialiased")
_DEPTH_MODES = ("surface", "centre")
# The surface depth's slope (depth change per unit of normalised image coordinate, in units of the Gaussian's own
# depth) is clamped here: 3 = a surface seen 72° off its normal. A disc seen edge-on has an unbounded slope and
# covers next to no pixel; unclamped, its few pixels would get depths far off the surface.
SURFACE_SLOPE_MAX = 3.0


@dataclass(frozen=True)
class GsplatStatus:
    """Whether gsplat can render on one CUDA device (``check_gsplat`` of ``render.backend_gsplat``, run once)."""

    usable: bool
    reason: str  # why not; or, when usable, what was checked
    diagnostic: dict  # versions (torch, its CUDA, gsplat), device name and capability, module-load / test seconds


_GSPLAT: dict[str, GsplatStatus] = {}
_GSPLAT_LOCK = threading.Lock()  # nodes configure on executor threads: one check per device, not one per node


def _cuda_device(device: torch.device | str) -> torch.device:
    d = torch.device(device)
    if d.type == "cuda" and d.index is None and torch.cuda.is_available():
        d = torch.device("cuda", torch.cuda.current_device())
    return d


def gsplat_status(device: torch.device | str = "cuda") -> GsplatStatus:
    """Can gsplat render on ``device``? Checked once per device (gsplat imports, is in the tested range, its
    compiled module loads or builds, and a one-Gaussian render on the device matches the torch backend) and
    cached; the first check logs one line with the reason. A JIT build of gsplat's module happens here."""
    d = _cuda_device(device)
    key = str(d)
    with _GSPLAT_LOCK:
        st = _GSPLAT.get(key)
        if st is None:
            from hi2gsloc_ros.render.backend_gsplat import check_gsplat

            usable, reason, diag = check_gsplat(d)
            st = _GSPLAT[key] = GsplatStatus(usable, reason, diag)
            if usable:
                log.info("render backend gsplat usable: %s", reason)
            elif d.type == "cuda":
                log.warning("render backend gsplat not usable on %s, the torch backend renders there: %s", key,
                            reason)
    return st


def gsplat_available(device: torch.device | str = "cuda") -> bool:
    """True when gsplat can render on ``device`` (``gsplat_status(device).usable``)."""
    return gsplat_status(device).usable


_NUMBA_OK: bool | None = None


def numba_available() -> bool:
    """True when the numba backend can run here (``render.backend_numba`` imports, i.e. numba is installed).
    Importing it does not compile anything; the kernels compile on first use, or load from numba's cache."""
    global _NUMBA_OK
    if _NUMBA_OK is None:
        try:
            from hi2gsloc_ros.render import backend_numba as rasterizer_numba  # noqa: F401
        except Exception:  # ImportError, or a numba / llvmlite build that does not fit this numpy
            _NUMBA_OK = False
        else:
            _NUMBA_OK = True
    return _NUMBA_OK


@dataclass(frozen=True)
class BackendChoice:
    """The backend a render uses: name "cpu" | "numba" | "gsplat", the torch device it runs on, and why."""

    name: str
    device: str
    reason: str

    def describe(self) -> str:
        return f"{self.name!r} on {self.device} ({self.reason})"


def _check_backend_name(backend: str) -> None:
    if backend not in _BACKENDS:
        raise RasterizerError(f"backend must be one of {_BACKENDS}, got {backend!r}")


def choose_backend(backend: str, *, needs_grad: bool = True, device: torch.device | str | None = None
                   ) -> BackendChoice:
    """The backend ``render`` uses for tensors on ``device`` (None: the CPU), with the reason.

    "auto" follows the device: on a CUDA device gsplat when ``gsplat_status`` says it is usable, else the torch
    backend on that device; on the CPU numba when no gradient is needed (``needs_grad`` False) and numba imports,
    else the torch backend. CPU tensors never go to gsplat. An explicit "gsplat" that cannot run raises
    ``RasterizerError`` with the reason."""
    _check_backend_name(backend)
    d = _cuda_device("cpu" if device is None else device)
    where = str(d)
    if backend in ("cpu", "torch"):
        return BackendChoice("cpu", where, f"backend {backend!r} asked for")
    if backend == "numba":
        return BackendChoice("numba", where, "backend 'numba' asked for")
    if backend == "gsplat":
        if d.type != "cuda":
            raise RasterizerError(f"backend 'gsplat' renders CUDA tensors, the tensors are on {where} (move them "
                                  f"to a CUDA device, or use backend 'auto' or 'cpu')")
        st = gsplat_status(d)
        if not st.usable:
            raise RasterizerError(f"backend 'gsplat' cannot run: {st.reason}")
        return BackendChoice("gsplat", where, "backend 'gsplat' asked for; " + st.reason)
    if d.type == "cuda":
        st = gsplat_status(d)
        if st.usable:
            return BackendChoice("gsplat", where, "auto: tensors on CUDA; " + st.reason)
        return BackendChoice("cpu", where, "auto: tensors on CUDA, gsplat not usable: " + st.reason)
    if d.type != "cpu":
        return BackendChoice("cpu", where, f"auto: tensors on {d.type}, only the torch backend runs there")
    if needs_grad:
        return BackendChoice("cpu", where, "auto: tensors on the CPU, a gradient may be needed (numba is "
                                           "forward-only)")
    if numba_available():
        return BackendChoice("numba", where, "auto: tensors on the CPU, no gradient needed")
    return BackendChoice("cpu", where, "auto: tensors on the CPU, numba does not import")


def resolve_backend(backend: str, *, needs_grad: bool = True, device: torch.device | str | None = None) -> str:
    """``choose_backend(...).name``: "cpu", "gsplat" or "numba"."""
    return choose_backend(backend, needs_grad=needs_grad, device=device).name


def _as_tensor(name: str, x: Any, device, dtype) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        # a read-only array (a map cell's cached arrays are) is copied: torch has no read-only tensors
        x = torch.from_numpy(np.ascontiguousarray(x) if x.flags.writeable else np.array(x))
    elif not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(x)
        except Exception as exc:
            raise RasterizerError(f"{name} must be a tensor or array, got {type(x).__name__}") from exc
    if not (x.is_floating_point()):
        raise RasterizerError(f"{name} must be floating point, got dtype {x.dtype}")
    if device is not None and x.device != device:
        x = x.to(device)
    if dtype is not None and x.dtype != dtype:
        x = x.to(dtype)
    return x


def _check_shape(name: str, x: torch.Tensor, shape: tuple) -> None:
    ok = x.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, x.shape))
    if not ok:
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise RasterizerError(f"{name} must have shape {want}, got {list(x.shape)}")


def _check_finite(name: str, x: torch.Tensor) -> None:
    # One reduction instead of isfinite's three passes: any NaN/inf makes the sum non-finite; only then (or on an
    # overflowing sum of huge finite values) is the exact count taken. In the input's own dtype: a float64 sum of
    # float32 [150k, 64] features took 44 ms, the float32 sum 0.5 ms.
    if x.numel() and not math.isfinite(float(x.detach().sum())):
        bad = int((~torch.isfinite(x.detach())).sum())
        if bad:
            raise RasterizerError(f"{name} contains {bad} NaN/inf values")


def surface_depth_channels(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                           viewmat: torch.Tensor) -> torch.Tensor:
    """Each Gaussian's depth along the pixel rays, linear in the normalised image coordinates
    (x, y) = ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy): z(x, y) = c + gx·x + gy·y. means [N, 3], quats [N, 4],
    scales [N, 3] (activated), viewmat [4, 4] -> [N, 3] (c, gx, gy); differentiable.

    The ray r = (x, y, 1) meets the density maximum of a Gaussian (mean μ, A = Σ⁻¹, camera frame) at camera z
    t(r) = rᵀAμ / rᵀAr; at the ray through the mean, r₀ = μ / μz, t = μz and ∂t/∂(x, y) = -μz² (Aμ)_xy / μᵀAμ.
    For a flat Gaussian that is the plane of its disc. Why: blending the depths of the means puts a surface of
    overlapping discs seen at an angle nearer the camera than it is (the nearer discs are in front and blend
    first): by 0.33 disc spacings at 29° off the normal and 0.76 at 46° (flat discs σ 0.6 spacing, opacity 0.95,
    measured with this rasterizer), a bias every pose lifted from the depth inherits. With the surface depth the
    same renders are within 0.01 spacings of the true plane."""
    from hi2gsloc_ros.render.backend_torch import quat_to_rotmat

    # Elementwise products only: batched 3x3 matmuls (einsum, bmm) over ~10^5 Gaussians cost 10x more on the CPU,
    # and far more on a node's worker thread (measured: +300 ms per tracking step).
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    m = means @ R.T + t  # [N, 3] camera frame
    Rq = quat_to_rotmat(quats)  # [N, 3, 3] world <- Gaussian; Σ_cam = M diag(s²) Mᵀ with M = R Rq
    d = means - (-(R.T @ t))  # μ - camera centre = Rᵀ m (world frame)
    b = (Rq * d[:, :, None]).sum(1) / scales  # diag(1/s) Mᵀ m = diag(1/s) Rqᵀ Rᵀ m
    q = (b * b).sum(-1).clamp(min=1e-30)  # mᵀAm, A = M diag(1/s²) Mᵀ
    w = (Rq * (b / scales)[:, None, :]).sum(2)  # Rq diag(1/s²) Mᵀ m (world frame); A m = R w
    a_xy = w @ R[:2].T  # [N, 2]: (A m)_x, (A m)_y
    mz = m[:, 2].clamp(min=1e-6)  # Gaussians behind the camera are culled by every backend; keep them finite
    g = -(mz * mz)[:, None] * a_xy / q[:, None]
    lim = (SURFACE_SLOPE_MAX * mz)[:, None]
    g = torch.maximum(torch.minimum(g, lim), -lim)
    c = m[:, 2] - (g[:, 0] * m[:, 0] + g[:, 1] * m[:, 1]) / mz
    return torch.stack([c, g[:, 0], g[:, 1]], dim=1)


def _with_surface_depth(out: RenderOutput, camera: PinholeCamera, num_features: int | None) -> RenderOutput:
    """The render of ``surface_depth_channels`` appended to the features -> depth; the features without them."""
    assert out.features is not None
    lin = out.features[..., -3:]
    dev, dtype = lin.device, lin.dtype
    x = (torch.arange(int(camera.width), device=dev, dtype=dtype) + 0.5 - float(camera.cx)) / float(camera.fx)
    y = (torch.arange(int(camera.height), device=dev, dtype=dtype) + 0.5 - float(camera.cy)) / float(camera.fy)
    z_sum = lin[..., 0] + x[None, :] * lin[..., 1] + y[:, None] * lin[..., 2]
    depth = z_sum / torch.clamp(out.alpha, min=1e-10)  # as gsplat's "ED": 0 where nothing was blended
    feats = None if num_features is None else out.features[..., :num_features]
    return dataclasses.replace(out, features=feats, depth=depth)


def render(
    means,
    quats,
    scales,
    opacities,
    *,
    camera: PinholeCamera,
    viewmat,
    colors=None,
    features=None,
    depth: bool = True,
    depth_mode: str = "surface",
    visibility: bool = False,
    blend_weights: bool = False,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    rasterize_mode: str = "classic",
    background=None,
    backend: str = "auto",
) -> RenderOutput:
    """Render Gaussians from one camera.

    means [N, 3] world, quats [N, 4] (w, x, y, z; normalised inside), scales [N, 3] (activated, > 0),
    opacities [N] (activated, in [0, 1]), colors [N, 3] | None, features [N, D] | None (float16 is upcast),
    viewmat [4, 4] world-to-camera (torch or numpy). Everything is converted to the dtype and device of
    ``means`` (float32 or float64).

    Returns ``RenderOutput`` with rgb [H, W, 3] (+ (1 - alpha)·background when given), features [H, W, D],
    depth [H, W] (expected camera z, 0 where alpha is 0; ``depth_mode`` "surface" or "centre", see the module
    docstring), alpha [H, W], visible [N] bool and
    ``BlendWeights`` as requested. Empty sets and sets entirely behind the camera give zero images.
    Raises ``RasterizerError`` naming the bad input.
    """
    if not isinstance(camera, PinholeCamera):
        raise RasterizerError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
    if rasterize_mode not in _MODES:
        raise RasterizerError(f"rasterize_mode must be one of {_MODES}, got {rasterize_mode!r}")
    if depth_mode not in _DEPTH_MODES:
        raise RasterizerError(f"depth_mode must be one of {_DEPTH_MODES}, got {depth_mode!r}")
    if not (math.isfinite(near_plane) and near_plane > 0):
        raise RasterizerError(f"near_plane must be finite and > 0, got {near_plane}")
    if not (far_plane > near_plane):
        raise RasterizerError(f"far_plane must be > near_plane, got far_plane={far_plane} near_plane={near_plane}")
    if not (math.isfinite(eps2d) and eps2d >= 0):
        raise RasterizerError(f"eps2d must be finite and >= 0, got {eps2d}")
    _check_backend_name(backend)  # "auto" is decided below, once the inputs' device is known

    means = _as_tensor("means", means, None, None)
    if means.dtype not in (torch.float32, torch.float64):
        means = means.float()
    device, dtype = means.device, means.dtype
    quats = _as_tensor("quats", quats, device, dtype)
    scales = _as_tensor("scales", scales, device, dtype)
    opacities = _as_tensor("opacities", opacities, device, dtype)
    viewmat = _as_tensor("viewmat", viewmat, device, dtype)
    _check_shape("means", means, (None, 3))
    n = means.shape[0]
    _check_shape("quats", quats, (n, 4))
    _check_shape("scales", scales, (n, 3))
    _check_shape("opacities", opacities, (n,))
    _check_shape("viewmat", viewmat, (4, 4))
    for name, x in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities),
                    ("viewmat", viewmat)):
        _check_finite(name, x)
    if n and bool((scales <= 0).any()):
        raise RasterizerError(f"scales must be > 0 (activated), found {int((scales <= 0).sum())} entries <= 0")
    if n and bool(((opacities < 0) | (opacities > 1)).any()):
        raise RasterizerError("opacities must be activated values in [0, 1]")
    if n and bool((quats.detach().norm(dim=-1) == 0).any()):
        raise RasterizerError("quats contains zero-norm rows")
    vm = viewmat.detach().double().cpu()
    if not torch.allclose(vm[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise RasterizerError(f"viewmat bottom row must be [0, 0, 0, 1], got {vm[3].tolist()}")
    if not torch.allclose(vm[:3, :3] @ vm[:3, :3].T, torch.eye(3, dtype=torch.float64), atol=1e-4):
        raise RasterizerError("viewmat rotation block is not orthonormal")
    if colors is not None:
        colors = _as_tensor("colors", colors, device, dtype)
        _check_shape("colors", colors, (n, 3))
        _check_finite("colors", colors)
    if features is not None:
        features = _as_tensor("features", features, device, dtype)
        _check_shape("features", features, (n, None))
        _check_finite("features", features)
    if background is not None:
        if colors is None:
            raise RasterizerError("background is only used with colors; colors is None")
        background = _as_tensor("background", background, device, dtype).reshape(-1)
        _check_shape("background", background, (3,))
        _check_finite("background", background)

    inputs = [x for x in (means, quats, scales, opacities, viewmat, colors, features, background) if x is not None]
    needs_grad = torch.is_grad_enabled() and any(x.requires_grad for x in inputs)
    backend = choose_backend(backend, needs_grad=needs_grad, device=device).name
    if backend == "numba":
        if needs_grad:
            raise RasterizerError("backend 'numba' is forward-only, but an input requires grad (use backend 'cpu' "
                                  "or 'auto', or render under torch.no_grad())")
        if not numba_available():
            raise RasterizerError("backend 'numba' needs the numba package, which does not import here")
    # The surface depth is rendered as three more feature channels (any backend blends them like features)
    surface = depth and depth_mode == "surface"
    num_features = None if features is None else int(features.shape[1])
    if surface:
        if backend == "numba":  # CPU, no gradient: one compiled pass instead of ~20 torch ops over N
            from hi2gsloc_ros.render.backend_numba import surface_channels_numba

            channels = surface_channels_numba(means, quats, scales, viewmat, SURFACE_SLOPE_MAX)
        else:
            channels = surface_depth_channels(means, quats, scales, viewmat)
        features = channels if features is None else torch.cat([features, channels], dim=1)
    kwargs = dict(
        camera=camera, viewmat=viewmat, colors=colors, features=features, depth=depth and not surface,
        visibility=visibility, blend_weights=blend_weights, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
        antialiased=rasterize_mode == "antialiased", background=background,
    )
    if backend == "gsplat" and not blend_weights:
        from hi2gsloc_ros.render.backend_gsplat import render_gsplat

        kwargs.pop("blend_weights")
        out = render_gsplat(means, quats, scales, opacities, **kwargs)
    elif backend == "numba":
        from hi2gsloc_ros.render.backend_numba import render_numba

        out = render_numba(means, quats, scales, opacities, **kwargs)
    else:
        out = _render_cpu(means, quats, scales, opacities, **kwargs)
    return _with_surface_depth(out, camera, num_features) if surface else out


def _render_cpu(means, quats, scales, opacities, *, camera, viewmat, colors, features, depth, visibility,
                blend_weights, near_plane, far_plane, eps2d, antialiased, background) -> RenderOutput:
    from hi2gsloc_ros.render.backend_torch import render_torch

    H, W = int(camera.height), int(camera.width)
    blocks = [x for x in (colors, features) if x is not None]
    r = render_torch(
        means, quats, scales, opacities, viewmat, blocks,
        fx=float(camera.fx), fy=float(camera.fy), cx=float(camera.cx), cy=float(camera.cy), width=W, height=H,
        depth=depth, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, antialiased=antialiased,
    )
    alpha = r.alpha.reshape(H, W)
    images = list(r.images)
    rgb: torch.Tensor | None = None
    feats: torch.Tensor | None = None
    if colors is not None:
        rgb = images.pop(0).reshape(H, W, 3)
        if background is not None:
            rgb = rgb + (1.0 - alpha)[..., None] * background
    if features is not None:
        feats = images.pop(0).reshape(H, W, features.shape[1])
    depth_img = None
    if depth:
        assert r.depth_sum is not None  # render_torch returns it whenever depth is asked for
        # gsplat "ED": Σ w z / max(Σ w, 1e-10), which is 0 where nothing was blended.
        depth_img = (r.depth_sum / torch.clamp(r.alpha, min=1e-10)).reshape(H, W)
    visible = weights = None
    if visibility or blend_weights:
        with torch.no_grad():
            pos = r.pair_weight.detach() > 0
            if visibility:
                visible = torch.zeros(means.shape[0], dtype=torch.bool, device=means.device)
                visible[r.gauss_ids[r.pair_gauss[pos].long()]] = True
            if blend_weights:
                weights = BlendWeights(
                    pixel=r.pair_pixel[pos].long(),
                    gaussian=r.gauss_ids[r.pair_gauss[pos].long()],
                    weight=r.pair_weight.detach()[pos].float(),
                    height=H,
                    width=W,
                )
    return RenderOutput(rgb=rgb, features=feats, depth=depth_img, alpha=alpha, visible=visible, weights=weights)


def render_cloud(
    cloud,
    camera: PinholeCamera,
    T_cam_world,
    *,
    with_rgb: bool = True,
    with_features: bool = True,
    sh_degree: int | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    **kw,
) -> RenderOutput:
    """Render a GaussianCloud-like object (numpy attributes means [N,3], quats [N,4], log_scales [N,3],
    opacity_logits [N], sh [N,K,3], features [N,D] | None) from ``T_cam_world`` [4, 4].

    Colours come from the SH coefficients up to ``sh_degree`` (default: all the cloud has), view-dependent for
    degree > 0; degree 0 is ``0.5 + C0·dc`` clamped at 0. ``kw`` goes to ``render`` (depth, visibility,
    depth_mode, blend_weights, near_plane, far_plane, eps2d, rasterize_mode, background, backend).
    """
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        if not hasattr(cloud, name):
            raise RasterizerError(f"cloud has no attribute {name!r}")

    def t(name, x):
        return _as_tensor(name, x, torch.device(device), dtype)

    means = t("means", cloud.means)
    logits = t("opacity_logits", cloud.opacity_logits)
    log_scales = t("log_scales", cloud.log_scales)
    _check_finite("log_scales", log_scales)
    colors = None
    if with_rgb:
        sh = t("sh", cloud.sh)
        if sh.dim() != 3 or sh.shape[2] != 3 or sh.shape[0] != means.shape[0]:
            raise RasterizerError(f"sh must have shape [N, K, 3] with N={means.shape[0]}, got {list(sh.shape)}")
        full = int(round(math.sqrt(sh.shape[1]))) - 1
        degree = full if sh_degree is None else min(int(sh_degree), full)
        dirs = None
        if degree > 0:
            T = np.asarray(T_cam_world, dtype=np.float64)
            centre = -T[:3, :3].T @ T[:3, 3]
            dirs = means - torch.as_tensor(centre, dtype=dtype, device=means.device)
        colors = sh_to_rgb(sh, dirs, degree)
    features = None
    if with_features and getattr(cloud, "features", None) is not None:
        features = t("features", np.asarray(cloud.features, dtype=np.float32))
    return render(
        means, t("quats", cloud.quats), torch.exp(log_scales), torch.sigmoid(logits),
        camera=camera, viewmat=T_cam_world, colors=colors, features=features, **kw,
    )
