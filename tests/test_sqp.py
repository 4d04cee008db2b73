"""SQP on box problems, checked by physics residuals recomputed outside the solver."""

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry.sdf import HalfSpace
from stocs_pin.mpcc import InnerMPCC
from stocs_pin.problem import Bounds, RigidObject, RobotContact, TrajectoryProblem
from stocs_pin.sqp import ScholtesOptions, SQPOptions, SQPSolver, Status
from stocs_pin.verify import Tolerances

SIDE = 0.05
MASS = 0.1
BODY = RigidObject(MASS, [SIDE / 2] * 3, np.eye(3) * MASS * 2 * SIDE**2 / 12, size=SIDE * np.sqrt(3))
CORNERS = np.array([[0, 0, 0], [SIDE, 0, 0], [0, SIDE, 0], [SIDE, SIDE, 0]], float)
UNIT_BOX = Bounds(position=np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]))
PUSHER = RobotContact(
    [[0.025, 0, 0.04], [0.02, 0, 0.025], [0.03, 0, 0.025], [0.025, 0, 0.01]], [[0, 1, 0]] * 4, 1.0
)


def box_problem(goal_xyz, robot=None, quasi_dynamic=True, n_steps=11):
    start = pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.0]))
    goal = pin.SE3(np.eye(3), np.asarray(goal_xyz, float))
    return TrajectoryProblem(HalfSpace(), BODY, robot, start, goal, n_steps=n_steps,
                             quasi_dynamic=quasi_dynamic, bounds=UNIT_BOX)


def hovering_box_problem():
    """A box pushed 20 cm that starts 2 cm above the plane (zero forces): the first
    linearisations are infeasible and need elastic QPs."""
    start = pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.02]))
    goal = pin.SE3(np.eye(3), np.array([0.5, 0.7, 0.0]))
    return TrajectoryProblem(HalfSpace(), BODY, PUSHER, start, goal, n_steps=11, bounds=UNIT_BOX,
                             start_tolerance=0.03)


def physics_residuals(mpcc, it, ws=None):
    """Newton-Euler residual per step from the solution's forces and its finite-differenced
    motion (not from the solver's own constraint functions)."""
    pb, L = mpcc.problem, mpcc.layout
    z = it.values
    p_world = it.positions[L.point_step] + np.einsum("nij,nj->ni", it.rotations[L.point_step], mpcc.points)
    _, normals = pb.environment.evaluate(p_world)
    if ws is None:  # the edges of the frames at it
        ws = mpcc.new_workspace()
        mpcc.refresh_frames(ws, it)
    forces = z[L.point(L.LAM_N)][:, None] * normals + np.einsum("nk,nkj->nj", z[L.point(L.LAM_F)], ws.edges)
    com = it.positions + np.einsum("tij,j->ti", it.rotations, pb.body.com)
    F = np.tile(pb.body.mass * pb.gravity, (L.n_steps, 1))
    M = np.zeros((L.n_steps, 3))
    np.add.at(F, L.point_step, forces)
    np.add.at(M, L.point_step, np.cross(p_world - com[L.point_step], forces))
    if L.n_robot:
        u = z[L.robot()]
        dirs = np.concatenate([pb.robot.normals[:, None], mpcc.robot_edges], axis=1)
        f_robot = np.einsum("tid,tjd->tji", it.rotations, np.einsum("tjk,jkd->tjd", u, dirs))
        c_world = it.positions[:, None] + np.einsum("tij,rj->tri", it.rotations, pb.robot.points)
        F += f_robot.sum(axis=1)
        M += np.cross(c_world - com[:, None], f_robot).sum(axis=1)
    if pb.quasi_dynamic:
        v = np.diff(it.positions, axis=0) / pb.dt
        w = np.array([pin.log3(it.rotations[t] @ it.rotations[t - 1].T) for t in range(1, L.n_steps)]) / pb.dt
        I_w = it.rotations[1:] @ pb.body.inertia @ np.swapaxes(it.rotations[1:], 1, 2)
        F[1:] -= pb.body.mass * v / pb.dt
        M[1:] -= np.einsum("tij,tj->ti", I_w, w) / pb.dt
    return np.abs(F).max(), np.abs(M).max(), forces


