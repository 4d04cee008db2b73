"""stocs_pin.verify on constructed plans whose physics is known exactly.

A 10 cm box of 0.1 kg held by its four bottom corners (W/4 each) is balanced exactly;
each test breaks one law by a known amount and checks that the check named for it fails
by that amount. The mesh-level (Coal) check is compared with analytic distances and depths.
"""

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry import shapes
from stocs_pin.geometry.sdf import Box, HalfSpace, Sphere
from stocs_pin.problem import Bounds, RigidObject, RobotContact, TrajectoryProblem
from stocs_pin.stocs import StocsResult
from stocs_pin.tasks import EnvironmentPart
from stocs_pin.verify import (
    LOADED_FORCE_FRACTION,
    Tolerances,
    check,
    mesh_check,
    with_tolerances,
)

HALF = 0.05
MASS = 0.1
W = MASS * 9.81
T = 4
BOX_MESH = shapes.box([2 * HALF] * 3)
# The cloud: the 8 corners only (so that an environment edge can poke between its points).
CLOUD = np.array([[x, y, z] for x in (-HALF, HALF) for y in (-HALF, HALF) for z in (-HALF, HALF)], float)
BOTTOM = np.array([i for i, p in enumerate(CLOUD) if p[2] < 0])  # 4 corners, z = -HALF
BODY = RigidObject(MASS, np.zeros(3), np.eye(3) * MASS * (2 * HALF) ** 2 / 6, size=2 * HALF * np.sqrt(3))
BOUNDS = Bounds(position=np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))


def problem(robot=None, sliding=True, goal_x=0.0, environment=None):
    start = pin.SE3(np.eye(3), np.array([0.0, 0.0, HALF]))
    goal = pin.SE3(np.eye(3), np.array([goal_x, 0.0, HALF]))
    return TrajectoryProblem(environment or HalfSpace(), BODY, robot, start, goal, n_steps=T, dt=0.1,
                             friction=1.0, sliding=sliding, bounds=BOUNDS)


def result_for(pb, positions, forces, indices=None, twists=None, robot_forces=None):
    """A StocsResult with the given poses (identity rotations), per-step corner forces."""
    positions = np.asarray(positions, float)
    pose_array = np.array([pin.SE3ToXYZQUAT(pin.SE3(np.eye(3), x)) for x in positions])
    indices = [BOTTOM.copy() for _ in range(T)] if indices is None else indices
    points = [CLOUD[i] + x for i, x in zip(indices, positions)]
    if twists is None:
        twists = np.zeros((T, 6))
        twists[1:, :3] = np.diff(positions, axis=0) / pb.dt
    n_r = pb.n_robot
    rpts = positions[:, None] + (pb.robot.points[None] if n_r else np.zeros((1, 0, 3)))
    rf = np.zeros((T, n_r, 3)) if robot_forces is None else robot_forces
    return StocsResult(
        success=True, status="converged", message="", pose_array=pose_array, twists=twists,
        robot_points=rpts, robot_forces=rf, contact_indices=indices, contact_points=points,
        contact_forces=[np.asarray(f, float) for f in forces], index_history=[indices], iterations=[],
        penetration=0.0, complementarity=0.0, balance_force=0.0, balance_torque=0.0, time=0.0,
    )


def resting(pb, lift=0.0):
    positions = np.tile([0.0, 0.0, HALF + lift], (T, 1))
    forces = [np.tile([0.0, 0.0, W / 4], (4, 1)) for _ in range(T)]
    return result_for(pb, positions, forces)


def failed(physics) -> dict:
    return {f.name: f for f in physics.failures()}


def test_a_box_at_rest_passes_every_check():
    pb = problem()
    physics = check(pb, resting(pb), CLOUD)
    assert physics.failures() == [], physics.report()
    assert physics.balance_force <= 1e-12 and physics.balance_torque <= 1e-12
    assert physics.widest_loaded_gap == pytest.approx(0.0, abs=1e-15)
    assert physics.widest_loaded_gap_force == pytest.approx(W / 4)


