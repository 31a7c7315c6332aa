"""The joint training loop (REFERENCE §5.2): AdamW with decay-free 1-D parameters, cosine schedule, gradient-norm
clipping, EMA, NaN/Inf skipping, activation checkpointing, bf16 autocast on CUDA, data parallelism under
``torchrun``, atomic resumable checkpoints and a JSON-lines + CSV log.

Data parallelism: when ``WORLD_SIZE > 1`` (set by ``torchrun``) the process group is initialised (NCCL for CUDA,
gloo for CPU) and the model runs inside ``DistributedDataParallel`` (rank 0's weights broadcast, gradients averaged
in buckets during the backward pass). ``find_unused_parameters`` is on because DA3's final norm, which the pruned
camera path never reads, gets no gradient; its gradient stays empty on every rank.

Determinism: the batch and the opacity-regulariser directions of step ``s`` on rank ``r`` are drawn from
generators seeded by ``(seed, s, r)``, so a resumed run replays exactly the same steps; the global torch and
Python RNG states are saved too.
"""

from __future__ import annotations

import csv
import json
import math
import os
import random
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist
from torch import Tensor, nn

from twoxplat import console
from twoxplat.errors import bad_input
from twoxplat.io.atomic import atomic_path
from twoxplat.runtime import resolve_precision
from twoxplat.training.losses import CameraLossWeights, VGGPerceptualLoss, camera_losses, opacity_regularizer
from twoxplat.training.model import Batch, JointOutput, TwoExpertModel, enable_activation_checkpointing

CHECKPOINT_DIR = "checkpoints"
LOG_COLUMNS = ("step", "loss", "mse", "psnr", "perceptual", "translation", "rotation", "intrinsics", "opacity",
               "lr", "grad_norm", "skipped", "views", "targets", "batch", "seconds")


@dataclass
class TrainConfig:
    """Optimisation settings; defaults follow the official code (``train_update_dynamic.yaml``, ``train.py``)."""

    steps: int = 5000
    lr: float = 2e-5
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.05
    warmup: int = 0
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    mse_weight: float = 1.0
    perceptual_weight: float = 0.2
    opacity_weight: float = 0.001
    camera: CameraLossWeights = field(default_factory=CameraLossWeights)
    activation_checkpointing: bool = True
    bf16: bool = True  #: bf16 autocast for MVP on CUDA (DA3, camera maths and rendering stay fp32)
    dpt_chunk: int | None = None
    save_every: int = 1000
    log_every: int = 10
    seed: int = 777


# ----------------------------------------------------------------------------------------------- parallel
@dataclass(frozen=True)
class Parallel:
    """This process's place in a data-parallel run (``rank 0 of 1`` without ``torchrun``)."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_parallel(device: torch.device) -> Parallel:
    """Join the ``torchrun`` process group when ``WORLD_SIZE > 1`` (env://); CUDA ranks use ``cuda:LOCAL_RANK``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Parallel(device=device)
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Parallel(rank=dist.get_rank(), world_size=dist.get_world_size(), device=device)


def data_parallel(model: nn.Module, par: Parallel) -> nn.Module:
    """``model`` inside ``DistributedDataParallel`` when ``par`` has several ranks, else ``model`` itself.

    Wrapping broadcasts rank 0's parameters and buffers. ``gradient_as_bucket_view`` keeps a single copy of the
    gradients (they live in DDP's buckets).
    """
    if par.world_size <= 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, device_ids=[par.device.index] if par.device.type == "cuda" else None,
                                   find_unused_parameters=True, gradient_as_bucket_view=True)


def average_scalars(values: dict[str, float], par: Parallel) -> dict[str, float]:
    if par.world_size <= 1:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=par.device)
    dist.all_reduce(t)
    return dict(zip(keys, (t / par.world_size).tolist()))


