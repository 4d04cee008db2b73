#!/usr/bin/env python
"""Paper tasks solved at the paper's point count and at the resolution rule: the figures.

``stocs-pin bench`` samples each paper task to the paper's point count by default
(``load_paper_tasks(point_count="paper")``); the former rule sampled
``n = round(area / resolution**2)``. This prints, per task and rule, the cloud size, the
outer iterations, the index points per step (mean over outer iterations), the solve time
and the outcome (TAMVO+SD+TS, the file's outer iteration cap, no other setting).

    python tools/bench_point_counts.py [--tasks plane_cube,plane_sphere,plane_mustard] [--repeat 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from stocs_pin.paper import DEFAULT_MODELS_DIR, load_paper_tasks  # noqa: E402
from stocs_pin.stocs import solve  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=DEFAULT_MODELS_DIR)
    parser.add_argument("--tasks", default="plane_cube,plane_sphere,plane_mustard")
    parser.add_argument("--repeat", type=int, default=1, help="solves per task and rule (best time kept)")
    args = parser.parse_args(argv)
    names = [n for n in args.tasks.split(",") if n]
    print(f"{'task':15s} {'rule':10s} {'points':>7s} {'outer':>5s} {'idx/step':>8s} {'time s':>7s}  status")
    for name in names:
        for rule in ("resolution", "paper"):
            p = load_paper_tasks(args.models, [name], point_count=rule)[name]
            best = None
            for _ in range(args.repeat):
                r = solve(p.problem, p.points, p.stocs_options(), object_mesh=p.task.mesh,
                          environment_parts=p.task.environment_parts)
                best = r if best is None or r.time < best.time else best
            idx = np.mean([it.index_points for it in best.iterations]) if best.iterations else float("nan")
            print(f"{name:15s} {rule:10s} {p.n_points:7d} {best.outer_iterations:5d} {idx:8.2f} "
                  f"{best.time:7.2f}  {best.status}{'' if best.success else ' (FAIL)'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
