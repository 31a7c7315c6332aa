"""Messages are records of the standard ``twoxplat`` logger: a library user controls them the usual way (levels,
handlers, caplog); the command line installs its handler for one command only, and --quiet is the level WARNING."""

from __future__ import annotations

import logging
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from twoxplat import console
from twoxplat.cli.main import app
from twoxplat.pipeline import evaluate


@pytest.fixture(autouse=True)
def _cli_output():
    """Replaces the conftest fixture of this name: here the library runs as in a user's program, no handler."""
    yield


@pytest.fixture()
def dirs(tmp_path):
    """Renders a.png, b.png and x.png (no ground truth: a warning) against images a.png, b.png."""
    rng = np.random.default_rng(0)
    for folder, names in (("renders", "abx"), ("images", "ab")):
        (tmp_path / folder).mkdir()
        for name in names:
            Image.fromarray(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)).save(tmp_path / folder / f"{name}.png")
    return tmp_path / "renders", tmp_path / "images"


def test_caplog_captures_a_stage_s_messages(dirs, caplog):
    caplog.set_level(logging.INFO, logger="twoxplat")
    metrics = evaluate.main(*dirs, config=evaluate.EvalConfig(lpips=False))
    assert metrics["images"]["count"] == 2
    records = [r for r in caplog.records if r.name == "twoxplat"]
    warnings = [r.getMessage() for r in records if r.levelno == logging.WARNING]
    infos = [r.getMessage() for r in records if r.levelno == logging.INFO]
    assert len(warnings) == 1 and warnings[0].startswith("not evaluated: 1 render(s) [x.png]")
    assert any(m.startswith("image metrics: 2/2 images in ") for m in infos), infos  # the progress closing line
    assert not any(m.startswith("[2xplat]") for m in infos + warnings)  # the prefix is the handler's, not the text


def test_set_level_warning_silences_log_and_progress_but_not_warn(dirs, caplog, capsys):
    caplog.set_level(logging.INFO)
    twoxplat = logging.getLogger("twoxplat")
    level = twoxplat.level
    twoxplat.setLevel(logging.WARNING)
    try:
        assert console.is_quiet()
        evaluate.main(*dirs, config=evaluate.EvalConfig(lpips=False))
        console.log("not shown")
        console.warn("shown")
    finally:
        twoxplat.setLevel(level)
    messages = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "twoxplat"]
    assert [m for lvl, m in messages if lvl < logging.WARNING] == []
    assert [m.split(":")[0] for _, m in messages] == ["not evaluated", "shown"]
    assert capsys.readouterr().err == ""  # no handler of ours: the records went to caplog only


def test_without_any_handler_only_warnings_reach_stderr(tmp_path):
    """Python's last-resort handler: a program that configures no logging sees the warnings, bare, and nothing
    else (no info lines, no progress)."""
    code = ("from twoxplat import console\n"
            "console.log('an info line')\n"
            "assert list(console.track(range(3), 'work')) == [0, 1, 2]\n"
            "console.warn('a warning')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stderr == "a warning\n" and out.stdout == ""


def test_output_prints_as_the_cli_and_restores_the_logger(capsys):
    twoxplat = logging.getLogger("twoxplat")
    before = (twoxplat.level, list(twoxplat.handlers))
    with console.output():
        console.log("hello")
        with console.output(quiet=True):  # a command inside (a CLI test): its handler only, no line twice
            console.log("hidden")
            console.warn("careful")
        assert not console.is_quiet()
        console.log("again")
    assert (twoxplat.level, twoxplat.handlers) == before
    console.log("after the block: no handler")
    assert capsys.readouterr().err == "[2xplat] hello\n[2xplat] warning: careful\n[2xplat] again\n"


def test_the_cli_quiet_flag_and_nothing_left_behind(dirs):
    runner = CliRunner()
    renders, images = dirs
    args = ["eval", "--renders", str(renders), "--images", str(images), "--no-lpips"]
    loud = runner.invoke(app, args)
    assert loud.exit_code == 0, loud.output
    assert "[2xplat] warning: not evaluated: 1 render(s)" in loud.stderr
    assert "[2xplat] image metrics: 2/2 images in " in loud.stderr
    assert "images evaluated: 2" in loud.stdout
    quiet = runner.invoke(app, [*args, "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    assert [line.split(":")[0] for line in quiet.stderr.splitlines()] == ["[2xplat] warning"]
    assert "images evaluated: 2" in quiet.stdout  # the result is not a message: --quiet keeps it
    twoxplat = logging.getLogger("twoxplat")
    assert twoxplat.level == logging.NOTSET and twoxplat.handlers == []  # the command's setup went with it
