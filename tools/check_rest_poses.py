#!/usr/bin/env python3
"""Can the object rest at the start and goal poses of a task? An LP check.

Independent of the solver: for each pose, rotations on a grid inside the task's rotation
relaxation are tried; each is moved along world z until the cloud touches the
environment, and a linear program asks whether friction-pyramid forces at the cloud
points within ``--band`` of the environment, plus the robot contacts' pyramids, can
cancel the weight (force and torque about the centre of mass). It prints the smallest
l1 residual of that static balance, in N, over the rotations whose rest lies within the
task's position bounds (the solver keeps every step within them). A residual > 0 at every
rotation suggests that pose cannot be reached at rest; the grid is evidence, not proof (a
finer ``--grid`` can find a rest that a coarse one misses). At the start that makes the task infeasible: the first
step of the quasi-dynamic model is static. At the goal a plan must still be moving there
(the momentum terms allow it), which makes the task much harder.

The default band is the true-contact goal of a successful plan (``LOADED_GAP_TOLERANCE``,
0.05 mm: forces only where the object touches); ``--band 3e-4`` is what the paper's
relaxation (complementarity 1e-4 with forces ~0.3 N) accepts.

    python tools/check_rest_poses.py [--tasks plane_koala,sphere_roll] [--band 5e-5] [--grid 5] [--vertices]

``--tasks`` takes paper task names and built-in task names (default: every paper task).

Exit code 0; 2 on bad input.
"""

from __future__ import annotations

import argparse
import itertools
import sys

import numpy as np
import pinocchio as pin
from scipy.optimize import linprog

from stocs_pin.mpcc import pyramid_edges
from stocs_pin.paper import DEFAULT_MODELS_DIR, PaperTaskError, load_paper_tasks
from stocs_pin.tasks import TaskError, builtin_tasks, load_builtin
from stocs_pin.verify import LOADED_GAP_TOLERANCE

#: Near-contact points used per pose at most (a random subset beyond that keeps the LP small).
MAX_POINTS = 3000


def rested_position(problem, cloud: np.ndarray, rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``position`` moved along world z until the cloud touches (exact in one step on a plane)."""
    x = np.array(position, dtype=float)
    for _ in range(50):
        gap = problem.environment.distance(cloud @ rotation.T + x).min()
        if abs(gap) < 1e-6:
            break
        x[2] -= gap
    return x


def within_bounds(problem, position: np.ndarray) -> bool:
    """Is ``position`` inside the task's position bounds (the solver's, at every step)?"""
    lo, hi = np.asarray(problem.bounds.position, dtype=float)
    return bool(np.all(position >= lo - 1e-12) and np.all(position <= hi + 1e-12))


def rest_residual(problem, cloud: np.ndarray, rotation: np.ndarray, position: np.ndarray, band: float):
    """``(l1 residual of static balance in N, number of contact points)`` at one pose,
    moved along z until the cloud touches (:func:`rested_position`)."""
    k = problem.friction_edges
    x = rested_position(problem, cloud, rotation, position)
    world = cloud @ rotation.T + x
    phi, grad = problem.environment.evaluate(world)
    near = np.flatnonzero(phi < band)
    if len(near) > MAX_POINTS:
        near = np.random.default_rng(0).choice(near, MAX_POINTS, replace=False)
    normals = grad[near] / np.linalg.norm(grad[near], axis=1, keepdims=True)
    forces = [(normals[:, None, :] + problem.friction * pyramid_edges(normals, k)).reshape(-1, 3)]
    points = [np.repeat(world[near], k, axis=0)]
    if problem.robot is not None:
        rn = problem.robot.normals @ rotation.T
        forces.append((rn[:, None, :] + problem.robot.friction * pyramid_edges(rn, k)).reshape(-1, 3))
        points.append(np.repeat(problem.robot.points @ rotation.T + x, k, axis=0))
    G, P = np.concatenate(forces), np.concatenate(points)
    com = rotation @ problem.body.com + x
    A = np.vstack([G.T, np.cross(P - com, G).T])
    b = -np.concatenate([problem.body.mass * problem.gravity, np.zeros(3)])
    # min |A f - b|_1 over f >= 0: split the residual into two non-negative parts.
    cost = np.concatenate([np.zeros(len(G)), np.ones(12)])
    res = linprog(cost, A_eq=np.hstack([A, np.eye(6), -np.eye(6)]), b_eq=b, bounds=(0, None), method="highs")
    if res.status != 0:
        raise RuntimeError(f"LP failed: {res.message}")
    return float(res.fun), len(near)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", default=str(DEFAULT_MODELS_DIR),
                        help="folder with tasks.json (default: the paper's)")
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: all)")
    parser.add_argument("--band", type=float, default=LOADED_GAP_TOLERANCE,
                        help=f"largest distance of a contact point, m (default {LOADED_GAP_TOLERANCE:g}: "
                             "the true-contact goal; 3e-4 is what the paper's relaxation accepts)")
    parser.add_argument("--grid", type=int, default=5, help="rotations per axis inside the relaxation (default 5)")
    parser.add_argument("--vertices", action="store_true",
                        help="add the object mesh's vertices to the cloud (a superset of the solver's touch "
                             "points, StocsOptions.touch_points)")
    args = parser.parse_args(argv)
    if not args.band > 0 or args.grid < 1:
        print("check_rest_poses: error: --band must be > 0 and --grid >= 1", file=sys.stderr)
        return 2
    names = [n.strip() for n in args.tasks.split(",")] if args.tasks else None
    builtin = [n for n in names or [] if n in builtin_tasks()]
    paper = None if names is None else [n for n in names if n not in builtin]
    try:
        tasks = {n: (pt.task, pt.stand_in) for n, pt in load_paper_tasks(args.models, paper).items()} \
            if paper is None or paper else {}
        tasks.update({n: (load_builtin(n), False) for n in builtin})
    except (PaperTaskError, TaskError, ValueError, OSError) as exc:
        print(f"check_rest_poses: error: {exc} (built-in tasks: {', '.join(sorted(builtin_tasks()))})",
              file=sys.stderr)
        return 2
    print(f"{'task':15s} {'pose':5s} {'weight N':>8s} {'at file rotation':>17s} {'best in relaxation':>19s}  points")
    for name, (task, stand_in) in tasks.items():
        pb = task.problem
        cloud = np.vstack([task.points, task.mesh.vertices]) if args.vertices else task.points
        for label, pose, tol in (("start", pb.start, pb.start_tolerance), ("goal", pb.goal, pb.goal_tolerance)):
            x0 = rested_position(pb, cloud, pose.rotation, pose.translation)
            r0, _ = rest_residual(pb, cloud, pose.rotation, x0, args.band)  # already resting: one query
            out0 = "" if within_bounds(pb, x0) else "*"
            g = np.linspace(-tol, tol, args.grid)
            best, best_n = np.inf, 0
            for w in itertools.product(g, g, g):  # a few hundred LPs at most
                R = pose.rotation @ pin.exp3(np.array(w))
                x = rested_position(pb, cloud, R, pose.translation)
                if not within_bounds(pb, x):
                    continue  # the solver's position bounds forbid this rest
                r, n = rest_residual(pb, cloud, R, x, args.band)
                if r < best:
                    best, best_n = r, n
            mark = " †" if stand_in else ""
            print(f"{name + mark:15s} {label:5s} {pb.weight:8.3f} {f'{r0:.2e}{out0}':>17s} {best:19.2e}  {best_n}")
    print("* the rest at the file rotation leaves the position bounds; the best in the relaxation counts only "
          "rests within them (inf: none)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
