"""Checkpoints of a STOCS solve: the loop's state after an outer iteration.

A long solve stopped by a signal or a crash can be continued where it was, and the result
is the one the uninterrupted solve gives (tested bit for bit): :func:`stocs_pin.stocs.solve`
with ``checkpoint=FILE`` writes one file, ``FILE`` (``.npz`` is appended unless it ends so),
before every outer iteration after the first and when the time limit or the
outer-iteration cap stops the loop; ``resume=True`` continues from it
(``stocs-pin solve TASK --checkpoint FILE --resume``). The file is a NumPy archive without
pickle (its summary a JSON text inside), replaced atomically, so a kill leaves the last
complete checkpoint. A finished solve leaves its last checkpoint in place.

A checkpoint belongs to one solve: it records a digest of the problem, the cloud, the
environment (its grids too), the object mesh and the options, and the package version, and
resuming anything else is refused. The time limit, the outer-iteration cap and verbosity
are left out of the digest, so that a solve stopped by them can go on with more.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .fileio import atomic_write, pack_nested, pack_ragged, read_archive, unpack_nested, unpack_ragged
from .provenance import options_as_dict, problem_digest

__all__ = ["CHECKPOINT_FORMAT", "LoopState", "checkpoint_path", "load_checkpoint", "save_checkpoint", "solve_digest"]

CHECKPOINT_FORMAT = "stocs_pin.checkpoint/1"


@dataclass
class LoopState:
    """What the STOCS loop carries from one outer iteration to the next
    (:func:`stocs_pin.stocs.solve`); everything else it rebuilds from these."""

    completed: int
    """Outer iterations done."""
    elapsed: float
    """Wall-clock seconds spent so far (the time limit counts them)."""
    cloud: np.ndarray
    """(n, 3) object-frame points: the given cloud, then touch points and mesh samples."""
    index_sets: list[np.ndarray]
    """Per step, the index points' cloud indices."""
    contact_sets: list[np.ndarray]
    """Per step, the contacts coded ``cloud index * n_parts + part``."""
    positions: np.ndarray
    """(T, 3) object positions of the iterate, world frame."""
    rotations: np.ndarray
    """(T, 3, 3) object rotations of the iterate (world <- object)."""
    values: np.ndarray
    """The iterate's other variables, in the inner problem's variable layout."""
    helper_axis: np.ndarray
    """Tangent-basis helper axis of each contact (kept across frame refreshes)."""
    fixed_zero: np.ndarray | None
    """Variables pinned at 0 by polishing, or None."""
    face_normals: bool
    """Frames about the mesh faces' normals (the final pass)."""
    history: list[list[np.ndarray]]
    """The index sets of every outer iteration so far."""
    logs: list
    """The :class:`~stocs_pin.stocs.OuterIterationLog` of every outer iteration so far."""
    ended_infeasible: bool
    """The last inner solve stopped at an infeasible linearisation."""
    may_resume: bool
    """The last inner solve was relaxed and stopped by its QP budget, so that the next one
    resumes at its relaxation (the loop's ``resumable`` without the cap's last iteration)."""
    resume_eps: float | None
    """The relaxation that solve reached (where a resumable solve goes on)."""
    restart_eps: float | None
    """Where the homotopies start after a tight restart, else None."""
    restarted_at: int
    """The outer iteration of the tight restart (0: none)."""


def solve_digest(problem, cloud, options, object_mesh=None, environment_parts=()) -> str:
    """SHA-256 (hex) of what decides a solve's course: the problem and cloud
    (:func:`~stocs_pin.provenance.problem_digest`), the environment's fields as the solver
    sees them (a baked grid's shape, resolution and origin), the robot force limit, the
    object's size (the solver's length and speed scales), the object mesh and the options,
    except ``time_limit``, ``max_outer_iterations``, the verbosity and
    ``exact_gradient_retry`` (which decides whether another loop runs, not this one's course)."""
    opts = replace(options, time_limit=None, max_outer_iterations=1, verbose=False, exact_gradient_retry=True,
                   sqp=replace(options.sqp, verbose=False))
    h = hashlib.sha256(problem_digest(problem, cloud, environment_parts, object_mesh).encode())
    h.update(json.dumps(options_as_dict(opts), sort_keys=True).encode())
    for part in problem.environment.contact_parts:
        fields = {name: np.asarray(getattr(part, name)).tolist() for name in ("shape", "resolution", "origin")
                  if hasattr(part, name)}
        h.update(f"{type(part).__name__} {json.dumps(fields)}".encode())
    limit = problem.robot_force_limit
    h.update(repr(None if limit is None else np.asarray(limit, dtype=np.float64).tolist()).encode())
    h.update(repr(float(problem.body.size)).encode())
    return h.hexdigest()