def test_a_force_across_a_gap_fails_complementarity_and_reports_the_gap():
    pb = problem()
    gap = 1e-3  # the box 1 mm above the plane, still "supported"
    physics = check(pb, resting(pb, lift=gap), CLOUD)
    bad = failed(physics)
    assert "complementarity" in bad
    assert bad["complementarity"].value == pytest.approx(W / 4 * gap, rel=1e-9)
    assert physics.widest_loaded_gap == pytest.approx(gap, rel=1e-9)
    assert physics.widest_loaded_gap_force == pytest.approx(W / 4)
    # With a loaded-gap tolerance (the 0.05 mm) the gap itself fails too.
    assert "widest_loaded_gap" in failed(with_tolerances(physics, widest_loaded_gap=5e-5))
    # A force below 1 % of the weight does not count as loaded.
    light = resting(pb, lift=gap)
    light.contact_forces[2][0] = [0.0, 0.0, 0.5 * LOADED_FORCE_FRACTION * W]
    light.contact_forces[2][1:] = 0.0
    light.contact_forces[2][1:, 2] = (W - light.contact_forces[2][0, 2]) / 3
    assert check(pb, light, CLOUD).widest_loaded_gap == pytest.approx(gap, rel=1e-9)


def test_a_force_outside_its_cone_fails_friction_cone():
    pb = problem()
    r = resting(pb)
    # Two corners at the same y with opposite tangential forces: balanced, but 2 mu f_n.
    a = int(np.flatnonzero((CLOUD[BOTTOM, 0] > 0) & (CLOUD[BOTTOM, 1] > 0))[0])
    b = int(np.flatnonzero((CLOUD[BOTTOM, 0] < 0) & (CLOUD[BOTTOM, 1] > 0))[0])
    tangential = 2.0 * pb.friction * W / 4
    r.contact_forces[1][a, 0] += tangential
    r.contact_forces[1][b, 0] -= tangential
    physics = check(pb, r, CLOUD)
    bad = failed(physics)
    assert set(bad) == {"friction_cone"}, physics.report()
    assert bad["friction_cone"].value == pytest.approx(tangential - pb.friction * W / 4, rel=1e-9)
    assert bad["friction_cone"].where == "step 1"


def sliding_result(pb, speed, friction_sign):
    """The box sliding along +x at ``speed``; friction ``friction_sign`` x (+1: along the
    slip) of magnitude F per corner, normal forces redistributed to balance the torque."""
    positions = np.tile([0.0, 0.0, HALF], (T, 1))
    positions[:, 0] = speed * pb.dt * np.arange(T)
    m_v_dt = MASS * speed / pb.dt
    forces = []
    for t in range(T):
        F = friction_sign * (m_v_dt / 4 if t else 0.0)
        f = np.zeros((4, 3))
        f[:, 0] = F
        # Torque about y of the tangential forces (-HALF * 4F) cancelled by the normals.
        f[:, 2] = W / 4 - np.sign(CLOUD[BOTTOM, 0]) * F
        forces.append(f)
    return result_for(pb, positions, forces)


def test_friction_along_the_slip_fails_maximal_dissipation():
    pb = problem(goal_x=0.003)
    speed = 0.01
    # Balanced only if friction pushes the box forward: along its slip, non-dissipative.
    physics = check(pb, sliding_result(pb, speed, +1.0), CLOUD)
    bad = failed(physics)
    assert set(bad) == {"dissipation"}, physics.report()
    F = MASS * speed / pb.dt / 4
    fn_back = W / 4 + F  # the back corners carry more
    expected = F * speed + fn_back * speed * np.cos(np.pi / pb.friction_edges)
    assert bad["dissipation"].value == pytest.approx(expected, rel=1e-6)
    # Without sliding friction in the model there is nothing to check.
    assert "dissipation" not in failed(check(replace(pb, sliding=False), sliding_result(pb, speed, +1.0), CLOUD))