#: The inner-solver tests ask for complementarity 1e-6, below the 1e-4 default.
TIGHT = SQPOptions(scholtes=ScholtesOptions(eps_min=1e-6))


def complementarity_tolerance(mpcc, options=TIGHT) -> float:
    """What a converged solve guarantees for ``lam * phi``: eps_min plus the SQP's scaled
    row tolerance (stocs_pin.verify derives it from the options, as for a whole plan)."""
    return Tolerances.from_options(mpcc.problem, options).complementarity


def solve(pb, options=None):
    options = options or TIGHT
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    result = SQPSolver(options).solve(mpcc, mpcc.initial_iterate())
    return mpcc, result


def test_first_qp_step_gives_the_known_static_solution():
    """Quasi-static box at rest: the linearisation is exact, so one QP step from zero forces
    lands on the minimum-norm support lam_n = m g / 4 per corner."""
    mpcc, res = solve(box_problem([0.5, 0.5, 0.0], quasi_dynamic=False), SQPOptions(max_iterations=1))
    lam = res.iterate.values[mpcc.layout.point(mpcc.layout.LAM_N)]
    np.testing.assert_allclose(lam, MASS * 9.81 / 4, atol=1e-6)


def test_box_at_rest_quasi_static():
    mpcc, res = solve(box_problem([0.5, 0.5, 0.0], quasi_dynamic=False))
    assert res.status is Status.CONVERGED, res.message
    lam = res.iterate.values[mpcc.layout.point(mpcc.layout.LAM_N)]
    np.testing.assert_allclose(lam, MASS * 9.81 / 4, atol=1e-6)
    f_res, m_res, _ = physics_residuals(mpcc, res.iterate)
    assert f_res <= 1e-6 and m_res <= 1e-6
    assert res.residuals.complementarity <= 1e-6


def test_box_at_rest_quasi_dynamic():
    mpcc, res = solve(box_problem([0.5, 0.5, 0.0]))
    assert res.status is Status.CONVERGED, res.message
    L = mpcc.layout
    lam = res.iterate.values[L.point(L.LAM_N)].reshape(L.n_steps, 4)
    # Static balance at t = 0; the others carry the weight up to m v / dt of a motion
    # no larger than the Scholtes hover eps / lam_n.
    np.testing.assert_allclose(lam.sum(axis=1), MASS * 9.81, atol=1e-3)
    np.testing.assert_allclose(lam[0].sum(), MASS * 9.81, atol=1e-6)
    f_res, m_res, _ = physics_residuals(mpcc, res.iterate)
    assert f_res <= 1e-6 and m_res <= 1e-6
    assert np.abs(res.iterate.positions[:, 2]).max() <= 1e-4
    assert res.residuals.complementarity <= complementarity_tolerance(mpcc)


def test_box_push_slides_with_friction_on_the_cone_opposing_motion():
    pb = box_problem([0.5, 0.7, 0.0], robot=PUSHER)
    mpcc, res = solve(pb)
    assert res.status is Status.CONVERGED, res.message
    it, L = res.iterate, mpcc.layout
    assert np.abs(it.positions[-1] - pb.goal.translation).max() <= pb.goal_tolerance + 1e-9
    assert np.abs(it.positions[0] - pb.start.translation).max() <= pb.start_tolerance + 1e-9
    f_res, m_res, forces = physics_residuals(mpcc, it)
    assert f_res <= 1e-6 and m_res <= 1e-6
    # Independent complementarity: normal force x distance, per point.
    z = it.values
    p_world = it.positions[L.point_step] + np.einsum("nij,nj->ni", it.rotations[L.point_step], mpcc.points)
    phi = pb.environment.distance(p_world)
    assert phi.min() >= -1e-9
    lam_n = z[L.point(L.LAM_N)]
    assert np.max(lam_n * np.maximum(phi, 0)) <= complementarity_tolerance(mpcc)
    # Sliding steps: friction of loaded points lies on the cone boundary and opposes the
    # point's velocity (finite-differenced from the poses).
    moving = L.point_step >= 1
    velocity = np.zeros_like(p_world)
    prev = it.positions[L.point_step - 1] + np.einsum("nij,nj->ni", it.rotations[L.point_step - 1], mpcc.points)
    velocity[moving] = (p_world[moving] - prev[moving]) / pb.dt
    loaded = moving & (lam_n > 1e-3)
    assert loaded.sum() >= 8
    tangential = forces[loaded] - (forces[loaded] @ np.array([0, 0, 1.0]))[:, None] * np.array([0, 0, 1.0])
    np.testing.assert_allclose(np.abs(z[L.point(L.LAM_F)][loaded].sum(axis=1) - pb.friction * lam_n[loaded]), 0,
                               atol=1e-4)
    cosine = np.einsum("nj,nj->n", tangential, velocity[loaded]) / (
        np.linalg.norm(tangential, axis=1) * np.linalg.norm(velocity[loaded], axis=1))
    assert np.all(cosine <= -0.99)


