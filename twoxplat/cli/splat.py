"""``2xplat splat``: images + COLMAP model -> INRIA .ply Gaussians (appearance expert)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute, print_json


def register(app: typer.Typer) -> None:
    @app.command("splat", no_args_is_help=True)
    def splat(
        images: Annotated[Path, typer.Argument(help="Folder of input images, named as in the COLMAP model.")],
        poses: Annotated[Path, typer.Option("--poses", help="COLMAP model (sparse/0 or a workspace); the .ply is "
                                            "written in its world frame.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Output .ply (INRIA 3DGS layout).")],
        expert: Annotated[str, typer.Option(help="mvp | classical | auto (mvp when a checkpoint is found, else "
                                            "classical; the choice is printed).")] = "auto",
        checkpoint: Annotated[Optional[str], typer.Option(help="MVP checkpoint path or hub id (default: "
                                                          "HwasikJeong/2Xplat from the local hub cache).")] = None,
        views: Annotated[str, typer.Option(help="Context views: all | N (farthest-point sampling over camera "
                                           "centres) | comma-separated image names.")] = "all",
        resolution: Annotated[Optional[int], typer.Option(
            help="Pixels. mvp: side of the square network input (resize to cover + centre crop; a multiple of "
            "4x the patch size, 224 for the published checkpoints). classical: long side of the working images "
            "(never upsampled). Default: 224 for mvp, 256 for classical.", show_default=False)] = None,
        prune_opacity: Annotated[float, typer.Option(help="Drop Gaussians below this opacity (0 keeps "
                                                     "all).")] = 0.005,
        vdo: Annotated[bool, typer.Option("--vdo/--no-vdo", help="mvp: keep the view-dependent opacity SH as extra "
                                          ".ply properties (opacity_sh_*); the standard `opacity` is always the "
                                          "view-averaged logit.")] = True,
        max_gaussians: Annotated[int, typer.Option(help="Refuse to predict or write more Gaussians than this "
                                                   "(before pruning).")] = 5_000_000,
        optimise: Annotated[bool, typer.Option("--optimise/--no-optimise", help="Classical: optimise the MVS "
                                               "Gaussians against the context images.")] = True,
        budget_s: Annotated[float, typer.Option("--budget-s", help="Classical: wall-clock budget of the "
                                                "optimisation, seconds.")] = 60.0,
        iterations: Annotated[Optional[int], typer.Option(help="Classical: optimisation step limit (also bounded "
                                                          "by --budget-s); a step limit makes results "
                                                          "reproducible, a time budget does not.")] = None,
        mvs_scale: Annotated[float, typer.Option(help="Classical: MVS and Gaussian-grid resolution relative to "
                                                 "--resolution.")] = 0.5,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Predict pixel-aligned 3D Gaussians from images and their cameras and write an INRIA .ply.

        Examples: 2xplat splat scene/images --poses scene/sparse/0 -o scene.ply --checkpoint mvp_dl3dv_lr.pt --views 6

        2xplat splat scene/images --poses scene/sparse/0 -o scene.ply --expert classical --budget-s 60
        """

        def go() -> dict:
            from twoxplat.pipeline import splat as stage  # lazy: keeps --help fast

            config = stage.SplatConfig(
                expert=expert, checkpoint=checkpoint, views=views, resolution=resolution,
                prune_opacity=prune_opacity, vdo=vdo, max_gaussians=max_gaussians, optimise=optimise, budget_s=budget_s, iterations=iterations,
                mvs_scale=mvs_scale, seed=seed, device=device, overwrite=overwrite,
            )
            return stage.main(images, poses, output, config)

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
