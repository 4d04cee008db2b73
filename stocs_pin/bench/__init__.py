"""``stocs-pin bench``: reproduce the paper's Table I and Table II on a ``tasks.json`` folder.

Every task of the folder (:func:`stocs_pin.paper.load_paper_tasks`) is solved with
``stocs_options_for(task, oracle, max_outer_iterations=<the file's outer_iterations_max>)``
-- no per-task tuning. ``success`` is ``result.success``, which already requires the
independent check (:mod:`stocs_pin.verify`, with the Coal mesh-level check and the
tolerances of the run's own options) to pass; ``solver_success`` says whether the loop
converged, ``physics_pass`` whether the check passed.

- Table II: every task with TAMVO+SD+TS, in two blocks (the paper's meshes; the three
  stand-ins, each with one line on how it was fitted): point counts (ours and the paper's;
  by default ours are the paper's, ``--points``), outer iterations, index points (the
  paper's "average active index points for each iteration": per time step, averaged over
  the outer iterations), solve time, success, whole-cloud and Coal mesh-level penetration,
  the widest loaded gap, complementarity and balance residuals, the paper's time, the
  reference implementation's time (``reference_times.md``) and the ratios.
- Table I: success rate of each of the five oracles over the same tasks, next to the
  paper's, with the paper's Alg. 1 as published and with stocs_pin's loop (``--loops``;
  both by default), and the paper's Fig. 4 per loop as PNGs.

Output in ``--out`` (written atomically): ``table2.csv``, ``table1.csv`` (one row per task
and oracle, ``success`` true/false), ``tables.md``, ``fig4_index_points.png``,
``fig4_time.png``, ``results/<task>_<oracle>.{npz,json}`` (``StocsResult.save``) and
``logs/<task>_<oracle>.log`` (one line per outer iteration; per SQP iteration with -vv),
``channel/<task>_<oracle>.jsonl`` (the run's structured progress, JSON lines written by the
solving process: :mod:`stocs_pin.bench.runner`) and ``runs.jsonl`` (one line per finished
run; ``--resume`` reuses them). Paper-loop runs append ``_paper-loop`` to the stem.
The Markdown tables are printed at the end.

``--time-limit SECONDS`` (default none) is every solve's ``StocsOptions.time_limit``: the
solve stops there (a failure, status ``time_limit``, its plan checked and saved). Each
solve then runs in its own forked process, killed if it overruns the limit by far (its
outer iterations so far are then read from its channel). The same budget for every task.

Solve times are ``StocsResult.time`` (the whole STOCS loop) and exclude the one-off
environment SDF bake, as the reference times do.

Exit code: 0 if every TAMVO+SD+TS run (the Table II oracle) succeeded -- or, when no such run
was requested, every run --, 1 otherwise, 2 on bad input (options, tasks.json, meshes).

Usage::

    python tools/bench_paper.py [--models DIR] [--out DIR] [--tasks a,b] [--oracles LIST|all]
                                [--table I|II|both] [--loops stocs_pin,paper | --paper-loop]
                                [--points paper|resolution] [--jobs N] [--time-limit S]
                                [--resume] [--quick] [-q | -v]

Modules: :mod:`~stocs_pin.bench.runner` (the solves, their channel, the journal),
:mod:`~stocs_pin.bench.report` (tables, figures, files), :mod:`~stocs_pin.bench.main` (the
command line).
"""

from .main import QUICK_TASKS, bench_main, build_parser
from .report import (
    RUN_COLUMNS,
    TABLE2_COLUMNS,
    markdown_table1,
    markdown_table2,
    parse_reference_times,
    plot_fig4,
)
from .runner import LOOPS, PAPER_LOOP, RunChannel, read_channel, run_one

__all__ = [
    "LOOPS",
    "PAPER_LOOP",
    "QUICK_TASKS",
    "RUN_COLUMNS",
    "TABLE2_COLUMNS",
    "RunChannel",
    "bench_main",
    "build_parser",
    "markdown_table1",
    "markdown_table2",
    "parse_reference_times",
    "plot_fig4",
    "read_channel",
    "run_one",
]
