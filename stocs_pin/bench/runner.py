"""Running the benchmark's solves: one job per task, oracle and outer loop.

Each run writes, under the output folder,

- ``logs/<stem>.log``: the human-readable log (one line per outer iteration; per SQP
  iteration with -vv);
- ``channel/<stem>.jsonl``: the run's **structured channel**, JSON lines written (and
  flushed) by the process that solves, one per event: ``start`` (task, oracle, loop,
  points, pid), ``outer_iteration`` (the fields of
  :class:`~stocs_pin.stocs.OuterIterationLog`: iteration, index_points, sqp_iterations,
  sqp_status, penetration, complementarity, balance, time) and ``finished`` (status,
  success, time). A run that is killed leaves its completed outer iterations there;
  :func:`read_channel` skips a last line cut by the kill;
- ``results/<stem>.{npz,json}`` (``StocsResult.save``) for runs that returned.

``<stem>`` is ``<task>_<oracle>``, with ``_paper-loop`` appended for the paper's Alg. 1.
The bench's journal ``runs.jsonl`` (one row per finished run, for ``--resume``) is kept
by :mod:`stocs_pin.bench.main`.

With a time limit every job runs in its own forked process. The limit is the solver's
``StocsOptions.time_limit`` (the solve stops cleanly, its plan checked and saved, status
``time_limit``); the process is killed only if it overruns the limit by
:func:`backstop` (a QP that does not return), its progress then read from its channel.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..oracle import OracleKind
from ..paper import PaperTask

__all__ = ["LOOPS", "PAPER_LOOP", "Job", "RunChannel", "backstop", "read_channel", "run_one"]

log = logging.getLogger("stocs_pin.bench")

#: The outer loops: ``"stocs_pin"`` (ours: support points for locally infeasible inner
#: solves, the hand-back on sinking, the touch points, ...: the overrides below) and
#: ``"paper"`` (Alg. 1 as published).
LOOPS = ("stocs_pin", "paper")
#: The StocsOptions overrides that make our loop the paper's Alg. 1.
PAPER_LOOP = {"support_points": 0, "exchange_penetration": float("inf"), "deep_candidates": False,
              "resume_relaxed": False, "tight_restart": False, "touch_points": False, "exact_gradient_retry": False}
CHANNEL_DIR = "channel"

_TASKS: dict[str, PaperTask] = {}  # read by the worker processes (fork)


def backstop(time_limit: float) -> float:
    """Wall-clock seconds after which a time-limited run's process is killed: the solver
    stops itself at ``time_limit``; this covers a QP that never returns and the final check."""
    return 1.25 * time_limit + 30.0


@dataclass(frozen=True)
class Job:
    """One solve of the benchmark."""

    task: str
    oracle: str
    loop: str = "stocs_pin"
    out_dir: str | None = None
    verbose: int = 0
    time_limit: float | None = None

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.task, self.oracle, self.loop)

    @property
    def stem(self) -> str:
        return run_stem(self.task, self.oracle, self.loop)


def run_stem(task: str, oracle: str, loop: str) -> str:
    """File stem of a run's log, channel and result."""
    return f"{task}_{oracle}" + ("_paper-loop" if loop == "paper" else "")


# =========================================================================== the channel
def _plain(value):
    """JSON-ready scalars (numpy floats and ints to Python's)."""
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer, int)) and not isinstance(value, bool):
        return int(value)
    return value


def iteration_record(entry) -> dict:
    """An :class:`~stocs_pin.stocs.OuterIterationLog` as plain data (without its QP logs)."""
    return {k: _plain(v) for k, v in vars(entry).items() if k != "qps"}


class RunChannel:
    """The structured progress of one run: JSON lines, one per event, flushed as written.

    Written by the process that solves; read by the bench (:func:`read_channel`) when that
    process returned nothing. Non-finite floats are written as ``Infinity`` / ``NaN``
    (Python's ``json`` reads them back).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w", encoding="utf-8")

    def write(self, event: str, **fields) -> None:
        self._file.write(json.dumps({"event": event, **{k: _plain(v) for k, v in fields.items()}}) + "\n")
        self._file.flush()

    def outer_iteration(self, entry, cap: int | None = None) -> None:
        """``solve(progress=...)`` callback: one ``outer_iteration`` event."""
        self.write("outer_iteration", **iteration_record(entry))

    def close(self) -> None:
        self._file.close()


def read_channel(path: str | os.PathLike) -> list[dict]:
    """The events of a run's channel (``[]`` if there is none); a line that does not parse
    (the last one, cut by a kill) is skipped."""
    path = Path(path)
    if not path.is_file():
        return []
    events = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(event, dict) and "event" in event:
            events.append(event)
    return events


def channel_iterations(path: str | os.PathLike) -> list[dict]:
    """The ``outer_iteration`` events of a channel, without their ``event`` key."""
    return [{k: v for k, v in e.items() if k != "event"} for e in read_channel(path)
            if e["event"] == "outer_iteration"]


def _channel_path(out_dir, stem: str) -> Path:
    return Path(out_dir) / CHANNEL_DIR / f"{stem}.jsonl"


def _log_path(out_dir, stem: str) -> Path:
    return Path(out_dir) / "logs" / f"{stem}.log"


# =========================================================================== one run
def task_row(ptask: PaperTask, oracle: str, loop: str) -> dict:
    """The columns of a run's row that describe the task, the oracle and the loop."""
    return {
        "task": ptask.name, "oracle": oracle, "loop": loop,
        "environment": ptask.display_environment, "object": ptask.display_object,
        "paper_task": ptask.paper.task if ptask.paper else ptask.kind, "stand_in": ptask.stand_in,
        "points": ptask.n_points, "paper_points": ptask.paper_points,
    }  # fmt: skip


