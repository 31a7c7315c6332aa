"""``2xplat render``: .ply Gaussians + COLMAP cameras -> images."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import (Debug, Device, Json, Overwrite, Quiet, Seed, Undistort, background_option, execute,
                                 print_json)


def register(app: typer.Typer) -> None:
    @app.command("render")
    def render(
        ply: Annotated[Path, typer.Argument(help="Gaussians (.ply, INRIA layout).")],
        poses: Annotated[Path, typer.Option("--poses", help="COLMAP model whose cameras are rendered.")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Output folder (PNG per camera). With --overwrite an existing one is "
                                              "replaced only if it holds nothing but 2xplat renders.")],
        names: Annotated[Optional[str], typer.Option(help="Comma-separated image names to render (default: all).")] = None,
        depth: Annotated[bool, typer.Option("--depth", help="Also write expected depth (camera z) to depth/*.exr. (default: off)")] = False,
        alpha: Annotated[bool, typer.Option("--alpha", help="Also write alpha masks to alpha/*.png. (default: off)")] = False,
        background: Annotated[str, typer.Option(help="Background RGB, each channel in [0, 1].")] = "1,1,1",
        backend: Annotated[str, typer.Option(help="Rasterizer: auto | cpu | gsplat.")] = "auto",
        resolution: Annotated[Optional[int], typer.Option(help="Long side of the written images in pixels, 16-16384 "
                                                          "(aspect kept; the intrinsics follow).",
                                                          show_default="the model's stored size")] = None,
        downscale: Annotated[Optional[float], typer.Option(
            help="Divide each side of the stored size by this factor (> 0; 2 = half size, as 3DGS's -r 2). "
                 "Not with --resolution.", show_default="1")] = None,
        rasterize_mode: Annotated[str, typer.Option(
            help="auto (as the .ply was fitted: its header says; else classic) | classic | antialiased (gsplat's "
                 "modes).")] = "auto",
        undistort: Undistort = True,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Render every camera of a COLMAP model (or a subset) at the model's resolution (or --resolution /
        --downscale)."""

        def go() -> dict:
            from twoxplat.pipeline import render as stage  # lazy: keeps --help fast

            config = stage.RenderConfig(
                names=[n for n in names.split(",") if n] if names else None, depth=depth, alpha=alpha,
                background=background_option(background), backend=backend, resolution=resolution,
                downscale=downscale, rasterize_mode=rasterize_mode, undistort=undistort, device=device,
                overwrite=overwrite,
            )
            return stage.main(ply, poses, output, config)

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
