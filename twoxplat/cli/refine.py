"""``2xplat refine``: evaluation-time pose alignment (EPA) of target cameras, or Gaussian post-optimisation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import (
    MAX_RESOLUTION, Debug, Device, Json, LpipsWeights, Overwrite, Quiet, Seed, Undistort, Vgg16Weights,
    background_option, check_range, execute, masks_option, precision_option, print_json, zero_or_at_least,
)

_EPILOG = (
    "Output workspace: OUT/sparse/0 (every camera of SPARSE, the optimised ones replaced), OUT/renders/*.png "
    "(final renders of the optimised views, re-rendered from the final parameters), OUT/scene.ply (gaussians "
    "mode; INRIA layout, metadata kept) and OUT/2xplat.json (every setting and per-view results).\n\n"
    "EPA variants: 2xplat = c2w quaternion + camera centre, Adam lr 1e-4, 100 steps, MSE; yonosplat = left se(3) "
    "twist reset every step, Adam lr 5e-3, 100 steps, MSE + 0.05 LPIPS-VGG (MSE alone, with a warning, when the "
    "LPIPS weights are absent). Both optimise in the official normalised frame of the context cameras (--frame "
    "context), with the Gaussians and intrinsics frozen and view-dependent opacity re-evaluated every step. "
    "Unlike the official 2Xplat code, which returns the render from before the last step, the final renders and "
    "metrics here come from the final poses.\n\n"
    "Examples:  2xplat refine scene.ply --poses ws/sparse/0 --images photos -o aligned   |   "
    "2xplat refine scene.ply --poses ws --images photos -o post --mode gaussians --iters 500 --with-poses"
)


def register(app: typer.Typer) -> None:
    @app.command("refine", epilog=_EPILOG)
    def refine(
        ply: Annotated[Path, typer.Argument(help="Input .ply Gaussians (INRIA layout).")],
        poses: Annotated[Path, typer.Option("--poses", help="COLMAP model of the cameras (sparse/0 or a workspace).")],
        images: Annotated[Path, typer.Option("--images", help="Folder of the images named in the model.")],
        output: Annotated[Path, typer.Option("-o", "--output", help=(
            "Output workspace folder (sparse/0, scene.ply, renders/, 2xplat.json). With --overwrite an existing one "
            "is replaced only when it holds nothing but those files (renders of the views it refines); any other "
            "file is refused (exit 4)."))],
        mode: Annotated[str, typer.Option(
            help="epa: align target cameras, Gaussians frozen | gaussians: post-optimise the Gaussians.")] = "epa",
        targets: Annotated[Optional[str], typer.Option(
            help="Comma-separated image names to optimise.",
            show_default="epa: every camera that is not a context view of the .ply; gaussians: every camera")] = None,
        epa: Annotated[str, typer.Option(help="EPA parametrisation and defaults: 2xplat | yonosplat.")] = "2xplat",
        iters: Annotated[Optional[int], typer.Option(
            "--iters", min=1, help="Optimisation steps.", show_default="epa 100, gaussians 300")] = None,
        lr: Annotated[Optional[float], typer.Option(
            help="EPA Adam learning rate (> 0).", show_default="2xplat 1e-4, yonosplat 5e-3",
            callback=check_range(0, lo_open=True))] = None,
        loss: Annotated[Optional[str], typer.Option(
            help="mse | mse+lpips | l1+ssim.", show_default="2xplat mse, yonosplat mse+lpips, gaussians l1+ssim")] = None,
        lpips_weight: Annotated[Optional[float], typer.Option(
            callback=check_range(0), help="Weight of LPIPS in mse+lpips, >= 0.", show_default="0.05")] = None,
        size: Annotated[int, typer.Option(
            callback=zero_or_at_least(16, MAX_RESOLUTION), help="Work on the paper's resize + centre crop to SIZE x "
            "SIZE (the pixels the Gaussians were predicted from); 0 = the stored images, else 16 <= SIZE <= 16384.")] = 224,
        frame: Annotated[str, typer.Option(
            help="EPA parameter frame: context (the variant's official normalisation of the context cameras, so "
            "the learning rates mean what they do in the paper) | world.")] = "context",
        budget_s: Annotated[Optional[float], typer.Option(
            "--budget-s", help="gaussians: stop after this many seconds (> 0; or --iters steps, whichever first).",
            callback=check_range(0, lo_open=True),
            show_default="no limit")] = None,
        with_poses: Annotated[bool, typer.Option(
            "--with-poses", help="gaussians: optimise every camera jointly with the Gaussians. (default: off)")] = False,
        pose_lr: Annotated[float, typer.Option(
            help="gaussians --with-poses: Adam lr of the per-step camera twists (rad; camera-extent units; > 0).",
            callback=check_range(0, lo_open=True))] = 1e-3,
        background: Annotated[str, typer.Option(help="Background RGB, each channel in [0, 1].")] = "1,1,1",
        masks: masks_option("Masked pixels count in no loss (EPA or the Gaussian optimisation), nor in the "
                            "reported PSNR.") = None,
        lpips_weights: LpipsWeights = None,
        vgg_weights: Vgg16Weights = None,
        renders: Annotated[bool, typer.Option("--renders/--no-renders", help="Write OUT/renders/*.png.")] = True,
        backend: Annotated[str, typer.Option(help="Rasterizer: auto | cpu | gsplat.")] = "auto",
        precision: precision_option("The LPIPS network of the mse+lpips loss") = "auto",
        undistort: Undistort = True,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Align target cameras to their images with the Gaussians frozen (EPA), or post-optimise the Gaussians
        (optionally with every camera) against the views."""

        def go() -> dict:
            from twoxplat.pipeline import refine as stage  # lazy: keeps --help fast

            config = stage.RefineConfig(
                mode=mode, targets=[n for n in targets.split(",") if n] if targets else None, epa=epa,
                iterations=iters, lr=lr, loss=loss, lpips_weight=lpips_weight, size=size or None, frame=frame,
                budget_s=budget_s, with_poses=with_poses, pose_lr=pose_lr, background=background_option(background),
                masks=None if masks is None else str(masks), lpips_weights=lpips_weights, vgg_weights=vgg_weights,
                write_renders=renders, backend=backend, precision=precision, undistort=undistort, device=device,
                overwrite=overwrite, seed=seed,
            )
            return stage.main(ply, poses, images, output, config)

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
