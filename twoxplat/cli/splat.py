"""``2xplat splat``: images + COLMAP model -> INRIA .ply Gaussians (appearance expert)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute
from twoxplat.errors import NotAvailableError


def _not_yet(**_: object) -> None:
    raise NotAvailableError("`2xplat splat` is not available yet in this version (appearance expert pending)")


def register(app: typer.Typer) -> None:
    @app.command("splat")
    def splat(
        images: Annotated[Path, typer.Argument(help="Folder of input images.")],
        poses: Annotated[Path, typer.Option("--poses", help="COLMAP model (sparse/0 or a workspace).")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Output .ply.")],
        expert: Annotated[str, typer.Option(help="mvp | classical (default: mvp when a checkpoint exists).")] = "auto",
        checkpoint: Annotated[Optional[str], typer.Option(help="Checkpoint path or hub id.")] = None,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Predict pixel-aligned 3D Gaussians from images and their cameras (not available yet: exit 7)."""
        execute(_not_yet, seed=seed, debug=debug, quiet=quiet)
