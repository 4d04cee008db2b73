"""The paper's benchmark task schema (``tasks.json``) mapped onto stocs_pin objects.

:func:`load_paper_tasks` reads any folder holding a ``tasks.json`` of the paper's schema
(``/work/shared/models/paper`` is the paper's twelve Table II tasks) and builds, per task,
a :class:`PaperTask`: our :class:`~stocs_pin.tasks.Task` (problem, point cloud, mesh,
oracle parameters, environment parts), the paper's Table II row (or None), whether the
object is a generated stand-in, and notes on every choice the mapping made.

Schema (one table per task name; SI units; mesh paths relative to the folder)::

    "<task name>": {
      "paper_table_II": {"task", "points", "outer_iters", "avg_index_points", "time_s"},  # optional
      "environment": {"name", "mesh", "mesh_available"?, "transform": {"scale", "translation"},
                      "sdf_grid_resolution"},
      "object": {"name", "mesh", "mesh_available"?, "scale", "point_cloud_resolution", "mass",
                 "com"?, "inertia"?},
      "task": {"kind", "start": {"quaternion_wxyz", "position"}, "goal": {...},
               "start_relaxation", "goal_relaxation", "robot_contact_points",
               "robot_contact_inward_normals", "position_bounds", "velocity_bounds"},
      "settings": {"time_steps_N", "dt", "mu_env", "mu_robot", "friction_pyramid_facets",
                   "complementarity_threshold", "velocity_complementarity", "dynamics",
                   "outer_iterations_max", "force_bounds",
                   "oracle": {"active_threshold", "uniqueness_threshold",
                              "time_smoothing_steps", "spatial_disturbances"}}
    }

Keys marked ``?`` may be absent (or null). Unknown keys are errors (with a "did you mean"
hint). Every error is a :class:`PaperTaskError` (a ``ValueError``) whose message starts
with the ``tasks.json`` path and names the key, e.g.
``.../tasks.json: plane_cube.settings.dt must be > 0, got -0.1``.

The mapping
-----------
- Environment: the mesh is transformed ``v_w = scale * v + translation`` (scale first).
  A box-shaped mesh of an environment named ``plane`` (the paper's
  ``environments/plane/cube.off``, the unit cube, with its transform the slab
  [0,1] x [0,1] x [-0.25, 0]) becomes the exact half-space below its top face,
  :class:`~stocs_pin.geometry.sdf.HalfSpace` ``z <= 0``: on the slab's footprint, which
  holds the tasks' position bounds, it equals the slab's signed distance above the slab and
  down to half its depth inside it, with the exact gradient, and needs no grid. Any other
  environment is baked by :meth:`GridSDF.from_mesh` on the transformed mesh at
  ``sdf_grid_resolution`` (cached on disk; open meshes such as the sofa and the shelf are
  closed by the grid code, which warns).
- Object: the mesh is scaled by ``scale``; the point cloud is sampled with
  :func:`~stocs_pin.geometry.pointcloud.sample_surface` at ``point_cloud_resolution``
  (``n = round(area / resolution**2)``, which gives other counts than the paper's: both
  are reported). Mass from the file; **centre of mass and inertia computed from the mesh
  with that mass** (the file's values are placeholders, see ``SOURCES.md``; they are kept
  in :attr:`PaperTask.file_com` / :attr:`PaperTask.file_inertia` for comparison only).
- Robot: contact points and inward normals (object frame), ``mu_robot`` as its friction.
- Poses: ``quaternion_wxyz`` (w, x, y, z) is converted to Pinocchio's (x, y, z, w) and a
  ``pin.SE3``; unit norm is checked (within 1e-5, the file rounds to 8 digits) and the
  quaternion normalised.
- Relaxations: our ``start_tolerance`` / ``goal_tolerance`` are infinity-norm bounds on
  both the position error (m) and the rotation error ``log3`` (rad); the paper's
  ``start_relaxation`` / ``goal_relaxation`` value is used for both.
- Settings: ``time_steps_N`` -> ``n_steps`` (poses; N = 11 is the paper's T = 10
  intervals), ``dt``, ``mu_env`` -> ``friction``, ``friction_pyramid_facets`` ->
  ``friction_edges``, ``velocity_complementarity`` -> ``sliding``, ``dynamics`` ->
  ``quasi_dynamic`` (``"quasi_dynamic"`` or ``"quasi_static"``), position / velocity /
  force bounds -> :class:`~stocs_pin.problem.Bounds` (the file has no angular-velocity
  bound: our default pi rad/s is kept), oracle ``active_threshold`` -> ``d_max``,
  ``uniqueness_threshold`` -> ``uniqueness``, ``time_smoothing_steps`` ->
  ``time_smoothing``, ``spatial_disturbances``; ``outer_iterations_max`` ->
  :attr:`PaperTask.max_outer_iterations` (passed to ``stocs_options_for``);
  ``complementarity_threshold`` -> :attr:`PaperTask.complementarity_threshold` (used by the
  benchmark's physics check).

Stand-ins
---------
Objects whose mesh is missing (``mesh_available: false``, file absent) are generated:
the koala as a :func:`~stocs_pin.geometry.shapes.blob` of 0.125 x 0.116 x 0.187 m (the
paper's koala contact points sit 0.186 m above its base and 0.06 m off its axis), the
basket as an :func:`~stocs_pin.geometry.shapes.open_basket` of 0.36 x 0.24 x 0.22 m (the
paper's contacts sit at x = 0.178 m, z = 0.19-0.21 m on its side). They are sampled to
the paper's point count when the file gives one (67,359 and 71,961), else at the
resolution. The file's start and goal poses are rest poses of the real object, so the
stand-in is fitted to rest at both, with the task's poses unchanged (``_fit_stand_in``):
the basket (:attr:`StandIn.stands_on_base`) is expressed level at the start pose, the
object frame is shifted so that the start pose rests on the environment (smallest signed
distance of the cloud 0), and the vertices that penetrate the environment at the goal
pose are projected onto its surface (the koala's goal pose sinks the blob 3.9 mm into
the plane: flattened, it gets a contact patch under its centre of mass; without it,
neither stand-in could rest at its goal, ``tools/check_rest_poses.py``). The robot
contact points are then projected onto the stand-in's surface (closest surface point;
inward normal = minus the outward face normal there). :attr:`PaperTask.stand_in` is
True and the notes give the shift and the projection distances.

Validation
----------
The start and goal poses are checked against the environment: the cloud's smallest
signed distance at each is stored in :attr:`PaperTask.start_check` /
:attr:`PaperTask.goal_check`; a pose penetrating deeper than its tolerance is *reported*
(``ok`` False and a note), never fixed.

Public API: :func:`load_paper_tasks`, :func:`read_tasks_json`, :class:`PaperTask`,
:class:`PaperRow`, :class:`PoseCheck`, :class:`StandIn`, :class:`PaperTaskError`,
:func:`closest_points_on_mesh`, :data:`PAPER_TABLE_I`, :data:`TABLE_I_ORACLES`, :data:`DEFAULT_MODELS_DIR`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .geometry import shapes
from .geometry.mass import MassProperties, mass_properties
from .geometry.mesh import MeshError, TriangleMesh, load_mesh
from .geometry.pointcloud import sample_count, sample_surface
from .geometry.sdf import HalfSpace, SignedDistanceField
from .oracle import OracleKind, OracleOptions
from .problem import Bounds, RigidObject, RobotContact, TrajectoryProblem
from .tasks import EnvironmentPart, Task, clearance, rest_placement
from .validation import QUATERNION_TOLERANCE, array_shape, describe, did_you_mean, is_number, unit_quaternion

__all__ = [
    "DEFAULT_MODELS_DIR",
    "PAPER_TABLE_I",
    "TABLE_I_ORACLES",
    "PaperRow",
    "PaperTask",
    "PaperTaskError",
    "PoseCheck",
    "StandIn",
    "closest_points_on_mesh",
    "load_paper_tasks",
    "read_tasks_json",
]

#: The repository root (``stocs_pin/..``).
REPO_ROOT = Path(__file__).resolve().parents[1]
#: ``../shared/models/paper`` relative to the repository root (or ``$STOCS_PAPER_MODELS``).
DEFAULT_MODELS_DIR = Path(
    os.environ.get("STOCS_PAPER_MODELS", REPO_ROOT.parent / "shared" / "models" / "paper")
)
TASKS_FILE = "tasks.json"

#: The five oracles of the paper's Table I, in its column order.
TABLE_I_ORACLES = (
    OracleKind.MVO,
    OracleKind.TAMVO,
    OracleKind.TAMVO_SD,
    OracleKind.TAMVO_TS,
    OracleKind.TAMVO_SD_TS,
)
#: The paper's Table I: success rate of each oracle over its twelve tasks.
PAPER_TABLE_I = {
    OracleKind.MVO: 0.75,
    OracleKind.TAMVO: 0.42,
    OracleKind.TAMVO_SD: 0.92,
    OracleKind.TAMVO_TS: 0.58,
    OracleKind.TAMVO_SD_TS: 1.0,
}

#: Smallest penetration tolerance of the start/goal check, m (absorbs round-off).
MIN_PENETRATION_TOLERANCE = 1e-6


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

_DISPLAY_ENVIRONMENT = {"fractal": "Curve"}
_DISPLAY_OBJECT = {"cube": "Box"}


class PaperTaskError(ValueError):
    """A ``tasks.json`` is missing or invalid; the message names the file and the key."""


# =========================================================================== records
@dataclass(frozen=True)
class PaperRow:
    """The paper's Table II row of a task."""

    task: str
    points: int
    outer_iters: int
    avg_index_points: float
    time_s: float


