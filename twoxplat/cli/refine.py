"""``2xplat refine``: pose alignment (EPA) or Gaussian optimisation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute
from twoxplat.errors import NotAvailableError


def _not_yet(**_: object) -> None:
    raise NotAvailableError("`2xplat refine` is not available yet in this version")


def register(app: typer.Typer) -> None:
    @app.command("refine")
    def refine(
        ply: Annotated[Path, typer.Argument(help="Input .ply Gaussians.")],
        poses: Annotated[Path, typer.Option("--poses", help="COLMAP model of the cameras.")],
        images: Annotated[Path, typer.Option("--images", help="Folder of images.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
        mode: Annotated[str, typer.Option(help="epa | gaussians.")] = "epa",
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Align target cameras or optimise Gaussians against images (not available yet: exit 7)."""
        execute(_not_yet, seed=seed, debug=debug, quiet=quiet)
