"""Where a result came from: task name and content hash, options, package version, commit.

Stored in the JSON summary of a :class:`~stocs_pin.stocs.StocsResult` (format
``stocs_pin.result/2``), so that ``stocs-pin show`` can find the task again and tell when
the task on disk is no longer the one that was solved.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import math
import subprocess
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

__all__ = ["Provenance", "git_commit", "options_as_dict", "problem_digest", "task_digest"]


def task_digest(task) -> str:
    """SHA-256 (hex) of what defines a task's physics: the object's point cloud and inertia,
    the environment parts (their signed-distance parameters; meshes by vertices and faces),
    the robot patch, start and goal, time grid, friction and bounds. File names and paths do
    not enter it, so a moved task file keeps its digest."""
    return problem_digest(task.problem, task.points, task.environment_parts)


def problem_digest(problem, points, environment_parts=(), object_mesh=None) -> str:
    """:func:`task_digest` of a problem, its object's cloud ``points`` and environment
    parts, and (when given) the object mesh's vertices and faces."""
    p = problem
    h = hashlib.sha256()

    def add(*arrays):
        for a in arrays:
            arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
            h.update(str(arr.shape).encode())
            h.update(arr.tobytes())

    add(points, p.body.mass, p.body.com, p.body.inertia, p.start.homogeneous, p.goal.homogeneous,
        p.start_tolerance, p.goal_tolerance, p.n_steps, p.dt, p.friction, p.friction_edges, p.gravity,
        p.bounds.position, p.bounds.velocity, p.bounds.angular_velocity, p.bounds.force)
    h.update(f"sliding={p.sliding} quasi_dynamic={p.quasi_dynamic}".encode())
    if p.robot is not None:
        add(p.robot.points, p.robot.normals, p.robot.friction)
    for part in environment_parts:
        h.update(part.kind.encode())
        if part.mesh is not None:
            add(part.mesh.vertices, part.mesh.faces)
        else:
            h.update(repr(part.sdf).encode())
    if not environment_parts:
        h.update(repr(p.environment).encode())
    if object_mesh is not None:
        add(object_mesh.vertices, object_mesh.faces)
    return h.hexdigest()


def _jsonable(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return _jsonable(value.value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else str(v)  # "inf": strict JSON has no infinity
    if isinstance(value, (np.integer, int, bool, str)) or value is None:
        return value.item() if isinstance(value, np.generic) else value
    return repr(value)


def options_as_dict(options) -> dict:
    """A settings dataclass (e.g. :class:`~stocs_pin.stocs.StocsOptions`) as plain JSON data
    (enums by value, non-finite floats as the strings "inf" / "-inf" / "nan")."""
    return _jsonable(options)


def git_commit(path: str | Path | None = None) -> str | None:
    """The commit (hex) of the git work tree holding ``path`` (default: this package), with
    "+dirty" when it has uncommitted changes; None outside a git work tree or without git."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = head.stdout.strip()
    return commit + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


@dataclass(frozen=True)
class Provenance:
    """Where a result came from.

    Attributes:
        task_name: the task's ``name``.
        task_digest: :func:`task_digest` of the task that was solved.
        task_source: the task file (absolute path) or None for a task built in memory.
        options: the solver options used, as JSON data (:func:`options_as_dict`).
        package_version: ``stocs_pin.__version__``.
        git_commit: :func:`git_commit` of the package's work tree, or None.
        created: UTC time of the solve's end, ISO 8601.
        task_seed: the seed the task's cloud was sampled with (:attr:`Task.seed`), so that
            the task can be rebuilt (``stocs-pin solve --seed``); None when unknown.
    """

    task_name: str
    task_digest: str
    task_source: str | None
    options: dict
    package_version: str
    git_commit: str | None
    created: str
    task_seed: int | None = None

    @classmethod
    def of(cls, task, options) -> Provenance:
        from . import __version__

        return cls(
            task_name=task.name, task_digest=task_digest(task),
            task_source=str(task.source) if task.source is not None else None,
            options=options_as_dict(options), package_version=__version__, git_commit=git_commit(),
            created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
            task_seed=getattr(task, "seed", None),
        )

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str) -> Provenance:
        names = [f.name for f in dataclasses.fields(cls)]
        if not isinstance(data, dict):
            raise ValueError(f"{where}: key 'provenance' must be a table, got {type(data).__name__}")
        optional = {f.name for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}
        missing = [n for n in names if n not in data and n not in optional]
        if missing:
            raise ValueError(f"{where}: key 'provenance' lacks {', '.join(missing)}")
        return cls(**{n: data[n] for n in names if n in data})
