"""The command line behaves like a Unix tool: --help, exit codes, clear errors."""

from pathlib import Path

import pytest

from stocs_pin.cli import main

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "stocs-pin" in capsys.readouterr().out


def test_geometry_on_a_built_in_model(capsys):
    assert main(["geometry", str(MODELS / "objects" / "box.obj"), "--resolution", "0.01"]) == 0
    out = capsys.readouterr().out
    assert "watertight True" in out and "mass" in out
    # 12 edges in 5 segments of 1 cm, each corner once: 12 * 6 - 16.
    assert "sharp edges   56 points on the edges turning by more than 30 deg" in out


def test_missing_file_is_exit_code_2_naming_the_file(capsys, tmp_path):
    missing = tmp_path / "nope.obj"
    assert main(["geometry", str(missing)]) == 2
    assert "nope.obj" in capsys.readouterr().err


def test_solve_a_builtin_task_then_show_it(capsys, tmp_path):
    assert main(["solve", "box_push", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "success     True" in out
    assert "check       passed" in out and "mesh penetration" in out
    assert (tmp_path / "box_push.npz").is_file() and (tmp_path / "box_push.json").is_file()
    assert main(["show", str(tmp_path / "box_push.json")]) == 0
    out = capsys.readouterr().out
    assert "quaternion xyzw" in out and "check       passed" in out


def test_a_plan_that_fails_the_check_prints_the_failures_and_exits_1(capsys, monkeypatch):
    """The solve converges, but with a zero balance tolerance the independent check fails
    (box_push now touches exactly, so a loaded-gap tolerance no longer makes it fail): the
    CLI must list the failure (value and tolerance) and exit 1."""
    from stocs_pin import verify

    original = verify.Tolerances.from_options.__func__

    def strict(cls, problem, options=None, **overrides):
        return original(cls, problem, options, balance_force=0.0, **overrides)

    monkeypatch.setattr(verify.Tolerances, "from_options", classmethod(strict))
    assert main(["solve", "box_push"]) == 1
    out = capsys.readouterr().out
    assert "success     False (check_failed" in out
    assert "check       FAILED" in out
    assert "failed    balance_force = " in out and "> 0.000e+00" in out


def test_bad_task_and_bad_oracle_are_exit_code_2(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nfoo = 1\n')
    assert main(["solve", str(bad)]) == 2
    assert "bad.toml" in capsys.readouterr().err
    assert main(["solve", "box_push", "--oracle", "best"]) == 2
    assert "unknown oracle" in capsys.readouterr().err
    # A mistyped built-in name is not taken for a file name.
    assert main(["solve", "box_psh"]) == 2
    assert "unknown built-in task 'box_psh' (did you mean 'box_push'?)" in capsys.readouterr().err


def test_written_files_have_ordinary_permissions(tmp_path):
    """Atomic writes must not leave results readable by their owner only (mkstemp's 0600)."""
    import os

    from stocs_pin.fileio import atomic_write

    umask = os.umask(0o022)
    try:
        atomic_write(tmp_path / "r.json", lambda f: f.write(b"{}"))
    finally:
        os.umask(umask)
    assert (tmp_path / "r.json").stat().st_mode & 0o777 == 0o644


def test_robot_replan_saves_the_replanned_result_beside_the_original(capsys, tmp_path, monkeypatch):
    """`stocs-pin robot RESULT --replan`: when STOCS was solved again, the re-planned result
    is saved (RESULT_replanned) with its arm plan; the original result is left alone."""
    import stocs_pin.robot as robot
    from stocs_pin.stocs import StocsResult

    assert main(["solve", "box_push", "--out", str(tmp_path), "-q"]) == 0
    original = (tmp_path / "box_push.npz").read_bytes()
    real = robot.replan_for_robot

    def replanned_once(result, task, arm, base, options):
        out = real(result, task, arm, base, options)
        return robot.ReplanResult(out.plan, result, out.success, 1, out.limits, "re-planned (test)")

    monkeypatch.setattr(robot, "replan_for_robot", replanned_once)
    code = main(["robot", str(tmp_path / "box_push.json"), "--task", "box_push", "--replan"])
    assert code == 0, capsys.readouterr().out
    assert (tmp_path / "box_push.npz").read_bytes() == original
    StocsResult.load(tmp_path / "box_push_replanned.json")
    assert (tmp_path / "box_push_replanned_arm.json").is_file()
