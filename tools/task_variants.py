#!/usr/bin/env python3
"""Held-out variants of the built-in tasks: does the solver hold on tasks nobody tuned on?

Each built-in task file is changed in one way and solved with its own defaults
(TAMVO+SD+TS, `stocs_options_for`); success means converged and `verify` passed, as
everywhere. The variants:

- ``heavy`` / ``light``: the object's mass x3 / x0.3 (the scaled homotopy should not care);
- ``mu06``: the environment friction x0.6;
- ``steps``: four more time steps;
- ``short``: the goal at 60 % of the way (pure translations only: a partial pivot or roll
  is not on the motion's arc);
- ``dense``: the object's cloud sampled at 0.7x its resolution (about twice the points);
- ``grid8``: mesh environments baked onto 8 mm grids instead of their own (5 mm): the
  broad phase changes, the index points' distances stay exact;
- ``yaw90`` / ``yaw30``: the whole scene turned about the vertical through (0.5, 0.5): the
  same physics in other world axes (tangent bases, the oracle's disturbances and the
  grids are axis-aligned); the bounds become the boxes around the turned ones (the same
  for the quarter turn, looser for 30 deg);
- ``scan``: the plane z = 0 replaced by a table top as a depth scan gives it
  (:func:`stocs_pin.geometry.shapes.scanned_table`: 1.7 cm cells, 0.2 mm height noise at
  every vertex, 0.5 mm waviness; seed 0), with the start and goal settled on it
  (``settle = true``). Only for the tasks whose start and goal rest on their own
  (:data:`SCAN_TASKS`); the table is written once to the system's temporary folder
  (:data:`SCAN_TABLE`), which files kept with ``--keep`` refer to;
- ``seed1`` / ``seed2``: the object's cloud sampled with the file's seed + 1 / + 2 (mesh
  objects): the same surface, other points; a plan that holds only for one sample is luck.

Each variant is written as a task file and read back with `load_task`, so it passes the
same validation as the originals (start and goal resting, robot contacts on the surface).

Usage: ``python tools/task_variants.py [--tasks a,b,...] [--variants heavy,mu06,...]
[--keep DIR]``. Prints one line per solve and a summary; exit code 1 if any fails.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stocs_pin.geometry.mesh import save_obj  # noqa: E402
from stocs_pin.geometry.shapes import scanned_table  # noqa: E402
from stocs_pin.stocs import solve_task, stocs_options_for  # noqa: E402
from stocs_pin.tasks import TaskError, builtin_tasks, load_task  # noqa: E402

SHORT_FRACTION = 0.6


def _heavy(data):
    data["object"]["mass"] = 3.0 * data["object"]["mass"]
    return data


def _light(data):
    data["object"]["mass"] = 0.3 * data["object"]["mass"]
    return data


def _mu06(data):
    if "friction" not in data.get("settings", {}):
        return None  # the reader's default friction: nothing written to scale
    data["settings"]["friction"] = 0.6 * data["settings"]["friction"]
    return data


def _steps(data):
    data["settings"]["n_steps"] = data["settings"]["n_steps"] + 4
    return data


def _short(data):
    start, goal = data["start"], data["goal"]
    if "quaternion_xyzw" not in start or "quaternion_xyzw" not in goal:
        return None  # poses given otherwise (wxyz) are left out
    q_start = pin.Quaternion(np.array(start["quaternion_xyzw"], float)).normalized()
    q_goal = pin.Quaternion(np.array(goal["quaternion_xyzw"], float)).normalized()
    if q_start.angularDistance(q_goal) > 1e-6:
        return None
    p_start, p_goal = np.array(start["position"], float), np.array(goal["position"], float)
    goal["position"] = (p_start + SHORT_FRACTION * (p_goal - p_start)).tolist()
    return data


def _dense(data):
    if "resolution" not in data["object"]:
        return None
    data["object"]["resolution"] = 0.7 * data["object"]["resolution"]
    return data


def _grid8(data):
    meshes = [part for part in data.get("environment", []) if part.get("type") == "mesh"]
    if not meshes:
        return None
    for part in meshes:
        part["resolution"] = 0.008
    return data


#: The plane-z = 0 tasks whose start and goal rest on the table by themselves, so that
#: settling them on the scanned table keeps the task. Left out: blob_pivot and
#: cylinder_rim_roll hold theirs on an edge or a rim with the robot (settled, they would
#: topple), and sphere_roll's faceted cloud turns by 0.04 and 0.07 rad onto a facet, which
#: breaks the rolling relation between its start and goal.
SCAN_TASKS = ("box_push", "box_pivot", "ltool_rotate")
#: The scanned table of the ``scan`` variant: the generator's arguments, and the file it is
#: written to once per machine (named by them: the same bytes for the same arguments).
SCAN_TABLE_ARGS = dict(noise=2e-4, waviness=5e-4, resolution=61, seed=0)
SCAN_TABLE = Path(tempfile.gettempdir()) / ("stocs_pin_scanned_table_" + "_".join(
    f"{k}{v:g}" for k, v in SCAN_TABLE_ARGS.items()) + ".obj")


def _scan(data):
    if data.get("name") not in SCAN_TASKS:
        return None
    if not SCAN_TABLE.is_file():
        # A private temporary name, then an atomic rename: parallel runs never read or
        # truncate one another's half-written file.
        fd, partial = tempfile.mkstemp(suffix=".obj", dir=SCAN_TABLE.parent)
        os.close(fd)
        save_obj(scanned_table(**SCAN_TABLE_ARGS), partial)
        os.replace(partial, SCAN_TABLE)
    data["environment"] = [{"type": "mesh", "mesh": str(SCAN_TABLE), "resolution": 0.005}]
    for pose in (data["start"], data["goal"]):
        pose["settle"] = True
    return data


#: The vertical axis the ``yaw`` variants turn the scene about (through the middle of the
#: built-in tasks' [0, 1] x [0, 1] floor).
YAW_PIVOT = np.array([0.5, 0.5, 0.0])


def _turned_quaternion(table: dict, Rz: np.ndarray) -> None:
    """The orientation of ``table`` (``quaternion_xyzw`` or ``_wxyz``) turned by ``Rz``, in place."""
    for key, order in (("quaternion_xyzw", [0, 1, 2, 3]), ("quaternion_wxyz", [1, 2, 3, 0])):
        if key in table:
            xyzw = np.array(table[key], dtype=float)[order]
            R = pin.Quaternion(xyzw).normalized().matrix()
            turned = pin.Quaternion(Rz @ R).coeffs()  # (x, y, z, w)
            table[key] = turned[np.argsort(order)].tolist() if key == "quaternion_wxyz" else turned.tolist()


def _box_hull(lower, upper, Rz: np.ndarray, centre: np.ndarray):
    """The axis-aligned box around the box [lower, upper] turned by ``Rz`` about ``centre``
    (exact for quarter turns; infinite sides stay infinite)."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    corners = np.array([[(lower, upper)[i >> k & 1][k] for k in range(3)] for i in range(8)])
    with np.errstate(invalid="ignore"):  # inf * 0 in the turn: the zero entries do not move it
        turned = np.array([[np.nansum(Rz[r] * (c - centre)) for r in range(3)] for c in corners]) + centre
    # inf - inf (an infinite side mixed into another axis): that side is unbounded.
    return (np.where(np.isnan(turned), -np.inf, turned).min(axis=0).tolist(),
            np.where(np.isnan(turned), np.inf, turned).max(axis=0).tolist())


