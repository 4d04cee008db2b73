"""The benchmark's report: reference times, Table I and Table II (CSV and Markdown), Fig. 4.

Table II has two blocks: the tasks solved on the paper's own meshes, and the three
stand-in tasks (generated meshes), each followed by one line on how its stand-in was
fitted (:meth:`stocs_pin.paper.StandInFit.summary`). Table I gives, per oracle, the
paper's success rate and ours with the paper's Alg. 1 as published (``--paper-loop``) and
with stocs_pin's loop, over the same tasks.

"Index points" is the paper's Table II quantity, "average active index points for each
iteration": the index points per time step after each outer iteration's oracle, averaged
over the outer iterations (:func:`~stocs_pin.bench.runner.mean_index_points`); the CSVs
also give ``final_index_points``, the per-step count of the final index set.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from pathlib import Path

import numpy as np

from ..fileio import atomic_write
from ..oracle import OracleKind
from ..paper import PAPER_TABLE_I, PaperTask

__all__ = [
    "LOOP_LABELS",
    "RUN_COLUMNS",
    "TABLE2_COLUMNS",
    "markdown_table1",
    "markdown_table2",
    "parse_reference_times",
    "plot_fig4",
    "table2_rows",
]

#: The Table II oracle (the paper's default and ours).
TABLE_II_ORACLE = OracleKind.TAMVO_SD_TS
#: How the tables name the two outer loops.
LOOP_LABELS = {"paper": "Alg. 1 as published (`--paper-loop`)", "stocs_pin": "stocs_pin loop"}

RUN_COLUMNS = [
    "task", "oracle", "loop", "environment", "object", "paper_task", "stand_in", "points", "paper_points",
    "success", "solver_success", "physics_pass", "status", "outer_iterations", "avg_index_points",
    "final_index_points", "qps", "time_s", "penetration_m", "complementarity", "balance_force_N",
    "balance_torque_Nm", "friction_cone_N", "dissipation_W", "widest_loaded_gap_m", "loaded_gap_force_N",
    "mesh_penetration_m", "start_error", "goal_error", "message", "result",
]  # fmt: skip
TABLE2_COLUMNS = [
    "task", "loop", "environment", "object", "paper_task", "stand_in", "stand_in_fit", "points",
    "paper_points", "outer_iterations", "paper_outer_iterations", "avg_index_points",
    "paper_avg_index_points", "final_index_points", "time_s", "paper_time_s", "reference_time_s",
    "reference_over_ours", "paper_over_ours", "success", "solver_success", "physics_pass", "status",
    "penetration_m", "complementarity", "balance_force_N", "balance_torque_Nm", "friction_cone_N",
    "dissipation_W", "widest_loaded_gap_m", "loaded_gap_force_N", "mesh_penetration_m", "start_error",
    "goal_error", "qps", "message",
]  # fmt: skip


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


# =========================================================================== Table II
def table2_rows(ptasks: dict[str, PaperTask], runs: list[dict], reference: dict,
                loop: str = "stocs_pin") -> list[dict]:
    """The Table II rows (``TABLE2_COLUMNS``): the TAMVO+SD+TS runs of ``loop``."""
    out = []
    for row in runs:
        if row["oracle"] != TABLE_II_ORACLE.value or row.get("loop", "stocs_pin") != loop:
            continue
        p = ptasks[row["task"]]
        ref = reference.get(p.name, {})
        t = row.get("time_s") or float("nan")
        ref_t = ref.get("time_s")
        paper_t = p.paper.time_s if p.paper else None
        out.append({
            **{k: row.get(k) for k in TABLE2_COLUMNS if k in row},
            "stand_in_fit": p.stand_in_fit.summary() if p.stand_in_fit is not None else "",
            "paper_outer_iterations": p.paper.outer_iters if p.paper else None,
            "paper_avg_index_points": p.paper.avg_index_points if p.paper else None,
            "paper_time_s": paper_t,
            "reference_time_s": ref_t,
            "reference_over_ours": ref_t / t if ref_t and t > 0 else None,
            "paper_over_ours": paper_t / t if paper_t and t > 0 else None,
        })
    return out


def _fmt(value, spec=".3g", none="–") -> str:
    if value is None or value == "" or (isinstance(value, float) and math.isnan(value)):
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


TABLE2_HEADER = [
    "Environment", "Object", "Task", "# Point (ours / paper)", "Outer iters (ours / paper)",
    "Index points per step, mean over outer iters (ours / paper)", "Time ours (s)", "Time paper (s)",
    "Time reference (s)", "reference / ours", "paper / ours", "Success", "Penetration (m)",
    "Mesh penetr. (m)", "Widest loaded gap (m)", "Compl.", "Balance F (N)", "Balance τ (N m)",
]  # fmt: skip


def _table2_line(r: dict) -> list[str]:
    return [
        r["environment"], r["object"] + (" †" if r["stand_in"] else ""), str(r["paper_task"]).capitalize(),
        f"{r['points']} / {_fmt(r['paper_points'])}",
        f"{_fmt(r.get('outer_iterations'))} / {_fmt(r['paper_outer_iterations'])}",
        f"{_fmt(r.get('avg_index_points'), '.2f')} / {_fmt(r['paper_avg_index_points'], '.2f')}",
        _fmt(r.get("time_s"), ".2f"), _fmt(r["paper_time_s"], ".2f"), _fmt(r["reference_time_s"], ".2f"),
        _fmt(r["reference_over_ours"], ".1f") + ("x" if r["reference_over_ours"] else ""),
        _fmt(r["paper_over_ours"], ".1f") + ("x" if r["paper_over_ours"] else ""),
        _fmt(bool(r["success"])), _fmt(r.get("penetration_m"), ".1e"),
        _fmt(r.get("mesh_penetration_m"), ".1e"), _loaded_gap(r),
        _fmt(r.get("complementarity"), ".1e"), _fmt(r.get("balance_force_N"), ".1e"),
        _fmt(r.get("balance_torque_Nm"), ".1e"),
    ]  # fmt: skip


def markdown_table2(rows: list[dict]) -> str:
    """Table II in two blocks: the paper's meshes, then the stand-ins with how each was fitted."""
    real = [r for r in rows if not r["stand_in"]]
    stand_ins = [r for r in rows if r["stand_in"]]
    parts = []
    if real:
        parts += ["Tasks on the paper's own meshes:", "", _markdown(TABLE2_HEADER, [_table2_line(r) for r in real])]
    if stand_ins:
        if parts:
            parts.append("")
        parts += ["Stand-in tasks († the paper's mesh is not available: a generated shape sampled to "
                  "the paper's point count, fitted to rest at the file's start and goal poses; not "
                  "the paper's object, so not comparable one to one):", "",
                  _markdown(TABLE2_HEADER, [_table2_line(r) for r in stand_ins]), ""]
        parts += [f"- {r['task']}: {r.get('stand_in_fit') or 'fit not recorded'}" for r in stand_ins]
    return "\n".join(parts)


