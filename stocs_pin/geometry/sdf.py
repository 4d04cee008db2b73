"""Environment signed distance functions, batched over (n, 3) arrays.

Convention: ``phi(p) < 0`` inside the environment, ``> 0`` outside, and the gradient
``grad phi(p)`` is the outward unit normal of the nearest surface (for exact SDFs) or the
analytic gradient of the interpolant (for grid SDFs). All points are in the world frame.
"""

from __future__ import annotations

import abc

import numpy as np


def as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Return ``points`` as a C-contiguous float64 (n, 3) array, or raise naming ``name``."""
    arr = np.ascontiguousarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {np.shape(points)}")
    return arr


class SignedDistanceField(abc.ABC):
    """A signed distance ``phi: R^3 -> R`` with gradient, evaluated on batches of points."""

    @abc.abstractmethod
    def evaluate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(phi, grad)`` with shapes (n,) and (n, 3) for world points (n, 3)."""

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Return ``phi`` only, shape (n,). Subclasses may override with a cheaper path."""
        return self.evaluate(points)[0]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return self.distance(points)

    @property
    def lipschitz(self) -> float:
        """An upper bound on ``|grad phi|`` (1 for exact SDFs); used for exact pruning."""
        return 1.0


class HalfSpace(SignedDistanceField):
    """The solid half-space ``{p : n . p <= offset}``; ``phi(p) = n . p - offset``."""

    def __init__(self, normal=(0.0, 0.0, 1.0), offset: float = 0.0):
        normal = np.asarray(normal, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(normal)
        if not np.isfinite(norm) or norm < 1e-12:
            raise ValueError(f"HalfSpace normal must be a non-zero finite vector, got {normal}")
        if not np.isfinite(offset):
            raise ValueError(f"HalfSpace offset must be finite, got {offset}")
        self.normal = normal / norm
        self.offset = float(offset)

    def evaluate(self, points):
        p = as_points(points)
        phi = p @ self.normal - self.offset
        return phi, np.broadcast_to(self.normal, p.shape).copy()

    def distance(self, points):
        return as_points(points) @ self.normal - self.offset

    def __repr__(self) -> str:
        return f"HalfSpace(normal={self.normal.tolist()}, offset={self.offset})"
