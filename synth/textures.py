"""Procedural textures as pure functions of world coordinates (numpy, vectorised).

Every texture is a deterministic function of metric surface coordinates and an integer seed, so
the same surface point looks the same from every camera pose: a photometric (reprojection) loss
trained on these frames sees a consistent, richly textured world.
"""

from __future__ import annotations

import numpy as np

_M1 = np.uint32(0x7FEB352D)
_M2 = np.uint32(0x846CA68B)


def hash_u32(*keys: np.ndarray | int) -> np.ndarray:
    """Mix integer arrays (any shape, broadcast) into well-spread uint32 values (lowbias32 hash)."""
    h = np.uint32(0x9E3779B9)
    with np.errstate(over="ignore"):
        for k in keys:
            x = np.asarray(k).astype(np.int64).astype(np.uint32) ^ h
            x = x ^ (x >> np.uint32(16))
            x = x * _M1
            x = x ^ (x >> np.uint32(15))
            x = x * _M2
            h = x ^ (x >> np.uint32(16))
    return np.asarray(h, dtype=np.uint32)


def hash_unit(*keys: np.ndarray | int) -> np.ndarray:
    """Like ``hash_u32`` but mapped to float32 in [0, 1)."""
    return (hash_u32(*keys) >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(u: np.ndarray, v: np.ndarray, cell_m: float, seed: int) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1): lattice of random values every ``cell_m`` metres, smoothstep-blended.

    Args:
        u, v: surface coordinates in metres, same shape (any).
        cell_m: lattice spacing in metres.
        seed: integer selecting the noise field.

    Returns:
        float32 array of the shape of ``u``.
    """
    x = np.asarray(u, np.float64) / cell_m
    y = np.asarray(v, np.float64) / cell_m
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    ix = x0.astype(np.int64)
    iy = y0.astype(np.int64)
    sx = fx * fx * (3 - 2 * fx)
    sy = fy * fy * (3 - 2 * fy)
    n00 = hash_unit(ix, iy, seed)
    n10 = hash_unit(ix + 1, iy, seed)
    n01 = hash_unit(ix, iy + 1, seed)
    n11 = hash_unit(ix + 1, iy + 1, seed)
    a = n00 + (n10 - n00) * sx
    b = n01 + (n11 - n01) * sx
    return a + (b - a) * sy


def fractal_noise(u: np.ndarray, v: np.ndarray, cell_m: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Sum of ``octaves`` value-noise layers, each half the cell size and half the weight, in [0, 1)."""
    total = np.zeros(np.shape(u), np.float32)
    weight, norm = 1.0, 0.0
    for k in range(octaves):
        total += np.float32(weight) * value_noise(u, v, cell_m / (2**k), seed + 101 * k)
        norm += weight
        weight *= 0.5
    return total / np.float32(norm)
