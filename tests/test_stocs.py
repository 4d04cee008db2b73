"""End-to-end STOCS on built-in tasks, every claim checked by stocs_pin.verify."""

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.oracle import OracleKind
from stocs_pin.problem import TrajectoryProblem
from stocs_pin.stocs import StocsResult, solve, solve_task, stocs_options_for
from stocs_pin.tasks import load_builtin
from stocs_pin.verify import CHECK_FAILED, check, check_task

TASKS = ["box_push", "box_pivot", "ltool_rotate", "sphere_roll", "blob_pivot", "cylinder_rim_roll"]


@pytest.fixture(scope="module")
def solved():
    out = {}
    for name in TASKS:
        task = load_builtin(name)
        out[name] = (task, solve_task(task))  # with the mesh, as users solve a task
    return out


@pytest.mark.parametrize("name", TASKS)
def test_builtin_task_solves_and_the_physics_holds(solved, name):
    task, result = solved[name]
    assert result.success, result.message
    # The independent check, with the tolerances of the options the solver used and the
    # exact (Coal) mesh-level penetration.
    phys = check_task(task, result, stocs_options_for(task))
    assert phys.failures() == [], "\n".join(phys.report())
    assert phys.mesh is not None and phys.mesh.max_penetration <= stocs_options_for(task).penetration_tolerance
    # solve() ran the same check (with the meshes, as solve_task passes them) and recorded it.
    assert result.verification is not None and result.verification["failures"] == []
    # The solver's own report agrees with the independent check.
    assert result.penetration == pytest.approx(phys.penetration, abs=1e-9)


def test_the_tilted_cylinder_walks_along_its_rim(solved):
    """cylinder_rim_roll: the load rides on the base rim throughout, and the rim point that
    carries it advances by about the 0.8 rad of the roll (the plan pivots on one rim sample
    after another; recomputed from the poses and the cloud, not read from the check)."""
    task, result = solved["cylinder_rim_roll"]
    assert result.success, result.message
    env, weight = task.problem.environment, task.problem.weight
    cloud = np.vstack([task.points, result.refined_points])  # the touch points too
    angles = []
    for pose, idx, forces in zip(result.poses, result.contact_indices, result.contact_forces):
        loaded = np.linalg.norm(forces, axis=1) > 1e-2 * weight
        p = cloud[idx[loaded]]
        assert len(p) and np.all(p[:, 2] < 1e-3) and np.all(np.linalg.norm(p[:, :2], axis=1) > 0.029)
        assert np.all(env.distance(p @ pose.rotation.T + pose.translation) <= 5e-5)
        # The most loaded point's angle on the rim, in the object frame.
        top = p[np.argmax(np.linalg.norm(forces[loaded], axis=1))]
        angles.append(np.arctan2(top[1], top[0]))
    assert np.all(np.diff(angles) >= -1e-9)  # never back
    assert angles[-1] - angles[0] == pytest.approx(0.8, abs=0.15)


def test_a_converged_plan_that_fails_the_check_is_not_a_success():
    """box_push converges, but checked against a mesh 10 % larger than the cloud's, the
    object sinks into the table: solve() must call that a failure and say why."""
    task = load_builtin("box_push")
    # Without the mesh refinement and the touch points, which would otherwise lift the
    # cloud onto the larger mesh's samples and vertices.
    result = solve(task.problem, task.points, stocs_options_for(task, mesh_refinement=0.0, touch_points=False),
                   object_mesh=task.mesh.scaled(1.1), environment_parts=task.environment_parts)
    assert not result.success
    assert result.status == CHECK_FAILED
    assert "mesh_penetration" in result.message
    assert any(f.startswith("mesh_penetration") for f in result.verification["failures"])


def test_result_round_trip_is_exact(solved, tmp_path):
    _, result = solved["box_pivot"]
    result.save(tmp_path / "r")
    back = StocsResult.load(tmp_path / "r.json")
    np.testing.assert_array_equal(back.pose_array, result.pose_array)
    np.testing.assert_array_equal(back.robot_forces, result.robot_forces)
    for a, b in zip(back.contact_forces, result.contact_forces):
        np.testing.assert_array_equal(a, b)
    for ha, hb in zip(back.index_history, result.index_history):
        for a, b in zip(ha, hb):
            np.testing.assert_array_equal(a, b)
    assert back.summary() == result.summary()
    assert all(p.isApprox(q, 0.0) for p, q in zip(back.poses, result.poses))
    assert back.verification == result.verification and back.verification is not None


