"""``2xplat finetune``: joint end-to-end training of both experts."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from twoxplat.cli.common import Debug, Device, Json, Overwrite, Quiet, Seed, check_range, execute, print_json

_D = "Data"
_M = "Model"
_L = "Loss"
_O = "Optimisation"
_R = "Run"


def _run(data: Path, output: Path, json_out: bool, run_seed: int, **options: object) -> dict:
    from twoxplat.pipeline.finetune import FinetuneConfig, main

    summary = main(data, output, FinetuneConfig(seed=run_seed, **options))
    if json_out:
        print_json(summary)
    return summary


def register(app: typer.Typer) -> None:
    @app.command("finetune")
    def finetune(
        data: Annotated[Path, typer.Argument(help="Dataset root: DL3DV (opencv_cameras.json per scene), RE10K "
                                             "pixelSplat .torch chunks, nerfstudio transforms.json scenes, or "
                                             "COLMAP workspaces (images/ + sparse/0).")],
        output: Annotated[Path, typer.Option("-o", "--output", help="Run folder (checkpoints/, log.jsonl, "
                                             "log.csv, run.json). An existing run is continued with --resume or "
                                             "replaced with --overwrite; --overwrite deletes only those files, and "
                                             "only once every input is checked. A folder holding any other file "
                                             "is refused (exit 4).")],
        geometry: Annotated[Optional[str], typer.Option(help="DA3 weights: HF folder, model.safetensors, "
                                                        "da3_large.safetensors or a 2xplat .pt (default: from --init).",
                                                        rich_help_panel=_M)] = None,
        appearance: Annotated[Optional[str], typer.Option(help="MVP weights, mvp_dl3dv_lr.pt or a 2xplat .pt (default: from --init).",
                                                          rich_help_panel=_M)] = None,
        init: Annotated[Optional[str], typer.Option(help="A whole 2Xplat checkpoint (both experts), e.g. "
                                                    "2xplat_large_dl3dv_lr.pt or a finetune checkpoint (default: none).",
                                                    rich_help_panel=_M)] = None,
        from_scratch: Annotated[bool, typer.Option("--from-scratch", help="Random initialisation of the experts "
                                                   "without weights. (default: off)", rich_help_panel=_M)] = False,
        geometry_preset: Annotated[Optional[str], typer.Option(help="DA3 architecture (da3-large, da3-giant, ...; "
                                                               "default: from the weights, else da3-large).",
                                                               rich_help_panel=_M)] = None,
        appearance_preset: Annotated[Optional[str], typer.Option(help="MVP architecture: 2xplat | mvp | tiny "
                                                                 "(default: from the weights, else 2xplat).",
                                                                 rich_help_panel=_M)] = None,
        camera_mode: Annotated[str, typer.Option(help="pred_pose_pred_intr | pred_pose_gt_intr | gt_pose_gt_intr "
                                                 "(cameras driving MVP and the renderer).",
                                                 rich_help_panel=_M)] = "pred_pose_pred_intr",
        data_format: Annotated[str, typer.Option("--format", help="auto | dl3dv | re10k | nerfstudio | colmap.",
                                                 rich_help_panel=_D)] = "auto",
        scene_list: Annotated[Optional[Path], typer.Option(help="Train only on the scenes listed, one per line (default: every scene).",
                                                           rich_help_panel=_D)] = None,
        resolution: Annotated[int, typer.Option(min=16, help="Square model resolution (resize to cover, centre crop).",
                                                rich_help_panel=_D)] = 224,
        views: Annotated[str, typer.Option(help="Context-view counts of the mixed schedule.",
                                           rich_help_panel=_D)] = "6,12,24,32",
        targets: Annotated[str, typer.Option(help="Target views per setting.", rich_help_panel=_D)] = "6,6,6,1",
        batch: Annotated[str, typer.Option(help="Scenes per batch and process, per setting.",
                                           rich_help_panel=_D)] = "4,2,1,1",
        window: Annotated[str, typer.Option(help="Frame-window length ranges LO-HI, per setting.",
                                            rich_help_panel=_D)] = "30-50,50-100,100-150,150-200",
        reverse_prob: Annotated[float, typer.Option(callback=check_range(0, 1), rich_help_panel=_D,
                                                    help="Probability of reversing the context order (0 <= x <= 1).",
                                                    )] = 0.5,
        target_has_input: Annotated[bool, typer.Option(help="Targets may be context frames.",
                                                       rich_help_panel=_D)] = True,
        preset: Annotated[str, typer.Option(help="code | paper: defaults of the perceptual weight (0.2 | 0.5) and "
                                            "AdamW beta2 (0.95 | 0.99).", rich_help_panel=_L)] = "code",
        perceptual_weight: Annotated[Optional[float], typer.Option(
            callback=check_range(0), help="VGG-19 perceptual-loss weight, >= 0 (default: from --preset; 0 disables it).",
            rich_help_panel=_L)] = None,
        vgg_weights: Annotated[Optional[Path], typer.Option(
            help="VGG-19 weights for the perceptual loss (torchvision vgg19 .pth or MatConvNet "
            "imagenet-vgg-verydeep-19.mat); not bundled; needed when --perceptual-weight > 0 (default: none).",
            rich_help_panel=_L)] = None,
        opacity_weight: Annotated[float, typer.Option(
            callback=check_range(0), help="View-dependent-opacity regulariser weight, >= 0.", rich_help_panel=_L)] = 0.001,
        translation_weight: Annotated[float, typer.Option(
            callback=check_range(0), help="Relative-translation Huber weight, >= 0.", rich_help_panel=_L)] = 10.0,
        rotation_weight: Annotated[float, typer.Option(
            callback=check_range(0), help="Relative-rotation geodesic weight, >= 0.", rich_help_panel=_L)] = 0.1,
        intrinsics_weight: Annotated[float, typer.Option(
            callback=check_range(0), help="Focal-length MSE (f/224) weight, >= 0.", rich_help_panel=_L)] = 0.5,
        steps: Annotated[int, typer.Option(min=1, help="Training steps (cosine schedule length).",
                                           rich_help_panel=_O)] = 5000,
        lr: Annotated[float, typer.Option(help="AdamW learning rate (> 0).", callback=check_range(0, lo_open=True),
                                          rich_help_panel=_O)] = 2e-5,
        beta1: Annotated[float, typer.Option(help="AdamW beta1 (0 <= x < 1).", callback=check_range(0, 1, hi_open=True),
                                             rich_help_panel=_O)] = 0.9,
        beta2: Annotated[Optional[float], typer.Option(help="AdamW beta2 (0 <= x < 1; default: from --preset).",
                                                       callback=check_range(0, 1, hi_open=True),
                                                       rich_help_panel=_O)] = None,
        weight_decay: Annotated[float, typer.Option(callback=check_range(0), rich_help_panel=_O,
                                                    help="AdamW weight decay, >= 0 (none on 1-D parameters).")] = 0.05,
        warmup: Annotated[int, typer.Option(min=0, help="Linear warmup steps.", rich_help_panel=_O)] = 0,
        grad_clip: Annotated[float, typer.Option(callback=check_range(0), help="Gradient-norm clip, >= 0 (0: off).",
                                                 rich_help_panel=_O)] = 1.0,
        ema_decay: Annotated[float, typer.Option(help="EMA decay (0 <= x < 1; the EMA weights are the released ones).",
                                                 callback=check_range(0, 1, hi_open=True),
                                                 rich_help_panel=_O)] = 0.999,
        activation_checkpointing: Annotated[bool, typer.Option(help="Recompute block activations in the backward "
                                                               "pass (saves memory).", rich_help_panel=_O)] = True,
        bf16: Annotated[bool, typer.Option(help="bf16 autocast of the appearance expert on CUDA.",
                                           rich_help_panel=_O)] = True,
        dpt_chunk: Annotated[Optional[int], typer.Option(min=1, help="Run MVP's DPT head on this many views at a time (default: all at once).",
                                                         rich_help_panel=_O)] = None,
        render_backend: Annotated[str, typer.Option(help="auto | cpu | gsplat.", rich_help_panel=_O)] = "auto",
        save_every: Annotated[int, typer.Option(min=1, help="Checkpoint every N steps (and at the end).",
                                                rich_help_panel=_R)] = 1000,
        log_every: Annotated[int, typer.Option(min=1, help="Plain-log progress line every N steps (non-terminal).",
                                               rich_help_panel=_R)] = 10,
        resume: Annotated[bool, typer.Option("--resume", help="Continue from the last checkpoint in OUTPUT. (default: off)",
                                             rich_help_panel=_R)] = False,
        seed: Seed = 777, overwrite: Overwrite = False, device: Device = "auto",
        debug: Debug = False, quiet: Quiet = False, json_out: Json = False,
    ) -> None:
        """Fine-tune the geometry and appearance experts jointly: one process, or data-parallel with torchrun
        (``torchrun --nproc_per_node N -m twoxplat finetune ...``; --batch is per process)."""
        options = dict(locals())
        for key in ("debug", "quiet", "seed"):
            options.pop(key)
        execute(_run, seed=seed, debug=debug, quiet=quiet, run_seed=seed, **options)