# ------------------------------------------------------------------------------------------- optimisation
def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: 1-D parameters (norms, biases, LayerScale) and ``_no_weight_decay`` ones without decay."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 or getattr(p, "_no_weight_decay", False) else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def cosine_schedule(warmup: int, total: int) -> Callable[[int], float]:
    """The HF ``get_cosine_schedule_with_warmup`` multiplier (half a cosine from 1 to 0 after a linear warmup)."""

    def factor(step: int) -> float:
        if step < warmup:
            return step / max(1, warmup)
        progress = (step - warmup) / max(1, total - warmup)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))

    return factor


def ema_state(model: nn.Module) -> dict[str, Tensor]:
    """A detached copy of ``model.state_dict()`` (the EMA starts as the model, i.e. decay 0 at step 0)."""
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@torch.no_grad()
def update_ema(ema: dict[str, Tensor], model: nn.Module, decay: float) -> None:
    """``ema ← decay·ema + (1 − decay)·θ`` for floating tensors; other buffers are copied."""
    for key, value in model.state_dict().items():
        if value.is_floating_point():
            ema[key].mul_(decay).add_(value.detach(), alpha=1.0 - decay)
        else:
            ema[key].copy_(value)


def objective(out: JointOutput, batch: Batch, config: TrainConfig, perceptual: VGGPerceptualLoss | None,
              generator: torch.Generator) -> dict[str, Tensor]:
    """All loss terms (0-d) and their weighted ``total`` (REFERENCE §5.1, official weights by default)."""
    pred, target = out.renders.flatten(0, 1), batch.target_images.flatten(0, 1).to(out.renders)
    terms = {"mse": torch.nn.functional.mse_loss(pred, target)}
    total = config.mse_weight * terms["mse"]
    if config.perceptual_weight > 0:
        if perceptual is None:
            raise ValueError("perceptual_weight > 0 needs the VGG perceptual loss module")
        terms["perceptual"] = perceptual(pred, target)
        total = total + config.perceptual_weight * terms["perceptual"]
    cam = camera_losses(out.pred_c2w, out.gt_c2w, out.pred_fxfycxcy, out.gt_fxfycxcy, config.camera)
    terms.update({k: cam[k] for k in ("translation", "rotation", "intrinsics")})
    total = total + cam["total"]
    if config.opacity_weight > 0 and out.gaussians.opacity_sh.shape[-1] > 1:  # view-dependent opacity only
        terms["opacity"] = opacity_regularizer(out.gaussians.opacity_sh, generator)
        total = total + config.opacity_weight * terms["opacity"]
    terms["total"] = total
    return terms


def _step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 1009 + rank)


