"""``2xplat eval``: image metrics (renders vs ground truth) and pose metrics (model vs reference) -> metrics.json."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli import tables
from twoxplat.cli.common import (
    MAX_RESOLUTION, Debug, Device, Json, LpipsWeights, Overwrite, Quiet, Seed, Vgg16Weights, execute, masks_option,
    print_json,
)


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def evaluate(
        renders: Annotated[Optional[Path], typer.Option("--renders", help="Folder of rendered images (default: none, no image metrics).")] = None,
        images: Annotated[Optional[Path], typer.Option(
            "--images", help="Folder of ground-truth images, matched to renders by name, any extension (needed with --renders).")] = None,
        poses: Annotated[Optional[Path], typer.Option(
            "--poses", help="Predicted COLMAP model, sparse/0 or a workspace (default: none, no pose metrics).")] = None,
        reference: Annotated[Optional[Path], typer.Option(
            "--reference", help="Reference COLMAP model, matched to --poses by image name (needed with --poses).")] = None,
        output: Annotated[Optional[Path], typer.Option("-o", "--output", help="Write the metrics JSON here (default: none, only printed).")] = None,
        masks: masks_option("With --images: masks of the ground-truth images. PSNR over the kept pixels, SSIM "
                            "averaged over the kept pixels of its map, LPIPS with the masked pixels of the ground truth "
                            "set to the render's; the JSON records \"masked\": true and the folder.") = None,
        lpips_weights: LpipsWeights = None,
        vgg_weights: Vgg16Weights = None,
        lpips: Annotated[bool, typer.Option("--lpips/--no-lpips", help="Compute LPIPS-VGG when weights exist.")] = True,
        figures: Annotated[bool, typer.Option(
            "--figures/--no-figures", help="With -o OUT.json, also draw OUT_contact_sheet.png (render | photo | error "
            "heat map per image, with its PSNR) and OUT_poses.png (predicted vs reference cameras after the Sim(3) "
            "alignment, top and side views, AUC in the title), named in the JSON.")] = True,
        protocol: Annotated[Optional[str], typer.Option(
            "--protocol", help="Run a paper benchmark instead: dl3dv-6v | dl3dv-12v | dl3dv-24v | re10k-6v "
            "(needs --data-root, --index, --checkpoint; default: none).", rich_help_panel="Benchmark protocols")] = None,
        data_root: Annotated[Optional[Path], typer.Option(
            "--data-root", help="Dataset root: <root>/<scene>/opencv_cameras.json (DL3DV, Long-LRM format) or a "
            "pixelSplat RE10K folder with index.json + *.torch chunks (needed with --protocol).", rich_help_panel="Benchmark protocols")] = None,
        index: Annotated[Optional[Path], typer.Option(
            "--index", help="Context/target index JSON of the protocol (or the folder holding the official file; needed with --protocol).",
            rich_help_panel="Benchmark protocols")] = None,
        checkpoint: Annotated[Optional[str], typer.Option(
            "--checkpoint", help="2Xplat checkpoint (both experts), or an MVP checkpoint (needed with --protocol).",
            rich_help_panel="Benchmark protocols")] = None,
        geometry_checkpoint: Annotated[Optional[str], typer.Option(
            "--geometry-checkpoint", help="DA3 weights when --checkpoint holds only MVP (default: the DA3 half of --checkpoint).",
            rich_help_panel="Benchmark protocols")] = None,
        settings: Annotated[str, typer.Option(
            "--settings", help="Comma-separated subset of posed, pose-free, pose-free+epa.",
            rich_help_panel="Benchmark protocols")] = "posed,pose-free,pose-free+epa",
        epa: Annotated[str, typer.Option(
            "--epa", help="EPA variant of the pose-free + EPA row: 2xplat | yonosplat.",
            rich_help_panel="Benchmark protocols")] = "2xplat",
        epa_iters: Annotated[int, typer.Option(
            "--epa-iters", min=1, help="EPA steps.", rich_help_panel="Benchmark protocols")] = 100,
        pose_free_intrinsics: Annotated[str, typer.Option(
            "--pose-free-intrinsics", help="pred (paper default) | gt.", rich_help_panel="Benchmark protocols")] = "pred",
        max_scenes: Annotated[Optional[int], typer.Option(
            "--max-scenes", min=1, help="Only the first N scenes of the index.", show_default="all",
            rich_help_panel="Benchmark protocols")] = None,
        resolution: Annotated[Optional[int], typer.Option(
            "--resolution", min=16, max=MAX_RESOLUTION, help="Pixels, 16-16384. With --renders: score at this long "
            "side, renders and images both resized with a box filter (area average; never upsampled). With "
            "--protocol: the network side instead of 224 (multiples of 112 work for both experts).",
            show_default="the images' size; 224 with --protocol")] = None,
        downscale: Annotated[Optional[float], typer.Option(
            "--downscale", help="With --renders: score with each side of the images divided by this factor (>= 1; "
            "box filter as --resolution). Not with --resolution.", show_default="1")] = None,
        precision: Annotated[str, typer.Option(
            "--precision", help="MVP autocast: auto (bf16 on CUDA as the official inference, fp32 on the CPU) | fp32 "
            "| bf16 (also on the CPU).", rich_help_panel="Benchmark protocols")] = "auto",
        backend: Annotated[str, typer.Option(
            "--backend", help="Rasterizer: auto | cpu | gsplat.", rich_help_panel="Benchmark protocols")] = "auto",
        seed: Seed = 0, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Score renders against ground-truth images (PSNR, SSIM, LPIPS-VGG) and/or predicted cameras against a
        reference model (pose AUC@5/10/20 in the YoNoSplat and VGGT protocols, relative rotation/translation
        errors, camera-centre error after Sim(3) alignment).

        Without LPIPS weights on disk, LPIPS is reported as null with the reason (nothing is downloaded).

        With --protocol it runs a paper benchmark on a dataset you provide (fixed context/target index file,
        224x224 resize + centre crop, GT-pose / pose-free / pose-free + EPA settings, pose AUC) and prints the
        paper's table; the JSON (-o / --json) holds every setting and per-scene numbers.

        Examples:
          2xplat eval --renders out/renders --images scene/images -o out/metrics.json
          2xplat eval --poses out/sparse/0 --reference scene/sparse/0 --json
          2xplat eval --protocol dl3dv-6v --data-root DL3DV-Benchmark --index dl3dv_start_0_distance_50_ctx_6v_tgt_8v.json --checkpoint 2xplat_dl3dv_lr.pt -o dl3dv6.json
        """

        def go() -> dict:
            if protocol is not None:
                return _protocol()
            from twoxplat.pipeline import evaluate as stage  # lazy: keeps --help fast

            config = stage.EvalConfig(
                lpips_weights=lpips_weights, vgg_weights=vgg_weights, lpips=lpips, resolution=resolution,
                downscale=downscale, masks=None if masks is None else str(masks), figures=figures, device=device,
                overwrite=overwrite, seed=seed,
            )
            result = stage.main(renders, images, poses, reference, output, config)
            if not json_out:
                tables.print_eval(result)
            return result

        def _protocol() -> dict:
            from twoxplat.errors import UsageError
            from twoxplat.pipeline import protocols

            if renders or images or poses or reference or downscale is not None:
                raise UsageError("--protocol runs a whole benchmark; it does not take --renders/--images/--poses "
                                 "or --downscale")
            if data_root is None or index is None:
                raise UsageError("--protocol needs --data-root DIR and --index FILE (the protocol's index JSON)")
            config = protocols.ProtocolConfig(
                settings=tuple(s for s in settings.split(",") if s), epa=epa, epa_iterations=epa_iters,
                pose_free_intrinsics=pose_free_intrinsics, max_scenes=max_scenes, resolution=resolution,
                precision=precision, lpips=lpips, lpips_weights=lpips_weights, vgg_weights=vgg_weights,
                checkpoint=checkpoint, geometry_checkpoint=geometry_checkpoint, backend=backend, device=device,
                overwrite=overwrite, seed=seed,
            )
            result = protocols.run_protocol(protocol, data_root, index, output, config)
            if not json_out:
                tables.print_protocol(result)
            return result

        result = execute(go, seed=seed, debug=debug, quiet=quiet)
        if json_out:
            print_json(result)
