#!/usr/bin/env python3
"""Do the solver constants tuned on paper tasks hold on tasks not used to tune them?

The constants below were tuned on the paper's tasks (plane_koala, sofa_pillow, plate_plate
and the box tests). The held-out set is the built-in tasks on mesh environments and
box_step, none of which existed when they were tuned. Each variant changes one constant
(to "off" or to a neighbouring value) and solves every held-out task with TAMVO+SD+TS;
the table gives, per variant, the successes (converged and verified), the total QPs and
the total time, so a constant is kept only if its default is at least as good.

The load-shedding constants (``SHED_LOAD``, ``SHED_CHANGE``, ``polish_iterations``) were
chosen on box_pivot and box_push; check them on the other built-in tasks with
``--tasks box_push,box_step,ltool_rotate,blob_pivot,box_wall,cylinder_wall,box_corner
--variants SHED,polish``.

Usage: ``python tools/check_constants.py [--tasks a,b,...] [--variants prefix,...]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import stocs_pin.sqp as sqp  # noqa: E402
from stocs_pin.stocs import solve, stocs_options_for  # noqa: E402
from stocs_pin.tasks import load_builtin  # noqa: E402

HELD_OUT = ("box_board", "box_wall", "box_corner", "box_shelf", "cylinder_wall", "box_wall_pivot", "box_step",
            "box_slope", "box_ledge", "box_bowl", "cylinder_curve", "box_wall_slide",
            "edge_wall_slide", "cylinder_rim_roll")
# box_ledge chose FINISH_EXTRA and resume_relaxed: leave it out when checking those.


def variants():
    """(label, module constant overrides, options transform) per variant."""
    return [
        ("defaults", {}, lambda o: o),
        ("PLAIN_RETRY_DEPTH = inf (gate off)", {"PLAIN_RETRY_DEPTH": float("inf")}, lambda o: o),
        ("stall_decrease = 0.05", {}, lambda o: replace(o, sqp=replace(o.sqp, stall_decrease=0.05))),
        ("stall_decrease = 0.2", {}, lambda o: replace(o, sqp=replace(o.sqp, stall_decrease=0.2))),
        ("eps_primal_infeasibility = 1e-4", {},
         lambda o: replace(o, sqp=replace(o.sqp, qp=replace(o.sqp.qp, eps_primal_infeasibility=1e-4)))),
        ("eps_primal_infeasibility = 1e-6", {},
         lambda o: replace(o, sqp=replace(o.sqp, qp=replace(o.sqp.qp, eps_primal_infeasibility=1e-6)))),
        ("iterative_refinement = 10 (proxsuite's)", {},
         lambda o: replace(o, sqp=replace(o.sqp, qp=replace(o.sqp.qp, iterative_refinement=10)))),
        ("exchange_penetration = inf (hand-back off)", {}, lambda o: replace(o, exchange_penetration=float("inf"))),
        # The load-shedding polish (tuned on box_pivot; run with --tasks on the other built-ins).
        ("SHED_LOAD = 1e-3", {"SHED_LOAD": 1e-3}, lambda o: o),
        ("SHED_LOAD = 1e-5", {"SHED_LOAD": 1e-5}, lambda o: o),
        ("SHED_CHANGE = 1e-8", {"SHED_CHANGE": 1e-8}, lambda o: o),
        ("SHED_CHANGE = 1e-6", {"SHED_CHANGE": 1e-6}, lambda o: o),
        ("polish_iterations = 3", {},
         lambda o: replace(o, sqp=replace(o.sqp, scholtes=replace(o.sqp.scholtes, polish_iterations=3)))),
        ("polish_iterations = 12", {},
         lambda o: replace(o, sqp=replace(o.sqp, scholtes=replace(o.sqp.scholtes, polish_iterations=12)))),
        # Chosen on box_ledge (seeds 3 and 5; hold it out with --tasks).
        ("FINISH_EXTRA = 0 (finishing off)", {"FINISH_EXTRA": 0}, lambda o: o),
        ("resume_relaxed = False", {}, lambda o: replace(o, resume_relaxed=False)),
        # Found on sofa_pillow.
        ("deep_candidates = False", {}, lambda o: replace(o, deep_candidates=False)),
        # Found on plane_drug (a paper task, not among these).
        ("tight_restart = False", {}, lambda o: replace(o, tight_restart=False)),
        # Chosen on box_pivot (not among these).
        ("TIGHTENING_DECREASE = 0.3", {"TIGHTENING_DECREASE": 0.3}, lambda o: o),
        ("TIGHTENING_DECREASE = 0.7", {"TIGHTENING_DECREASE": 0.7}, lambda o: o),
        # Found on plane_sphere and sphere_roll (neither among these).
        ("touch_points = False", {}, lambda o: replace(o, touch_points=False)),
    ]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(HELD_OUT), help="comma-separated built-in tasks")
    parser.add_argument("--variants", default=None,
                        help="comma-separated prefixes of the variant labels to run (default: all)")
    args = parser.parse_args(argv)
    tasks = {name: load_builtin(name) for name in args.tasks.split(",")}
    print(f"{'variant':44s} {'solved':>7s} {'QPs':>5s} {'time s':>7s}  per task (outer/QPs/s, x = failed)")
    chosen = variants()
    if args.variants:
        prefixes = [p.strip() for p in args.variants.split(",")]
        chosen = [v for v in chosen if v[0] == "defaults" or any(v[0].startswith(p) for p in prefixes)]
    for label, constants, transform in chosen:
        saved = {k: getattr(sqp, k) for k in constants}
        for k, v in constants.items():
            setattr(sqp, k, v)
        try:
            rows, ok, qps, total = [], 0, 0, 0.0
            for name, task in tasks.items():
                options = transform(stocs_options_for(task))
                t0 = time.perf_counter()
                # As solve_task: with the object mesh (touch points, mesh refinement, the
                # mesh-level check).
                result = solve(task.problem, task.points, options, object_mesh=task.mesh,
                               environment_parts=task.environment_parts)
                elapsed = time.perf_counter() - t0
                n_qp = sum(i.sqp_iterations for i in result.iterations)
                ok += result.success
                qps += n_qp
                total += elapsed
                rows.append(f"{name}:{result.outer_iterations}/{n_qp}/{elapsed:.1f}{'' if result.success else 'x'}")
        finally:
            for k, v in saved.items():
                setattr(sqp, k, v)
        print(f"{label:44s} {ok:3d}/{len(tasks):<3d} {qps:5d} {total:7.1f}  {' '.join(rows)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
