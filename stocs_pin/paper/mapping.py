"""The paper's tasks mapped onto stocs_pin objects (:func:`load_paper_tasks`).

See :mod:`stocs_pin.paper` for the mapping rules; the schema checks live in
:mod:`stocs_pin.paper.schema`, the stand-ins in :mod:`stocs_pin.paper.stand_ins`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry.mass import MassProperties, mass_properties
from ..geometry.mesh import MeshError, TriangleMesh, load_mesh
from ..geometry.pointcloud import sample_count, sample_surface
from ..geometry.sdf import HalfSpace
from ..oracle import OracleKind, OracleOptions
from ..problem import Bounds, RigidObject, RobotContact, TrajectoryProblem
from ..tasks import EnvironmentPart, Task, clearance
from ..validation import did_you_mean, is_number
from .schema import (
    _DYNAMICS,
    _ENV_KEYS,
    _OBJECT_KEYS,
    _ORACLE_KEYS,
    _POSE_KEYS,
    _ROW_KEYS,
    _SETTINGS_KEYS,
    _TASK_KEYS,
    _TOP_KEYS,
    _TRANSFORM_KEYS,
    PaperRow,
    PaperTaskError,
    _json,
    _Node,
    _read_pose,
    _read_row,
    read_tasks_json,
)
from ..geometry.surface import closest_points_on_mesh
from .stand_ins import STAND_INS, StandInFit, _fit_stand_in, _rest_shift

__all__ = ["DEFAULT_MODELS_DIR", "PAPER_TABLE_I", "POINT_COUNT_RULES", "TABLE_I_ORACLES", "PaperTask",
           "PoseCheck", "load_paper_tasks"]

#: The repository root (``stocs_pin/paper/../..``).
REPO_ROOT = Path(__file__).resolve().parents[2]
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

#: How :func:`load_paper_tasks` chooses the cloud size: the paper's count, or the
#: resolution rule ``n = round(area / resolution**2)``.
POINT_COUNT_RULES = ("paper", "resolution")

_DISPLAY_ENVIRONMENT = {"fractal": "Curve"}
_DISPLAY_OBJECT = {"cube": "Box"}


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
        stand_in_fit: how a stand-in was fitted (:class:`StandInFit`), None for a real mesh.
        point_count_rule: ``"paper"`` or ``"resolution"`` (:func:`load_paper_tasks`).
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
    stand_in_fit: StandInFit | None = None
    point_count_rule: str = "paper"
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
        from ..stocs import stocs_options_for

        overrides.setdefault("max_outer_iterations", self.max_outer_iterations)
        return stocs_options_for(self.task, kind, **overrides)

    def report(self) -> list[str]:
        """Lines describing the mapping (counts, stand-in, mass, validation, notes)."""
        paper = f"{self.paper_points}" if self.paper_points is not None else "n/a"
        rule = ("the paper's count" if self.point_count_rule == "paper" and self.paper_points
                 else "the resolution rule")
        lines = [
            f"{self.name}: {self.display_environment} / {self.display_object} / {self.kind}"
            f"{'  [STAND-IN object]' if self.stand_in else ''}",
            f"  points: ours {self.n_points} (sampled to {rule}), paper {paper}; T = "
            f"{self.problem.n_steps} poses, dt {self.problem.dt:g} s; environment "
            f"{'exact half-space' if self.environment_exact else 'grid SDF'}",
            f"  mass {self.mass.mass:g} kg (file); com {np.round(self.mass.com, 5).tolist()} m and "
            f"inertia eigenvalues {np.round(np.linalg.eigvalsh(self.mass.inertia), 8).tolist()} "
            f"kg m^2 computed from the mesh",
            f"  {self.start_check.describe()}; {self.goal_check.describe()}",
        ]
        lines += [f"  note: {n}" for n in self.notes]
        return lines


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
    point_count: str = "paper",
) -> dict[str, PaperTask]:
    """Map the tasks of ``models_dir/tasks.json`` onto our objects.

    Parameters:
        models_dir: a folder holding a ``tasks.json`` of the paper's schema (module
            docstring); mesh paths in it are relative to this folder.
        names: task names to load (default: all, in file order). Unknown names raise.
        cache_dir: disk cache of baked grid SDFs (default: GridSDF's default).
        seed: point-cloud sampling seed.
        point_count: how many cloud points to sample: ``"paper"`` (default) the paper's
            count (``paper_table_II.points``) where the file gives one, so that both
            implementations solve problems of the same size, else the resolution rule;
            ``"resolution"`` ``n = round(area / point_cloud_resolution**2)`` for the real
            meshes (the former rule; stand-ins keep the paper's count either way).

    Returns:
        ``{name: PaperTask}`` in file order (or in the order of ``names``).

    Raises:
        PaperTaskError: a missing/invalid file or key (the message names the file and key),
            a mesh that cannot be loaded, or an unknown task name.
    """
    if point_count not in POINT_COUNT_RULES:
        raise ValueError(f"point_count must be one of {', '.join(POINT_COUNT_RULES)}, got {point_count!r}")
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
    return {name: _load_one(label, folder, name, data[name], env_cache, cache_dir, seed, point_count)
            for name in names}


def _load_one(label, folder, name, table, env_cache, cache_dir, seed, point_count) -> PaperTask:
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
        count = paper.points if paper is not None and point_count == "paper" else None
        points = sample_surface(mesh, resolution, seed=seed, count=count)
        if count is not None:
            notes.append(f"sampled to the paper's count {count} (the resolution rule at "
                         f"{resolution * 1e3:g} mm would give {sample_count(mesh, resolution)}; "
                         f"point_count='resolution' uses it)")
        else:
            notes.append(f"sampled at {resolution * 1e3:g} mm: {len(points)} points (the "
                         f"resolution rule)")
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
        mesh, shift, fit_notes, tilt, depth, n_moved = _fit_stand_in(spec, base_mesh, part.sdf,
                                                                    start, goal)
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
    fit = None
    if stand_in:
        angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", -outward, robot_normals), -1, 1)))
        robot_points, robot_normals = closest, -outward
        fit = StandInFit(description=spec.description, levelled_tilt_deg=tilt, shift=shift,
                         flattened_depth=depth, flattened_vertices=n_moved,
                         robot_moves=offsets.copy(), robot_normal_turns_deg=angle)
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
        environment_exact=exact, stand_in_fit=fit, point_count_rule=point_count,
    )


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
        from ..geometry.grid import GridSDF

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

