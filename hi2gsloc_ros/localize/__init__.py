"""Layer 3 — localizing one image against a map, stage by stage (the data path, in order):

``features`` (dense XFeat maps, canonical heading) → ``detector`` (L-G.D keypoints) → ``sparse`` (landmark matching +
PnP, heading search) → ``dense`` (render features, coarse-to-fine ``matching``, PnP) → ``photometric`` (RGB flow
against the render) → ``gate`` (consistency gate, confidence, covariance). ``pnp`` is the shared RANSAC solver,
``result`` the result types, ``config`` the nested settings; ``pipeline.Localizer`` only chains the stages.
``tracking`` follows a Localizer's pose frame to frame; ``warm_up`` pays a Localizer's first-image costs (render
backend, XFeat) at start-up.

Imports ``geometry``, ``render`` and ``map``; never ``nodes``, ``mavlink`` or rclpy.
"""
