"""Finite-difference helpers shared by the tests (perturbations go through the manifold)."""

from __future__ import annotations

import numpy as np


def central_jacobian(func, n: int, h: float = 1e-6) -> np.ndarray:
    """Central differences of ``func(step) -> (m,)`` at ``step = 0``, shape (m, n)."""
    cols = []
    for i in range(n):
        d = np.zeros(n)
        d[i] = h
        cols.append((func(d) - func(-d)) / (2 * h))
    return np.stack(cols, axis=1)


def relative_error(analytic: np.ndarray, numeric: np.ndarray) -> float:
    """Largest entry-wise error relative to the Jacobian's largest entry (>= 1)."""
    scale = max(1.0, float(np.abs(numeric).max()))
    return float(np.abs(analytic - numeric).max()) / scale