def _yaw(degrees: float):
    """The whole scene turned by ``degrees`` about the vertical through YAW_PIVOT: the same
    physics in other world axes (the robot's contact is in the object frame). Position and
    velocity bounds become the boxes around the turned ones, the same for quarter turns,
    looser otherwise."""
    Rz = pin.exp3(np.array([0.0, 0.0, np.radians(degrees)]))
    c = YAW_PIVOT

    def point(p):
        return (Rz @ (np.asarray(p, dtype=float) - c) + c).tolist()

    def turn(data):
        for part in data.get("environment", []):
            kind = part.get("type")
            if kind == "plane":
                n = np.asarray(part.get("normal", [0.0, 0.0, 1.0]), dtype=float)
                turned = Rz @ n
                part["normal"] = turned.tolist()
                part["offset"] = float(part.get("offset", 0.0)) - float(n @ c) + float(turned @ c)
            elif kind == "sphere":
                part["center"] = point(part["center"])
            elif kind == "capsule":
                part["p0"], part["p1"] = point(part["p0"]), point(part["p1"])
            elif kind in ("box", "mesh"):
                # box: its centre; mesh: v_w = R (scale v) + position, so the translation turns about c.
                part["position"] = point(part.get("position", [0.0, 0.0, 0.0]))
                if not any(k in part for k in ("quaternion_xyzw", "quaternion_wxyz")):
                    part["quaternion_xyzw"] = [0.0, 0.0, 0.0, 1.0]
                _turned_quaternion(part, Rz)
                if "bounds" in part:
                    part["bounds"] = list(_box_hull(part["bounds"][0], part["bounds"][1], Rz, c))
            else:
                raise ValueError(f"the yaw variant does not know environment type {kind!r}")
        for pose in (data["start"], data["goal"]):
            pose["position"] = point(pose["position"])
            _turned_quaternion(pose, Rz)
        arm = data.get("arm")
        if arm is not None and "base" in arm:
            x, y, z, yaw = arm["base"]
            arm["base"] = point([x, y, z]) + [yaw + np.radians(degrees)]
        settings = data.setdefault("settings", {})
        if "gravity" in settings:
            settings["gravity"] = (Rz @ np.asarray(settings["gravity"], dtype=float)).tolist()
        bounds = data.setdefault("bounds", {})
        if "position" in bounds:
            bounds["position"] = list(_box_hull(*bounds["position"], Rz, c))
        if "velocity" in bounds:
            bounds["velocity"] = list(_box_hull(*bounds["velocity"], Rz, np.zeros(3)))
        return data

    return turn


