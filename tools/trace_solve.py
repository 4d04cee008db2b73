#!/usr/bin/env python3
"""Where one solve's QPs go: their kinds and times, and what refreshing the contact frames does.

Solves one task with its defaults (TAMVO+SD+TS unless ``--oracle``) and prints, per outer
iteration, from the SQP's own log (:class:`stocs_pin.sqp.IterationLog`):

- the QPs given to proxsuite by kind, with count and seconds (an SQP iteration whose plain
  QP failed gives two: that one and the elastic one): plain QPs that solved; plain QPs that failed
  (by proxsuite's status: proven infeasible, or at its iteration cap), each followed by an
  elastic one; the elastic QPs (after a failed plain one, or directly in a run of
  infeasible linearisations); and the SQP iterations the log has no entry for (a failed
  plain QP of a plain-only stage, or a QP that failed outright);
- the frame refreshes: the contact frames (normals, pyramid edges) are parameters of each
  linearisation, refreshed after every accepted step. ``merit_refreshed / merit_after`` is
  the l1 merit of the accepted point with its new frames over the merit the line search
  accepted it with: 1 where the frames do not turn (planes, flat faces), above 1 where
  they do and the problem changes under the SQP (faceted and scanned surfaces). Printed:
  how many refreshes, their median ratio, how many raised the merit by more than 1.5x,
  and the largest.

With ``--qps`` also the SQP table of every QP. Not a test: a diagnostic for notes and
issue reports (docs/true_contact.md and the README's Scanned table tops section quote it).

    python tools/trace_solve.py TASK [--seed N] [--oracle NAME] [--models DIR] [--qps]

``TASK`` is a built-in task name, a task file (``.toml``) or ``paper:NAME`` (a task of the
paper's ``tasks.json`` in ``--models``). Exit code 0 for a successful plan, 1 for a failed
one, 2 for bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stocs_pin.oracle import OracleKind  # noqa: E402
from stocs_pin.paper import DEFAULT_MODELS_DIR, PaperTaskError, load_paper_tasks  # noqa: E402
from stocs_pin.sqp import IterationLog  # noqa: E402
from stocs_pin.stocs import solve, stocs_options_for  # noqa: E402
from stocs_pin.tasks import TaskError, resolve_task  # noqa: E402

#: A refresh that raises the merit by more than this factor is counted as a jump.
JUMP_RATIO = 1.5


def qp_kinds(qps: list[IterationLog]) -> dict[str, tuple[int, float]]:
    """``{kind: (count, seconds)}`` of the QPs an inner solve logged, each QP proxsuite was
    given counted once (a reduced QP's full-QP retry at proxsuite's cap is part of its QP):
    ``plain QP solved``; ``plain QP <status>`` for one that failed (proven infeasible, or at
    the cap) before an elastic one, with its own seconds (``plain_time``); ``elastic QP``
    with the elastic one's seconds."""
    out: dict[str, list] = {}

    def add(kind: str, seconds: float) -> None:
        entry = out.setdefault(kind, [0, 0.0])
        entry[0] += 1
        entry[1] += seconds

    for q in qps:
        if q.qp_mode == "plain":
            add("plain QP solved", q.qp_time)
            continue
        if q.plain_status:
            add(f"plain QP {q.plain_status.removeprefix('PROXQP_')}", q.plain_time)
        add("elastic QP", q.qp_time - q.plain_time)
    return {k: (n, t) for k, (n, t) in out.items()}


def refresh_ratios(qps: list[IterationLog]) -> np.ndarray:
    """``merit_refreshed / merit_after`` of every accepted step that the next QP of its stage
    measured with refreshed frames (steps to a zero merit left out)."""
    ratios = [q.merit_refreshed / q.merit_after for q in qps
              if q.merit_after is not None and q.merit_refreshed is not None and q.merit_after > 0]
    return np.asarray(ratios, dtype=np.float64)