# =========================================================================== Table I
def _rate(runs: list[dict], kind: OracleKind, loop: str) -> tuple[int, int]:
    rows = [r for r in runs if r["oracle"] == kind.value and r.get("loop", "stocs_pin") == loop]
    return sum(bool(r["success"]) for r in rows), len(rows)


def markdown_table1(runs: list[dict], kinds: list[OracleKind], task_order: list[str],
                    loops: list[str] | None = None) -> str:
    """Success rate per oracle: the paper's, then ours per outer loop (the paper's Alg. 1 as
    published and stocs_pin's), over the same tasks; then the per-task detail."""
    if loops is None:
        present = {r.get("loop", "stocs_pin") for r in runs}
        loops = [lp for lp in ("paper", "stocs_pin") if lp in present]
    header = ["Oracle", "Paper"] + [LOOP_LABELS[lp] for lp in loops]
    body = []
    for k in kinds:
        cells = [k.value, _fmt(PAPER_TABLE_I.get(k), ".2f")]
        for lp in loops:
            ok, n = _rate(runs, k, lp)
            cells.append(f"{ok / n:.2f} ({ok}/{n})" if n else "–")
        body.append(cells)
    table = _markdown(header, body)
    by = {(r["task"], r["oracle"], r.get("loop", "stocs_pin")): r for r in runs}
    short = {"paper": "Alg. 1", "stocs_pin": "ours"}
    detail = []
    for name in task_order:
        cells = []
        for k in kinds:
            for lp in loops:
                r = by.get((name, k.value, lp))
                if r is None:
                    cells.append("–")
                elif r["success"]:
                    cells.append(f"✓ {r['time_s']:.2f} s, {_fmt(r.get('avg_index_points'), '.1f')} idx")
                else:
                    cells.append(f"✗ {r['status']}")
        stand_in = any(r.get("stand_in") for (t, _, _), r in by.items() if t == name)
        detail.append([name + (" †" if stand_in else "")] + cells)
    columns = ["Task"] + [f"{k.value} ({short[lp]})" for k in kinds for lp in loops]
    return (table + "\n\nPer task (✓ time, index points per step averaged over outer iterations; "
            "✗ status):\n\n" + _markdown(columns, detail))


# =========================================================================== figures
def plot_fig4(runs: list[dict], kinds: list[OracleKind], task_order: list[str], out_dir: Path,
              loop: str = "stocs_pin", suffix: str = "") -> list[str]:
    """The paper's Fig. 4 for ``loop`` on the tasks every oracle in ``kinds`` solved with it
    (``fig4_index_points{suffix}.png``, ``fig4_time{suffix}.png``); the tasks used."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {(r["task"], r["oracle"]): r for r in runs if r.get("loop", "stocs_pin") == loop}
    solved = [t for t in task_order if all(by.get((t, k.value), {}).get("success") for k in kinds)]
    for key, ylabel, fname in (
        ("avg_index_points", "index points per time step (mean over outer iterations)",
         f"fig4_index_points{suffix}.png"),
        ("time_s", "solve time (s)", f"fig4_time{suffix}.png"),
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
        ax.set_title(f"Fig. 4 {title}, {LOOP_LABELS[loop].split(' (')[0]}: tasks solved by all oracles"
                     + ("" if solved else " (none)"), fontsize=9)
        if solved:
            ax.legend(fontsize=8)
        fig.tight_layout()
        atomic_write(out_dir / fname, lambda f, fig=fig: fig.savefig(f, format="png", dpi=120))
        plt.close(fig)
    return solved


# =========================================================================== files
def write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def _csv_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return value


def write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in rows:
        writer.writerow([_csv_value(r.get(c)) for c in columns])
    write_text(path, buf.getvalue())