def test_index_sets_only_grow(solved):
    _, result = solved["box_pivot"]
    for older, newer in zip(result.index_history, result.index_history[1:]):
        for a, b in zip(older, newer):
            assert np.array_equal(b[: len(a)], a)


def test_deterministic(solved):
    task, first = solved["box_push"]
    second = solve_task(task)  # as the fixture solved it
    np.testing.assert_array_equal(first.pose_array, second.pose_array)
    for a, b in zip(first.contact_forces, second.contact_forces):
        np.testing.assert_array_equal(a, b)


def test_impossible_task_reports_failure_with_a_reason():
    task = load_builtin("box_push")
    pb = task.problem
    lifted = pin.SE3(pb.goal.rotation, pb.goal.translation + np.array([0.0, 0.0, 0.1]))
    # No robot: nothing can lift the box.
    problem = TrajectoryProblem(pb.environment, pb.body, None, pb.start, lifted, pb.start_tolerance,
                                pb.goal_tolerance, pb.n_steps, pb.dt, pb.friction, pb.friction_edges,
                                pb.sliding, pb.quasi_dynamic, pb.bounds)
    result = solve(problem, task.points, stocs_options_for(task, max_outer_iterations=3, inner_iterations=6))
    assert not result.success
    assert result.message and result.status != "converged"


@pytest.mark.parametrize("kind", [OracleKind.MVO, OracleKind.TAMVO, OracleKind.TAMVO_SD])
def test_a_reported_success_is_always_physical(kind):
    """Other oracles may fail (the paper's Table I); a claimed success must hold up."""
    task = load_builtin("box_push")
    # Two outer iterations keep the test short (MVO and TAMVO need ~7 and ~14 here, with
    # QPs of ~10 points per step costing ~1 s each).
    options = stocs_options_for(task, kind, max_outer_iterations=2)
    result = solve(task.problem, task.points, options)
    # Checked whatever the outcome: success means converged AND the check passes.
    phys = check(task.problem, result, task.points, options)
    # A stalled or relaxed inner solve is a success only when the check passes as well.
    solver_ended = ("converged", "stalled", "relaxed")
    assert not result.success or result.status in solver_ended
    assert result.success == (phys.passes() and result.status in (*solver_ended, CHECK_FAILED)), phys.failures()
    assert result.verification["failures"] == [str(f) for f in phys.failures()]
    if not result.success:
        assert result.message


def test_support_points_grow_the_sets_of_an_infeasible_inner_problem():
    """TAMVO on box_push: one point per step cannot balance the box, and the infeasible
    iterate does not penetrate, so the paper's loop (support_points=0) stops as locally
    infeasible without growing; the pricing step adds points at the unbalanced steps."""
    task = load_builtin("box_push")
    no_exchange = float("inf")  # isolate the support points from the sinking hand-back
    plain = solve(task.problem, task.points, stocs_options_for(
        task, OracleKind.TAMVO, support_points=0, max_outer_iterations=4, exchange_penetration=no_exchange))
    assert not plain.success and plain.status == "infeasible"
    grown = solve(task.problem, task.points, stocs_options_for(
        task, OracleKind.TAMVO, support_points=1, max_outer_iterations=len(plain.iterations),
        exchange_penetration=no_exchange))
    n_plain = sum(len(s) for s in plain.index_history[-1])
    n_grown = sum(len(s) for s in grown.index_history[-1])
    assert n_grown > n_plain
    # Growth only: every earlier index set is a prefix of the later one.
    for before, after in zip(grown.index_history, grown.index_history[1:]):
        for b, a in zip(before, after):
            assert list(a[: len(b)]) == list(b)


