"""``2xplat finetune``: joint end-to-end training of both experts."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute
from twoxplat.errors import NotAvailableError


def _not_yet(**_: object) -> None:
    raise NotAvailableError("`2xplat finetune` is not available yet in this version")


def register(app: typer.Typer) -> None:
    @app.command("finetune")
    def finetune(
        data: Annotated[Path, typer.Argument(help="Dataset root.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Run folder (checkpoints, logs).")],
        steps: Annotated[int, typer.Option(help="Optimiser steps.")] = 5000,
        seed: Seed = 777, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Fine-tune the geometry and appearance experts jointly (not available yet: exit 7)."""
        execute(_not_yet, seed=seed, debug=debug, quiet=quiet)
