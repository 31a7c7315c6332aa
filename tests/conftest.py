"""Shared test fixtures: paths to ``../shared`` (skipped with a reason when it is absent).

With ``TWOXPLAT_REQUIRE_SHARED=1`` in the environment (set by ``.ci/run``) a missing shared folder fails the tests
that need it instead, so that CI cannot pass by skipping every fixture comparison.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".cache" / "numba"))
# Other caches of ours (weight-file digests) stay in the checkout too, not in the developer's home.
os.environ.setdefault("XDG_CACHE_HOME", str(REPO / ".cache"))
# OpenMP threads that spin while waiting starve each other when pytest-xdist workers share the cores.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


REQUIRE_SHARED_ENV = "TWOXPLAT_REQUIRE_SHARED"


def _require(path: Path) -> Path:
    """``path`` if it exists; else skip the test, or fail it when ``TWOXPLAT_REQUIRE_SHARED=1``."""
    if not path.exists():
        reason = f"{path} not found: the shared fixtures/data live beside the checkout, not in the project"
        if os.environ.get(REQUIRE_SHARED_ENV, "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(f"{reason} ({REQUIRE_SHARED_ENV} is set, so this is an error, not a skip)", pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def require_shared():
    """The check behind the shared-folder fixtures below, for tests of the skip / fail policy itself."""
    return _require


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _require(SHARED)


@pytest.fixture(scope="session")
def close():
    """``close(actual, expected)``: the pure-function tolerance of conformance/README.md §6,
    ``|a - b| <= 1e-5 + 1e-5 |b|``, with equal shapes."""
    import torch

    def check(a, b, rtol=1e-5, atol=1e-5):
        assert a.shape == b.shape, (a.shape, b.shape)
        assert torch.all((a - b).abs() <= atol + rtol * b.abs()), (a - b).abs().max()

    return check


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
def _cli_output():
    """Each test sees the library's messages as a user of the command line does: ``[2xplat] ...`` lines on stderr
    (``twoxplat.console.output``, as ``2xplat`` installs it for a command). Nothing outlives the test, and a CLI run
    in-process (--quiet or not) restores this on return. A module defining a fixture of this name replaces it (for
    tests of the library without a handler)."""
    from twoxplat import console

    with console.output():
        yield


@pytest.fixture(autouse=True)
def _empty_hub_cache(tmp_path_factory, monkeypatch):
    """No test sees the user's Hugging Face cache: with the 2Xplat snapshot there, ``auto`` experts would load the
    real weights. Tests that need a snapshot build one and point ``HF_HUB_CACHE`` at it."""
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path_factory.getbasetemp() / "empty-hub-cache"))
    monkeypatch.delenv("HF_HOME", raising=False)
