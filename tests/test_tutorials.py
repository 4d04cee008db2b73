"""The tutorials run top to bottom (nbclient), each within its time budget, and are
committed without outputs. Each notebook ends with assertions on the physics, so a
wrong plan fails here, not only a crashing cell."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "tutorials"
NOTEBOOKS = sorted(TUTORIALS.glob("*.ipynb"))
#: Per-notebook budget, s (the issue: under 2 minutes on this 2-core machine).
BUDGET = 120.0


def test_the_five_tutorials_exist():
    assert [p.name for p in NOTEBOOKS] == ["01_first_plan.ipynb", "02_oracles.ipynb", "03_your_own_object.ipynb",
                                           "04_robot.ipynb", "05_mesh_environments.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_saved_without_outputs(path):
    nbformat = pytest.importorskip("nbformat")
    book = nbformat.read(path, as_version=4)
    for cell in book.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name}: a cell has outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_tutorial_runs(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    # The kernel imports this checkout's stocs_pin (also when run with PYTHONPATH=$PWD).
    repo = str(TUTORIALS.parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [repo, os.environ.get("PYTHONPATH")])))
    monkeypatch.setenv("STOCS_PIN_CACHE", str(tmp_path / "cache"))
    book = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(book, timeout=BUDGET, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    client.execute()
    elapsed = time.perf_counter() - t0
    assert elapsed < BUDGET, f"{path.name} took {elapsed:.0f} s"
