"""The shared-folder fixtures: a missing ``../shared`` skips for users and fails under TWOXPLAT_REQUIRE_SHARED=1."""

from __future__ import annotations

from pathlib import Path

import pytest


def test_missing_shared_folder_skips_by_default(require_shared, tmp_path, monkeypatch):
    monkeypatch.delenv("TWOXPLAT_REQUIRE_SHARED", raising=False)
    with pytest.raises(pytest.skip.Exception, match="not found"):
        require_shared(tmp_path / "shared")
    monkeypatch.setenv("TWOXPLAT_REQUIRE_SHARED", "0")
    with pytest.raises(pytest.skip.Exception):
        require_shared(tmp_path / "shared")


def test_missing_shared_folder_fails_when_required(require_shared, tmp_path, monkeypatch):
    monkeypatch.setenv("TWOXPLAT_REQUIRE_SHARED", "1")
    with pytest.raises(pytest.fail.Exception, match="TWOXPLAT_REQUIRE_SHARED") as err:
        require_shared(tmp_path / "shared")
    assert str(tmp_path / "shared") in str(err.value)


def test_present_folder_is_returned_either_way(require_shared, tmp_path, monkeypatch):
    for value in ("1", "0"):
        monkeypatch.setenv("TWOXPLAT_REQUIRE_SHARED", value)
        assert require_shared(tmp_path) == tmp_path


def test_ci_requires_the_shared_folder():
    script = (Path(__file__).resolve().parents[2] / ".ci" / "run").read_text()
    export = script.index("export TWOXPLAT_REQUIRE_SHARED=1")
    assert export < script.index("python -m pytest")