def _seed(offset: int):
    """The object's cloud sampled with the file's seed + ``offset``: the same task on another
    sample of the same surface (mesh objects only)."""
    def reseed(data):
        obj = data["object"]
        if "mesh" not in obj:
            return None
        seed = obj.get("seed", 0)
        # A seed the reader would reject stays as it is, so that the variant is rejected too.
        obj["seed"] = seed + offset if isinstance(seed, int) and not isinstance(seed, bool) else seed
        return data

    return reseed


VARIANTS = {"heavy": _heavy, "light": _light, "mu06": _mu06, "steps": _steps, "short": _short,
            "dense": _dense, "grid8": _grid8, "yaw90": _yaw(90.0), "yaw30": _yaw(30.0), "scan": _scan,
            "seed1": _seed(1), "seed2": _seed(2)}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(int(value))
    if isinstance(value, float):
        return repr(float(value))  # inf, -inf and nan are TOML too (float(): numpy's repr is not)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string (escapes included)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _is_table_array(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(x, dict) for x in value)


def _write_table(lines: list[str], name: str, table: dict, array: bool = False) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)}
    lines.append(f"[[{name}]]" if array else f"[{name}]")
    lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
    lines.append("")
    for k, v in table.items():
        if isinstance(v, dict):
            _write_table(lines, f"{name}.{k}", v)
        elif _is_table_array(v):
            for item in v:
                _write_table(lines, f"{name}.{k}", item, array=True)


def to_toml(data: dict) -> str:
    """A TOML text of ``data`` (the subset the task files use: tables, arrays of tables,
    numbers, strings, booleans and arrays of them)."""
    lines: list[str] = []
    for k, v in data.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{k} = {_toml_value(v)}")
    lines.append("")
    for k, v in data.items():
        if isinstance(v, dict):
            _write_table(lines, k, v)
        elif _is_table_array(v):
            for item in v:
                _write_table(lines, k, item, array=True)
    return "\n".join(lines)


def _absolute_paths(data: dict, base: Path) -> dict:
    """File paths of the task made absolute, so that the variant can live elsewhere."""
    def fix(table):
        for key in ("mesh", "points"):
            if isinstance(table.get(key), str):
                table[key] = str((base / table[key]).resolve())
    fix(data.get("object", {}))
    for part in data.get("environment", []):
        fix(part)
    return data


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", help="comma-separated built-in task names (default: all)")
    parser.add_argument("--variants", default=",".join(VARIANTS),
                        help=f"comma-separated variants (default: {','.join(VARIANTS)})")
    parser.add_argument("--keep", type=Path, help="write the variant task files here (default: a temporary folder)")
    args = parser.parse_args(argv)
    files = builtin_tasks()
    names = args.tasks.split(",") if args.tasks else sorted(files)
    kinds = args.variants.split(",")
    for name in names:
        if name not in files:
            parser.error(f"unknown built-in task {name!r}")
    for kind in kinds:
        if kind not in VARIANTS:
            parser.error(f"unknown variant {kind!r} (choose from {', '.join(VARIANTS)})")
    folder = args.keep or Path(tempfile.mkdtemp(prefix="stocs_pin_variants_"))
    folder.mkdir(parents=True, exist_ok=True)
    solved = failed = skipped = 0
    for name in names:
        for kind in kinds:
            with open(files[name], "rb") as stream:
                data = _absolute_paths(tomllib.load(stream), files[name].parent)
            data = VARIANTS[kind](data)
            if data is None:
                skipped += 1
                continue
            data["name"] = f"{name}__{kind}"
            path = folder / f"{name}__{kind}.toml"
            path.write_text(to_toml(data), encoding="utf-8")
            try:
                task = load_task(path)
            except TaskError as exc:  # a variant the reader rejects counts as a failure
                failed += 1
                print(f"{name:18s} {kind:6s} REJECTED  {exc}", flush=True)
                continue
            t0 = time.perf_counter()
            result = solve_task(task, stocs_options_for(task))
            seconds = time.perf_counter() - t0
            qps = sum(i.sqp_iterations for i in result.iterations)
            gap = (result.verification or {}).get("widest_loaded_gap", float("nan"))
            solved += result.success
            failed += not result.success
            print(f"{name:18s} {kind:6s} {'ok' if result.success else 'FAILED':6s} {result.status:13s} "
                  f"outer {result.outer_iterations:2d}  QPs {qps:3d}  {seconds:6.2f} s  gap {gap:.1e} m"
                  + ("" if result.success else f"  | {result.message}"), flush=True)
    print(f"{solved} of {solved + failed} variants succeed ({skipped} not applicable); files in {folder}")
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