def test_sinking_test_hands_back_deeper_sinking_or_a_held_index_set():
    """The hand-back rule on a box pushed on the plane, the trajectory lowered by hand.

    Limit 2 mm, start 6 mm deep: sinking 8 mm (deeper than the start) is handed back at
    once; sinking 5 mm (shallower than the start) only when the index points are out of
    the plane (a top-face point), not while they are still being pushed out (a bottom
    corner); within the limit (1 mm) never."""
    from stocs_pin.mpcc import InnerMPCC
    from stocs_pin.oracle import ClosestPoints
    from stocs_pin.stocs import sinking_test

    task = load_builtin("box_push")
    cloud, T = task.points, task.problem.n_steps
    closest = ClosestPoints(cloud, task.problem.environment)

    def lowered(mpcc, depth):
        it = mpcc.initial_iterate()
        it.positions[:, 2] -= depth
        return it

    for index_point, held in ((int(np.argmax(cloud[:, 2])), True), (int(np.argmin(cloud.sum(axis=1))), False)):
        mpcc = InnerMPCC(task.problem, [cloud[[index_point]]] * T)
        assert closest.deepest_penetration(*_poses(lowered(mpcc, 0.0))) < 1e-9  # rests on the plane
        test = sinking_test(closest, mpcc, limit=2e-3, start_depth=6e-3, held_tolerance=1e-3)
        assert "sank" in test(lowered(mpcc, 8e-3))
        assert test(lowered(mpcc, 1e-3)) is None
        reason = test(lowered(mpcc, 5e-3))
        assert (reason is not None and "index points are out" in reason) if held else reason is None
        no_held_rule = sinking_test(closest, mpcc, limit=2e-3, start_depth=6e-3, held_tolerance=None)
        assert no_held_rule(lowered(mpcc, 5e-3)) is None and "sank" in no_held_rule(lowered(mpcc, 8e-3))


def _poses(it):
    return it.rotations, it.positions


def test_a_sinking_inner_solve_is_handed_back_to_the_oracle():
    """TAMVO's single point per step cannot hold the box: the first inner step sinks its
    other corners. With a 2 mm exchange depth the solve stops there and the oracle adds
    the sunk points; with ``inf`` (the paper's loop) the inner solve runs on. On the
    half-space the sinking step itself is handed back; in any other field (here the same
    plane in a union with a far-away ball) it is first shortened to stay within 2 mm."""
    from dataclasses import replace

    from stocs_pin.geometry.sdf import HalfSpace, Sphere, Union

    task = load_builtin("box_push")
    opts = stocs_options_for(task, OracleKind.TAMVO, max_outer_iterations=2, exchange_penetration=2e-3)
    res = solve(task.problem, task.points, opts)
    first, second = res.iterations[0], res.iterations[1]
    assert first.sqp_status == "interrupted" and first.penetration > 2e-3
    assert second.index_points > first.index_points
    plane_and_ball = Union([HalfSpace(), Sphere([5.0, 5.0, 5.0], 0.1)])
    assert plane_and_ball.reliable_depth == 0.0 and HalfSpace().reliable_depth == np.inf
    res = solve(replace(task.problem, environment=plane_and_ball), task.points, opts)
    first, second = res.iterations[0], res.iterations[1]
    assert first.sqp_status == "interrupted" and 1e-4 < first.penetration <= 2e-3
    assert second.index_points > first.index_points
    paper = solve(task.problem, task.points, stocs_options_for(
        task, OracleKind.TAMVO, max_outer_iterations=1, exchange_penetration=float("inf")))
    assert paper.iterations[0].sqp_status != "interrupted"
    with pytest.raises(ValueError, match="exchange_penetration"):
        stocs_options_for(task, exchange_penetration=0.0)


