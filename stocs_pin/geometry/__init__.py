"""Geometry layer: meshes, point clouds, mass properties and environment SDFs."""

from . import shapes
from .mass import MassProperties, mass_properties
from .mesh import MeshError, TriangleMesh, load_mesh, save_obj
from .pointcloud import (
    PointCloudError,
    load_point_cloud,
    sample_count,
    sample_surface,
    surface_points_with_normals,
)
from .grid import GridBakeInfo, GridSDF, default_cache_dir
from .query import ClosestPointQuery, ClosestPointResult, PointsBelowResult, brute_force_closest
from .sdf import Box, Capsule, HalfSpace, SignedDistanceField, Sphere, Union, as_points

__all__ = [
    "Box",
    "Capsule",
    "ClosestPointQuery",
    "ClosestPointResult",
    "GridBakeInfo",
    "GridSDF",
    "PointsBelowResult",
    "Sphere",
    "Union",
    "brute_force_closest",
    "default_cache_dir",
    "HalfSpace",
    "MassProperties",
    "MeshError",
    "PointCloudError",
    "SignedDistanceField",
    "TriangleMesh",
    "as_points",
    "load_mesh",
    "load_point_cloud",
    "mass_properties",
    "sample_count",
    "sample_surface",
    "save_obj",
    "shapes",
    "surface_points_with_normals",
]
