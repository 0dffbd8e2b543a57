"""Layer 0 — cameras and rigid transforms: pinhole and distorted camera models, SE(3) helpers, geodesy.

Imports nothing from the package (numpy, torch, OpenCV only). Everything above builds on it.
"""