def test_saturated_friction_opposing_the_slip_satisfies_maximal_dissipation():
    pb = problem(goal_x=0.003)
    r = sliding_result(pb, 0.01, +1.0)
    for t in range(1, T):
        r.contact_forces[t][:, 0] = -pb.friction * r.contact_forces[t][:, 2]  # on the cone, opposing
    physics = check(pb, r, CLOUD)
    assert physics.dissipation == pytest.approx(0.0, abs=1e-15)  # (balance fails: no pusher)
    assert "dissipation" not in failed(physics)
    # Below the cone while slipping: not maximal dissipation.
    for t in range(1, T):
        r.contact_forces[t][:, 0] *= 0.5
    assert "dissipation" in failed(check(pb, r, CLOUD))


def test_a_nan_anywhere_fails():
    pb = problem()
    r = resting(pb)
    r.contact_forces[2][1, 2] = np.nan
    bad = failed(check(pb, r, CLOUD))
    assert {"balance_force", "complementarity", "friction_cone"} <= set(bad)
    assert all(np.isnan(bad[n].value) for n in ("balance_force", "complementarity", "friction_cone"))
    r = resting(pb)
    r.pose_array[1, 0] = np.nan
    physics = check(pb, r, CLOUD)
    assert not physics.passes()
    assert {"penetration", "balance_force", "twist_linear", "position_bound"} <= set(failed(physics))
    r = resting(pb)
    r.twists[3, 4] = np.nan
    assert set(failed(check(pb, r, CLOUD))) == {"twist_angular"}


def test_a_twist_inconsistent_with_the_poses_fails():
    pb = problem()
    r = resting(pb)
    r.twists[2, 1] = 1e-3
    bad = failed(check(pb, r, CLOUD))
    assert set(bad) == {"twist_linear"}
    assert bad["twist_linear"].value == pytest.approx(1e-3) and bad["twist_linear"].where == "step 2"


def test_bounds_start_goal_and_reported_points_are_checked():
    pb = replace(problem(), bounds=Bounds(position=BOUNDS.position, velocity=np.array([[-0.01] * 3, [0.01] * 3]),
                                          force=(0.0, 0.2)))
    r = resting(pb)  # W/4 = 0.245 N per corner > 0.2 N
    bad = failed(check(pb, r, CLOUD))
    assert set(bad) == {"force_bound"}
    assert bad["force_bound"].value == pytest.approx(W / 4 - 0.2)
    pb = problem()
    r = resting(pb)
    r.pose_array[-1, 1] += 2e-3  # goal missed by 2 mm (tolerance 1 mm); the box moved
    bad = failed(check(pb, r, CLOUD))
    assert "goal_error" in bad and bad["goal_error"].value == pytest.approx(2e-3)
    assert "twist_linear" in bad  # the result's twists say it did not move
    r = resting(pb)
    r.contact_points[1] = r.contact_points[1] + [0.0, 1e-6, 0.0]
    bad = failed(check(pb, r, CLOUD))
    assert set(bad) == {"reported_points"} and bad["reported_points"].value == pytest.approx(1e-6)


def test_robot_forces_are_rebuilt_at_the_robot_points_and_checked_in_their_cone():
    robot = RobotContact(points=[[-HALF, 0.0, 0.0]], normals=[[1.0, 0.0, 0.0]], friction=0.5)
    pb = problem(robot=robot)
    rf = np.zeros((T, 1, 3))
    r = resting(pb)
    r.robot_forces = rf
    assert check(pb, r, CLOUD).passes()
    # A tangential robot force without normal force: outside the robot's cone (and unbalanced).
    rf2 = rf.copy()
    rf2[1, 0] = [0.0, 0.0, 0.1]
    r.robot_forces = rf2
    bad = failed(check(pb, r, CLOUD))
    assert bad["friction_cone"].value == pytest.approx(0.1)
    assert "balance_force" in bad