def test_elastic_mode_is_left_and_convergence_is_fast_at_the_end():
    # The box starts 2 cm above the plane with zero forces: the first linearisations are
    # infeasible and need elastic QPs. Regression: the elastic step used to stick for the
    # whole solve and its quadratic penalty gave linear convergence (~7x per QP here).
    pb = hovering_box_problem()
    mpcc, res = solve(pb)
    assert res.status is Status.CONVERGED, res.message
    # Within the first stage of the homotopy (later stages start with a jump in eps).
    first = [g for g in res.log if g.eps == res.log[0].eps]
    modes = [g.qp_mode for g in first]
    assert "elastic" in modes and modes[-1] == "plain"
    # Faster than the linear ~7x per QP of a sticking elastic step: at least 10x per QP on
    # (geometric) average over the stage, which takes at most 6 QPs.
    viol = [g.violation for g in first]
    assert len(first) <= 6
    assert viol[-1] / viol[0] <= 0.1 ** (len(viol) - 1)
    assert viol[-1] <= 0.1 * viol[-2]  # and fast at the end
    assert res.log[-1].qp_mode == "plain" and res.eps == 1e-6
    f_res, m_res, _ = physics_residuals(mpcc, res.iterate)
    assert f_res <= 1e-6 and m_res <= 1e-6


def test_lifting_without_a_robot_is_reported_not_faked():
    pb = box_problem([0.5, 0.5, 0.1])
    mpcc, res = solve(pb, SQPOptions(max_iterations=8))
    assert res.status in (Status.INFEASIBLE, Status.ITERATION_LIMIT, Status.NUMERICAL_FAILURE)
    assert not res.converged
    assert res.message


def test_an_infeasible_stage_stops_when_the_violation_stalls():
    # Lifting a box without a robot is infeasible for every linearisation: with a large
    # budget the solver must stop on the stall test, not spend the budget.
    pb = box_problem([0.5, 0.5, 0.1])
    options = SQPOptions(max_iterations=60, stall_window=3, stall_decrease=0.05)
    mpcc, res = solve(pb, options)
    # The stall test itself must be what stopped it (not the budget, not another failure).
    assert res.status is Status.INFEASIBLE and res.message.startswith("stalled"), (res.status, res.message)
    assert res.iterations < 60
    elastic = [g.qp_mode == "elastic" for g in res.log]
    assert all(elastic[-3:])
    # The stopping merit is <= the last logged one (the last step was accepted).
    merits = [g.merit for g in res.log]
    assert merits[-1] > (1 - 0.05) * merits[-3]


def test_interrupt_shortens_the_flagged_step_and_hands_it_back():
    pb = hovering_box_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    seen = []

    def interrupt(it):
        seen.append(it.values.copy())
        return "low" if len(seen) == 2 else None

    start = mpcc.initial_iterate()
    res = SQPSolver(SQPOptions()).solve(mpcc, start, interrupt=interrupt)
    assert res.status is Status.INTERRUPTED and res.message == "low"
    # The 2nd step was flagged; its half (3rd call, not flagged) is what comes back.
    assert res.iterations == 2 and len(seen) == 3
    np.testing.assert_array_equal(res.iterate.values, seen[2])
    full, half, before = seen[1], seen[2], seen[0]
    np.testing.assert_allclose(half - before, 0.5 * (full - before), atol=1e-12)