def mean_index_points(iterations: list[dict]) -> float | None:
    """The paper's "average active index points for each iteration": the index points per
    time step after each outer iteration's oracle, averaged over the outer iterations."""
    values = [it["index_points"] for it in iterations]
    return float(np.mean(values)) if values else None


def run_one(ptask: PaperTask, kind: OracleKind, out_dir: Path | None, verbose: int = 0,
            loop: str = "stocs_pin", time_limit: float | None = None) -> dict:
    """Solve one task with one oracle and outer loop, check it, save it: the run's row.

    Never raises for a solver failure: an exception becomes a failed row with its message.
    ``avg_index_points`` is :func:`mean_index_points`; ``final_index_points`` the index
    points per time step of the final index set.
    """
    from ..sqp import SQPOptions
    from ..stocs import solve
    from ..verify import CHECK_FAILED

    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {', '.join(LOOPS)}, got {loop!r}")
    row = task_row(ptask, kind.value, loop)
    stem = run_stem(ptask.name, kind.value, loop)
    # Logging only (never a solver setting): one line per outer iteration into the run's
    # log file (and the console with -v); -vv adds one line per SQP iteration.
    extra = {"verbose": True, "time_limit": time_limit}
    if loop == "paper":
        extra.update(PAPER_LOOP)
    if verbose >= 2:
        extra["sqp"] = SQPOptions(verbose=True)
    options = ptask.stocs_options(kind, **extra)
    handler = channel = None
    if out_dir is not None:
        path = _log_path(out_dir, stem)
        path.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(path, mode="w")
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler.setLevel(logging.INFO)
        logging.getLogger("stocs_pin").addHandler(handler)
        channel = RunChannel(_channel_path(out_dir, stem))
        channel.write("start", task=ptask.name, oracle=kind.value, loop=loop, points=ptask.n_points,
                      pid=os.getpid(), time_limit=time_limit)
    t0 = time.perf_counter()
    try:
        result = solve(ptask.problem, ptask.points, options, object_mesh=ptask.task.mesh,
                       environment_parts=ptask.task.environment_parts,
                       progress=channel.outer_iteration if channel is not None else None)
    except Exception as exc:  # noqa: BLE001 - a crash is a recorded failure
        iterations = channel_iterations(channel.path) if channel is not None else []
        row.update(success=False, solver_success=False, physics_pass=False, status="error",
                   message=f"{type(exc).__name__}: {exc}", time_s=time.perf_counter() - t0,
                   outer_iterations=len(iterations), avg_index_points=mean_index_points(iterations),
                   qps=sum(it["sqp_iterations"] for it in iterations), iterations=iterations, result="")
        log.error("%s / %s / %s loop: %s", ptask.name, kind.value, loop, traceback.format_exc())
        if verbose:
            row["traceback"] = traceback.format_exc()
        if channel is not None:
            channel.write("finished", status="error", success=False, time=row["time_s"])
            channel.close()
        return row
    finally:
        if handler is not None:
            logging.getLogger("stocs_pin").removeHandler(handler)
            handler.close()
    phys = result.verification  # PhysicsCheck.summary() of the check solve() ran
    saved = ""
    if out_dir is not None:
        npz, _ = result.save(Path(out_dir) / "results" / stem)
        saved = str(npz.with_suffix(""))
    iterations = [iteration_record(it) for it in result.iterations]
    row.update(
        success=bool(result.success), solver_success=bool(result.success or result.status == CHECK_FAILED),
        physics_pass=not phys["failures"], status=result.status, message=result.message,
        outer_iterations=result.outer_iterations,
        avg_index_points=mean_index_points(iterations),
        final_index_points=float(np.mean([len(i) for i in result.contact_indices])),
        qps=int(sum(it.sqp_iterations for it in result.iterations)), time_s=float(result.time),
        penetration_m=phys["penetration"], complementarity=phys["complementarity"],
        balance_force_N=phys["balance_force"], balance_torque_Nm=phys["balance_torque"],
        friction_cone_N=phys["friction_cone"], dissipation_W=phys["dissipation"],
        # On the exact environment (Coal on mesh parts) when solve() had the parts.
        widest_loaded_gap_m=phys.get("widest_loaded_gap_exact", phys["widest_loaded_gap"]),
        loaded_gap_force_N=phys.get("widest_loaded_gap_exact_force", phys["widest_loaded_gap_force"]),
        mesh_penetration_m=phys.get("mesh_penetration"),
        start_error=phys["start_error"], goal_error=phys["goal_error"],
        result=saved, iterations=iterations,
    )
    if channel is not None:
        channel.write("finished", status=result.status, success=bool(result.success), time=row["time_s"])
        channel.close()
    return row


