"""``2xplat poses``: images -> COLMAP sparse model (geometry expert)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute
from twoxplat.errors import NotAvailableError


def _not_yet(**_: object) -> None:
    raise NotAvailableError("`2xplat poses` is not available yet in this version (geometry expert pending)")


def register(app: typer.Typer) -> None:
    @app.command("poses")
    def poses(
        images: Annotated[Path, typer.Argument(help="Folder of input images.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Workspace; writes WORKSPACE/sparse/0.")],
        expert: Annotated[str, typer.Option(help="da3 | sfm (default: da3 when a checkpoint exists, else sfm).")] = "auto",
        checkpoint: Annotated[Optional[str], typer.Option(help="Checkpoint path or hub id.")] = None,
        camera_mode: Annotated[str, typer.Option(help="single | per-image camera.")] = "per-image",
        text: Annotated[bool, typer.Option("--text", help="Write the text format instead of binary.")] = False,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Estimate every camera's pose and intrinsics and write a COLMAP model (not available yet: exit 7)."""
        execute(_not_yet, seed=seed, debug=debug, quiet=quiet)
