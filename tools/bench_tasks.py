#!/usr/bin/env python3
"""Benchmark of STOCS on the built-in tasks, per oracle, and of its scaling in point count.

For every task and oracle: success (from the independent physics check), outer
iterations, average index points per step, wall time. With --scaling, one task is re-run
with its object sampled at 1k, 70k and 1M points and the time ratios to 1k are printed:
contact selection is what keeps point count nearly free.

    python tools/bench_tasks.py [--tasks box_push,box_pivot] [--oracles TAMVO+SD+TS,MVO]
                                [--scaling box_pivot] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from dataclasses import replace

import numpy as np

from stocs_pin.geometry.pointcloud import sample_surface
from stocs_pin.oracle import OracleKind
from stocs_pin.stocs import solve, stocs_options_for
from stocs_pin.tasks import builtin_tasks, load_builtin
from stocs_pin.verify import check


def run(task, kind, points=None):
    pts = task.points if points is None else points
    t0 = time.perf_counter()
    options = stocs_options_for(task, kind)
    # As solve_task: with the object mesh (touch points, mesh refinement, the mesh check).
    meshes = dict(object_mesh=task.mesh, environment_parts=task.environment_parts)
    result = solve(task.problem, pts, options, **meshes)
    wall = time.perf_counter() - t0
    # The check solve() ran (with the mesh check), with the tolerances of these options
    # (success requires it); its cloud-level figures again, for the table.
    phys = check(task.problem, result, pts, options)
    return result, phys, result.success, wall


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(builtin_tasks()), help="comma-separated built-in tasks")
    parser.add_argument("--oracles", default="TAMVO+SD+TS",
                        help="comma-separated oracles, or 'paper' for the five oracles of Table I")
    parser.add_argument("--scaling", default=None, help="task to re-run at 1k / 70k / 1M points")
    parser.add_argument("--csv", default=None, help="also write the rows to this CSV file")
    args = parser.parse_args(argv)
    if args.oracles == "paper":
        kinds = [k for k in OracleKind if k is not OracleKind.ALL]
    else:
        kinds = [OracleKind.parse(k) for k in args.oracles.split(",")]
    rows = []
    print(f"{'task':14s} {'oracle':12s} {'points':>7s} {'ok':>5s} {'outer':>5s} {'idx/step':>8s} {'time s':>7s}  "
          f"{'penetr. m':>9s} {'compl.':>8s} {'balance N':>9s}  message")
    for name in args.tasks.split(","):
        task = load_builtin(name)
        for kind in kinds:
            try:
                result, phys, ok, wall = run(task, kind)
            except ValueError as exc:  # e.g. ALL on a dense cloud
                print(f"{name:14s} {kind.value:12s} {task.n_points:7d}  skipped: {exc}", flush=True)
                continue
            idx = float(np.mean([len(i) for i in result.contact_indices]))
            rows.append(dict(task=name, oracle=kind.value, points=task.n_points, success=ok,
                             outer_iterations=result.outer_iterations, index_points=idx, time_s=wall,
                             penetration=phys.penetration, complementarity=phys.complementarity,
                             balance=max(phys.balance_force, phys.balance_torque), message=result.message))
            print(f"{name:14s} {kind.value:12s} {task.n_points:7d} {ok!s:>5s} {result.outer_iterations:5d} "
                  f"{idx:8.2f} {wall:7.2f}  {phys.penetration:9.1e} {phys.complementarity:8.1e} "
                  f"{max(phys.balance_force, phys.balance_torque):9.1e}  {result.message}", flush=True)
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    if args.scaling:
        task = load_builtin(args.scaling)
        if task.mesh is None:
            print(f"--scaling needs a mesh object; {args.scaling} has a point cloud", file=sys.stderr)
            return 2
        print(f"\nscaling on {args.scaling} (TAMVO+SD+TS):")
        base = None
        for target in (1_000, 70_000, 1_000_000):
            resolution = float(np.sqrt(task.mesh.area / target))
            pts = sample_surface(task.mesh, resolution, seed=0)
            result, phys, ok, wall = run(replace(task), OracleKind.TAMVO_SD_TS, pts)
            base = base or wall
            print(f"  {len(pts):8d} points  ok {ok}  outer {result.outer_iterations}  {wall:7.2f} s  "
                  f"ratio to 1k {wall / base:5.2f}", flush=True)
    return 0 if all(r["success"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
