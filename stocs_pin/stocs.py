"""The STOCS exchange loop (the paper's Alg. 1) and its result.

Outer iteration k: the oracle grows the index sets ``Y^k_t`` (new points start with zero
force, existing variables keep their values), the inner MPCC ``P(Y^k)`` is solved by our
SQP from the previous iterate with a QP budget that grows with k, and the loop stops when
the SQP has converged *and* the deepest penetration of the **whole** point cloud over the
trajectory is within tolerance (the grid as broad phase, the exact distances of each
pose's deepest points deciding: :func:`~stocs_pin.geometry.sdf.exact_deepest`). The
paper's line search between the old and the new iterate (Alg. 1, line 13) is the SQP's
own backtracking on the l1 merit of ``P(Y^k)``, which starts from the transferred old
iterate and accepts only merit decreases.

Two additions to the paper's loop (both can be switched off in :class:`StocsOptions`):

- **Support points.** An inner solve can end locally infeasible with the object
  unbalanced but nothing penetrating; the paper's oracles then add nothing and the loop
  stops. The residual wrench prices every near-contact cloud point (the rate at which the
  best force in its friction cone cancels it, as in column generation), and the best one
  is added at each unbalanced step (:func:`~stocs_pin.oracle.support_points`).
- **Hand-back on sinking.** When an accepted SQP step sinks some cloud point deeper than
  ``exchange_penetration`` (and deeper than at the start, or, from a deeper start, once
  the index points are out: :func:`sinking_test`), the inner solve stops and the oracle
  sees that iterate (in environments other than the half-space, the step is first
  shortened to stay within the limit: past the medial surface of a thin part, contact
  normals point the wrong way): the paper runs only a few NLP steps per outer iteration
  for the same reason, and without it a small index set lets the object sink through the
  environment (11 cm for the koala stand-in) before the oracle can react.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from .checkpoint import LoopState, checkpoint_path, load_checkpoint, save_checkpoint, solve_digest
from .fileio import load_pair, pack_nested, pack_ragged, save_pair, unpack_nested, unpack_ragged
from .mpcc import InnerMPCC, Iterate, check_distance_gradient
from .oracle import ClosestPoints, OracleOptions, select, support_points
from .problem import TrajectoryProblem
from .provenance import Provenance
from .sqp import IterationLog, SQPOptions, SQPResult, SQPSolver, Status, Timings, residuals
from .touch import MAX_TOUCH_POINTS, touch_vertices  # noqa: F401 (MAX_TOUCH_POINTS: re-exported)
from .verify import LOADED_FORCE_FRACTION, LOADED_GAP_TOLERANCE

log = logging.getLogger(__name__)

#: ``StocsResult.status`` of a solve stopped by ``StocsOptions.time_limit``.
TIME_LIMIT = "time_limit"
RESULT_FORMAT = "stocs_pin.result/2"
#: Formats :meth:`StocsResult.load` reads. /1 lacks the per-QP logs and the provenance
#: (they load empty / None).
READABLE_RESULT_FORMATS = ("stocs_pin.result/1", RESULT_FORMAT)


@dataclass(frozen=True)
class StocsOptions:
    """Settings of :func:`solve`.

    Attributes:
        oracle: contact-selection oracle and its parameters.
        sqp: inner solver settings.
        max_outer_iterations: outer iteration cap. Default 20.
        inner_iterations: QP budget of the first outer iteration. Default 20. (A final
            stage still converging fast when it runs out may take up to
            :data:`~stocs_pin.sqp.FINISH_EXTRA` more.)
        inner_iterations_growth: extra QPs allowed per further outer iteration. Default 5.
        penetration_tolerance: largest accepted penetration of any cloud point at any step,
            m. Default 1e-3 (1 mm).
        support_points: after an inner solve that ended locally infeasible, add this many
            points per unbalanced step, chosen by :func:`~stocs_pin.oracle.support_points`
            (the near-contact points whose friction cones best cancel the residual wrench).
            Without them the paper's oracles add nothing when an infeasible iterate does not
            penetrate, and the loop stops. 0 gives the paper's Alg. 1. Default 1.
        exchange_penetration: an inner solve is handed back to the oracle as soon as an
            accepted step sinks some cloud point deeper than this, m (the index points
            cannot hold the object there; ``inf`` disables, as in the paper, where each
            inner solve runs its budget); from a start deeper than this, once the index
            points are within ``penetration_tolerance`` (:func:`sinking_test`). Not
            applied when the oracle added nothing. Tuned on plane_koala (176 s -> 41 s; without
            it the koala sank 11 cm); held out (``tools/check_constants.py`` as of
            2026-12-16, solving without the object mesh: the mesh tasks and box_step) it
            does not help: all solve either way, 49 QPs / 15.6 s with it,
            44 / 13.9 s without (the former book_wall_pivot 4 outer iterations instead of 2). Kept for
            the deep sinking it prevents; the mesh tasks never sink that deep.
            Default 1e-2.
        loaded_gap_tolerance: widest gap, m, that a contact force above 1 % of the weight
            may act across in a successful plan (:mod:`stocs_pin.verify`). Default
            ``LOADED_GAP_TOLERANCE`` = 5e-5 (0.05 mm: forces only where the object touches);
            ``inf`` only reports it, for solves with a looser relaxation than the default
            (e.g. :data:`~stocs_pin.sqp.PAPER_SCHOLTES`), which must say so.
        second_contact_reach: an index point is in contact with its nearest environment
            part and, when the environment has several (``contact_parts``: a union's
            parts), with each other part it is within this distance of, m; each contact has
            its own non-penetration constraint, force, pyramid and complementarity, so a box
            edge in a corner can push on the floor and the wall at once. Contacts are
            re-expanded at every outer iteration. Default 2e-3 (chosen on box_step;
            checked on the corner of three primitives in ``tests/test_parts.py``: with the
            oracle's 1 cm, box_step carried 27 contacts per step and took 1.8x longer).
        mesh_refinement: spacing (m) of the object-surface samples (plus the mesh's
            vertices) checked when the loop converges, if :func:`solve` is given the
            object mesh. An environment edge can poke between cloud points (sofa_pillow:
            2.3 mm into the pillow at a 5 mm cloud spacing, 0.06 mm on the cloud): each step
            whose deepest sample penetrates deeper than ``penetration_tolerance`` (exact
            distance) gets that sample as a new index point, appended to the cloud
            (``StocsResult.refined_points``), and the loop goes on. 0 disables. Default 1e-3.
        touch_points: if :func:`solve` is given the object mesh, the mesh vertices on which
            the object rests at the start and the goal (per environment part it touches,
            those within ``loaded_gap_tolerance`` of its closest vertex, or 5e-5 m when
            that is ``inf``; at most :data:`MAX_TOUCH_POINTS`, spread over the support
            polygon) join the cloud before the first oracle call, where the cloud comes no
            closer to that part than that, or where those vertices surround the centre of
            mass, the cloud's touching points do not and cannot balance the object, and the
            vertices can (:func:`~stocs_pin.touch.touch_vertices`;
            ``StocsResult.refined_points``).
            The start is fixed and at rest and the goal fixed within its tolerance, so the
            object must be held there on its true support: a sphere sampled every 3.6 mm
            misses its lowest point by 0.2 mm, and no cloud point under its centre can carry
            it (plane_sphere, sphere_roll). False: the cloud as given. Default True.
        deep_candidates: the closest point of a step that penetrates deeper than
            ``penetration_tolerance`` joins the step's index set even within
            ``oracle.uniqueness`` of an index point: that point evidently does not keep it
            out (sofa_pillow, with the paper's 5 mm uniqueness: a point 1.14 mm inside the
            armrest, 4.7 mm from the index point that carries the load; without the rule the
            loop stopped there, "stalled"). False is the paper's rule. Default True.
        resume_relaxed: an inner solve that ends relaxed because the QP budget stopped its
            tighter stage or its polishing (:attr:`~stocs_pin.sqp.SQPResult.out_of_budget`)
            does not end the loop while more QPs and outer iterations are to come: the next
            outer iteration starts at the relaxation reached (its solution), skipping the
            load-shedding restart of the tighter stage (the stopped stage's own progress is
            not kept); points the oracle adds start without force. If the oracle added
            points and the resumed solve fails outright (infeasible, or relaxed with QPs
            left), the homotopy starts again from the same iterate, with the outer
            iteration's budget once more and within the time limit, both attempts counted
            in its log. (box_ledge seed 5 succeeded so in 2 outer iterations when only a
            solve without added points resumed, and until the seventh session the
            homotopy always started again when the oracle added points. Resuming then as
            well solves box_ledge seed 4, takes sofa_pillow in 65 QPs instead of 87 and
            plate_plate seed 3 in 58 instead of 63, and box_ledge seed 5 in 4 outer
            iterations and 109 QPs instead of 42; the other 30 built-in and paper tasks
            and 54 other seeded solves keep their QPs, fractal_sphere seeds 1-3 fail
            either way.) False ends the loop there, as the paper's.
            Default True.
        tight_restart: when the loop would end with an inner solve that stopped relaxed
            because its tighter stage failed from the looser stage's solution (not for
            want of QPs), the homotopy is started again, once, at that tighter stage, from
            the interpolated poses (as the first inner solve), with the index sets kept;
            every later inner solve starts there too. Only with outer iterations and time
            left, if the relaxed plan touches where it pushes (no force above 1 % of the
            weight across more than ``penetration_tolerance``), fails the independent
            check, and the l1 infeasibility certificate of its linearisation at the
            tighter stage (:meth:`~stocs_pin.sqp.SQPSolver.infeasibility_certificate`,
            recorded in :attr:`OuterIterationLog.tightening_certificate`) lies mostly in
            the sliding pairs: the loose first stage (1e-2) lets friction act along slips
            of up to the object's size per step, and the plan slid where it must roll or
            stick. On plane_drug the bottle's rim slid 2 mm per step with friction inside
            the cone; from 1e-4 its plan obeys the friction law, in true contact. A plan
            that passes the check is never restarted (docs/true_contact.md: the measurement on
            all 31 tasks and on other cloud seeds). False ends the loop there, as the paper's.
            Default True.
        distance_gradient: how the inner problem linearises its distance rows on mesh
            environments (:class:`~stocs_pin.mpcc.InnerMPCC`; the two differ only within
            about 1 mm of a mesh): ``"contact"`` with the contact normal, smoothed across
            smooth edges and rounded at convex creases like the friction frames (the
            default); ``"exact"`` with the gradient of the exact distance, the faces' own
            normals on the faces, the friction frames keeping the smoothed one. On a
            faceted surface the two differ by up to the facets' angle (on a scanned table
            the contact normal lies 14 mrad, median, off its face's), so the default
            linearises the gap of a contact that slides 1 cm along a face about 0.14 mm
            wrong, where the tight stages want micrometres. ``"exact"`` then helps:
            box_push and box_pivot on a scanned table (README, Scanned table tops). It
            hurts contacts that roll across facets or meet creases: fractal_sphere and
            sofa_pillow fail with it. Primitives have one gradient, so either is the same
            there. See also ``exact_gradient_retry``.
        exact_gradient_retry: when a loop with ``distance_gradient="contact"`` ends without
            a successful plan on an environment with mesh parts
            (:attr:`~stocs_pin.geometry.sdf.SignedDistanceField.smoothed_normals`), the
            loop runs once more with ``"exact"``, within the time left (not after a loop
            stopped by its time limit or its outer-iteration cap, which can go on from its
            checkpoint instead; each attempt has the cap). The result is the retry's plan if
            it succeeds or is stopped by the time limit (status ``"time_limit"``), else the
            first attempt's; either way its ``iterations`` hold both attempts' outer
            iterations (the retry's numbered on, each with its ``distance_gradient``), its
            ``time`` both attempts' time, and its message says that it retried; its
            ``index_history`` is the chosen attempt's. With a checkpoint the retry writes
            its own beside it (``.exact.npz`` for ``.npz``), and a resumed solve resumes it.
            Measured (README, Scanned table tops): of the held-out tasks the default fails
            on meshes, box_bowl turned by 90 deg, box_ledge on an 8 mm grid, box_push (cloud
            seed 3) and box_pivot (seed 2) on the scanned table succeed so; edge_wall_slide
            turned by 30 deg, ltool_rotate on the scanned table, box_pivot (seed 3) there
            and fractal_koala do not. Plans that succeed the first time are unchanged.
            False: one attempt (the paper's loop in the bench).
            Default True.
        time_limit: wall-clock budget of the loop, s, or None (no limit, the default). It
            is checked after every accepted SQP step (through the SQP ``interrupt`` hook)
            and after every outer iteration; a solve that reaches it stops with status
            ``"time_limit"`` (never a success) and the plan of its last iterate, checked.
        verbose: log one line per outer iteration at INFO level.
    """

    oracle: OracleOptions = field(default_factory=OracleOptions)
    sqp: SQPOptions = field(default_factory=SQPOptions)
    max_outer_iterations: int = 20
    inner_iterations: int = 20
    inner_iterations_growth: int = 5
    penetration_tolerance: float = 1e-3
    support_points: int = 1
    exchange_penetration: float = 1e-2
    loaded_gap_tolerance: float = LOADED_GAP_TOLERANCE
    second_contact_reach: float = 2e-3
    mesh_refinement: float = 1e-3
    touch_points: bool = True
    deep_candidates: bool = True
    resume_relaxed: bool = True
    tight_restart: bool = True
    distance_gradient: str = "contact"
    exact_gradient_retry: bool = True
    time_limit: float | None = None
    verbose: bool = False

    def __post_init__(self):
        for name in ("max_outer_iterations", "inner_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.exchange_penetration > 0:
            raise ValueError(f"exchange_penetration must be > 0, got {self.exchange_penetration}")
        if self.support_points < 0:
            raise ValueError(f"support_points must be >= 0, got {self.support_points}")
        check_distance_gradient(self.distance_gradient)
        if self.inner_iterations_growth < 0:
            raise ValueError(f"inner_iterations_growth must be >= 0, got {self.inner_iterations_growth}")
        if not self.penetration_tolerance > 0:
            raise ValueError(f"penetration_tolerance must be > 0, got {self.penetration_tolerance}")
        if not self.loaded_gap_tolerance > 0:  # NaN fails too
            raise ValueError(f"loaded_gap_tolerance must be > 0, got {self.loaded_gap_tolerance}")
        if not (np.isfinite(self.second_contact_reach) and self.second_contact_reach >= 0):
            raise ValueError(f"second_contact_reach must be a distance >= 0 m, got {self.second_contact_reach}")
        if not (np.isfinite(self.mesh_refinement) and self.mesh_refinement >= 0):
            raise ValueError(f"mesh_refinement must be a spacing >= 0 m (0: off), got {self.mesh_refinement}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"time_limit must be > 0 s or None, got {self.time_limit}")


@dataclass
class OuterIterationLog:
    """Statistics of one outer iteration."""

    iteration: int
    index_points: float
    """Average number of index points per time step after the oracle."""
    sqp_iterations: int
    sqp_status: str
    penetration: float
    """Deepest penetration of the whole cloud over the trajectory, m (exact where the grid
    says a point penetrates: :meth:`~stocs_pin.oracle.ClosestPoints.deepest_penetration`)."""
    complementarity: float
    balance: float
    time: float
    qps: list[IterationLog] = field(default_factory=list)
    """The inner SQP's iterations, one per QP (residuals before each step), format /2 on."""
    tightening_certificate: dict | None = None
    """For an inner solve that ended relaxed, considered for the tight restart
    (``StocsOptions.tight_restart``): which pairs kept it from tightening
    (:meth:`stocs_pin.sqp.SQPSolver.infeasibility_certificate`), else None."""
    distance_gradient: str = "contact"
    """How this outer iteration's inner problem linearised its distance rows
    (:attr:`StocsOptions.distance_gradient`; ``"exact"`` in a retry)."""


@dataclass
class StocsResult:
    """The planned trajectory and how it was found.

    Arrays are per time step t = 0..T-1. Poses are ``oMb`` placements; ``pose_array`` rows
    are ``[x, y, z, qx, qy, qz, qw]`` (Pinocchio quaternion order). Twists are
    ``[v, w]`` in the world frame. Forces are world-frame vectors in N applied *to the
    object*.
    """

    success: bool
    status: str
    message: str
    pose_array: np.ndarray  # (T, 7)
    twists: np.ndarray  # (T, 6)
    robot_points: np.ndarray  # (T, n_r, 3) world
    robot_forces: np.ndarray  # (T, n_r, 3) world
    contact_indices: list[np.ndarray]  # per step: indices into solver_cloud() of the index set
    contact_points: list[np.ndarray]  # per step (n_t, 3) world points of the index set
    contact_forces: list[np.ndarray]  # per step (n_t, 3) world forces
    index_history: list[list[np.ndarray]]  # per outer iteration (of the attempt planned), per step, into solver_cloud()
    iterations: list[OuterIterationLog]
    penetration: float
    complementarity: float
    balance_force: float
    balance_torque: float
    time: float
    verification: dict | None = None
    """:meth:`stocs_pin.verify.PhysicsCheck.summary` of the independent check (values,
    tolerances, failures), or None for a result that was not checked."""
    provenance: Provenance | None = None
    """Task, options, version and commit of the solve (:func:`solve_task` sets it)."""
    contact_parts: list[np.ndarray] | None = None
    """Per step, the environment part (index into ``environment.contact_parts``) of each
    contact, aligned with ``contact_indices`` (a point may appear once per part); None
    when every contact is with the whole environment (a single part)."""
    refined_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """Object-frame points appended to the given cloud: the touch points
    (:attr:`StocsOptions.touch_points`), then the mesh refinement's
    (:attr:`StocsOptions.mesh_refinement`); contact indices ``>= len(cloud)`` refer to
    them: the solver's cloud is ``vstack([cloud, refined_points])`` (:meth:`solver_cloud`)."""

    def solver_cloud(self, cloud: np.ndarray) -> np.ndarray:
        """The cloud the solver planned with, given the one it was given (object frame):
        ``cloud`` followed by :attr:`refined_points`. Contact and index-history indices
        refer to it."""
        cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
        return np.vstack([cloud, self.refined_points]) if len(self.refined_points) else cloud

    @property
    def poses(self) -> list[pin.SE3]:
        return [pin.XYZQUATToSE3(row) for row in self.pose_array]

    @property
    def outer_iterations(self) -> int:
        return len(self.iterations)

    def active_contacts(self, threshold: float = 1e-6) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per step, the index points whose force magnitude exceeds ``threshold`` N."""
        out = []
        for p, f in zip(self.contact_points, self.contact_forces):
            keep = np.linalg.norm(f, axis=1) > threshold
            out.append((p[keep], f[keep]))
        return out

    def summary(self) -> dict:
        return {
            "format": RESULT_FORMAT,
            "success": self.success,
            "status": self.status,
            "message": self.message,
            "n_steps": len(self.pose_array),
            "outer_iterations": self.outer_iterations,
            "average_index_points": float(np.mean([len(i) for i in self.contact_indices])),
            "penetration": self.penetration,
            "complementarity": self.complementarity,
            "balance_force": self.balance_force,
            "balance_torque": self.balance_torque,
            "time": self.time,
            "iterations": [asdict(it) for it in self.iterations],
            "verification": self.verification,
            "provenance": self.provenance.as_dict() if self.provenance is not None else None,
        }

    # ------------------------------------------------------------------ I/O
    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``path.npz`` (arrays) and ``path.json`` (summary) atomically, no pickle.

        Ragged per-step lists are stored concatenated with their offsets.
        """
        arrays = {
            "pose_array": self.pose_array,
            "twists": self.twists,
            "robot_points": self.robot_points,
            "robot_forces": self.robot_forces,
            "refined_points": np.asarray(self.refined_points, dtype=np.float64).reshape(-1, 3),
        }
        arrays.update(pack_ragged("contact_indices", self.contact_indices))
        if self.contact_parts is not None:
            arrays.update(pack_ragged("contact_parts", self.contact_parts))
        arrays.update(pack_ragged("contact_points", self.contact_points, width=3))
        arrays.update(pack_ragged("contact_forces", self.contact_forces, width=3))
        arrays.update(pack_nested("index_history", self.index_history))
        return save_pair(path, arrays, self.summary())

    @classmethod
    def load(cls, path: str | os.PathLike) -> StocsResult:
        """Read a result written by :meth:`save` (formats :data:`READABLE_RESULT_FORMATS`).

        Raises FileNotFoundError when a file is missing and ValueError naming the file and
        key when one is corrupt, truncated or incomplete.
        """
        summary, d, npz_path, json_path = load_pair(path, "result", READABLE_RESULT_FORMATS)
        try:
            return cls._from_parts(summary, d, json_path)
        except KeyError as exc:
            raise ValueError(f"{json_path} / {npz_path.name}: incomplete result, key {exc} is missing") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{json_path} / {npz_path.name}: inconsistent result ({exc})") from exc

    @classmethod
    def _from_parts(cls, summary: dict, d: dict, json_path: Path) -> StocsResult:
        hist = unpack_nested("index_history", d)
        iterations = []
        for it in summary["iterations"]:
            it = dict(it)
            it["qps"] = [IterationLog(**q) for q in it.get("qps", [])]
            iterations.append(OuterIterationLog(**it))
        prov = summary.get("provenance")
        result = cls(
            success=bool(summary["success"]),
            status=summary["status"],
            message=summary["message"],
            pose_array=d["pose_array"],
            twists=d["twists"],
            robot_points=d["robot_points"],
            robot_forces=d["robot_forces"],
            contact_indices=unpack_ragged("contact_indices", d),
            contact_points=unpack_ragged("contact_points", d),
            contact_forces=unpack_ragged("contact_forces", d),
            index_history=hist,
            iterations=iterations,
            penetration=summary["penetration"],
            complementarity=summary["complementarity"],
            balance_force=summary["balance_force"],
            balance_torque=summary["balance_torque"],
            time=summary["time"],
            verification=summary.get("verification"),
            provenance=Provenance.from_dict(prov, str(json_path)) if prov is not None else None,
            refined_points=d["refined_points"] if "refined_points" in d else np.zeros((0, 3)),
            contact_parts=unpack_ragged("contact_parts", d) if "contact_parts_flat" in d else None,
        )
        n = len(result.pose_array)
        if result.pose_array.ndim != 2 or result.pose_array.shape[1] != 7 or n != summary["n_steps"]:
            raise ValueError(f"pose_array has shape {result.pose_array.shape}, expected ({summary['n_steps']}, 7)")
        for name in ("contact_indices", "contact_points", "contact_forces"):
            if len(getattr(result, name)) != n:
                raise ValueError(f"{name} has {len(getattr(result, name))} steps, expected {n}")
        return result


def stocs_options_for(task, kind=None, **overrides) -> StocsOptions:
    """Options for a loaded :class:`~stocs_pin.tasks.Task`, with its oracle parameters."""
    from .oracle import OracleKind

    oracle = replace(task.oracle, kind=kind or OracleKind.TAMVO_SD_TS)
    return StocsOptions(oracle=oracle, **overrides)


def solve(
    problem: TrajectoryProblem,
    cloud: np.ndarray,
    options: StocsOptions | None = None,
    *,
    object_mesh=None,
    environment_parts=(),
    progress: Callable[[OuterIterationLog, int], None] | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
) -> StocsResult:
    """Plan a trajectory with STOCS.

    A plan is successful only when the loop converged **and** the independent check
    :func:`stocs_pin.verify.check` passes with the tolerances of ``options``; a converged
    plan that fails it has status ``"check_failed"`` and the failures in its message.

    Args:
        problem: the trajectory problem (environment, object, robot contact, start/goal).
        cloud: the object's surface point cloud, (n, 3) in the object frame.
        options: settings (default :class:`StocsOptions`).
        object_mesh, environment_parts: the object mesh (object frame) and the task's
            environment parts (:attr:`stocs_pin.tasks.Task.environment_parts`). The mesh
            alone turns on the touch points and the mesh refinement
            (:attr:`StocsOptions.touch_points`, :attr:`StocsOptions.mesh_refinement`);
            with both, the check includes the exact Coal mesh-level penetration.
        progress: called after each outer iteration with its log and the iteration cap
            (e.g. :func:`stocs_pin.progress.solve_progress`, a progress bar).
        checkpoint: a file (``.npz`` appended unless it ends so): the loop's state is
            written there (one NumPy archive, replaced atomically, no pickle) before every
            outer iteration after the first, and when the time limit stops the loop or the
            outer-iteration cap ends it unfinished (:mod:`stocs_pin.checkpoint`); a retry
            (:attr:`StocsOptions.exact_gradient_retry`) writes its own, ``.exact.npz``.
        resume: continue from ``checkpoint``, which must exist and be of this solve (the
            same problem, cloud, mesh, parts and options; the time limit, which counts the
            time already spent, and the outer-iteration cap may differ). A solve killed
            and resumed gives the result of the uninterrupted one; a solve stopped by its
            limits goes on from where they stopped it. (Under a cap, the last outer
            iteration takes a relaxed inner solve as the answer and the loop ends there;
            the checkpoint left is the one written before that iteration, none under a cap
            of 1, so a resume with a higher cap re-runs that iteration and goes on, and one
            with the same cap gives the same answer.)
    """
    opts = options or StocsOptions()
    kwargs = {"object_mesh": object_mesh, "environment_parts": environment_parts}
    retries = (opts.exact_gradient_retry and opts.distance_gradient != "exact"
               and problem.environment.smoothed_normals)
    retry_opts = replace(opts, distance_gradient="exact")
    first_file = retry_file = None
    if checkpoint is not None:
        first_file = checkpoint_path(checkpoint)
        retry_file = first_file.with_name(first_file.name.removesuffix(".npz") + ".exact.npz")
    resume_retry = bool(retries and resume and retry_file is not None and retry_file.exists())
    if resume_retry:
        # Refuse another solve's retry checkpoint now, not after the first attempt has run.
        load_checkpoint(retry_file, solve_digest(problem, cloud, retry_opts, object_mesh, environment_parts))
    elif retries and not resume and retry_file is not None:
        retry_file.unlink(missing_ok=True)  # a previous solve's: this one starts over
    # Without its own checkpoint the first attempt ended in its first outer iteration (the
    # loop writes one before the second): it is run again from the start.
    resume_first = resume and not (resume_retry and not first_file.exists())
    t_start = time.perf_counter()
    first = _solve_once(problem, cloud, opts, checkpoint=checkpoint, resume=resume_first, progress=progress,
                        **kwargs)
    # Only a loop that ended without a plan is retried; one stopped by its time limit or its
    # outer-iteration cap can go on from its checkpoint instead.
    if not retries or first.success or first.status in (TIME_LIMIT, Status.ITERATION_LIMIT.value):
        return first
    left = None
    if opts.time_limit is not None:
        left = opts.time_limit - max(first.time, time.perf_counter() - t_start)  # with the check's time
        if left <= 0.0:
            return first
    if opts.verbose:
        log.info("      %s: the loop starts again with the exact distance gradient", first.status)
    offset = len(first.iterations)
    retry_progress = None if progress is None else (
        lambda entry, cap: progress(replace(entry, iteration=entry.iteration + offset), cap))
    second = _solve_once(problem, cloud, replace(retry_opts, time_limit=left), checkpoint=retry_file,
                         resume=resume_retry, progress=retry_progress, **kwargs)
    return _retried(first, second, opts.time_limit)


def _retried(first: StocsResult, second: StocsResult, time_limit: float | None) -> StocsResult:
    """The result of a solve retried with the exact distance gradient
    (:attr:`StocsOptions.exact_gradient_retry`): the retry's plan if it succeeded or was
    stopped by the time limit (its last plan, as any solve so stopped), else the first
    attempt's; with both attempts' outer iterations (the retry's numbered on) and time."""
    start = len(first.iterations) + 1
    retry_logs = [replace(entry, iteration=k) for k, entry in enumerate(second.iterations, start)]
    first_account = f"the first attempt, with the contact normal: {first.status}: {first.message}"
    if second.success:
        chosen, message = second, f"{second.message} (with the exact distance gradient; {first_account})"
    elif second.status == TIME_LIMIT:
        chosen = second
        limit = "time limit" if time_limit is None else f"time limit of {time_limit:g} s"
        message = (f"{limit} reached in the retry with the exact distance gradient, after "
                   f"{len(second.iterations)} outer iterations ({first_account})")
    else:
        chosen = first
        message = f"{first.message}; retried with the exact distance gradient: {second.status}: {second.message}"
    return replace(chosen, message=message, iterations=first.iterations + retry_logs,
                   time=first.time + second.time)


def _solve_once(problem: TrajectoryProblem, cloud: np.ndarray, opts: StocsOptions, *, object_mesh,
                environment_parts, progress, checkpoint, resume: bool) -> StocsResult:
    """One run of the STOCS loop with ``opts`` as they are (:func:`solve`'s arguments)."""
    cloud = np.ascontiguousarray(cloud, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
        raise ValueError(f"cloud must be a non-empty (n, 3) array, got shape {cloud.shape}")
    if not np.all(np.isfinite(cloud)):
        raise ValueError("cloud must be finite")
    if resume and checkpoint is None:
        raise ValueError("resume=True needs the checkpoint to resume from")
    digest = solve_digest(problem, cloud, opts, object_mesh, environment_parts) if checkpoint is not None else ""
    state = load_checkpoint(checkpoint, digest) if resume else None
    t_start = time.perf_counter() - (state.elapsed if state is not None else 0.0)

    def time_left() -> bool:
        return opts.time_limit is None or time.perf_counter() - t_start < opts.time_limit

    n_given = len(cloud)
    if state is not None:
        cloud = np.ascontiguousarray(state.cloud, dtype=np.float64)  # with its touch points and mesh samples
    closest = ClosestPoints(cloud, problem.environment)
    if state is None and opts.touch_points and object_mesh is not None:
        band = opts.loaded_gap_tolerance if np.isfinite(opts.loaded_gap_tolerance) else LOADED_GAP_TOLERANCE
        touching = touch_vertices(problem, object_mesh.vertices, cloud, band)
        if len(touching):
            cloud = np.vstack([cloud, touching])
            closest = ClosestPoints(cloud, problem.environment)
            if opts.verbose:
                log.info("      %d touch point(s): mesh vertices the object rests on at the start or goal, "
                         "which the cloud misses", len(touching))
    refine = _MeshRefinement(object_mesh, problem.environment, opts) \
        if object_mesh is not None and opts.mesh_refinement > 0 else None
    T = problem.n_steps
    index_sets = [np.zeros(0, dtype=np.int64) for _ in range(T)]
    # Contacts per step, coded ``cloud index * n_parts + part``: with several environment
    # parts, an index point within reach of two (a floor and a wall) is in contact with both.
    n_parts = len(problem.environment.contact_parts)
    contact_sets = [np.zeros(0, dtype=np.int64) for _ in range(T)]
    mpcc = _inner_problem(problem, cloud, contact_sets, n_parts, opts.distance_gradient)
    ws = mpcc.new_workspace()
    it = mpcc.initial_iterate(ws)
    solver = SQPSolver(opts.sqp)
    history: list[list[np.ndarray]] = []
    logs: list[OuterIterationLog] = []
    status, message, success = Status.ITERATION_LIMIT, "outer iteration limit reached", False
    timed_out = None
    # What the next outer iteration needs of the last inner solve: whether it ended at an
    # infeasible linearisation, and whether (and at which eps) a relaxed solve may resume.
    ended_infeasible, may_resume, resume_eps = False, False, None
    restart_eps, restarted_at = None, 0  # tight restart: where the homotopies start, and when
    first = 1
    if state is not None:
        index_sets, contact_sets = list(state.index_sets), list(state.contact_sets)
        mpcc = _inner_problem(problem, cloud, contact_sets, n_parts, opts.distance_gradient)
        ws = mpcc.new_workspace()
        ws.helper_axis, ws.fixed_zero, ws.face_normals = state.helper_axis.copy(), state.fixed_zero, state.face_normals
        it = Iterate(state.positions.copy(), state.rotations.copy(), state.values.copy())
        mpcc.refresh_frames(ws, it)
        history, logs = state.history, state.logs
        ended_infeasible, may_resume, resume_eps = state.ended_infeasible, state.may_resume, state.resume_eps
        restart_eps, restarted_at = state.restart_eps, state.restarted_at
        first = state.completed + 1
    # Where the environment's gradient is reliable at any depth (the half-space), a sinking
    # step itself is handed back: its deepest points are the most telling. Elsewhere it is
    # shortened to stay within the limit, so that no cloud point is carried past a medial
    # surface (the far half of a thin board), where the contact normal would push the
    # object through.
    shorten_sinking = bool(np.isfinite(problem.environment.reliable_depth))
    if opts.verbose:
        log.info("%5s %8s %5s %10s %10s %10s %8s", "outer", "idx/step", "QPs", "penetr.", "compl.",
                 "balance", "time")

    def save(completed: int) -> None:
        if checkpoint is not None:
            save_checkpoint(checkpoint, LoopState(
                completed=completed, elapsed=time.perf_counter() - t_start, cloud=cloud, index_sets=index_sets,
                contact_sets=contact_sets, positions=it.positions, rotations=it.rotations, values=it.values,
                helper_axis=ws.helper_axis, fixed_zero=ws.fixed_zero, face_normals=ws.face_normals,
                history=history, logs=logs, ended_infeasible=ended_infeasible, may_resume=may_resume,
                resume_eps=resume_eps, restart_eps=restart_eps, restarted_at=restarted_at), digest)

    for k in range(first, opts.max_outer_iterations + 1):
        if k > first:
            save(k - 1)
        t_iter = time.perf_counter()
        new_sets = select(opts.oracle, closest, it.rotations, it.positions, index_sets,
                          keep_deeper_than=opts.penetration_tolerance if opts.deep_candidates else None)
        if opts.support_points and ended_infeasible:
            new_sets = _add_support_points(opts, problem, mpcc, ws, it, closest, new_sets)
        new_contacts = _contacts(problem, cloud, new_sets, contact_sets, it, opts.second_contact_reach)
        grew = any(len(n) > len(o) for n, o in zip(new_contacts, contact_sets))
        if grew or k == 1:
            new_mpcc = _inner_problem(problem, cloud, new_contacts, n_parts, opts.distance_gradient)
            it, ws = new_mpcc.transfer(mpcc, ws, it)
            mpcc, index_sets, contact_sets = new_mpcc, new_sets, new_contacts
        history.append([i.copy() for i in index_sets])
        budget = opts.inner_iterations + opts.inner_iterations_growth * (k - 1)
        interrupt = None
        # The first inner solve of the loop, or of a tight restart, starts from scratch.
        starts_over = k == 1 or k == restarted_at
        if np.isfinite(opts.exchange_penetration) and (grew or starts_over):
            start_depth = closest.deepest_penetration(it.rotations, it.positions)
            # A shortened step cannot free the index points: the held rule needs full steps.
            interrupt = sinking_test(closest, mpcc, opts.exchange_penetration, start_depth,
                                     None if shorten_sinking else opts.penetration_tolerance)
        # Fresh points that penetrate cannot be pushed out while the old active contacts
        # stay closed (the linearised complementarity pins them): that first plain QP
        # is infeasible, and proving it costs proxsuite its iteration cap.
        start_elastic = bool(grew and not starts_over and mpcc.index_penetration(it) > 0.0)
        interrupt = _with_deadline(interrupt, t_start, opts.time_limit)
        # A relaxed solve that the budget stopped resumes at the relaxation it reached, also
        # when the oracle added points (they start without force). If the oracle added
        # points and the resumed solve fails outright, the homotopy starts again from the
        # same iterate (StocsOptions.resume_relaxed).
        inner_solve = functools.partial(solver.solve, mpcc, it, workspace=ws, max_iterations=budget,
                                        interrupt=interrupt, shorten_interrupted=shorten_sinking,
                                        start_elastic=start_elastic)
        helper_axis = ws.helper_axis.copy()  # the frames' tangent bases, which a solve turns
        sqp_res = inner_solve(eps_start=resume_eps if may_resume else restart_eps)
        failed_outright = sqp_res.status is Status.INFEASIBLE or (
            sqp_res.status is Status.RELAXED and not sqp_res.out_of_budget)
        if may_resume and grew and failed_outright and time_left():
            ws.helper_axis = helper_axis  # start as the restart did before the first attempt
            sqp_res = _chained(sqp_res, inner_solve(eps_start=restart_eps))
        if sqp_res.status is Status.NUMERICAL_FAILURE:
            status, message = sqp_res.status, f"inner solve failed: {sqp_res.message}"
            break
        it, ws = sqp_res.iterate, sqp_res.workspace
        ended_infeasible, resume_eps = _ended_infeasible(sqp_res), sqp_res.eps
        penetration = closest.deepest_penetration(it.rotations, it.positions, exact=True)
        r = sqp_res.residuals
        logs.append(OuterIterationLog(
            k, float(np.mean([len(i) for i in index_sets])), sqp_res.iterations, sqp_res.status.value,
            penetration, r.complementarity, max(r.balance_force, r.balance_torque),
            time.perf_counter() - t_iter, distance_gradient=opts.distance_gradient,
        ))
        logs[-1].qps = list(sqp_res.log)
        if progress is not None:
            progress(logs[-1], opts.max_outer_iterations)
        if opts.verbose:
            e = logs[-1]
            log.info("%5d %8.2f %5d %10.2e %10.2e %10.2e %7.2fs", k, e.index_points, e.sqp_iterations,
                     e.penetration, e.complementarity, e.balance, e.time)
        # Resumable: stopped by the budget, with more QPs and outer iterations to come (at the
        # cap's last iteration a relaxed solve is the answer).
        may_resume = (sqp_res.status is Status.RELAXED and sqp_res.out_of_budget and opts.resume_relaxed
                      and opts.inner_iterations_growth > 0)
        resumable = may_resume and k < opts.max_outer_iterations
        ended = sqp_res.ended_near_solution or (sqp_res.status is Status.RELAXED and not resumable)
        # Ended only because the cap leaves no outer iteration to resume it in: no
        # refinement or stall verdict here that a higher cap would not reach.
        ended_by_cap = may_resume and not resumable
        if ended and penetration <= opts.penetration_tolerance:
            added = refine.deepest(it) if refine is not None else {}
            if added and ended_by_cap:
                # Samples sink, so this is no answer; a higher cap would go on from here
                # without refining (the loop's own checkpoint at the next iteration).
                save(k)
                break
            tighter = None
            if not added and restart_eps is None and k < opts.max_outer_iterations and time_left():
                def fails_check():
                    from .verify import check

                    plan = _result(problem, mpcc, ws, it, contact_sets, n_parts, history, logs, closest, True,
                                   sqp_res.status, "", 0.0, cloud, n_given)
                    return not check(problem, plan, cloud[:n_given], opts).passes()

                tighter, logs[-1].tightening_certificate = _tight_restart_eps(opts, solver, mpcc, ws, sqp_res,
                                                                              fails_check)
            if tighter is not None:
                restart_eps, restarted_at = tighter, k + 1
                it, ws = _fresh_start(problem, cloud, mpcc, n_parts)
                if opts.verbose:
                    log.info("      relaxed at eps %.0e: the homotopy starts again at %.0e from the "
                             "interpolated poses", sqp_res.eps, restart_eps)
                continue
            if not added:
                # A stalled inner solve (within 10x the SQP tolerance) or one that stopped at
                # a looser relaxation keeps its own status; it is a success only if the
                # independent check passes with the tolerances of a converged solve at
                # eps_min (_verified), which certifies the physics the same way.
                status, success = sqp_res.status, True
                message = "converged" if sqp_res.converged else f"inner solve {sqp_res.message}"
                if sqp_res.face_normal_pass is False:
                    message += (" (the pass about the mesh faces' normals did not converge: the "
                                "forces lie in the cones of the smoothed contact normals)")
                break
            # Samples between the cloud points penetrate: they join the cloud and the index
            # sets (the next oracle round sees the sets grown and rebuilds the problem).
            n_before = len(cloud)
            cloud, index_sets = refine.extend(cloud, index_sets, added)
            closest = ClosestPoints(cloud, problem.environment)
            if opts.verbose:
                log.info("      mesh refinement: %d sample(s) deeper than %.1e m added (steps %s)",
                         len(cloud) - n_before, opts.penetration_tolerance, sorted(added))
            continue
        if opts.time_limit is not None and time.perf_counter() - t_start > opts.time_limit:
            timed_out = f"time limit of {opts.time_limit:g} s reached after {k} outer iterations"
            save(k)  # a solve stopped by its time limit can go on with more time
            break
        if not grew and not starts_over:
            if ended and not ended_by_cap:
                status, message = Status.INFEASIBLE, (
                    f"stalled: whole-cloud penetration {penetration:.2e} m but the oracle found no new point")
                break
            if sqp_res.status is Status.INFEASIBLE:
                status, message = Status.INFEASIBLE, f"inner problem locally infeasible: {sqp_res.message}"
                break
    else:  # the outer-iteration cap: a solve stopped by it can go on with a higher cap
        save(max(first - 1, opts.max_outer_iterations))
    result = _result(problem, mpcc, ws, it, contact_sets, n_parts, history, logs, closest, success, status,
                     message, time.perf_counter() - t_start, cloud, n_given)
    if timed_out:
        result.status, result.message = TIME_LIMIT, timed_out
    return _verified(problem, result, cloud[:n_given], opts, object_mesh, environment_parts)


def _inner_problem(problem: TrajectoryProblem, cloud: np.ndarray, contact_sets, n_parts: int,
                   distance_gradient: str) -> InnerMPCC:
    """The inner MPCC of coded contact sets (``cloud index * n_parts + part``)."""
    points = [cloud[c // n_parts] for c in contact_sets]
    return InnerMPCC(problem, points, parts=[c % n_parts for c in contact_sets] if n_parts > 1 else None,
                     distance_gradient=distance_gradient)


def _contacts(problem: TrajectoryProblem, cloud: np.ndarray, index_sets, contact_sets, it: Iterate,
              reach: float) -> list[np.ndarray]:
    """Extend the coded contacts of each step (by appending) for its index points: each is
    in contact with its nearest environment part and with every other part within
    ``reach`` at the current pose. One part: the index sets."""
    parts = problem.environment.contact_parts
    n_parts = len(parts)
    if n_parts == 1:
        return [np.asarray(s, dtype=np.int64) for s in index_sets]
    out = []
    for t, (idx, old) in enumerate(zip(index_sets, contact_sets)):  # a loop over steps
        idx = np.asarray(idx, dtype=np.int64)
        if not len(idx):
            out.append(old)
            continue
        world = cloud[idx] @ it.rotations[t].T + it.positions[t]
        phi = np.stack([part.distance(world) for part in parts], axis=1)  # (n, parts)
        near = (phi <= reach) | (np.arange(n_parts)[None, :] == phi.argmin(axis=1)[:, None])
        codes = (idx[:, None] * n_parts + np.arange(n_parts)[None, :])[near]
        fresh = codes[~np.isin(codes, old)]
        _, first = np.unique(fresh, return_index=True)
        out.append(np.concatenate([old, fresh[np.sort(first)]]))
    return out


class _MeshRefinement:
    """Dense samples of the object's surface (and its vertices), checked at convergence."""

    def __init__(self, mesh, environment, opts: StocsOptions):
        self.mesh, self.spacing = mesh, opts.mesh_refinement
        self.environment = environment
        self.tolerance = opts.penetration_tolerance
        self.time_smoothing = opts.oracle.time_smoothing if opts.oracle.kind.time_smoothing else 0
        self.closest = None  # built at the first convergence: a solve that never converges needs none

    def deepest(self, it: Iterate) -> dict[int, np.ndarray]:
        """Per step whose deepest sample is deeper than the tolerance (exact distance, the
        grid being the broad phase), that sample (object frame)."""
        if self.closest is None:
            from .geometry.pointcloud import sample_surface

            samples = sample_surface(self.mesh, self.spacing, seed=0)
            self.points = np.ascontiguousarray(np.vstack([self.mesh.vertices, samples]), dtype=np.float64)
            self.closest = ClosestPoints(self.points, self.environment)
        phi, index = self.closest(it.rotations, it.positions)
        out = {}
        for t in np.flatnonzero(phi < -self.tolerance):  # a few steps
            y = self.points[index[t]]
            world = it.rotations[t] @ y + it.positions[t]
            if self.environment.evaluate_exact(world[None])[0][0] < -self.tolerance:
                out[int(t)] = y
        return out

    def extend(self, cloud: np.ndarray, index_sets, added: dict[int, np.ndarray]):
        """``(cloud, index_sets)`` with the ``added`` samples appended to the cloud and to
        the sets of their steps and, like the oracle's time smoothing, of the neighbouring
        steps (a ridge that pokes in at one step is near at the next)."""
        first, T = len(cloud), len(index_sets)
        # One cloud point per distinct sample: the same vertex deepest at several steps
        # (box_pivot's corner at five) would otherwise join the cloud, and through the time
        # smoothing a step's index set, more than once: coincident contacts, redundant rows.
        samples, slot = np.unique(np.array(list(added.values())), axis=0, return_inverse=True)
        extra = [[] for _ in range(T)]
        for j, t in zip(slot.reshape(-1), added):
            for u in range(max(0, t - self.time_smoothing), min(T, t + self.time_smoothing + 1)):
                if first + j not in extra[u]:
                    extra[u].append(first + j)
        sets = [np.concatenate([s, np.asarray(e, dtype=np.int64)]) for s, e in zip(index_sets, extra)]
        return np.vstack([cloud, samples]), sets


def _verified(problem, result: StocsResult, cloud, opts, object_mesh, environment_parts) -> StocsResult:
    """Attach the independent check; a converged plan that fails it is not a success."""
    from .verify import CHECK_FAILED, check  # looked up at call time (tests replace it)

    physics = check(problem, result, cloud, opts, mesh=object_mesh, environment_parts=environment_parts)
    result.verification = physics.summary()
    if result.success and not physics.passes():
        # The loop's own account is kept after the failures: which stage a relaxed solve
        # reached, or that the pass about the faces' normals did not converge (box_pivot on
        # a scanned table: the forces lay in the smoothed normals' cones, 0.047 N outside
        # the faces' ones, and the check's message said only "converged").
        said = result.message
        result.message = f"{result.status}, but the independent check failed: " + "; ".join(
            str(f) for f in physics.failures())
        if said and said != result.status:
            result.message += f" (the solver: {said})"
        result.success, result.status = False, CHECK_FAILED
    elif result.success and result.status in (Status.STALLED.value, Status.RELAXED.value):
        result.message += "; the independent check passed with the tolerances of a converged solve"
    return result


def solve_task(task, options: StocsOptions | None = None,
               progress: Callable[[OuterIterationLog, int], None] | None = None,
               checkpoint: str | os.PathLike | None = None, resume: bool = False) -> StocsResult:
    """:func:`solve` a loaded :class:`~stocs_pin.tasks.Task` (default options: the task's
    oracle parameters with TAMVO+SD+TS) and record its :class:`~stocs_pin.provenance.Provenance`;
    ``checkpoint`` and ``resume`` as in :func:`solve`."""
    opts = options or stocs_options_for(task)
    result = solve(task.problem, task.points, opts, object_mesh=task.mesh,
                   environment_parts=task.environment_parts, progress=progress,
                   checkpoint=checkpoint, resume=resume)
    result.provenance = Provenance.of(task, opts)
    return result


def _with_deadline(interrupt, t_start: float, time_limit: float | None):
    """``interrupt`` that also stops the inner solve once ``time_limit`` s have passed."""
    if time_limit is None:
        return interrupt

    def timed(x: Iterate) -> str | None:
        if time.perf_counter() - t_start > time_limit:
            return f"time limit of {time_limit:g} s reached"
        return interrupt(x) if interrupt is not None else None

    return timed


def sinking_test(closest: ClosestPoints, mpcc: InnerMPCC, limit: float, start_depth: float,
                 held_tolerance: float | None) -> Callable[[Iterate], str | None]:
    """The SQP ``interrupt`` that hands a sinking inner solve back to the oracle.

    An iterate is handed back when some cloud point is deeper than ``limit`` (m) and
    either deeper than at the start (``start_depth``: sinking further), or, from a start
    that was deeper already, once the index points are out of the environment (none
    deeper than ``held_tolerance``; None: this second rule is off): the rest of the cloud
    is then sunk because the index set cannot hold the object. Converging on instead (the
    plane_koala stand-in converged 1.1 cm deep) leaves the next outer iterations tens of
    elastic QPs to pull it out. The loop turns the second rule off where flagged steps
    are shortened (off the half-space): a shortened step would not free the index points.
    Returns the reason as a message, or None.
    """
    def interrupt(x: Iterate) -> str | None:
        depth = closest.deepest_penetration(x.rotations, x.positions)
        if depth <= limit:
            return None
        if depth > start_depth:
            return f"a cloud point sank {depth:.3g} m deep"
        if held_tolerance is None:
            return None
        if mpcc.index_penetration(x) > held_tolerance:
            return None  # the index points are still being pushed out
        return f"the index points are out but a cloud point is still {depth:.3g} m deep"

    return interrupt


def _chained(first: SQPResult, second: SQPResult) -> SQPResult:
    """``second``, counting the QPs, log and timings of ``first`` (a failed attempt of the same
    outer iteration) as well."""
    t1, t2 = first.timings, second.timings
    timings = Timings(t1.qp + t2.qp, t1.assembly + t2.assembly, t1.other + t2.other)
    return replace(second, iterations=first.iterations + second.iterations,
                   log=list(first.log) + list(second.log), timings=timings)


def _fresh_start(problem: TrajectoryProblem, cloud: np.ndarray, mpcc: InnerMPCC, n_parts: int):
    """The iterate (and workspace) of ``mpcc`` that the loop's first inner solve starts from:
    the interpolated poses, with each step's weight shared by its index points."""
    empty = _inner_problem(problem, cloud, [np.zeros(0, dtype=np.int64)] * problem.n_steps, n_parts,
                           mpcc.distance_gradient)
    empty_ws = empty.new_workspace()
    return mpcc.transfer(empty, empty_ws, empty.initial_iterate(empty_ws))


def _tight_restart_eps(opts: StocsOptions, solver: SQPSolver, mpcc: InnerMPCC, ws, sqp_res,
                       fails_check: Callable[[], bool]):
    """``(eps, certificate)`` of the tight restart (``StocsOptions.tight_restart``): the stage
    after the one a relaxed inner solve reached, or None when the rule does not apply; and
    the certificate it was decided on, if one was computed. The cheap conditions are tested
    first, the plan's check (``fails_check``) and the certificate's LP last."""
    if not opts.tight_restart or sqp_res.status is not Status.RELAXED or sqp_res.out_of_budget:
        return None, None
    # From 1e-2 the restart is a homotopy (1e-4, 1e-6); from 1e-4 it is a lone stage at
    # eps_min, measured on one case only (plate_plate seed 1: true contact, docs/true_contact.md).
    schedule = opts.sqp.scholtes.schedule(sqp_res.eps)
    if len(schedule) < 2:
        return None, None
    # Only a plan that touches where it pushes, within the penetration tolerance, on the
    # solver's own distances (the slacks s_phi, = phi at a converged stage): then which points
    # carry the load is right and what failed is the friction law. Forces across centimetres
    # (fractal_koala: 32 mm) are a wrong contact mode, and a restart from the interpolated
    # poses there ran into the bench's 300 s instead of failing in 18 s.
    L, z = mpcc.layout, sqp_res.iterate.values
    loaded = z[L.point(L.LAM_N)] > LOADED_FORCE_FRACTION * mpcc.force_scale
    if L.n_points and z[L.point(L.S_PHI)][loaded].max(initial=0.0) > opts.penetration_tolerance:
        return None, None
    # Only a plan that fails the check: every plan that passes is kept as it is.
    if not fails_check():
        return None, None
    # Only when the pairs that kept the looser solution from tightening are mostly sliding
    # ones: the loose stage planned a slip. Not for loaded gaps that cannot close (distance
    # pairs), nor for a consistent linearisation (a certificate of 0: the tightening crept,
    # as on plane_mustard seed 2 and box_ledge seed 4, and a restart does not help there).
    # The sums add elastics of rows in their own scalings (force / weight, work / (W L),
    # W L / dt): a heuristic share, not a like-for-like measure.
    cert = solver.infeasibility_certificate(mpcc, ws, sqp_res.iterate, schedule[1])
    if cert is None or not cert["friction"] > cert["distance"] + cert["equality"]:
        return None, cert
    return schedule[1], cert


def _ended_infeasible(sqp_res) -> bool:
    """The inner solve stopped at an infeasible linearisation: stalled, or out of budget
    while still in elastic mode."""
    if sqp_res.status is Status.INFEASIBLE:
        return True
    return (sqp_res.status is Status.ITERATION_LIMIT and bool(sqp_res.log)
            and sqp_res.log[-1].qp_mode == "elastic")


def _add_support_points(opts: StocsOptions, problem: TrajectoryProblem, mpcc: InnerMPCC, ws, it: Iterate,
                        closest: ClosestPoints, index_sets: list[np.ndarray]) -> list[np.ndarray]:
    mpcc.refresh_frames(ws, it)
    net_force, net_torque = mpcc.balance_residuals(ws, it)
    return support_points(
        closest, it.rotations, it.positions, index_sets, net_force, net_torque, problem.body.com,
        problem.friction, mpcc.force_scale, mpcc.length_scale, opts.oracle.d_max, opts.oracle.uniqueness,
        per_step=opts.support_points, tolerance=max(10 * opts.sqp.tolerance, 1e-6),
    )


def _result(problem, mpcc: InnerMPCC, ws, it: Iterate, contact_sets, n_parts: int, history, logs, closest,
            success, status, message, elapsed, cloud, n_given: int) -> StocsResult:
    """The plan of iterate ``it``; ``contact_sets`` are coded ``cloud index * n_parts + part``
    and ``cloud[n_given:]`` are the touch points and the mesh refinement's points."""
    index_sets = [c // n_parts for c in contact_sets]
    L = mpcc.layout
    mpcc.refresh_frames(ws, it)
    res = residuals(mpcc, ws, it, 0.0)
    pose_array = np.array([pin.SE3ToXYZQUAT(pin.SE3(R, x)) for R, x in zip(it.rotations, it.positions)])
    twists = np.concatenate([it.values[L.step(6)], it.values[L.step(9)]], axis=1)
    if L.n_robot:
        robot_local = mpcc.robot_forces(it)
        robot_forces = np.einsum("tij,tkj->tki", it.rotations, robot_local)
        robot_points = it.positions[:, None] + np.einsum("tij,kj->tki", it.rotations, problem.robot.points)
    else:
        robot_forces = robot_points = np.zeros((L.n_steps, 0, 3))
    world = mpcc.world_points(it)
    forces = mpcc.contact_forces(ws, it)
    per_step_pts = [world[L.point_step == t] for t in range(L.n_steps)]
    per_step_f = [forces[L.point_step == t] for t in range(L.n_steps)]
    result = StocsResult(
        success=success, status=status.value, message=message, pose_array=pose_array, twists=twists,
        robot_points=robot_points, robot_forces=robot_forces,
        contact_indices=[i.copy() for i in index_sets], contact_points=per_step_pts, contact_forces=per_step_f,
        index_history=history, iterations=logs,
        penetration=closest.deepest_penetration(it.rotations, it.positions, exact=True),
        complementarity=res.complementarity, balance_force=res.balance_force, balance_torque=res.balance_torque,
        time=elapsed,
    )
    if n_parts > 1:
        result.contact_parts = [c % n_parts for c in contact_sets]
    result.refined_points = cloud[n_given:].copy()
    return result
