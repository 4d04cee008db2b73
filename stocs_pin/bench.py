"""``stocs-pin bench``: reproduce the paper's Table I and Table II on a ``tasks.json`` folder.

Every task of the folder (:func:`stocs_pin.paper.load_paper_tasks`) is solved with
``stocs_options_for(task, oracle, max_outer_iterations=<the file's outer_iterations_max>)``
-- no per-task tuning. ``success`` is ``result.success``, which already requires the
independent check (:mod:`stocs_pin.verify`, with the Coal mesh-level check and the
tolerances of the run's own options) to pass; ``solver_success`` says whether the loop
converged, ``physics_pass`` whether the check passed.

- Table II: every task with TAMVO+SD+TS: point counts (ours and the paper's), outer
  iterations, average index points per step, solve time, success, whole-cloud penetration,
  complementarity and balance residuals, the paper's time, the reference implementation's
  time (``reference_times.md``) and the ratios reference/ours and paper/ours.
- Table I: success rate of each of the five oracles over all tasks next to the paper's, and
  the paper's Fig. 4 (average index points per step and solve time per oracle, on the tasks
  every oracle solves) as two PNGs.

Output in ``--out`` (written atomically): ``table2.csv``, ``table1.csv`` (one row per task
and oracle, ``success`` true/false), ``tables.md``, ``fig4_index_points.png``,
``fig4_time.png``, ``results/<task>_<oracle>.{npz,json}`` (``StocsResult.save``) and
``logs/<task>_<oracle>.log`` (one line per outer iteration; per SQP iteration with -vv)
and ``runs.jsonl`` (one line per finished run; ``--resume`` reuses them).
The Markdown tables are printed at the end.

``--time-limit SECONDS`` (default none) runs every solve in its own forked process and
stops it at the limit (recorded as a failure with status ``time_limit``; its outer
iterations so far are read back from its log). It is a harness budget, the same for every
task, not a solver setting.

Solve times are ``StocsResult.time`` (the whole STOCS loop) and exclude the one-off
environment SDF bake, as the reference times do.

Exit code: 0 if every TAMVO+SD+TS run (the Table II oracle) succeeded -- or, when no such run
was requested, every run --, 1 otherwise, 2 on bad input (options, tasks.json, meshes).

Usage::

    python tools/bench_paper.py [--models DIR] [--out DIR] [--tasks a,b] [--oracles LIST|all]
                                [--table I|II|both] [--jobs N] [--time-limit S] [--quick]
                                [-q | -v]
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import io
import json
import logging
import math
import multiprocessing
import os
import platform
import re
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from .fileio import atomic_write
from .oracle import OracleKind
from .paper import (
    DEFAULT_MODELS_DIR,
    PAPER_TABLE_I,
    REPO_ROOT,
    TABLE_I_ORACLES,
    PaperTask,
    PaperTaskError,
    load_paper_tasks,
)

__all__ = ["QUICK_TASKS", "bench_main", "build_parser", "parse_reference_times", "run_one"]

log = logging.getLogger("stocs_pin.bench")

#: ``--quick``: a few cheap tasks, one oracle.
QUICK_TASKS = ("plane_cube", "plane_sphere")
#: The Table II oracle (the paper's default and ours).
TABLE_II_ORACLE = OracleKind.TAMVO_SD_TS
DEFAULT_REFERENCE = REPO_ROOT.parent / "shared" / "bench" / "reference_times.md"

RUN_COLUMNS = [
    "task", "oracle", "loop", "environment", "object", "paper_task", "stand_in", "points", "paper_points",
    "success", "solver_success", "physics_pass", "status", "outer_iterations", "avg_index_points",
    "qps", "time_s", "penetration_m", "complementarity", "balance_force_N", "balance_torque_Nm",
    "friction_cone_N", "dissipation_W", "widest_loaded_gap_m", "loaded_gap_force_N",
    "mesh_penetration_m", "start_error", "goal_error", "message", "result",
]  # fmt: skip
TABLE2_COLUMNS = [
    "task", "environment", "object", "paper_task", "stand_in", "points", "paper_points",
    "outer_iterations", "paper_outer_iterations", "avg_index_points", "paper_avg_index_points",
    "time_s", "paper_time_s", "reference_time_s", "reference_over_ours", "paper_over_ours",
    "success", "solver_success", "physics_pass", "status", "penetration_m", "complementarity",
    "balance_force_N", "balance_torque_Nm", "friction_cone_N", "dissipation_W", "widest_loaded_gap_m", "loaded_gap_force_N",
    "mesh_penetration_m", "start_error", "goal_error",
    "qps", "message",
]  # fmt: skip


# =========================================================================== running
_TASKS: dict[str, PaperTask] = {}  # read by the worker processes (fork)
#: Which outer loop the runs use: "stocs_pin" (ours: support points and the hand-back on
#: sinking) or "paper" (Alg. 1 as published). Set by ``--paper-loop``; read by the workers.
_LOOP = {"name": "stocs_pin"}
PAPER_LOOP = {"support_points": 0, "exchange_penetration": float("inf")}


def _task_row(ptask: PaperTask, oracle: str) -> dict:
    """The columns of a run's row that describe the task, the oracle and the loop."""
    return {
        "task": ptask.name, "oracle": oracle, "loop": _LOOP["name"],
        "environment": ptask.display_environment, "object": ptask.display_object,
        "paper_task": ptask.paper.task if ptask.paper else ptask.kind, "stand_in": ptask.stand_in,
        "points": ptask.n_points, "paper_points": ptask.paper_points,
    }  # fmt: skip