def test_mesh_refinement_catches_what_a_sparse_cloud_misses():
    """box_pivot with a 15 mm cloud (67 points): without refinement the box's pivot edge,
    between cloud points, sinks into the plane and the mesh check fails; with it, the
    deepest surface samples join the index sets and the plan passes the mesh check."""
    from stocs_pin.geometry.pointcloud import sample_surface
    from stocs_pin.verify import check

    from stocs_pin.sqp import PAPER_SCHOLTES, SQPOptions

    task = load_builtin("box_pivot")
    sparse = sample_surface(task.mesh, 0.015, seed=3)
    kwargs = dict(object_mesh=task.mesh, environment_parts=task.environment_parts)
    # About the mesh refinement, not contact quality: the loose relaxation (issue 12: the
    # default homotopy does not reach true contact on box_pivot yet).
    loose = dict(sqp=SQPOptions(scholtes=PAPER_SCHOLTES), loaded_gap_tolerance=float("inf"))
    plain = solve(task.problem, sparse, stocs_options_for(task, mesh_refinement=0.0, touch_points=False, **loose),
                  **kwargs)
    assert plain.verification["mesh_penetration"] > 1e-3, plain.verification["mesh_penetration"]
    assert not plain.success
    options = stocs_options_for(task, **loose)
    refined = solve(task.problem, sparse, options, **kwargs)
    assert refined.success, refined.message
    assert len(refined.refined_points) >= 1
    # The refined points lie on the object's surface, and the independent check, given only
    # the sparse cloud, rebuilds them from the result and passes at mesh level.
    _, _, distance, _ = __import__("stocs_pin.paper", fromlist=["x"]).closest_points_on_mesh(
        task.mesh, refined.refined_points)
    assert np.all(distance < 1e-9)
    physics = check(task.problem, refined, sparse, options, mesh=task.mesh,
                    environment_parts=task.environment_parts)
    assert physics.passes(), physics.failures()
    assert physics.mesh.max_penetration <= 1e-3


def _vertex_and_cloud_gaps(problem, vertices, cloud, pose):
    """Exact distances of every mesh vertex and the smallest of the cloud at ``pose``."""
    phi_v = problem.environment.evaluate_exact(vertices @ pose.rotation.T + pose.translation)[0]
    phi_c = problem.environment.evaluate_exact(cloud @ pose.rotation.T + pose.translation)[0]
    return phi_v, float(phi_c.min())


def test_touch_points_are_the_vertices_a_sphere_rests_on():
    """sphere_roll: its 3.5 mm cloud misses the icosphere's lowest vertex, the pole under
    the centre, at the start. The touch points are mesh vertices within the loaded-gap band
    of the closest vertex, at a pose where the cloud comes no closer (recomputed here over
    every vertex, without the broad phase), and they include the pole. box_push's cloud
    touches at both poses: none."""
    from stocs_pin.stocs import touch_vertices
    from stocs_pin.verify import LOADED_GAP_TOLERANCE as band

    task = load_builtin("sphere_roll")
    p, V = task.problem, task.mesh.vertices
    got = touch_vertices(p, V, task.points, band)
    assert len(got) >= 1
    assert np.all(np.linalg.norm(V[None] - got[:, None], axis=2).min(axis=1) == 0)  # vertices
    pole = p.body.com - np.array([0.0, 0.0, 0.05])
    assert np.linalg.norm(got - pole, axis=1).min() < 1e-6
    gaps = [_vertex_and_cloud_gaps(p, V, task.points, pose) for pose in (p.start, p.goal)]
    for g in got:
        j = np.flatnonzero(np.all(V == g, axis=1))[0]
        assert any(phi[j] <= phi.min() + band and cloud_min > phi.min() + band for phi, cloud_min in gaps)

    box = load_builtin("box_push")
    assert len(touch_vertices(box.problem, box.mesh.vertices, box.points, band)) == 0


def test_touch_points_keep_the_support_polygon():
    """box_push with a cloud of its upper half only: at the start and the goal the box rests
    on its bottom face, which no cloud point reaches; the touch points are that face's four
    corners, and the solve from this cloud rests on them in true contact."""
    from stocs_pin.stocs import touch_vertices
    from stocs_pin.verify import LOADED_GAP_TOLERANCE as band

    task = load_builtin("box_push")
    p, V = task.problem, task.mesh.vertices
    upper = task.points[task.points[:, 2] > p.body.com[2]]
    got = touch_vertices(p, V, upper, band)
    bottom = V[V[:, 2] < V[:, 2].min() + 1e-9]
    assert len(bottom) == 4 and len(got) == 4
    assert np.allclose(np.sort(got, axis=0), np.sort(bottom, axis=0))

    options = stocs_options_for(task)
    r = solve(p, upper, options, object_mesh=task.mesh, environment_parts=task.environment_parts)
    assert r.success, r.message
    assert np.allclose(np.sort(r.refined_points, axis=0), np.sort(bottom, axis=0))
    physics = check(p, r, upper, options, mesh=task.mesh, environment_parts=task.environment_parts)
    assert physics.failures() == [], physics.report()
    # The load rides on the corners (indices past the given cloud) at every step.
    for idx, forces in zip(r.contact_indices, r.contact_forces):
        loaded = np.linalg.norm(forces, axis=1) > 1e-2 * p.weight
        assert loaded.any() and np.all(idx[loaded] >= len(upper))