def checkpoint_path(path: str | os.PathLike) -> Path:
    """The checkpoint file of ``path``: itself if it ends in ``.npz``, else with ``.npz``
    appended (a name may hold dots: ``run.seed1`` gives ``run.seed1.npz``)."""
    path = Path(path)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def save_checkpoint(path: str | os.PathLike, state: LoopState, digest: str) -> Path:
    """Write ``state`` to the checkpoint file of ``path`` (:func:`checkpoint_path`), one
    NumPy archive replaced atomically (no pickle); returns its path."""
    from . import __version__

    arrays = {
        "cloud": state.cloud,
        "positions": state.positions,
        "rotations": state.rotations,
        "values": state.values,
        "helper_axis": state.helper_axis,
    }
    if state.fixed_zero is not None:
        arrays["fixed_zero"] = state.fixed_zero
    arrays.update(pack_ragged("index_sets", state.index_sets))
    arrays.update(pack_ragged("contact_sets", state.contact_sets))
    arrays.update(pack_nested("history", state.history))
    summary = {
        "format": CHECKPOINT_FORMAT,
        "version": __version__,
        "digest": digest,
        "completed": state.completed,
        "elapsed": state.elapsed,
        "face_normals": state.face_normals,
        "ended_infeasible": state.ended_infeasible,
        "may_resume": state.may_resume,
        "resume_eps": state.resume_eps,
        "restart_eps": state.restart_eps,
        "restarted_at": state.restarted_at,
        "logs": [asdict(log) for log in state.logs],
    }
    # The summary travels inside the archive, so that one atomic rename replaces all of it.
    arrays["summary_json"] = np.frombuffer(json.dumps(summary).encode(), dtype=np.uint8)
    target = checkpoint_path(path)
    atomic_write(target, lambda f: np.savez(f, **arrays))
    return target


def load_checkpoint(path: str | os.PathLike, digest: str) -> LoopState:
    """Read the checkpoint of ``path`` (:func:`checkpoint_path`) for the solve of ``digest``.

    Raises FileNotFoundError when it is missing, and ValueError naming the file when it is
    corrupt, incomplete or inconsistent, written by another version of the package, or of
    another solve.
    """
    from . import __version__
    from .sqp import IterationLog
    from .stocs import OuterIterationLog

    file = checkpoint_path(path)
    if not file.is_file():
        raise FileNotFoundError(f"checkpoint file {file} does not exist")
    d = read_archive(file, "checkpoint")
    try:
        summary = json.loads(d.pop("summary_json").tobytes().decode())
    except (ValueError, KeyError, UnicodeDecodeError) as exc:
        raise ValueError(f"{file}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(summary, dict) or summary.get("format") != CHECKPOINT_FORMAT:
        got = summary.get("format") if isinstance(summary, dict) else summary
        raise ValueError(f"{file}: key 'format' must be {CHECKPOINT_FORMAT!r}, got {got!r}")
    if summary.get("version") != __version__:
        raise ValueError(f"{file}: written by stocs_pin {summary.get('version')}, this is {__version__}: "
                         f"solve again without --resume")
    if summary.get("digest") != digest:
        raise ValueError(f"{file}: a checkpoint of another solve (its problem, cloud or options differ: "
                         f"digest {str(summary.get('digest'))[:12]} != {digest[:12]})")
    try:
        logs = []
        for entry in summary["logs"]:
            entry = dict(entry)
            entry["qps"] = [IterationLog(**q) for q in entry.get("qps", [])]
            logs.append(OuterIterationLog(**entry))
        restart_eps = summary["restart_eps"]
        state = LoopState(
            completed=int(summary["completed"]),
            elapsed=float(summary["elapsed"]),
            cloud=d["cloud"],
            index_sets=unpack_ragged("index_sets", d),
            contact_sets=unpack_ragged("contact_sets", d),
            positions=d["positions"],
            rotations=d["rotations"],
            values=d["values"],
            helper_axis=d["helper_axis"],
            fixed_zero=d.get("fixed_zero"),
            face_normals=bool(summary["face_normals"]),
            history=unpack_nested("history", d),
            logs=logs,
            ended_infeasible=bool(summary["ended_infeasible"]),
            may_resume=bool(summary["may_resume"]),
            resume_eps=None if summary["resume_eps"] is None else float(summary["resume_eps"]),
            restart_eps=None if restart_eps is None else float(restart_eps),
            restarted_at=int(summary["restarted_at"]),
        )
    except KeyError as exc:
        raise ValueError(f"{file}: incomplete checkpoint, key {exc} is missing") from exc
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{file}: inconsistent checkpoint ({exc})") from exc
    n_cloud, T = len(state.cloud), len(state.positions)
    consistent = (
        state.completed >= 1 and len(state.logs) == len(state.history) == state.completed
        and len(state.index_sets) == len(state.contact_sets) == T and state.rotations.shape == (T, 3, 3)
        and all(len(s) == 0 or (s.min() >= 0 and s.max() < n_cloud) for s in state.index_sets)
    )
    if not consistent:
        raise ValueError(f"{file}: inconsistent checkpoint (after {state.completed} outer iterations: "
                         f"{len(state.logs)} logs, {len(state.history)} index-set records, {T} steps)")
    return state
