"""gsplat (CUDA) backend of ``render.rasterizer.render``; imported only when that backend is chosen.

Same conventions as the CPU backend (``render.backend_torch``); inputs are validated by ``render``.

- Colours and features go in separate ``gsplat.rasterization`` calls, features 32 channels per call (gsplat
  pads other channel counts and renders 32 at a time anyway); the first call of the image uses render mode
  "RGB+ED" (expected camera-z depth as the last channel) when depth is asked for, the others "RGB".
- The background is added here as ``(1 - alpha)·bg`` (what gsplat does inside), so no channel padding of
  backgrounds is involved.
- Visibility ("blending weight > 0 at some pixel") is not reported by gsplat directly. Radii > 0 only says
  the Gaussian's box meets the image, and the ``means2d`` gradient trick of METHOD.md §2 misses Gaussians whose
  gradient vanishes by symmetry or clamping. We render one extra channel of ones and backpropagate its sum:
  the gradient w.r.t. Gaussian j's value is exactly Σ_p w_pj (a sum of non-negative terms), so
  ``grad > 0`` is the weight > 0 set, with no cancellation.
- Blend weights (the sparse per-pair list) are not exposed by gsplat either; when asked for, the pure-torch
  backend is run on the same CUDA device for them (same semantics, see the parity test).
- Outputs are returned on the device of the inputs (moved back from CUDA when the inputs were on the CPU).
"""

from __future__ import annotations

import torch

GSPLAT_CHANNEL_CHUNK = 32


def target_device(dev_in: torch.device) -> torch.device:
    """Where gsplat runs: the inputs' CUDA device, or the default CUDA device for CPU inputs."""
    return dev_in if dev_in.type == "cuda" else torch.device("cuda")


def render_gsplat(means, quats, scales, opacities, *, camera, viewmat, colors, features, depth, visibility,
                  blend_weights, near_plane, far_plane, eps2d, antialiased, background):
    import gsplat  # lazily: the import compiles or loads CUDA kernels

    from hi2gsloc_ros.render.backend_torch import render_torch
    from hi2gsloc_ros.render.types import BlendWeights, RenderOutput

    dev_in = means.device
    dev = target_device(dev_in)

    def cuda32(x):
        return None if x is None else x.to(device=dev, dtype=torch.float32)

    m, q, s, o = cuda32(means), cuda32(quats), cuda32(scales), cuda32(opacities)
    H, W = int(camera.height), int(camera.width)
    common = dict(
        viewmats=cuda32(viewmat)[None],
        Ks=torch.tensor(camera.K, dtype=torch.float32, device=dev)[None],
        width=W,
        height=H,
        near_plane=float(near_plane),
        far_plane=float(far_plane),
        eps2d=float(eps2d),
        rasterize_mode="antialiased" if antialiased else "classic",
        packed=False,
        tile_size=16,
    )

    def raster(values, with_depth):
        render, alphas, _meta = gsplat.rasterization(
            m, q, s, o, values, render_mode="RGB+ED" if with_depth else "RGB", **common
        )
        return render[0], alphas[0, ..., 0]  # [H, W, X], [H, W]

    rgb = feats = depth_img = alpha = None
    need_depth = depth
    if colors is not None:
        out, alpha = raster(cuda32(colors), need_depth)
        rgb = out[..., :3]
        if need_depth:
            depth_img, need_depth = out[..., 3], False
    if features is not None:
        f = cuda32(features)
        parts = []
        for i in range(0, f.shape[1], GSPLAT_CHANNEL_CHUNK):
            chunk = f[:, i:i + GSPLAT_CHANNEL_CHUNK]
            out, a = raster(chunk, need_depth)
            if need_depth:
                depth_img, need_depth = out[..., chunk.shape[1]], False
            parts.append(out[..., :chunk.shape[1]])
            if alpha is None:
                alpha = a
        feats = torch.cat(parts, dim=-1) if parts else f.new_zeros((H, W, 0))
    if alpha is None or need_depth:
        # Nothing to blend but alpha and/or depth: one channel of ones carries them.
        out, a = raster(torch.ones_like(o)[:, None], need_depth)
        alpha = a if alpha is None else alpha
        if need_depth:
            depth_img = out[..., 1]
    if rgb is not None and background is not None:
        rgb = rgb + (1.0 - alpha)[..., None] * cuda32(background)

    visible = None
    if visibility:
        with torch.enable_grad():
            probe = torch.ones((m.shape[0], 1), dtype=torch.float32, device=dev, requires_grad=True)
            out, _, _ = gsplat.rasterization(
                m.detach(), q.detach(), s.detach(), o.detach(), probe, render_mode="RGB", **common
            )
            (grad,) = torch.autograd.grad(out.sum(), probe, allow_unused=True)
        visible = (grad[:, 0] > 0) if grad is not None else torch.zeros(m.shape[0], dtype=torch.bool, device=dev)

    weights = None
    if blend_weights:
        with torch.no_grad():
            r = render_torch(
                m, q, s, o, cuda32(viewmat), [],
                fx=float(camera.fx), fy=float(camera.fy), cx=float(camera.cx), cy=float(camera.cy),
                width=W, height=H, depth=False, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
                antialiased=antialiased,
            )
            pos = r.pair_weight > 0
            weights = BlendWeights(
                pixel=r.pair_pixel[pos].long().to(dev_in),
                gaussian=r.gauss_ids[r.pair_gauss[pos].long()].to(dev_in),
                weight=r.pair_weight[pos].float().to(dev_in),
                height=H,
                width=W,
            )

    def back(x):
        return None if x is None else x.to(device=dev_in, dtype=means.dtype if x.is_floating_point() else x.dtype)

    return RenderOutput(rgb=back(rgb), features=back(feats), depth=back(depth_img), alpha=back(alpha),
                        visible=back(visible), weights=weights)