def test_touch_points_spread_over_a_face_of_many_vertices():
    """A cylinder standing on its base: 49 base vertices touch (48 on the rim and the
    centre), and a cloud of its upper half reaches none. At most MAX_TOUCH_POINTS are
    kept, spread by the farthest-point order: well apart, all on the base, and around the
    centre of mass, so that they can hold it."""
    from scipy.spatial import Delaunay

    from stocs_pin.stocs import MAX_TOUCH_POINTS, touch_vertices
    from stocs_pin.verify import LOADED_GAP_TOLERANCE as band

    cylinder = load_builtin("cylinder_wall")  # its mesh: axis along z, base at z = 0
    V = cylinder.mesh.vertices
    assert int(np.sum(V[:, 2] == 0.0)) == 49
    upright = pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.0]))
    problem = replace(load_builtin("box_push").problem, start=upright, goal=upright)  # the plane z = 0
    upper = cylinder.points[cylinder.points[:, 2] > 0.05]
    got = touch_vertices(problem, V, upper, band)
    assert len(got) == MAX_TOUCH_POINTS
    assert np.all(got[:, 2] == 0.0)
    gaps = np.linalg.norm(got[:, None, :2] - got[None, :, :2], axis=2) + np.eye(len(got))
    assert gaps.min() > 0.02  # the rim's radius is 3 cm: the picks are spread, not bunched
    assert Delaunay(got[:, :2]).find_simplex(cylinder.problem.body.com[None, :2])[0] >= 0


def test_touch_points_per_environment_part():
    """A cube on the floor against a wall (a union of two half-spaces, two contact parts),
    with a cloud that touches the floor but lacks the samples of the face on the wall: the
    touch points are that face's four corners, and none for the floor, which the cloud
    touches as closely as the mesh."""
    from stocs_pin.geometry.sdf import HalfSpace, Union
    from stocs_pin.stocs import touch_vertices
    from stocs_pin.verify import LOADED_GAP_TOLERANCE as band

    box = load_builtin("box_push")  # a 5 cm cube, centred on its centre of mass
    V, pts = box.mesh.vertices, box.points
    wall = HalfSpace((0.0, -1.0, 0.0), -0.6)  # solid for y >= 0.6
    pose = pin.SE3(np.eye(3), np.array([0.5, 0.575, 0.025]))  # on the floor, its +y face on the wall
    problem = replace(box.problem, environment=Union([HalfSpace((0.0, 0.0, 1.0), 0.0), wall]),
                      start=pose, goal=pose)
    assert len(problem.environment.contact_parts) == 2
    got = touch_vertices(problem, V, pts[pts[:, 1] < 0.02], band)
    face = V[V[:, 1] > V[:, 1].max() - 1e-9]
    assert len(face) == 4 and len(got) == 4
    assert np.allclose(np.sort(got, axis=0), np.sort(face, axis=0))


def test_a_relaxed_solve_stopped_by_the_budget_resumes_at_its_relaxation(monkeypatch):
    """With 2 QPs for the first inner solve, box_slope ends it relaxed at eps 1e-4
    (SQPResult out_of_budget): that is not the end of the loop, as a relaxed solve whose tighter stage
    failed is. The next outer iteration (the oracle added no point) starts at the
    relaxation reached and ends in true contact; with resume_relaxed off the loop ends at
    the relaxed plan, which fails the check."""
    from stocs_pin.sqp import SQPSolver

    starts = []
    original = SQPSolver.solve

    def recording(self, mpcc, iterate, *args, **kwargs):
        starts.append(kwargs.get("eps_start"))
        out = original(self, mpcc, iterate, *args, **kwargs)
        starts.append(out.eps)
        return out

    monkeypatch.setattr(SQPSolver, "solve", recording)
    task = load_builtin("box_slope")
    options = replace(stocs_options_for(task), inner_iterations=2, inner_iterations_growth=1)
    result = solve_task(task, options)
    assert result.success, result.message
    first, second = result.iterations[:2]
    assert first.sqp_status == "relaxed" and first.sqp_iterations == 2
    assert second.index_points == first.index_points
    # [eps_start, eps reached] per inner solve: the second starts where the first ended.
    assert starts[0] is None and starts[2] == starts[1] < options.sqp.scholtes.eps_initial
    # One attempt: the retry with the exact distance gradient would run the loop again.
    stopped = solve_task(task, replace(options, resume_relaxed=False, exact_gradient_retry=False))
    assert not stopped.success and len(stopped.iterations) == 1, stopped.message