@dataclass(frozen=True)
class PoseCheck:
    """Smallest signed distance of the object's cloud at a start or goal pose.

    Attributes:
        pose: ``"start"`` or ``"goal"``.
        clearance: ``min phi`` over the cloud at the pose, m (negative: penetration).
        tolerance: the pose's relaxation (m).
    """

    pose: str
    clearance: float
    tolerance: float

    @property
    def penetration(self) -> float:
        return max(0.0, -self.clearance)

    @property
    def ok(self) -> bool:
        """True if the pose penetrates no deeper than its tolerance."""
        return self.clearance >= -max(self.tolerance, MIN_PENETRATION_TOLERANCE)

    def describe(self) -> str:
        if self.ok:
            state = "touches" if abs(self.clearance) <= 1e-4 else (
                "floats" if self.clearance > 0 else "penetrates (within tolerance)")
        else:
            state = "PENETRATES BEYOND ITS TOLERANCE"
        return (f"{self.pose} {state}: min phi {self.clearance * 1e3:+.3f} mm "
                f"(tolerance {self.tolerance * 1e3:g} mm)")


@dataclass(frozen=True, eq=False)
class PaperTask:
    """One task of a ``tasks.json``, mapped onto our objects.

    Attributes:
        name: the task's key in the file.
        task: our task (problem, cloud, mesh, oracle parameters, environment parts).
        paper: the paper's Table II row, or None when the file has none.
        stand_in: True if the object mesh was missing and a generated stand-in is used.
        notes: human-readable notes on the mapping (stand-in, projections, validation).
        environment_name, object_name, kind: as in the file (``kind``: pushing, ...).
        max_outer_iterations: the file's ``outer_iterations_max``.
        complementarity_threshold: the file's ``complementarity_threshold``.
        mass: the object's mass properties computed from the mesh (with the file's mass).
        file_com, file_inertia: the file's values (placeholders; not used), or None.
        object_shift: translation applied to a stand-in's object frame, m (zero otherwise).
        robot_offsets: distance of each of the file's robot contact points to the object
            surface, m (moved by that much onto a stand-in's surface).
        start_check, goal_check: the start/goal validation.
        environment_exact: True if the environment is an exact primitive (the plane's
            half-space), False for a baked grid.
    """

    name: str
    task: Task
    paper: PaperRow | None
    stand_in: bool
    notes: tuple[str, ...]
    environment_name: str
    object_name: str
    kind: str
    max_outer_iterations: int
    complementarity_threshold: float
    mass: MassProperties
    file_com: np.ndarray | None
    file_inertia: np.ndarray | None
    object_shift: np.ndarray
    robot_offsets: np.ndarray
    start_check: PoseCheck
    goal_check: PoseCheck
    environment_exact: bool
    _extra: dict = field(default_factory=dict, repr=False)

    @property
    def problem(self) -> TrajectoryProblem:
        return self.task.problem

    @property
    def points(self) -> np.ndarray:
        return self.task.points

    @property
    def n_points(self) -> int:
        return self.task.n_points

    @property
    def paper_points(self) -> int | None:
        return None if self.paper is None else self.paper.points

    @property
    def valid(self) -> bool:
        """True if neither the start nor the goal penetrates deeper than its tolerance."""
        return self.start_check.ok and self.goal_check.ok

    @property
    def display_environment(self) -> str:
        return _DISPLAY_ENVIRONMENT.get(self.environment_name, self.environment_name.capitalize())

    @property
    def display_object(self) -> str:
        return _DISPLAY_OBJECT.get(self.object_name, self.object_name.capitalize())

    def stocs_options(self, kind: OracleKind | None = None, **overrides):
        """``stocs_options_for(task, kind, max_outer_iterations=<file's value>, ...)``."""
        from .stocs import stocs_options_for

        overrides.setdefault("max_outer_iterations", self.max_outer_iterations)
        return stocs_options_for(self.task, kind, **overrides)

    def report(self) -> list[str]:
        """Lines describing the mapping (counts, stand-in, mass, validation, notes)."""
        paper = f"{self.paper_points}" if self.paper_points is not None else "n/a"
        lines = [
            f"{self.name}: {self.display_environment} / {self.display_object} / {self.kind}"
            f"{'  [STAND-IN object]' if self.stand_in else ''}",
            f"  points: ours {self.n_points} (sampled), paper {paper}; T = "
            f"{self.problem.n_steps} poses, dt {self.problem.dt:g} s; environment "
            f"{'exact half-space' if self.environment_exact else 'grid SDF'}",
            f"  mass {self.mass.mass:g} kg (file); com {np.round(self.mass.com, 5).tolist()} m and "
            f"inertia eigenvalues {np.round(np.linalg.eigvalsh(self.mass.inertia), 8).tolist()} "
            f"kg m^2 computed from the mesh",
            f"  {self.start_check.describe()}; {self.goal_check.describe()}",
        ]
        lines += [f"  note: {n}" for n in self.notes]
        return lines


