"""Task files: a planning problem stated in TOML, loaded and validated into a :class:`Task`.

A task file names the object (a mesh or a point cloud), the environment (a union of exact
primitives and baked meshes), the robot's sticking contact patch, the start and goal poses,
the time grid, the bounds and, optionally, oracle parameters. :func:`load_task` reads it,
checks every key and value, and builds the :class:`~stocs_pin.problem.TrajectoryProblem`
the solver consumes. Any problem is a :class:`TaskError` (a ``ValueError``) whose message
starts with the file name and names the table and key, e.g.
``box_push.toml: [start] quaternion_xyzw must have 4 entries, got 3``.

Schema (SI units: m, kg, s, N, rad; all paths relative to the task file)
------------------------------------------------------------------------
::

    name = "box_push"                  # required, non-empty string
    description = "..."                # optional string

    [object]                           # required
    mesh = "../objects/box.obj"        # exactly one of mesh (OBJ/STL/OFF/DAE) ...
    # points = "cloud.npy"             # ... or points (PLY/XYZ/TXT/NPY), object frame
    scale = 1.0                        # optional, number or [sx, sy, sz]; default 1
    resolution = 0.005                 # mesh only: point-cloud spacing, m; default 0.005
    sampling = "area"                  # mesh only: "area" | "blue_noise"; default "area"
    seed = 0                           # mesh only: sampling seed (int >= 0); default 0
    sharp_edges = false                # mesh only: also points along the sharp edges, at most
                                       # `resolution` apart, corners included; default false
    sharp_edge_angle = 30.0            # mesh only: an edge is sharp where its faces' normals
                                       # turn by more than this, deg, in (0, 180); default 30
    mass = 0.1                         # required, kg, > 0
    # com = [x, y, z]                  # optional; from the mesh (uniform density) if absent
    # inertia = [[..], [..], [..]]     # optional, about the com, kg m^2; from the mesh if absent
                                       # (both required for a point-cloud object)

    [[environment]]                    # one table per part (>= 1); the union is the environment
    type = "plane"                     # solid half-space {p : normal . p <= offset}
    normal = [0, 0, 1]                 # optional, default [0, 0, 1]
    offset = 0.0                       # optional, default 0

    # type = "box":     position = [..]; half_extents = [..];  optional quaternion_xyzw | _wxyz
    # type = "sphere":  center = [..]; radius = r
    # type = "capsule": p0 = [..]; p1 = [..]; radius = r
    # type = "mesh":    mesh = "file"; optional scale, position, quaternion_xyzw | _wxyz
    #                   (mesh -> world: v_w = R (scale v) + position), resolution (grid
    #                   spacing, default 0.005), margin (grid padding, m), bounds (2 x 3
    #                   world box the grid is clipped to). Baked by GridSDF.from_mesh and
    #                   cached on disk. parts = "single" (default: the mesh is one contact
    #                   part) | "components" (one part per connected component) | "convex"
    #                   (one part per near-convex patch, CoACD; threshold = CoACD's
    #                   concavity threshold in (0, 1], default 0.05): see geometry/parts.py.

    [robot]                            # optional (absent: unactuated object)
    points = [[x, y, z], ...]          # object frame, m, 1..n points
    normals = [[nx, ny, nz], ...]      # inward (the direction the robot pushes), same count
    friction = 1.0                     # optional, >= 0, default 1
    # force_limit = 5.0                # optional: upper bound on every robot force component,
                                       # N; a number or a list of n_steps numbers

    [arm]                              # optional: how to map the plan onto an arm (robot.py)
    robot = "panda"                    # example-robot-data name or URDF path; default "panda"
    base = [x, y, z, yaw]              # optional base placement (m, rad about world z);
                                       # absent: the mapping searches one
    patch_x = [x, y, z]                # optional object-frame x axis of the patch frame
    tool_offset_position = [0, 0, 0]   # patchMtool translation, m (patch frame); default 0
    tool_offset_rpy = [0, 0, 0]        # patchMtool rotation, roll-pitch-yaw, rad; default 0
    point_contact = false              # rotation about the approach axis free (5-D)

    [start]                            # required; same keys for [goal]
    position = [x, y, z]               # world position of the object frame origin
    quaternion_xyzw = [x, y, z, w]     # exactly one of quaternion_xyzw (Pinocchio order)
    # quaternion_wxyz = [w, x, y, z]   # ... or quaternion_wxyz (converted); unit norm (1e-5)
    settle = false                     # optional: replace the pose by the one it comes to
                                       # rest in when set down there (settled_placement,
                                       # on the cloud and the mesh's vertices)

    [settings]                         # optional; defaults shown
    n_steps = 11; dt = 0.1; friction = 1.0; friction_edges = 6
    sliding = true; quasi_dynamic = true
    start_tolerance = 1e-3; goal_tolerance = 1e-3; gravity = [0, 0, -9.81]

    [bounds]                           # optional; defaults as stocs_pin.problem.Bounds
    position = [[0, 0, 0], [1, 1, 1]]  # lower, upper (TOML ``inf`` allowed); default unbounded
    velocity = [[-1, -1, -1], [1, 1, 1]]
    angular_velocity = 3.141592653589793
    force = [0, 10]

    [oracle]                           # optional; an OracleOptions (stocs_pin.oracle)
    d_max = 1e-2; uniqueness = 1e-3; time_smoothing = 1; spatial_disturbances = [1e-2]

Unknown keys or tables are errors at every level (with a "did you mean" hint).

Checks beyond types and shapes: unit quaternions, positive mass, non-negative frictions,
matching robot point and normal counts, robot contacts on the object's surface and pushing
into it (:func:`_check_robot_contacts`: within ``ROBOT_CONTACT_TOLERANCE`` = 1 mm of the
mesh, normals into the object and within ``ROBOT_NORMAL_TOLERANCE`` = 5 deg of its normal
cone; for a point cloud, within two cloud spacings and not
tangent), existing files, start and goal positions inside
``[bounds] position``, and start and goal poses that do not penetrate the environment: the
environment's signed distance on the object's point cloud at the pose (the grid as broad
phase, exact distances where it says a point is inside: ``sdf.exact_deepest``) must be at least
``-max(tolerance, 1e-6)`` m, with ``tolerance`` the pose's ``start_tolerance`` /
``goal_tolerance`` (the solver may move the pose by that much).

Public API: :func:`load_task`, :class:`Task`, :data:`TaskOracleParameters` (an alias of
:class:`~stocs_pin.oracle.OracleOptions`),
:class:`EnvironmentPart`, :class:`TaskError`, :func:`builtin_tasks`, :func:`load_builtin`,
:func:`clearance`, :func:`rest_placement` (used to write the built-in tasks' poses) and
:func:`settled_placement` (``settle = true``).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .geometry.mass import mass_properties
from .geometry.mesh import MeshError, TriangleMesh, load_mesh
from .geometry.parts import PartsMode, PartsOptions, mesh_environment
from .geometry.pointcloud import load_point_cloud, sample_surface, sharp_edge_points
from .geometry.sdf import Box, Capsule, HalfSpace, SignedDistanceField, Sphere, Union, exact_deepest
from .oracle import OracleOptions
from .problem import GRAVITY, Bounds, RigidObject, RobotContact, TrajectoryProblem
from .validation import QUATERNION_TOLERANCE, array_shape, describe, did_you_mean, is_number, unit_quaternion

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "MODELS_DIR",
    "TASKS_DIR",
    "EnvironmentPart",
    "Task",
    "TaskArm",
    "TaskError",
    "TaskOracleParameters",
    "builtin_tasks",
    "clearance",
    "load_builtin",
    "load_task",
    "resolve_task",
    "rest_placement",
    "settled_placement",
]

def _models_dir() -> Path:
    """``stocs_pin/models`` in an installed wheel (package data), else the repository's
    top-level ``models/`` beside the package (a source tree or an editable install)."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "models", here.parent / "models"):
        if (candidate / "tasks").is_dir():
            return candidate
    return here.parent / "models"


