r"""Our SQP for the inner MPCC: proxsuite QPs, l1 merit, backtracking, Scholtes homotopy.

Each iteration linearises every constraint of :class:`~stocs_pin.mpcc.InnerMPCC` at the
current iterate (analytic sparse Jacobians, rows scaled to be dimensionless) and solves

.. math::
    \min_d \tfrac12 d^\top W d \quad\text{s.t.}\quad c_{eq} + J_{eq} d = 0,\;
    l \le c_{in} + J_{in} d \le u,\; d_{lo} \le d \le d_{hi}

with ``proxsuite.proxqp.sparse``, after eliminating the slacks, which their defining
equalities fix (:func:`_eliminate_defined`: the same QP in half the variables per point).
The problem is a pure feasibility problem (the paper's
objective is zero), so the positive-definite Hessian model ``W = rho diag(1/s_i^2)`` is a
proximal term on the variables' typical magnitudes ``s_i``: each QP returns the smallest
scaled step that satisfies the linearisation, a Gauss-Newton step on feasibility. Steps
are globalised by backtracking on the l1 norm of the scaled constraint violation (the l1
merit with zero objective).

When a linearisation is infeasible (proxsuite says so, or reaches its iteration cap), the
QP is re-solved in elastic form, as SNOPT's elastic mode does: free elastic variables on
the equality and complementarity rows with a large quadratic penalty; proxsuite's
closest-feasible mode is the last resort. The quadratic penalty leaves part of the
violation in the elastic variables even when the linearisation is consistent, so elastic
steps converge only linearly; the plain (Newton) QP is tried again as soon as the elastic
variables carry less than half of the violation and no index point is inside the
environment (``PLAIN_RETRY_DEPTH``), with exponential back-off after failed retries. A
stage whose elastic QPs stop reducing the merit is stopped as locally infeasible, so that
the STOCS loop can grow the index set instead.

Complementarity ``0 <= a _|_ b >= 0`` is relaxed to ``a b <= eps s_ab`` (Scholtes, eps
dimensionless, ``s_ab`` the pair's unit: :class:`ScholtesOptions`) and eps is driven down a
geometric schedule to ``eps_min``, each stage warm-started from the last, with polishing
(:meth:`SQPSolver.solve`): which of the points near a contact carry its load is chosen by an
LP at fixed motion, since the linearised complementarity cannot move load off a point and
open its gap in one step (:meth:`SQPSolver._shed_loads`). Outcomes other than CONVERGED
are labelled as such (``STALLED``
near a solution, ``RELAXED`` short of ``eps_min``): see :class:`Status`.
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import proxsuite
import scipy.sparse as sp
from scipy.optimize import linprog
from scipy.sparse.csgraph import reverse_cuthill_mckee

from .constraints import Complementarity
from .mpcc import INF, InnerMPCC, Iterate, MPCCWorkspace

log = logging.getLogger(__name__)

# A pair is pinned by polishing only if its smaller member (relative to its typical
# magnitude) is at most this fraction of the larger one.
POLISH_RATIO = 1e-2


class Status(enum.Enum):
    """Outcome of an inner solve."""

    CONVERGED = "converged"
    """Feasible to tolerance at the final relaxation ``eps_min``."""
    STALLED = "stalled"
    """The line search could not reduce a violation already within 10x the tolerance at
    ``eps_min``: near a solution, at the noise floor of the QPs, but *not* feasible to
    tolerance. Not a success by itself: the STOCS loop treats it as the end of the inner
    solve, and its plan is a success only if the independent check passes with the
    tolerances of a converged solve (:func:`stocs_pin.stocs.solve`)."""
    ITERATION_LIMIT = "iteration_limit"
    """The QP budget ran out before convergence."""
    INFEASIBLE = "infeasible"
    """The line search could not reduce the violation (locally infeasible problem)."""
    NUMERICAL_FAILURE = "numerical_failure"
    """NaN/inf in the problem data or a QP that proxsuite could not solve."""
    INTERRUPTED = "interrupted"
    """The caller's ``interrupt`` test stopped the solve after an accepted step."""
    RELAXED = "relaxed"
    """The homotopy stopped short of ``eps_min``: a tighter stage failed (infeasible, stalled
    progress or out of budget) after the stage at ``SQPResult.eps > eps_min`` had converged;
    the iterate is that stage's solution. Not a success by itself: the STOCS loop stops
    there (growing the index set does not tighten a relaxation), and the independent check
    with the tolerances of ``eps_min`` decides; unless the QP budget stopped the tighter
    stage (:attr:`SQPResult.out_of_budget`): the loop then resumes at ``SQPResult.eps``
    (the converged looser relaxation) with the next outer iteration's budget."""


@dataclass(frozen=True)
class ScholtesOptions:
    """Relaxation schedule ``eps_0 > eps_1 > ... >= eps_min`` of ``a b <= eps s_ab``.

    ``eps`` is **dimensionless**: each pair's row is ``a b <= eps s_ab`` with ``s_ab`` the
    pair's unit (:meth:`stocs_pin.constraints.Complementarity.pair_scale`): weight x object
    size ``W L`` for ``(lam_n, s_phi)``, weight x speed scale ``W L / dt`` for the sliding
    pairs. A normal force of a fraction ``f`` of the weight may thus act across a gap of at
    most ``eps L / f`` (plus the SQP tolerance's share); at ``eps_min = 1e-6`` that is
    ``1e-4 L`` for 1 % of the weight, 0.01 mm on a 10 cm object (the paper's ``1e-4`` N m
    was ``1e-3`` here for a 0.1 kg box 10 cm across). Polishing pins most pairs exactly.

    Attributes:
        eps_initial: first relaxation: loose, so the first stage finds the contact mode
            without the complementarity pinning it. Default 1e-2.
        eps_min: final relaxation. Default 1e-6.
        reduction: factor between stages, in (0, 1). Default 0.01 (stages 1e-2, 1e-4, 1e-6).
        stage_tolerance: scaled feasibility tolerance of the intermediate stages (looser
            than the final one, since they only warm-start the next). Default 1e-5.
        polish: after a converged intermediate stage with eps <= polish_below, move the
            load onto the points that can carry it in true contact, pin the unloaded ones
            (:meth:`SQPSolver._shed_loads`) and solve the rest at eps_min, skipping the
            remaining stages when that works. Default True.
        polish_below: largest eps at which polishing is tried. Default 1e-4: from 1e-2
            the jump to eps_min was infeasible on box_push (ambiguous pairs at 1e-2 cannot
            drop 1e4 times in one linearisation), a wasted QP per solve.
        shed_stages: start each intermediate tightening stage (1e-4) from the load-shed
            iterate, unloaded points pinned, and from the unshed one only if that fails
            (:meth:`SQPSolver._stage`). Default True.
        polish_iterations: polishing rounds (one QP each, :meth:`SQPSolver._polish`).
            Default 6: the built-in tasks needed 1-4 (with 3, ltool_rotate fails; 12 changes
            nothing on the 7 tasks of ``tools/check_constants.py``' shedding set). Past them,
            and past the QP budget (by up to FINISH_EXTRA), rounds go on while each of the
            last FINISH_WINDOW cut the violation by FINISH_RATE (fractal_sphere: rounds 4-6
            cut it 3x each, and true contact came at round 9).
        bisect_final: when the final stage (eps_min) fails, not for want of QPs, from the
            converged stage before it, try once at the geometric mean of the two (1e-5
            after 1e-4), warm-started from that stage's solution, then eps_min again. On
            plane_mustard seed 2 and plate_plate seed 1 the 1e-6 stage crept (4 plain QPs
            cut the violation by less than half) and the plan ended relaxed; with the
            intermediate stage both reach true contact (docs/true_contact.md). Default True.
        face_normal_pass: once the final stage has converged (or polishing has), take up to
            :data:`FACE_PASS_QPS` more QPs at eps_min with every friction frame about the
            normal of the contact's nearest mesh face (``MPCCWorkspace.face_normals``;
            beyond ``exact.FACE_BLEND`` outside the surface, the distance's own gradient)
            instead of the contact normal that the homotopy needs to converge (interpolated
            across smooth edges, rounded at convex creases): the plan's forces then lie in
            the cones of the mesh as it is, which is what ``verify`` checks. If the pass does
            not converge, the solve keeps its result and says so. Default True.
    """

    eps_initial: float = 1e-2
    eps_min: float = 1e-6
    reduction: float = 0.01
    stage_tolerance: float = 1e-5
    polish: bool = True
    polish_below: float = 1e-4
    polish_iterations: int = 6
    shed_stages: bool = True
    bisect_final: bool = True
    face_normal_pass: bool = True

    def __post_init__(self):
        if not (0 < self.eps_min <= self.eps_initial):
            raise ValueError(
                f"need 0 < eps_min <= eps_initial, got eps_min={self.eps_min}, eps_initial={self.eps_initial}"
            )
        if not (0 < self.reduction < 1):
            raise ValueError(f"reduction must be in (0, 1), got {self.reduction}")
        if not self.stage_tolerance > 0:
            raise ValueError(f"stage_tolerance must be > 0, got {self.stage_tolerance}")
        if not self.polish_below > 0:
            raise ValueError(f"polish_below must be > 0, got {self.polish_below}")
        if self.polish_iterations < 1:
            raise ValueError(f"polish_iterations must be >= 1, got {self.polish_iterations}")

    def schedule(self, start: float | None = None) -> list[float]:
        """The eps values, from ``start`` (default ``eps_initial``) down to ``eps_min``."""
        eps = self.eps_initial if start is None else max(start, self.eps_min)
        out = [eps]
        while out[-1] > self.eps_min * (1 + 1e-9):
            nxt = out[-1] * self.reduction
            # The last stage is eps_min exactly (1e-2 * 1e-2 * 1e-2 is not 1e-6 in floats).
            out.append(nxt if nxt > self.eps_min * (1 + 1e-9) else self.eps_min)
        return out