def run_one(ptask: PaperTask, kind: OracleKind, out_dir: Path | None, verbose: int = 0) -> dict:
    """Solve one task with one oracle, check it, save it; the row (see ``RUN_COLUMNS``).

    Never raises for a solver failure: an exception becomes a failed row with its message.
    """
    from .sqp import SQPOptions
    from .stocs import solve
    from .verify import CHECK_FAILED

    row = _task_row(ptask, kind.value)
    # Logging only (never a solver setting): one line per outer iteration into the run's
    # log file (and the console with -v); -vv adds one line per SQP iteration.
    extra = {"verbose": True}
    if _LOOP["name"] == "paper":
        extra.update(PAPER_LOOP)
    if verbose >= 2:
        extra["sqp"] = SQPOptions(verbose=True)
    options = ptask.stocs_options(kind, **extra)
    problem = ptask.problem
    handler = None
    if out_dir is not None:
        path = _log_path(out_dir, ptask.name, kind)
        path.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(path, mode="w")
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler.setLevel(logging.INFO)
        logging.getLogger("stocs_pin").addHandler(handler)
    t0 = time.perf_counter()
    try:
        result = solve(problem, ptask.points, options, object_mesh=ptask.task.mesh,
                       environment_parts=ptask.task.environment_parts)
    except Exception as exc:  # noqa: BLE001 - a crash is a recorded failure
        row.update(success=False, solver_success=False, physics_pass=False, status="error",
                   message=f"{type(exc).__name__}: {exc}", time_s=time.perf_counter() - t0,
                   outer_iterations=0, qps=0, iterations=[], result="")
        log.error("%s / %s: %s", ptask.name, kind.value, traceback.format_exc())
        if verbose:
            row["traceback"] = traceback.format_exc()
        return row
    finally:
        if handler is not None:
            logging.getLogger("stocs_pin").removeHandler(handler)
            handler.close()
    phys = result.verification  # PhysicsCheck.summary() of the check solve() ran
    passes = not phys["failures"]
    saved = ""
    if out_dir is not None:
        npz, _ = result.save(Path(out_dir) / "results" / f"{ptask.name}_{kind.value}")
        saved = str(npz.with_suffix(""))
    row.update(
        success=bool(result.success), solver_success=bool(result.success or result.status == CHECK_FAILED),
        physics_pass=bool(passes), status=result.status, message=result.message,
        outer_iterations=result.outer_iterations,
        avg_index_points=float(np.mean([len(i) for i in result.contact_indices])),
        qps=int(sum(it.sqp_iterations for it in result.iterations)), time_s=float(result.time),
        penetration_m=phys["penetration"], complementarity=phys["complementarity"],
        balance_force_N=phys["balance_force"], balance_torque_Nm=phys["balance_torque"],
        friction_cone_N=phys["friction_cone"], dissipation_W=phys["dissipation"],
        # On the exact environment (Coal on mesh parts) when solve() had the parts.
        widest_loaded_gap_m=phys.get("widest_loaded_gap_exact", phys["widest_loaded_gap"]),
        loaded_gap_force_N=phys.get("widest_loaded_gap_exact_force", phys["widest_loaded_gap_force"]),
        mesh_penetration_m=phys.get("mesh_penetration"),
        start_error=phys["start_error"], goal_error=phys["goal_error"],
        result=saved,
        iterations=[{k: v for k, v in vars(it).items() if k != "qps"} for it in result.iterations],  # no QP logs
    )
    return row


