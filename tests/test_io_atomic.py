"""Outputs never destroy what is not ours and are never half-written (twoxplat.io.atomic)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from twoxplat.errors import OutputExistsError, UsageError
from twoxplat.io.atomic import MANIFEST, TMP_PREFIX, atomic_path, check_writable, remove_stale_temporaries


def _write_folder(dest, names, overwrite=False, owned=None):
    with atomic_path(dest, overwrite=overwrite, is_dir=True, owned=owned) as tmp:
        for name in names:
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_text(name)


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_overwrite_replaces_our_folder_but_not_one_holding_other_things(tmp_path):
    out = tmp_path / "renders"
    _write_folder(out, ["a.png", "sub/b.png"])
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "a.png", "sub"]
    _write_folder(out, ["c.png"], overwrite=True)  # everything in it was ours: replaced
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "c.png"]
    (out / "figures").mkdir()  # an empty folder someone made is theirs
    with pytest.raises(OutputExistsError, match="'figures/'"):
        _write_folder(out, ["c.png"], overwrite=True)
    (out / "figures").rmdir()
    (out / "thesis.txt").write_text("mine")
    with pytest.raises(OutputExistsError, match="'thesis.txt'"):
        _write_folder(out, ["c.png"], overwrite=True)
    assert (out / "thesis.txt").read_text() == "mine"


def test_owned_names_make_a_folder_without_manifest_replaceable(tmp_path):
    out = tmp_path / "model"
    out.mkdir()
    (out / "cameras.bin").write_bytes(b"old")
    _write_folder(out, ["cameras.bin"], overwrite=True, owned={"cameras.bin"}.__contains__)
    assert (out / "cameras.bin").read_text() == "cameras.bin"


def test_kinds_inputs_and_nesting_are_usage_errors(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    (images / "a.png").write_bytes(b"png")
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="is a folder"):
        check_writable(images, True)
    with pytest.raises(UsageError, match="not a folder"):
        check_writable(tmp_path / "file", True, is_dir=True)
    with pytest.raises(UsageError, match="would replace the input"):
        check_writable(tmp_path, True, is_dir=True, inputs=[images / "a.png"])
    with pytest.raises(UsageError, match="lies inside the input"):  # e.g. poses IMAGES -o IMAGES
        check_writable(images / "sparse" / "0", True, is_dir=True, inputs=[images])
    check_writable(images / "scene.ply", True, inputs=[images])  # a new file beside the inputs is fine


def test_dot_and_symlinked_folder_outputs(tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    # the current folder (or one holding it) is never replaced: the shell would be left in a deleted folder
    for dest in (".", "./", str(work)):
        with pytest.raises(UsageError, match="is the current folder"):
            _write_folder(dest, ["b.png"], overwrite=True)
    _write_folder("sub", ["a.png"])  # a relative output below it is fine
    assert sorted(p.name for p in (work / "sub").iterdir()) == [MANIFEST, "a.png"]
    target = tmp_path / "target"
    _write_folder(target, ["old.png"])
    (tmp_path / "link").symlink_to(target)
    _write_folder(tmp_path / "link", ["new.png"], overwrite=True)
    assert (tmp_path / "link").is_symlink()  # the link stays; the folder it names is replaced
    assert sorted(p.name for p in target.iterdir()) == [MANIFEST, "new.png"]


def test_stale_temporaries_are_matched_by_name_and_dead_pid_only(tmp_path):
    dest = tmp_path / "out"
    dead = _dead_pid()
    stale = tmp_path / f"{TMP_PREFIX}out.{dead}.k3j9x2ab"
    live = tmp_path / f"{TMP_PREFIX}out.{os.getppid()}.a8b7c6de"
    # the live temporary of another output named "out.<digits>": not out's, whatever the digits
    other = tmp_path / f"{TMP_PREFIX}out.{dead}.{os.getppid()}.zzzzzz11"
    for path in (stale, live, other):
        path.mkdir()
    assert remove_stale_temporaries(dest) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name])


def test_a_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "scene.ply") as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_one_commands_folder_is_not_anothers_to_replace(tmp_path):
    """A manifest names the kind of output it belongs to: --overwrite of render does not replace a refine output."""
    out = tmp_path / "out"
    with atomic_path(out, is_dir=True, by="refined") as tmp:
        (tmp / "2xplat.json").write_text("{}")
    with pytest.raises(OutputExistsError, match="'2xplat.json'"):
        check_writable(out, True, is_dir=True, by="renders")
    check_writable(out, True, is_dir=True, by="refined")  # its own kind: replaceable
