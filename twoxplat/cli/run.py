"""``2xplat run``: images -> poses -> splat -> optional refine -> preview renders (and held-out scores)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli import tables
from twoxplat.experts import base, hub
from twoxplat.cli.common import (
    Debug, Device, Fps, Json, MaxFrames, Overwrite, Quiet, Seed, Undistort, check_range, execute, masks_option,
    precision_option, print_json, zero_or_at_least,
)


def register(app: typer.Typer) -> None:
    @app.command("run", epilog=hub.LICENCE_NOTE)
    def run(
        images: Annotated[Path, typer.Argument(help="Folder of input images, or a video (its frames go to "
                                                    "WORKSPACE/images).")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Workspace: sparse/0, scene.ply, renders/.")],
        geometry: Annotated[str, typer.Option(help="Poses expert: " + base.choices("geometry", "as in poses") + ".")] = "auto",
        geometry_checkpoint: Annotated[Optional[str], typer.Option(
            help="DA3 checkpoint path, hub id or REPO:FILENAME.",
            show_default="$TWOXPLAT_DA3_CHECKPOINT, else the 2Xplat-L geometry expert of HwasikJeong/2Xplat if cached")] = None,
        appearance: Annotated[str, typer.Option(help="Splat expert: " + base.choices("appearance", "as in splat") + ".")] = "auto",
        appearance_checkpoint: Annotated[Optional[str], typer.Option(
            help="MVP checkpoint path, hub id or REPO:FILENAME.",
            show_default="2xplat_large_dl3dv_lr.pt of HwasikJeong/2Xplat from the local hub cache")] = None,
        variant: Annotated[Optional[str], typer.Option(
            help="Which published file of a supported hub repository to load: large | giant (2Xplat-L / -G, for both learned experts).",
            show_default="the repository's documented default (2Xplat-L)")] = None,
        holdout: Annotated[int, typer.Option(
            callback=zero_or_at_least(2),
            help="Hold every N-th image (0, N, 2N, ...) out of the splat and score it in metrics.json (0: none; "
                 "else N >= 2).")] = 0,
        refine: Annotated[bool, typer.Option(
            "--refine", help="Align the held-out cameras to their images (EPA) before scoring them; needs --holdout. "
                       "(default: off)")] = False,
        budget_s: Annotated[Optional[float], typer.Option(
            "--budget-s", callback=check_range(0, lo_open=True),
            help="Classical splat: optional wall-clock cap of the optimisation, seconds (> 0); the step schedule "
                 "is the default.", show_default="no cap")] = None,
        iterations: Annotated[Optional[int], typer.Option(
            min=0, help="Classical splat: optimisation steps.", show_default="the classical expert's schedule")] = None,
        resolution: Annotated[Optional[int], typer.Option(
            min=16, help="Splat working resolution (pixels, as `2xplat splat --resolution`).",
            show_default="the appearance expert's: 224 mvp; classical the images' long side, at most 512")] = None,
        masks: masks_option("Handed to every stage: poses (sfm features), splat (classical), refine and the "
                            "held-out scores (masked PSNR/SSIM).") = None,
        precision: precision_option("The learned experts (da3 poses, mvp splat)", "SfM and the classical splat ignore it.") = "auto",
        fps: Fps = None,
        max_frames: MaxFrames = 300,
        undistort: Undistort = True,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Run the whole chain on a folder of photos (or a video) into a workspace.

        A stage whose output exists is reused only when it was made from the same inputs and options (recorded in
        WORKSPACE/run.json); if they differ the run stops (exit 4) unless --overwrite, which recomputes it.
        """

        def go() -> dict:
            from twoxplat.pipeline import run as stage  # lazy: keeps --help fast

            result = stage.main(images, output, stage.RunConfig(
                geometry=geometry, geometry_checkpoint=geometry_checkpoint, appearance=appearance,
                appearance_checkpoint=appearance_checkpoint, variant=variant, holdout=holdout, refine=refine, budget_s=budget_s,
                iterations=iterations, resolution=resolution, masks=None if masks is None else str(masks),
                precision=precision, fps=fps, max_frames=max_frames, undistort=undistort, seed=seed, device=device,
                overwrite=overwrite))
            tables.print_run(result)  # on stderr, also with --json
            return result

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