# =========================================================================== many runs
def _worker(job: Job) -> dict:
    return run_one(_TASKS[job.task], OracleKind(job.oracle), job.out_dir, job.verbose, job.loop,
                   job.time_limit)


def _child(job: Job, conn) -> None:
    """Body of a time-limited job's process: run it and send the row back."""
    try:
        row = _worker(job)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent as a failure
        row = failed_row(job, "error", f"{type(exc).__name__}: {exc}", 0.0)
    try:
        conn.send(row)
    finally:
        conn.close()


def failed_row(job: Job, status: str, message: str, seconds: float) -> dict:
    """The row of a run that returned nothing (killed or crashed); its progress so far
    (outer iterations, index points, residuals) is read from its channel."""
    iterations = channel_iterations(_channel_path(job.out_dir, job.stem)) if job.out_dir else []
    last = iterations[-1] if iterations else {}
    return {
        **task_row(_TASKS[job.task], job.oracle, job.loop),
        "success": False, "solver_success": False, "physics_pass": False, "status": status,
        "message": message + (f" after {len(iterations)} completed outer iterations"
                              if iterations else ""),
        "time_s": seconds, "outer_iterations": len(iterations),
        "avg_index_points": mean_index_points(iterations),
        "final_index_points": last.get("index_points"),
        "qps": sum(it["sqp_iterations"] for it in iterations),
        "penetration_m": last.get("penetration"), "complementarity": last.get("complementarity"),
        "iterations": iterations, "result": "",
    }  # fmt: skip


def run_jobs(jobs: list[Job], n_workers: int, report, started=None) -> None:
    """Run ``jobs`` and ``report`` each row as it arrives; ``started(job)`` (optional) is
    called when a job starts where that is known (not in a pool).

    Jobs without a time limit run in this process (one worker) or a fork pool. Those with
    one run each in its own forked process, killed (that process only) at :func:`backstop`.
    """
    started = started or (lambda job: None)
    timed = [j for j in jobs if j.time_limit is not None]
    free = [j for j in jobs if j.time_limit is None]
    ctx = multiprocessing.get_context("fork")
    if free and n_workers == 1:
        for job in free:
            started(job)
            report(_worker(job))
    elif free:
        with ctx.Pool(min(n_workers, len(free))) as pool:
            for row in pool.imap_unordered(_worker, free):
                report(row)
    if not timed:
        return
    from multiprocessing.connection import wait

    pending, running = list(timed), {}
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
                row = failed_row(job, "error", f"worker process died (exit code {proc.exitcode})",
                                 time.monotonic() - t0)
            receiver.close()
            proc.join(5)
            report(row)
        now = time.monotonic()
        for receiver, (proc, job, t0) in list(running.items()):
            if now - t0 > backstop(job.time_limit):
                proc.terminate()
                proc.join(5)
                if proc.is_alive():
                    proc.kill()
                    proc.join(5)
                running.pop(receiver)
                receiver.close()
                report(failed_row(job, "time_limit", f"time limit of {job.time_limit:g} s: the solve "
                                  f"did not stop by {backstop(job.time_limit):g} s and was killed "
                                  f"(no result saved)", now - t0))


# =========================================================================== the journal
RUNS_JOURNAL = "runs.jsonl"


def run_fingerprint(point_count: str, models: str | Path) -> str:
    """What a journal row must share with this run to be reused by ``--resume``: a digest
    of the package's source files (a run of other code, committed or not, is not reused),
    the point-count rule and the models folder. 16 hex digits."""
    import hashlib

    digest = hashlib.sha256()
    package = Path(__file__).resolve().parents[1]
    for path in sorted(package.rglob("*.py")):  # some 40 files, read once per bench run
        digest.update(path.relative_to(package).as_posix().encode())
        digest.update(path.read_bytes())
    digest.update(f"{point_count}|{Path(models).resolve()}".encode())
    return digest.hexdigest()[:16]


def reusable_rows(journal: Path, time_limit: float | None, fingerprint: str) -> tuple[dict, int]:
    """Rows of a previous run's journal that ``--resume`` may reuse, by (task, oracle, loop),
    and how many rows were left out because another code, point-count rule or models folder
    wrote them (:func:`run_fingerprint`; rows of journals without one count as other).

    A finished run is reused if it fits the current time limit; a run stopped by a time
    limit only if that limit equals the current one. Rows of journals written before the
    loop was recorded count as ``stocs_pin``'s.
    """
    out, other = {}, 0
    if not journal.is_file():
        return out, other
    for line in journal.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("fingerprint") != fingerprint:
            other += 1
            continue
        row.setdefault("loop", "stocs_pin")
        limit = row.get("time_limit_s")
        if row.get("status") == "time_limit":
            ok = limit == time_limit
        else:
            ok = time_limit is None or float(row.get("time_s") or 0.0) <= time_limit
        if ok:
            out[(row["task"], row["oracle"], row["loop"])] = row
    return out, other