def _log_path(out_dir, task: str, kind: OracleKind) -> Path:
    return Path(out_dir) / "logs" / f"{task}_{kind.value}.log"


def _worker(job):
    name, kind_value, out_dir, verbose = job
    return run_one(_TASKS[name], OracleKind(kind_value), out_dir, verbose)


def _child(job, conn) -> None:
    """Body of a time-limited job's process: run it and send the row back."""
    try:
        row = _worker(job)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent as a failure
        row = _failed_row(job, "error", f"{type(exc).__name__}: {exc}", 0.0)
    try:
        conn.send(row)
    finally:
        conn.close()


def _failed_row(job, status: str, message: str, seconds: float) -> dict:
    """The row of a run that returned nothing (stopped or crashed); its progress so far
    (outer iterations, index points) is read back from its log."""
    name, kind_value, out_dir, _ = job
    p = _TASKS[name]
    iterations = _iterations_from_log(_log_path(out_dir, name, OracleKind(kind_value)))
    return {
        **_task_row(p, kind_value),
        "success": False, "solver_success": False, "physics_pass": False, "status": status,
        "message": message + (f" after {len(iterations)} completed outer iterations"
                              if iterations else ""),
        "time_s": seconds, "outer_iterations": len(iterations),
        "avg_index_points": iterations[-1]["index_points"] if iterations else None,
        "qps": sum(it["sqp_iterations"] for it in iterations),
        "penetration_m": iterations[-1]["penetration"] if iterations else None,
        "complementarity": iterations[-1]["complementarity"] if iterations else None,
        "iterations": iterations, "result": "",
    }  # fmt: skip


_LOG_LINE = re.compile(r"^\s*(\d+)\s+([\d.]+)\s+(\d+)\s+(\S+)\s+(\S+)\s+(\S+)\s+([\d.]+)s\s*$")


