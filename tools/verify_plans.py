#!/usr/bin/env python3
"""Solve tasks and print their independent check, cloud and mesh level side by side.

Usage::

    python tools/verify_plans.py [--builtin box_push,sphere_roll] [--paper sofa_pillow,plate_plate]
                                 [--models ../shared/models/paper]

For each task: the solve time and status, the time of the check (with the Coal mesh-level
check), every check with its value and tolerance (:meth:`stocs_pin.verify.PhysicsCheck.report`),
and per time step the deepest penetration on the object's cloud (the environment's SDF,
what the solver sees) beside the one on the object's mesh (Coal), with the mesh distance.
Exit code 0 when every plan passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from stocs_pin.geometry.sdf import exact_deepest_per_pose
from stocs_pin.stocs import solve, stocs_options_for
from stocs_pin.verify import check_task


def cloud_penetration_per_step(task, result) -> np.ndarray:
    """Deepest penetration of the solver's cloud (the task's and the result's refined
    points) at each planned pose, m: the grid as broad phase, exact distances where it says
    a point is inside (``exact_deepest_per_pose``, as ``verify``)."""
    R = np.array([p.rotation for p in result.poses])
    x = np.array([p.translation for p in result.poses])
    world = np.einsum("tij,nj->tni", R, result.solver_cloud(task.points)) + x[:, None]
    return np.maximum(0.0, -exact_deepest_per_pose(task.problem.environment, world))


def run(name: str, task, options) -> bool:
    t0 = time.perf_counter()
    # As solve_task: with the object mesh (touch points, mesh refinement).
    result = solve(task.problem, task.points, options, object_mesh=task.mesh,
                   environment_parts=task.environment_parts)
    t_solve = time.perf_counter() - t0
    t0 = time.perf_counter()
    physics = check_task(task, result, options)
    t_check = time.perf_counter() - t0
    print(f"{name}: {task.n_points} points, T = {task.problem.n_steps}; solve {t_solve:.2f} s "
          f"({result.status}), check {t_check:.2f} s")
    print("\n".join(physics.report()))
    if physics.mesh is not None:
        print("  step  cloud penetration (mm)  mesh penetration (mm)  mesh distance (mm)")
        for t, (c, m, d) in enumerate(zip(cloud_penetration_per_step(task, result), physics.mesh.penetration,
                                          physics.mesh.distance)):
            print(f"  {t:4d}  {c * 1e3:22.3f}  {m * 1e3:21.3f}  {d * 1e3:18.3f}")
    ok = result.success and physics.passes()
    print(f"  => {'PASS' if ok else 'FAIL'}" + "".join(f"\n     {f}" for f in physics.failures()))
    return ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--builtin", default="", help="comma-separated built-in tasks")
    parser.add_argument("--paper", default="", help="comma-separated paper tasks (stocs_pin.paper)")
    parser.add_argument("--models", default=None, help="folder of the paper's tasks.json")
    args = parser.parse_args(argv)
    ok = True
    if args.builtin:
        from stocs_pin.tasks import load_builtin

        for name in args.builtin.split(","):
            task = load_builtin(name)
            ok &= run(name, task, stocs_options_for(task))
    if args.paper:
        from stocs_pin.paper import DEFAULT_MODELS_DIR, load_paper_tasks

        paper = load_paper_tasks(args.models or DEFAULT_MODELS_DIR, names=args.paper.split(","))
        for name, ptask in paper.items():
            ok &= run(name, ptask.task, ptask.stocs_options())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
