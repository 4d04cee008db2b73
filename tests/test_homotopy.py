"""The scaled Scholtes homotopy: per-row eps, schedule, polishing, STALLED, true contact.

Every physical claim is recomputed here from the iterate or the result (forces, poses,
the environment's distances), never read from the solver's residuals.
"""

import numpy as np
import pinocchio as pin
import proxsuite
import pytest

from stocs_pin.constraints import Complementarity
from stocs_pin.geometry.sdf import HalfSpace
from stocs_pin.mpcc import INF, InnerMPCC
from stocs_pin.problem import Bounds, RigidObject, RobotContact, TrajectoryProblem
from stocs_pin.sqp import SHED_LOAD, ScholtesOptions, SQPOptions, SQPSolver, Status, _elastic, pairs_within
from stocs_pin.stocs import solve, stocs_options_for
from stocs_pin.tasks import load_builtin
from stocs_pin.verify import LOADED_GAP_TOLERANCE, Tolerances

SIDE = 0.05
MASS = 0.3  # not 0.1 kg with a 0.1 m size: W L = 1 would hide a missing scale
BODY = RigidObject(MASS, [SIDE / 2] * 3, np.eye(3) * MASS * 2 * SIDE**2 / 12, size=SIDE * np.sqrt(3))
CORNERS = np.array([[0, 0, 0], [SIDE, 0, 0], [0, SIDE, 0], [SIDE, SIDE, 0]], float)
PUSHER = RobotContact(
    [[0.025, 0, 0.04], [0.02, 0, 0.025], [0.03, 0, 0.025], [0.025, 0, 0.01]], [[0, 1, 0]] * 4, 1.0
)
DT = 0.05


def push_problem():
    start = pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.0]))
    goal = pin.SE3(np.eye(3), np.array([0.5, 0.6, 0.0]))
    return TrajectoryProblem(HalfSpace(), BODY, PUSHER, start, goal, n_steps=6, dt=DT,
                             bounds=Bounds(position=np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])))


@pytest.fixture(scope="module")
def push():
    pb = push_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    res = SQPSolver(SQPOptions()).solve(mpcc, mpcc.initial_iterate())
    return pb, mpcc, res


def test_default_schedule_is_a_real_homotopy():
    s = ScholtesOptions()
    assert s.schedule() == pytest.approx([1e-2, 1e-4, 1e-6])
    assert s.polish
    assert ScholtesOptions(eps_initial=1e-2, eps_min=1e-6, reduction=0.1).schedule() == pytest.approx(
        [1e-2, 1e-3, 1e-4, 1e-5, 1e-6])
    assert ScholtesOptions(eps_initial=1e-2, eps_min=3e-6, reduction=0.1).schedule()[-1] == 3e-6
    with pytest.raises(ValueError, match="polish_below"):
        ScholtesOptions(polish_below=0.0)
    with pytest.raises(ValueError, match="polish_iterations"):
        ScholtesOptions(polish_iterations=0)


def test_each_complementarity_row_has_eps_in_its_own_units():
    """Upper bounds ``eps W L`` for (lam_n, s_phi) and ``eps W L / dt`` for the sliding
    pairs, computed here from the problem's mass, size and dt (not the model's scales)."""
    pb = push_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    ws = mpcc.new_workspace()
    it = mpcc.initial_iterate(ws)
    eps = 3e-5
    _, cin, lo, hi = mpcc.evaluate(ws, it, eps)
    rows = mpcc.rows["complementarity"].slice
    a, b = mpcc.complementarity_pairs()
    L = mpcc.layout
    W = MASS * 9.81
    size = SIDE * np.sqrt(3)
    n_normal = L.n_points
    n_sliding = L.n_points * (pb.friction_edges + 1)
    assert len(a) == n_normal + n_sliding
    is_normal = np.isin(a, L.point(L.LAM_N))
    assert is_normal.sum() == n_normal
    np.testing.assert_allclose(hi[rows][is_normal], eps * W * size, rtol=1e-12)
    np.testing.assert_allclose(hi[rows][~is_normal], eps * W * size / DT, rtol=1e-12)
    np.testing.assert_allclose(cin[rows], it.values[a] * it.values[b], rtol=1e-12)
    # The rows are divided by their unit, so the SQP's tolerance is relative as well.
    _, in_scale = mpcc.row_scales(ws)
    np.testing.assert_allclose(in_scale[rows] * hi[rows], eps, rtol=1e-12)


