"""Layer 2 — the map: Gaussian clouds with PLY I/O (``gaussians``) and the map directory with its cells paged under
a memory budget (``store``). Imports ``geometry`` only.
"""
