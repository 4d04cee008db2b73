"""Mass properties of a closed triangle mesh (uniform density) by the divergence theorem.

The solid is split into signed tetrahedra ``(o, a, b, c)``, one per face, from a reference
point ``o``; their signed volumes and second moments sum to the solid's exactly (faces
oriented outwards give positive volume). For a tetrahedron with one vertex at the origin
and the others ``a, b, c`` (volume ``V``), ``int x x^T dV = V / 20 (a a^T + b b^T + c c^T
+ s s^T)`` with ``s = a + b + c`` (Tonon 2004), which the code evaluates for all faces at
once. The reference point is the vertex centroid, which keeps round-off small for meshes
far from their frame origin.

Units: metres, kilograms, kg m^2. Everything is in the mesh's object frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mesh import MeshError, TriangleMesh

__all__ = ["MassProperties", "mass_properties"]


@dataclass(frozen=True, eq=False)
class MassProperties:
    """Rigid-body mass properties in the object frame.

    Attributes
    ----------
    volume: enclosed volume, m^3.
    mass: kg.
    com: (3,) centre of mass in the object frame, m.
    inertia: (3, 3) symmetric rotational inertia about the centre of mass, axes of the
        object frame, kg m^2.
    """

    volume: float
    mass: float
    com: np.ndarray
    inertia: np.ndarray

    @property
    def density(self) -> float:
        """kg/m^3."""
        return self.mass / self.volume

    def to_pinocchio(self):
        """The same properties as a ``pin.Inertia`` (mass, lever = com, inertia about com)."""
        import pinocchio as pin

        return pin.Inertia(self.mass, np.asarray(self.com), np.asarray(self.inertia))


def mass_properties(
    mesh: TriangleMesh,
    mass: float | None = None,
    density: float | None = None,
    *,
    require_watertight: bool = True,
) -> MassProperties:
    """Volume, mass, centre of mass and inertia (about the com) of a closed mesh.

    Parameters
    ----------
    mesh:
        A closed, outward-oriented triangle mesh (object frame, metres).
    mass, density:
        Exactly one of them: the total mass in kg, or a uniform density in kg/m^3.
    require_watertight:
        If True (default) the mesh must pass :meth:`TriangleMesh.is_watertight`. Set False
        for a surface that is geometrically closed but not by index (e.g. duplicated
        vertices along texture seams); the result is then only as good as the closure.

    Raises
    ------
    MeshError
        If the mesh is not watertight or encloses a non-positive volume (inside-out faces
        or a flat mesh); the message names ``mesh.source``.
    ValueError
        If not exactly one of ``mass`` / ``density`` is given, or it is not positive.
    """
    if (mass is None) == (density is None):
        raise ValueError("give exactly one of mass (kg) or density (kg/m^3)")
    given = mass if mass is not None else density
    if not (np.isfinite(given) and given > 0):
        raise ValueError(
            f"{'mass' if mass is not None else 'density'} must be positive, got {given}"
        )
    label = f"'{mesh.source}'" if mesh.source else "<in-memory mesh>"
    if require_watertight and not mesh.is_watertight():
        raise MeshError(
            f"mesh {label} is not watertight ({mesh.boundary_edge_count()} boundary or "
            f"inconsistently oriented edges): mass properties need a closed surface"
        )

    reference = mesh.vertices.mean(axis=0)
    tri = mesh.triangles - reference  # (m, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    tet_volume = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    volume = float(tet_volume.sum())
    scale = float(np.max(mesh.extents)) if mesh.n_vertices else 0.0
    # Tolerance relative to the bounding size so that a flat mesh's round-off is not taken
    # for a (tiny) positive volume.
    if not volume > 1e-12 * scale**3:
        raise MeshError(
            f"mesh {label} encloses a non-positive volume ({volume:.3e} m^3): faces must be "
            f"counter-clockwise seen from outside"
        )
    s = a + b + c
    first_moment = (tet_volume[:, None] * s).sum(axis=0) / 4.0
    second_moment = (
        np.einsum("i,ij,ik->jk", tet_volume, a, a)
        + np.einsum("i,ij,ik->jk", tet_volume, b, b)
        + np.einsum("i,ij,ik->jk", tet_volume, c, c)
        + np.einsum("i,ij,ik->jk", tet_volume, s, s)
    ) / 20.0

    com_from_reference = first_moment / volume
    # Parallel-axis shift of the volume covariance from the reference point to the com.
    covariance = second_moment - volume * np.outer(com_from_reference, com_from_reference)
    rho = density if density is not None else mass / volume
    inertia = rho * (np.trace(covariance) * np.eye(3) - covariance)
    inertia = 0.5 * (inertia + inertia.T)
    com = reference + com_from_reference
    com.setflags(write=False)
    inertia.setflags(write=False)
    return MassProperties(volume=volume, mass=float(rho * volume), com=com, inertia=inertia)
