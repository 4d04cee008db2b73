"""A stopped solve continues from its checkpoint to the plan the uninterrupted solve gives."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from stocs_pin.checkpoint import checkpoint_path, load_checkpoint, solve_digest
from stocs_pin.cli import main
from stocs_pin.stocs import solve, stocs_options_for
from stocs_pin.tasks import load_builtin


class Killed(Exception):
    """Stands for a signal or a crash in the middle of a solve."""


def _solve(task, options, **kwargs):
    return solve(task.problem, task.points, options, object_mesh=task.mesh,
                 environment_parts=task.environment_parts, **kwargs)


def _assert_same_plan(a, b):
    assert a.status == b.status and a.success == b.success
    assert [it.sqp_iterations for it in a.iterations] == [it.sqp_iterations for it in b.iterations]
    np.testing.assert_array_equal(a.pose_array, b.pose_array)
    np.testing.assert_array_equal(a.twists, b.twists)
    for x, y in zip(a.contact_indices, b.contact_indices, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a.contact_forces, b.contact_forces, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def box_push():
    """box_push with a QP budget of 2 per outer iteration: it then takes two outer
    iterations, the second resuming the relaxed solve the budget stopped."""
    task = load_builtin("box_push")
    options = stocs_options_for(task, inner_iterations=2)
    full = _solve(task, options)
    assert full.outer_iterations == 2 and full.success
    return task, options, full


def test_a_killed_solve_resumes_to_the_same_plan(box_push, tmp_path):
    task, options, full = box_push
    stem = tmp_path / "run"
    calls = []

    def kill_in_the_second_iteration(log, cap):
        calls.append(log.iteration)
        if log.iteration == 2:
            raise Killed

    with pytest.raises(Killed):
        _solve(task, options, checkpoint=stem, progress=kill_in_the_second_iteration)
    state = load_checkpoint(stem, solve_digest(task.problem, task.points, options, task.mesh,
                                               task.environment_parts))
    assert state.completed == 1 and len(state.logs) == 1 and state.elapsed > 0
    assert [p.name for p in tmp_path.iterdir()] == ["run.npz"]  # one file, no temporary left
    resumed = _solve(task, options, checkpoint=stem, resume=True, progress=lambda log, cap: calls.append(log.iteration))
    assert calls == [1, 2, 2]  # the resumed solve starts at the second outer iteration
    _assert_same_plan(resumed, full)
    assert resumed.time >= state.elapsed  # the time already spent counts


def test_a_solve_stopped_by_its_cap_goes_on_with_a_higher_one(tmp_path):
    task = load_builtin("box_push")
    # One QP per outer iteration: the first inner solve ends at its budget, unconverged.
    options = stocs_options_for(task, inner_iterations=1)
    full = _solve(task, options)
    assert full.outer_iterations == 2 and full.success
    stem = tmp_path / "capped"
    capped = _solve(task, replace(options, max_outer_iterations=1), checkpoint=stem)
    assert capped.status == "iteration_limit" and not capped.success
    # The cap, the time limit and verbosity may change on resuming.
    resumed = _solve(task, replace(options, verbose=True, time_limit=600.0), checkpoint=stem, resume=True)
    _assert_same_plan(resumed, full)


def test_a_killed_solve_on_two_environment_parts_resumes_to_the_same_plan(tmp_path):
    task = load_builtin("edge_wall_slide")  # floor and wall: contacts coded per part
    assert len(task.problem.environment.contact_parts) == 2
    options = stocs_options_for(task, inner_iterations=2)
    full = _solve(task, options)
    assert full.outer_iterations == 2
    stem = tmp_path / "edge"

    def kill(log, cap):
        if log.iteration == 2:
            raise Killed

    with pytest.raises(Killed):
        _solve(task, options, checkpoint=stem, progress=kill)
    _assert_same_plan(_solve(task, options, checkpoint=stem, resume=True), full)


def _checkpoint_after_one_iteration(task, options, stem):
    def kill(log, cap):
        if log.iteration == 2:
            raise Killed

    with pytest.raises(Killed):
        _solve(task, options, checkpoint=stem, progress=kill)


def test_a_checkpoint_of_another_solve_or_a_broken_one_is_refused(box_push, tmp_path):
    task, options, _ = box_push
    stem = tmp_path / "run"
    _checkpoint_after_one_iteration(task, options, stem)
    with pytest.raises(ValueError, match=r"run\.npz: a checkpoint of another solve"):
        _solve(task, replace(options, inner_iterations=3), checkpoint=stem, resume=True)
    with pytest.raises(ValueError, match="another solve"):
        _solve(load_builtin("box_push", seed=1), options, checkpoint=stem, resume=True)
    with pytest.raises(ValueError, match="resume=True needs the checkpoint"):
        _solve(task, options, resume=True)
    with pytest.raises(FileNotFoundError, match=r"checkpoint file .*absent\.npz does not exist"):
        _solve(task, options, checkpoint=tmp_path / "absent", resume=True)
    file = tmp_path / "run.npz"
    with np.load(file) as data:
        good = {k: data[k] for k in data.files}

    def rewrite(**changes):
        arrays, summary = dict(good), json.loads(good["summary_json"].tobytes().decode())
        for key, value in changes.items():
            if value is None:
                summary.pop(key)
            else:
                summary[key] = value
        arrays["summary_json"] = np.frombuffer(json.dumps(summary).encode(), dtype=np.uint8)
        np.savez(file, **arrays)

    rewrite(logs=None)
    with pytest.raises(ValueError, match=r"run\.npz: incomplete checkpoint, key 'logs' is missing"):
        _solve(task, options, checkpoint=stem, resume=True)
    rewrite(completed=2)  # state of one iteration claiming two
    with pytest.raises(ValueError, match=r"run\.npz: inconsistent checkpoint \(after 2 outer iterations: 1 logs"):
        _solve(task, options, checkpoint=stem, resume=True)
    rewrite(version="0.0.1")
    with pytest.raises(ValueError, match=r"run\.npz: written by stocs_pin 0\.0\.1"):
        _solve(task, options, checkpoint=stem, resume=True)
    file.write_bytes(b"not an archive")
    with pytest.raises(ValueError, match=r"run\.npz: not a readable checkpoint"):
        _solve(task, options, checkpoint=stem, resume=True)


def test_checkpoint_names_and_digest():
    assert checkpoint_path("out/run") == checkpoint_path("out/run.npz") == Path("out/run.npz")
    assert checkpoint_path("out/run.seed1") == Path("out/run.seed1.npz")  # a dot is not a suffix to drop
    task = load_builtin("box_push")
    options = stocs_options_for(task)

    def digest(problem=task.problem, opts=options):
        return solve_digest(problem, task.points, opts, task.mesh, task.environment_parts)

    assert digest() == digest(opts=replace(options, time_limit=5.0, max_outer_iterations=3, verbose=True,
                                           exact_gradient_retry=False))
    assert digest() != digest(opts=replace(options, inner_iterations=3))
    assert digest() != digest(opts=replace(options, distance_gradient="exact"))  # a retry's own checkpoint
    assert digest() != digest(problem=replace(task.problem, robot_force_limit=np.full(task.problem.n_steps, 5.0)))


def test_cli_resume_errors_are_exit_code_2(box_push, tmp_path, capsys):
    task, options, _ = box_push
    assert main(["solve", "box_push", "-q", "--resume"]) == 2
    assert "--resume needs --checkpoint" in capsys.readouterr().err
    assert main(["solve", "box_push", "-q", "--checkpoint", str(tmp_path / "none"), "--resume"]) == 2
    assert "checkpoint file " in capsys.readouterr().err
    stem = tmp_path / "api"
    _checkpoint_after_one_iteration(task, options, stem)  # a QP budget the CLI does not use
    assert main(["solve", "box_push", "-q", "--checkpoint", str(stem), "--resume"]) == 2
    assert "a checkpoint of another solve" in capsys.readouterr().err


def test_a_killed_solve_resumes_after_a_tight_restart(paper_models, tmp_path):
    """plane_drug's first inner solve ends relaxed, and the loop starts the homotopy again
    from the interpolated poses (StocsOptions.tight_restart): killed in the outer iteration
    after that restart, the solve resumes to the uninterrupted plan."""
    from stocs_pin.oracle import OracleKind
    from stocs_pin.paper.mapping import load_paper_tasks

    drug = load_paper_tasks(paper_models, names=["plane_drug"])["plane_drug"]
    options = drug.stocs_options(OracleKind.TAMVO_SD_TS)
    kw = dict(object_mesh=drug.task.mesh, environment_parts=drug.task.environment_parts)
    full = solve(drug.problem, drug.points, options, **kw)
    assert full.success and full.outer_iterations >= 3
    assert full.iterations[0].sqp_status == "relaxed"  # the restart follows it
    stem = tmp_path / "drug"

    def kill(log, cap):
        if log.iteration == 2:
            raise Killed

    with pytest.raises(Killed):
        solve(drug.problem, drug.points, options, checkpoint=stem, progress=kill, **kw)
    state = load_checkpoint(stem, solve_digest(drug.problem, drug.points, options, drug.task.mesh,
                                               drug.task.environment_parts))
    assert state.completed == 1 and state.restart_eps is not None and state.restarted_at == 2
    _assert_same_plan(solve(drug.problem, drug.points, options, checkpoint=stem, resume=True, **kw), full)


def test_a_killed_solve_resumes_after_a_mesh_refinement(tmp_path):
    """box_pivot with a sparse 15 mm cloud: after the first outer iteration, surface samples
    between its points sink, join the cloud and the index sets (the mesh refinement), and
    the loop goes on; killed in the next iteration, the solve resumes with the grown cloud
    to the uninterrupted plan."""
    from stocs_pin.geometry.pointcloud import sample_surface
    from stocs_pin.touch import touch_vertices

    task = load_builtin("box_pivot")
    sparse = sample_surface(task.mesh, 0.015, seed=3)
    options = stocs_options_for(task)
    kw = dict(object_mesh=task.mesh, environment_parts=task.environment_parts)
    full = solve(task.problem, sparse, options, **kw)
    assert full.success and full.outer_iterations >= 3
    stem = tmp_path / "pivot"

    def kill(log, cap):
        if log.iteration == 2:
            raise Killed

    with pytest.raises(Killed):
        solve(task.problem, sparse, options, checkpoint=stem, progress=kill, **kw)
    state = load_checkpoint(stem, solve_digest(task.problem, sparse, options, task.mesh, task.environment_parts))
    touching = touch_vertices(task.problem, task.mesh.vertices, sparse, options.loaded_gap_tolerance)
    assert state.completed == 1
    assert len(state.cloud) == len(sparse) + len(full.refined_points) > len(sparse) + len(touching)  # refined
    _assert_same_plan(solve(task.problem, sparse, options, checkpoint=stem, resume=True, **kw), full)


def test_a_relaxed_solve_at_the_cap_resumes_with_a_higher_one(tmp_path):
    """box_pivot with a sparse 15 mm cloud and 2 QPs per outer iteration: at outer iteration 2
    the inner solve is relaxed and stopped by its budget, which a higher cap would resume,
    and mesh samples sink. Under a cap of 2 the solve ends there unfinished, without the
    mesh refinement that a higher cap would not make at that iteration (before, the samples
    joined and the checkpoint held a cloud no uninterrupted solve has). Resumed with a cap
    of 4, the solve gives the uncapped plan."""
    from stocs_pin.geometry.pointcloud import sample_surface

    task = load_builtin("box_pivot")
    sparse = sample_surface(task.mesh, 0.015, seed=3)
    options = replace(stocs_options_for(task), inner_iterations=2, max_outer_iterations=4)
    kw = dict(object_mesh=task.mesh, environment_parts=task.environment_parts)
    full = solve(task.problem, sparse, options, **kw)
    assert [it.sqp_status for it in full.iterations][:2] == ["iteration_limit", "relaxed"]
    stem = tmp_path / "capped"
    capped = solve(task.problem, sparse, replace(options, max_outer_iterations=2), checkpoint=stem, **kw)
    assert capped.outer_iterations == 2 and capped.iterations[-1].sqp_status == "relaxed"
    assert len(capped.refined_points) == 0 and capped.status == "iteration_limit" and not capped.success
    state = load_checkpoint(stem, solve_digest(task.problem, sparse, options, task.mesh, task.environment_parts))
    assert state.completed == 2 and len(state.cloud) == len(capped.solver_cloud(sparse))
    _assert_same_plan(solve(task.problem, sparse, options, checkpoint=stem, resume=True, **kw), full)
