"""``2xplat eval``: image metrics (renders vs ground truth) and pose metrics (model vs reference) -> metrics.json."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, execute, print_json


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def evaluate(
        renders: Annotated[Optional[Path], typer.Option("--renders", help="Folder of rendered images.")] = None,
        images: Annotated[Optional[Path], typer.Option(
            "--images", help="Folder of ground-truth images (matched to renders by name, any extension).")] = None,
        poses: Annotated[Optional[Path], typer.Option(
            "--poses", help="Predicted COLMAP model (sparse/0 or a workspace).")] = None,
        reference: Annotated[Optional[Path], typer.Option(
            "--reference", help="Reference COLMAP model, matched to --poses by image name.")] = None,
        output: Annotated[Optional[Path], typer.Option("-o", "--output", help="Write the metrics JSON here.")] = None,
        lpips_weights: Annotated[Optional[Path], typer.Option(
            "--lpips-weights", help="LPIPS v0.1 VGG heads vgg.pth (file or folder; env TWOXPLAT_LPIPS_WEIGHTS).",
        )] = None,
        vgg_weights: Annotated[Optional[Path], typer.Option(
            "--vgg-weights", help="torchvision vgg16-397923af.pth (file or folder; default "
            "$TORCH_HOME/hub/checkpoints; env TWOXPLAT_VGG16_WEIGHTS).")] = None,
        lpips: Annotated[bool, typer.Option("--lpips/--no-lpips", help="Compute LPIPS-VGG when weights exist.")] = True,
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Score renders against ground-truth images (PSNR, SSIM, LPIPS-VGG) and/or predicted cameras against a
        reference model (pose AUC@5/10/20 in the YoNoSplat and VGGT protocols, relative rotation/translation
        errors, camera-centre error after Sim(3) alignment).

        Without LPIPS weights on disk, LPIPS is reported as null with the reason (nothing is downloaded).

        Examples:
          2xplat eval --renders out/renders --images scene/images -o out/metrics.json
          2xplat eval --poses out/sparse/0 --reference scene/sparse/0 --json
        """

        def go() -> dict:
            from twoxplat.pipeline import evaluate as stage  # lazy: keeps --help fast

            config = stage.EvalConfig(
                lpips_weights=lpips_weights, vgg_weights=vgg_weights, lpips=lpips, device=device,
                overwrite=overwrite, seed=seed,
            )
            result = stage.main(renders, images, poses, reference, output, config)
            if not json_out:
                stage.print_summary(result)
            return result

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
