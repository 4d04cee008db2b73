"""`stocs-pin solve` options users reach for: --time-limit, --max-outer, --seed,
--distance-gradient, and -q / -v after the subcommand as well as before; exit codes and
--help."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stocs_pin.cli import build_parser, main
from stocs_pin.stocs import TIME_LIMIT, StocsOptions, solve_task
from stocs_pin.tasks import TaskError, load_builtin, load_task


def test_solve_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["solve", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--time-limit SECONDS", "--max-outer N", "--seed N", "--distance-gradient {contact,exact}",
                 "-q, --quiet", "-v, --verbose"):
        assert flag in out, flag
    assert "exit codes" in out


@pytest.mark.parametrize("argv, message", [
    (["--time-limit", "0"], "argument --time-limit: must be > 0"),
    (["--time-limit", "abc"], "argument --time-limit: expected a float"),
    (["--max-outer", "0"], "argument --max-outer: must be > 0"),
    (["--max-outer", "1.5"], "argument --max-outer: expected a int"),
    (["--seed", "-1"], "argument --seed: must be >= 0"),
    (["--distance-gradient", "face"], "argument --distance-gradient: invalid choice: 'face'"),
])
def test_bad_option_values_are_usage_errors(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(["solve", "box_push", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_and_verbose_on_either_side_of_the_subcommand(where):
    parser = build_parser()
    argv = ["-q", "-vv", "solve", "box_push"] if where == "before" else ["solve", "box_push", "-q", "-vv"]
    args = parser.parse_args(argv)
    assert (args.verbose + args.verbose_after, args.quiet or args.quiet_after) == (2, True)


def test_quiet_after_the_subcommand_silences_the_header(capsys):
    assert main(["solve", "box_push", "-q"]) == 0
    quiet = capsys.readouterr().out
    assert main(["solve", "box_push"]) == 0
    loud = capsys.readouterr().out
    assert "box_push: 600 points" in loud and "box_push:" not in quiet
    assert "success     True" in quiet and "check       passed" in quiet


def test_verbose_after_the_subcommand_logs_outer_iterations(capsys, caplog):
    caplog.set_level("INFO", logger="stocs_pin")
    assert main(["solve", "box_push", "-v"]) == 0
    assert any("outer" in r.getMessage() and "idx/step" in r.getMessage() for r in caplog.records)


def test_time_limit_stops_the_solve_cleanly(capsys):
    assert main(["solve", "box_push", "--time-limit", "0.001"]) == 1
    out = capsys.readouterr().out
    assert "time limit 0.001 s" in out
    assert "success     False (time_limit: time limit of 0.001 s reached after 1 outer iterations)" in out
    assert "check       " in out  # the partial plan is still checked and reported


def test_time_limit_interrupts_the_inner_solve():
    """The limit stops the SQP after its first accepted step (the interrupt hook), not only
    between outer iterations: the unlimited solve takes more QPs in its one outer iteration."""
    task = load_builtin("box_push")
    free = solve_task(task)
    limited = solve_task(task, StocsOptions(time_limit=1e-3))
    assert free.success and free.iterations[0].sqp_iterations > 1
    assert limited.status == TIME_LIMIT and not limited.success
    assert limited.outer_iterations == 1 and limited.iterations[0].sqp_iterations == 1
    assert limited.iterations[0].sqp_status == "interrupted"
    assert limited.verification is not None  # checked like any other plan
    with pytest.raises(ValueError, match="time_limit must be > 0"):
        StocsOptions(time_limit=0.0)


def test_distance_gradient_reaches_the_solver_options(monkeypatch, capsys):
    """``--distance-gradient`` offers the solver's choices and sets StocsOptions' (and then
    no retry with the other)."""
    from stocs_pin import stocs
    from stocs_pin.mpcc import DISTANCE_GRADIENTS

    for choice in DISTANCE_GRADIENTS:
        args = build_parser().parse_args(["solve", "box_push", "--distance-gradient", choice])
        assert args.distance_gradient == choice
    seen = []

    def capture(task, options, **kwargs):
        seen.append((options.distance_gradient, options.exact_gradient_retry))
        return solve_task(task, options, **kwargs)

    monkeypatch.setattr(stocs, "solve_task", capture)
    assert main(["solve", "box_push", "-q", "--distance-gradient", "exact"]) == 0
    assert main(["solve", "box_push", "-q", "--distance-gradient", "contact"]) == 0
    assert main(["solve", "box_push", "-q"]) == 0
    # A gradient chosen is the one used; by default the contact normal, retried with exact.
    assert seen == [("exact", False), ("contact", False), ("contact", True)]


def test_max_outer_caps_the_outer_loop(capsys):
    """box_push with MVO needs several outer iterations (one point per step cannot hold the
    box); capped at 1 it stops at the cap, exit 1. (box_step, used before, now ends its
    first outer iteration at a looser relaxation: issue 12.)"""
    assert main(["solve", "box_push", "--oracle", "MVO", "--max-outer", "1"]) == 1
    out = capsys.readouterr().out
    assert "at most 1 outer iterations" in out
    assert "success     False (iteration_limit: outer iteration limit reached)" in out
    assert "outer       1 iterations" in out


def test_seed_resamples_the_cloud_and_show_rebuilds_it(capsys, tmp_path):
    default, seeded = load_builtin("box_push"), load_builtin("box_push", seed=7)
    assert default.seed == 0 and seeded.seed == 7
    assert not np.array_equal(default.points, seeded.points)
    assert main(["solve", "box_push", "--seed", "7", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "seed 7" in out
    assert json.loads((tmp_path / "box_push.json").read_text())["provenance"]["task_seed"] == 7
    # show rebuilds the task with the result's seed (its digest matches) and draws it.
    assert main(["show", str(tmp_path / "box_push.json"), "--html", str(tmp_path / "a.html")]) == 0
    assert (tmp_path / "a.html").is_file()


def test_seed_of_a_point_cloud_task_is_an_error(tmp_path, capsys):
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(300, 3))
    cloud = 0.05 * cloud / np.linalg.norm(cloud, axis=1, keepdims=True)
    np.save(tmp_path / "ball.npy", cloud)
    (tmp_path / "ball.toml").write_text(
        'name = "ball"\n[object]\npoints = "ball.npy"\nmass = 0.1\ncom = [0, 0, 0]\n'
        "inertia = [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-4]]\n"
        '[[environment]]\ntype = "plane"\n[start]\nposition = [0, 0, 0.05]\n'
        "quaternion_xyzw = [0, 0, 0, 1]\n[goal]\nposition = [0.1, 0, 0.05]\n"
        "quaternion_xyzw = [0, 0, 0, 1]\n")
    assert load_task(tmp_path / "ball.toml").seed is None
    with pytest.raises(TaskError, match=r"ball.toml: \[object\] is a point cloud: a sampling seed"):
        load_task(tmp_path / "ball.toml", seed=1)
    assert main(["solve", str(tmp_path / "ball.toml"), "--seed", "1"]) == 2
    assert "a sampling seed applies only to a mesh object" in capsys.readouterr().err


def test_global_flags_before_bench_reach_it(capsys):
    assert main(["-q", "bench", "--help"]) == 0
    assert "--points {paper,resolution}" in capsys.readouterr().out
    assert main(["-q", "bench", "--loops", "nope"]) == 2
    assert "--loops: unknown loop 'nope'" in capsys.readouterr().err


def test_results_without_a_recorded_seed_still_load():
    from stocs_pin.provenance import Provenance

    prov = Provenance.of(load_builtin("box_push", seed=4), StocsOptions())
    data = prov.as_dict()
    assert data["task_seed"] == 4
    del data["task_seed"]  # a result written before the seed was recorded
    assert Provenance.from_dict(data, "old.json").task_seed is None
    del data["task_digest"]
    with pytest.raises(ValueError, match="old.json: key 'provenance' lacks task_digest"):
        Provenance.from_dict(data, "old.json")