def test_converged_products_meet_their_own_rows(push):
    """Converged at eps_min, every pair ``a b <= (eps_min + tol) s_ab`` with ``s_ab``
    recomputed from the problem; the distance pairs also independently, from the
    environment's distance at the solution's world points."""
    pb, mpcc, res = push
    assert res.status is Status.CONVERGED, res.message
    opts = SQPOptions()
    assert res.eps == opts.scholtes.eps_min
    L, z = mpcc.layout, res.iterate.values
    W, size = MASS * 9.81, SIDE * np.sqrt(3)
    a, b = mpcc.complementarity_pairs()
    is_normal = np.isin(a, L.point(L.LAM_N))
    unit = np.where(is_normal, W * size, W * size / DT)
    assert np.all(z[a] * z[b] <= (opts.scholtes.eps_min + opts.tolerance) * unit)
    phi = pb.environment.distance(mpcc.world_points(res.iterate))
    lam_n = z[L.point(L.LAM_N)]
    assert phi.min() >= -1e-9
    assert np.max(lam_n * phi) <= Tolerances.from_options(pb, opts).complementarity
    # True contact: no force above 1 % of the weight across a gap wider than 0.05 mm.
    loaded = lam_n > 0.01 * W
    assert loaded.sum() >= 4
    assert phi[loaded].max() <= LOADED_GAP_TOLERANCE


def test_stages_are_warm_started_down_the_schedule(push, monkeypatch):
    _, _, res = push
    eps_seen = [g.eps for g in res.log]
    assert eps_seen[0] == pytest.approx(1e-2)  # the loose start
    assert all(e2 <= e1 for e1, e2 in zip(eps_seen, eps_seen[1:]))
    assert {-4.0, -6.0} <= set(np.round(np.log10(eps_seen))) <= {-2.0, -4.0, -6.0}
    # Each stage starts where the previous one ended (polishing, load shedding and the
    # face-normal pass off: stages only).
    stages = []
    run_stage = SQPSolver._run_stage

    def recording(self, mpcc, ws, it, eps, tol, run, **kw):
        out = run_stage(self, mpcc, ws, it, eps, tol, run, **kw)
        stages.append((eps, it.values.copy(), out[2].values.copy()))
        return out

    monkeypatch.setattr(SQPSolver, "_run_stage", recording)
    pb = push_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    out = SQPSolver(SQPOptions(scholtes=ScholtesOptions(polish=False, shed_stages=False,
                                                         face_normal_pass=False))).solve(
        mpcc, mpcc.initial_iterate())
    assert out.status is Status.CONVERGED, out.message
    assert [e for e, _, _ in stages] == pytest.approx([1e-2, 1e-4, 1e-6])
    for (_, _, end), (_, start, _) in zip(stages, stages[1:]):
        np.testing.assert_array_equal(start, end)


def test_a_tightening_stage_starts_from_the_shed_loads(monkeypatch):
    """With ``shed_stages`` the 1e-4 stage starts from the 1e-2 solution with its forces
    moved by the load-shedding LP and the unloaded points pinned at zero; a converged pinned
    stage leaves those points unloaded (to round-off)."""
    stages = []
    run_stage = SQPSolver._run_stage

    def recording(self, mpcc, ws, it, eps, tol, run, **kw):
        pinned = None if ws.fixed_zero is None else ws.fixed_zero.copy()
        out = run_stage(self, mpcc, ws, it, eps, tol, run, **kw)
        stages.append((eps, it.values.copy(), out[2].values.copy(), pinned, out[0]))
        return out

    monkeypatch.setattr(SQPSolver, "_run_stage", recording)
    task = load_builtin("box_pivot")
    solve(task.problem, task.points, stocs_options_for(task, mesh_refinement=0.0))
    first, second = stages[0], stages[1]
    assert first[0] == pytest.approx(1e-2) and second[0] == pytest.approx(1e-4)
    assert second[3] is not None and second[3].any()  # a pinned attempt
    assert not np.array_equal(second[1], first[2])  # from the shed forces, not the 1e-2 end
    if second[4] is Status.CONVERGED:
        assert np.abs(second[2][second[3]]).max() <= 1e-12 * task.problem.weight


