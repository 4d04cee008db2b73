"""A regular (non-editable) install carries the built-in tasks and models.

The wheel is built from a copy of the source (so no build/ or egg-info lands in the
repository), then installed into a scratch folder and imported from there in a fresh
interpreter: MODELS_DIR must resolve inside that install and a built-in task must load.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from stocs_pin.tasks import MODELS_DIR, TASKS_DIR, builtin_tasks


def test_models_dir_resolves_in_the_source_tree(repo_root):
    assert MODELS_DIR == repo_root / "models"
    assert TASKS_DIR == MODELS_DIR / "tasks"
    assert "box_push" in builtin_tasks()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory, repo_root) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(repo_root / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("stocs_pin", "models"):
        shutil.copytree(repo_root / name, src / name, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(src)]
    if all(importlib.util.find_spec(m) is not None for m in ("setuptools", "wheel")):
        cmd.insert(4, "--no-build-isolation")  # offline and fast when the backend is at hand
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    wheels = list(out.glob("stocs_pin-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_wheel_carries_every_task_file_and_mesh(wheel, repo_root):
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = [p for p in (repo_root / "models").rglob("*") if p.is_file()]
    assert len(shipped) > 10
    for path in shipped:
        assert "stocs_pin/models/" + path.relative_to(repo_root / "models").as_posix() in names, path
    assert "stocs_pin/viz/scene.py" in names and "stocs_pin/geometry/grid.py" in names


def test_installed_wheel_loads_builtin_tasks(wheel, tmp_path):
    target = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                           str(wheel)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    code = (
        "import stocs_pin, stocs_pin.tasks as t;"
        "task = t.load_builtin('box_step', cache_dir=r'%s');"
        "print(stocs_pin.__file__); print(t.MODELS_DIR); print(task.n_points, len(t.builtin_tasks()))"
    ) % (tmp_path / "cache")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(target)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    package_file, models_dir, counts = proc.stdout.split("\n")[:3]
    assert Path(package_file).is_relative_to(target), package_file
    assert Path(models_dir) == target / "stocs_pin" / "models"
    n_points, n_tasks = map(int, counts.split())
    assert n_points > 0 and n_tasks == len(builtin_tasks())
