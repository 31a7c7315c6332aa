"""One joint training step of 2Xplat: time, FLOPs and peak memory, with and without activation checkpointing.

The step is what ``2xplat finetune`` runs: DA3 on context + target views, MVP on the context views, rendering of the
targets at the predicted cameras, all loss terms (the VGG-19 perceptual loss with random weights, since none are
bundled) and the backward pass; ``--optimizer`` adds the AdamW step and the EMA update. Random weights, full-size
configs (DA3-L + the 2Xplat MVP) by default, 6 context + 6 target views at 224².

* CPU: every configuration runs in its own subprocess, so the peak RSS (``ru_maxrss``) is that configuration's;
  ``MALLOC_MMAP_THRESHOLD_=131072`` makes it track live tensors (glibc otherwise keeps freed heap memory), and a
  watchdog stops a configuration whose RSS passes ``--max-rss-gib`` (the machine is shared).
  The fp32 step without checkpointing needs far more memory; it is skipped (and reported as not run) when less
  than ``--min-free-gib`` (20) GiB is available.
* CUDA (``--device cuda``, when a GPU is present): bf16 autocast for MVP as in training; peak memory is
  ``torch.cuda.max_memory_allocated``.

Time and peak memory are those of a plain step. FLOPs come from a second step under
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions and SDPA; the recomputed forward of checkpointed
blocks included; the rasteriser's numba kernels are not counted): the counter's dispatch mode makes a step several
times slower and keeps far more memory alive, so it never runs inside the measured step. Prints a table and writes
``benchmarks/results/train_step.json``.

    python benchmarks/train_step.py                    # full size, CPU, both settings (minutes each)
    python benchmarks/train_step.py --config tiny      # the fixture-sized model, seconds
    python benchmarks/train_step.py --device cuda      # on a GPU
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import twoxplat  # noqa: F401,I001  (first: sets OMP_WAIT_POLICY before torch loads OpenMP)
import torch

RESULTS = Path(__file__).resolve().parent / "results" / "train_step.json"
CONFIGS = {"full": ("da3-large", "2xplat"), "tiny": ("da3-tiny-g", "tiny")}


def available_gib() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 2**20
    return float("nan")


def watch_rss(limit_gib: float) -> None:
    """Exit this process (code 3) as soon as its resident memory passes ``limit_gib``: the machine is shared."""
    import threading

    page = os.sysconf("SC_PAGE_SIZE")

    def watch() -> None:
        while True:
            rss = int(Path("/proc/self/statm").read_text().split()[1]) * page / 2**30
            if rss > limit_gib:
                print(f"RSS {rss:.1f} GiB passed the {limit_gib:.1f} GiB limit", file=sys.stderr, flush=True)
                os._exit(3)
            time.sleep(0.1)

    threading.Thread(target=watch, daemon=True).start()


def make_batch(views: int, targets: int, size: int, seed: int = 0):
    """Random images and a ring of cameras looking at the origin (GT cameras for the loss)."""
    from twoxplat.cameras import look_at_c2w
    from twoxplat.training.model import Batch

    g = torch.Generator().manual_seed(seed)
    n = views + targets
    angle = torch.linspace(0, 0.8, n)
    eye = torch.stack([3 * torch.sin(angle), 0.2 * torch.cos(3 * angle), -3 * torch.cos(angle)], -1)
    c2w = look_at_c2w(eye, torch.zeros(n, 3), torch.tensor([0.0, -1.0, 0.0])).float()
    fx = torch.tensor([0.9 * size, 0.9 * size, size / 2, size / 2]).expand(n, 4)
    images = torch.rand(1, n, 3, size, size, generator=g)
    return Batch(images[:, :views], images[:, views:], c2w[None, :views], c2w[None, views:], fx[None, :views],
                 fx[None, views:], ["random"], torch.arange(views)[None], torch.arange(views, n)[None])


def warm_up(device: torch.device) -> None:
    """Load the rasteriser's compiled kernels and the optimiser's lazy imports outside the timed step."""
    from twoxplat.render import rasterization

    means = torch.tensor([[0.0, 0.0, 3.0]], device=device, requires_grad=True)
    rgb, _, _ = rasterization(means, torch.tensor([[1.0, 0, 0, 0]], device=device), torch.full((1, 3), 0.1, device=device),
                              torch.full((1,), 0.5, device=device), torch.ones(1, 1, 3, device=device),
                              torch.eye(4, device=device)[None], torch.tensor([[[20.0, 0, 8], [0, 20, 8], [0, 0, 1]]],
                                                                                device=device), 16, 16, sh_degree=0)
    rgb.sum().backward()
    p = torch.nn.Parameter(torch.zeros(2, device=device))
    p.grad = torch.ones(2, device=device)
    torch.optim.AdamW([p]).step()


def run_one(args: argparse.Namespace, checkpointing: bool) -> dict:
    """Build the model and time one step in this process."""
    from torch.utils.flop_counter import FlopCounterMode

    from twoxplat.experts.appearance.mvp import model as mvp
    from twoxplat.experts.geometry.da3 import model as da3
    from twoxplat.training.losses import VGGPerceptualLoss
    from twoxplat.training.model import TwoExpertModel, tiny_model
    from twoxplat.training.trainer import (TrainConfig, ema_state, enable_activation_checkpointing, objective,
                                           parameter_groups, update_ema)

    torch.manual_seed(0)
    device = torch.device(args.device)
    geometry, appearance = CONFIGS[args.config]
    config = mvp.MVP_PRESETS[appearance]
    if args.config == "tiny":
        model = tiny_model(0)
    else:
        model = TwoExpertModel(da3.DepthAnything3(geometry), replace(config, image_size=(args.size, args.size)))
    model.to(device).train()
    params = sum(p.numel() for p in model.parameters())
    if checkpointing:
        enable_activation_checkpointing(model)
    perceptual = None if args.no_perceptual else VGGPerceptualLoss().to(device)
    train = TrainConfig(perceptual_weight=0.0 if perceptual is None else 0.2)
    batch = make_batch(args.views, args.targets, args.size).to(device)
    autocast = torch.bfloat16 if device.type == "cuda" else None
    opt = ema = None
    if args.optimizer:
        opt = torch.optim.AdamW(parameter_groups(model, 0.05), lr=2e-5, betas=(0.9, 0.95))
        ema = ema_state(model)

    def step() -> dict:
        out = model(batch, autocast_dtype=autocast)
        terms = objective(out, batch, train, perceptual, torch.Generator().manual_seed(0))
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        if opt is not None:
            opt.step()
            update_ema(ema, model, 0.999)
        model.zero_grad(set_to_none=opt is not None)
        return {k: float(v) for k, v in terms.items()}

    warm_up(device)
    if device.type == "cuda":
        step()  # warm-up: kernels, allocator, gsplat JIT
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    start = time.perf_counter()
    terms = step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    peak = (torch.cuda.max_memory_allocated() if device.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 2**10) / 2**30
    tflop = None
    if not args.no_flops:  # a second step: the counter's dispatch mode slows the step and inflates its memory
        counter = FlopCounterMode(display=False)
        with counter:
            step()
        tflop = counter.get_total_flops() / 1e12
    result = {
        "device": str(device), "config": args.config, "geometry": geometry, "appearance": appearance,
        "parameters": params, "activation_checkpointing": checkpointing, "views": args.views,
        "targets": args.targets, "size": args.size, "optimizer_step": args.optimizer,
        "perceptual": perceptual is not None, "seconds": seconds, "tflop": tflop, "loss": terms["total"],
    }
    if device.type == "cuda":
        result["peak_gib"] = peak
        result["gpu"] = torch.cuda.get_device_name(device)
    else:
        result["peak_rss_gib"] = peak
        result["rss_before_step_gib"] = rss_before
        result["threads"] = torch.get_num_threads()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", choices=sorted(CONFIGS), default="full")
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--targets", type=int, default=6)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--modes", default="checkpointing,no-checkpointing")
    parser.add_argument("--optimizer", action="store_true", help="include the AdamW step and the EMA update")
    parser.add_argument("--no-perceptual", action="store_true")
    parser.add_argument("--no-flops", action="store_true", help="skip the FLOP-counting step (minutes on the CPU)")
    parser.add_argument("--min-free-gib", type=float, default=20.0,
                        help="skip the step without checkpointing (fp32, CPU) below this much available memory")
    parser.add_argument("--max-rss-gib", type=float, default=None,
                        help="stop a configuration whose RSS passes this (default: available memory - 3 GiB)")
    parser.add_argument("--only", choices=("checkpointing", "no-checkpointing"), help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.only:  # child process: one configuration
        if args.max_rss_gib:
            watch_rss(args.max_rss_gib)
        Path(args.result).write_text(json.dumps(run_one(args, args.only == "checkpointing")))
        return
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit("--device cuda: no CUDA device here")
    rows = []
    for mode in args.modes.split(","):
        free = available_gib()
        if (mode == "no-checkpointing" and args.config == "full" and not args.device.startswith("cuda")
                and free < args.min_free_gib):
            rows.append({"activation_checkpointing": False, "device": args.device, "config": args.config,
                         "not_run": f"only {free:.1f} GiB available (< {args.min_free_gib:g} GiB)"})
            continue
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "result.json"
            child = [sys.executable, __file__, "--only", mode, "--result", str(out), "--config", args.config,
                     "--views", str(args.views), "--targets", str(args.targets), "--size", str(args.size),
                     "--device", args.device] + ["--optimizer"] * args.optimizer + ["--no-perceptual"] * args.no_perceptual
            child += ["--no-flops"] * args.no_flops
            limit = args.max_rss_gib or max(1.0, free - 3.0)
            child += ["--max-rss-gib", str(limit)]
            # Large blocks through mmap, so that freed memory goes back to the OS and the peak RSS is the peak of
            # live tensors rather than glibc's heap high-water mark (3 GiB more on the forward pass alone).
            env = {"MALLOC_MMAP_THRESHOLD_": "131072", **os.environ}
            proc = subprocess.run(child, capture_output=True, text=True, env=env)
            if proc.returncode != 0:
                rows.append({"activation_checkpointing": mode == "checkpointing", "device": args.device,
                             "config": args.config, "not_run": f"failed: {proc.stderr.strip().splitlines()[-1:]}"})
                continue
            row = json.loads(out.read_text())
            row["available_gib_before"] = free
            rows.append(row)

    print(f"\none joint training step, {args.config} config, {args.views}+{args.targets} views at {args.size}², "
          f"device {args.device}{', with AdamW + EMA' if args.optimizer else ''}")
    print(f"{'checkpointing':>14} {'seconds':>9} {'TFLOP':>8} {'peak GiB':>9}  note")
    for r in rows:
        if "not_run" in r:
            print(f"{str(r['activation_checkpointing']):>14} {'-':>9} {'-':>8} {'-':>9}  not run: {r['not_run']}")
            continue
        peak = r.get("peak_gib", r.get("peak_rss_gib"))
        note = "GPU allocated" if "peak_gib" in r else f"peak RSS, {r['threads']} threads"
        tflop = "-" if r["tflop"] is None else f"{r['tflop']:.3f}"
        print(f"{str(r['activation_checkpointing']):>14} {r['seconds']:9.2f} {tflop:>8} {peak:9.2f}  {note}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    key = f"{args.config}-{args.device}-{args.views}+{args.targets}-{args.size}" + ("-opt" if args.optimizer else "")
    previous[key] = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__,
                     "cpu_count": os.cpu_count(), "rows": rows}
    RESULTS.write_text(json.dumps(previous, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
