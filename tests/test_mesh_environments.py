"""End-to-end STOCS on mesh environments (baked grids with exact Coal distances for the
index points): a flat board, a wall, a corner, a shelf. Every claim is checked by the
independent verify (which solve_task runs, with the Coal mesh-level check of the object
mesh against the environment mesh) and by exact point-to-mesh distances of the cloud."""

import numpy as np
import pytest

from stocs_pin.stocs import solve_task, stocs_options_for
from stocs_pin.tasks import load_builtin
from stocs_pin.verify import check

MESH_TASKS = ["box_board", "box_wall", "box_corner", "box_shelf", "cylinder_wall", "book_wall_pivot"]


#: Mesh tasks on which the default homotopy does not reach true contact (issue 12): the
#: stage at eps 1e-4 stalls, the plan stops at 1e-2 and fails the loaded-gap goal. Strict
#: xfail: move a task out once it passes.
NOT_YET_IN_CONTACT = {"book_wall_pivot"}


@pytest.fixture(scope="module", params=MESH_TASKS)
def solved(request):
    task = load_builtin(request.param)
    options = stocs_options_for(task)
    return task, options, solve_task(task, options)


def test_mesh_task_solves_and_the_physics_holds(solved):
    task, options, result = solved
    if task.name in NOT_YET_IN_CONTACT:
        assert not result.success and "widest_loaded_gap" in result.message, result.message
        pytest.xfail(f"issue 12: {task.name} does not reach true contact: {result.message[:160]}")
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