def _load(spec: str, seed: int | None, models: Path):
    """``(paper task or None, problem, points, task)`` of a built-in name, a task file or
    ``paper:NAME``."""
    if spec.startswith("paper:"):
        name = spec.removeprefix("paper:")
        ptask = load_paper_tasks(models, names=[name], seed=0 if seed is None else seed)[name]
        return ptask, ptask.problem, ptask.points, ptask.task
    task = resolve_task(spec, seed=seed)
    return None, task.problem, task.points, task


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("task", help="built-in task name, task file (.toml) or paper:NAME")
    parser.add_argument("--seed", type=int, help="point-cloud sampling seed (default: the task's)")
    parser.add_argument("--oracle", default="TAMVO+SD+TS", help="oracle (default TAMVO+SD+TS)")
    parser.add_argument("--models", type=Path, default=DEFAULT_MODELS_DIR,
                        help=f"folder of the paper's tasks.json for paper:NAME (default {DEFAULT_MODELS_DIR})")
    parser.add_argument("--qps", action="store_true", help="also print every QP")
    args = parser.parse_args(argv)
    if args.seed is not None and args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    try:
        kind = OracleKind(args.oracle)
    except ValueError:
        parser.error(f"unknown oracle {args.oracle!r}; choose from {', '.join(k.value for k in OracleKind)}")
    try:
        ptask, problem, points, task = _load(args.task, args.seed, args.models)
    except (TaskError, PaperTaskError, OSError) as exc:
        print(f"trace_solve: {exc}", file=sys.stderr)
        return 2
    options = ptask.stocs_options(kind) if ptask is not None else stocs_options_for(task, kind)
    t0 = time.perf_counter()
    result = solve(problem, points, options, object_mesh=task.mesh, environment_parts=task.environment_parts)
    seconds = time.perf_counter() - t0
    qps = sum(it.sqp_iterations for it in result.iterations)
    print(f"{args.task}: {result.status}, {'success' if result.success else 'FAILED'}, "
          f"{result.outer_iterations} outer iteration(s), {qps} QPs (SQP iterations), {seconds:.2f} s")
    all_ratios = []
    for k, it in enumerate(result.iterations, start=1):
        qp_seconds = sum(q.qp_time for q in it.qps)
        print(f"outer {k}: {it.index_points:.2f} index points per step, {it.sqp_iterations} QPs, "
              f"{it.time:.2f} s, {qp_seconds:.2f} s in QPs")
        for name, (n, t) in sorted(qp_kinds(it.qps).items(), key=lambda kv: -kv[1][1]):
            print(f"    {name:40s} {n:4d} proxsuite QPs  {t:8.2f} s")
        # The SQP counts its iterations (a plain QP and the elastic one after it are one); a
        # few leave no log entry (a failed plain QP of a plain-only stage, a QP that failed
        # outright).
        unlogged = it.sqp_iterations - len(it.qps)
        if unlogged > 0:
            print(f"    {'SQP iterations not in the log':40s} {unlogged:4d}")
        ratios = refresh_ratios(it.qps)
        all_ratios.append(ratios)
        if len(ratios):
            print(f"    frame refreshes: {len(ratios)}, merit ratio median {np.median(ratios):.2f}, "
                  f"{int((ratios > JUMP_RATIO).sum())} above {JUMP_RATIO}x, largest {ratios.max():.3g}x")
        if args.qps:
            print("     QP      eps      merit   refreshed   viol      step  alpha  mode     qp_it   ms")
            for q in it.qps:
                refreshed = "-" if q.merit_refreshed is None else f"{q.merit_refreshed:9.3e}"
                print(f"    {q.iteration:3d}  {q.eps:7.1e}  {q.merit:9.3e}  {refreshed:>9s}  "
                      f"{q.violation:8.2e}  {q.step_norm:8.2e}  {q.alpha:5.3f}  {q.qp_mode:7s}  "
                      f"{q.qp_iterations:5d}  {1e3 * q.qp_time:6.0f}")
    ratios = np.concatenate(all_ratios) if all_ratios else np.zeros(0)
    if len(ratios):
        print(f"all frame refreshes: {len(ratios)}, median ratio {np.median(ratios):.2f}, "
              f"{int((ratios > JUMP_RATIO).sum())} above {JUMP_RATIO}x, largest {ratios.max():.3g}x")
    if result.verification and not result.success:
        for failure in result.verification.get("failures", []):
            print(f"    check: {failure}")
    return 0 if result.success else 1


if __name__ == "__main__":
    sys.exit(main())