def test_polishing_moves_the_load_onto_touching_points(push):
    pb, mpcc, res = push
    assert res.message.startswith("polished")
    L, z = mpcc.layout, res.iterate.values
    phi = pb.environment.distance(mpcc.world_points(res.iterate))
    lam_n = z[L.point(L.LAM_N)]
    W = MASS * 9.81
    loaded = lam_n > 0.01 * W
    # Each loaded corner's product is within its row at eps_min: a gap of at most
    # (eps_min + tol) W L / lam_n, here below a micrometre.
    bound = (1e-6 + SQPOptions().tolerance) * W * BODY.size / lam_n[loaded]
    assert np.all(phi[loaded] <= bound * (1 + 1e-6))
    assert phi[loaded].max() <= 1e-6


def test_load_shedding_keeps_balance_and_cones_and_unloads_the_gaps(monkeypatch):
    """The load-shedding LP on box_pivot's 1e-2 solution (points up to mm off the floor under
    a tipping cube carrying force): recomputed here, each step's balance residual is
    unchanged, every force lies in its pyramid, the unloaded points are exactly zero and
    pinned, and the sum of the complementarity products does not grow."""
    seen = []
    shed_loads = SQPSolver._shed_loads

    def capture(self, mpcc, ws, it, **kw):
        seen.append((mpcc, ws, it.copy()))
        return shed_loads(self, mpcc, ws, it, **kw)

    monkeypatch.setattr(SQPSolver, "_shed_loads", capture)
    task = load_builtin("box_pivot")
    solve(task.problem, task.points, stocs_options_for(task, mesh_refinement=0.0))
    mpcc, ws, it = seen[0]
    ws.fixed_zero = None
    out, mask = shed_loads(SQPSolver(), mpcc, ws, it)
    L, pb = mpcc.layout, mpcc.problem
    W = pb.body.mass * 9.81
    for a, b in zip(mpcc.balance_residuals(ws, it), mpcc.balance_residuals(ws, out)):
        np.testing.assert_allclose(b, a, atol=1e-9 * W)
    z0, z1 = it.values, out.values
    lam_n, lam_f = z1[L.point(L.LAM_N)], z1[L.point(L.LAM_F)]
    pinned = mask[L.point(L.LAM_N)]
    assert lam_n.min() >= -1e-12 and lam_f.min() >= -1e-12
    assert np.all(pb.friction * lam_n - lam_f.sum(axis=1) >= -1e-9 * W)
    u = z1[L.robot()]
    assert np.all(pb.robot.friction * u[..., 0] - u[..., 1:].sum(axis=-1) >= -1e-9 * W)
    phi = z0[L.point(L.S_PHI)]
    assert pinned.any() and np.all(lam_n[pinned] == 0.0) and np.all(lam_f[pinned] == 0.0)
    assert np.all(phi[pinned] > 0.0)
    assert np.all(mask[L.point(L.S_CONE)] == pinned)
    # The slack of each pyramid is reset to its definition.
    np.testing.assert_allclose(z1[L.point(L.S_CONE)], np.maximum(pb.friction * lam_n - lam_f.sum(axis=1), 0.0),
                               atol=1e-12)
    # The LP's objective, the sum of the complementarity products in their units (the gaps,
    # slip slacks and gammas fixed by the motion, the pyramid slacks recomputed), does not
    # grow; zeroing the loads the LP left below SHED_LOAD can add at most ~SHED_LOAD each.
    a, b = mpcc.complementarity_pairs()
    unit = Complementarity.pair_scale(mpcc)
    products = lambda z: float(np.sum(z[a] * z[b] / unit))  # noqa: E731
    assert products(z1) <= products(z0) + SHED_LOAD * pinned.sum()
    # Before, forces of more than 1 % of the weight acted across gaps wider than 0.05 mm.
    assert np.any((z0[L.point(L.LAM_N)] > 0.01 * W) & (phi > 5e-5))


