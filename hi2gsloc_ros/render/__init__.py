"""Layer 1 — Gaussian rasterization: one entry point (``rasterizer.render`` / ``render_cloud``) over three backends.

``types`` holds the shared result types and blending constants; ``backend_torch`` (differentiable),
``backend_numba`` (forward-only CPU kernel) and ``backend_gsplat`` (CUDA) import only ``types`` and ``geometry``;
``rasterizer`` chooses a backend and imports them. No import of ``map`` or higher: a cloud is duck-typed.
"""