def test_tolerances_come_from_the_solver_options():
    from stocs_pin.sqp import ScholtesOptions, SQPOptions
    from stocs_pin.stocs import StocsOptions

    pb = problem()
    options = StocsOptions(penetration_tolerance=2e-3, sqp=SQPOptions(scholtes=ScholtesOptions(
        eps_initial=1e-3, eps_min=1e-5)))
    tol = Tolerances.from_options(pb, options)
    assert tol.penetration == 2e-3
    # eps_min is dimensionless: the row is lam_n phi <= eps_min W L, plus the SQP's scaled
    # row tolerance (tol W L) and the slack residual of s_phi = phi (tol L f_max).
    W, L = pb.weight, pb.body.size
    f_max = pb.bounds.force[1]
    eps_row = 1e-5 * W * L
    assert W * L != pytest.approx(1.0, rel=0.2)  # else a missing scale would go unnoticed
    assert tol.complementarity == pytest.approx(eps_row + 1e-8 * L * (W + f_max), rel=1e-12)
    assert eps_row < tol.complementarity < 1.02 * eps_row  # f_max = 10 N is 7x the weight here
    assert tol.widest_loaded_gap == 5e-5  # the goal of issue 12, on by default
    assert Tolerances.from_options(pb, options.sqp).complementarity == tol.complementarity
    with pytest.raises(ValueError, match="Tolerances.penetration"):
        replace(tol, penetration=float("nan"))
    # A deeper plan fails with the solver's own 1 mm and passes with 2 mm.
    r = resting(pb, lift=-1.5e-3)
    r.contact_forces = [np.zeros((4, 3)) for _ in range(T)]
    assert "penetration" in failed(check(pb, r, CLOUD))
    assert "penetration" not in failed(check(pb, r, CLOUD, options))


# =========================================================================== mesh level
def at(z, x=0.0, y=0.0, rotation=None):
    return [pin.SE3(np.eye(3) if rotation is None else rotation, np.array([x, y, z]))]


def mesh_part(mesh, sdf):
    return EnvironmentPart("mesh", sdf, mesh)


SLAB = shapes.box([1.0, 1.0, 0.2]).transformed(np.eye(3), [0.0, 0.0, -0.1])  # top z = 0
SLAB_SDF = Box(pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.1])), [0.5, 0.5, 0.1])
ENVIRONMENTS = {
    "plane": EnvironmentPart("plane", HalfSpace()),
    "box": EnvironmentPart("box", SLAB_SDF),
    "mesh": mesh_part(SLAB, SLAB_SDF),
}


@pytest.fixture(scope="module")
def baked_slab(tmp_path_factory):
    """The slab as a task's mesh part: a grid SDF baked from the mesh (5 mm cells)."""
    from stocs_pin.geometry.grid import GridSDF

    slab = shapes.box([0.3, 0.3, 0.1]).transformed(np.eye(3), [0.0, 0.0, -0.05])
    sdf = GridSDF.from_mesh(slab, 0.005, cache_dir=tmp_path_factory.mktemp("grid"))
    return mesh_part(slab, sdf)


@pytest.mark.parametrize("kind", [*ENVIRONMENTS, "baked mesh"])
@pytest.mark.parametrize("height", [0.02, 1e-4, -1e-4, -2.5e-3])
def test_mesh_check_of_a_box_at_a_known_height(kind, height, baked_slab):
    """Bottom face ``height`` above (< 0: below) the top surface z = 0."""
    part = baked_slab if kind == "baked mesh" else ENVIRONMENTS[kind]
    result = mesh_check(BOX_MESH, at(HALF + height), [part])
    if height > 0:
        assert result.distance[0] == pytest.approx(height, abs=1e-9)
        assert result.penetration[0] == 0.0
    else:
        assert result.distance[0] == 0.0
        assert result.penetration[0] == pytest.approx(-height, abs=2e-6)


def test_mesh_check_of_a_box_inside_a_box_mesh_by_a_known_depth():
    """A 1 cm cube half-sunk 3 mm into the side wall of a box mesh (directional depth)."""
    wall = shapes.box([0.1, 0.4, 0.4]).transformed(np.eye(3), [0.05, 0.0, 0.0])  # face x = 0
    wall_sdf = Box(pin.SE3(np.eye(3), np.array([0.05, 0.0, 0.0])), [0.05, 0.2, 0.2])
    cube = shapes.box([0.01] * 3)
    result = mesh_check(cube, [pin.SE3(np.eye(3), np.array([-0.005 + 0.003, 0.0, 0.0]))],
                        [mesh_part(wall, wall_sdf)])
    assert result.penetration[0] == pytest.approx(0.003, abs=2e-6)
    # The same with the wall as a Coal box primitive (EPA).
    result = mesh_check(cube, [pin.SE3(np.eye(3), np.array([-0.005 + 0.003, 0.0, 0.0]))],
                        [EnvironmentPart("box", wall_sdf)])
    assert result.penetration[0] == pytest.approx(0.003, abs=1e-9)