# ------------------------------------------------------------------------------------------------ trainer
class Trainer:
    """Runs :class:`TrainConfig` on ``model`` with batches from ``batches(step)`` and writes to ``output``.

    Args:
        batches: step -> this rank's :class:`Batch` (stateless in the step, see the module docstring).
        run_record: JSON-able facts stored in every checkpoint (``run``) and in ``output/run.json``.
    """

    def __init__(self, model: TwoExpertModel, batches: Callable[[int], Batch], config: TrainConfig, output: Path,
                 par: Parallel, perceptual: VGGPerceptualLoss | None = None, run_record: dict | None = None) -> None:
        self.model, self.batches, self.config, self.output, self.par = model, batches, config, Path(output), par
        self.perceptual = perceptual.to(par.device) if perceptual is not None else None
        self.run_record = run_record or {}
        model.to(par.device).train()
        if config.activation_checkpointing:
            enable_activation_checkpointing(model)
        self.network = data_parallel(model, par)  # what the steps call; self.model is what checkpoints hold
        self.ema = ema_state(model)
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(parameter_groups(model, config.weight_decay), lr=config.lr,
                                           betas=config.betas)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, cosine_schedule(config.warmup, config.steps))
        self.step = 0  # forward-backward passes done
        self.updates = 0  # optimiser steps taken (NaN/Inf steps are skipped)
        # bf16 is the CUDA default of the one precision policy; training never autocasts on the CPU
        self.autocast = resolve_precision("auto" if config.bf16 else "fp32", par.device)

    # --------------------------------------------------------------------------------------- checkpoints
    @property
    def checkpoint_dir(self) -> Path:
        return self.output / CHECKPOINT_DIR

    def state(self) -> dict:
        """The checkpoint dict: the official keys plus RNG states, counters and the run record."""
        return {
            "model": self.model.state_dict(), "ema": self.ema, "optimizer": self.optimizer.state_dict(),
            "lr_scheduler": self.scheduler.state_dict(), "fwdbwd_pass_step": self.step,
            "param_update_step": self.updates,
            "rng": {"torch": torch.get_rng_state(), "python": random.getstate(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
            "run": json.dumps({**self.run_record, "train": asdict(self.config)}, default=str),
        }

    def save(self) -> Path:
        """Write ``checkpoints/ckpt_{step:016}.pt`` atomically (rank 0 only); returns its path."""
        path = self.checkpoint_dir / f"ckpt_{self.step:016d}.pt"
        if self.par.main:
            with atomic_path(path, overwrite=True) as tmp:
                torch.save(self.state(), tmp)
        if self.par.world_size > 1:
            dist.barrier()
        return path

    def resume(self, path: Path) -> None:
        """Restore everything :meth:`state` saved (weights, EMA, optimiser, scheduler, counters, RNG)."""
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
            self.model.load_state_dict(ckpt["model"])
            self.ema = {k: v.to(self.par.device) for k, v in ckpt["ema"].items()}
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["lr_scheduler"])
            self.step, self.updates = int(ckpt["fwdbwd_pass_step"]), int(ckpt["param_update_step"])
            rng = ckpt["rng"]
        except (KeyError, RuntimeError, ValueError) as err:
            raise bad_input(path, f"not a resumable finetune checkpoint of this model ({err})") from None
        torch.set_rng_state(rng["torch"])
        random.setstate(_as_python_state(rng["python"]))
        if rng["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        if self.par.main:
            _truncate_logs(self.output, self.step)

    # ----------------------------------------------------------------------------------------- one step
    def train_step(self, batch: Batch | None = None) -> dict[str, float]:
        """One forward/backward pass on ``batch`` (default: ``batches(step)``) and, unless the loss or the gradient
        is not finite, one optimiser step."""
        c, par = self.config, self.par
        start = time.perf_counter()
        batch = (batch if batch is not None else self.batches(self.step)).to(par.device)
        out = self.network(batch, autocast_dtype=self.autocast, dpt_chunk=c.dpt_chunk)
        terms = objective(out, batch, c, self.perceptual, _step_generator(c.seed, self.step, par.rank))
        terms["total"].backward()  # under DDP, the gradients arrive averaged over the ranks
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, c.grad_clip if c.grad_clip > 0 else math.inf))
        values = average_scalars({k: float(v.detach()) for k, v in terms.items()}, par)
        finite = math.isfinite(values["total"]) and math.isfinite(grad_norm)
        lr = self.optimizer.param_groups[0]["lr"]
        if finite:
            self.optimizer.step()
            update_ema(self.ema, self.model, c.ema_decay)
            self.updates += 1
        self.optimizer.zero_grad(set_to_none=True)
        self.scheduler.step()
        self.step += 1
        mse = values["mse"]
        return {
            "step": self.step, "loss": values.pop("total"), **values,
            "psnr": -10 * math.log10(mse) if mse > 0 else math.inf, "lr": lr, "grad_norm": grad_norm,
            "skipped": int(not finite), "views": batch.context_images.shape[1],
            "targets": batch.target_images.shape[1], "batch": batch.context_images.shape[0] * par.world_size,
            "seconds": time.perf_counter() - start,
        }

    # ------------------------------------------------------------------------------------------ the loop
    def fit(self) -> dict:
        """Train until ``config.steps``; checkpoint every ``save_every`` steps and at the end."""
        c = self.config
        log = _Log(self.output) if self.par.main else None
        first, last_record, skipped = self.step, {}, 0
        # The next batch is decoded in a background thread while this step runs (batches are stateless in the step).
        with _Progress(c.steps, first, c.log_every, quiet=not self.par.main) as progress, \
                ThreadPoolExecutor(max_workers=1) as loader:
            upcoming = loader.submit(self.batches, self.step)
            while self.step < c.steps:
                batch = upcoming.result()
                if self.step + 1 < c.steps:
                    upcoming = loader.submit(self.batches, self.step + 1)
                record = self.train_step(batch)
                skipped += record["skipped"]
                if log is not None:
                    log.write(record)
                progress.update(record)
                last_record = record
                if record["skipped"]:
                    console.warn(f"step {record['step']}: loss or gradient not finite; optimiser step skipped")
                if c.save_every > 0 and self.step % c.save_every == 0 and self.step < c.steps:
                    self.save()
        path = self.save()
        return {"checkpoint": str(path), "steps": self.step, "steps_this_run": self.step - first,
                "optimizer_steps": self.updates, "skipped_steps_this_run": skipped, "last": last_record}


