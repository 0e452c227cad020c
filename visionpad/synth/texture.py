"""Procedural textures: hashed value noise, so every surface has the texture photometric losses need."""

from __future__ import annotations

import numpy as np

_M32 = np.uint64(0xFFFFFFFF)


def _hash(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray | int) -> np.ndarray:
    """Integer lattice hash -> float in [0, 1). Deterministic across machines (pure uint64 math)."""
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263
         + np.asarray(seed, dtype=np.int64) * 1442695041).astype(np.uint64) & _M32
    h = ((h ^ (h >> np.uint64(13))) * np.uint64(1274126177)) & _M32
    h = h ^ (h >> np.uint64(16))
    return h.astype(np.float64) / 4294967296.0


def value_noise(x: np.ndarray, y: np.ndarray, seed) -> np.ndarray:
    """Smooth value noise in [0, 1) at continuous lattice coordinates (x, y)."""
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    x0i = x0.astype(np.int64)
    y0i = y0.astype(np.int64)
    a = _hash(x0i, y0i, seed)
    b = _hash(x0i + 1, y0i, seed)
    c = _hash(x0i, y0i + 1, seed)
    d = _hash(x0i + 1, y0i + 1, seed)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def fbm(x: np.ndarray, y: np.ndarray, seed, base_freq: float, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value noise, normalised to [0, 1)."""
    total = np.zeros(np.broadcast(x, y).shape)
    amp, norm, f = 1.0, 0.0, base_freq
    for o in range(octaves):
        total += amp * value_noise(x * f, y * f, np.asarray(seed) * 7 + o)
        norm += amp
        amp *= 0.5
        f *= 2.0
    return total / norm