def _recording_starts(monkeypatch, fail_call=None):
    """Record ``(eps_start, eps reached, QPs, status, start values)`` of every inner solve; the inner solve number
    ``fail_call`` (0-based) takes one QP and reports an outright failure (INFEASIBLE)."""
    from stocs_pin.sqp import SQPSolver, Status

    calls = []
    original = SQPSolver.solve

    def recording(self, mpcc, iterate, *args, **kwargs):
        if len(calls) == fail_call:
            out = original(self, mpcc, iterate, *args, **{**kwargs, "max_iterations": 1})
            out = replace(out, status=Status.INFEASIBLE, out_of_budget=False)
        else:
            out = original(self, mpcc, iterate, *args, **kwargs)
        calls.append((kwargs.get("eps_start"), out.eps, out.iterations, out.status, iterate.values.copy()))
        return out

    monkeypatch.setattr(SQPSolver, "solve", recording)
    return calls


def test_a_relaxed_solve_resumes_at_its_relaxation_when_the_oracle_adds_points(monkeypatch):
    """box_ledge with cloud seed 4: the first inner solve ends relaxed at 1e-4 when its QP
    budget runs out, and the oracle then adds points. The second inner solve starts at that
    relaxation, with the new points unloaded, and reaches true contact (restarting the
    homotopy at 1e-2 there, as the loop did before, ended relaxed and failed the check)."""
    calls = _recording_starts(monkeypatch)
    task = load_builtin("box_ledge", seed=4)
    result = solve_task(task, stocs_options_for(task))
    assert result.success, result.message
    first, second = result.iterations[:2]
    assert first.sqp_status == "relaxed" and second.index_points > first.index_points
    (start1, reached1, *_), (start2, _, qps2, *_) = calls[:2]
    assert start1 is None and start2 == reached1 < stocs_options_for(task).sqp.scholtes.eps_initial
    assert second.sqp_iterations == qps2


def test_a_resumed_solve_that_fails_outright_starts_the_homotopy_again(monkeypatch):
    """The same solve with its resumed inner solve failing at once (stubbed: one QP, then
    INFEASIBLE): the same outer iteration solves again from the same iterate, from
    eps_initial, and its log counts the QPs of both attempts."""
    calls = _recording_starts(monkeypatch, fail_call=1)
    task = load_builtin("box_ledge", seed=4)
    result = solve_task(task, stocs_options_for(task))
    (_, reached1, *_), (start2, _, qps2, status2, from2), (start3, _, qps3, _, from3) = calls[:3]
    assert start2 == reached1 and status2.value == "infeasible" and qps2 == 1
    assert start3 is None  # the homotopy from eps_initial
    np.testing.assert_array_equal(from3, from2)  # from the same iterate
    assert result.iterations[1].sqp_iterations == qps2 + qps3
    assert len(result.iterations[1].qps) == qps2 + qps3