def test_start_elastic_skips_the_plain_attempt_and_still_converges():
    pb = hovering_box_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    calls = []
    solver = SQPSolver(SQPOptions(scholtes=ScholtesOptions(eps_min=1e-6)))
    plain_qp = solver._solve_qp

    def counting(layout, H, A, b, C, l, u, last_resort=False):
        calls.append(last_resort)
        return plain_qp(layout, H, A, b, C, l, u, last_resort)

    solver._solve_qp = counting
    res = solver.solve(mpcc, mpcc.initial_iterate(), start_elastic=True)
    assert res.status is Status.CONVERGED, res.message
    assert res.log[0].qp_mode == "elastic" and calls[0] is True  # no plain QP first
    f_res, m_res, _ = physics_residuals(mpcc, res.iterate)
    assert f_res <= 1e-6 and m_res <= 1e-6


def test_options_are_validated():
    with pytest.raises(ValueError, match="eps_min"):
        ScholtesOptions(eps_initial=1e-6, eps_min=1e-4)
    with pytest.raises(ValueError, match="reduction"):
        ScholtesOptions(reduction=1.5)
    with pytest.raises(ValueError, match="max_iterations"):
        SQPOptions(max_iterations=0)
    with pytest.raises(ValueError, match="armijo"):
        SQPOptions(armijo=2.0)
    with pytest.raises(ValueError, match="stall_window"):
        SQPOptions(stall_window=0)
    with pytest.raises(ValueError, match="stall_decrease"):
        SQPOptions(stall_decrease=1.0)
    assert ScholtesOptions(eps_initial=1e-2, eps_min=1e-6, reduction=0.1).schedule() == pytest.approx(
        [1e-2, 1e-3, 1e-4, 1e-5, 1e-6])


def sunk_box_problem(depth):
    """The hovering box's push, but starting ``depth`` inside the plane (the plane is
    raised to z = depth); the start may move 3 cm."""
    start = pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.0]))
    goal = pin.SE3(np.eye(3), np.array([0.5, 0.7, depth]))
    return TrajectoryProblem(HalfSpace(offset=depth), BODY, PUSHER, start, goal, n_steps=11,
                             bounds=UNIT_BOX, start_tolerance=0.03)


def plain_attempts_while_sunk(monkeypatch, depth, retry_depth):
    """Solve the sunk box from start_elastic; return the result and the number of plain
    QPs tried during an elastic run while an index point was deeper than 1e-3 of the size."""
    import stocs_pin.sqp as sqp_module

    monkeypatch.setattr(sqp_module, "PLAIN_RETRY_DEPTH", retry_depth)
    pb = sunk_box_problem(depth)
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    solver = SQPSolver(SQPOptions())
    depths, calls = [], []
    linearize, solve_qp = mpcc.linearize, solver._solve_qp

    def recording_linearize(ws, it, eps):
        depths.append(-pb.environment.distance(mpcc.world_points(it)).min())
        calls.append([])
        return linearize(ws, it, eps)

    def recording_qp(layout, H, A, b, C, l, u, last_resort=False):
        calls[-1].append("elastic" if last_resort else "plain")
        return solve_qp(layout, H, A, b, C, l, u, last_resort)

    monkeypatch.setattr(mpcc, "linearize", recording_linearize)
    solver._solve_qp = recording_qp
    res = solver.solve(mpcc, mpcc.initial_iterate(), start_elastic=True)
    gate = 1e-3 * mpcc.length_scale
    sunk_retries = sum(
        1 for k in range(1, len(calls))
        if "elastic" in calls[k - 1] and "plain" in calls[k] and depths[k] > gate
    )
    return mpcc, res, sunk_retries