def test_rebalancing_puts_the_forces_in_turned_pyramids_that_balance(push, monkeypatch):
    """The start of the face-normal pass: ``_shed_loads(rebalance=True)`` at fixed motion,
    with every contact frame turned by 0.1 rad (as a rounded edge's normal turns into its
    face's), finds forces in the turned pyramids that cancel the balance residual the turn
    left; recomputed here with the turned frames: balanced, in the pyramids, non-negative,
    the motion unchanged."""
    from stocs_pin.mpcc import helper_axes, pyramid_edges

    pb, mpcc, res = push
    refresh = mpcc.refresh_frames
    c, s = np.cos(0.1), np.sin(0.1)
    turn = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about x: the push is along y

    def turned(ws, it):
        refresh(ws, it)
        ws.normals = ws.normals @ turn.T
        ws.helper_axis = helper_axes(ws.normals, ws.helper_axis)
        ws.edges = pyramid_edges(ws.normals, pb.friction_edges, ws.helper_axis)

    monkeypatch.setattr(mpcc, "refresh_frames", turned)
    ws, it = mpcc.new_workspace(), res.iterate
    turned(ws, it)
    W = pb.body.mass * 9.81
    before = np.abs(np.concatenate(mpcc.balance_residuals(ws, it), axis=1)).max()
    assert before > 1e-3 * W  # the turn moved the forces off the balance
    out, _ = SQPSolver()._shed_loads(mpcc, ws, it, rebalance=True)
    for residual in mpcc.balance_residuals(ws, out):
        np.testing.assert_allclose(residual, 0.0, atol=1e-8 * W)
    L = mpcc.layout
    z = out.values
    lam_n, lam_f = z[L.point(L.LAM_N)], z[L.point(L.LAM_F)]
    assert lam_n.min() >= -1e-12 and lam_f.min() >= -1e-12
    assert np.all(pb.friction * lam_n - lam_f.sum(axis=1) >= -1e-9 * W)
    motion = mpcc.motion_mask()
    np.testing.assert_array_equal(z[motion], it.values[motion])


def test_a_pinned_pair_drops_its_complementarity_row(push):
    """A pair with a member pinned at 0 is exact; its linearised row would forbid the other
    member to move away from its current value (a force being removed could not let its
    gap open), so its upper bound is dropped; the other rows keep eps s_ab."""
    _, mpcc, res = push
    ws = mpcc.new_workspace()
    mpcc.refresh_frames(ws, res.iterate)
    a, _ = mpcc.complementarity_pairs()
    _, _, _, hi_free = mpcc.evaluate(ws, res.iterate, 1e-6)
    ws.fixed_zero = np.zeros(mpcc.layout.size, dtype=bool)
    ws.fixed_zero[a[0]] = True
    _, _, _, hi = mpcc.evaluate(ws, res.iterate, 1e-6)
    rows = mpcc.rows.complementarity_rows
    assert hi[rows[0]] >= INF and hi_free[rows[0]] < INF
    np.testing.assert_array_equal(hi[rows[1:]], hi_free[rows[1:]])


def test_pairs_within_compares_with_the_rows_own_eps(push):
    _, mpcc, res = push
    eps, tol = 1e-6, 1e-8
    it = res.iterate.copy()
    a, b = mpcc.complementarity_pairs()
    unit = Complementarity.pair_scale(mpcc)
    it.values[b] = 1.0
    it.values[a] = (eps + tol) * unit * (1 - 1e-9)
    assert pairs_within(mpcc, it, eps, tol)
    j = len(a) - 1  # a sliding pair: its unit is W L / dt, not W L
    it.values[a[j]] = (eps + tol) * unit[j] * (1 + 1e-6)
    assert not pairs_within(mpcc, it, eps, tol)
    it.values[a[j]] = (eps + tol) * MASS * 9.81 * SIDE * np.sqrt(3)  # W L: within W L / dt
    assert pairs_within(mpcc, it, eps, tol)


def test_a_wrong_polishing_guess_is_rejected_and_the_schedule_goes_on(monkeypatch):
    """Pinning every normal force at zero leaves nothing to carry the weight: the polished
    problem is infeasible, polishing is rejected, and the homotopy still converges."""
    def no_support(self, mpcc, ws, it, **kw):
        mask = np.zeros(mpcc.layout.size, dtype=bool)
        mask[mpcc.layout.point(mpcc.layout.LAM_N)] = True
        return it, mask

    monkeypatch.setattr(SQPSolver, "_shed_loads", no_support)
    pb = push_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    res = SQPSolver(SQPOptions()).solve(mpcc, mpcc.initial_iterate())
    assert res.status is Status.CONVERGED, res.message
    assert not res.message.startswith("polished")
    assert res.eps == 1e-6 and res.log[-1].eps == pytest.approx(1e-6)
    lam_n = res.iterate.values[mpcc.layout.point(mpcc.layout.LAM_N)]
    assert lam_n.sum() > MASS * 9.81  # the rejected zero forces were not kept