#: One stage at eps = 1e-3, no homotopy, no polishing: the relaxation the library used before
#: the scaled homotopy (the paper's ``lam phi <= 1e-4`` N m is 1.2e-3 here for its 0.1 kg box
#: 8.7 cm across). Forces of several % of the weight act across mm gaps with it, so a solve
#: using it must also set ``StocsOptions.loaded_gap_tolerance = inf`` and say why (tests of
#: other parts of the library on tasks the default homotopy does not solve yet).
PAPER_SCHOLTES = ScholtesOptions(eps_initial=1e-3, eps_min=1e-3)


#: After an elastic QP, the next iteration tries the plain QP again when the elastic
#: variables are below this fraction of the scaled violation.
ELASTIC_RETRY_RATIO = 0.5

#: During an elastic run, the plain QP is retried only when no index point is deeper
#: inside the environment than this fraction of the object's size (its length scale).
#: On plane_koala, retries with index points 1-5 mm deep all failed and those at most
#: 0.1 mm deep solved (the object is 0.25 m across). Held out (``tools/check_constants.py``
#: as of 2026-12-16, solving without the object mesh: the six mesh-environment tasks and
#: box_step, made after it was tuned): with the gate
#: 49 QPs / 15.6 s, without it 53 / 18.1 s, all solved.
PLAIN_RETRY_DEPTH = 1e-3

#: A tightening stage (warm-started from a converged looser one) is stopped when its last
#: ``SQPOptions.stall_window`` QPs reduced the l1 merit by less than this fraction: near a
#: solution the SQP converges superlinearly, and on box_pivot the stage at eps 1e-6 crept at
#: 4-8 % per QP for 14 QPs (3.2 s) without getting there. Held out
#: (``tools/check_constants.py --variants TIGHTENING``, 2026-12-17, the 14 mesh tasks):
#: 0.3, 0.5 and 0.7 all solve the 14 in the same 79 QPs, so the test does not fire there.
#: On plane_koala 0.2 lets the creeping 1e-4 stage run 43 QPs (123 s) and fail anyway.
TIGHTENING_DECREASE = 0.5

#: A point to which the load-shedding LP (:meth:`SQPSolver._shed_loads`) leaves at most this
#: fraction of the weight is unloaded and pinned. Chosen on box_pivot. Held out
#: (``tools/check_constants.py`` on box_push, box_step, ltool_rotate, blob_pivot, box_wall,
#: cylinder_wall, box_corner): 1e-3, 1e-4 and 1e-5 all solve the 7 with the same 46 QPs.
SHED_LOAD = 1e-4

#: Polishing stops when two rounds leave more than this fraction of the scaled violation:
#: rounds that succeed cut it 10-1000x each (box_push, box_step, box_corner, cylinder_wall)
#: or, after a rise, within two (plate_plate: 1.1e-2, 1.6e-2, 7.1e-4, then converged; a
#: round-by-round test stopped it there); on plane_mustard they crept at ~5 % per round.
POLISH_DECREASE = 0.5

#: l1 cost (per unit of force / weight) of changing a force in the load-shedding LP, against
#: gap costs ``phi / L`` of 1e-5 and more: it only breaks ties (touching points, robot forces).
#: Chosen on box_push (without it each step's robot force sat on one contact). Held out (the
#: 7 tasks of SHED_LOAD): 1e-8, 1e-7 and 1e-6 solve all 7 with the same 46 QPs.
SHED_CHANGE = 1e-7

#: Halvings of a step flagged by the caller's ``interrupt`` test before giving up on it.
INTERRUPT_HALVINGS = 8

#: The final stage (at eps_min) may run past the QP budget by up to FINISH_EXTRA QPs while
#: each of its last FINISH_WINDOW QPs cut the scaled violation by FINISH_RATE or more: a
#: stage converging at that rate reaches the tolerance in a few more QPs, and stopping it
#: leaves the looser relaxation, which fails the true-contact check. Chosen on box_ledge
#: (seed 3: 8 QPs at a rate of 0.21 per QP, stopped at 3.3e-7 by the budget of 20, true
#: contact in 2 more). Held out (tools/check_constants.py, the mesh tasks but box_ledge, and
#: Table II): it never fires there, so FINISH_EXTRA = 0 gives the same solves (docs/true_contact.md:
#: "When the QP budget ends a converging solve"). The same rule lets polishing rounds go on past
#: ``polish_iterations`` and the budget (:meth:`SQPSolver._polish`).
FINISH_EXTRA = 5
FINISH_WINDOW = 3
FINISH_RATE = 0.5

#: QPs the final pass about the mesh faces' normals may take
#: (:attr:`ScholtesOptions.face_normal_pass`), past the budget if need be. From converged
#: plans it took 0-5 per inner solve on the built-in and paper tasks in the sixth session
#: (docs/true_contact.md: "Friction cones about the mesh's faces"). Before its start was rebalanced and
#: its distance rows took the faces' normals, it crept linearly where it failed (box_ledge
#: seed 3: 20 QPs were not enough); box_ledge seeds 3, 5, 6 and plate_plate seed 3, not
#: used to set it, now pass within it.
FACE_PASS_QPS = 6


@dataclass(frozen=True)
class QPOptions:
    """Settings forwarded to ``proxsuite.proxqp.sparse.QP``.

    Attributes:
        eps_abs: absolute primal/dual tolerance. Default 1e-9.
        eps_rel: relative tolerance. Default 0.
        max_iter: proxsuite (outer) iteration cap of the plain QP. Feasible linearisations
            need up to ~40; an infeasible one often runs to the cap before proxsuite calls
            it infeasible, so the cap is the price of detecting infeasibility, and an
            unsolved plain QP falls back to the elastic one. Default 60.
        max_iter_elastic: cap of the elastic re-solve. Default 2000.
        eps_primal_infeasibility: proxsuite's primal infeasibility test threshold. 1e-2
            calls feasible, badly conditioned linearisations infeasible (the elastic step
            that then replaces the Newton step is biased: the SQP converges only linearly);
            1e-6 detects truly infeasible ones only at the iteration cap. On dumped sofa and
            plate QPs, 1e-4 detected every infeasible one within 11-18 proxsuite outer
            iterations, but it raised a false alarm on the box tests at eps = 1e-6; 1e-5
            detects some early and raised none. Held out (``tools/check_constants.py``):
            1e-4, 1e-5 and 1e-6 give the same 49 QPs on the mesh tasks and box_step (none
            of their QPs is infeasible enough to tell). Default 1e-5.
        iterative_refinement: proxsuite's ``nb_iterative_refinement`` (its default is
            10). One step reaches the same tolerance with the same iterations on our QPs
            and saves 12-20% of the solve time (sofa_pillow 9.3-10.2 s -> 8.0-8.3 s).
            Held out (``tools/check_constants.py``): the same 49 QPs in 15.6 s instead of
            18.4 s on the mesh tasks and box_step. Default 1.
    """

    eps_abs: float = 1e-9
    eps_rel: float = 0.0
    max_iter: int = 60
    max_iter_elastic: int = 2000
    eps_primal_infeasibility: float = 1e-5
    iterative_refinement: int = 1

    def __post_init__(self):
        if not self.eps_abs > 0 or self.eps_rel < 0:
            raise ValueError(f"QP tolerances must be positive, got eps_abs={self.eps_abs}, eps_rel={self.eps_rel}")
        if self.iterative_refinement < 1:
            raise ValueError(f"iterative_refinement must be >= 1, got {self.iterative_refinement}")
        if self.max_iter < 1 or self.max_iter_elastic < 1:
            raise ValueError(f"max_iter and max_iter_elastic must be >= 1, got {self.max_iter}, {self.max_iter_elastic}")