def test_mesh_check_against_a_sphere_and_a_union_reports_the_deepest_part():
    ball = EnvironmentPart("sphere", Sphere([0.0, 0.0, -0.5], 0.5))  # top at z = 0
    result = mesh_check(BOX_MESH, at(HALF - 1e-3), [ENVIRONMENTS["plane"], ball])
    assert result.penetration[0] == pytest.approx(1e-3, abs=1e-9)
    lifted_plane = EnvironmentPart("plane", HalfSpace([0, 0, 1], -0.002))
    result = mesh_check(BOX_MESH, at(HALF - 1e-3), [lifted_plane, ball])
    assert result.part[0] == 1


def edge_up():
    """A long box rotated 45 degrees about x: its top edge, along x at y = 0, is a ridge
    at z = 0 (the ridge pokes into the object's bottom face between its corners)."""
    side = 0.1
    rotation = pin.exp3(np.array([np.pi / 4, 0.0, 0.0]))
    centre = np.array([0.0, 0.0, -side / np.sqrt(2)])
    sdf = Box(pin.SE3(rotation, centre), [0.2, side / 2, side / 2])
    mesh = shapes.box([0.4, side, side]).transformed(rotation, centre)
    return sdf, mesh


@pytest.mark.parametrize("as_mesh", [False, True])
def test_an_edge_poking_between_cloud_points_is_caught_by_the_mesh_check_only(as_mesh):
    sdf, mesh = edge_up()
    part = mesh_part(mesh, sdf) if as_mesh else EnvironmentPart("box", sdf)
    depth = 2e-3
    pb = problem(environment=sdf)
    r = resting(pb, lift=-depth)  # the bottom face 2 mm below the ridge
    r.contact_forces = [np.zeros((0, 3)) for _ in range(T)]
    r.contact_indices = [np.zeros(0, np.int64) for _ in range(T)]
    r.contact_points = [np.zeros((0, 3)) for _ in range(T)]
    # The plan is unphysical (nothing holds the box): look at the penetrations only.
    cloud_only = check(pb, r, CLOUD)
    assert cloud_only.penetration == 0.0  # every corner is clear of the ridge
    with_mesh = check(pb, r, CLOUD, mesh=BOX_MESH, environment_parts=[part])
    if as_mesh:
        # The deepest point of the bottom face, above the ridge, is depth sin(45 deg) from
        # the ridge's faces (found on the 1 mm surface samples, a few um short at most).
        expected, atol = depth / np.sqrt(2), 2e-5
    else:
        # Coal's EPA: the translation separating the deepest bottom triangle from the box.
        expected, atol = depth, 1e-9
    assert with_mesh.mesh.penetration == pytest.approx(np.full(T, expected), abs=atol)
    assert with_mesh.mesh.penetration.max() <= depth + 1e-9
    bad = failed(with_mesh)
    assert "mesh_penetration" in bad and "penetration" not in bad  # above the solver's 1 mm
    assert bad["mesh_penetration"].value == pytest.approx(expected, abs=atol)


