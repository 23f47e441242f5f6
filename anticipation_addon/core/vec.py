"""Small vector helpers for (..., 3) arrays, faster than their numpy equivalents on small batches."""

from __future__ import annotations

import numpy as np


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays (``np.cross`` without its axis juggling)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """``v`` normalised along its last axis; zero where its norm is below ``eps``."""
    v = np.asarray(v, float)
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    return np.where(n > eps, v / np.maximum(n, eps), 0.0)


def horizontal(v: np.ndarray) -> np.ndarray:
    """``v`` with its Z component removed (not normalised)."""
    out = np.array(v, float, copy=True)
    out[..., 2] = 0.0
    return out