def stalling_solve(push, monkeypatch, tolerance_factor):
    """Re-solve the converged push at eps_min with a tolerance ``viol / factor`` and a line
    search that cannot move (every trial step returns the current iterate)."""
    pb, mpcc, res = push
    solver = SQPSolver(SQPOptions())
    ws = mpcc.new_workspace()
    mpcc.refresh_frames(ws, res.iterate)
    _, viol = solver._violation(mpcc, ws, res.iterate, 1e-6)
    assert viol > 0
    monkeypatch.setattr(mpcc, "retract", lambda it, d, alpha: it.copy())
    solver = SQPSolver(SQPOptions(tolerance=viol / tolerance_factor, max_iterations=3))
    return solver.solve(mpcc, res.iterate, eps_start=1e-6)


def test_a_line_search_stalled_near_a_solution_is_its_own_status(push, monkeypatch):
    out = stalling_solve(push, monkeypatch, 3.0)  # violation within 10x the tolerance
    assert out.status is Status.STALLED and not out.converged and out.ended_near_solution
    assert out.message.startswith("stalled within 10x")
    far = stalling_solve(push, monkeypatch, 30.0)  # 30x the tolerance: not near
    assert far.status is Status.INFEASIBLE and not far.ended_near_solution


def test_stocs_calls_a_stalled_plan_a_success_only_if_the_check_passes(monkeypatch):
    import stocs_pin.verify as verify_module

    original = SQPSolver.solve

    def stalled(self, *args, **kwargs):
        res = original(self, *args, **kwargs)
        if res.status is Status.CONVERGED:
            res.status, res.message = Status.STALLED, "stalled within 10x the tolerance (test)"
        return res

    monkeypatch.setattr(SQPSolver, "solve", stalled)
    task = load_builtin("box_push")
    result = solve(task.problem, task.points, stocs_options_for(task))
    assert result.status == "stalled" and result.success
    assert result.verification["failures"] == []
    assert "check passed" in result.message
    # The same stalled plan, with a check that fails: not a success.
    check = verify_module.check

    def strict(*args, **kwargs):
        return verify_module.with_tolerances(check(*args, **kwargs), balance_force=0.0)

    monkeypatch.setattr(verify_module, "check", strict)
    result = solve(task.problem, task.points, stocs_options_for(task))
    assert not result.success and result.status == verify_module.CHECK_FAILED
    assert result.message.startswith("stalled") and "balance_force" in result.message
    assert "(the solver: inner solve stalled within 10x the tolerance (test))" in result.message


def test_builtin_plan_has_no_force_across_a_gap():
    """box_push end to end: recomputed from the result's world forces, the contact points
    rebuilt from the poses and cloud indices, and the half-space's exact distance."""
    task = load_builtin("box_push")
    result = solve(task.problem, task.points, stocs_options_for(task))
    assert result.success, result.message
    weight = task.problem.body.mass * 9.81
    widest, loaded_count = -np.inf, 0
    for X, idx, f in zip(result.poses, result.contact_indices, result.contact_forces):
        p = task.points[idx] @ X.rotation.T + X.translation
        env = task.problem.environment  # a half-space: phi = n . p - offset, exactly
        phi = p @ env.normal - env.offset
        loaded = np.linalg.norm(f, axis=1) > 0.01 * weight
        loaded_count += loaded.sum()
        if loaded.any():
            widest = max(widest, phi[loaded].max())
    assert loaded_count >= task.problem.n_steps
    assert widest <= 5e-5, widest
    assert result.verification["widest_loaded_gap"] == pytest.approx(widest, abs=1e-12)
    # The same check is part of what makes the plan a success.
    assert result.verification["tolerances"]["widest_loaded_gap"] == 5e-5


