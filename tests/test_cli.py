"""The command line: subcommands, shared options, exit codes and error formatting."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

import typer
import typer.core
import typer.main

from twoxplat.cli.common import Debug, execute
from twoxplat.cli.main import app
from twoxplat.errors import EXIT_NOT_AVAILABLE

runner = CliRunner()
SUBCOMMANDS = ("poses", "splat", "refine", "render", "eval", "finetune", "run", "convert")


def test_help_lists_every_subcommand():
    registered = typer.main.get_command(app).commands
    assert sorted(registered) == sorted(SUBCOMMANDS)
    result = runner.invoke(app, ["--help"], terminal_width=200)
    assert result.exit_code == 0
    listed = {line.split()[1]: line for line in result.output.splitlines() if line.startswith("│ ") and
              len(line.split()) > 2}
    for name in SUBCOMMANDS:
        # each on its own row, with the first line of its docstring as the description
        summary = registered[name].help.split("\n")[0].split(".")[0]
        assert name in listed and summary[:30] in listed[name], (name, listed.get(name))


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_option_shows_its_default_and_flags_take_no_value(name):
    command = typer.main.get_command(app).commands[name]
    ctx = command.context_class(command, info_name=name)
    for param in command.params:
        if not isinstance(param, typer.core.TyperOption) or param.name == "help":
            continue
        opts, text = param.get_help_record(ctx)
        assert "[required]" in text or "needed with" in text or "default" in text.lower(), (name, opts, text)
        if param.is_flag:
            assert "<" not in opts, (name, opts)  # shown as a plain flag, not "<bool>"
    help_text = runner.invoke(app, [name, "--help"], terminal_width=200).output
    assert "<bool>" not in help_text
    assert runner.invoke(app, [name, "--overwrite", "false"]).exit_code == 2  # flags take no value


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_every_subcommand_documents_the_shared_options(name):
    result = runner.invoke(app, [name, "--help"], terminal_width=200)
    assert result.exit_code == 0
    for option in ("--seed", "--overwrite", "--device", "--debug", "--quiet"):
        assert option in result.output, (name, option)


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "twoxplat.cli.main", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("2xplat ")


def _app_raising(exc: BaseException):
    def boom() -> None:
        raise exc

    mini = typer.Typer()

    @mini.command()
    def cmd(debug: Debug = False) -> None:
        execute(boom, seed=0, debug=debug, quiet=True)

    return mini


@pytest.mark.parametrize(
    "exc,code",
    [
        ("NotAvailableError", EXIT_NOT_AVAILABLE),
        ("BadInputError", 3),
        ("OutputExistsError", 4),
        ("MissingWeightsError", 5),
        ("ReconstructionError", 8),
    ],
)
def test_errors_map_to_documented_exit_codes_with_one_line(exc, code):
    from twoxplat import errors

    result = CliRunner().invoke(_app_raising(getattr(errors, exc)("some/file.ply: problem")), [])
    assert result.exit_code == code
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert lines == ["2xplat: error: some/file.ply: problem"]


def test_unexpected_errors_are_internal_and_debug_shows_the_traceback():
    app_ = _app_raising(RuntimeError("kaput"))
    plain = CliRunner().invoke(app_, [])
    assert plain.exit_code == 1 and "Traceback" not in plain.output and "--debug" in plain.output
    debug = CliRunner().invoke(app_, ["--debug"])
    assert debug.exit_code == 1 and "Traceback" in debug.output
    oom = CliRunner().invoke(_app_raising(MemoryError()), [])
    assert oom.exit_code == 6


def test_sigterm_ends_a_command_like_ctrl_c(tmp_path):
    """`kill`/`timeout` get one line and exit 130, not pycolmap's native stack dump; no temporary is left."""
    import signal

    from twoxplat.synthetic import make_example

    scene = tmp_path / "scene"
    make_example(scene, num_views=4, size=32)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "twoxplat.cli.main", "splat", str(scene / "images"), "--poses", str(scene / "sparse"),
         "-o", str(out / "s.ply"), "--expert", "classical", "--iterations", "100000000", "--resolution", "32"],
        stderr=subprocess.PIPE, text=True,
    )
    lines = []
    for line in proc.stderr:  # wait until the long optimisation has started
        lines.append(line)
        if "MVS" in line:
            break
    proc.send_signal(signal.SIGTERM)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130, lines + [rest]
    assert rest.strip().splitlines()[-1] == "2xplat: interrupted" and "Aborted" not in rest and "@ 0x" not in rest
    assert list(out.iterdir()) == []
