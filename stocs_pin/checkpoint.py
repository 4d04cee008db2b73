"""Checkpoints of a STOCS solve: the loop's state after an outer iteration.

A long solve stopped by a signal, a crash or a time limit can be continued where it was,
and the result is the one the uninterrupted solve gives (tested bit for bit):
:func:`stocs_pin.stocs.solve` with ``checkpoint=STEM`` writes ``STEM.npz`` (arrays) and
``STEM.json`` (the rest) atomically after every outer iteration, without pickle, and
``resume=True`` continues from them (``stocs-pin solve TASK --checkpoint STEM --resume``).

A checkpoint belongs to one solve: it records a digest of the problem, the cloud, the
environment parts, the object mesh and the options, and resuming anything else is refused.
The time limit, the outer-iteration cap and verbosity are left out of the digest, so that a
solve stopped by them can go on with more.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .fileio import load_pair, pack_ragged, save_pair, unpack_ragged
from .provenance import options_as_dict, problem_digest

__all__ = ["CHECKPOINT_FORMAT", "LoopState", "load_checkpoint", "save_checkpoint", "solve_digest"]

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
    resumable: bool
    """The last inner solve was relaxed and stopped by its QP budget."""
    resume_eps: float
    """The relaxation that solve reached (where a resumable solve goes on)."""
    restart_eps: float | None
    """Where the homotopies start after a tight restart, else None."""
    restarted_at: int
    """The outer iteration of the tight restart (0: none)."""


def solve_digest(problem, cloud, options, object_mesh=None, environment_parts=()) -> str:
    """SHA-256 (hex) of what decides a solve's course: the problem and cloud
    (:func:`~stocs_pin.provenance.problem_digest`), the object mesh and the options, except
    ``time_limit``, ``max_outer_iterations`` and the verbosity."""
    opts = replace(options, time_limit=None, max_outer_iterations=1, verbose=False,
                   sqp=replace(options.sqp, verbose=False))
    h = hashlib.sha256(problem_digest(problem, cloud, environment_parts, object_mesh).encode())
    h.update(json.dumps(options_as_dict(opts), sort_keys=True).encode())
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, state: LoopState, digest: str) -> tuple[Path, Path]:
    """Write ``state`` to ``path.npz`` / ``path.json`` atomically (no pickle)."""
    arrays = {
        "cloud": state.cloud,
        "positions": state.positions,
        "rotations": state.rotations,
        "values": state.values,
        "helper_axis": state.helper_axis,
        "history_steps": np.array([len(h) for h in state.history], dtype=np.int64),
    }
    if state.fixed_zero is not None:
        arrays["fixed_zero"] = state.fixed_zero
    arrays.update(pack_ragged("index_sets", state.index_sets))
    arrays.update(pack_ragged("contact_sets", state.contact_sets))
    arrays.update(pack_ragged("history", [s for h in state.history for s in h]))
    summary = {
        "format": CHECKPOINT_FORMAT,
        "digest": digest,
        "completed": state.completed,
        "elapsed": state.elapsed,
        "face_normals": state.face_normals,
        "ended_infeasible": state.ended_infeasible,
        "resumable": state.resumable,
        "resume_eps": state.resume_eps,
        "restart_eps": state.restart_eps,
        "restarted_at": state.restarted_at,
        "logs": [asdict(log) for log in state.logs],
    }
    return save_pair(path, arrays, summary)


def load_checkpoint(path: str | os.PathLike, digest: str) -> LoopState:
    """Read a checkpoint written by :func:`save_checkpoint` for the solve of ``digest``.

    Raises FileNotFoundError when a file is missing, and ValueError naming the file when it
    is corrupt or incomplete or belongs to another solve.
    """
    from .sqp import IterationLog
    from .stocs import OuterIterationLog

    summary, d, npz_path, json_path = load_pair(path, "checkpoint", (CHECKPOINT_FORMAT,))
    if summary.get("digest") != digest:
        raise ValueError(f"{json_path}: a checkpoint of another solve (its problem, cloud or options differ: "
                         f"digest {str(summary.get('digest'))[:12]} != {digest[:12]})")
    try:
        logs = []
        for entry in summary["logs"]:
            entry = dict(entry)
            entry["qps"] = [IterationLog(**q) for q in entry.get("qps", [])]
            logs.append(OuterIterationLog(**entry))
        flat = unpack_ragged("history", d)
        bounds = np.concatenate([[0], np.cumsum(d["history_steps"])])
        restart_eps = summary["restart_eps"]
        return LoopState(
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
            history=[flat[a:b] for a, b in zip(bounds[:-1], bounds[1:])],
            logs=logs,
            ended_infeasible=bool(summary["ended_infeasible"]),
            resumable=bool(summary["resumable"]),
            resume_eps=float(summary["resume_eps"]),
            restart_eps=None if restart_eps is None else float(restart_eps),
            restarted_at=int(summary["restarted_at"]),
        )
    except KeyError as exc:
        raise ValueError(f"{json_path} / {npz_path.name}: incomplete checkpoint, key {exc} is missing") from exc
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{json_path} / {npz_path.name}: inconsistent checkpoint ({exc})") from exc