# =========================================================================== file reading
_MISSING = object()


class _Node:
    """Typed access to one JSON object, with errors naming the file and the key path."""

    def __init__(self, label: str, path: str, value: Any, allowed: set[str] | None = None):
        self.label, self.path = label, path
        if not isinstance(value, dict):
            self.fail(f"{path or 'top level'} must be an object ({{...}}), got {_json(value)}")
        self.value = value
        if allowed is not None:
            for key in value:
                if key not in allowed:
                    self.fail(f"{self.key(key)} is an unknown key{did_you_mean(key, allowed)}; allowed: "
                              f"{', '.join(sorted(allowed))}")

    def fail(self, message: str):
        raise PaperTaskError(f"{self.label}: {message}")

    def key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.value and self.value[key] is not None

    def raw(self, key: str, default=_MISSING):
        if key in self.value and self.value[key] is not None:
            return self.value[key]
        if default is _MISSING:
            self.fail(f"{self.key(key)} is required")
        return default

    def child(self, key: str, allowed: set[str] | None = None) -> _Node:
        return _Node(self.label, self.key(key), self.raw(key), allowed)

    def string(self, key: str) -> str:
        value = self.raw(key)
        if not isinstance(value, str) or not value.strip():
            self.fail(f"{self.key(key)} must be a non-empty string, got {_json(value)}")
        return value

    def boolean(self, key: str, default=_MISSING) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            self.fail(f"{self.key(key)} must be true or false, got {_json(value)}")
        return value

    def number(self, key: str, *, positive=False, nonnegative=False, default=_MISSING) -> float:
        value = self.raw(key, default)
        if not is_number(value) or not math.isfinite(float(value)):
            self.fail(f"{self.key(key)} must be a finite number, got {_json(value)}")
        value = float(value)
        if positive and not value > 0:
            self.fail(f"{self.key(key)} must be > 0, got {value:g}")
        if nonnegative and not value >= 0:
            self.fail(f"{self.key(key)} must be >= 0, got {value:g}")
        return value

    def integer(self, key: str, minimum: int | None = None) -> int:
        value = self.raw(key)
        if isinstance(value, bool) or not (isinstance(value, int) or
                                           (isinstance(value, float) and value.is_integer())):
            self.fail(f"{self.key(key)} must be an integer, got {_json(value)}")
        value = int(value)
        if minimum is not None and value < minimum:
            self.fail(f"{self.key(key)} must be >= {minimum}, got {value}")
        return value

    def array(self, key: str, shape: tuple[int, ...], default=_MISSING) -> np.ndarray:
        """A finite float array of ``shape`` (``-1``: any size >= 1)."""
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        actual = array_shape(value)
        if (actual is None or len(actual) != len(shape)
                or any(s not in (-1, a) for s, a in zip(shape, actual)) or 0 in actual):
            want = " x ".join("n" if s == -1 else str(s) for s in shape)
            got = f"shape {' x '.join(map(str, actual))}" if actual else _json(value)
            self.fail(f"{self.key(key)} must be a {want} array of numbers, got {got}")
        arr = np.asarray(value, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            self.fail(f"{self.key(key)} must be finite, got {arr.tolist()}")
        return arr

    def scale(self, key: str) -> np.ndarray:
        value = self.raw(key)
        arr = np.full(3, self.number(key)) if is_number(value) else self.array(key, (3,))
        if np.any(arr <= 0):
            self.fail(f"{self.key(key)} must be > 0, got {arr.tolist()}")
        return arr

    def file(self, key: str, base: Path) -> Path:
        return (base / Path(self.string(key)).expanduser()).resolve()


def _json(value) -> str:
    return describe(value, "json")


_TOP_KEYS = {"paper_table_II", "environment", "object", "task", "settings"}
_ROW_KEYS = {"task", "points", "outer_iters", "avg_index_points", "time_s"}
_ENV_KEYS = {"name", "mesh", "mesh_available", "transform", "sdf_grid_resolution"}
_TRANSFORM_KEYS = {"scale", "translation"}
_OBJECT_KEYS = {"name", "mesh", "mesh_available", "scale", "point_cloud_resolution", "mass", "com",
                "inertia"}
_TASK_KEYS = {"kind", "start", "goal", "start_relaxation", "goal_relaxation", "robot_contact_points",
              "robot_contact_inward_normals", "position_bounds", "velocity_bounds"}
_POSE_KEYS = {"quaternion_wxyz", "position"}
_SETTINGS_KEYS = {"time_steps_N", "dt", "mu_env", "mu_robot", "friction_pyramid_facets",
                  "complementarity_threshold", "velocity_complementarity", "dynamics",
                  "outer_iterations_max", "oracle", "force_bounds"}
_ORACLE_KEYS = {"active_threshold", "uniqueness_threshold", "time_smoothing_steps",
                "spatial_disturbances"}
_DYNAMICS = {"quasi_dynamic": True, "quasi_static": False}


def read_tasks_json(models_dir: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    """``(path, data)`` of ``models_dir/tasks.json``: a JSON object of task tables.

    Raises:
        PaperTaskError: the folder or file is missing, not JSON, or not an object of objects.
    """
    folder = Path(models_dir).expanduser()
    path = folder / TASKS_FILE
    if not folder.is_dir():
        raise PaperTaskError(f"{path}: the models folder '{folder}' does not exist")
    if not path.is_file():
        raise PaperTaskError(f"{path}: no {TASKS_FILE} in the models folder '{folder}'")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise PaperTaskError(f"{path}: not valid JSON ({exc})") from None
    except OSError as exc:
        raise PaperTaskError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(data, dict) or not data:
        raise PaperTaskError(f"{path}: must be a non-empty JSON object of task tables, "
                             f"got {_json(data)}")
    for name, table in data.items():
        if not isinstance(table, dict):
            raise PaperTaskError(f"{path}: {name} must be an object (a task table), got "
                                 f"{_json(table)}")
    return path, data


# =========================================================================== geometry helpers
def closest_points_on_mesh(mesh: TriangleMesh, points: np.ndarray):
    """Closest surface points of ``mesh`` to a few query ``points`` (k, 3), exactly.

    Vectorised over all faces (and the k points, which are meant to be few, e.g. robot
    contacts): for each face the closest point is the projection onto its plane when that
    falls inside the triangle, else the closest point on one of its three edges.

    Returns:
        ``(closest (k, 3), face index (k,), distance (k,), outward face normal (k, 3))``.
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
    face = np.argmin(best_d2, axis=1)
    rows = np.arange(len(p))
    return best[rows, face], face, np.sqrt(best_d2[rows, face]), mesh.face_normals[face]


def _box_corners(mesh: TriangleMesh) -> np.ndarray | None:
    """(2, 3) bounds if ``mesh`` is a closed axis-aligned box (8 corner vertices), else None."""
    lo, hi = mesh.bounds
    if mesh.n_vertices != 8 or not mesh.is_watertight() or np.any(hi - lo <= 0):
        return None
    v = mesh.vertices
    at_corner = np.all(np.isclose(v, lo, atol=1e-12) | np.isclose(v, hi, atol=1e-12), axis=1)
    corners = {tuple(np.isclose(row, hi, atol=1e-12)) for row in v}
    return np.stack([lo, hi]) if at_corner.all() and len(corners) == 8 else None


# =========================================================================== loading
def load_paper_tasks(
    models_dir: str | os.PathLike = DEFAULT_MODELS_DIR,
    names=None,
    *,
    cache_dir: str | os.PathLike | None = None,
    seed: int = 0,
) -> dict[str, PaperTask]:
    """Map the tasks of ``models_dir/tasks.json`` onto our objects.

    Parameters:
        models_dir: a folder holding a ``tasks.json`` of the paper's schema (module
            docstring); mesh paths in it are relative to this folder.
        names: task names to load (default: all, in file order). Unknown names raise.
        cache_dir: disk cache of baked grid SDFs (default: GridSDF's default).
        seed: point-cloud sampling seed.

    Returns:
        ``{name: PaperTask}`` in file order (or in the order of ``names``).

    Raises:
        PaperTaskError: a missing/invalid file or key (the message names the file and key),
            a mesh that cannot be loaded, or an unknown task name.
    """
    path, data = read_tasks_json(models_dir)
    label = str(path)
    folder = path.parent
    if names is None:
        names = list(data)
    else:
        names = list(names)
        for name in names:
            if name not in data:
                raise PaperTaskError(f"{label}: no task named '{name}'{did_you_mean(name, data)}; available: "
                                     f"{', '.join(data)}")
    env_cache: dict = {}
    return {name: _load_one(label, folder, name, data[name], env_cache, cache_dir, seed)
            for name in names}


def _load_one(label, folder, name, table, env_cache, cache_dir, seed) -> PaperTask:
    top = _Node(label, name, table, _TOP_KEYS)
    notes: list[str] = []
    paper = _read_row(top.child("paper_table_II", _ROW_KEYS)) if top.has("paper_table_II") else None

    # ---------------------------------------------------------------- settings
    st = top.child("settings", _SETTINGS_KEYS)
    n_steps = st.integer("time_steps_N", minimum=2)
    dt = st.number("dt", positive=True)
    mu_env = st.number("mu_env", nonnegative=True)
    mu_robot = st.number("mu_robot", nonnegative=True)
    facets = st.integer("friction_pyramid_facets", minimum=4)
    if facets % 2:
        st.fail(f"{st.key('friction_pyramid_facets')} must be even, got {facets}")
    comp_threshold = st.number("complementarity_threshold", positive=True)
    sliding = st.boolean("velocity_complementarity")
    dynamics = st.string("dynamics")
    if dynamics not in _DYNAMICS:
        st.fail(f"{st.key('dynamics')} must be one of {', '.join(sorted(_DYNAMICS))}, "
                f"got {dynamics!r}")
    outer_max = st.integer("outer_iterations_max", minimum=1)
    force = st.array("force_bounds", (2,))
    if not 0.0 <= force[0] < force[1]:
        st.fail(f"{st.key('force_bounds')} must satisfy 0 <= lower < upper (N), got {force.tolist()}")
    orc = st.child("oracle", _ORACLE_KEYS)
    disturbances = orc.raw("spatial_disturbances")
    if not isinstance(disturbances, list) or not all(is_number(v) and v > 0 for v in disturbances):
        orc.fail(f"{orc.key('spatial_disturbances')} must be a list of positive numbers, got "
                 f"{_json(disturbances)}")
    try:
        oracle = OracleOptions(
            d_max=orc.number("active_threshold", positive=True),
            uniqueness=orc.number("uniqueness_threshold", positive=True),
            time_smoothing=orc.integer("time_smoothing_steps", minimum=0),
            spatial_disturbances=tuple(float(v) for v in disturbances),
        )
    except ValueError as exc:  # pragma: no cover - the checks above come first
        orc.fail(f"{orc.path}: {exc}")

    # ---------------------------------------------------------------- task
    tk = top.child("task", _TASK_KEYS)
    kind = tk.string("kind")
    start = _read_pose(tk.child("start", _POSE_KEYS))
    goal = _read_pose(tk.child("goal", _POSE_KEYS))
    start_tol = tk.number("start_relaxation", nonnegative=True)
    goal_tol = tk.number("goal_relaxation", nonnegative=True)
    robot_points = tk.array("robot_contact_points", (-1, 3))
    robot_normals = tk.array("robot_contact_inward_normals", (-1, 3))
    if len(robot_points) != len(robot_normals):
        tk.fail(f"{tk.key('robot_contact_points')} and {tk.key('robot_contact_inward_normals')} "
                f"must have the same count, got {len(robot_points)} and {len(robot_normals)}")
    norms = np.linalg.norm(robot_normals, axis=1)
    if np.any(norms < 1e-9):
        tk.fail(f"{tk.key('robot_contact_inward_normals')} row {int(np.argmin(norms))} is zero")
    robot_normals = robot_normals / norms[:, None]
    bounds_arrays = {}
    for key in ("position_bounds", "velocity_bounds"):
        arr = tk.array(key, (2, 3))
        if np.any(arr[0] > arr[1]):
            tk.fail(f"{tk.key(key)} must have lower <= upper, got {arr.tolist()}")
        bounds_arrays[key] = arr
    for pose_name, pose in (("start", start), ("goal", goal)):
        lo, hi = bounds_arrays["position_bounds"]
        if np.any(pose.translation < lo) or np.any(pose.translation > hi):
            tk.fail(f"{tk.key(pose_name)}.position {pose.translation.tolist()} lies outside "
                    f"{tk.key('position_bounds')} {bounds_arrays['position_bounds'].tolist()}")
    bounds = Bounds(position=bounds_arrays["position_bounds"],
                    velocity=bounds_arrays["velocity_bounds"],
                    force=(float(force[0]), float(force[1])))
    notes.append(f"relaxations: start {start_tol:g}, goal {goal_tol:g} used both as m "
                 f"(position, inf-norm) and rad (rotation log, inf-norm); angular velocity "
                 f"bound {bounds.angular_velocity:.4g} rad/s (our default; not in the file)")

    # ---------------------------------------------------------------- environment
    en = top.child("environment", _ENV_KEYS)
    env_name = en.string("name")
    part, exact, env_note = _environment(en, folder, env_cache, cache_dir)
    notes.append(env_note)

    # ---------------------------------------------------------------- object
    ob = top.child("object", _OBJECT_KEYS)
    obj_name = ob.string("name")
    mass = ob.number("mass", positive=True)
    resolution = ob.number("point_cloud_resolution", positive=True)
    scale = ob.scale("scale")
    file_com = ob.array("com", (3,), None)
    file_inertia = ob.array("inertia", (3, 3), None)
    mesh_path = ob.file("mesh", folder)
    available = ob.boolean("mesh_available", True)
    stand_in = False
    if mesh_path.is_file():
        try:
            mesh = load_mesh(mesh_path, scale=scale)
        except MeshError as exc:
            ob.fail(f"{ob.key('mesh')} cannot be loaded: {exc}")
        if not available:
            notes.append(f"object mesh found at {mesh_path} although mesh_available is false: "
                         f"the file is used")
        points = sample_surface(mesh, resolution, seed=seed)
    else:
        if available:
            ob.fail(f"{ob.key('mesh')} file '{ob.raw('mesh')}' not found (looked for "
                    f"'{mesh_path}')")
        if obj_name not in STAND_INS:
            ob.fail(f"{ob.key('mesh')} '{ob.raw('mesh')}' is not available and there is no "
                    f"stand-in for object '{obj_name}' (known: {', '.join(STAND_INS)})")
        stand_in = True
        spec = STAND_INS[obj_name]
        base_mesh = spec.make()
        if not np.all(scale == 1.0):
            base_mesh = base_mesh.scaled(scale)
        mesh, shift, fit_notes = _fit_stand_in(spec, base_mesh, part.sdf, start, goal)
        count = paper.points if paper is not None else None
        points = sample_surface(mesh, resolution, seed=seed, count=count)
        how = (f"sampled to the paper's count {count}" if count is not None
               else f"sampled at {resolution * 1e3:g} mm")
        notes.append(f"STAND-IN object: the {obj_name} mesh '{ob.raw('mesh')}' is not available; "
                     f"using {spec.description}; {how} (our rule at {resolution * 1e3:g} mm would "
                     f"give {sample_count(mesh, resolution)})")
        notes.extend(fit_notes)
        # The cloud's own smallest distance (not the vertices') is what rests at the start.
        cloud_shift = _rest_shift(part.sdf, points, start)
        shift = shift + cloud_shift
        mesh = TriangleMesh(mesh.vertices + cloud_shift, mesh.faces,
                            source=f"stand-in {obj_name}: {base_mesh.source}")
        points = points + cloud_shift
        notes.append(f"stand-in object frame shifted by {np.round(shift * 1e3, 3).tolist()} mm "
                     f"(object frame) so that the start pose rests on the environment; the task's "
                     f"poses are unchanged")
    object_shift = np.zeros(3) if not stand_in else shift

    # Mass properties from the mesh with the file's mass.
    try:
        props = mass_properties(mesh, mass=mass)
    except MeshError:
        try:
            props = mass_properties(mesh, mass=mass, require_watertight=False)
            notes.append("object mesh is not watertight by index: mass properties computed "
                         "from its (geometrically closed) surface")
        except MeshError as exc:
            ob.fail(f"{ob.key('mesh')} gives no mass properties ({exc})")
    mass_note = ("mass properties: mass from the file, centre of mass and inertia computed from "
                 "the mesh (the file's inertia values are placeholders, SOURCES.md)")
    if file_com is not None and not stand_in:
        mass_note += f"; file com differs by {np.linalg.norm(file_com - props.com) * 1e3:.2f} mm"
    notes.append(mass_note)
    body = RigidObject(mass=mass, com=props.com, inertia=props.inertia,
                       size=float(np.linalg.norm(mesh.extents)))

    # Robot contacts: on the surface (projected onto a stand-in).
    closest, _, offsets, outward = closest_points_on_mesh(mesh, robot_points)
    if stand_in:
        angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", -outward, robot_normals), -1, 1)))
        robot_points, robot_normals = closest, -outward
        notes.append(f"robot contact points projected onto the stand-in's surface (moved "
                     f"{np.round(offsets * 1e3, 2).tolist()} mm; inward normals = minus the surface "
                     f"normal, {np.round(angle, 1).tolist()} deg from the file's)")
    elif np.max(offsets) > 1e-3:
        notes.append(f"robot contact points lie up to {np.max(offsets) * 1e3:.2f} mm off the "
                     f"object surface (used as given)")
    robot = RobotContact(points=robot_points, normals=robot_normals, friction=mu_robot)
    points = np.ascontiguousarray(points, dtype=np.float64)
    points.setflags(write=False)

    # ---------------------------------------------------------------- problem and checks
    try:
        problem = TrajectoryProblem(
            environment=part.sdf, body=body, robot=robot, start=start, goal=goal,
            start_tolerance=start_tol, goal_tolerance=goal_tol, n_steps=n_steps, dt=dt,
            friction=mu_env, friction_edges=facets, sliding=sliding,
            quasi_dynamic=_DYNAMICS[dynamics], bounds=bounds,
        )
    except (TypeError, ValueError) as exc:  # pragma: no cover - checked above
        top.fail(f"{name}: {exc}")
    checks = [PoseCheck(pose_name, clearance(part.sdf, points, pose), tol)
              for pose_name, pose, tol in (("start", start, start_tol), ("goal", goal, goal_tol))]
    for chk in checks:
        if not chk.ok:
            notes.append(f"VALIDATION: {chk.describe()} -- reported, not fixed")
    task = Task(
        name=name,
        description=f"{env_name} / {obj_name} / {kind} (tasks.json of {folder})",
        source=Path(label),
        problem=problem,
        points=points,
        mesh=mesh,
        oracle=oracle,
        environment_parts=(part,),
    )
    return PaperTask(
        name=name, task=task, paper=paper, stand_in=stand_in, notes=tuple(notes),
        environment_name=env_name, object_name=obj_name, kind=kind,
        max_outer_iterations=outer_max, complementarity_threshold=comp_threshold, mass=props,
        file_com=file_com, file_inertia=file_inertia, object_shift=object_shift,
        robot_offsets=offsets, start_check=checks[0], goal_check=checks[1],
        environment_exact=exact,
    )


def _rest_shift(sdf: SignedDistanceField, points: np.ndarray, pose: pin.SE3) -> np.ndarray:
    """Object-frame translation of ``points`` that :func:`~stocs_pin.tasks.rest_placement`
    gives at ``pose`` (moved along the world z until the cloud touches ``sdf``)."""
    rest = rest_placement(sdf, points, pose)
    return pose.rotation.T @ (rest.translation - pose.translation)


def _fit_stand_in(spec: StandIn, mesh: TriangleMesh, sdf: SignedDistanceField, start: pin.SE3,
                  goal: pin.SE3) -> tuple[TriangleMesh, np.ndarray, list[str]]:
    """Place a generated stand-in in the object frame so that it can rest where the real one did.

    The file's start and goal poses are rest poses of the real object; a generated shape
    held at them generally floats, penetrates or touches at a single point, and then no
    plan can end at rest (``tools/check_rest_poses.py``). So, with the task's poses left
    unchanged: (1) a ``stands_on_base`` stand-in is rotated to be level at the start pose;
    (2) the object frame is shifted along the start's world z until the shape touches;
    (3) the vertices that penetrate the environment at the goal pose are projected onto
    its surface (the real object's contact patch there, flattened), and the start shift is
    redone in case that moved the start's support.

    Returns ``(mesh, shift, notes)``; ``shift`` is the total object-frame translation.
    """
    notes = []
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
    return TriangleMesh(vertices, mesh.faces, source=mesh.source), shift, notes


def _read_row(node: _Node) -> PaperRow:
    return PaperRow(
        task=node.string("task"),
        points=node.integer("points", minimum=1),
        outer_iters=node.integer("outer_iters", minimum=0),
        avg_index_points=node.number("avg_index_points", nonnegative=True),
        time_s=node.number("time_s", nonnegative=True),
    )


def _read_pose(node: _Node) -> pin.SE3:
    position = node.array("position", (3,))
    q_wxyz, norm = unit_quaternion(node.array("quaternion_wxyz", (4,)))
    if q_wxyz is None:
        node.fail(f"{node.key('quaternion_wxyz')} must be a unit quaternion (w, x, y, z) (norm 1 "
                  f"within {QUATERNION_TOLERANCE:g}), got norm {norm:.9g}")
    w, x, y, z = q_wxyz
    return pin.XYZQUATToSE3(np.array([*position, x, y, z, w]))


def _environment(node: _Node, folder: Path, env_cache: dict, cache_dir):
    """(EnvironmentPart, exact, note) of an environment table (cached per mesh + transform)."""
    tr = node.child("transform", _TRANSFORM_KEYS)
    scale = tr.scale("scale")
    translation = tr.array("translation", (3,))
    resolution = node.number("sdf_grid_resolution", positive=True)
    path = node.file("mesh", folder)
    if not path.is_file():
        node.fail(f"{node.key('mesh')} file '{node.raw('mesh')}' not found (looked for '{path}')")
    name = node.string("name")
    key = (str(path), tuple(scale), tuple(translation), resolution, name)
    if key in env_cache:
        return env_cache[key]
    try:
        mesh = load_mesh(path, scale=scale)
    except MeshError as exc:
        node.fail(f"{node.key('mesh')} cannot be loaded: {exc}")
    world = TriangleMesh(mesh.vertices + translation, mesh.faces, mesh.source)
    box = _box_corners(world)
    if name == "plane" and box is not None:
        top = float(box[1, 2])
        part = EnvironmentPart("plane", HalfSpace((0.0, 0.0, 1.0), top))
        note = (f"environment '{name}': {node.raw('mesh')} with its transform is the slab "
                f"{np.round(box[0], 4).tolist()} .. {np.round(box[1], 4).tolist()}; modelled by the "
                f"exact half-space z <= {top:g} (HalfSpace: equal to the slab's signed distance "
                f"over its footprint, exact gradient, no grid)")
        result = (part, True, note)
    else:
        from .geometry.grid import GridSDF

        try:  # open meshes (sofa, shelf) are closed by the grid code, which warns
            sdf = GridSDF.from_mesh(path, resolution, transform=(scale, translation),
                                   cache_dir=cache_dir)
        except ValueError as exc:
            node.fail(f"{node.key('mesh')} cannot be baked to a grid SDF: {exc}")
        sdf.attach_mesh(world.vertices, world.faces)  # exact distances for the index points
        info = sdf.info
        extra = ""
        if info is not None and (info.capped_holes or info.flipped_parts):
            extra = (f"; open mesh closed by the grid code ({info.capped_holes} holes capped, "
                     f"{info.flipped_parts} inside-out parts flipped)")
        bake = ""
        if info is not None:
            bake = (f"; loaded from the disk cache (baked once in {info.bake_seconds:.1f} s)"
                    if info.from_cache else f"; baked in {info.bake_seconds:.1f} s")
            bake += " (not counted in solve times)"
        part = EnvironmentPart("mesh", sdf, world)
        note = (f"environment '{name}': {node.raw('mesh')} scaled {scale.tolist()} then translated "
                f"{translation.tolist()}, grid SDF at {resolution * 1e3:g} mm, shape {sdf.shape}"
                f"{extra}{bake}")
        result = (part, False, note)
    env_cache[key] = result
    return result

