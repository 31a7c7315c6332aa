"""``2xplat convert``: images -> poses -> splat -> preview renders."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute
from twoxplat.errors import NotAvailableError


def _not_yet(**_: object) -> None:
    raise NotAvailableError("`2xplat convert` is not available yet in this version")


def register(app: typer.Typer) -> None:
    @app.command("convert")
    def convert(
        images: Annotated[Path, typer.Argument(help="Folder of input images.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Workspace folder.")],
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Run the whole chain on a folder of photos (not available yet: exit 7)."""
        execute(_not_yet, seed=seed, debug=debug, quiet=quiet)