#: The project's model folder (meshes and task files): see :func:`_models_dir`.
MODELS_DIR = _models_dir()
#: Folder of the built-in task files.
TASKS_DIR = MODELS_DIR / "tasks"

#: Smallest penetration tolerance of the start/goal check, m (absorbs round-off).
MIN_PENETRATION_TOLERANCE = 1e-6
#: Largest distance of a robot contact point from the object's mesh surface, m.
ROBOT_CONTACT_TOLERANCE = 1e-3
#: Largest angle between a robot contact's normal and the object's inward normal cone at
#: its point, rad (5 deg): a face's normal, or on an edge or vertex any direction between its
#: faces' normals (:func:`~stocs_pin.geometry.surface.normal_cone_deviation`). The robot's
#: friction pyramid is built about the given normal, so a normal tilted against the surface
#: lets its forces leave the true friction cone by that angle (box_wall_slide's first patch
#: pushed at 45 deg through a flat face with friction 0.1, 2.4 N outside the cone about the
#: face's normal). 5 deg passes the facet tilt of tessellated curved surfaces and rejects
#: modelling errors; every built-in task is at 0.
ROBOT_NORMAL_TOLERANCE = np.radians(5.0)
#: For a point-cloud object, a robot contact point may be this many cloud spacings (the
#: median nearest-neighbour distance of the cloud) from its nearest cloud point.
ROBOT_CONTACT_SPACINGS = 2.0


class TaskError(ValueError):
    """A task file is missing, unreadable or invalid; the message names the file and key."""


#: The task's ``[oracle]`` table is an :class:`~stocs_pin.oracle.OracleOptions` (its
#: ``d_max``, ``uniqueness``, ``time_smoothing``, ``spatial_disturbances``; the readers
#: check that each is > 0 / >= 0 and name the key). Its ``kind`` is not a task property:
#: :func:`~stocs_pin.stocs.stocs_options_for` replaces it by the oracle of the solve. This
#: name is kept for code written against the former separate type.
TaskOracleParameters = OracleOptions


@dataclass(frozen=True, eq=False)
class TaskArm:
    """The ``[arm]`` table: how :func:`stocs_pin.robot.map_to_robot` maps the plan.

    Attributes:
        robot: example-robot-data name or URDF path (default ``"panda"``).
        base: ``oMbase`` (``pin.SE3``) from ``base = [x, y, z, yaw]``, or None (search).
        patch_x: object-frame x axis of the patch frame, or None (default rule).
        tool_offset: ``patchMtool`` (``pin.SE3``), or None (the arm's own).
        point_contact: rotation about the approach axis free.
    """

    robot: str = "panda"
    base: pin.SE3 | None = None
    patch_x: tuple[float, float, float] | None = None
    tool_offset: pin.SE3 | None = None
    point_contact: bool = False


@dataclass(frozen=True, eq=False)
class EnvironmentPart:
    """One ``[[environment]]`` table: its type, its signed distance and, for meshes, the mesh.

    Attributes:
        kind: ``"plane"``, ``"box"``, ``"sphere"``, ``"capsule"`` or ``"mesh"``.
        sdf: the part's signed distance (world frame).
        mesh: for ``"mesh"`` parts, the triangle mesh in the world frame; else None.
    """

    kind: str
    sdf: SignedDistanceField
    mesh: TriangleMesh | None = None


@dataclass(frozen=True, eq=False)
class Task:
    """A loaded, validated task.

    Attributes:
        name, description: from the file.
        source: the task file (absolute path), or None for a task built in memory.
        problem: the planning problem (environment, body, robot, poses, grid, bounds).
        points: (n, 3) contact-candidate point cloud in the object frame, m (sampled from
            the mesh with the file's resolution and seed, or loaded from the file).
        mesh: the object mesh in the object frame (scaled), or None for a point-cloud object.
        oracle: per-task oracle parameters (:class:`~stocs_pin.oracle.OracleOptions`; its
            ``kind`` is the default, the solve chooses the oracle).
        environment_parts: the parts whose union is ``problem.environment``, in file order.
        arm: the ``[arm]`` table, or None.
        seed: the seed the cloud was sampled with (None: a point-cloud object, or a task
            built in memory).
    """

    name: str
    description: str
    source: Path | None
    problem: TrajectoryProblem
    points: np.ndarray
    mesh: TriangleMesh | None
    oracle: OracleOptions = field(default_factory=OracleOptions)
    environment_parts: tuple[EnvironmentPart, ...] = ()
    arm: TaskArm | None = None
    seed: int | None = None

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def clearance(self, placement: pin.SE3) -> float:
        """Smallest signed distance of the object's cloud at ``placement`` (oMb), m."""
        return clearance(self.problem.environment, self.points, placement)

    def __repr__(self) -> str:
        return (
            f"Task({self.name!r}, {self.n_points} points, {len(self.environment_parts)} "
            f"environment parts, source={str(self.source) if self.source else None!r})"
        )


# =========================================================================== geometry helpers
def clearance(environment: SignedDistanceField, points: np.ndarray, placement: pin.SE3) -> float:
    """``min_i phi(oMb p_i)``: the object's smallest signed distance at ``placement``, m."""
    world = np.asarray(points) @ placement.rotation.T + placement.translation
    return float(np.min(environment.distance(world)))


