"""Shared pytest fixtures (keep this file small)."""

from __future__ import annotations

import os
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
