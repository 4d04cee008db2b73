#!/usr/bin/env python3
"""Time and widest loaded gap of STOCS plans, one JSON line per task.

For each built-in task (``--builtin``) and paper task (``--paper``) this solves the task
with its default options (the TAMVO+SD+TS oracle, the paper tasks' outer-iteration caps)
and prints the wall time, the status, whether the plan is a success (the solver converged
and the independent check passed), and the widest gap a contact force above 1 % of the
weight acts across: recomputed here from the result's world forces and the environment's
distance at the contact points rebuilt from the poses and the cloud indices (and, where the
environment has exact mesh distances, on those), not from the solver's numbers.

    python tools/bench_contact_gaps.py [--builtin all|a,b] [--paper a,b] [--models DIR]

The goal of issue 12 is a widest loaded gap of at most 5e-5 m on every task.

On mesh environments it also reports ``face_cone_excess_N``: the largest ``|f_t| - mu f_n``
of a loaded contact force about the normal of the mesh *face* nearest the contact point
(found here with Coal's own call, on the contact's environment part), and
``face_normal_angle_rad``, the largest angle between that normal and the contact normal of
:mod:`stocs_pin.geometry.exact` that the homotopy works with (interpolated across smooth
edges, rounded at convex creases; the solver's final pass and ``verify`` use the faces').
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's stocs_pin

from stocs_pin.stocs import solve, stocs_options_for  # noqa: E402
from stocs_pin.tasks import builtin_tasks, load_builtin  # noqa: E402

LOADED_FRACTION = 1e-2


def loaded_gaps(problem, result, cloud) -> tuple[float, float, float | None]:
    """(widest loaded gap on the environment's distance, its force, the same on exact
    distances or None), from the poses, the cloud indices and the world forces."""
    env = problem.environment
    # Touch points and mesh refinement extend the cloud; the indices may refer to them.
    cloud = result.solver_cloud(cloud)
    widest, force, widest_exact = 0.0, 0.0, None
    has_exact = hasattr(env, "evaluate_exact")
    for X, idx, f in zip(result.poses, result.contact_indices, result.contact_forces):
        if len(idx) == 0:
            continue
        p = cloud[idx] @ X.rotation.T + X.translation
        loaded = np.linalg.norm(f, axis=1) > LOADED_FRACTION * problem.weight
        if not loaded.any():
            continue
        phi = env.distance(p[loaded])
        j = int(np.argmax(phi))
        if phi[j] > widest:
            widest, force = float(phi[j]), float(np.linalg.norm(f[loaded][j]))
        if has_exact:
            phi_x, _ = env.evaluate_exact(p[loaded])
            widest_exact = max(widest_exact or 0.0, float(phi_x.max()))
    return widest, force, widest_exact


def _mesh_distances(env) -> list:
    """The exact mesh queries (:class:`~stocs_pin.geometry.exact.MeshDistance`) behind ``env``
    and its contact parts (grids with a mesh attached, mesh patches)."""
    found, todo = [], [env, *getattr(env, "contact_parts", ())]
    while todo:
        field = todo.pop()
        for attr in ("exact", "distance_to_patch"):
            mesh = getattr(field, attr, None)
            if mesh is not None and all(mesh is not m for m in found):
                found.append(mesh)
        todo.extend(f for f in (getattr(field, "whole", None),) if f is not None)
    return found


def face_cone_excess(problem, result, cloud) -> tuple[float | None, float | None]:
    """(largest cone excess about the nearest face's normal, N; largest angle between that
    normal and the contact normal, rad) over the loaded contacts; (None, None) without a mesh."""
    import coal

    env = problem.environment
    parts = getattr(env, "contact_parts", ())
    per_part = [_mesh_distances(part) for part in parts] if len(parts) > 1 else [_mesh_distances(env)]
    if not any(per_part):
        return None, None
    contact_parts = getattr(result, "contact_parts", None)
    cloud = result.solver_cloud(cloud)
    mu, excess, angle = problem.friction, 0.0, 0.0
    request, origin, point = coal.DistanceRequest(), coal.Transform3s(), coal.Sphere(0.0)
    for t, (X, idx, f) in enumerate(zip(result.poses, result.contact_indices, result.contact_forces)):
        f = np.asarray(f, dtype=np.float64).reshape(-1, 3)
        loaded = np.linalg.norm(f, axis=1) > LOADED_FRACTION * problem.weight
        if not loaded.any():
            continue
        p = cloud[np.asarray(idx)[loaded]] @ X.rotation.T + X.translation
        part_of = (np.asarray(contact_parts[t])[loaded] if contact_parts is not None and len(per_part) > 1
                   else np.zeros(len(p), dtype=np.int64))
        for x, force, j in zip(p, f[loaded], part_of):  # a handful per step (a tool)
            field = parts[j] if len(per_part) > 1 else env
            n_used = field.evaluate_exact(x[None])[1][0]  # the solver's smoothed contact normal
            best = (np.inf, None)
            for mesh in per_part[j]:
                placement = coal.Transform3s()
                placement.setTranslation(x)
                res = coal.DistanceResult()
                d = coal.distance(mesh.bvh, origin, point, placement, request, res)
                if d < best[0]:
                    best = (d, mesh.face_normals[res.b1])
            if best[1] is None:  # a primitive part: its normal is exact
                continue
            n = best[1] if best[1] @ n_used >= 0 else -best[1]
            fn = float(force @ n)
            excess = max(excess, float(np.linalg.norm(force - fn * n)) - mu * fn)
            angle = max(angle, float(np.arccos(np.clip(n @ n_used, -1.0, 1.0))))
    return excess, angle


def run(label: str, problem, cloud, options, **kwargs) -> dict:
    t0 = time.perf_counter()
    result = solve(problem, cloud, options, **kwargs)
    wall = time.perf_counter() - t0
    gap, gap_force, gap_exact = loaded_gaps(problem, result, cloud)
    failures = list(result.verification.get("failures", []))
    cone_face, angle_face = face_cone_excess(problem, result, cloud)
    return dict(task=label, time_s=round(wall, 3), status=result.status, success=bool(result.success),
                outer=result.outer_iterations, qps=int(sum(i.sqp_iterations for i in result.iterations)),
                widest_loaded_gap_m=gap, gap_force_N=gap_force, gap_force_of_weight=gap_force / problem.weight,
                widest_loaded_gap_exact_m=gap_exact, face_cone_excess_N=cone_face,
                face_normal_angle_rad=angle_face, check_failures=failures)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--builtin", default="", help="comma-separated built-in tasks, or 'all'")
    parser.add_argument("--paper", default="", help="comma-separated paper tasks (stocs_pin.paper)")
    parser.add_argument("--models", default=None, help="folder of the paper's tasks.json")
    args = parser.parse_args(argv)
    names = list(builtin_tasks()) if args.builtin == "all" else [n for n in args.builtin.split(",") if n]
    for name in names:
        task = load_builtin(name)
        row = run(name, task.problem, task.points, stocs_options_for(task), object_mesh=task.mesh,
                  environment_parts=task.environment_parts)
        print(json.dumps(row), flush=True)
    papers = [n for n in args.paper.split(",") if n]
    if papers:
        from stocs_pin.paper import DEFAULT_MODELS_DIR, load_paper_tasks

        ptasks = load_paper_tasks(args.models or DEFAULT_MODELS_DIR, papers)
        for name, pt in ptasks.items():
            row = run(name, pt.problem, pt.points, pt.stocs_options(), object_mesh=pt.task.mesh,
                      environment_parts=pt.task.environment_parts)
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