def rest_placement(
    environment: SignedDistanceField,
    points: np.ndarray,
    placement: pin.SE3,
    *,
    tolerance: float = 1e-9,
    max_iterations: int = 100,
) -> pin.SE3:
    """Move ``placement`` vertically until the cloud's lowest point touches (min phi = 0).

    Fixed-point iteration ``z <- z - min phi(z)``: exact in one step on a horizontal plane
    or box top, and convergent wherever the support is horizontal under the touching point.
    Raises ``ValueError`` if it does not converge to ``|min phi| <= tolerance``.
    """
    out = pin.SE3(placement)
    for _ in range(max_iterations):
        gap = clearance(environment, points, out)
        if abs(gap) <= tolerance:
            return out
        out.translation = out.translation - np.array([0.0, 0.0, gap])
    raise ValueError(f"rest_placement did not converge (last min phi {gap:.3e} m)")


#: One settling round may lower the object by at most this much (m) and tilt it by at most
#: this much (rad): the LP's linearised gaps stay accurate; rounds add up.
SETTLE_STEP = (2e-3, 0.02)
#: Cloud points whose gap is below this (m) enter the settling LP: what one round can close.
SETTLE_BAND = 5e-3
#: How far below the object a support is looked for, m.
SETTLE_REACH = 1.0
#: Sphere-tracing steps per ray (a ray 1 mm beside a wall advances by 1 mm a step).
SETTLE_TRACE_STEPS = 2000


def _clearance_along(environment: SignedDistanceField, world: np.ndarray, down: np.ndarray,
                     hit: float = 1e-7) -> float:
    """How far the points ``world`` (n, 3) can move along the unit ``down`` before one
    meets the environment, m (inf: none within :data:`SETTLE_REACH`). Sphere tracing, all
    rays at once: each advances by its own gap (at least ``hit``), and a ray stops once it
    has gone farther than the nearest hit so far, since it cannot meet the surface first.
    Exact for exact fields; on a baked grid as accurate as its distances."""
    t = np.zeros(len(world))
    active = np.ones(len(world), dtype=bool)
    best = np.inf
    for _ in range(SETTLE_TRACE_STEPS):  # steps of all rays at once, not a loop over points
        rows = np.flatnonzero(active)
        phi = environment.distance(world[rows] + t[rows, None] * down)
        met = phi <= hit
        if met.any():
            best = min(best, float(t[rows[met]].min()))
        t[rows] += np.maximum(phi, hit)
        active[rows[met]] = False
        active &= t < min(best, SETTLE_REACH)
        if not active.any():
            break
    return best if best <= SETTLE_REACH else np.inf