@dataclass(frozen=True)
class SQPOptions:
    """Settings of :class:`SQPSolver`.

    Attributes:
        max_iterations: total QP budget of one :meth:`SQPSolver.solve`. Default 60. (A
            final stage or polishing still converging fast when it runs out may take up to
            :data:`FINISH_EXTRA` more, and the face-normal pass up to :data:`FACE_PASS_QPS`.)
        tolerance: final feasibility tolerance on the largest scaled constraint violation
            (rows are divided by the weight m g, weight x object size, object size, ...).
            Default 1e-8.
        proximal_weight: ``rho`` of the Hessian model ``rho diag(1/s^2)``. Default 1.
        max_translation_step, max_rotation_step: trust region on each pose step, m and
            rad. Default 0.05 m and 0.5 rad.
        elastic_weight: quadratic penalty on the elastic variables of the scaled
            equality and complementarity rows (relative to the proximal weights ~1).
            Default 1e6.
        motion_weight: extra factor of the proximal weights of poses and twists, so that
            steps change forces before motion. Default 1e2.
        line_search_steps: backtracking halvings before giving up. Default 12.
        armijo: sufficient-decrease fraction of the l1 merit. Default 1e-4.
        stall_window, stall_decrease: stop a stage as locally infeasible when its
            linearisations are infeasible (elastic QPs) and the l1 merit fell by less than
            the fraction ``stall_decrease`` over the last ``stall_window`` QPs: the index
            set cannot be made feasible here, and the QPs are better spent after the
            oracle has grown it. 2% let plane_shoe creep at ~0.7% per QP for 50-QP stages
            (47 s); 10% hands such stages to the outer loop (11 s). Held out
            (``tools/check_constants.py``): 5%, 10% and 20% give the same 49 QPs on the
            mesh tasks and box_step, whose stages do not stall. Defaults 4 and 0.1.
        verbose: log one table row per iteration at INFO level.
        scholtes: the relaxation schedule.
        qp: proxsuite settings.
    """

    max_iterations: int = 60
    tolerance: float = 1e-8
    proximal_weight: float = 1.0
    max_translation_step: float = 0.05
    max_rotation_step: float = 0.5
    elastic_weight: float = 1e6
    motion_weight: float = 1e2
    line_search_steps: int = 12
    armijo: float = 1e-4
    stall_window: int = 4
    stall_decrease: float = 0.1
    verbose: bool = False
    scholtes: ScholtesOptions = field(default_factory=ScholtesOptions)
    qp: QPOptions = field(default_factory=QPOptions)

    def __post_init__(self):
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        for name in ("tolerance", "proximal_weight", "elastic_weight", "motion_weight", "max_translation_step", "max_rotation_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.line_search_steps < 1:
            raise ValueError(f"line_search_steps must be >= 1, got {self.line_search_steps}")
        if not 0 < self.armijo < 1:
            raise ValueError(f"armijo must be in (0, 1), got {self.armijo}")
        if self.stall_window < 1:
            raise ValueError(f"stall_window must be >= 1, got {self.stall_window}")
        if not 0 <= self.stall_decrease < 1:
            raise ValueError(f"stall_decrease must be in [0, 1), got {self.stall_decrease}")


@dataclass
class IterationLog:
    """One SQP iteration, as data."""

    iteration: int
    eps: float
    violation: float
    """Largest scaled violation before the step."""
    merit: float
    """l1 norm of the scaled violation before the step."""
    step_norm: float
    """Infinity norm of the scaled step."""
    alpha: float
    qp_status: str
    qp_iterations: int
    qp_time: float
    qp_mode: str = "plain"
    """"plain", or "elastic" when the linearisation was infeasible."""
    plain_status: str = ""
    """proxsuite's status of a plain QP tried before an elastic one ("" if none was: the
    plain one solved, or the elastic one was taken directly)."""
    plain_time: float = 0.0
    """Seconds that failed plain QP took (part of ``qp_time``)."""
    merit_after: float | None = None
    """l1 merit at the accepted point with this linearisation's frames, as the line search
    measured it (None if no step was accepted, or the step was shortened for the caller's
    ``interrupt``)."""
    merit_refreshed: float | None = None
    """The same point's l1 merit with the contact frames refreshed there, as the next
    iteration of the same stage starts (None if the stage returned first, or the merit
    there is not finite). ``merit_refreshed / merit_after`` is how
    much refreshing the frames changed the problem: 1 on planes, where the frames do not
    turn (``tools/trace_solve.py``)."""


@dataclass
class Residuals:
    """Unscaled constraint residuals of an iterate.

    Attributes:
        penetration: deepest penetration of the index points, ``max(0, -phi)``, m.
        complementarity: largest product ``a b`` over the complementarity pairs.
        balance_force, balance_torque: largest Newton-Euler residual, N and N m.
        equality: largest unscaled equality residual of any kind.
        inequality: largest violation of the inequality rows other than complementarity.
    """

    penetration: float
    complementarity: float
    balance_force: float
    balance_torque: float
    equality: float
    inequality: float


@dataclass
class Timings:
    qp: float = 0.0
    assembly: float = 0.0
    other: float = 0.0

    @property
    def total(self) -> float:
        return self.qp + self.assembly + self.other


@dataclass
class SQPResult:
    """What :meth:`SQPSolver.solve` returns."""

    status: Status
    iterate: Iterate
    iterations: int
    eps: float
    residuals: Residuals
    timings: Timings
    log: list[IterationLog]
    message: str = ""
    workspace: MPCCWorkspace | None = None
    """The workspace the solve used (frames refreshed at ``iterate``)."""
    out_of_budget: bool = False
    """A :attr:`Status.RELAXED` solve whose tighter stage (or polishing) was stopped by the
    QP budget, not by failing: resuming at ``eps`` with more QPs may still reach eps_min."""
    face_normal_pass: bool | None = None
    """Whether the final pass about the mesh faces' normals converged (then
    ``workspace.face_normals`` is left on, and the iterate's frames are the faces'); None if
    it did not run (off, or the solve did not converge at eps_min)."""

    @property
    def converged(self) -> bool:
        return self.status is Status.CONVERGED

    @property
    def ended_near_solution(self) -> bool:
        """Converged, or stalled within 10x the tolerance (:attr:`Status.STALLED`)."""
        return self.status in (Status.CONVERGED, Status.STALLED)


def residuals(mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate, eps: float) -> Residuals:
    """Unscaled residuals of ``it`` (see :class:`Residuals`), frames from ``ws``."""
    ceq, cin, lo, hi = mpcc.evaluate(ws, it, eps)
    bal = np.abs(ceq[mpcc.rows["balance"].slice].reshape(-1, 6))
    ca, cb = mpcc.complementarity_pairs()
    z = it.values
    comp = float(np.max(z[ca] * z[cb])) if len(ca) else 0.0
    rest = np.ones(len(cin), dtype=bool)
    rest[mpcc.rows.complementarity_rows] = False
    other = np.maximum(cin[rest] - hi[rest], lo[rest] - cin[rest])
    return Residuals(
        penetration=mpcc.index_penetration(it),
        complementarity=comp,
        balance_force=float(bal[:, :3].max()),
        balance_torque=float(bal[:, 3:].max()),
        equality=float(np.abs(ceq).max()) if len(ceq) else 0.0,
        inequality=float(max(0.0, other.max())) if len(other) else 0.0,
    )


def pairs_within(mpcc: InnerMPCC, it: Iterate, eps: float, tolerance: float) -> bool:
    """Whether every complementarity product meets its own row: ``a b <= (eps + tolerance)
    s_ab`` (the relaxed row ``a b <= eps s_ab``, whose scaled violation a converged solve
    keeps within the SQP ``tolerance``)."""
    a, b = mpcc.complementarity_pairs()
    if not len(a):
        return True
    z = it.values
    return bool(np.all(z[a] * z[b] <= (eps + tolerance) * Complementarity.pair_scale(mpcc)))


@dataclass(frozen=True, eq=False)
class _QPLayout:
    """What the QP step needs to know of an MPCC's structure (derived from it, read-only):
    the time step of each variable, the rows of ``[C; A]`` ordered last within their step
    (the balance rows: the inequality rows come first, then one bound row per variable,
    then the equalities), the variables each fixed by one equality row (the slacks,
    eliminated before proxsuite), and ``key``, a digest of the three for caches."""

    column_steps: np.ndarray
    hub_rows: np.ndarray
    defined: np.ndarray
    key: tuple[int, int, int]

    @classmethod
    def of(cls, mpcc: InnerMPCC) -> _QPLayout:
        n = mpcc.layout.size
        arrays = (np.searchsorted(mpcc.layout.step_base, np.arange(n), side="right") - 1,
                  mpcc.rows.n_in + n + mpcc.rows["balance"].indices, mpcc.slack_mask())
        for a in arrays:
            a.setflags(write=False)
        return cls(*arrays, tuple(hash(a.tobytes()) for a in arrays))


class SQPSolver:
    """SQP with Scholtes homotopy for :class:`~stocs_pin.mpcc.InnerMPCC` problems."""

    def __init__(self, options: SQPOptions | None = None):
        self.options = options or SQPOptions()
        self._orders: dict = {}  # row orders per sparsity pattern and layout (a cache only)

    # ------------------------------------------------------------------ merit
    def _violation(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate, eps: float) -> tuple[float, float]:
        """(l1, inf) norms of the scaled violation of all rows and variable bounds."""
        ceq, cin, lo, hi = mpcc.evaluate(ws, it, eps)
        es, ins = mpcc.row_scales(ws)
        zlo, zhi = mpcc.bounds(ws)
        z = it.values
        bound = np.maximum(0.0, np.maximum(zlo - z, z - zhi)) / mpcc.variable_scale()
        v = np.concatenate([np.abs(ceq) * es, np.maximum(0.0, np.maximum(cin - hi, lo - cin)) * ins, bound])
        if not np.all(np.isfinite(v)):
            return np.inf, np.inf
        return float(v.sum()), float(v.max()) if len(v) else 0.0

    # ------------------------------------------------------------------ QP
    def _row_order(self, B: sp.csr_matrix, layout: _QPLayout, reduced: _ReducedQP | None = None) -> np.ndarray:
        """Fill-reducing order of the constraint rows, cached per sparsity pattern.

        proxsuite 0.8 orders its KKT matrix with Eigen's AMD, which moves every node without
        a diagonal entry -- all constraint rows -- after the variables, in the order given;
        each change of the active set is then a rank-one update of the factor along the
        elimination tree, and those updates are most of proxsuite's time. So the rows come
        grouped by time step, each step's rows in reverse Cuthill-McKee order of their
        ``B B^T``, and the rows coupling two steps (backward Euler) last: the tree's paths
        then stay within one step and the few coupling rows. (All rows in one RCM order:
        equality rows first made the active block dense, nnz(L) 1.6M instead of ~20k on
        the box push; the step grouping halves the QP time again on dumped plane_koala and
        plate_plate QPs, same solutions.) Within a step, its balance rows (``hub_rows``),
        which hold every force of the step, come after the others: eliminated early, they
        would join all the step's point rows into one dense block (RCM reaches them first).
        Columns past ``layout.column_steps`` (elastic variables, one row each) do not couple
        rows. ``reduced``: ``B`` is the stacked rows of that eliminated QP (the steps and hub
        rows are mapped to its columns and rows).
        """
        key = (B.shape, B.nnz, hash(B.indptr.tobytes()), hash(B.indices.tobytes()), layout.key)
        if key not in self._orders:
            if len(self._orders) >= 8:  # plain and elastic, reduced and full, of the current layout
                self._orders.clear()
            steps, hubs = layout.column_steps, layout.hub_rows
            if reduced is not None:
                steps, hubs = reduced.map_steps(steps), reduced.map_rows(hubs)
            self._orders[key] = _step_grouped_order(B, steps, hubs)
        return self._orders[key]

    def _qp_rows(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate, eps: float):
        """The scaled rows of the QP linearised at ``it``: ``A d = b`` and ``l <= C d <= u``,
        where the last ``n`` rows of ``C`` are the step bounds (trust region, variable
        bounds, start / goal)."""
        opts = self.options
        ceq, Jeq, cin, Jin, lo, hi = mpcc.linearize(ws, it, eps)
        es, ins = mpcc.row_scales(ws)
        dlo, dhi = mpcc.step_bounds(ws, it, opts.max_translation_step, opts.max_rotation_step)
        A = (sp.diags(es) @ Jeq).tocsc()
        b = -es * ceq
        C = sp.vstack([sp.diags(ins) @ Jin, sp.identity(mpcc.layout.size)]).tocsc()
        l_all = np.concatenate([np.where(lo <= -INF, -INF, ins * (lo - cin)), dlo])
        u_all = np.concatenate([np.where(hi >= INF, INF, ins * (hi - cin)), dhi])
        return A, b, C, l_all, u_all

    def infeasibility_certificate(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate,
                                  eps: float) -> dict | None:
        """Which rows must give for one step from ``it`` at relaxation ``eps``: the l1
        phase-1 LP of the linearisation (minimise the sum of the elastic variables on the
        equality and complementarity rows, as :func:`_elastic` but with an l1 cost, whose
        solutions are sparse), subject to the step bounds. Returns the elastic sum per kind
        of row, each in its rows' scaling: ``"distance"`` (the pairs ``(lam_n, s_phi)``),
        ``"friction"`` (the sliding pairs ``(lam_f, s_slip)`` and ``(gamma, s_cone)``),
        ``"equality"``; all 0 when the linearisation is consistent; None when the LP fails.
        Refreshes the frames of ``ws`` at ``it``."""
        mpcc.refresh_frames(ws, it)
        A, b, C, l, u = self._qp_rows(mpcc, ws, it, eps)
        n, n_eq = A.shape[1], A.shape[0]
        # The last n rows of C are the step bounds: LP variable bounds here.
        n_in = C.shape[0] - n
        C, (l, u), (dlo, dhi) = C[:n_in], (l[:n_in], u[:n_in]), (l[n_in:], u[n_in:])
        comp = mpcc.rows.complementarity_rows
        n_c = len(comp)
        # Variables [d, e+ (n_eq), e- (n_eq), e_c (n_c)]: A d + e+ - e- = b, C_c d - e_c <= u_c.
        eye = sp.identity(n_eq, format="csr")
        A_eq = sp.hstack([A, eye, -eye, sp.csr_matrix((n_eq, n_c))]).tocsr()
        pick = sp.csr_matrix((-np.ones(n_c), (comp, np.arange(n_c))), shape=(n_in, n_c))
        C_x = sp.hstack([C, sp.csr_matrix((n_in, 2 * n_eq)), pick]).tocsr()
        upper, lower = u < INF, l > -INF
        bounds = np.vstack([np.column_stack([np.where(dlo <= -INF, -np.inf, dlo), np.where(dhi >= INF, np.inf, dhi)]),
                            np.column_stack([np.zeros(2 * n_eq + n_c), np.full(2 * n_eq + n_c, np.inf)])])
        res = linprog(np.concatenate([np.zeros(n), np.ones(2 * n_eq + n_c)]),
                      A_ub=sp.vstack([C_x[upper], -C_x[lower]]).tocsr(), b_ub=np.concatenate([u[upper], -l[lower]]),
                      A_eq=A_eq, b_eq=b, bounds=bounds, method="highs")
        if res.status != 0:
            return None
        x = np.asarray(res.x)
        e_c = x[n + 2 * n_eq:]
        distance = mpcc.distance_pair_mask()
        return {"distance": float(e_c[distance].sum()), "friction": float(e_c[~distance].sum()),
                "equality": float(x[n:n + 2 * n_eq].sum())}

    def _solve_qp(self, layout: _QPLayout, H, A, b, C, l, u, last_resort: bool = False):
        """Solve ``min 1/2 x'Hx s.t. Ax = b, l <= Cx <= u`` (``H`` diagonal); returns
        ``(result, seconds, solved)`` with ``result.x`` the step and ``result.info``
        proxsuite's. Duals are not used.

        The variables of ``layout.defined`` (the slacks: each is fixed by one equality row,
        ``s_phi = phi``, ``s_cone = mu lam_n - sum lam_f``, ``s_slip = ...``) are eliminated
        first (:func:`_eliminate_defined`): the QP proxsuite solves has half the variables
        per point and none of those equality rows, and the same solution. Where that QP
        reaches proxsuite's iteration cap, the full one is solved instead. With
        ``last_resort``, an unsolved QP is re-solved in proxsuite's closest-feasible mode.
        """
        t0 = time.perf_counter()
        n = H.shape[0]
        defined = np.zeros(n, dtype=bool)
        defined[:len(layout.defined)] = layout.defined
        x, info = self._proxsuite(_eliminate_defined(H, A, b, C, l, u, defined), layout, last_resort)
        if info.status == proxsuite.proxqp.PROXQP_MAX_ITER_REACHED and defined.any():
            # The substitution changes proxsuite's path: on plane_mustard's first polishing
            # QP the reduced QP stopped at the cap (60 outer iterations) 5e-3 from the
            # solution that the full QP reached in 141 inner iterations.
            x, info = self._proxsuite(_eliminate_defined(H, A, b, C, l, u, np.zeros(n, dtype=bool)), layout,
                                      last_resort)
        return _QPResult(x, info), time.perf_counter() - t0, info.status == proxsuite.proxqp.PROXQP_SOLVED

    def _proxsuite(self, red: _ReducedQP, layout: _QPLayout, last_resort: bool):
        """proxsuite on ``red`` (rows ordered by :meth:`_row_order`): ``(full step, info)``."""
        opts = self.options.qp
        B = sp.vstack([red.C, red.A]).tocsr()
        order = self._row_order(B, layout, red)
        B = B[order].tocsc()
        lo = np.concatenate([red.l, red.b])[order]
        hi = np.concatenate([red.u, red.b])[order]
        m = red.H.shape[0]
        no_eq = sp.csc_matrix((0, m))
        for elastic in ((False, True) if last_resort else (False,)):
            qp = proxsuite.proxqp.sparse.QP(m, 0, B.shape[0])
            qp.settings.eps_abs = opts.eps_abs
            qp.settings.eps_rel = opts.eps_rel
            qp.settings.max_iter = opts.max_iter_elastic if last_resort else opts.max_iter
            qp.settings.eps_primal_inf = opts.eps_primal_infeasibility
            qp.settings.nb_iterative_refinement = opts.iterative_refinement
            qp.settings.verbose = False
            # Closest-feasible ("elastic") mode costs several times more: fallback only.
            qp.settings.primal_infeasibility_solving = elastic
            qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
            qp.init(red.H, red.g, no_eq, np.zeros(0), B, lo, hi)
            qp.solve()
            if qp.results.info.status == proxsuite.proxqp.PROXQP_SOLVED:
                break
        return red.expand(np.asarray(qp.results.x)), qp.results.info

    # ------------------------------------------------------------------ main loop
    def solve(
        self,
        mpcc: InnerMPCC,
        iterate: Iterate,
        eps_start: float | None = None,
        max_iterations: int | None = None,
        interrupt: Callable[[Iterate], str | None] | None = None,
        shorten_interrupted: bool = True,
        start_elastic: bool = False,
        workspace: MPCCWorkspace | None = None,
    ) -> SQPResult:
        """Solve ``mpcc`` from ``iterate`` down the Scholtes schedule.

        After each converged intermediate stage with ``eps <= scholtes.polish_below`` the
        solver tries to *polish* (:meth:`_polish`): rounds of moving the load onto the points
        that can carry it in true contact (an LP at fixed motion, :meth:`_shed_loads`),
        pinning the unloaded ones and one SQP step at ``eps_min``; on success the remaining
        stages are skipped, else the schedule goes on from the unpolished iterate.

        Args:
            mpcc: the inner problem.
            iterate: starting point (not modified).
            eps_start: first relaxation (default ``scholtes.eps_initial``); a warm start
                near a solution can start at ``eps_min``.
            max_iterations: QP budget (default ``options.max_iterations``).
            interrupt: called with the iterate after every accepted step; a returned
                message stops the solve with :attr:`Status.INTERRUPTED` (the STOCS loop
                uses it to hand back an iterate whose non-index points sink deep).
            shorten_interrupted: halve a flagged step until ``interrupt`` accepts it
                (at most ``INTERRUPT_HALVINGS`` times, else no step) before handing the
                iterate back; otherwise the flagged step itself is handed back.
            start_elastic: solve the first QP in elastic mode without trying the plain
                one (for a start known to linearise infeasibly: proving that costs the
                plain QP its iteration cap).
            workspace: the workspace of ``mpcc`` to work in (default: a new one); the
                result's ``workspace`` is the one used (its ``face_normals`` left on when the
                face-normal pass converged: :attr:`SQPResult.face_normal_pass`).
        """
        opts = self.options
        budget = opts.max_iterations if max_iterations is None else int(max_iterations)
        schedule = opts.scholtes.schedule(eps_start)
        run = _Run(budget=budget, qp_layout=_QPLayout.of(mpcc), interrupt=interrupt, shorten=shorten_interrupted,
                   start_elastic=start_elastic)
        t_start = time.perf_counter()
        it = iterate.copy()
        ws = mpcc.new_workspace() if workspace is None else workspace
        ws.face_normals = False  # the homotopy works on the smoothed contact normals
        if opts.verbose:
            log.info("%4s %9s %10s %10s %9s %6s %8s %7s", "iter", "eps", "merit", "viol", "step",
                     "alpha", "qp_iter", "qp_ms")
        status, message, eps, polished = Status.ITERATION_LIMIT, "", schedule[0], False
        out_of_budget = False
        reached = None  # (eps, iterate) of the last converged stage
        bisect = opts.scholtes.bisect_final
        stage = -1
        while stage + 1 < len(schedule):
            stage += 1
            eps = schedule[stage]
            final = stage == len(schedule) - 1
            tol = opts.tolerance if final else max(opts.tolerance, opts.scholtes.stage_tolerance)
            status, message, it = self._stage(mpcc, ws, it, eps, tol, run, tightening=reached is not None,
                                              final=final)
            if status is Status.STALLED and not final:
                # Within 10x the stage tolerance: good enough to warm-start the next stage.
                status = Status.CONVERGED
            if (bisect and final and status is Status.INFEASIBLE and reached is not None
                    and run.used < run.budget):
                # The final stage failed from the converged one before it: try once halfway
                # (in log eps) from that stage's solution, then eps_min again.
                bisect = False
                schedule.insert(stage, float(np.sqrt(reached[0] * eps)))
                stage -= 1
                it = reached[1]
                continue
            if status in (Status.INFEASIBLE, Status.ITERATION_LIMIT) and reached is not None:
                # Keep the solution of the last converged relaxation rather than a failed
                # iterate of the tighter one.
                message = f"converged at eps {reached[0]:.0e}, not at eps {eps:.0e}: {message}"
                out_of_budget = status is Status.ITERATION_LIMIT
                status, (eps, it) = Status.RELAXED, reached
                break
            if status is not Status.CONVERGED:
                break
            reached = (eps, it)
            # Polishing jumps from an intermediate stage straight to eps_min; once the final
            # stage has converged there is nothing left to gain.
            if opts.scholtes.polish and not final and eps <= opts.scholtes.polish_below and run.budget > run.used:
                p_status, p_it = self._polish(mpcc, ws, it, schedule[-1], run)
                # Accepted only as a converged solve at eps_min (pinned members at 0 are the
                # variable bounds): no other tolerance than the final stage's.
                if p_status is Status.CONVERGED and pairs_within(mpcc, p_it, schedule[-1], opts.tolerance):
                    it, eps, polished = p_it, schedule[-1], True
                    break
                # A wrong guess (infeasible, or not converged in its budget): go on down the
                # schedule from the unpolished iterate.
        face_pass, face_qps = None, 0
        if opts.scholtes.face_normal_pass and status is Status.CONVERGED and eps == schedule[-1]:
            used = run.used
            it, face_pass = self._face_normal_pass(mpcc, ws, it, eps, run)
            face_qps = run.used - used
        t0 = time.perf_counter()
        mpcc.refresh_frames(ws, it)
        res = residuals(mpcc, ws, it, eps)
        run.timings.assembly += time.perf_counter() - t0
        timings = run.timings
        timings.other = max(0.0, time.perf_counter() - t_start - timings.qp - timings.assembly)
        if polished:
            message = "polished: pinned pairs exact, the others within eps_min"
            if face_pass and face_qps:
                message = (f"polished, then {face_qps} QP(s) about the mesh faces' normals: every pair "
                           f"within eps_min")
        if face_pass is False:
            message += (f"; the pass about the mesh faces' normals did not converge in "
                        f"{FACE_PASS_QPS} QPs (the frames stay the smoothed contact normals)")
        return SQPResult(status, it, run.used, eps, res, timings, run.history, message, ws, out_of_budget,
                         face_pass)

    def _face_normal_pass(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate, eps: float,
                          run: _Run) -> tuple[Iterate, bool]:
        """The final pass of :attr:`ScholtesOptions.face_normal_pass` from the converged
        ``it``: ``(iterate, True)`` with ``ws.face_normals`` left on if it converges, else
        ``(it, False)`` with the smoothed frames back. Primitives and faces away from smooth
        edges and convex creases have the same frames either way: no QP. Its QPs may go
        past the budget (at most FACE_PASS_QPS)."""
        ws.face_normals = True
        converged = False
        try:
            # Turning the frames moves each force off the balance; at fixed motion one LP
            # finds forces in the faces' pyramids that balance (box_ledge seed 6: the pass
            # failed in 6 QPs from the smoothed frames' forces, and converges in 2 from these).
            # Where the frames have not turned (primitives, faces away from rounded and
            # smooth edges) the plan stays as it is.
            start = it
            t0 = time.perf_counter()
            mpcc.refresh_frames(ws, it)
            if self._violation(mpcc, ws, it, eps)[1] > self.options.tolerance:
                rebalanced = self._shed_loads(mpcc, ws, it, rebalance=True)
                start = it if rebalanced is None else rebalanced[0]
            run.timings.assembly += time.perf_counter() - t0
            status, _, out = self._run_stage(mpcc, ws, start, eps, self.options.tolerance, run,
                                             limit=FACE_PASS_QPS, past_budget=True)
            converged = status is Status.CONVERGED
        finally:
            ws.face_normals = converged
        return (out, True) if converged else (it, False)

    @staticmethod
    def _polish_mask(mpcc: InnerMPCC, it: Iterate) -> np.ndarray:
        """Variables to fix at zero: the relatively smaller member of each clearly identified
        distance pair ``(lam_n, s_phi)``: no force where the gap is open, no gap where the
        force is on. The sliding pairs keep their relaxation at eps_min: on box_push,
        pinning them (at eps 1e-2 or 1e-4) made every polishing QP infeasible, pinning the
        distance pairs alone (at 1e-4) polished in 2 QPs."""
        a, b = mpcc.complementarity_pairs()
        L = mpcc.layout
        keep = mpcc.distance_pair_mask()
        a, b = a[keep], b[keep]
        scale = mpcc.variable_scale()
        z = it.values
        za, zb = z[a] / scale[a], z[b] / scale[b]
        # Only clearly identified pairs are pinned; ambiguous ones keep their relaxation.
        clear = np.minimum(za, zb) <= POLISH_RATIO * np.maximum(za, zb)
        a_smaller = za <= zb
        mask = np.zeros(L.size, dtype=bool)
        mask[a[clear & a_smaller]] = True
        mask[b[clear & ~a_smaller]] = True
        return mask

    def _stage(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate, eps: float, tol: float, run: _Run,
               tightening: bool, final: bool):
        """One stage of the schedule. An intermediate tightening stage (warm-started from a
        converged looser one) is first tried from the load-shed iterate with the unloaded
        points pinned (:meth:`_shed_loads`): the looser stage's forces across gaps would
        otherwise have to leave through the linearised products, which keep those gaps shut.
        If that attempt does not converge, the stage runs from ``it`` as it is. Returns
        ``(status, message, iterate)`` as :meth:`_run_stage`."""
        if tightening and not final and self.options.scholtes.shed_stages:
            shed = self._shed_loads(mpcc, ws, it)
            if shed is not None:
                start, ws.fixed_zero = shed
                try:
                    # Plain QPs only: every pinned stage that converged (on 12 built-in and
                    # paper tasks) did so without an elastic step, and every one whose first
                    # linearisation was infeasible failed after 2-8 elastic QPs.
                    out = self._run_stage(mpcc, ws, start, eps, tol, run, stall_plain=True, elastic=False)
                finally:
                    ws.fixed_zero = None
                # Pinned members are zero: a converged pinned stage is a solution of the stage
                # (a stalled one is good enough to warm-start the next, as in solve()).
                if out[0] in (Status.CONVERGED, Status.STALLED) or run.used >= run.budget:
                    return out
        return self._run_stage(mpcc, ws, it, eps, tol, run, stall_plain=tightening, finish=final)

    @staticmethod
    def _finishing(violations: list[float], run: _Run) -> bool:
        """Whether an out-of-budget final stage (or polishing past its rounds) may take one
        more QP: fewer than FINISH_EXTRA past the budget, and each of its last FINISH_WINDOW
        QPs or rounds (``violations`` holds the violation before each and the current one)
        cut the violation by FINISH_RATE or more."""
        if run.used >= run.budget + FINISH_EXTRA or len(violations) <= FINISH_WINDOW:
            return False
        recent = np.asarray(violations[-FINISH_WINDOW - 1:])
        return bool(np.all(recent[1:] <= FINISH_RATE * recent[:-1]))

    def _polish(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate, eps_min: float, run: _Run):
        """Polishing rounds from a converged stage: each round moves the load onto the points
        that can carry it with true contact (:meth:`_shed_loads`, else the clearly identified
        pairs of :meth:`_polish_mask`), pins the rest, and takes one SQP step at ``eps_min``
        (elastic if the linearisation is infeasible). The choice is remade every round, as
        the step closes some gaps and opens others; rounds stop when two do not halve the
        violation (:data:`POLISH_DECREASE`), and after ``polish_iterations`` rounds unless
        they are converging (:meth:`_finishing`). Returns ``(status, iterate)`` of the last
        round: CONVERGED means feasible at ``eps_min`` with the round's pins (which are
        complementary: the pinned members are zero)."""
        status, violations = Status.INFEASIBLE, []
        rounds = 0
        while True:
            # Past the rounds or the QP budget, a round is taken only while polishing converges
            # (:meth:`_finishing`: each of the last rounds cut the violation by half or more).
            overtime = rounds >= self.options.scholtes.polish_iterations or run.used >= run.budget
            if overtime and not self._finishing(violations, run):
                break
            rounds += 1
            shed = self._shed_loads(mpcc, ws, it)
            if shed is not None:
                it, ws.fixed_zero = shed
            else:
                ws.fixed_zero = self._polish_mask(mpcc, it)
            try:
                status, _, it = self._run_stage(mpcc, ws, it, eps_min, self.options.tolerance, run, limit=1,
                                                past_budget=overtime)
            finally:
                ws.fixed_zero = None
            if status is not Status.ITERATION_LIMIT:
                break
            violations.append(run.violation)  # of the returned iterate, with the round's pins
            if len(violations) >= 3 and violations[-1] > POLISH_DECREASE * violations[-3]:
                status = Status.INFEASIBLE  # creeping: a wrong choice of the supporting points
                break
        return status, it

    def _shed_loads(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate,
                    rebalance: bool = False) -> tuple[Iterate, np.ndarray] | None:
        """Move the contact load onto the points that touch, at fixed motion; pin the rest.

        A relaxed stage leaves forces spread over points at small gaps in inverse proportion
        to them (``lam phi ~ eps``). Which of them can carry the load with true contact is a
        combinatorial choice that the linearised complementarity cannot make: at
        ``(lam0, phi0) > 0`` its row ``phi0 dlam + lam0 dphi <= eps - lam0 phi0`` lets a
        point shed its force only if its gap does not open (box_pivot: three points 0, 24
        and 34 um under a pivot edge, non-collinear, so not all can close; the 1e-6 stage
        crept at 7 % per QP for 45 QPs). At the poses and twists of ``it`` the balance is
        linear in the forces, so one LP (HiGHS) chooses: the contact, robot and friction
        forces that keep each step's balance residual, the friction pyramids and the force
        bounds, minimising the sum of the complementarity products (the work across gaps,
        and with sliding friction the work along the slip).
        Points left without load are pinned at ``lam_n = lam_f = s_cone = 0`` and their
        complementarity rows drop (:class:`~stocs_pin.constraints.Complementarity`), so
        their gaps may open.

        With ``rebalance`` the forces also cancel each step's balance residual instead of
        keeping it (the start of the face-normal pass, whose frames have turned), and the
        result is returned even if no point is unloaded.

        Returns ``(iterate with the new forces and consistent slacks, mask of pinned
        variables)``, or None when no point is unloaded (without ``rebalance``) or the LP
        fails.
        """
        L = mpcc.layout
        if not L.n_points:
            return None
        pb = mpcc.problem
        z = it.values
        mpcc.refresh_frames(ws, it)
        ceq, Jeq, _, _, _, _ = mpcc.linearize(ws, it, self.options.scholtes.eps_min)
        es, _ = mpcc.row_scales(ws)
        k = L.n_edges
        lam_n, lam_f = L.point(L.LAM_N), L.point(L.LAM_F)
        robot = L.robot().reshape(-1, k + 1) if L.n_robot else np.zeros((0, k + 1), dtype=np.int64)
        cols = np.concatenate([lam_n, lam_f.ravel(), robot.ravel()])
        n, n_pts = len(cols), L.n_points
        force = mpcc.force_scale
        bal = mpcc.rows["balance"].slice
        # Balance rows restricted to the forces (x = forces / weight); their products with
        # the current forces are kept, so each step's balance residual is unchanged (or,
        # with ``rebalance``, cancelled: the balance is linear in the forces at fixed motion).
        A = (sp.diags(es[bal]) @ Jeq[bal][:, cols]).tocsc() * force
        b = A @ (z[cols] / force)
        if rebalance:
            b -= es[bal] * ceq[bal]
        # Pyramids: mu lam_n - sum lam_f >= 0 per point, mu_r u_n - sum u_f >= 0 per robot contact.
        rows_c = np.concatenate([np.repeat(np.arange(n_pts), k + 1),
                                 n_pts + np.repeat(np.arange(len(robot)), k + 1)])
        pt_cols = np.concatenate([np.arange(n_pts)[:, None], n_pts + np.arange(n_pts * k).reshape(n_pts, k)], axis=1)
        rb_cols = n_pts * (k + 1) + np.arange(robot.size).reshape(-1, k + 1)
        coef_pt = np.broadcast_to(np.concatenate([[pb.friction], -np.ones(k)]), (n_pts, k + 1))
        mu_r = pb.robot.friction if L.n_robot else 0.0
        coef_rb = np.broadcast_to(np.concatenate([[mu_r], -np.ones(k)]), (len(robot), k + 1))
        cone = sp.csc_matrix((np.concatenate([coef_pt.ravel(), coef_rb.ravel()]),
                              (rows_c, np.concatenate([pt_cols.ravel(), rb_cols.ravel()]))),
                             shape=(n_pts + len(robot), n))
        zlo, zhi = mpcc.bounds()
        upper = np.where(zhi[cols] >= INF, np.inf, zhi[cols] / force)
        bounds = np.column_stack([np.maximum(zlo[cols], 0.0) / force, upper])
        # The objective is the sum of the complementarity products, linear in the forces at
        # fixed motion: lam_n phi / (W L) for the distance pairs and, with sliding friction,
        # (sum_k lam_f_k s_slip_k + gamma s_cone) / (W v) with s_cone = mu lam_n - sum lam_f:
        # friction along the slip costs, friction opposing it saturates the pyramid
        # (maximal dissipation).
        gap = np.maximum(z[L.point(L.S_PHI)], 0.0) / mpcc.length_scale
        g = np.zeros(n)
        g[:n_pts] = gap
        if L.sliding:
            v = mpcc.speed_scale
            gamma = z[L.point(L.GAMMA)]
            g[:n_pts] += pb.friction * gamma / v
            g[n_pts:n_pts * (k + 1)] = ((z[L.point(L.S_SLIP)] - gamma[:, None]) / v).ravel()
        # Ties (points that touch, robot forces) are broken towards the current forces by a
        # small l1 cost on the change, x = x0 + p - m with p, m >= 0: without it a vertex of
        # the LP puts each step's robot force on one contact.
        x0 = z[cols] / force
        eye = sp.identity(n, format="csc")
        A_eq = sp.vstack([sp.hstack([A, sp.csc_matrix((A.shape[0], 2 * n))]), sp.hstack([eye, -eye, eye])]).tocsc()
        A_ub = sp.hstack([-cone, sp.csc_matrix((cone.shape[0], 2 * n))]).tocsc()
        cost = np.concatenate([g, np.full(2 * n, SHED_CHANGE)])
        all_bounds = np.vstack([bounds, np.column_stack([np.zeros(2 * n), np.full(2 * n, np.inf)])])
        res = linprog(cost, A_ub=A_ub, b_ub=np.zeros(cone.shape[0]), A_eq=A_eq, b_eq=np.concatenate([b, x0]),
                      bounds=all_bounds, method="highs")
        if res.status != 0:
            return None
        x = np.asarray(res.x)[:n]
        shed = (x[:n_pts] <= SHED_LOAD) & (gap > 0.0)
        if not shed.any() and not rebalance:
            return None
        x[:n_pts][shed] = 0.0
        x[n_pts:n_pts * (k + 1)].reshape(n_pts, k)[shed] = 0.0
        out = it.copy()
        out.values[cols] = force * np.maximum(x, 0.0)
        mpcc.reset_slacks(ws, out, np.arange(n_pts))
        mask = np.zeros(L.size, dtype=bool)
        mask[lam_n[shed]] = True
        mask[lam_f[shed].ravel()] = True
        mask[L.point(L.S_CONE)[shed]] = True
        return out, mask

    def _run_stage(self, mpcc: InnerMPCC, ws: MPCCWorkspace, it: Iterate, eps: float, tol: float, run: _Run,
                   limit: int | None = None, elastic: bool = True, stall_plain: bool = False,
                   finish: bool = False, past_budget: bool = False):
        """SQP iterations at fixed eps until the scaled violation is <= tol.

        With ``stall_plain`` (a tightening stage, warm-started from a converged looser one)
        the stall test also stops runs of plain QPs: a relaxation the SQP cannot reach in a
        few QPs it does not reach in many (:data:`TIGHTENING_DECREASE`), and the caller keeps
        the looser solution. With ``finish`` (the final stage) a stage that is converging
        when the budget runs out may finish (:data:`FINISH_EXTRA`); ``past_budget`` lets the
        call take QPs past the budget (a polishing round that its caller found converging,
        and the face-normal pass; both pass a ``limit``).

        Returns ``(status, message, iterate)``; ``run`` accumulates counts and timings.
        """
        opts = self.options
        timings = run.timings
        weights = opts.proximal_weight / mpcc.variable_scale() ** 2
        # Slacks are fixed by their defining equalities: weighing them in the step norm
        # would reward spreading force over cancelling pyramid edges and hovering.
        weights[mpcc.slack_mask()] *= 1e-3
        # Prefer changing forces over changing the motion: otherwise the smallest step
        # trades support force for a slow "sinking" velocity in the m v / dt term.
        weights[mpcc.motion_mask()] *= opts.motion_weight
        n = mpcc.layout.size
        qp_layout = run.qp_layout
        used_here = 0
        go_elastic = elastic and run.start_elastic and run.used == 0
        merits: list[float] = []  # l1 merit before each QP of this stage
        violations: list[float] = []  # largest scaled violation before each QP of this stage
        elastic_run = 0  # consecutive elastic QPs
        previous = None  # the last QP's log entry, if its step was accepted (and not shortened)
        retry_wait, retry_backoff = 0, 1  # elastic QPs to wait before the next plain attempt
        while True:
            t0 = time.perf_counter()
            mpcc.refresh_frames(ws, it)
            merit0, viol0 = self._violation(mpcc, ws, it, eps)
            if previous is not None and np.isfinite(merit0):
                previous.merit_refreshed = float(merit0)
            run.violation = viol0
            timings.assembly += time.perf_counter() - t0
            if not np.isfinite(merit0):
                return Status.NUMERICAL_FAILURE, "non-finite constraint values", it
            if viol0 <= tol:
                return Status.CONVERGED, "", it
            violations.append(viol0)
            if run.used >= run.budget and not past_budget and not (finish and self._finishing(violations, run)):
                extra = f" (and {run.used - run.budget} more to finish)" if run.used > run.budget else ""
                return Status.ITERATION_LIMIT, f"QP budget of {run.budget} used{extra}", it
            if limit is not None and used_here >= limit:
                return Status.ITERATION_LIMIT, f"limit of {limit} QP(s) for this call used", it
            merits.append(merit0)
            w = opts.stall_window
            if elastic_run >= w and merit0 > (1.0 - opts.stall_decrease) * merits[-1 - w]:
                return Status.INFEASIBLE, (f"stalled: {w} infeasible linearisations reduced the violation by less "
                                           f"than {opts.stall_decrease:.0%}"), it
            if stall_plain and len(merits) > w and merit0 > (1.0 - TIGHTENING_DECREASE) * merits[-1 - w]:
                return Status.INFEASIBLE, (f"stalled: {w} QPs reduced the violation by less than "
                                           f"{TIGHTENING_DECREASE:.0%}"), it
            t0 = time.perf_counter()
            A, b, C, l_all, u_all = self._qp_rows(mpcc, ws, it, eps)
            timings.assembly += time.perf_counter() - t0
            if not (np.all(np.isfinite(A.data)) and np.all(np.isfinite(C.data)) and np.all(np.isfinite(b))):
                return Status.NUMERICAL_FAILURE, "non-finite Jacobian", it
            qp_time, solved = 0.0, False
            if elastic_run and not go_elastic:
                # While an index point is still inside the environment, the linearised
                # complementarity pins the closed contacts and the plain QP that lifts it is
                # infeasible (plane_koala: every such retry failed, at 4-5 s each).
                go_elastic = mpcc.index_penetration(it) > PLAIN_RETRY_DEPTH * mpcc.length_scale
            tried_plain = not go_elastic
            plain_status, plain_time = "", 0.0
            if tried_plain:
                results, qp_time, solved = self._solve_qp(qp_layout, sp.diags(weights).tocsc(), A, b, C, l_all, u_all)
                if solved:
                    retry_backoff = 1
                else:
                    plain_status, plain_time = str(results.info.status).rsplit(".", 1)[-1], qp_time
                    if elastic_run:
                        # A failed retry during an elastic run: wait twice as long next time.
                        retry_wait, retry_backoff = retry_backoff, 2 * retry_backoff
            qp_mode = "plain"
            if not solved and not elastic:
                run.used += 1
                timings.qp += qp_time
                return Status.INFEASIBLE, "infeasible linearisation", it
            if not solved:
                qp_mode = "elastic"
                # Infeasible linearisation: elastic variables e (free, quadratic penalty) on
                # the equality and complementarity rows make it feasible, as SNOPT's elastic
                # mode does; proxsuite's closest-feasible mode is the last resort.
                H, A, C = _elastic(weights, A, C, mpcc.rows.complementarity_rows, opts.elastic_weight)
                results, more, _ = self._solve_qp(qp_layout, H, A, b, C, l_all, u_all, last_resort=True)
                qp_time += more
                # The quadratic penalty leaves part of the violation in e even when the
                # linearisation is consistent, so elastic steps converge only linearly:
                # try the plain (Newton) QP again once e carries less than half of the
                # violation. Proving a QP infeasible costs proxsuite its iteration cap, so
                # failed retries back off exponentially.
                e = np.asarray(results.x)[n:]
                e_max = float(np.max(np.abs(e))) if e.size else 0.0
                retry_wait = max(0, retry_wait - (0 if tried_plain else 1))
                go_elastic = retry_wait > 0 or e_max > max(opts.tolerance, ELASTIC_RETRY_RATIO * viol0)
            else:
                go_elastic = False
            elastic_run = elastic_run + 1 if qp_mode == "elastic" else 0
            timings.qp += qp_time
            run.used += 1
            used_here += 1
            qp_status = results.info.status
            d = np.asarray(results.x)[:n]
            if qp_status not in (
                proxsuite.proxqp.PROXQP_SOLVED,
                proxsuite.proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE,
                proxsuite.proxqp.PROXQP_MAX_ITER_REACHED,
            ) or not np.all(np.isfinite(d)):
                if qp_status == proxsuite.proxqp.PROXQP_PRIMAL_INFEASIBLE and np.all(np.isfinite(d)):
                    # Even the elastic QP is infeasible: its hard rows (bounds, trust region,
                    # start/goal) conflict at this iterate.
                    return Status.INFEASIBLE, "elastic QP infeasible (bounds, trust region or start/goal)", it
                return Status.NUMERICAL_FAILURE, f"QP failed with status {qp_status}", it
            # Backtracking on the l1 merit.
            t0 = time.perf_counter()
            alpha, accepted = 1.0, False
            for _ in range(opts.line_search_steps):
                trial = mpcc.retract(it, d, alpha)
                merit, _ = self._violation(mpcc, ws, trial, eps)
                if merit <= (1.0 - opts.armijo * alpha) * merit0:
                    accepted = True
                    break
                alpha *= 0.5
            reason = None
            if accepted and run.interrupt is not None:
                reason = run.interrupt(trial)
                if reason and run.shorten:
                    # Shorten the step until the caller's test passes (a merit decrease
                    # still required), then hand the iterate back; no step if none does.
                    a = 0.5 * alpha
                    trial, alpha = it, 0.0
                    for _ in range(INTERRUPT_HALVINGS):
                        t2 = mpcc.retract(it, d, a)
                        if run.interrupt(t2) is None and self._violation(mpcc, ws, t2, eps)[0] <= merit0:
                            trial, alpha = t2, a
                            break
                        a *= 0.5
            timings.other += time.perf_counter() - t0
            entry = IterationLog(
                run.used, eps, viol0, merit0, float(np.max(np.abs(d) / mpcc.variable_scale())),
                alpha if accepted else 0.0, str(qp_status).rsplit(".", 1)[-1],
                int(results.info.iter), qp_time, qp_mode, plain_status, plain_time,
                float(merit) if accepted and not (reason and run.shorten) else None,  # shortened: not measured
            )
            run.history.append(entry)
            previous = entry if entry.merit_after is not None else None
            if opts.verbose:
                log.info("%4d %9.1e %10.3e %10.3e %9.2e %6.3f %8d %7.1f", entry.iteration, eps, merit0,
                         viol0, entry.step_norm, entry.alpha, entry.qp_iterations, 1e3 * qp_time)
            if not accepted:
                if viol0 <= 10.0 * tol:
                    # At the noise floor of the QP's own tolerance no step can help; but the
                    # tolerance is not met, so this is not "converged".
                    return Status.STALLED, f"stalled within 10x the tolerance ({viol0:.1e} > {tol:.1e})", it
                return Status.INFEASIBLE, "line search failed to reduce the violation", it
            it = trial
            if reason:
                return Status.INTERRUPTED, reason, it


def _rcm(B: sp.csr_matrix) -> np.ndarray:
    """Reverse Cuthill-McKee order of the rows of ``B`` (of the pattern of ``B B^T``)."""
    pattern = B.copy()
    pattern.data = np.ones_like(pattern.data)
    return reverse_cuthill_mckee((pattern @ pattern.T).tocsr(), symmetric_mode=True)


def _step_grouped_order(B: sp.csr_matrix, column_steps: np.ndarray, hub_rows: np.ndarray | None = None) -> np.ndarray:
    """Rows of each time step (RCM within the step, the step's ``hub_rows`` after the
    others), then the rows spanning several steps.

    ``column_steps[j]`` is the step of variable ``j``; later columns are ignored. Without
    step information (an empty array) this is the plain RCM order of all rows.
    """
    m = B.shape[0]
    if len(column_steps) == 0:
        return _rcm(B)
    coo = B.tocoo()
    own = coo.col < len(column_steps)
    rows, steps = coo.row[own], column_steps[coo.col[own]]
    first = np.full(m, np.iinfo(np.int64).max)
    last = np.full(m, -1)
    np.minimum.at(first, rows, steps)
    np.maximum.at(last, rows, steps)
    single = first == last
    hub = np.zeros(m, dtype=bool)
    if hub_rows is not None:
        hub[hub_rows] = True
    parts = []
    for t in np.unique(first[single]):  # a handful of time steps
        block = np.flatnonzero(single & (first == t) & ~hub)
        parts.append(block[_rcm(B[block])])
        parts.append(np.flatnonzero(single & (first == t) & hub))
    parts.append(np.flatnonzero(~single))  # coupling rows (and any row without a step)
    return np.concatenate(parts)


def _elastic(weights, A, C, comp_rows: np.ndarray, penalty: float):
    """Append free elastic variables to the equality rows and to the complementarity rows
    ``comp_rows`` of ``C`` (which only have upper bounds: ``a b - e <= eps``)."""
    n_eq, n_in = A.shape[0], C.shape[0]
    n_comp = len(comp_rows)
    n_el = n_eq + n_comp
    A_el = sp.hstack([A, sp.identity(n_eq), sp.csc_matrix((n_eq, n_comp))]).tocsc()
    pick = sp.csc_matrix((-np.ones(n_comp), (np.asarray(comp_rows), np.arange(n_comp))), shape=(n_in, n_comp))
    C_el = sp.hstack([C, sp.csc_matrix((n_in, n_eq)), pick]).tocsc()
    H = sp.diags(np.concatenate([weights, np.full(n_el, penalty)])).tocsc()
    return H, A_el, C_el


@dataclass
class _QPResult:
    """What the SQP reads of a QP solve: the step ``x`` (all variables) and proxsuite's ``info``."""

    x: np.ndarray
    info: object


@dataclass
class _ReducedQP:
    """The QP with the defined variables eliminated (:func:`_eliminate_defined`)."""

    H: sp.csc_matrix
    g: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    C: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
    kept: np.ndarray  # columns of the full QP kept, in order
    kept_eq: np.ndarray  # equality rows of the full QP kept, in order
    defined: np.ndarray  # eliminated columns
    offset: np.ndarray  # x_defined = offset - G x_kept
    G: sp.csr_matrix

    def expand(self, x_kept: np.ndarray) -> np.ndarray:
        """The full step from the reduced one."""
        x = np.empty(len(self.kept) + len(self.defined))
        x[self.kept] = x_kept
        x[self.defined] = self.offset - self.G @ x_kept
        return x

    def map_steps(self, column_steps: np.ndarray) -> np.ndarray:
        """``column_steps`` (per full column, a prefix of them) for the kept columns."""
        own = self.kept[self.kept < len(column_steps)]
        return column_steps[own]

    def map_rows(self, rows: np.ndarray) -> np.ndarray:
        """Indices into the full ``[C; A]`` of kept rows, as indices into the reduced one."""
        n_in = self.C.shape[0]
        rows = np.asarray(rows, dtype=np.int64)
        eq = rows >= n_in
        if not np.all(np.isin(rows[eq] - n_in, self.kept_eq)):
            raise ValueError("a row to map is an eliminated equality row")
        out = rows.copy()
        out[eq] = n_in + np.searchsorted(self.kept_eq, rows[eq] - n_in)
        return out


def _eliminate_defined(H, A, b, C, l, u, defined: np.ndarray) -> _ReducedQP:
    """Eliminate the ``defined`` variables from ``min 1/2 x'Hx s.t. Ax = b, l <= Cx <= u``.

    Each defined variable ``s_j`` must have its own equality row ``a_j s_j + A_jx x = b_j``
    (the only equality row it is in, and no other defined variable in it); then ``s = o - G x``
    with ``G = A_sx / a``, ``o = b_s / a``, and the QP in ``x`` alone is
    ``min 1/2 x'(H_x + G'H_s G)x - (G'H_s o)'x``, ``A_o x - A_os G x = b_o - A_os o``,
    ``l - C_s o <= (C_x - C_s G) x <= u - C_s o``: the same solution, exactly. ``H`` must be
    diagonal. Defined variables without such a row are kept.
    """
    n = H.shape[0]
    A = sp.csr_matrix(A)
    C = sp.csr_matrix(C)
    defined = np.asarray(defined, dtype=bool).copy()
    Acsc = A.tocsc()
    col_nnz = np.diff(Acsc.indptr)
    defined &= col_nnz == 1  # in exactly one equality row
    cols = np.flatnonzero(defined)
    sub = Acsc[:, cols].tocoo()
    row_of = np.empty(len(cols), dtype=np.int64)
    coef = np.empty(len(cols))
    row_of[sub.col], coef[sub.col] = sub.row, sub.data
    # A row may define one variable only (else the substitution would couple them).
    counts = np.bincount(row_of, minlength=A.shape[0])
    ok = (counts[row_of] == 1) & (coef != 0.0)
    cols, row_of, coef = cols[ok], row_of[ok], coef[ok]
    defined = np.zeros(n, dtype=bool)
    defined[cols] = True
    kept = np.flatnonzero(~defined)
    kept_eq = np.setdiff1d(np.arange(A.shape[0]), row_of)
    G = (sp.diags(1.0 / coef) @ A[row_of][:, kept]).tocsr()
    offset = b[row_of] / coef
    w = H.diagonal()
    Ao = A[kept_eq]
    A_os = Ao[:, cols]
    C_s = C[:, cols]
    Hs = sp.diags(w[cols])
    H_red = (sp.diags(w[kept]) + G.T @ Hs @ G).tocsc()
    g_red = -(G.T @ (w[cols] * offset))
    shift = C_s @ offset
    return _ReducedQP(
        H=H_red, g=np.asarray(g_red).ravel(),
        A=(Ao[:, kept] - A_os @ G).tocsc(), b=b[kept_eq] - A_os @ offset,
        C=(C[:, kept] - C_s @ G).tocsc(),
        l=np.where(l <= -INF, -INF, l - shift), u=np.where(u >= INF, INF, u - shift),  # "no bound" stays
        kept=kept, kept_eq=kept_eq, defined=cols, offset=offset, G=G,
    )


@dataclass
class _Run:
    """Counters shared by the stages of one solve."""

    budget: int
    qp_layout: _QPLayout  # of the solve's MPCC (every stage and polishing round shares it)
    interrupt: Callable | None = None
    shorten: bool = True
    start_elastic: bool = False
    used: int = 0
    timings: Timings = field(default_factory=Timings)
    history: list = field(default_factory=list)
    violation: float = np.inf
    """Largest scaled violation of the last iterate a stage evaluated (the one it returned)."""
