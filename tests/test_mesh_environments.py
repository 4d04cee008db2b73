"""End-to-end STOCS on mesh environments (baked grids with exact Coal distances for the
index points): a flat board, a wall, a corner, a shelf. Every claim is checked by the
independent verify (which solve_task runs, with the Coal mesh-level check of the object
mesh against the environment mesh) and by exact point-to-mesh distances of the cloud."""

import numpy as np
import pytest

from stocs_pin.stocs import solve_task, stocs_options_for
from stocs_pin.tasks import load_builtin
from stocs_pin.verify import check, mesh_check

MESH_TASKS = ["box_board", "box_wall", "box_corner", "box_shelf", "cylinder_wall", "box_wall_pivot"]


@pytest.fixture(scope="module", params=MESH_TASKS)
def solved(request):
    task = load_builtin(request.param)
    options = stocs_options_for(task)
    return task, options, solve_task(task, options)


def test_mesh_task_solves_and_the_physics_holds(solved):
    task, options, result = solved
    pb = task.problem
    assert all(p.kind == "mesh" for p in task.environment_parts)
    assert result.success, result.message
    # The mesh-level check solve_task ran: the object mesh at each planned pose against the
    # environment mesh, exact Coal distances.
    assert result.verification["mesh_penetration"] <= options.penetration_tolerance
    # Recomputed here from the result alone, with the tolerances of the solver's options.
    phys = check(pb, result, task.points, options)
    assert phys.passes(), phys.failures()
    assert phys.penetration <= options.penetration_tolerance
    assert phys.balance_force <= 1e-6 and phys.balance_torque <= 1e-6
    assert phys.start_error <= pb.start_tolerance + 1e-9 and phys.goal_error <= pb.goal_tolerance + 1e-9


def test_whole_cloud_stays_out_of_the_exact_mesh(solved):
    task, options, result = solved
    env = task.problem.environment
    cloud = np.vstack([task.points, result.refined_points])
    world = np.concatenate([cloud @ X.rotation.T + X.translation for X in result.poses])
    phi, _ = env.evaluate_exact(world)
    assert -phi.min() <= options.penetration_tolerance
    # The grid broad phase and the exact distances agree to a fraction of a cell here.
    assert np.abs(env.distance(world) - phi).max() <= 0.5 * env.resolution


@pytest.mark.parametrize("solved", ["box_wall_pivot"], indirect=True)
def test_box_wall_pivot_turns_about_its_edge_and_ends_on_the_wall(solved):
    """The plan is the move the task names: once the cube tilts, the load on the floor stays
    on the cloud points along the far bottom edge, which hardly slide (a pivot), the robot
    pushes towards the wall throughout, and at the goal the cube's top edge is at the
    wall. Contact points are rebuilt here from the cloud, the indices and the poses (the
    physics of the plan is checked by the test above)."""
    task, _, result = solved
    assert result.success, result.message
    weight = task.problem.body.mass * 9.81
    cloud = np.vstack([task.points, result.refined_points])
    edge_y, wall_y = 0.575, 0.6  # the file's pivot line (far bottom edge) and wall face
    spacing = 0.005  # the file's cloud resolution: no sample lies exactly on the edge
    previous = {}
    for t, (idx, forces) in enumerate(zip(result.contact_indices, result.contact_forces)):
        X = result.poses[t]
        world = cloud[idx] @ X.rotation.T + X.translation
        on_floor = (np.linalg.norm(forces, axis=1) > 0.01 * weight) & (world[:, 2] < 1e-4)
        assert on_floor.any(), f"step {t}: no loaded contact on the floor"
        assert result.robot_forces[t].sum(axis=0)[1] > 0.0, f"step {t}: robot not pushing towards the wall"
        if t == 0:  # the cube at rest on its face: its load anywhere under it
            continue
        assert np.abs(world[on_floor, 1] - edge_y).max() < spacing / 2, f"step {t}: floor load off the edge"
        # A loaded point slides less than 0.5 mm per step, where the near edge rises 2.5 mm.
        current = dict(zip(idx[on_floor].tolist(), world[on_floor]))
        for i in current.keys() & previous.keys():
            assert np.linalg.norm(current[i] - previous[i]) < 5e-4, f"step {t}: point {i} slides"
        previous = current
    # At the goal the cube's far top edge is at the wall face, at most 1 mm in (the mesh
    # tolerance) or short of it; wall.obj is one mesh with the floor, so its mesh distance
    # alone would not tell. The wall carries no load there: the 5 mm cloud has no sample on
    # that edge, its nearest ones stop short of the wall by about 1 mm, so the robot holds
    # the cube (README, Mesh environments).
    X = result.poses[-1]
    top_edge = np.array([[-0.025, 0.025, 0.025], [0.025, 0.025, 0.025]]) @ X.rotation.T + X.translation
    assert np.all(np.abs(top_edge[:, 1] - wall_y) <= 1e-3), top_edge
    goal = mesh_check(task.mesh, result.pose_array[-1:], task.environment_parts)
    assert goal.penetration[0] <= 1e-3