def _as_python_state(state):
    """``random.setstate`` wants tuples; a checkpoint may give lists back."""
    version, internal, gauss = state
    return int(version), tuple(int(x) for x in internal), gauss


# ---------------------------------------------------------------------------------------------- logging
class _Log:
    """``log.jsonl`` (every field) and ``log.csv`` (:data:`LOG_COLUMNS`), appended and flushed per step."""

    def __init__(self, output: Path) -> None:
        output.mkdir(parents=True, exist_ok=True)
        self.jsonl = output / "log.jsonl"
        self.csv = output / "log.csv"
        if not self.csv.exists():
            self.csv.write_text(",".join(LOG_COLUMNS) + "\n")

    def write(self, record: dict) -> None:
        with self.jsonl.open("a") as f:
            f.write(json.dumps(record) + "\n")
        with self.csv.open("a", newline="") as f:
            csv.writer(f).writerow([_fmt(record.get(k, "")) for k in LOG_COLUMNS])


def _fmt(value) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def _truncate_logs(output: Path, step: int) -> None:
    """Drop log rows after ``step`` (written after the checkpoint a run resumes from)."""
    jsonl, table = output / "log.jsonl", output / "log.csv"
    if jsonl.exists():
        rows = [ln for ln in jsonl.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
        jsonl.write_text("".join(r + "\n" for r in rows))
    if table.exists():
        lines = table.read_text().splitlines()
        keep = [lines[0]] + [ln for ln in lines[1:] if ln and int(ln.split(",")[0]) <= step]
        table.write_text("\n".join(keep) + "\n")


def step_summary(record: dict) -> str:
    """The progress line: loss terms, PSNR, learning rate and gradient norm."""
    parts = [f"loss {record['loss']:.4f}", f"mse {record['mse']:.4f}", f"psnr {record['psnr']:.2f}"]
    for key, label in (("perceptual", "perc"), ("translation", "t"), ("rotation", "R"), ("intrinsics", "K"),
                       ("opacity", "opa")):
        if key in record:
            parts.append(f"{label} {record[key]:.4f}")
    parts += [f"lr {record['lr']:.2e}", f"|g| {record['grad_norm']:.3f}",
              f"{record['views']}+{record['targets']}v x{record['batch']}", f"{record['seconds']:.2f}s/it"]
    return " ".join(parts)


class _Progress:
    """A rich progress bar with the loss line on a terminal; a plain log line every ``every`` steps otherwise."""

    def __init__(self, total: int, start: int, every: int, quiet: bool) -> None:
        self.total, self.every, self.quiet = total, max(1, every), quiet
        self.start = start
        self.bar = None
        if not quiet and console.is_interactive() and not console.is_quiet():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("finetune"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                                TextColumn("{task.description}"), console=console.err_console)
            self.task = self.bar.add_task("", total=total, completed=start)

    def __enter__(self) -> "_Progress":
        if self.bar is not None:
            self.bar.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()

    def update(self, record: dict) -> None:
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.update(self.task, completed=record["step"], description=step_summary(record))
        elif record["step"] % self.every == 0 or record["step"] in (self.start + 1, self.total):
            console.log(f"step {record['step']}/{self.total}: {step_summary(record)}")