def _iterations_from_log(path: Path) -> list[dict]:
    """Outer-iteration lines of a run's log (what a killed run had done)."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(errors="replace").splitlines():
        m = _LOG_LINE.match(line)
        if m:
            k, idx, qps, pen, comp, bal, sec = m.groups()
            out.append(dict(iteration=int(k), index_points=float(idx), sqp_iterations=int(qps),
                            sqp_status="?", penetration=float(pen), complementarity=float(comp),
                            balance=float(bal), time=float(sec)))
    return out


def _run_jobs(jobs, n_workers: int, time_limit: float | None, report, started=None) -> None:
    """Run ``jobs`` and ``report`` each row as it arrives; ``started(job)`` (optional) is
    called when a job starts where that is known (not in a pool).

    Without a time limit: in this process (one worker) or a fork pool. With one, every job
    runs in its own forked process, killed (that process only) when it exceeds the limit.
    """
    started = started or (lambda job: None)
    if time_limit is None and n_workers == 1:
        for job in jobs:
            started(job)
            report(_worker(job))
        return
    ctx = multiprocessing.get_context("fork")
    if time_limit is None:
        with ctx.Pool(min(n_workers, len(jobs))) as pool:
            for row in pool.imap_unordered(_worker, jobs):
                report(row)
        return
    from multiprocessing.connection import wait

    pending, running = list(jobs), {}
    while pending or running:
        while pending and len(running) < n_workers:
            job = pending.pop(0)
            receiver, sender = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_child, args=(job, sender), daemon=True)
            proc.start()
            started(job)
            sender.close()
            running[receiver] = (proc, job, time.monotonic())
        for receiver in wait(list(running), timeout=0.5):
            proc, job, t0 = running.pop(receiver)
            try:
                row = receiver.recv()
            except (EOFError, OSError):
                proc.join(5)
                row = _failed_row(job, "error", f"worker process died (exit code "
                                  f"{proc.exitcode})", time.monotonic() - t0)
            receiver.close()
            proc.join(5)
            report(row)
        now = time.monotonic()
        for receiver, (proc, job, t0) in list(running.items()):
            if now - t0 > time_limit:
                proc.terminate()
                proc.join(5)
                if proc.is_alive():
                    proc.kill()
                    proc.join(5)
                running.pop(receiver)
                receiver.close()
                report(_failed_row(job, "time_limit", f"wall-clock limit of {time_limit:g} s "
                                   f"reached: the solve was stopped (no result saved)",
                                   now - t0))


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


# =========================================================================== reference times
def parse_reference_times(path: str | os.PathLike) -> dict[str, dict]:
    """Rows of the Markdown table in ``reference_times.md``, by task.

    Each row: ``success`` (bool), ``outer_iterations``, ``avg_index_points``, ``time_s``,
    ``paper_time_s`` (floats; None where missing). Columns are found by their header names
    (``task``, ``success``, ``outer``, ``index``, ``solve time``, ``paper time``). A missing
    file gives ``{}``.
    """
    path = Path(path)
    if not path.is_file():
        return {}
    rows, header = {}, None
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line.startswith("|"):
            header = None if not line else header
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if header is None:
            header = [c.lower() for c in cells]
            continue
        if all(re.fullmatch(r":?-+:?", c) for c in cells):
            continue
        rec = dict(zip(header, cells))

        def col(*words):
            for key, value in rec.items():
                if all(w in key for w in words):
                    return value
            return None

        task = col("task")
        if not task:
            continue
        rows[task] = {
            "success": (col("success") or "").lower() in ("yes", "true", "1"),
            "outer_iterations": _float(col("outer")),
            "avg_index_points": _float(col("index")),
            "time_s": _float(col("solve", "time")),
            "paper_time_s": _float(col("paper", "time")),
        }
    return rows


def _float(text) -> float | None:
    try:
        return float(str(text).replace(",", ""))
    except (TypeError, ValueError):
        return None


# =========================================================================== tables
def _table2_rows(ptasks: dict[str, PaperTask], runs: list[dict], reference: dict) -> list[dict]:
    out = []
    for row in runs:
        if row["oracle"] != TABLE_II_ORACLE.value:
            continue
        p = ptasks[row["task"]]
        ref = reference.get(p.name, {})
        t = row.get("time_s") or float("nan")
        ref_t = ref.get("time_s")
        paper_t = p.paper.time_s if p.paper else None
        out.append({
            **{k: row.get(k) for k in TABLE2_COLUMNS if k in row},
            "paper_outer_iterations": p.paper.outer_iters if p.paper else None,
            "paper_avg_index_points": p.paper.avg_index_points if p.paper else None,
            "paper_time_s": paper_t,
            "reference_time_s": ref_t,
            "reference_over_ours": ref_t / t if ref_t and t > 0 else None,
            "paper_over_ours": paper_t / t if paper_t and t > 0 else None,
        })
    return out


def _fmt(value, spec=".3g", none="–") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return none
    if isinstance(value, bool):
        return "yes" if value else "**no**"
    if isinstance(value, (int, np.integer)):
        return str(value)
    return format(value, spec)


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _loaded_gap(row: dict) -> str:
    """The widest gap a force above 1 % of the weight acts across, with that force."""
    gap = row.get("widest_loaded_gap_m")
    if gap is None or gap == "":
        return _fmt(None)
    gap = float(gap)
    if not np.isfinite(gap):
        return "none loaded"
    return f"{gap:.1e} ({float(row.get('loaded_gap_force_N') or 0.0):.2g} N)"


def markdown_table2(rows: list[dict]) -> str:
    header = ["Environment", "Object", "Task", "# Point (ours / paper)", "Outer iters (ours / paper)",
              "Index points (ours / paper)", "Time ours (s)", "Time paper (s)", "Time reference (s)",
              "reference / ours", "paper / ours", "Success", "Penetration (m)", "Mesh penetr. (m)",
              "Widest loaded gap (m)", "Compl.", "Balance F (N)", "Balance τ (N m)"]  # fmt: skip
    body = []
    for r in rows:
        obj = r["object"] + (" †" if r["stand_in"] else "")
        body.append([
            r["environment"], obj, str(r["paper_task"]).capitalize(),
            f"{r['points']} / {_fmt(r['paper_points'])}",
            f"{r.get('outer_iterations', 0)} / {_fmt(r['paper_outer_iterations'])}",
            f"{_fmt(r.get('avg_index_points'), '.2f')} / {_fmt(r['paper_avg_index_points'], '.2f')}",
            _fmt(r.get("time_s"), ".2f"), _fmt(r["paper_time_s"], ".2f"),
            _fmt(r["reference_time_s"], ".2f"),
            _fmt(r["reference_over_ours"], ".1f") + ("x" if r["reference_over_ours"] else ""),
            _fmt(r["paper_over_ours"], ".1f") + ("x" if r["paper_over_ours"] else ""),
            _fmt(bool(r["success"])), _fmt(r.get("penetration_m"), ".1e"),
            _fmt(r.get("mesh_penetration_m"), ".1e"), _loaded_gap(r),
            _fmt(r.get("complementarity"), ".1e"), _fmt(r.get("balance_force_N"), ".1e"),
            _fmt(r.get("balance_torque_Nm"), ".1e"),
        ])  # fmt: skip
    return _markdown(header, body)


def _table1_summary(runs: list[dict], kinds: list[OracleKind]) -> tuple[dict, dict]:
    rates, counts = {}, {}
    for kind in kinds:
        rows = [r for r in runs if r["oracle"] == kind.value]
        ok = sum(bool(r["success"]) for r in rows)
        counts[kind] = (ok, len(rows))
        rates[kind] = ok / len(rows) if rows else None
    return rates, counts


def markdown_table1(runs: list[dict], kinds: list[OracleKind], task_order: list[str]) -> str:
    rates, counts = _table1_summary(runs, kinds)
    header = ["Oracle"] + [k.value for k in kinds]
    body = [
        ["Success rate (ours)"] + [f"{_fmt(rates[k], '.2f')} ({counts[k][0]}/{counts[k][1]})"
                                   for k in kinds],
        ["Success rate (paper)"] + [_fmt(PAPER_TABLE_I.get(k), ".2f") for k in kinds],
    ]
    table = _markdown(header, body)
    by = {(r["task"], r["oracle"]): r for r in runs}
    detail = []
    for name in task_order:
        cells = []
        for k in kinds:
            r = by.get((name, k.value))
            if r is None:
                cells.append("–")
            elif r["success"]:
                cells.append(f"✓ {r['time_s']:.2f} s, {r.get('avg_index_points', 0):.1f} idx")
            else:
                cells.append(f"✗ {r['status']}")
        detail.append([name + (" †" if by.get((name, kinds[0].value), {}).get("stand_in") else "")]
                      + cells)
    return table + "\n\nPer task (✓ time, average index points per step; ✗ status):\n\n" + \
        _markdown(["Task"] + [k.value for k in kinds], detail)


# =========================================================================== figures
def plot_fig4(runs: list[dict], kinds: list[OracleKind], task_order: list[str],
              out_dir: Path) -> list[str]:
    """The paper's Fig. 4 on the tasks every oracle in ``kinds`` solved; the tasks used."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {(r["task"], r["oracle"]): r for r in runs}
    solved = [t for t in task_order
              if all(by.get((t, k.value), {}).get("success") for k in kinds)]
    for key, ylabel, fname in (
        ("avg_index_points", "average index points per time step", "fig4_index_points.png"),
        ("time_s", "solve time (s)", "fig4_time.png"),
    ):
        fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(solved) + 2), 4.0))
        width = 0.8 / max(1, len(kinds))
        x = np.arange(len(solved))
        for i, kind in enumerate(kinds):
            values = [by[(t, kind.value)][key] for t in solved]
            ax.bar(x + (i - (len(kinds) - 1) / 2) * width, values, width, label=kind.value)
        ax.set_xticks(x)
        ax.set_xticklabels(solved, rotation=30, ha="right")
        ax.set_ylabel(ylabel)
        if key == "time_s" and solved:
            ax.set_yscale("log")
        title = "(a) index points" if key == "avg_index_points" else "(b) solve time"
        ax.set_title(f"Fig. 4 {title}: tasks solved by all oracles"
                     + ("" if solved else " (none)"))
        if solved:
            ax.legend(fontsize=8)
        fig.tight_layout()
        atomic_write(out_dir / fname, lambda f, fig=fig: fig.savefig(f, format="png", dpi=120))
        plt.close(fig)
    return solved


