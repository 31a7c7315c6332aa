"""``2xplat`` command line: one subcommand per pipeline stage."""

from __future__ import annotations

import typer

from twoxplat import __version__
from twoxplat.cli import convert, evaluate, finetune, poses, refine, render, run, splat
from twoxplat.errors import EXIT_CODES_HELP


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