def test_plain_qp_is_not_retried_while_index_points_are_inside(monkeypatch):
    # 4 cm deep with 3 cm of start relaxation, the corners cannot get out: without the
    # gate the solver retries the plain QP 1 cm deep (infeasible: the closed contacts are
    # pinned); with it, it does not, and the solve still ends unconverged (honestly).
    _, ungated_res, ungated = plain_attempts_while_sunk(monkeypatch, 0.04, np.inf)
    _, gated_res, gated = plain_attempts_while_sunk(monkeypatch, 0.04, 1e-3)
    assert ungated >= 1 and gated == 0
    assert not ungated_res.converged and not gated_res.converged
    # 5 mm deep: one elastic QP lifts the corners out, and the plain QPs then converge.
    mpcc, res, gated = plain_attempts_while_sunk(monkeypatch, 0.005, 1e-3)
    assert res.status is Status.CONVERGED, res.message
    assert res.log[0].qp_mode == "elastic" and res.log[-1].qp_mode == "plain"
    f_res, m_res, _ = physics_residuals(mpcc, res.iterate)
    assert f_res <= 1e-6 and m_res <= 1e-6


def test_row_order_puts_each_steps_balance_rows_last_and_changes_no_solution(monkeypatch):
    """The QP rows come grouped by time step, each step's balance rows (its hubs: every force
    of the step is in them) after its other rows. The order only permutes rows, and the
    elimination of the slacks only substitutes them: the SQP takes the same QPs to the same
    solution with both, with the order alone, and with neither (rows in assembly order)."""
    import stocs_pin.sqp as sqp

    pb = box_problem([0.5, 0.7, 0.0], robot=PUSHER)
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    solver = SQPSolver(TIGHT)
    orders = []
    grouped = sqp._step_grouped_order

    def recording(B, column_steps, hub_rows=None):
        order = grouped(B, column_steps, hub_rows)
        orders.append((B.shape[0], order, column_steps, hub_rows))
        return order

    eliminate = sqp._eliminate_defined
    monkeypatch.setattr(sqp, "_eliminate_defined",  # the full QP, to read its row indices
                        lambda H, A, b, C, l, u, defined: eliminate(H, A, b, C, l, u, np.zeros_like(defined)))
    monkeypatch.setattr(sqp, "_step_grouped_order", recording)
    ordered = solver.solve(mpcc, mpcc.initial_iterate())
    m, order, column_steps, hubs = orders[0]
    assert np.array_equal(np.sort(order), np.arange(m))
    L = mpcc.layout
    n_in = mpcc.rows.n_in + L.size  # [C; A]: inequality rows, bound rows, then equalities
    assert np.array_equal(hubs, n_in + mpcc.rows["balance"].indices)
    position = np.empty(m, dtype=np.int64)
    position[order] = np.arange(m)
    # Within each step the six balance rows follow every other row of that step (rows of a
    # step: the bound rows of its variables, e.g. of its force variables).
    for t in range(L.n_steps):
        hub_pos = position[n_in + 6 * t + np.arange(6)]
        own = position[mpcc.rows.n_in + np.flatnonzero(column_steps == t)]
        assert hub_pos.min() > own.max()
        if t + 1 < L.n_steps:
            later = position[mpcc.rows.n_in + np.flatnonzero(column_steps == t + 1)]
            assert hub_pos.max() < later.min()
    monkeypatch.setattr(sqp, "_step_grouped_order", lambda B, *_: np.arange(B.shape[0]))
    plain = SQPSolver(TIGHT).solve(mpcc, mpcc.initial_iterate())
    monkeypatch.setattr(sqp, "_step_grouped_order", grouped)
    monkeypatch.setattr(sqp, "_eliminate_defined", eliminate)
    default = SQPSolver(TIGHT).solve(mpcc, mpcc.initial_iterate())
    starts = np.searchsorted(L.point_step, np.arange(L.n_steps))
    for other in (plain, default):
        assert ordered.status is other.status is Status.CONVERGED
        assert ordered.iterations == other.iterations
        # The same motion; forces agree to the QP tolerance (the split of a step's load
        # among the corners is not unique, so compare what the balance sees: each step's total).
        np.testing.assert_allclose(ordered.iterate.positions, other.iterate.positions, atol=1e-7)
        total = []
        for r in (ordered, other):
            mpcc.refresh_frames(r.workspace, r.iterate)
            total.append(np.add.reduceat(mpcc.contact_forces(r.workspace, r.iterate), starts))
        np.testing.assert_allclose(total[0], total[1], atol=1e-5 * MASS * 9.81)  # to the QP tolerance


