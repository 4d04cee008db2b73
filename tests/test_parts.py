"""One contact per environment part: a point near a floor and a wall is in contact with both."""

import numpy as np
import pinocchio as pin

from stocs_pin.geometry.sdf import Box, HalfSpace, Union
from stocs_pin.mpcc import InnerMPCC
from stocs_pin.problem import TrajectoryProblem
from stocs_pin.sqp import PAPER_SCHOLTES, SQPOptions
from stocs_pin.stocs import _contacts, solve, stocs_options_for
from stocs_pin.tasks import load_builtin
from stocs_pin.verify import check


def corner_of_primitives():
    """Floor z <= 0 and two walls (from y = 0.6 and from x = 0.7) as three parts."""
    floor = HalfSpace((0, 0, 1), 0.0)
    wall_y = Box(pin.SE3(np.eye(3), np.array([0.35, 0.625, 0.0])), [0.4, 0.025, 0.15])
    wall_x = Box(pin.SE3(np.eye(3), np.array([0.725, 0.3, 0.0])), [0.025, 0.35, 0.15])
    return Union([floor, wall_y, wall_x])


def test_contacts_expand_by_part_and_only_grow():
    env = corner_of_primitives()
    task = load_builtin("box_corner")
    pb = task.problem
    problem = TrajectoryProblem(env, pb.body, pb.robot, pb.start, pb.goal, n_steps=2, bounds=pb.bounds)
    cloud = np.array([[0.025, 0.025, -0.025],   # at the goal: in the corner of floor and both walls
                      [0.0, 0.0, -0.025],       # bottom centre: floor only
                      [0.025, 0.0, 0.0]])       # +x face centre: the x-wall only
    it = InnerMPCC(problem, [np.zeros((0, 3))] * 2).initial_iterate()
    it.positions[:] = pb.goal.translation
    it.rotations[:] = pb.goal.rotation
    sets = [np.array([0, 1, 2]), np.array([1])]
    out = _contacts(problem, cloud, sets, [np.zeros(0, np.int64)] * 2, it, reach=2e-3)
    n = 3
    assert sorted((out[0] // n).tolist()) == [0, 0, 0, 1, 2]
    assert sorted((out[0][out[0] // n == 0] % n).tolist()) == [0, 1, 2]  # floor and both walls
    assert (out[0][out[0] // n == 1] % n).tolist() == [0]
    assert (out[0][out[0] // n == 2] % n).tolist() == [2]
    assert (out[1] % n).tolist() == [0]
    # Only appended: a second call with a grown set keeps the old codes first.
    again = _contacts(problem, cloud, [np.array([0, 1, 2]), np.array([1, 0])], out, it, reach=2e-3)
    assert np.array_equal(again[0], out[0]) and np.array_equal(again[1][:1], out[1])
    assert len(again[1]) == 4


def test_box_pushed_into_a_corner_of_three_parts():
    """box_corner's motion against floor and walls given as three primitives: contacts
    with two or three parts at one point appear, and the plan passes the check, whose
    cones and complementarity use each contact's own part."""
    task = load_builtin("box_corner")
    pb = task.problem
    problem = TrajectoryProblem(corner_of_primitives(), pb.body, pb.robot, pb.start, pb.goal,
                                pb.start_tolerance, pb.goal_tolerance, pb.n_steps, pb.dt, pb.friction,
                                pb.friction_edges, pb.sliding, pb.quasi_dynamic, pb.bounds)
    # About contacts on several parts, not contact quality: the loose relaxation (issue 12:
    # the default homotopy stops at eps 1e-4 here, forces across 0.45 mm gaps).
    options = stocs_options_for(task, sqp=SQPOptions(scholtes=PAPER_SCHOLTES), loaded_gap_tolerance=float("inf"))
    result = solve(problem, task.points, options)
    assert result.success, result.message
    assert result.contact_parts is not None
    multi = [t for t, idx in enumerate(result.contact_indices) if len(np.unique(idx)) < len(idx)]
    assert multi, "no point was in contact with two parts"
    physics = check(problem, result, task.points, options)
    assert physics.passes(), physics.failures()
    # Recomputed here: every loaded contact's force lies in the cone of its own part.
    for t in range(problem.n_steps):
        p = np.asarray(result.contact_points[t])
        for j, part in enumerate(problem.environment.contact_parts):
            rows = np.asarray(result.contact_parts[t]) == j
            if not rows.any():
                continue
            _, n = part.evaluate(p[rows])
            f = np.asarray(result.contact_forces[t])[rows]
            fn = np.einsum("ij,ij->i", f, n)
            ft = np.linalg.norm(f - fn[:, None] * n, axis=1)
            assert np.all(ft <= problem.friction * fn + 1e-6) and np.all(fn >= -1e-9), (t, j)
