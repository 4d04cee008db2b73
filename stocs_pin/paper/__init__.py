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
  :func:`~stocs_pin.geometry.pointcloud.sample_surface` to the paper's point count
  (``paper_table_II.points``) by default, so that both implementations solve problems of
  the same size; ``load_paper_tasks(point_count="resolution")`` (``stocs-pin bench
  --points resolution``) samples ``n = round(area / resolution**2)`` at
  ``point_cloud_resolution`` instead, as before. Both counts are reported. Mass from the file; **centre of mass and inertia computed from the mesh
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
:class:`PaperRow`, :class:`PoseCheck`, :class:`StandIn`, :class:`StandInFit`, :class:`PaperTaskError`,
:func:`closest_points_on_mesh`, :data:`PAPER_TABLE_I`, :data:`TABLE_I_ORACLES`, :data:`DEFAULT_MODELS_DIR`.
"""


from .mapping import (
    DEFAULT_MODELS_DIR,
    MIN_PENETRATION_TOLERANCE,
    PAPER_TABLE_I,
    POINT_COUNT_RULES,
    REPO_ROOT,
    TABLE_I_ORACLES,
    PaperTask,
    PoseCheck,
    load_paper_tasks,
)
from .schema import TASKS_FILE, PaperRow, PaperTaskError, read_tasks_json
from ..geometry.surface import closest_points_on_mesh
from .stand_ins import FLATTEN_ITERATIONS, STAND_INS, StandIn, StandInFit

__all__ = [
    "DEFAULT_MODELS_DIR",
    "FLATTEN_ITERATIONS",
    "MIN_PENETRATION_TOLERANCE",
    "PAPER_TABLE_I",
    "POINT_COUNT_RULES",
    "REPO_ROOT",
    "TABLE_I_ORACLES",
    "TASKS_FILE",
    "PaperRow",
    "PaperTask",
    "PaperTaskError",
    "PoseCheck",
    "STAND_INS",
    "StandIn",
    "StandInFit",
    "closest_points_on_mesh",
    "load_paper_tasks",
    "read_tasks_json",
]