def test_a_failed_tightening_stage_keeps_the_looser_solution(monkeypatch):
    """When the stage at eps_min fails after the one at 1e-4 converged, the result is that
    stage's solution, labelled RELAXED (not converged) with its eps."""
    run_stage = SQPSolver._run_stage
    ends = {}

    def failing_at_eps_min(self, mpcc, ws, it, eps, tol, run, **kw):
        if eps <= 1e-6:
            return Status.INFEASIBLE, "forced failure", it
        out = run_stage(self, mpcc, ws, it, eps, tol, run, **kw)
        ends[eps] = out[2].values.copy()
        return out

    monkeypatch.setattr(SQPSolver, "_run_stage", failing_at_eps_min)
    pb = push_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    res = SQPSolver(SQPOptions(scholtes=ScholtesOptions(bisect_final=False))).solve(mpcc, mpcc.initial_iterate())
    assert res.status is Status.RELAXED and not res.converged and not res.ended_near_solution
    assert res.eps == pytest.approx(1e-4)
    np.testing.assert_array_equal(res.iterate.values, ends[1e-4])
    assert "converged at eps 1e-04, not at eps 1e-06" in res.message
    # Its pairs meet the 1e-4 rows, not the 1e-6 ones it was asked for.
    assert pairs_within(mpcc, res.iterate, 1e-4, SQPOptions().scholtes.stage_tolerance)


def test_the_certificate_of_a_consistent_linearisation_is_zero(push):
    """At a converged iterate the linearisation at its own eps is consistent: the l1
    phase-1 LP needs no elastic variable. Where it needs some, no more than the l1 norm
    of any other elastic solution (here: the quadratic-penalty elastic QP's)."""
    pb, mpcc, res = push
    assert res.converged
    solver = SQPSolver(SQPOptions())
    ws = mpcc.new_workspace()
    cert = solver.infeasibility_certificate(mpcc, ws, res.iterate, res.eps)
    assert set(cert) == {"distance", "friction", "equality"}
    assert max(cert.values()) < 1e-9, cert
    # Lifted 6 cm with its forces on, beyond the 5 cm trust region: no step closes the
    # gaps, the robot (pushing along y) cannot carry the weight alone, so the distance
    # products must give, and only they.
    lifted = res.iterate.copy()
    lifted.positions[1:-1, 2] += 0.06
    tight = solver.infeasibility_certificate(mpcc, ws, lifted, 1e-6)
    assert tight["distance"] > 1e-3 and tight["friction"] == 0.0 and tight["equality"] < 1e-9, tight
    A, b, C, l, u = solver._qp_rows(mpcc, ws, lifted, 1e-6)
    n = mpcc.layout.size
    H, A_el, C_el = _elastic(np.ones(n), A, C, mpcc.rows.complementarity_rows, 1e6)
    qp = proxsuite.proxqp.sparse.QP(H.shape[0], A_el.shape[0], C_el.shape[0])
    qp.settings.eps_abs = 1e-10
    qp.init(H, np.zeros(H.shape[0]), A_el, b, C_el, l, u)
    qp.solve()
    e = np.asarray(qp.results.x)[n:]
    assert sum(tight.values()) <= np.abs(e).sum() * (1 + 1e-6) + 1e-9


def test_a_failed_final_stage_is_tried_once_halfway(monkeypatch):
    """``ScholtesOptions.bisect_final``: when the stage at eps_min fails once after the one at
    1e-4 converged, the solver tries 1e-5 from the 1e-4 solution, then eps_min again, and
    converges there. Polishing and the face-normal pass are off, so that the stages are the
    schedule's."""
    run_stage = SQPSolver._run_stage
    stages = []

    def failing_once_at_eps_min(self, mpcc, ws, it, eps, tol, run, **kw):
        stages.append(eps)
        if eps <= 1e-6 and stages.count(eps) == 1:
            return Status.INFEASIBLE, "forced failure", it
        return run_stage(self, mpcc, ws, it, eps, tol, run, **kw)

    monkeypatch.setattr(SQPSolver, "_run_stage", failing_once_at_eps_min)
    pb = push_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    stages_only = ScholtesOptions(polish=False, face_normal_pass=False)
    res = SQPSolver(SQPOptions(scholtes=stages_only)).solve(mpcc, mpcc.initial_iterate())
    assert res.converged and res.eps == pytest.approx(1e-6)
    assert stages == pytest.approx([1e-2, 1e-4, 1e-6, 1e-5, 1e-6])
    assert pairs_within(mpcc, res.iterate, 1e-6, SQPOptions().tolerance)
    # Only once: a second failure at eps_min leaves the 1e-5 solution, relaxed.
    stages.clear()

    def failing_at_eps_min(self, mpcc, ws, it, eps, tol, run, **kw):
        stages.append(eps)
        if eps <= 1e-6:
            return Status.INFEASIBLE, "forced failure", it
        return run_stage(self, mpcc, ws, it, eps, tol, run, **kw)

    monkeypatch.setattr(SQPSolver, "_run_stage", failing_at_eps_min)
    stages_only = ScholtesOptions(polish=False, face_normal_pass=False)
    res = SQPSolver(SQPOptions(scholtes=stages_only)).solve(mpcc, mpcc.initial_iterate())
    assert res.status is Status.RELAXED and res.eps == pytest.approx(1e-5)
    assert stages == pytest.approx([1e-2, 1e-4, 1e-6, 1e-5, 1e-6])


