#!/usr/bin/env python3
"""Benchmark of the QP row order: rows grouped by time step against one global RCM order.

proxsuite 0.8 eliminates the constraint rows after the variables, in the order given,
and most of its time goes into rank-one factor updates along the elimination tree (see
``SQPSolver._row_order``). This tool solves one paper task with TAMVO+SD+TS, rebuilds the
inner problem on its final index sets, and solves that inner problem from the initial
guess twice: with the library's step-grouped row order and with the previous global RCM
order. It prints the QP count, the time inside proxsuite, their ratio and how far the
two solutions differ (the QPs are the same up to a row permutation).

    python tools/bench_qp_order.py [--task plate_plate] [--models DIR]

Exit code 0; 2 on bad input (unknown task, missing models).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from stocs_pin import sqp
from stocs_pin.mpcc import InnerMPCC
from stocs_pin.oracle import OracleKind
from stocs_pin.paper import DEFAULT_MODELS_DIR, PaperTaskError, load_paper_tasks
from stocs_pin.stocs import solve


class GlobalRCMSolver(sqp.SQPSolver):
    """The SQP with the previous row order: reverse Cuthill-McKee over all rows."""

    def _row_order(self, B, layout=None, reduced=None):
        key = (B.shape, B.nnz, hash(B.indptr.tobytes()), hash(B.indices.tobytes()))
        if key not in self._orders:
            self._orders.clear()
            self._orders[key] = sqp._rcm(B)
        return self._orders[key]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="plate_plate", help="paper task name (default plate_plate)")
    parser.add_argument("--models", default=str(DEFAULT_MODELS_DIR), help="folder with tasks.json")
    args = parser.parse_args(argv)
    try:
        task = load_paper_tasks(args.models, [args.task])[args.task]
    except PaperTaskError as exc:
        print(f"bench_qp_order: {exc}", file=sys.stderr)
        return 2
    options = task.stocs_options(OracleKind.TAMVO_SD_TS)
    result = solve(task.problem, task.points, options)
    sets = result.contact_indices
    print(f"{args.task}: STOCS {result.status} in {result.time:.2f} s; inner problem on its final "
          f"index sets, {np.mean([len(s) for s in sets]):.2f} points per step")
    mpcc = InnerMPCC(task.problem, [task.points[s] for s in sets])
    start = mpcc.initial_iterate()
    print(f"{'row order':18s} {'status':12s} {'QPs':>4s} {'QP time s':>10s} {'per QP ms':>10s}")
    runs = {}
    for label, solver in (("step-grouped", sqp.SQPSolver(options.sqp)),
                          ("global RCM", GlobalRCMSolver(options.sqp))):
        t0 = time.perf_counter()
        res = solver.solve(mpcc, start)
        wall = time.perf_counter() - t0
        runs[label] = (res, wall)
        print(f"{label:18s} {res.status.value:12s} {res.iterations:4d} {res.timings.qp:10.2f} "
              f"{1e3 * res.timings.qp / max(res.iterations, 1):10.0f}")
    (new, _), (old, _) = runs["step-grouped"], runs["global RCM"]
    ratio = old.timings.qp / max(new.timings.qp, 1e-12)
    gap = float(np.max(np.abs(new.iterate.positions - old.iterate.positions)))
    print(f"global RCM / step-grouped QP time: {ratio:.2f}x; largest position difference of the "
          f"two solutions {gap:.1e} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
