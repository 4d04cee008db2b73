#!/usr/bin/env python3
"""Benchmark of the inner SQP on the box-push MPCC (T = 11, 6 index points per step).

Prints SQP iterations, the inner solve time, the share spent inside proxsuite, and the
per-iteration log. Not a test: figures go into notes and issue reports. ``--grid N`` puts
an N x N grid of index points on the bottom face instead (a flat face on a flat surface,
where the oracles select many equally close points: ``--grid 7`` is 49 per step).

    python tools/bench_sqp.py [--repeat N] [--grid N] [--verbose]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np
import pinocchio as pin

from stocs_pin.geometry.sdf import HalfSpace
from stocs_pin.mpcc import InnerMPCC
from stocs_pin.problem import Bounds, RigidObject, RobotContact, TrajectoryProblem
from stocs_pin.sqp import SQPOptions, SQPSolver

SIDE, MASS = 0.05, 0.1


def box_push_problem(n_steps: int = 11, grid: int = 0) -> tuple[TrajectoryProblem, list[np.ndarray]]:
    body = RigidObject(MASS, [SIDE / 2] * 3, np.eye(3) * MASS * 2 * SIDE**2 / 12, size=SIDE * np.sqrt(3))
    robot = RobotContact(
        [[0.025, 0, 0.04], [0.02, 0, 0.025], [0.03, 0, 0.025], [0.025, 0, 0.01]], [[0, 1, 0]] * 4, 1.0
    )
    start = pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.0]))
    goal = pin.SE3(np.eye(3), np.array([0.5, 0.7, 0.0]))
    pb = TrajectoryProblem(
        HalfSpace(), body, robot, start, goal, n_steps=n_steps,
        bounds=Bounds(position=np.array([[0.0] * 3, [1.0] * 3])),
    )
    if grid:
        u = np.linspace(0.0, SIDE, grid)
        points = np.array([[x, y, 0.0] for x in u for y in u])
    else:
        # Four bottom corners and the midpoints of the two bottom edges along y.
        points = np.array(
            [[0, 0, 0], [SIDE, 0, 0], [0, SIDE, 0], [SIDE, SIDE, 0], [0, SIDE / 2, 0], [SIDE, SIDE / 2, 0]], float
        )
    return pb, [points] * n_steps


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=1, help="number of timed solves (default 1)")
    parser.add_argument("--grid", type=int, default=0, metavar="N",
                        help="an N x N grid of index points on the bottom face (default: the 6 corner and edge points)")
    parser.add_argument("--verbose", action="store_true", help="print the SQP iteration table")
    args = parser.parse_args(argv)
    if args.verbose:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.grid == 1 or args.grid < 0:
        parser.error("--grid must be 0 (off) or >= 2")
    pb, index_points = box_push_problem(grid=args.grid)
    mpcc = InnerMPCC(pb, index_points)
    print(f"box push: T = {pb.n_steps}, {mpcc.layout.n_points // pb.n_steps} index points per step, "
          f"{mpcc.layout.size} variables")
    walls = []
    for _ in range(args.repeat):
        solver = SQPSolver(SQPOptions(verbose=args.verbose))
        t0 = time.perf_counter()
        res = solver.solve(mpcc, mpcc.initial_iterate())
        walls.append(time.perf_counter() - t0)
    r = res.residuals
    print(f"status            {res.status.value} ({res.message or 'ok'})")
    print(f"SQP iterations    {res.iterations} (QPs)")
    print(f"inner solve       {min(walls):.3f} s (best of {args.repeat}); target 0.5 s")
    print(f"inside proxsuite  {res.timings.qp:.3f} s = {100 * res.timings.qp / max(res.timings.total, 1e-12):.0f} % "
          f"(assembly {res.timings.assembly:.3f} s, other {res.timings.other:.3f} s)")
    print(f"per QP            {1e3 * res.timings.qp / max(res.iterations, 1):.0f} ms on average")
    print(f"residuals         penetration {r.penetration:.1e} m, complementarity {r.complementarity:.1e}, "
          f"balance {r.balance_force:.1e} N / {r.balance_torque:.1e} N m")
    print("iter  eps       viol       alpha  qp_iter  qp_ms")
    for e in res.log:
        print(f"{e.iteration:4d}  {e.eps:.1e}  {e.violation:.3e}  {e.alpha:5.3f}  {e.qp_iterations:7d}  {1e3 * e.qp_time:6.0f}")
    return 0 if res.converged else 1


if __name__ == "__main__":
    sys.exit(main())
