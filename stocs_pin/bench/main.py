"""``stocs-pin bench``: the command line (options, the journal, the output folder)."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

from ..oracle import OracleKind
from ..provenance import git_commit
from ..paper import (
    DEFAULT_MODELS_DIR,
    POINT_COUNT_RULES,
    REPO_ROOT,
    TABLE_I_ORACLES,
    PaperTaskError,
    load_paper_tasks,
)
from . import runner
from .report import (
    LOOP_LABELS,
    RUN_COLUMNS,
    TABLE2_COLUMNS,
    TABLE_II_ORACLE,
    _fmt,
    markdown_table1,
    markdown_table2,
    parse_reference_times,
    plot_fig4,
    table2_rows,
    write_csv,
    write_text,
)
from .runner import LOOPS, RUNS_JOURNAL, Job, reusable_rows, run_fingerprint, run_jobs

__all__ = ["QUICK_TASKS", "bench_main", "build_parser"]

#: ``--quick``: a few cheap tasks, one oracle.
QUICK_TASKS = ("plane_cube", "plane_sphere")
DEFAULT_REFERENCE = REPO_ROOT.parent / "shared" / "bench" / "reference_times.md"


def _setup_logging(verbose: int, quiet: bool = False) -> None:
    """Records of ``stocs_pin`` flow at INFO (to the per-run log files); the console shows
    them with -v only."""
    root = logging.getLogger("stocs_pin")
    root.setLevel(logging.INFO)
    console = next((h for h in root.handlers if getattr(h, "_stocs_bench", False)), None)
    if console is None:
        console = logging.StreamHandler(sys.stdout)
        console.setFormatter(logging.Formatter("%(message)s"))
        console._stocs_bench = True
        root.addHandler(console)
    console.setLevel(logging.ERROR if quiet else (logging.INFO if verbose else logging.WARNING))


def _code_line() -> str:
    """``commit <hex>`` of the checkout (``+dirty`` with local changes), or "unknown commit"."""
    commit = git_commit(REPO_ROOT)
    return f"commit {commit[:12]}{'+dirty' if commit.endswith('+dirty') else ''}" if commit else "unknown commit"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stocs-pin bench",
        description="Reproduce the paper's Table I and Table II on a folder holding a tasks.json.",
    )
    parser.add_argument("--models", type=Path, default=None,
                        help=f"folder with tasks.json and its meshes (default {DEFAULT_MODELS_DIR})")
    parser.add_argument("--out", type=Path, default=Path("out/paper"),
                        help="output folder (default out/paper)")
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: all)")
    parser.add_argument("--oracles", default=None,
                        help="comma-separated oracles, or 'all' (the five of Table I); default "
                             "TAMVO+SD+TS for --table II, all five for --table I / both")
    parser.add_argument("--table", choices=["I", "II", "both"], default=None,
                        help="which table (default II)")
    parser.add_argument("--loops", default=None,
                        help="comma-separated outer loops: stocs_pin (ours), paper (Alg. 1 as "
                             "published); default both for --table I / both, stocs_pin for II")
    parser.add_argument("--paper-loop", action="store_true",
                        help="run only the paper's Alg. 1 as published (no support points for "
                             "infeasible inner solves, no hand-back on sinking, the paper's "
                             "uniqueness rule for deep points, no resuming of a relaxed solve "
                             "the QP budget stopped, no tight restart, the cloud as given: no "
                             "touch points): --loops paper")
    parser.add_argument("--points", choices=POINT_COUNT_RULES, default="paper",
                        help="cloud size: 'paper' (default) the paper's point count of each task, "
                             "so that both implementations solve problems of the same size; "
                             "'resolution' round(area / resolution^2) at the file's resolution")
    parser.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    parser.add_argument("--quick", action="store_true",
                        help=f"a few cheap tasks ({', '.join(QUICK_TASKS)}), one oracle")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="wall-clock limit per solve: the solver stops at it (status "
                             "time_limit, a failure; each solve then runs in its own process, "
                             "killed if it overruns); default: none")
    parser.add_argument("--resume", action="store_true",
                        help=f"reuse the runs already recorded in OUT/{RUNS_JOURNAL} (same task, "
                             "oracle and loop; compatible time limit; the same package source, "
                             "point-count rule and models folder) instead of solving them again")
    parser.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE,
                        help=f"reference implementation times (default {DEFAULT_REFERENCE})")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="disk cache of baked grid SDFs (default $STOCS_PIN_CACHE or "
                             "~/.cache/stocs_pin)")
    parser.add_argument("-q", "--quiet", action="store_true", help="print only the final tables")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="per-outer-iteration logs (-vv: also per SQP iteration)")
    return parser


def _parse_oracles(text: str | None, table: str) -> list[OracleKind]:
    if text is None:
        return [TABLE_II_ORACLE] if table == "II" else list(TABLE_I_ORACLES)
    if text.strip().lower() == "all":
        return list(TABLE_I_ORACLES)
    kinds = []
    for part in text.split(","):
        if part.strip():
            kind = OracleKind.parse(part)
            if kind not in kinds:
                kinds.append(kind)
    if not kinds:
        raise ValueError("--oracles names no oracle")
    return kinds


def _parse_loops(text: str | None, paper_loop: bool, table: str) -> list[str]:
    if paper_loop:
        if text is not None and [t.strip() for t in text.split(",") if t.strip()] != ["paper"]:
            raise ValueError("--paper-loop runs only the paper's loop: do not combine it with --loops")
        return ["paper"]
    if text is None:
        return ["stocs_pin"] if table == "II" else ["paper", "stocs_pin"]
    loops = []
    for part in text.split(","):
        name = part.strip()
        if not name:
            continue
        if name not in LOOPS:
            raise ValueError(f"--loops: unknown loop {name!r} (known: {', '.join(LOOPS)})")
        if name not in loops:
            loops.append(name)
    if not loops:
        raise ValueError("--loops names no loop")
    return [lp for lp in ("paper", "stocs_pin") if lp in loops]


def bench_main(argv=None) -> int:
    """Entry point of ``stocs-pin bench`` / ``tools/bench_paper.py``; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    _setup_logging(args.verbose, args.quiet)

    from ..progress import bar, write

    ticks = None  # the run's progress bar (a no-op off a terminal)

    def say(*lines):
        if not args.quiet:
            for line in lines:
                write(line, ticks)

    try:
        if args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
        if args.time_limit is not None and not args.time_limit > 0:
            raise ValueError(f"--time-limit must be > 0 s, got {args.time_limit}")
        table = args.table or "II"
        oracles_text = args.oracles
        if args.quick and oracles_text is None:
            oracles_text = TABLE_II_ORACLE.value
        kinds = _parse_oracles(oracles_text, table)
        if table in ("II", "both") and TABLE_II_ORACLE not in kinds:
            kinds.append(TABLE_II_ORACLE)
        loops = _parse_loops(args.loops, args.paper_loop, table)
        main_loop = "stocs_pin" if "stocs_pin" in loops else "paper"  # Table II's
        models = args.models if args.models is not None else DEFAULT_MODELS_DIR
        names = None
        if args.tasks:
            names = [n.strip() for n in args.tasks.split(",") if n.strip()]
        elif args.quick:
            from ..paper import read_tasks_json

            _, data = read_tasks_json(models)
            names = [n for n in QUICK_TASKS if n in data] or list(data)[:2]
        t_load = time.perf_counter()
        say(f"loading tasks from {Path(models).resolve()} ...")
        ptasks = load_paper_tasks(models, names, cache_dir=args.cache_dir, point_count=args.points)
    except (PaperTaskError, ValueError, OSError) as exc:
        print(f"stocs-pin bench: error: {exc}", file=sys.stderr)
        return 2
    say(f"loaded {len(ptasks)} tasks in {time.perf_counter() - t_load:.1f} s "
        f"(SDF bakes included; cached on disk)", "")
    for p in ptasks.values():
        say(*p.report())
    say("", "mass properties: the centre of mass and inertia of every object are computed from "
            "its mesh with the file's mass (SOURCES.md: the file's inertia values are "
            "placeholders).", "")

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Table II needs only its oracle with the main loop; Table I every oracle with every loop.
    jobs = []
    for name in ptasks:
        for kind in kinds:
            for loop in loops:
                if table == "II" and loop != main_loop:
                    continue
                jobs.append(Job(name, kind.value, loop, str(out_dir), args.verbose, args.time_limit))
    order = {j.key: i for i, j in enumerate(jobs)}
    runs: list[dict] = []
    journal = out_dir / RUNS_JOURNAL
    fingerprint = run_fingerprint(args.points, models)
    if args.resume:
        previous, other = reusable_rows(journal, args.time_limit, fingerprint)
        reused = [previous[j.key] for j in jobs if j.key in previous]
        jobs = [j for j in jobs if j.key not in previous]
        runs.extend(reused)
        say(f"--resume: {len(reused)} runs reused from {journal}, {len(jobs)} to run"
            + (f" ({other} recorded by other code, point counts or models: not reused)" if other else ""), "")
    elif journal.exists():
        journal.unlink()
    n_total = len(runs) + len(jobs)

    def report(row):
        row["time_limit_s"] = args.time_limit
        row["fingerprint"] = fingerprint
        runs.append(row)
        with journal.open("a") as f:  # one JSON line per finished run (for --resume)
            f.write(json.dumps({k: v for k, v in row.items() if k != "traceback"}) + "\n")
        ticks.update(1)
        ok = "ok  " if row["success"] else "FAIL"
        say(f"[{len(runs):3d}/{n_total}] {row['task']:15s} {row['oracle']:12s} "
            f"{'Alg. 1' if row['loop'] == 'paper' else 'ours':6s} {ok} "
            f"outer {row.get('outer_iterations', 0):2d}  idx/step "
            f"{_fmt(row.get('avg_index_points'), '6.2f'):>6s}  QPs {row.get('qps', 0):4d}  "
            f"{row['time_s']:8.2f} s  {row['status']}: {row['message']}")
        if not row["success"] and row.get("iterations") and not args.quiet:
            say("        per outer iteration (from the run's channel):")
            for it in row["iterations"]:
                say(f"        outer {it['iteration']:2d}: idx/step {it['index_points']:6.2f}  "
                    f"QPs {it['sqp_iterations']:3d} ({it['sqp_status']})  penetration "
                    f"{it['penetration']:.2e} m  compl. {it['complementarity']:.2e}  balance "
                    f"{it['balance']:.2e}  {it['time']:.2f} s")
        if row.get("traceback") and not args.quiet:
            say(row["traceback"])

    t_run = time.perf_counter()
    runner._TASKS.clear()
    runner._TASKS.update(ptasks)
    ticks = bar(len(jobs), "bench", "run", delay=0.0)

    def started(job):
        ticks.set_description_str(f"bench: running {job.task} {job.oracle} ({job.loop} loop)")

    try:
        run_jobs(jobs, args.jobs, report, started)
    finally:
        ticks.close()
        runner._TASKS.clear()
    wall = time.perf_counter() - t_run
    runs = [r for r in runs if (r["task"], r["oracle"], r.get("loop", "stocs_pin")) in order]
    runs.sort(key=lambda r: order[(r["task"], r["oracle"], r.get("loop", "stocs_pin"))])

    # ---------------------------------------------------------------- outputs
    reference = parse_reference_times(args.reference)
    sections = [
        "# STOCS on the paper's tasks",
        "",
        f"Run {_dt.datetime.now().isoformat(timespec='seconds')} on {platform.node()} "
        f"({os.cpu_count()} cores, Python {platform.python_version()}), {args.jobs} worker "
        f"process(es), {len(jobs)} solves in {wall:.1f} s wall"
        f"{f' ({len(runs) - len(jobs)} more reused with --resume)' if len(runs) > len(jobs) else ''}"
        f". Models: {Path(models).resolve()}. Code: {_code_line()}.",
        "",
        "Outer loops: " + "; ".join(
            ("the paper's Alg. 1 as published (`--paper-loop`: no support points, no hand-back on "
             "sinking, uniqueness also for deep points, a relaxed solve ends the loop, the cloud as "
             "given, one attempt)") if lp == "paper" else
            ("stocs_pin's (support points for locally infeasible inner solves, hand-back to the "
             "oracle when a step sinks the cloud > 1 cm, points deeper than 1 mm added despite "
             "uniqueness, a relaxed solve stopped by the QP budget resumed, a relaxed plan that "
             "slid where it must not restarted once at the tighter relaxation, the mesh vertices "
             "the object rests on at the start and goal added where the cloud misses them, a solve on a "
             "mesh that ends without a plan run again with the exact distance gradient)") for lp in loops) + ".",
        "",
    ]
    printed = []
    if table in ("II", "both"):
        rows2 = table2_rows(ptasks, runs, reference, main_loop)
        write_csv(out_dir / "table2.csv", rows2, TABLE2_COLUMNS)
        md2 = markdown_table2(rows2)
        head = f"## Table II (TAMVO+SD+TS, {LOOP_LABELS[main_loop]})"
        sections += [head, "", md2, ""]
        printed += [head, "", md2, ""]
    if table in ("I", "both"):
        t1_kinds = [k for k in TABLE_I_ORACLES if k in kinds] + [k for k in kinds if k not in TABLE_I_ORACLES]
        write_csv(out_dir / "table1.csv", runs, RUN_COLUMNS)
        md1 = markdown_table1(runs, t1_kinds, list(ptasks), loops)
        figs = []
        for lp in loops:
            suffix = "" if lp == main_loop else "_paper-loop"
            solved = plot_fig4(runs, t1_kinds, list(ptasks), out_dir, lp, suffix)
            figs.append(f"Fig. 4, {LOOP_LABELS[lp]} (`fig4_index_points{suffix}.png`, "
                        f"`fig4_time{suffix}.png`): the {len(solved)} tasks every oracle solved: "
                        f"{', '.join(solved) or 'none'}.")
        head = "## Table I (success rate per oracle and outer loop, over the same tasks)"
        sections += [head, "", md1, "", *figs, ""]
        printed += [head, "", md1, "", *figs, ""]
    failures = [r for r in runs if not r["success"]]
    point_note = (
        "- Point counts: every task is sampled to the paper's point count (`--points paper`, the "
        "default), so both implementations solve problems of the same size; `--points resolution` "
        "samples round(area / resolution^2) at the file's resolution instead. Stand-ins are always "
        "sampled to the paper's count."
        if args.points == "paper" else
        "- Point counts (`--points resolution`): ours are sampled with `sample_surface` (n = "
        "round(area / resolution^2)) at the file's resolution, which differs from the paper's "
        "counts; both are reported. Stand-ins are sampled to the paper's count.")
    notes = [
        "## Notes",
        "",
        "- † stand-in object (mesh not available): see the Table II stand-in block and the mapping below.",
        "- Success = `result.success`: the loop converged and the independent check "
        "(`stocs_pin.verify`: whole-cloud and Coal mesh-level penetration <= the solver's "
        "`penetration_tolerance`, balance, friction cones, complementarity, maximal dissipation, "
        "twists, bounds, start/goal, with tolerances derived from the run's options) passed.",
        "- Index points: the paper's Table II quantity (\"average active index points for each "
        "iteration\"), read as the index points per time step after each outer iteration's "
        "oracle, averaged over the outer iterations; `final_index_points` in the CSVs is the "
        "per-step count of the final index set.",
        "- Widest loaded gap: the widest object-environment gap (exact environment distance where "
        "the task has mesh parts) across which a contact force above 1 % of the weight acts.",
        "- Mass properties: centre of mass and inertia computed from each mesh with the file's "
        "mass; the file's inertia values are placeholders (SOURCES.md).",
        point_note,
        "- The plane (environments/plane/cube.off with its transform) is the exact half-space "
        "z <= 0 (`HalfSpace`); other environments are grid SDFs baked from the transformed "
        "mesh at the file's resolution.",
        "- Relaxations: the paper's start/goal relaxation bounds both the position error (m) "
        "and the rotation-log error (rad), infinity norm.",
        "- Times: `StocsResult.time` of the whole STOCS loop, excluding the one-off SDF bake "
        "(as the reference times do). Solver settings are the defaults of "
        "`stocs_options_for(task, oracle, max_outer_iterations=outer_iterations_max)` for every "
        "task (no per-task tuning).",
        ("- Wall-clock limit per solve: " + (
            f"{args.time_limit:g} s (`StocsOptions.time_limit`: the solve stops there, status "
            f"time_limit, a failure; a process still running at {runner.backstop(args.time_limit):g} s "
            "is killed and reports the outer iterations of its channel)" if args.time_limit
            else "none") + "."),
        f"- Reference times: {args.reference}" + ("" if reference else " (not found: no reference column)"),
        "",
    ]
    if failures:
        notes += ["### Failures", ""]
        notes += [f"- {r['task']} / {r['oracle']} / {r.get('loop', 'stocs_pin')} loop: {r['status']}: "
                  f"{r['message']}" for r in failures]
        notes += [""]
    notes += ["### Mapping", "", "```"]
    for p in ptasks.values():
        notes += p.report()
    notes += ["```", ""]
    write_text(out_dir / "tables.md", "\n".join(sections + notes))

    print("\n".join(printed))
    if not args.quiet:
        print(f"wrote {out_dir}/tables.md"
              + (", table2.csv" if table in ("II", "both") else "")
              + (", table1.csv, fig4_*.png" if table in ("I", "both") else "")
              + f" and {len(runs)} results in {out_dir}/results")
    judged = [r for r in runs if r["oracle"] == TABLE_II_ORACLE.value
              and r.get("loop", "stocs_pin") == main_loop] or runs
    return 0 if all(r["success"] for r in judged) else 1
