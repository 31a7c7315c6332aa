"""``2xplat splat``: images + COLMAP model -> INRIA .ply Gaussians (appearance expert)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.experts import base, hub
from twoxplat.cli.common import (
    MAX_RESOLUTION, Debug, Device, Json, Overwrite, Quiet, Seed, Undistort, check_range, execute, masks_option,
    precision_option,
    print_json,
)

#: The classical expert's step schedule (twoxplat.experts.refinement.optimize.CLASSICAL_STEPS, which imports torch: kept in step by
#: tests/test_splat_cli.py so that --help stays fast).
CLASSICAL_STEPS = 800


def _views(value: str) -> str:
    """``--views``: a count must be at least 2 (both experts need two views)."""
    count = value.strip().lstrip("+-")
    if count.isdigit() and (value.strip().startswith("-") or int(count) < 2):
        raise typer.BadParameter(f"{value} is not a view count >= 2 (use all, N >= 2 or image names)")
    return value


def register(app: typer.Typer) -> None:
    @app.command("splat", no_args_is_help=True, epilog=hub.LICENCE_NOTE)
    def splat(
        images: Annotated[Path, typer.Argument(help="Folder of input images, named as in the COLMAP model.")],
        poses: Annotated[Path, typer.Option("--poses", help="COLMAP model (sparse/0 or a workspace); the .ply is "
                                            "written in its world frame.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Output .ply (INRIA 3DGS layout).")],
        expert: Annotated[str, typer.Option(help=base.choices(
            "appearance", "mvp when a checkpoint is found, else classical; the choice is printed") + ". "
            + base.summaries("appearance"))] = "auto",
        checkpoint: Annotated[Optional[str], typer.Option(help="MVP checkpoint path or hub id (default: "
                                                          "HwasikJeong/2Xplat from the local hub cache, whose "
                                                          "2xplat_large_dl3dv_lr.pt is preferred); REPO:FILENAME "
                                                          "picks another published file.")] = None,
        variant: Annotated[Optional[str], typer.Option(
            help="Which published file of a supported hub repository to load: large | giant (2Xplat-L / -G; mvp-224: mvp_dl3dv_lr.pt).",
            show_default="the repository's documented default (2Xplat-L)")] = None,
        views: Annotated[str, typer.Option(
            callback=_views, help="Context views: all | N >= 2 (farthest-point sampling over camera centres) | "
            "comma-separated image names (at least 2).")] = "all",
        resolution: Annotated[Optional[int], typer.Option(
            min=16, max=MAX_RESOLUTION, help="Pixels, 16-16384. mvp: side of the square network input (resize to cover + centre crop; a "
            "multiple of 4x the patch size, 224 for the published checkpoints). classical: long side of the working "
            "images (never upsampled).", show_default="224 for mvp; classical: the images' own long side, at most 512")] = None,
        prune_opacity: Annotated[float, typer.Option(
            callback=check_range(0, 1, hi_open=True),
            help="Drop Gaussians below this opacity, 0 <= p < 1 (0 keeps all).")] = 0.005,
        vdo: Annotated[bool, typer.Option("--vdo/--no-vdo", help="mvp: keep the view-dependent opacity SH as extra "
                                          ".ply properties (opacity_sh_*); the standard `opacity` is always the "
                                          "view-averaged logit.")] = True,
        max_gaussians: Annotated[int, typer.Option(
            min=1, help="Refuse to predict or write more Gaussians than this (before pruning), >= 1.")] = 5_000_000,
        optimise: Annotated[bool, typer.Option("--optimise/--no-optimise", help="Classical: optimise the MVS "
                                               "Gaussians against the context images.")] = True,
        iterations: Annotated[Optional[int], typer.Option(
            min=0, help="Classical: optimisation steps, >= 0 (0: none, as --no-optimise). A fixed schedule: the same "
            "--seed gives the same .ply bytes.", show_default=f"the expert's schedule, {CLASSICAL_STEPS}")] = None,
        budget_s: Annotated[Optional[float], typer.Option(
            "--budget-s", callback=check_range(0, lo_open=True),
            help="Classical: optional wall-clock cap of the optimisation, seconds (> 0; first-run kernel compilation "
            "counts). When it cuts the schedule short, a warning says at which step, and results depend on the "
            "machine's speed.", show_default="no cap")] = None,
        mvs_scale: Annotated[float, typer.Option(
            callback=check_range(0, 1, lo_open=True),
            help="Classical: MVS and Gaussian-grid resolution relative to --resolution, 0 < s <= 1.")] = 0.5,
        rasterize_mode: Annotated[str, typer.Option(
            help="Classical: fit the Gaussians in gsplat's classic or antialiased mode (recorded in the .ply; "
                 "render uses the same by default).")] = "antialiased",
        masks: masks_option("Classical: masked pixels place no Gaussian and weigh nothing in the optimisation. mvp: "
                            "not used (the network sees whole images; a warning says so).") = None,
        precision: precision_option("mvp", "The classical expert ignores it.") = "auto",
        undistort: Undistort = True,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Predict pixel-aligned 3D Gaussians from images and their cameras and write an INRIA .ply.

        Examples: 2xplat splat scene/images --poses scene/sparse/0 -o scene.ply --checkpoint mvp_dl3dv_lr.pt --views 6

        2xplat splat scene/images --poses scene/sparse/0 -o scene.ply --expert classical

        (The classical expert runs a fixed schedule of 800 optimisation steps; --iterations N changes it, and
        an optional --budget-s S caps its time.)
        """

        def go() -> dict:
            from twoxplat.pipeline import splat as stage  # lazy: keeps --help fast

            config = stage.SplatConfig(
                expert=expert, checkpoint=checkpoint, variant=variant, views=views, resolution=resolution,
                prune_opacity=prune_opacity, vdo=vdo, max_gaussians=max_gaussians, optimise=optimise,
                iterations=iterations, budget_s=budget_s, mvs_scale=mvs_scale, rasterize_mode=rasterize_mode,
                masks=None if masks is None else str(masks), precision=precision, undistort=undistort, seed=seed,
                device=device, overwrite=overwrite,
            )
            return stage.main(images, poses, output, config)

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
