"""``2xplat run``: images -> poses -> splat -> optional refine -> preview renders (and held-out scores)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute, print_json


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run(
        images: Annotated[Path, typer.Argument(help="Folder of input images.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Workspace: sparse/0, scene.ply, renders/.")],
        geometry: Annotated[str, typer.Option(help="Poses expert: auto | da3 | sfm.")] = "auto",
        geometry_checkpoint: Annotated[Optional[str], typer.Option(help="DA3 checkpoint path or hub id.")] = None,
        appearance: Annotated[str, typer.Option(help="Splat expert: auto | mvp | classical.")] = "auto",
        appearance_checkpoint: Annotated[Optional[str], typer.Option(help="MVP checkpoint path or hub id.")] = None,
        holdout: Annotated[int, typer.Option(
            help="Hold every N-th image (0, N, 2N, ...) out of the splat and score it in metrics.json (0: none).")] = 0,
        refine: Annotated[bool, typer.Option(
            "--refine", help="Align the held-out cameras to their images (EPA) before scoring them. (default: off)")] = False,
        budget_s: Annotated[float, typer.Option(help="Classical splat: optimisation budget in seconds.")] = 60.0,
        iterations: Annotated[Optional[int], typer.Option(
            help="Classical splat: step limit, for reproducible results (default: until the budget).")] = None,
        resolution: Annotated[int, typer.Option(help="Splat working resolution (long side, pixels).")] = 256,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Run the whole chain on a folder of photos; stages whose outputs exist are skipped unless --overwrite."""

        def go() -> dict:
            from twoxplat.pipeline import run as stage  # lazy: keeps --help fast

            return stage.main(images, output, stage.RunConfig(
                geometry=geometry, geometry_checkpoint=geometry_checkpoint, appearance=appearance,
                appearance_checkpoint=appearance_checkpoint, holdout=holdout, refine=refine, budget_s=budget_s,
                iterations=iterations, resolution=resolution, seed=seed, device=device, overwrite=overwrite))

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