def test_a_relaxed_plan_that_slid_restarts_tighter_from_the_interpolated_poses(monkeypatch):
    """The tight restart's control flow (``StocsOptions.tight_restart``) on box_push, without
    the paper's models: the first inner solve's 1e-4 stage is made to fail, so that it ends
    relaxed at 1e-2, and the certificate is made to lie in the sliding pairs. The loop then
    solves again from 1e-4, from the same interpolated poses as its first solve, and reaches
    true contact. With the option off the relaxed plan is the result, and fails the check."""
    from stocs_pin.sqp import SQPSolver, Status

    task = load_builtin("box_push")
    solve_inner, run_stage = SQPSolver.solve, SQPSolver._run_stage
    starts = []

    def spy(self, mpcc, iterate, *args, **kwargs):
        starts.append((iterate.positions.copy(), iterate.rotations.copy(), kwargs.get("eps_start")))
        return solve_inner(self, mpcc, iterate, *args, **kwargs)

    def first_fails_to_tighten(self, mpcc, ws, it, eps, tol, run, **kwargs):
        if len(starts) == 1 and eps < 1e-2:
            return Status.INFEASIBLE, "forced failure", it
        return run_stage(self, mpcc, ws, it, eps, tol, run, **kwargs)

    certificate = {"distance": 0.0, "friction": 1.0, "equality": 0.0}
    monkeypatch.setattr(SQPSolver, "solve", spy)
    monkeypatch.setattr(SQPSolver, "_run_stage", first_fails_to_tighten)
    monkeypatch.setattr(SQPSolver, "infeasibility_certificate", lambda self, *args: certificate)

    result = solve_task(task, stocs_options_for(task))
    assert result.success, result.message
    first, restart = result.iterations[0], result.iterations[1]
    assert first.sqp_status == "relaxed" and first.tightening_certificate == certificate
    assert starts[0][2] is None and starts[1][2] == pytest.approx(1e-4)
    assert restart.qps[0].eps == pytest.approx(1e-4)
    np.testing.assert_array_equal(starts[1][0], starts[0][0])
    np.testing.assert_array_equal(starts[1][1], starts[0][1])
    assert all(log.qps[0].eps == pytest.approx(1e-4) for log in result.iterations[1:])

    starts.clear()
    kept = solve_task(task, stocs_options_for(task, tight_restart=False))
    assert len(starts) == 1 and kept.outer_iterations == 1
    assert not kept.success and kept.status == "check_failed"
    assert kept.iterations[0].tightening_certificate is None


def test_mesh_refinement_adds_each_sample_once():
    """The same vertex deepest at two steps joins the cloud once, and no step's index set
    holds a point twice (through the time smoothing, its neighbour's copy)."""
    from stocs_pin.stocs import _MeshRefinement

    task = load_builtin("box_pivot")
    options = stocs_options_for(task)
    refine = _MeshRefinement(task.mesh, task.problem.environment, options)
    corner, other = np.array([0.025, 0.025, -0.025]), np.array([0.025, -0.025, -0.025])
    cloud = task.points[:10]
    sets = [np.arange(2, dtype=np.int64) for _ in range(task.problem.n_steps)]
    grown, new_sets = refine.extend(cloud, sets, {3: corner, 4: corner.copy(), 7: other})
    assert len(grown) == len(cloud) + 2
    assert {tuple(p) for p in grown[len(cloud):]} == {tuple(corner), tuple(other)}
    for t, s in enumerate(new_sets):
        assert len(np.unique(s)) == len(s), f"step {t} holds a point twice"
    near_corner = {t for t, s in enumerate(new_sets) if any(np.allclose(grown[i], corner) for i in s[2:])}
    smoothing = options.oracle.time_smoothing if options.oracle.kind.time_smoothing else 0
    assert near_corner == set(range(3 - smoothing, 4 + smoothing + 1))