def settled_placement(
    environment: SignedDistanceField,
    points: np.ndarray,
    placement: pin.SE3,
    com: np.ndarray,
    gravity: np.ndarray = GRAVITY,
    *,
    tolerance: float = 1e-9,
    max_rounds: int = 50,
) -> pin.SE3:
    """The placement in which the object comes to rest when set down at ``placement``.

    :func:`rest_placement` only lowers the object until its lowest point touches; on a
    scanned, uneven surface that leaves a flat face resting on one vertex, where it cannot
    balance. Here the object is lowered along gravity *and tilted* about its centre of mass
    (turned about horizontal axes only, the centre's horizontal position kept) until it
    rests on points that hold the centre.

    First the object is lifted out if it penetrates, and lowered along gravity (``down`` its
    direction) by its clearance: how far it can move before a point meets the environment
    (sphere tracing along each point's ray, so a wall beside it does not stop it; a support
    within :data:`SETTLE_REACH`). Then each round solves one LP in the drop ``s`` and the
    tilt ``w`` (perpendicular to gravity, about the centre of mass ``c``): maximise ``s``
    subject to the linearised gaps ``phi_i + n_i . (s down + w x (p_i - c)) >= 0`` of the
    points within :data:`SETTLE_BAND`, each move bounded by :data:`SETTLE_STEP` (a round
    whose drop reaches its bound falls without turning: its tilt is not determined). Its
    optimum lowers the centre of mass as far as the contacts allow. Its multipliers are
    normal forces at the points it rests on (generically three) that carry the weight's
    component along gravity with no moment about the horizontal axes; on a level support
    their hull therefore holds the centre. Where the normals lean, the horizontal remainder
    of those forces is left to friction, which is not checked here. Rounds stop when no
    point moves by more than ``tolerance``; a last shift along gravity makes the lowest
    point touch exactly (exact distances).

    Args:
        environment: the environment's signed distance.
        points: (n, 3) object-frame cloud, m.
        placement: ``oMb`` where the object is set down.
        com: object-frame centre of mass, m.
        gravity: world gravity, m/s^2 (only its direction is used).
        tolerance: convergence on the largest point move of a round, m.
        max_rounds: LP rounds before giving up.

    Raises:
        ValueError: bad arguments, no point within reach of the environment, an
        infeasible round, or no convergence in ``max_rounds``.
    """
    from scipy.optimize import linprog

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not len(pts):
        raise ValueError(f"settled_placement needs (n, 3) points, got shape {pts.shape}")
    down = np.asarray(gravity, dtype=np.float64)
    if down.shape != (3,) or not np.linalg.norm(down) > 0:
        raise ValueError(f"gravity must be a nonzero 3-vector, got {gravity!r}")
    down = down / np.linalg.norm(down)
    # Two unit axes perpendicular to gravity: the tilt's coordinates.
    e1 = np.cross(down, np.eye(3)[int(np.argmin(np.abs(down)))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(down, e1)
    R, x = placement.rotation.copy(), placement.translation.copy()
    reach = np.linalg.norm(pts - com, axis=1).max()
    drop, tilt = SETTLE_STEP
    bounds = [(-drop, drop), (-tilt, tilt), (-tilt, tilt)]

    def gaps(R, x):
        world = pts @ R.T + x
        return world, environment.distance(world)

    # A penetrating start is lifted by its depth; then the object is lowered by its
    # clearance along gravity (sphere tracing along each point's ray).
    world, phi = gaps(R, x)
    if np.min(phi) < 0.0:
        x = x + float(np.min(phi)) * down
    clearance = _clearance_along(environment, pts @ R.T + x, down)
    if not np.isfinite(clearance):
        raise ValueError(f"no support below within {SETTLE_REACH:g} m along gravity")
    x = x + clearance * down
    moved = np.inf
    for _ in range(int(max_rounds)):
        world, phi = gaps(R, x)
        near = np.flatnonzero(phi < SETTLE_BAND)
        if not len(near):
            raise ValueError(f"no object point within {SETTLE_BAND * 1e3:g} mm of the environment "
                             f"(lowest gap {float(np.min(phi)):.3g} m)")
        phi_n, grad = environment.evaluate_exact(world[near])
        normal = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        c = R @ com + x
        lever = np.cross(world[near] - c, normal)  # n . (w x r) = w . (r x n)
        A = -np.column_stack([normal @ down, lever @ e1, lever @ e2])
        res = linprog([-1.0, 0.0, 0.0], A_ub=A, b_ub=phi_n, bounds=bounds, method="highs")
        if res.status != 0:
            raise ValueError(f"settling LP failed ({res.message})")
        s, w1, w2 = res.x
        # A full drop is a free fall: no contact determines the tilt (the LP would return any
        # within its bounds, and the object would wobble down and end turned).
        w = np.zeros(3) if s >= drop * (1.0 - 1e-9) else w1 * e1 + w2 * e2
        turn = pin.exp3(w)
        x = c + s * down + turn @ (x - c)
        R = turn @ R
        moved = abs(s) + np.linalg.norm(w) * reach
        if moved <= tolerance:
            break
    else:
        raise ValueError(f"settled_placement did not converge in {max_rounds} rounds (last move {moved:.3g} m)")
    world, phi = gaps(R, x)
    near = np.flatnonzero(phi < SETTLE_BAND)
    x = x + float(np.min(environment.evaluate_exact(world[near])[0])) * down
    return pin.SE3(R, x)


# =========================================================================== validation helpers
_MISSING = object()


class _Reader:
    """Typed access to one TOML table, with error messages naming file, table and key."""

    def __init__(self, label: str, where: str, table: Any, allowed: set[str] | None = None):
        self.label = label
        self.where = where
        if not isinstance(table, dict):
            self.fail(f"{where} must be a table, got {_type_name(table)}")
        self.table = table
        if allowed is not None:
            self.check_keys(allowed)

    # ------------------------------------------------------------------ errors
    def fail(self, message: str):
        raise TaskError(f"{self.label}: {message}")

    def key_error(self, key: str, message: str):
        self.fail(f"{self.where} {key} {message}")

    def check_keys(self, allowed: set[str]) -> None:
        for key in self.table:
            if key not in allowed:
                self.fail(
                    f"{self.where} unknown key '{key}'{did_you_mean(key, allowed)}; allowed: "
                    f"{', '.join(sorted(allowed))}"
                )

    def has(self, key: str) -> bool:
        return key in self.table

    def _get(self, key: str, default):
        if key in self.table:
            return self.table[key]
        if default is _MISSING:
            self.key_error(key, "is required")
        return default

    # ------------------------------------------------------------------ scalars
    def string(self, key: str, default=_MISSING, *, nonempty: bool = False) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            self.key_error(key, f"must be a string, got {_type_name(value)}")
        if nonempty and not value.strip():
            self.key_error(key, "must be a non-empty string")
        return value

    def boolean(self, key: str, default=_MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            self.key_error(key, f"must be true or false, got {_type_name(value)}")
        return value

    def integer(self, key: str, default=_MISSING, *, minimum: int | None = None) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.key_error(key, f"must be an integer, got {_type_name(value)}")
        if minimum is not None and value < minimum:
            self.key_error(key, f"must be >= {minimum}, got {value}")
        return int(value)

    def number(
        self,
        key: str,
        default=_MISSING,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        unit: str = "",
    ) -> float:
        value = self._get(key, default)
        if not is_number(value):
            self.key_error(key, f"must be a number, got {_type_name(value)}")
        value = float(value)
        unit = f" {unit}" if unit else ""
        if not math.isfinite(value):
            self.key_error(key, f"must be finite, got {value}")
        if positive and not value > 0:
            self.key_error(key, f"must be > 0{unit}, got {value}")
        if nonnegative and not value >= 0:
            self.key_error(key, f"must be >= 0{unit}, got {value}")
        return value

    # ------------------------------------------------------------------ arrays
    def array(self, key: str, shape: tuple, default=_MISSING, *, allow_inf: bool = False):
        """A float array of ``shape`` (``-1`` for a free dimension, at least one row)."""
        value = self._get(key, default)
        if value is default and not (key in self.table):
            return value
        actual = array_shape(value)
        if actual is None:
            self.key_error(key, f"must be {_shape_phrase(shape)}, got {describe(value)}")
        if len(shape) == 1 and len(actual) == 1 and shape[0] != -1 and actual[0] != shape[0]:
            self.key_error(key, f"must have {shape[0]} entries, got {actual[0]}")
        if len(actual) != len(shape) or any(s not in (-1, a) for s, a in zip(shape, actual)):
            self.key_error(key, f"must be {_shape_phrase(shape)}, got shape {actual}")
        if any(a == 0 for a in actual):
            self.key_error(key, "must not be empty")
        arr = np.asarray(value, dtype=np.float64)
        if np.any(np.isnan(arr)) or (not allow_inf and not np.all(np.isfinite(arr))):
            self.key_error(key, f"must be finite, got {arr.tolist()}")
        return arr

    def number_list(self, key: str, default=_MISSING) -> list[float]:
        """A (possibly empty) list of finite numbers."""
        value = self._get(key, default)
        if not isinstance(value, list) or not all(is_number(v) for v in value):
            self.key_error(key, f"must be a list of numbers, got {describe(value)}")
        out = [float(v) for v in value]
        if not all(math.isfinite(v) for v in out):
            self.key_error(key, f"must be finite, got {out}")
        return out

    def path(self, key: str, base: Path) -> Path:
        """A file path relative to the task file; must exist."""
        text = self.string(key, nonempty=True)
        path = (base / Path(text).expanduser()).resolve()
        if not path.is_file():
            self.key_error(key, f"file '{text}' not found (looked for '{path}')")
        return path

    def quaternion(self, required: bool) -> np.ndarray | None:
        """Unit quaternion (x, y, z, w) from exactly one of quaternion_xyzw / quaternion_wxyz."""
        given = [k for k in ("quaternion_xyzw", "quaternion_wxyz") if k in self.table]
        if len(given) == 2:
            self.fail(
                f"{self.where} gives both quaternion_xyzw and quaternion_wxyz; give exactly one"
            )
        if not given:
            if required:
                self.fail(
                    f"{self.where} needs an orientation: quaternion_xyzw = [x, y, z, w] "
                    f"(Pinocchio order) or quaternion_wxyz = [w, x, y, z]"
                )
            return None
        key = given[0]
        q, norm = unit_quaternion(self.array(key, (4,)))
        if q is None:
            self.key_error(
                key,
                f"must be a unit quaternion (norm 1 within {QUATERNION_TOLERANCE:g}), "
                f"got norm {norm:.9g}",
            )
        return q if key == "quaternion_xyzw" else np.array([q[1], q[2], q[3], q[0]])

    def placement(self, required_orientation: bool = True) -> pin.SE3:
        position = self.array("position", (3,))
        quat = self.quaternion(required_orientation)
        if quat is None:
            quat = np.array([0.0, 0.0, 0.0, 1.0])
        return pin.XYZQUATToSE3(np.concatenate([position, quat]))


def _type_name(value) -> str:
    return describe(value, "toml", lists=False)


def _shape_phrase(shape: tuple) -> str:
    if len(shape) == 1:
        return f"a list of {shape[0]} numbers" if shape[0] != -1 else "a list of numbers"
    rows = "n >= 1" if shape[0] == -1 else str(shape[0])
    return f"a list of {rows} lists of {shape[1]} numbers"


# =========================================================================== sections
_TOP_KEYS = {"name", "description", "object", "environment", "robot", "start", "goal",
             "settings", "bounds", "oracle", "arm"}  # fmt: skip
_OBJECT_KEYS = {"mesh", "points", "scale", "resolution", "sampling", "seed", "sharp_edges",
                "sharp_edge_angle", "mass", "com", "inertia"}  # fmt: skip
_ENV_KEYS = {
    "plane": {"type", "normal", "offset"},
    "box": {"type", "position", "half_extents", "quaternion_xyzw", "quaternion_wxyz"},
    "sphere": {"type", "center", "radius"},
    "capsule": {"type", "p0", "p1", "radius"},
    "mesh": {"type", "mesh", "scale", "position", "quaternion_xyzw", "quaternion_wxyz",
             "resolution", "margin", "bounds", "parts", "threshold"},
}  # fmt: skip
_ROBOT_KEYS = {"points", "normals", "friction", "force_limit"}
_ARM_KEYS = {"robot", "base", "patch_x", "tool_offset_position", "tool_offset_rpy", "point_contact"}
_POSE_KEYS = {"position", "quaternion_xyzw", "quaternion_wxyz", "settle"}
_SETTINGS_KEYS = {"n_steps", "dt", "friction", "friction_edges", "sliding", "quasi_dynamic",
                  "start_tolerance", "goal_tolerance", "gravity"}  # fmt: skip
_BOUNDS_KEYS = {"position", "velocity", "angular_velocity", "force"}
_ORACLE_KEYS = {"d_max", "uniqueness", "time_smoothing", "spatial_disturbances"}


def _scale(reader: _Reader) -> float | np.ndarray:
    if not reader.has("scale"):
        return 1.0
    value = reader.table["scale"]
    if is_number(value):
        s = np.full(3, reader.number("scale"))
    else:
        s = reader.array("scale", (3,))
    if np.any(s <= 0):
        reader.key_error("scale", f"must be > 0, got {reader.table['scale']!r}")
    return float(s[0]) if np.all(s == s[0]) else s


def _read_object(reader: _Reader, base: Path, seed_override: int | None = None):
    """(RigidObject, points (n, 3), mesh or None, sampling seed or None); ``seed_override``
    replaces the file's ``seed``."""
    has_mesh, has_points = reader.has("mesh"), reader.has("points")
    if has_mesh == has_points:
        reader.fail(f"{reader.where} needs exactly one of mesh = '...' or points = '...'")
    scale = _scale(reader)
    mass = reader.number("mass", positive=True, unit="kg")
    com = reader.array("com", (3,), None)
    inertia = reader.array("inertia", (3, 3), None)
    if inertia is not None:
        if not np.allclose(
            inertia, inertia.T, rtol=0, atol=1e-12 * max(1.0, np.abs(inertia).max())
        ):
            reader.key_error("inertia", "must be symmetric")
        eig = np.linalg.eigvalsh(inertia)
        if eig.min() <= 0:
            reader.key_error("inertia", f"must be positive definite, eigenvalues {eig.tolist()}")

    mesh = None
    if has_mesh:
        path = reader.path("mesh", base)
        resolution = reader.number("resolution", 0.005, positive=True, unit="m")
        sampling = reader.string("sampling", "area")
        if sampling not in ("area", "blue_noise"):
            reader.key_error("sampling", f"must be 'area' or 'blue_noise', got {sampling!r}")
        seed = reader.integer("seed", 0, minimum=0) if seed_override is None else seed_override
        try:
            mesh = load_mesh(path, scale=scale)
        except MeshError as exc:
            reader.key_error("mesh", f"cannot be loaded: {exc}")
        sharp_edges = reader.boolean("sharp_edges", False)
        if reader.has("sharp_edge_angle") and not sharp_edges:
            reader.key_error("sharp_edge_angle", "applies only with sharp_edges = true")
        sharp_angle = reader.number("sharp_edge_angle", 30.0, unit="deg")
        if not 0.0 < sharp_angle < 180.0:
            reader.key_error("sharp_edge_angle", f"must be in (0, 180) deg, got {sharp_angle:g}")
        points = sample_surface(mesh, resolution, seed=seed, method=sampling)
        if sharp_edges:
            points = np.concatenate([points, sharp_edge_points(mesh, resolution, sharp_angle)])
        if com is None or inertia is None:
            try:
                props = mass_properties(mesh, mass=mass)
            except MeshError as exc:
                reader.key_error(
                    "mesh", f"gives no mass properties ({exc}); state com and inertia instead"
                )
            com = props.com if com is None else com
            inertia = props.inertia if inertia is None else inertia
        extents = mesh.extents
    else:
        for key in ("resolution", "sampling", "seed", "sharp_edges", "sharp_edge_angle"):
            if reader.has(key):
                reader.key_error(key, "applies only to a mesh object (points are used as given)")
        if seed_override is not None:
            reader.fail(f"{reader.where} is a point cloud: a sampling seed applies only to a mesh "
                        f"object (points are used as given)")
        seed = None
        path = reader.path("points", base)
        try:
            points = load_point_cloud(path)
        except MeshError as exc:
            reader.key_error("points", f"cannot be loaded: {exc}")
        points = points * scale
        if com is None or inertia is None:
            reader.fail(f"{reader.where} com and inertia are required for a point-cloud object")
        extents = points.max(axis=0) - points.min(axis=0)
    size = float(np.linalg.norm(extents))
    body = RigidObject(mass=mass, com=np.array(com), inertia=np.array(inertia), size=size)
    points = np.ascontiguousarray(points, dtype=np.float64)
    points.setflags(write=False)
    return body, points, mesh, seed


def _read_environment(label: str, value, base: Path, cache_dir) -> tuple[EnvironmentPart, ...]:
    if not isinstance(value, list) or not value:
        raise TaskError(
            f"{label}: [[environment]] must be one or more tables "
            f"([[environment]] headers), got {describe(value)}"
        )
    parts = []
    for index, table in enumerate(value, start=1):
        where = f"[[environment]] #{index}"
        reader = _Reader(label, where, table)
        kind = reader.string("type")
        if kind not in _ENV_KEYS:
            reader.key_error("type", f"must be one of {', '.join(sorted(_ENV_KEYS))}, got {kind!r}")
        reader.where = f"[[environment]] #{index} ({kind})"
        reader.check_keys(_ENV_KEYS[kind])
        parts.append(_environment_part(reader, kind, base, cache_dir))
    return tuple(parts)


def _environment_part(reader: _Reader, kind: str, base: Path, cache_dir) -> EnvironmentPart:
    if kind == "plane":
        normal = reader.array("normal", (3,), np.array([0.0, 0.0, 1.0]))
        if np.linalg.norm(normal) < 1e-12:
            reader.key_error("normal", "must be non-zero")
        offset = reader.number("offset", 0.0)
        return EnvironmentPart(kind, HalfSpace(normal, offset))
    if kind == "box":
        half = reader.array("half_extents", (3,))
        if np.any(half <= 0):
            reader.key_error("half_extents", f"must all be > 0, got {half.tolist()}")
        return EnvironmentPart(kind, Box(reader.placement(required_orientation=False), half))
    if kind == "sphere":
        center = reader.array("center", (3,))
        return EnvironmentPart(
            kind, Sphere(center, reader.number("radius", positive=True, unit="m"))
        )
    if kind == "capsule":
        p0, p1 = reader.array("p0", (3,)), reader.array("p1", (3,))
        return EnvironmentPart(
            kind, Capsule(p0, p1, reader.number("radius", positive=True, unit="m"))
        )
    # mesh
    path = reader.path("mesh", base)
    scale = _scale(reader)
    placement = pin.SE3.Identity()
    if reader.has("position") or reader.has("quaternion_xyzw") or reader.has("quaternion_wxyz"):
        if not reader.has("position"):
            reader.key_error("position", "is required with a quaternion")
        placement = reader.placement(required_orientation=False)
    resolution = reader.number("resolution", 0.005, positive=True, unit="m")
    margin = (
        reader.number("margin", None, nonnegative=True, unit="m") if reader.has("margin") else None
    )
    clip = reader.array("bounds", (2, 3), None)
    if clip is not None and np.any(clip[1] <= clip[0]):
        reader.key_error("bounds", f"must have lower < upper, got {clip.tolist()}")
    parts_options = _read_parts(reader)
    try:
        mesh = load_mesh(path, scale=scale).transformed(placement)
    except MeshError as exc:
        reader.key_error("mesh", f"cannot be loaded: {exc}")
    try:
        # Exact distances are attached to every grid (for the index points).
        sdf, _ = mesh_environment(mesh, resolution, parts_options, margin=margin, bounds=clip,
                                  cache_dir=cache_dir)
    except ValueError as exc:
        what = "split into contact parts" if parts_options.mode is not PartsMode.SINGLE \
            else "baked to a grid SDF"
        reader.key_error("mesh", f"cannot be {what}: {exc}")
    # The part keeps the whole mesh: the Coal checks and the viewer use the real geometry.
    return EnvironmentPart(kind, sdf, mesh)


def _read_parts(reader: _Reader) -> PartsOptions:
    """``parts`` ("single" | "components" | "convex") and ``threshold`` (convex only)."""
    mode = reader.string("parts", "single")
    allowed = [m.value for m in PartsMode]
    if mode not in allowed:
        reader.key_error("parts", f"must be one of {', '.join(map(repr, allowed))}, got {mode!r}")
    if reader.has("threshold") and mode != PartsMode.CONVEX.value:
        reader.key_error("threshold", f"applies only to parts = 'convex' (parts is {mode!r})")
    threshold = reader.number("threshold", PartsOptions.threshold, positive=True)
    if threshold > 1.0:
        reader.key_error("threshold", f"must be in (0, 1] (CoACD's relative concavity), got {threshold}")
    return PartsOptions(PartsMode(mode), threshold)


def _read_robot(reader: _Reader) -> RobotContact:
    points = reader.array("points", (-1, 3))
    normals = reader.array("normals", (-1, 3))
    if len(points) != len(normals):
        reader.fail(
            f"{reader.where} points and normals must have the same count, got "
            f"{len(points)} points and {len(normals)} normals"
        )
    norms = np.linalg.norm(normals, axis=1)
    if np.any(norms < 1e-9):
        reader.key_error("normals", f"must be non-zero vectors (row {int(np.argmin(norms)) + 1})")
    friction = reader.number("friction", 1.0, nonnegative=True)
    return RobotContact(points=points, normals=normals, friction=friction)


def _check_robot_contacts(label: str, robot: RobotContact, mesh: TriangleMesh | None, points: np.ndarray):
    """Robot contacts must lie on the object's surface and push into it.

    Mesh object: each contact point within ``ROBOT_CONTACT_TOLERANCE`` of the mesh surface,
    its normal with a negative dot product with the outward normal of the closest face
    (the robot pushes into the object), and within ``ROBOT_NORMAL_TOLERANCE`` of the
    inward normal cone there (a face's normal; between the faces' normals on an edge or a
    vertex). Point-cloud object (no surface orientation is
    known): each point within ``ROBOT_CONTACT_SPACINGS`` cloud spacings of its nearest
    cloud point, and its normal not tangent to the cloud there (|n . local normal| >=
    cos 60 deg, the local normal being the principal axis of least variance of the 16
    nearest cloud points).
    """
    if mesh is not None:
        # Exact closest points on all faces, vectorised (one helper for the whole package).
        from .geometry.surface import closest_points_on_mesh, normal_cone_deviation

        surface, _, distance, face_normal = closest_points_on_mesh(mesh, robot.points)
        tilt = normal_cone_deviation(mesh, robot.points, -robot.normals, surface=surface)
        for j in range(robot.n_points):  # a handful of contacts
            where = f"{label}: [robot] contact {j + 1} (point {robot.points[j].round(6).tolist()})"
            if not distance[j] <= ROBOT_CONTACT_TOLERANCE:
                raise TaskError(f"{where} is {distance[j] * 1e3:.3f} mm from the object's surface "
                                f"(allowed {ROBOT_CONTACT_TOLERANCE * 1e3:g} mm)")
            if not robot.normals[j] @ face_normal[j] < 0.0:
                raise TaskError(f"{where} normal {robot.normals[j].round(6).tolist()} does not point into "
                                f"the object (outward surface normal there {face_normal[j].round(6).tolist()})")
            if not tilt[j] <= ROBOT_NORMAL_TOLERANCE:
                raise TaskError(
                    f"{where} normal {robot.normals[j].round(6).tolist()} is {np.degrees(tilt[j]):.1f} deg from the "
                    f"object's inward normal cone there (nearest face's inward normal "
                    f"{(0.0 - face_normal[j]).round(6).tolist()}; allowed {np.degrees(ROBOT_NORMAL_TOLERANCE):g} deg): "
                    f"a push tilted against the surface needs its friction, so give the surface normal, or put "
                    f"the contact on an edge whose faces bracket it")
        return
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    k = min(16, len(points))
    spacing = float(np.median(tree.query(points, k=2)[0][:, 1])) if len(points) > 1 else 0.0
    allowed = max(ROBOT_CONTACT_SPACINGS * spacing, MIN_PENETRATION_TOLERANCE)
    distance, nearest = tree.query(robot.points, k=k)
    distance, nearest = np.atleast_2d(distance), np.atleast_2d(nearest)
    for j in range(robot.n_points):
        where = f"{label}: [robot] contact {j + 1} (point {robot.points[j].round(6).tolist()})"
        if not distance[j, 0] <= allowed:
            raise TaskError(f"{where} is {distance[j, 0] * 1e3:.3f} mm from the nearest cloud point "
                            f"(allowed {allowed * 1e3:.3g} mm = {ROBOT_CONTACT_SPACINGS:g} cloud spacings)")
        if k >= 3:
            local = points[nearest[j]] - points[nearest[j]].mean(axis=0)
            normal = np.linalg.svd(local, full_matrices=False)[2][-1]
            if abs(robot.normals[j] @ normal) < 0.5:
                raise TaskError(f"{where} normal {robot.normals[j].round(6).tolist()} is tangent to the "
                                f"object's cloud there (local surface normal {normal.round(3).tolist()})")


def _read_force_limit(reader: _Reader, n_steps: int, bounds: Bounds):
    if not reader.has("force_limit"):
        return None
    value = reader.table["force_limit"]
    limit = np.full(n_steps, reader.number("force_limit")) if is_number(value) else reader.array(
        "force_limit", (n_steps,))
    if np.any(limit <= 0) or np.any(limit < bounds.force[0]):
        reader.key_error("force_limit", f"must be > 0 and >= [bounds] force lower {bounds.force[0]} N, "
                                        f"got {limit.tolist()}")
    return limit


def _read_arm(reader: _Reader) -> TaskArm:
    robot = reader.string("robot", "panda", nonempty=True)
    base = None
    if reader.has("base"):
        x, y, z, yaw = reader.array("base", (4,))
        base = pin.SE3(pin.utils.rotate("z", float(yaw)), np.array([x, y, z]))
    patch_x = None
    if reader.has("patch_x"):
        v = reader.array("patch_x", (3,))
        if np.linalg.norm(v) < 1e-9:
            reader.key_error("patch_x", "must be non-zero")
        patch_x = tuple(float(c) for c in v)
    tool_offset = None
    if reader.has("tool_offset_position") or reader.has("tool_offset_rpy"):
        position = reader.array("tool_offset_position", (3,), np.zeros(3))
        rpy = reader.array("tool_offset_rpy", (3,), np.zeros(3))
        tool_offset = pin.SE3(pin.rpy.rpyToMatrix(rpy), position)
    point_contact = reader.boolean("point_contact", False)
    return TaskArm(robot, base, patch_x, tool_offset, point_contact)


def _read_bounds(reader: _Reader) -> Bounds:
    default = Bounds()
    kwargs = {}
    for key in ("position", "velocity"):
        arr = reader.array(key, (2, 3), None, allow_inf=True)
        if arr is not None:
            if np.any(arr[0] > arr[1]):
                reader.key_error(key, f"must have lower <= upper, got {arr.tolist()}")
            kwargs[key] = arr
    kwargs["angular_velocity"] = reader.number(
        "angular_velocity", default.angular_velocity, positive=True, unit="rad/s"
    )
    force = reader.array("force", (2,), None)
    if force is not None:
        if not (0.0 <= force[0] < force[1]):
            reader.key_error("force", f"must satisfy 0 <= lower < upper (N), got {force.tolist()}")
        kwargs["force"] = (float(force[0]), float(force[1]))
    return Bounds(**kwargs)


def _read_oracle(reader: _Reader) -> OracleOptions:
    default = OracleOptions()
    disturbances = reader.number_list("spatial_disturbances", list(default.spatial_disturbances))
    if any(v <= 0 for v in disturbances):
        reader.key_error("spatial_disturbances", f"must all be > 0, got {disturbances}")
    return OracleOptions(
        d_max=reader.number("d_max", default.d_max, positive=True, unit="m"),
        uniqueness=reader.number("uniqueness", default.uniqueness, positive=True, unit="m"),
        time_smoothing=reader.integer("time_smoothing", default.time_smoothing, minimum=0),
        spatial_disturbances=tuple(disturbances),
    )


def _check_pose(label, name, placement, bounds, environment, points, tolerance):
    lo, hi = bounds.position
    p = placement.translation
    if np.any(p < lo) or np.any(p > hi):
        raise TaskError(
            f"{label}: [{name}] position {p.tolist()} lies outside [bounds] position "
            f"{bounds.position.tolist()}"
        )
    world = points @ placement.rotation.T + p
    phi, worst = exact_deepest(environment, world)  # the grid's concave edges are not judged
    allowed = max(tolerance, MIN_PENETRATION_TOLERANCE)
    if not phi >= -allowed:
        raise TaskError(
            f"{label}: [{name}] pose penetrates the environment by {-phi * 1e3:.3f} mm "
            f"(min phi {phi:.6g} m at object point {points[worst].round(6).tolist()}; "
            f"allowed {allowed * 1e3:.3g} mm = {name}_tolerance)"
        )


# =========================================================================== loading
def load_task(path: str | os.PathLike, *, cache_dir: str | os.PathLike | None = None,
              seed: int | None = None) -> Task:
    """Load and validate a task file (TOML; schema in the module docstring).

    Parameters:
        path: the task file. Paths inside it are relative to its folder.
        cache_dir: disk cache for baked mesh environments (default: GridSDF's default,
            ``$STOCS_PIN_CACHE`` or ``~/.cache/stocs_pin``).
        seed: point-cloud sampling seed (int >= 0) replacing the file's ``[object] seed``
            (mesh objects only); None keeps the file's.

    Raises:
        TaskError: the file is missing or not TOML, or any key or value is invalid; the
            message starts with the file name and names the table and key.
    """
    path = Path(path).expanduser().resolve()
    label = path.name
    if not path.is_file():
        raise TaskError(f"{label}: task file '{path}' does not exist or is not a file")
    try:
        with path.open("rb") as stream:
            data = tomllib.load(stream)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{label}: invalid TOML ({exc})") from None
    except OSError as exc:
        raise TaskError(f"{label}: cannot be read ({exc})") from None
    base = path.parent

    top = _Reader(label, "top level:", data, _TOP_KEYS)
    name = top.string("name", nonempty=True)
    description = top.string("description", "")
    for table in ("object", "start", "goal"):
        if table not in data:
            top.fail(f"missing required table [{table}]")
    if "environment" not in data:
        top.fail("missing required [[environment]] table (one per environment part)")

    def section(key: str, allowed: set[str]) -> _Reader:
        return _Reader(label, f"[{key}]", data.get(key, {}), allowed)

    settings = section("settings", _SETTINGS_KEYS)
    n_steps = settings.integer("n_steps", 11, minimum=2)
    dt = settings.number("dt", 0.1, positive=True, unit="s")
    friction = settings.number("friction", 1.0, nonnegative=True)
    friction_edges = settings.integer("friction_edges", 6, minimum=4)
    if friction_edges % 2:
        settings.key_error("friction_edges", f"must be even, got {friction_edges}")
    sliding = settings.boolean("sliding", True)
    quasi_dynamic = settings.boolean("quasi_dynamic", True)
    start_tolerance = settings.number("start_tolerance", 1e-3, nonnegative=True, unit="m")
    goal_tolerance = settings.number("goal_tolerance", 1e-3, nonnegative=True, unit="m")
    gravity = settings.array("gravity", (3,), GRAVITY.copy())

    bounds = _read_bounds(section("bounds", _BOUNDS_KEYS))
    oracle = _read_oracle(section("oracle", _ORACLE_KEYS))
    pose_readers = {key: section(key, _POSE_KEYS) for key in ("start", "goal")}
    poses = {key: reader.placement() for key, reader in pose_readers.items()}
    settle = {key: reader.boolean("settle", False) for key, reader in pose_readers.items()}
    robot = force_limit = None
    if "robot" in data:
        robot_reader = section("robot", _ROBOT_KEYS)
        robot = _read_robot(robot_reader)
        force_limit = _read_force_limit(robot_reader, n_steps, bounds)
    arm = _read_arm(section("arm", _ARM_KEYS)) if "arm" in data else None
    if arm is not None and robot is None:
        top.fail("[arm] needs a [robot] contact patch to map")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise TaskError(f"{label}: the sampling seed must be an integer >= 0, got {seed!r}")
    body, points, mesh, sample_seed = _read_object(section("object", _OBJECT_KEYS), base,
                                                   None if seed is None else int(seed))
    if robot is not None:
        _check_robot_contacts(label, robot, mesh, points)
    parts = _read_environment(label, data["environment"], base, cache_dir)
    environment = parts[0].sdf if len(parts) == 1 else Union([p.sdf for p in parts])

    # Set down on the mesh's vertices too: the cloud misses a box's corners. On a scanned
    # table box_push's goal, settled on its cloud alone, held a corner 0.14-0.46 mm in the
    # table (cloud seeds 0-3), so the solver's touch points (the mesh vertices it rests on)
    # started inside it.
    rest_points = points if mesh is None else np.vstack([points, mesh.vertices])
    for key in (k for k, wanted in settle.items() if wanted):
        try:
            poses[key] = settled_placement(environment, rest_points, poses[key], body.com, gravity)
        except ValueError as exc:
            pose_readers[key].key_error("settle", f"= true, but the pose cannot be settled: {exc}")
    start, goal = poses["start"], poses["goal"]
    _check_pose(label, "start", start, bounds, environment, points, start_tolerance)
    _check_pose(label, "goal", goal, bounds, environment, points, goal_tolerance)

    try:
        problem = TrajectoryProblem(
            environment=environment,
            body=body,
            robot=robot,
            start=start,
            goal=goal,
            start_tolerance=start_tolerance,
            goal_tolerance=goal_tolerance,
            n_steps=n_steps,
            dt=dt,
            friction=friction,
            friction_edges=friction_edges,
            sliding=sliding,
            quasi_dynamic=quasi_dynamic,
            bounds=bounds,
            gravity=gravity,
            robot_force_limit=force_limit,
        )
    except (TypeError, ValueError) as exc:  # pragma: no cover - the checks above come first
        raise TaskError(f"{label}: {exc}") from None
    return Task(
        name=name,
        description=description,
        source=path,
        problem=problem,
        points=points,
        mesh=mesh,
        oracle=oracle,
        environment_parts=parts,
        arm=arm,
        seed=sample_seed,
    )


def builtin_tasks() -> dict[str, Path]:
    """The built-in task files ``models/tasks/*.toml``, by file stem, sorted by name."""
    return {p.stem: p for p in sorted(TASKS_DIR.glob("*.toml"))}


def load_builtin(name: str, **kwargs) -> Task:
    """Load the built-in task ``name`` (a key of :func:`builtin_tasks`)."""
    tasks = builtin_tasks()
    if name not in tasks:
        raise TaskError(
            f"unknown built-in task {name!r}{did_you_mean(name, tasks)}; available: {', '.join(tasks) or 'none'}"
        )
    return load_task(tasks[name], **kwargs)


def resolve_task(spec: str | os.PathLike, **kwargs) -> Task:
    """Load a task named on a command line: a built-in name, else a task file.

    ``spec`` is a key of :func:`builtin_tasks` (tried first), or a path: it ends in
    ``.toml``, contains a folder separator, or names an existing file. Anything else is
    taken as a mistyped built-in name, and the error suggests the nearest ones.
    ``kwargs`` go to :func:`load_task` (``seed``, ``cache_dir``).
    """
    text = os.fspath(spec)
    if text in builtin_tasks():
        return load_builtin(text, **kwargs)
    looks_like_path = text.endswith(".toml") or os.sep in text or "/" in text or Path(text).is_file()
    return load_task(text, **kwargs) if looks_like_path else load_builtin(text, **kwargs)