def test_eliminating_defined_variables_gives_the_same_qp_solution():
    """A random QP whose last variables are each fixed by one equality row (as the slacks
    are): the reduced QP, expanded, has the full QP's solution, and maps the remaining rows."""
    import proxsuite
    import scipy.sparse as sp

    from stocs_pin.sqp import _eliminate_defined

    rng = np.random.default_rng(3)
    nx, ns, m_other, m_in = 12, 5, 3, 8
    n = nx + ns
    H = sp.diags(rng.uniform(0.5, 2.0, n)).tocsc()
    A_def = sp.hstack([sp.random(ns, nx, density=0.5, random_state=1), sp.diags(rng.uniform(1, 2, ns))]).tocsr()
    A_other = sp.hstack([sp.random(m_other, nx, density=0.5, random_state=2), sp.csr_matrix((m_other, ns))])
    A = sp.vstack([A_def[:2], A_other, A_def[2:]]).tocsr()  # kept rows between defining ones
    C = sp.vstack([sp.random(m_in, n, density=0.4, random_state=4), sp.identity(n)]).tocsr()
    x0 = rng.uniform(-0.5, 0.5, n)  # a feasible point, so the QP is feasible by construction
    b = A @ x0
    l = np.concatenate([C[:m_in] @ x0 - 0.05, np.full(n, -1.0)])
    u = np.concatenate([C[:m_in] @ x0 + 0.05, np.full(n, 1.0)])
    defined = np.r_[np.zeros(nx, bool), np.ones(ns, bool)]

    def solve(H, g, A, b, C, l, u):
        qp = proxsuite.proxqp.sparse.QP(H.shape[0], A.shape[0], C.shape[0])
        qp.settings.eps_abs = 1e-10
        qp.init(sp.csc_matrix(H), g, sp.csc_matrix(A), b, sp.csc_matrix(C), l, u)
        qp.solve()
        assert qp.results.info.status == proxsuite.proxqp.PROXQP_SOLVED
        return np.asarray(qp.results.x)

    full = solve(H, np.zeros(n), A, b, C, l, u)
    red = _eliminate_defined(H, A, b, C, l, u, defined)
    assert red.H.shape == (nx, nx) and red.A.shape[0] == m_other and red.C.shape[0] == C.shape[0]
    np.testing.assert_allclose(red.expand(solve(red.H, red.g, red.A, red.b, red.C, red.l, red.u)), full, atol=1e-7)
    # Row maps into the reduced [C; A]: inequality rows stay, kept equalities close up (the
    # first kept equality is full row 2, after two defining rows); steps follow the columns.
    n_in = C.shape[0]
    assert np.array_equal(red.map_rows(np.array([0, n_in + 2, n_in + 4])), [0, n_in, n_in + 2])
    with pytest.raises(ValueError, match="eliminated"):
        red.map_rows(np.array([n_in + 1]))  # a defining row
    assert np.array_equal(red.map_steps(np.arange(n) // 4), np.arange(nx) // 4)


def test_a_final_stage_past_its_budget_finishes_only_while_it_converges_fast():
    from stocs_pin.sqp import FINISH_EXTRA, FINISH_RATE, FINISH_WINDOW, _Run

    fast = [1e-3 * 0.3**k for k in range(FINISH_WINDOW + 1)]
    at_budget = _Run(budget=20, qp_layout=None, used=20)  # _finishing reads the counts only
    assert SQPSolver._finishing(fast, at_budget)
    # Too few QPs in the stage to judge its rate, one QP cutting less than FINISH_RATE, or
    # the extra QPs used up: the budget holds.
    assert not SQPSolver._finishing(fast[:FINISH_WINDOW], at_budget)
    slow = list(fast)
    slow[-1] = slow[-2] * (FINISH_RATE + 0.01)
    assert not SQPSolver._finishing(slow, at_budget)
    assert not SQPSolver._finishing(fast, _Run(budget=20, qp_layout=None, used=20 + FINISH_EXTRA))
