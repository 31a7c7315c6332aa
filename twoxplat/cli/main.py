"""``2xplat`` command line: one subcommand per pipeline stage."""

from __future__ import annotations

import typer
import typer.core
import typer.rich_utils

from twoxplat import __version__
from twoxplat.cli import convert, evaluate, finetune, poses, refine, render, run, splat
from twoxplat.errors import EXIT_CODES_HELP

# Typer's rich help shows "<bool>" after on/off flags, which reads as if they took a value: show none.
_display_type = typer.core.TyperOption.display_type_rich
typer.core.TyperOption.display_type_rich = lambda self, ctx: None if self.is_flag else _display_type(self, ctx)


_rich_format_error = typer.rich_utils.rich_format_error


def _one_line_usage_error(exc) -> None:
    """Typer draws parse errors (a bad option value, a missing argument) in a box; ours are one line."""
    if not exc.format_message().strip():  # no arguments at all: typer shows the help
        return _rich_format_error(exc)
    where = f" (see '{exc.ctx.command_path} -h')" if getattr(exc, "ctx", None) is not None else ""
    typer.echo(f"2xplat: error: {' '.join(exc.format_message().split())}{where}", err=True)


typer.rich_utils.rich_format_error = _one_line_usage_error

app = typer.Typer(
    name="2xplat",
    help=(
        "Pose-free feed-forward 3D Gaussian splatting (2Xplat). Stages exchange COLMAP models "
        "(sparse/0, w2c OpenCV axes, PINHOLE at the original resolution) and INRIA-layout .ply Gaussians. "
        + EXIT_CODES_HELP
    ),
    no_args_is_help=True,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"2xplat {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """Pose-free feed-forward 3D Gaussian splatting."""


for module in (poses, splat, refine, render, evaluate, finetune, run, convert):
    module.register(app)

if __name__ == "__main__":  # pragma: no cover
    app()
