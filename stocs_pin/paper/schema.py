"""The paper's ``tasks.json`` schema: reading and checking it (keys, types, shapes).

Every error is a :class:`PaperTaskError` (a ``ValueError``) whose message starts with the
``tasks.json`` path and names the key path, e.g.
``.../tasks.json: plane_cube.settings.dt must be > 0, got -0.1``. The checks themselves
come from :mod:`stocs_pin.validation`, shared with the TOML task reader.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from ..validation import QUATERNION_TOLERANCE, array_shape, describe, did_you_mean, is_number, unit_quaternion

__all__ = ["TASKS_FILE", "PaperRow", "PaperTaskError", "read_tasks_json"]

TASKS_FILE = "tasks.json"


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