def test_velocity_angular_velocity_and_position_bounds_fail_by_their_excess():
    bounds = Bounds(position=np.array([[-1.0, -1.0, -1.0], [0.004, 1.0, 1.0]]),
                    velocity=np.array([[-0.02] * 3, [0.02] * 3]), angular_velocity=0.1)
    pb = replace(problem(goal_x=0.003), bounds=bounds)
    r = sliding_result(pb, 0.03, +1.0)  # 3 cm/s > 2 cm/s; ends at x = 9 mm > 4 mm
    bad = failed(check(pb, r, CLOUD))
    assert bad["velocity_bound"].value == pytest.approx(0.01, rel=1e-9)
    assert bad["position_bound"].value == pytest.approx(0.009 - 0.004, rel=1e-9)
    assert "angular_velocity_bound" not in bad
    # Turning at 0.2 rad/s about z: twice the angular bound.
    positions = np.tile([0.0, 0.0, HALF], (T, 1))
    r = resting(pb)
    rotations = [pin.exp3(np.array([0.0, 0.0, 0.2 * pb.dt * t])) for t in range(T)]
    r.pose_array = np.array([pin.SE3ToXYZQUAT(pin.SE3(Rt, x)) for Rt, x in zip(rotations, positions)])
    r.twists[1:, 5] = 0.2
    physics = check(pb, r, CLOUD)
    bad = failed(physics)
    assert bad["angular_velocity_bound"].value == pytest.approx(0.1, rel=1e-9)
    assert physics.twist_angular <= 1e-12  # the twists agree with the rotating poses


def test_exact_distance_and_the_exact_loaded_gap_on_a_baked_mesh(baked_slab):
    from stocs_pin.verify import exact_distance

    heights = np.array([-3e-3, -1e-4, 0.0, 2e-4, 7e-3])
    points = np.stack([np.full(5, 0.01), np.full(5, -0.02), heights], axis=1)
    np.testing.assert_allclose(exact_distance(points, [baked_slab]), heights, atol=1e-9)
    # The union with a plane 2 mm higher: the nearer part wins outside.
    plane = EnvironmentPart("plane", HalfSpace([0, 0, 1], 0.002))
    np.testing.assert_allclose(exact_distance(points[-1:], [baked_slab, plane]), [0.005], atol=1e-9)
    # A box held 1 mm above the slab: the loaded gap on the exact mesh is 1 mm.
    pb = problem(environment=baked_slab.sdf)
    physics = check(pb, resting(pb, lift=1e-3), CLOUD, environment_parts=[baked_slab])
    assert physics.widest_loaded_gap_exact == pytest.approx(1e-3, abs=1e-9)
    assert "widest_loaded_gap_exact" in failed(with_tolerances(physics, widest_loaded_gap=5e-5))
    assert check(pb, resting(pb), CLOUD).widest_loaded_gap_exact is None  # no parts given


def test_exact_distance_keeps_its_sign_inside_a_thin_baked_board(tmp_path):
    """A 6 mm board on a 5 mm grid: a point 1 mm under its top is inside (a sign probe
    1.5 cells deep would come out through the bottom face)."""
    from stocs_pin.geometry.grid import GridSDF
    from stocs_pin.verify import exact_distance

    board = shapes.box([0.2, 0.2, 0.006]).transformed(np.eye(3), [0.0, 0.0, -0.003])  # top z = 0
    part = mesh_part(board, GridSDF.from_mesh(board, 0.005, cache_dir=tmp_path))
    heights = np.array([-1e-3, -2.5e-3, -4e-3, 5e-4, 3e-3])  # -4 mm is 2 mm above the bottom
    points = np.stack([np.full(5, 0.013), np.full(5, 0.021), heights], axis=1)
    expected = np.where(heights < -3e-3, -(heights + 6e-3), heights)  # nearer the bottom face
    np.testing.assert_allclose(exact_distance(points, [part]), expected, atol=1e-9)


def test_robot_force_limit_is_checked():
    """A re-planned problem's per-step robot force limit (robot.py) is part of the check."""
    from dataclasses import replace as dc_replace

    from stocs_pin.stocs import solve, stocs_options_for
    from stocs_pin.tasks import load_builtin
    from stocs_pin.verify import check

    task = load_builtin("box_push")
    result = solve(task.problem, task.points, stocs_options_for(task))
    assert check(task.problem, result, task.points).passes()
    peak = float(np.max(np.einsum("tkj,tkj->tk", result.robot_forces,
                                  np.einsum("tij,kj->tki", np.array([p.rotation for p in result.poses]),
                                            task.problem.robot.normals))))
    tight = dc_replace(task.problem, robot_force_limit=np.full(task.problem.n_steps, 0.5 * peak))
    names = [f.name for f in check(tight, result, task.points).failures()]
    assert "force_bound" in names, names
