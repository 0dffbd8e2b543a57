"""Deterministic, resolution-independent value noise.

The noise is a pure function of world coordinates and a seed (hashed integer lattice, smoothstep interpolation),
so the same point gets the same value whether it is evaluated while baking a texture, while ray casting a
query image at 2 cm per pixel, or while colouring a Gaussian. That is what makes detail at any GSD consistent
between the map inputs and the queries.
"""

from __future__ import annotations

import numpy as np


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice coordinates (int64 arrays, any shape) -> uniform values in [0, 1) (float32).

    uint32 arithmetic wraps modulo 2**32 by definition, which is exactly the integer hash we want."""
    with np.errstate(over="ignore"):
        x = ix.astype(np.uint32)
        y = iy.astype(np.uint32)
        h = x * np.uint32(374761393) + y * np.uint32(668265263) + np.uint32((seed * 2654435761) & 0xFFFFFFFF)
        h = (h ^ (h >> np.uint32(13))) * np.uint32(1274126177)
        h = h ^ (h >> np.uint32(16))
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def value_noise(x: np.ndarray, y: np.ndarray, wavelength: float, seed: int) -> np.ndarray:
    """Smooth (C1) noise in [-1, 1] with features of about ``wavelength`` metres; x, y: same-shape arrays."""
    gx = np.asarray(x, dtype=np.float64) / wavelength
    gy = np.asarray(y, dtype=np.float64) / wavelength
    ix = np.floor(gx)
    iy = np.floor(gy)
    fx = (gx - ix).astype(np.float32)
    fy = (gy - iy).astype(np.float32)
    ix = ix.astype(np.int64)
    iy = iy.astype(np.int64)
    sx = fx * fx * (3 - 2 * fx)  # smoothstep: continuous first derivative across lattice cells
    sy = fy * fy * (3 - 2 * fy)
    v00 = _hash01(ix, iy, seed)
    v10 = _hash01(ix + 1, iy, seed)
    v01 = _hash01(ix, iy + 1, seed)
    v11 = _hash01(ix + 1, iy + 1, seed)
    v = (v00 * (1 - sx) + v10 * sx) * (1 - sy) + (v01 * (1 - sx) + v11 * sx) * sy
    return v * 2 - 1


def fbm(x: np.ndarray, y: np.ndarray, wavelength: float, octaves: int, seed: int, gain: float = 0.5) -> np.ndarray:
    """Fractal sum of ``octaves`` value-noise layers, wavelengths halving each octave; result roughly in [-1, 1]."""
    total = np.zeros(np.shape(x), dtype=np.float32)
    amp, norm, wl = 1.0, 0.0, float(wavelength)
    for k in range(octaves):
        total += amp * value_noise(x, y, wl, seed * 131 + k * 7919 + 1)
        norm += amp
        amp *= gain
        wl *= 0.5
    return total / norm