@pytest.mark.parametrize("rate, budget_left, expect", [
    (0.3, 100, "converged"),  # converging: past polish_iterations until it converges
    (0.7, 100, "stopped"),  # creeping: the rounds hold
    (0.3, 5, "extra"),  # converging at the budget: at most FINISH_EXTRA more QPs
])
def test_polishing_goes_on_past_its_rounds_only_while_it_converges(monkeypatch, rate, budget_left, expect):
    """Each stubbed polishing round is one QP that multiplies the violation by ``rate``."""
    from types import SimpleNamespace

    from stocs_pin.sqp import FINISH_EXTRA, FINISH_WINDOW, _Run

    options = SQPOptions(scholtes=ScholtesOptions(polish_iterations=FINISH_WINDOW + 1))
    solver = SQPSolver(options)
    monkeypatch.setattr(SQPSolver, "_shed_loads", lambda self, mpcc, ws, it, **kw: None)
    monkeypatch.setattr(SQPSolver, "_polish_mask", staticmethod(lambda mpcc, it: None))

    def one_round(self, mpcc, ws, it, eps, tol, run, limit=None, past_budget=False, **kw):
        if run.violation <= tol:
            return Status.CONVERGED, "", it
        if run.used >= run.budget and not past_budget:
            return Status.ITERATION_LIMIT, "QP budget used", it
        run.used += 1
        run.violation *= rate
        return Status.ITERATION_LIMIT, "limit of 1 QP(s) for this call used", it

    monkeypatch.setattr(SQPSolver, "_run_stage", one_round)
    run = _Run(budget=10 + budget_left, qp_layout=None, used=10)
    run.violation = 1e-2
    status, _ = solver._polish(None, SimpleNamespace(fixed_zero=None), None, 1e-6, run)
    needed = int(np.ceil(np.log(options.tolerance / 1e-2) / np.log(rate)))  # rounds to converge
    if expect == "converged":
        assert status is Status.CONVERGED and run.used == 10 + needed
        assert needed > options.scholtes.polish_iterations
    elif expect == "stopped":
        assert status is not Status.CONVERGED and run.used == 10 + options.scholtes.polish_iterations
    else:
        assert status is not Status.CONVERGED and run.used == run.budget + FINISH_EXTRA


def test_a_face_normal_pass_that_fails_keeps_the_converged_plan_and_says_so(monkeypatch):
    """``ScholtesOptions.face_normal_pass``: the pass runs once, after the final stage, with
    the workspace's face normals on; if it fails, the result is the converged plan before
    it, with the smoothed frames back and a note in the message."""
    run_stage = SQPSolver._run_stage
    passes = []

    def failing_pass(self, mpcc, ws, it, eps, tol, run, **kw):
        if ws.face_normals:
            passes.append((eps, kw.get("limit")))
            return Status.INFEASIBLE, "forced failure", it
        return run_stage(self, mpcc, ws, it, eps, tol, run, **kw)

    monkeypatch.setattr(SQPSolver, "_run_stage", failing_pass)
    pb = push_problem()
    mpcc = InnerMPCC(pb, [CORNERS] * pb.n_steps)
    plain = SQPSolver(SQPOptions(scholtes=ScholtesOptions(face_normal_pass=False))).solve(mpcc, mpcc.initial_iterate())
    res = SQPSolver(SQPOptions()).solve(mpcc, mpcc.initial_iterate())
    from stocs_pin.sqp import FACE_PASS_QPS

    assert passes == [(pytest.approx(1e-6), FACE_PASS_QPS)]
    assert res.converged and not res.workspace.face_normals
    assert "the pass about the mesh faces' normals did not converge" in res.message
    assert res.face_normal_pass is False
    np.testing.assert_array_equal(res.iterate.values, plain.iterate.values)
