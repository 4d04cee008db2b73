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


def test_missing_file_is_exit_code_2_naming_the_file(capsys, tmp_path):
    missing = tmp_path / "nope.obj"
    assert main(["geometry", str(missing)]) == 2
    assert "nope.obj" in capsys.readouterr().err


def test_demo_solves(capsys):
    assert main(["-q", "demo", "--distance", "0.1"]) == 0
    assert "converged" in capsys.readouterr().out
