#!/usr/bin/env python
"""Timings of the arm layer (stocs_pin.robot) on this machine; prints figures, asserts nothing.

1. IK step rules: DLS with clamping vs the proxsuite box QP on random forward-kinematics
   targets of the Panda (from a perturbed configuration, as along a trajectory, and from the
   reference configuration with restarts): success rate, iterations, time per solve.
2. Mapping an 11-step plan (box_push, box_pivot) onto the Panda at the task's base, with
   each step rule (target: < 0.2 s).
3. The base search on both tasks (target: < 5 s).
4. Collision checks per step on the paper's sofa environment (sofa_pillow: the 898-face sofa
   mesh and the 24k-face pillow as Coal BVHs; target: < 5 ms per step).

Usage: python tools/bench_robot.py [--repeats 5] [--skip-sofa]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import pinocchio as pin

from stocs_pin.robot import (
    Arm,
    CollisionScene,
    IKMethod,
    IKOptions,
    MappingOptions,
    base_from_xyz_yaw,
    map_to_robot,
    search_base,
    solve_ik,
)
from stocs_pin.stocs import solve, stocs_options_for
from stocs_pin.tasks import load_builtin


def bench_ik(arm: Arm, n: int = 200) -> None:
    print(f"IK on {n} random FK targets (Panda, seed 0)")
    for method in (IKMethod.DLS, IKMethod.QP):
        for start_kind in ("near (q + N(0, 0.3))", "reference + restarts"):
            rng = np.random.default_rng(0)
            opts = IKOptions(method=method)
            ok, its, times, errs = 0, [], [], []
            for _ in range(n):
                q_true = arm.random_configuration(rng)
                target = arm.tool_placement(q_true)
                if start_kind.startswith("near"):
                    start = arm.clamp(q_true + rng.normal(scale=0.3, size=arm.model.nq))
                    t0 = time.perf_counter()
                    res = solve_ik(arm, target, start, opts)
                    restarts = 0
                else:
                    t0 = time.perf_counter()
                    res = solve_ik(arm, target, arm.q_reference, opts)
                    restarts = 0
                    while not res.reached and restarts < opts.restarts:
                        restarts += 1
                        res = solve_ik(arm, target, arm.random_configuration(rng), opts)
                times.append(time.perf_counter() - t0)
                ok += res.reached
                its.append(res.iterations)
                errs.append(res.position_error)
            print(
                f"  {method.value:4s} from {start_kind:22s}: reached {ok}/{n}, median iterations "
                f"{statistics.median(its):.0f}, median {statistics.median(times) * 1e3:.2f} ms, "
                f"max {max(times) * 1e3:.1f} ms, worst reached position error "
                f"{max(e for e in errs if e < 1e-4) if ok else float('nan'):.1e} m"
            )


def bench_mapping(arm: Arm, tasks: dict, repeats: int) -> None:
    print("mapping an 11-step plan at the task's base (median of repeats; target < 0.2 s)")
    for name, (task, result) in tasks.items():
        for method in (IKMethod.DLS, IKMethod.QP):
            opts = MappingOptions(ik=IKOptions(method=method))
            times, plan = [], None
            for _ in range(repeats):
                t0 = time.perf_counter()
                plan = map_to_robot(result, task, arm, options=opts)
                times.append(time.perf_counter() - t0)
            print(
                f"  {name:10s} {method.value:4s}: {statistics.median(times):.3f} s, ok {plan.ok}, "
                f"worst torque ratio {max(s.torque_ratio for s in plan.steps):.3f}, "
                f"worst velocity ratio {max(s.velocity_ratio for s in plan.steps):.3f}, "
                f"min clearance {min(s.min_distance for s in plan.steps) * 1e3:.1f} mm"
            )
        t0 = time.perf_counter()
        map_to_robot(result, task, arm, options=MappingOptions(check_collisions=False))
        print(f"  {name:10s} dls without collision checks: {time.perf_counter() - t0:.3f} s")


def bench_search(arm: Arm, tasks: dict) -> None:
    print("base search (target < 5 s)")
    for name, (task, result) in tasks.items():
        t0 = time.perf_counter()
        plan, stats = search_base(result, task, arm)
        elapsed = time.perf_counter() - t0
        xyzq = pin.SE3ToXYZQUAT(plan.base)
        yaw = float(pin.log3(plan.base.rotation)[2])
        print(
            f"  {name:10s}: {elapsed:.2f} s, {stats['mapped']} mapped of {stats['candidates']} "
            f"candidates, {stats['feasible']} feasible, ok {plan.ok}, margin {plan.margin:.3f}, "
            f"base x y z {np.round(xyzq[:3], 3).tolist()} yaw {yaw:.3f} rad"
        )


def bench_sofa(arm: Arm, repeats: int) -> None:
    from stocs_pin.paper import load_paper_tasks

    paper = load_paper_tasks(names=["sofa_pillow"])["sofa_pillow"]
    task = paper.task
    env = task.environment_parts
    print(
        f"collision checks on sofa_pillow: environment {[(p.kind, p.mesh.n_faces) for p in env]} "
        f"faces, object {task.mesh.n_faces} faces"
    )
    t0 = time.perf_counter()
    result = solve(task.problem, task.points, paper.stocs_options(verbose=False))
    print(f"  STOCS solve {time.perf_counter() - t0:.2f} s, success {result.success}")
    scene = CollisionScene(arm, env, task.mesh)
    print(
        f"  scene: {arm.collision_model.ngeoms} arm geometries, {len(scene.geom_model.collisionPairs)} "
        f"pairs checked per step"
    )
    t0 = time.perf_counter()
    plan, stats = search_base(result, task, arm, MappingOptions(point_contact=True))
    print(
        f"  base search (point contact) {time.perf_counter() - t0:.2f} s: {stats['feasible']} feasible of "
        f"{stats['mapped']} mapped; {plan.message[:160]}"
    )
    scene.set_base(plan.base)
    per_step = []
    for _ in range(repeats):
        for q, oMb in zip(plan.q, result.poses):
            t0 = time.perf_counter()
            scene.check(q, oMb)
            per_step.append(time.perf_counter() - t0)
    print(
        f"  collision check per step (distances + collisions of every pair): median "
        f"{statistics.median(per_step) * 1e3:.2f} ms, max {max(per_step) * 1e3:.2f} ms"
    )
    # The reference configuration in front of the sofa (no pair within the window).
    base = base_from_xyz_yaw(0.9, 0.45, 0.0, np.pi)
    scene.set_base(base)
    times = []
    for _ in range(repeats * 10):
        t0 = time.perf_counter()
        rep = scene.check(arm.q_reference, result.poses[0])
        times.append(time.perf_counter() - t0)
    print(
        f"  check at the reference configuration from base (0.9, 0.45): median "
        f"{statistics.median(times) * 1e3:.2f} ms, min distance {rep.min_distance:.3f} m (the 5 cm window: nothing nearer), "
        f"{len(rep.colliding)} colliding pairs"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-sofa", action="store_true")
    args = parser.parse_args()
    t0 = time.perf_counter()
    arm = Arm.load("panda")
    print(f"Arm.load('panda'): {time.perf_counter() - t0:.2f} s; reach estimate {arm.reach:.3f} m")
    bench_ik(arm)
    tasks = {}
    for name in ("box_push", "box_pivot"):
        task = load_builtin(name)
        result = solve(task.problem, task.points, stocs_options_for(task, verbose=False))
        tasks[name] = (task, result)
    bench_mapping(arm, tasks, args.repeats)
    bench_search(arm, tasks)
    if not args.skip_sofa:
        bench_sofa(arm, args.repeats)


if __name__ == "__main__":
    main()