def test_the_exact_gradient_retry_runs_only_after_a_failure_on_a_mesh(monkeypatch, tmp_path):
    """StocsOptions.exact_gradient_retry: the loop runs again with the exact distance
    gradient only when the first attempt ended without a plan (not stopped by its time
    limit or its outer-iteration cap) on an environment with mesh parts, within the time
    left, with its own checkpoint; the result is the retry's if it succeeded or was
    stopped by the time limit, else the first's, with both attempts' log and time. The
    loop itself is replaced by a stand-in here (the real retry:
    tests/test_mesh_environments.py)."""
    from stocs_pin import stocs

    base = solve_task(load_builtin("box_push"))
    mesh = load_builtin("box_board")  # a mesh environment
    assert mesh.problem.environment.smoothed_normals and not load_builtin("box_push").problem.environment.smoothed_normals
    calls, outcome, seen = [], {}, []

    def once(problem, cloud, options, *, checkpoint=None, resume=False, progress=None, object_mesh=None,
             environment_parts=()):
        assert object_mesh is mesh.mesh and environment_parts is mesh.environment_parts
        calls.append((options.distance_gradient, options.time_limit, checkpoint, resume))
        status = outcome[options.distance_gradient]
        logs = [replace(it, iteration=k, distance_gradient=options.distance_gradient)
                for k, it in enumerate(base.iterations * 2, start=1)]
        if progress is not None:
            for entry in logs:
                progress(entry, options.max_outer_iterations)
        return replace(base, success=status == "converged", status=status, message=f"{status} here",
                       iterations=logs, time=2.0, pose_array=base.pose_array + (options.distance_gradient == "exact"))

    monkeypatch.setattr(stocs, "_solve_once", once)
    opts = stocs_options_for(mesh, time_limit=10.0)
    ckpt = tmp_path / "run"
    retry_file = tmp_path / "run.exact.npz"

    def run(options=opts, problem=mesh.problem, **kwargs):
        calls.clear()
        return solve(problem, mesh.points, options, object_mesh=mesh.mesh,
                     environment_parts=mesh.environment_parts, **kwargs)

    outcome.update(contact="check_failed", exact="converged")
    retry_file.write_bytes(b"a previous solve's")
    result = run(checkpoint=ckpt, progress=lambda entry, cap: seen.append((entry.iteration, entry.distance_gradient)))
    assert not retry_file.exists()  # a fresh solve does not keep an older solve's retry checkpoint
    assert calls == [("contact", 10.0, ckpt, False), ("exact", 8.0, retry_file, False)]
    assert result.success and result.time == 4.0
    np.testing.assert_array_equal(result.pose_array, base.pose_array + 1.0)  # the retry's plan
    assert [(it.iteration, it.distance_gradient) for it in result.iterations] == \
        [(1, "contact"), (2, "contact"), (3, "exact"), (4, "exact")] == seen
    assert result.message == ("converged here (with the exact distance gradient; the first attempt, with the "
                              "contact normal: check_failed: check_failed here)")

    outcome.update(exact="relaxed")
    result = run()
    assert [c[0] for c in calls] == ["contact", "exact"]
    assert not result.success and result.status == "check_failed" and result.time == 4.0
    np.testing.assert_array_equal(result.pose_array, base.pose_array)  # the first attempt's plan
    assert result.message == "check_failed here; retried with the exact distance gradient: relaxed: relaxed here"

    outcome.update(exact="time_limit")
    result = run()
    assert result.status == "time_limit" and not result.success
    np.testing.assert_array_equal(result.pose_array, base.pose_array + 1.0)  # its last plan
    assert result.message.startswith("time limit of 10 s reached in the retry with the exact distance gradient")
    assert run(replace(opts, time_limit=None)) is not None and calls[1][1] is None

    # Resumed: the retry from its own checkpoint (checked first: another solve's is refused
    # before anything runs), and the first attempt from the start if it left none.
    loaded = []
    monkeypatch.setattr(stocs, "load_checkpoint", lambda path, digest: loaded.append(path))
    retry_file.write_bytes(b"")
    run(checkpoint=ckpt, resume=True)
    assert loaded == [retry_file]
    assert calls == [("contact", 10.0, ckpt, False), ("exact", 8.0, retry_file, True)]
    (tmp_path / "run.npz").write_bytes(b"")
    run(checkpoint=ckpt, resume=True)
    assert calls == [("contact", 10.0, ckpt, True), ("exact", 8.0, retry_file, True)]

    # No retry: a success, the time limit, the outer-iteration cap, no time left, a
    # primitive environment, the option off, or the exact gradient already.
    for status, problem, options in [
        ("converged", mesh.problem, opts),
        ("time_limit", mesh.problem, opts),
        ("iteration_limit", mesh.problem, opts),
        ("check_failed", mesh.problem, replace(opts, time_limit=2.0)),
        ("check_failed", load_builtin("box_push").problem, opts),
        ("check_failed", mesh.problem, replace(opts, exact_gradient_retry=False)),
    ]:
        outcome.update(contact=status)
        run(options, problem)
        assert len(calls) == 1, (status, options)
    outcome.update(exact="check_failed")
    run(replace(opts, distance_gradient="exact"))
    assert [c[0] for c in calls] == ["exact"]
