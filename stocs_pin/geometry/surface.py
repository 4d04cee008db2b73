"""Exact surface queries of a triangle mesh for a few points (robot contacts, refined
samples): the closest surface point and the outward normal cone there.

Vectorised over all faces and the query points, so meant for a handful of points; the
index points of the inner problem use Coal's BVH instead (:mod:`stocs_pin.geometry.exact`).
"""

from __future__ import annotations

import numpy as np

from .mesh import TriangleMesh

__all__ = ["NORMAL_CONE_BAND", "closest_points_on_mesh", "normal_cone_deviation"]


def _closest_on_each_face(mesh: TriangleMesh, points: np.ndarray):
    """For each of a few query ``points`` (k, 3) and every face of ``mesh``, the closest point
    of the face and its squared distance: ``(closest (k, m, 3), d2 (k, m))``.

    Vectorised over all faces (and the k points): the closest point is the projection onto
    the face's plane when that falls inside the triangle, else the closest point on one of
    its three edges.
    """
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    tri = mesh.triangles  # (m, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    norm = np.linalg.norm(normal, axis=1)
    good = norm > 1e-300
    unit = np.where(good[:, None], normal / np.where(good, norm, 1.0)[:, None], 0.0)
    P = p[:, None, :]  # (k, 1, 3)
    height = np.einsum("kmj,mj->km", P - a, unit)
    q = P - height[..., None] * unit  # projection on each face plane (k, m, 3)
    inside = good[None]
    for u, v in ((a, b), (b, c), (c, a)):
        inside = inside & (np.einsum("kmj,mj->km", np.cross(v - u, q - u), normal) >= 0.0)
    best = np.where(inside[..., None], q, np.nan)
    best_d2 = np.where(inside, height**2, np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        ee = np.einsum("mj,mj->m", e, e)
        t = np.einsum("kmj,mj->km", P - u, e) / np.where(ee > 0, ee, 1.0)
        t = np.clip(t, 0.0, 1.0)
        qe = u + t[..., None] * e
        d2 = np.einsum("kmj,kmj->km", P - qe, P - qe)
        closer = d2 < best_d2
        best = np.where(closer[..., None], qe, best)
        best_d2 = np.where(closer, d2, best_d2)
    return best, best_d2


def closest_points_on_mesh(mesh: TriangleMesh, points: np.ndarray):
    """Closest surface points of ``mesh`` to a few query ``points`` (k, 3), exactly
    (:func:`_closest_on_each_face`, then the nearest face).

    Returns:
        ``(closest (k, 3), face index (k,), distance (k,), outward face normal (k, 3))``.
    """
    best, best_d2 = _closest_on_each_face(mesh, points)
    face = np.argmin(best_d2, axis=1)
    rows = np.arange(len(best))
    return best[rows, face], face, np.sqrt(best_d2[rows, face]), mesh.face_normals[face]


#: Faces within this distance of a contact's closest surface point span its normal cone in
#: :func:`normal_cone_deviation`, m: a contact given "on an edge" up to 0.1 mm off it still
#: takes the edge's cone (a pad pressed on an edge touches both faces' rims).
NORMAL_CONE_BAND = 1e-4


def normal_cone_deviation(mesh: TriangleMesh, points: np.ndarray, directions: np.ndarray,
                          band: float = NORMAL_CONE_BAND, *, surface: np.ndarray | None = None) -> np.ndarray:
    """Angle (rad) from each unit ``direction`` to the mesh's outward normal cone at the
    surface point closest to each of a few ``points``; 0 when the direction lies in it.

    The cone is spanned by the outward normals of the faces within ``band`` (m) of that
    surface point: a face's own normal inside it, the arc between two faces' normals on an
    edge, the normals around a vertex. The direction's angle to the cone is its angle to
    its projection onto it (a non-negative least-squares fit by those normals); a
    direction at 90 deg or more from every normal of the cone projects to 0 and gets pi.
    ``surface``: those closest surface points, when the caller has them already
    (:func:`closest_points_on_mesh`); computed here otherwise.
    """
    from scipy.optimize import nnls

    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    directions = np.atleast_2d(np.asarray(directions, dtype=np.float64))
    if points.shape != directions.shape or points.shape[1] != 3:
        raise ValueError(f"points {points.shape} and directions {directions.shape} must both be (k, 3)")
    if surface is None:
        surface, _, _, _ = closest_points_on_mesh(mesh, points)
    elif np.shape(surface) != points.shape:
        raise ValueError(f"surface {np.shape(surface)} must have the shape of points {points.shape}")
    _, d2 = _closest_on_each_face(mesh, surface)
    near = np.sqrt(d2) <= band
    out = np.empty(len(directions))
    for j, d in enumerate(directions):  # a few robot contacts
        d = d / np.linalg.norm(d)
        normals = mesh.face_normals[near[j]]
        weights, _ = nnls(normals.T, d)
        closest = normals.T @ weights
        size = np.linalg.norm(closest)
        out[j] = np.pi if size == 0.0 else float(np.arccos(np.clip(closest @ d / size, -1.0, 1.0)))
    return out