# =========================================================================== files
def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def _csv_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return value


def _write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in rows:
        writer.writerow([_csv_value(r.get(c)) for c in columns])
    _write_text(path, buf.getvalue())


RUNS_JOURNAL = "runs.jsonl"


def _reusable_rows(journal: Path, time_limit: float | None) -> dict:
    """Rows of a previous run's journal that ``--resume`` may reuse, by (task, oracle).

    A finished run is reused if it fits the current time limit; a run stopped by a time
    limit only if that limit equals the current one.
    """
    out = {}
    if not journal.is_file():
        return out
    for line in journal.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("loop", "stocs_pin") != _LOOP["name"]:
            continue
        limit = row.get("time_limit_s")
        if row.get("status") == "time_limit":
            ok = limit == time_limit
        else:
            ok = time_limit is None or float(row.get("time_s") or 0.0) <= time_limit
        if ok:
            out[(row["task"], row["oracle"])] = row
    return out


def _git_commit() -> str:
    """``<commit>`` of the checkout (``+ local changes`` if dirty), read-only git calls."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown commit"
    return f"commit {head}" + (" + local changes" if dirty else "")


# =========================================================================== command line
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
    parser.add_argument("--jobs", type=int, default=1, help="parallel processes (default 1)")
    parser.add_argument("--quick", action="store_true",
                        help=f"a few cheap tasks ({', '.join(QUICK_TASKS)}), one oracle")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="wall-clock limit per solve (each solve then runs in its own "
                             "process, stopped at the limit and recorded as a failure); "
                             "default: none")
    parser.add_argument("--resume", action="store_true",
                        help=f"reuse the runs already recorded in OUT/{RUNS_JOURNAL} (same task "
                             "and oracle; compatible time limit) instead of solving them again")
    parser.add_argument("--reference", type=Path, default=DEFAULT_REFERENCE,
                        help=f"reference implementation times (default {DEFAULT_REFERENCE})")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="disk cache of baked grid SDFs (default $STOCS_PIN_CACHE or "
                             "~/.cache/stocs_pin)")
    parser.add_argument("--paper-loop", action="store_true",
                        help="run the paper's Alg. 1 as published: no support points for "
                             "infeasible inner solves, no hand-back on sinking (default: "
                             "stocs_pin's loop)")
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


def bench_main(argv=None) -> int:
    """Entry point of ``stocs-pin bench`` / ``tools/bench_paper.py``; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    _setup_logging(args.verbose, args.quiet)

    from .progress import bar, write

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
        models = args.models if args.models is not None else DEFAULT_MODELS_DIR
        names = None
        if args.tasks:
            names = [n.strip() for n in args.tasks.split(",") if n.strip()]
        elif args.quick:
            from .paper import read_tasks_json

            _, data = read_tasks_json(models)
            names = [n for n in QUICK_TASKS if n in data] or list(data)[:2]
        t_load = time.perf_counter()
        say(f"loading tasks from {Path(models).resolve()} ...")
        ptasks = load_paper_tasks(models, names, cache_dir=args.cache_dir)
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

    _LOOP["name"] = "paper" if args.paper_loop else "stocs_pin"
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(name, kind.value, str(out_dir), args.verbose) for name in ptasks for kind in kinds]
    runs: list[dict] = []
    journal = out_dir / RUNS_JOURNAL
    if args.resume:
        previous = _reusable_rows(journal, args.time_limit)
        reused = [previous[(j[0], j[1])] for j in jobs if (j[0], j[1]) in previous]
        jobs = [j for j in jobs if (j[0], j[1]) not in previous]
        runs.extend(reused)
        say(f"--resume: {len(reused)} runs reused from {journal}, {len(jobs)} to run", "")
    elif journal.exists():
        journal.unlink()
    n_total = len(runs) + len(jobs)

    def report(row):
        row["time_limit_s"] = args.time_limit
        runs.append(row)
        with journal.open("a") as f:  # one JSON line per finished run (for --resume)
            f.write(json.dumps({k: v for k, v in row.items() if k != "traceback"}) + "\n")
        ticks.update(1)
        ok = "ok  " if row["success"] else "FAIL"
        say(f"[{len(runs):3d}/{n_total}] {row['task']:15s} {row['oracle']:12s} {ok} "
            f"outer {row.get('outer_iterations', 0):2d}  idx/step "
            f"{_fmt(row.get('avg_index_points'), '6.2f'):>6s}  QPs {row.get('qps', 0):4d}  "
            f"{row['time_s']:8.2f} s  {row['status']}: {row['message']}")
        if not row["success"] and row.get("iterations") and not args.quiet:
            say("        per outer iteration (from the run's log):")
            for it in row["iterations"]:
                say(f"        outer {it['iteration']:2d}: idx/step {it['index_points']:6.2f}  "
                    f"QPs {it['sqp_iterations']:3d} ({it['sqp_status']})  penetration "
                    f"{it['penetration']:.2e} m  compl. {it['complementarity']:.2e}  balance "
                    f"{it['balance']:.2e}  {it['time']:.2f} s")
        if row.get("traceback") and not args.quiet:
            say(row["traceback"])

    t_run = time.perf_counter()
    _TASKS.clear()
    _TASKS.update(ptasks)
    ticks = bar(len(jobs), "bench", "run", delay=0.0)

    def started(job):
        ticks.set_description_str(f"bench: running {job[0]} {job[1]}")

    try:
        _run_jobs(jobs, args.jobs, args.time_limit, report, started)
    finally:
        ticks.close()
        _TASKS.clear()
    wall = time.perf_counter() - t_run
    order = {(n, k.value): i for i, (n, k) in enumerate((n, k) for n in ptasks for k in kinds)}
    runs = [r for r in runs if (r["task"], r["oracle"]) in order]
    runs.sort(key=lambda r: order[(r["task"], r["oracle"])])

    # ---------------------------------------------------------------- outputs
    reference = parse_reference_times(args.reference)
    commit = _git_commit()
    sections = [
        "# STOCS on the paper's tasks",
        "",
        f"Run {_dt.datetime.now().isoformat(timespec='seconds')} on {platform.node()} "
        f"({os.cpu_count()} cores, Python {platform.python_version()}), {args.jobs} worker "
        f"process(es), {len(jobs)} solves in {wall:.1f} s wall"
        f"{f' ({len(runs) - len(jobs)} more reused with --resume)' if len(runs) > len(jobs) else ''}"
        f". Models: "
        f"{Path(models).resolve()}. Code: {commit}.",
        "",
        "Outer loop: " + ("the paper's Alg. 1 as published (`--paper-loop`: no support points, "
                          "no hand-back on sinking)." if _LOOP["name"] == "paper" else
                          "stocs_pin's (support points for locally infeasible inner solves, hand-back "
                          "to the oracle when a step sinks the cloud > 1 cm; `--paper-loop` runs the "
                          "paper's)."),
        "",
    ]
    printed = []
    if table in ("II", "both"):
        rows2 = _table2_rows(ptasks, runs, reference)
        _write_csv(out_dir / "table2.csv", rows2, TABLE2_COLUMNS)
        md2 = markdown_table2(rows2)
        head = "## Table II (TAMVO+SD+TS)"
        sections += [head, "", md2, ""]
        printed += [head, "", md2, ""]
    if table in ("I", "both"):
        t1_kinds = [k for k in TABLE_I_ORACLES if k in kinds] + \
            [k for k in kinds if k not in TABLE_I_ORACLES]
        _write_csv(out_dir / "table1.csv", runs, RUN_COLUMNS)
        md1 = markdown_table1(runs, t1_kinds, list(ptasks))
        solved = plot_fig4(runs, t1_kinds, list(ptasks), out_dir)
        head = "## Table I (success rate per oracle)"
        fig = (f"Fig. 4 (`fig4_index_points.png`, `fig4_time.png`) uses the "
               f"{len(solved)} tasks every oracle solved: {', '.join(solved) or 'none'}.")
        sections += [head, "", md1, "", fig, ""]
        printed += [head, "", md1, "", fig, ""]
    failures = [r for r in runs if not r["success"]]
    notes = [
        "## Notes",
        "",
        "- † stand-in object (mesh not available): see the mapping below.",
        "- Success = `result.success`: the loop converged and the independent check "
        "(`stocs_pin.verify`: whole-cloud and Coal mesh-level penetration <= the solver's "
        "`penetration_tolerance`, balance, friction cones, complementarity, maximal dissipation, "
        "twists, bounds, start/goal, with tolerances derived from the run's options) passed.",
        "- Mass properties: centre of mass and inertia computed from each mesh with the file's "
        "mass; the file's inertia values are placeholders (SOURCES.md).",
        "- Point counts: ours are sampled with `sample_surface` (n = round(area / resolution^2)) "
        "at the file's resolution, which differs from the paper's sampling; both are reported. "
        "Stand-ins are sampled to the paper's count.",
        "- The plane (environments/plane/cube.off with its transform) is the exact half-space "
        "z <= 0 (`HalfSpace`); other environments are grid SDFs baked from the transformed "
        "mesh at the file's resolution.",
        "- Relaxations: the paper's start/goal relaxation bounds both the position error (m) "
        "and the rotation-log error (rad), infinity norm.",
        "- Times: `StocsResult.time` of the whole STOCS loop, excluding the one-off SDF bake "
        "(as the reference times do). Solver settings are the defaults of "
        "`stocs_options_for(task, oracle, max_outer_iterations=outer_iterations_max)` for every "
        "task (no per-task tuning).",
        "- Runs stopped by the time limit report the outer iterations, index points, "
        "penetration and complementarity of their last completed outer iteration (from their "
        "log, the solver's own figures); no result file is saved for them.",
        ("- Wall-clock limit per solve: " + (f"{args.time_limit:g} s (a solve still running "
         "then is stopped and counted as a failure, status time_limit)" if args.time_limit
         else "none") + "."),
        f"- Reference times: {args.reference}"
        + ("" if reference else " (not found: no reference column)"),
        "",
    ]
    if failures:
        notes += ["### Failures", ""]
        notes += [f"- {r['task']} / {r['oracle']}: {r['status']}: {r['message']}" for r in failures]
        notes += [""]
    notes += ["### Mapping", "", "```"]
    for p in ptasks.values():
        notes += p.report()
    notes += ["```", ""]
    _write_text(out_dir / "tables.md", "\n".join(sections + notes))

    print("\n".join(printed))
    if not args.quiet:
        print(f"wrote {out_dir}/tables.md"
              + (", table2.csv" if table in ("II", "both") else "")
              + (", table1.csv, fig4_index_points.png, fig4_time.png" if table in ("I", "both") else "")
              + f" and {len(runs)} results in {out_dir}/results")
    judged = [r for r in runs if r["oracle"] == TABLE_II_ORACLE.value] or runs
    return 0 if all(r["success"] for r in judged) else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(bench_main())
