"""Shared pytest fixtures (keep this file small)."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

#: Read-only benchmark meshes of the paper; tests that need them skip when absent.
PAPER_MODELS = Path(os.environ.get("STOCS_PAPER_MODELS", "/work/shared/models/paper"))

#: The repository root (for the shipped models/ folder).
REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def paper_models() -> Path:
    """The paper's benchmark model folder (never copied into the repo), or skip."""
    if not (PAPER_MODELS / "manipulands").is_dir():
        pytest.skip(f"paper models not found at {PAPER_MODELS} (set STOCS_PAPER_MODELS)")
    return PAPER_MODELS


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def load_tool():
    """``load_tool(name)`` imports ``tools/<name>.py`` (scripts, not a package) as a module."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "tools" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
        try:
            spec.loader.exec_module(module)
        finally:
            sys.modules.pop(spec.name, None)
        return module

    return load
