"""Geometry layer: meshes, point clouds, mass properties and environment SDFs."""

from . import shapes
from .grid import GridBakeInfo, GridSDF, default_cache_dir
from .mass import MassProperties, mass_properties
from .mesh import MeshError, TriangleMesh, load_mesh, save_obj
from .pointcloud import (
    PointCloudError,
    load_point_cloud,
    sample_count,
    sample_surface,
    surface_points_with_normals,
)
from .query import ClosestPointQuery, ClosestPointResult, PointsBelowResult, brute_force_closest
from .sdf import Box, Capsule, HalfSpace, SignedDistanceField, Sphere, Union, as_points

__all__ = [
    "Box",
    "Capsule",
    "ClosestPointQuery",
    "ClosestPointResult",
    "GridBakeInfo",
    "GridSDF",
    "HalfSpace",
    "MassProperties",
    "MeshError",
    "PointCloudError",
    "PointsBelowResult",
    "SignedDistanceField",
    "Sphere",
    "TriangleMesh",
    "Union",
    "as_points",
    "brute_force_closest",
    "default_cache_dir",
    "load_mesh",
    "load_point_cloud",
    "mass_properties",
    "sample_count",
    "sample_surface",
    "save_obj",
    "shapes",
    "surface_points_with_normals",
]
