"""Stand-ins for the paper's objects whose mesh is not available, and how they are fitted.

See :mod:`stocs_pin.paper` ("Stand-ins"): a generated shape (:data:`STAND_INS`) is fitted
to rest at the file's start and goal poses (:func:`_fit_stand_in`), and the fit is
recorded (:class:`StandInFit`) for the notes and the Table II stand-in block.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..geometry import shapes
from ..geometry.mesh import TriangleMesh
from ..geometry.sdf import SignedDistanceField
from ..tasks import rest_placement

__all__ = ["FLATTEN_ITERATIONS", "STAND_INS", "StandIn", "StandInFit"]


@dataclass(frozen=True)
class StandIn:
    """How to generate the stand-in of an object whose mesh is missing.

    Attributes:
        description: the generator call and the shape, for notes and reports.
        make: returns a closed TriangleMesh, upright with its base on z = 0.
        stands_on_base: the object rests on a base face (a container). The file's start
            pose is a rest pose of the real object, so the stand-in is expressed in the
            object frame level at the start pose: any tilt of the start quaternion is the
            tilt of the real scan's frame, which a flat base would turn into an edge
            contact. Objects without a preferred face (the koala) are used as generated.
    """

    description: str
    make: Callable[[], TriangleMesh]
    stands_on_base: bool


@dataclass(frozen=True, eq=False)
class StandInFit:
    """How a generated stand-in was fitted to its task (``_fit_stand_in``), for reports.

    Attributes:
        description: the generator and the shape (:attr:`StandIn.description`).
        levelled_tilt_deg: the stand-in was rotated level at the start pose, undoing this
            tilt of the start quaternion (deg); None if it was used as generated.
        shift: object-frame translation that makes the start pose rest, m.
        flattened_depth: how deep the shape penetrated the environment at the goal pose
            before its penetrating vertices were projected onto the surface, m (0: none).
        flattened_vertices: how many vertices were projected.
        robot_moves: distance each robot contact point was moved onto the surface, m.
        robot_normal_turns_deg: angle between each file normal and the surface's, deg.
    """

    description: str
    levelled_tilt_deg: float | None
    shift: np.ndarray
    flattened_depth: float
    flattened_vertices: int
    robot_moves: np.ndarray
    robot_normal_turns_deg: np.ndarray

    def summary(self) -> str:
        """One line: levelled, shifted, projected vertices, moved contacts."""
        parts = [self.description.split(":")[0].strip()]
        if self.levelled_tilt_deg is not None:
            parts.append(f"levelled at the start (undoing a {self.levelled_tilt_deg:.2f} deg tilt)")
        parts.append(f"object frame shifted {np.linalg.norm(self.shift) * 1e3:.2f} mm to rest at the start")
        if self.flattened_vertices and self.flattened_depth >= 1e-6:
            parts.append(f"{self.flattened_vertices} vertices projected onto the surface where it "
                         f"sank {self.flattened_depth * 1e3:.2f} mm at the goal")
        elif self.flattened_vertices:
            parts.append(f"{self.flattened_vertices} vertices on the surface at the goal (inside by "
                         f"round-off, < 1 um) projected onto it")
        else:
            parts.append("no vertex projected at the goal")
        parts.append(f"robot contacts moved {np.max(self.robot_moves) * 1e3:.1f} mm at most onto "
                     f"the surface (normals turned up to {np.max(self.robot_normal_turns_deg):.1f} deg)")
        return "; ".join(parts)


#: Stand-in generators for objects whose mesh is not available, by object name.
STAND_INS = {
    "koala": StandIn(
        "shapes.blob(radius=0.06, subdivisions=5, axis_scale=(1.0, 0.9, 1.4), seed=0): a dense "
        "scan-like closed blob of 0.125 x 0.116 x 0.187 m, centred in x, y and resting on z = 0",
        lambda: shapes.blob(radius=0.06, subdivisions=5, axis_scale=(1.0, 0.9, 1.4), seed=0),
        stands_on_base=False,
    ),
    "basket": StandIn(
        "shapes.open_basket(extents=(0.36, 0.24, 0.22), wall_thickness=0.005): an open-top "
        "thin-walled box, centred in x, y and resting on z = 0",
        lambda: shapes.open_basket(extents=(0.36, 0.24, 0.22), wall_thickness=0.005),
        stands_on_base=True,
    ),
}

#: Gauss-Newton projections of a stand-in's penetrating vertices onto the environment.
FLATTEN_ITERATIONS = 5
# =========================================================================== geometry helpers
def _rest_shift(sdf: SignedDistanceField, points: np.ndarray, pose: pin.SE3) -> np.ndarray:
    """Object-frame translation of ``points`` that :func:`~stocs_pin.tasks.rest_placement`
    gives at ``pose`` (moved along the world z until the cloud touches ``sdf``)."""
    rest = rest_placement(sdf, points, pose)
    return pose.rotation.T @ (rest.translation - pose.translation)


def _fit_stand_in(spec: StandIn, mesh: TriangleMesh, sdf: SignedDistanceField, start: pin.SE3,
                  goal: pin.SE3) -> tuple[TriangleMesh, np.ndarray, list[str], float | None, float, int]:
    """Place a generated stand-in in the object frame so that it can rest where the real one did.

    The file's start and goal poses are rest poses of the real object; a generated shape
    held at them generally floats, penetrates or touches at a single point, and then no
    plan can end at rest (``tools/check_rest_poses.py``). So, with the task's poses left
    unchanged: (1) a ``stands_on_base`` stand-in is rotated to be level at the start pose;
    (2) the object frame is shifted along the start's world z until the shape touches;
    (3) the vertices that penetrate the environment at the goal pose are projected onto
    its surface (the real object's contact patch there, flattened), and the start shift is
    redone in case that moved the start's support.

    Returns ``(mesh, shift, notes, tilt, depth, n_moved)``: ``shift`` is the total object-frame
    translation, ``tilt`` the levelling angle (deg; None if not levelled), ``depth`` how deep
    the shape penetrated at the goal (m) and ``n_moved`` the vertices projected there.
    """
    notes, tilt = [], None
    vertices = mesh.vertices.copy()
    if spec.stands_on_base:
        vertices = vertices @ start.rotation  # R_start^T v: upright in the world at the start
        tilt = np.degrees(np.arccos(np.clip(start.rotation[2, 2], -1.0, 1.0)))
        notes.append(f"stand-in levelled at the start pose (it stands on its base): the start "
                     f"quaternion tilts the object z axis by {tilt:.2f} deg from vertical")
    shift = _rest_shift(sdf, vertices, start)
    vertices = vertices + shift
    world = vertices @ goal.rotation.T + goal.translation
    depth = -min(0.0, float(sdf.distance(world).min()))
    moved = np.zeros(len(world), dtype=bool)
    for _ in range(FLATTEN_ITERATIONS):
        phi, grad = sdf.evaluate(world)
        inside = np.flatnonzero(phi < 0.0)
        if len(inside) == 0:
            break
        g = grad[inside]
        # Newton step along the gradient onto phi = 0 (exact on a plane in one step).
        world[inside] -= (phi[inside] / np.maximum(np.einsum("ij,ij->i", g, g), 1e-12))[:, None] * g
        moved[inside] = True
    if moved.any():
        vertices = (world - goal.translation) @ goal.rotation
        extra = _rest_shift(sdf, vertices, start)
        vertices, shift = vertices + extra, shift + extra
        notes.append(f"stand-in flattened where it penetrated the environment at the goal pose "
                     f"(depth {depth * 1e3:.2f} mm, {int(moved.sum())} vertices projected onto "
                     f"the surface) so that it can rest there")
    return (TriangleMesh(vertices, mesh.faces, source=mesh.source), shift, notes, tilt,
            depth if moved.any() else 0.0, int(moved.sum()))

