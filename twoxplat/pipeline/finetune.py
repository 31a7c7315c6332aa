"""Finetune stage: joint end-to-end training of both experts on posed multi-view data (REFERENCE §5).

Output folder layout::

    OUTPUT/run.json                       options, weight sources, dataset, versions, world size
    OUTPUT/log.jsonl, OUTPUT/log.csv      one row per step (loss terms, PSNR, lr, gradient norm, timing)
    OUTPUT/checkpoints/ckpt_{step:016}.pt the official container (model, ema, optimizer, lr_scheduler,
                                          fwdbwd_pass_step, param_update_step) plus rng and run

The folder holds nothing else: one holding any other file is refused (exit 4), whatever the flags. An existing run
is continued with ``--resume`` or deleted with ``--overwrite``, and deleted only once every input (data, weights,
options) is checked, right before the first write.

``2xplat poses --checkpoint OUTPUT/checkpoints`` / ``splat`` / ``run`` read the lexicographically last
checkpoint's ``ema`` (geometry keys ``pose_regressor.model.*``, appearance keys at the root).
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from twoxplat import __version__, console
from twoxplat.errors import MissingWeightsError, OutputExistsError, UsageError, bad_input
from twoxplat.io.atomic import MANIFEST, TMP_PREFIX, atomic_path, check_writable, listing
from twoxplat.runtime import resolve_device
from twoxplat.training.losses import CameraLossWeights
from twoxplat.training.trainer import CHECKPOINT_DIR, TrainConfig

PRESETS = ("code", "paper")
#: What differs between the paper and the official code (REFERENCE §5.4); the code is the default.
PRESET_VALUES = {"code": {"perceptual_weight": 0.2, "beta2": 0.95}, "paper": {"perceptual_weight": 0.5, "beta2": 0.99}}


def _or_its_temporary(name: str) -> str:
    """A pattern for the file ``name`` or the temporary :func:`atomic_path` writes it through (left by a killed
    run)."""
    return f"(?:{name}|{re.escape(TMP_PREFIX)}{name}\\.\\d+\\.[^/]+)"


#: The files finetune writes in its run folder (see the module docstring).
_OWNED = re.compile("|".join([_or_its_temporary(r"run\.json"), r"log\.jsonl", r"log\.csv", f"{CHECKPOINT_DIR}/",
                              f"{CHECKPOINT_DIR}/" + _or_its_temporary(r"ckpt_\d+\.pt")]))


def owned(relative: str) -> bool:
    """Whether ``relative`` (a POSIX path inside the run folder) is a file ``finetune`` writes."""
    return _OWNED.fullmatch(relative) is not None


@dataclass
class FinetuneConfig:
    """Options of ``2xplat finetune`` (the CLI flags of the same names)."""

    geometry: str | None = None  #: DA3 weights (HF folder, model.safetensors, da3_*.safetensors, 2xplat .pt)
    appearance: str | None = None  #: MVP weights (mvp_dl3dv_lr.pt, or a 2xplat .pt)
    init: str | None = None  #: a whole 2Xplat checkpoint (both experts), loaded after the two above
    from_scratch: bool = False  #: random initialisation of whatever is not given
    geometry_preset: str | None = None  #: da3-large, da3-giant, ... (default: from the weights, else da3-large)
    appearance_preset: str | None = None  #: 2xplat | mvp | tiny (default: from the weights, else 2xplat)
    data_format: str = "auto"  #: auto | dl3dv | re10k | nerfstudio | colmap
    scene_list: Path | None = None  #: train only on the scenes named in this file
    resolution: int = 224
    views: str = "6,12,24,32"
    targets: str = "6,6,6,1"
    batch: str = "4,2,1,1"
    window: str = "30-50,50-100,100-150,150-200"
    reverse_prob: float = 0.5
    target_has_input: bool = True
    camera_mode: str = "pred_pose_pred_intr"
    preset: str = "code"  #: code | paper: defaults of the two values they disagree on
    perceptual_weight: float | None = None  #: default from the preset (0.2 code, 0.5 paper)
    vgg_weights: Path | None = None  #: VGG-19 weights for the perceptual loss (not bundled)
    beta2: float | None = None  #: default from the preset (0.95 code, 0.99 paper)
    # The official defaults live once, in TrainConfig and CameraLossWeights.
    steps: int = TrainConfig.steps
    lr: float = TrainConfig.lr
    beta1: float = TrainConfig.betas[0]
    weight_decay: float = TrainConfig.weight_decay
    warmup: int = TrainConfig.warmup
    grad_clip: float = TrainConfig.grad_clip
    ema_decay: float = TrainConfig.ema_decay
    opacity_weight: float = TrainConfig.opacity_weight
    translation_weight: float = CameraLossWeights.translation
    rotation_weight: float = CameraLossWeights.rotation
    intrinsics_weight: float = CameraLossWeights.intrinsics
    activation_checkpointing: bool = TrainConfig.activation_checkpointing
    bf16: bool = True
    dpt_chunk: int | None = None
    save_every: int = 1000
    log_every: int = 10
    render_backend: str = "auto"
    resume: bool = False
    overwrite: bool = False
    seed: int = 777
    device: str = "auto"


def _resolve_preset(config: FinetuneConfig) -> FinetuneConfig:
    if config.preset not in PRESETS:
        raise UsageError(f"--preset {config.preset}: expected one of {', '.join(PRESETS)}")
    values = PRESET_VALUES[config.preset]
    return replace(config, perceptual_weight=values["perceptual_weight"] if config.perceptual_weight is None
                   else config.perceptual_weight, beta2=values["beta2"] if config.beta2 is None else config.beta2)


def _validate(config: FinetuneConfig) -> None:
    from twoxplat.training.model import CAMERA_MODES

    if config.camera_mode not in CAMERA_MODES:
        raise UsageError(f"--camera-mode {config.camera_mode}: expected one of {', '.join(CAMERA_MODES)}")
    if config.steps < 1 or config.lr <= 0 or not 0 <= config.ema_decay < 1:
        raise UsageError("--steps must be >= 1, --lr > 0 and --ema-decay in [0, 1)")
    if config.resolution < 16:
        raise UsageError(f"--resolution {config.resolution}: too small")
    if config.perceptual_weight < 0:
        raise UsageError("--perceptual-weight must be >= 0")
    if config.resume and config.overwrite:
        raise UsageError("--resume and --overwrite: choose one (continue the run, or delete it and start over)")


def _check_perceptual_weights(config: FinetuneConfig) -> None:
    """Checked after the data, in the order a user fixes things: the data first, then the extra weights."""
    if config.perceptual_weight > 0 and config.vgg_weights is None:
        from twoxplat.training.losses import VGG_HINT

        raise MissingWeightsError(f"--perceptual-weight {config.perceptual_weight:g}: {VGG_HINT}")


def _check_model_inputs(model, settings, resolution: int) -> None:
    """MVP needs sides divisible by 4 × patch and context counts divisible by its group size."""
    c = model.config
    if resolution % (4 * c.patch_size):
        raise UsageError(f"--resolution {resolution}: must be a multiple of {4 * c.patch_size} for this MVP "
                         f"(4 × patch size {c.patch_size})")
    bad = [s.inputs for s in settings if s.inputs % c.group_size]
    if bad:
        raise UsageError(f"--views {','.join(map(str, bad))}: context counts must be multiples of the MVP group "
                         f"size {c.group_size}")


def _check_output(output: Path, data: str | Path, config: FinetuneConfig) -> None:
    """Before any work: ``output`` holds nothing but a finetune run, and an existing run is only continued or
    replaced when asked for."""
    check_writable(output, True, is_dir=True, inputs=[data, config.scene_list], owned=owned)
    files = listing(output)
    # Stricter than check_writable: files another 2xplat command wrote (in a manifest) are not a run's either.
    others = sorted((f for f in files if not owned(f)), key=lambda f: f == MANIFEST)  # name a file, not the list
    if others:
        raise OutputExistsError(f"{output}: holds files finetune does not write (e.g. {others[0]!r}; {len(others)} "
                                "in all); --overwrite replaces only a finetune run: choose another output folder")
    if files and not (config.resume or config.overwrite):
        raise OutputExistsError(f"{output}: holds a finetune run (pass --resume to continue it or --overwrite "
                                "to start over)")


def _prepare_output(output: Path, config: FinetuneConfig) -> Path | None:
    """Called once everything is checked, right before training writes: the checkpoint to resume from, or None
    after removing the previous run (--overwrite, or --resume with no checkpoint: its log rows belong to none)."""
    checkpoints = sorted((output / CHECKPOINT_DIR).glob("ckpt_*.pt"))
    if config.resume and checkpoints:
        return checkpoints[-1]
    if config.resume:
        console.log(f"--resume: no checkpoint in {output / CHECKPOINT_DIR}; starting a new run")
    for name in listing(output):
        if owned(name) and not name.endswith("/"):  # only our names: a file put there since _check_output stays
            (output / name).unlink(missing_ok=True)
    return None


def main(data: str | Path, output: str | Path, config: FinetuneConfig | None = None) -> dict:
    """Fine-tune both experts jointly on the scenes under ``data``; write checkpoints and logs to ``output``.

    Returns a summary: ``checkpoint`` (the last one), ``steps``, ``optimizer_steps``, ``skipped_steps_this_run``,
    ``last`` (the final step's log record), ``scenes``, ``world_size``, ``sources``, ``seconds``.
    Raises UsageError, BadInputError, MissingWeightsError (weights or the VGG-19 file) or OutputExistsError before
    any training starts.
    """
    from twoxplat.experts.appearance.mvp import model as mvp
    from twoxplat.training import data as training_data
    from twoxplat.training.losses import VGGPerceptualLoss
    from twoxplat.training.model import build_model
    from twoxplat.training.trainer import Trainer, init_parallel

    start = time.perf_counter()
    config = _resolve_preset(config or FinetuneConfig())
    _validate(config)
    output = Path(output)
    if not Path(data).exists():
        raise bad_input(data, "no such file or folder (the training data)")
    _check_output(output, data, config)
    settings = training_data.parse_settings(config.views, config.targets, config.batch, config.window)
    par = init_parallel(resolve_device(config.device))
    if not par.main:
        console.set_quiet(True)
    if par.device.type == "cuda":  # the official train.py disables TF32
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False

    scene_list = training_data.read_scene_list(config.scene_list) if config.scene_list else None
    scenes = training_data.find_scenes(data, config.data_format, scene_list)
    _check_perceptual_weights(config)
    perceptual = VGGPerceptualLoss.from_file(config.vgg_weights) if config.perceptual_weight > 0 else None
    sampler = training_data.FrameWindowSampler(scenes, settings, config.resolution, seed=config.seed,
                                               rank=par.rank, reverse_prob=config.reverse_prob,
                                               target_has_input=config.target_has_input)
    model, sources = build_model(
        geometry=config.geometry, appearance=config.appearance, init=config.init, from_scratch=config.from_scratch,
        geometry_preset=config.geometry_preset,
        appearance_config=mvp.MVP_PRESETS[config.appearance_preset] if config.appearance_preset else None,
        camera_mode=config.camera_mode, render_backend=config.render_backend,
    )
    _check_model_inputs(model, settings, config.resolution)
    train = TrainConfig(
        steps=config.steps, lr=config.lr, betas=(config.beta1, config.beta2), weight_decay=config.weight_decay,
        warmup=config.warmup, grad_clip=config.grad_clip, ema_decay=config.ema_decay,
        perceptual_weight=config.perceptual_weight, opacity_weight=config.opacity_weight,
        camera=CameraLossWeights(config.translation_weight, config.rotation_weight, config.intrinsics_weight),
        activation_checkpointing=config.activation_checkpointing, bf16=config.bf16, dpt_chunk=config.dpt_chunk,
        save_every=config.save_every, log_every=config.log_every, seed=config.seed,
    )
    record = {
        "twoxplat": __version__, "torch": torch.__version__, "data": str(data), "scenes": len(scenes),
        "sources": sources, "geometry_preset": model.pose_regressor.cfg, "appearance": model.config,
        "world_size": par.world_size, "device": str(par.device),
        "options": {k: v for k, v in asdict(config).items() if k not in ("overwrite", "resume")},
    }
    trainer = Trainer(model, sampler.batch, train, output, par, perceptual, run_record=record)
    # Every input is checked: only now may the previous run be removed.
    resume_from = _prepare_output(output, config) if par.main else None
    if par.world_size > 1:
        shared = [str(resume_from) if resume_from else None]
        torch.distributed.broadcast_object_list(shared, src=0)
        resume_from = Path(shared[0]) if shared[0] else None
    if resume_from is not None:
        trainer.resume(resume_from)
        console.log(f"resumed from {resume_from} (step {trainer.step})")
    if par.main:
        with atomic_path(output / "run.json", overwrite=True) as tmp:
            tmp.write_text(json.dumps(record, indent=2, default=str) + "\n")
    console.log(f"finetune: {len(scenes)} scene(s), {config.steps} steps, {par.world_size} process(es) on "
                f"{par.device}, camera mode {config.camera_mode}, perceptual weight {config.perceptual_weight:g}")
    summary = trainer.fit()
    summary.update({"scenes": len(scenes), "world_size": par.world_size, "sources": sources,
                    "seconds": time.perf_counter() - start})
    console.log(f"finetune: {summary['steps']} steps done, last checkpoint {summary['checkpoint']} "
                f"({summary['seconds']:.1f} s)")
    return summary
