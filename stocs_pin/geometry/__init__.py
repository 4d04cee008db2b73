"""Geometry layer: meshes, point clouds, mass properties and environment SDFs."""

from .sdf import HalfSpace, SignedDistanceField, as_points

__all__ = ["HalfSpace", "SignedDistanceField", "as_points"]
