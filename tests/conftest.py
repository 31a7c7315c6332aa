"""Shared test fixtures: paths to ``../shared`` (skipped with a reason when it is absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".cache" / "numba"))
# OpenMP threads that spin while waiting starve each other when pytest-xdist workers share the cores.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found: the shared fixtures/data live beside the checkout, not in the project")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(SHARED)


@pytest.fixture(scope="session")
def conformance_dir() -> Path:
    return _require(SHARED / "conformance")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return _require(SHARED / "data")


@pytest.fixture(scope="session")
def protocols_dir() -> Path:
    return _require(SHARED / "protocols")


@pytest.fixture(autouse=True)
def _loud_console():
    """CLI tests run with --quiet in-process; restore normal console output for the next test."""
    yield
    from twoxplat import console

    console.set_quiet(False)
