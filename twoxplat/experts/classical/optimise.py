"""A short photometric optimisation of Gaussians against posed images through our rasterizer.

3DGS-style: Adam on means, log-scales, rotations, opacity logits and colour; loss ``(1-λ)·L1 + λ·(1-SSIM)`` on one
view per step (views in a seeded random order, one pass after another); the position learning rate decays
exponentially over the run. The first part of the run works at half resolution, where a step costs about a
quarter as much (the MVS start only needs coarse corrections first). The run stops after ``iterations`` steps or when the wall-clock ``budget_s`` is spent,
whichever comes first; only a step limit makes the result reproducible bit for bit (a time budget depends on the
machine's speed). The clock starts after the first step, which may include compiling the CPU kernels. The loop runs with one torch thread (restored afterwards). Near-transparent Gaussians are pruned at a few fixed points of the run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from twoxplat.cameras import Cameras, camera_centers, scale_intrinsics
from twoxplat.gaussians import Gaussians
import torch.nn.functional as F
from twoxplat.render.scene import render_gaussians


@dataclass
class OptimiseConfig:
    budget_s: float = 60.0  #: wall-clock limit of the optimisation, seconds
    iterations: int | None = None  #: step limit (None: until the budget is spent)
    # Far above the usual 3DGS rates: the runs are a few hundred steps from an MVS start, not 30k from SfM points.
    # On fern (256x192, 17 views), held-out PSNR after 150 / 500 steps: 25.2 / 27.1 dB with these, 23.6 / 25.9 dB
    # with a quarter of the means/scales/colour rates and half the opacity rate.
    lr_means: float = 2e-3  #: times the camera extent; decays to 1 % of this over the run
    lr_scales: float = 4e-2
    lr_quats: float = 1e-3
    lr_opacity: float = 1e-1
    lr_colors: float = 4e-2
    ssim_weight: float = 0.2
    coarse_fraction: float = 0.5  #: the first part of the run renders at 1/coarse_factor resolution (cheaper steps)
    coarse_factor: int = 2
    prune_opacity: float = 0.005  #: Gaussians below this opacity are dropped at the pruning points
    prune_at: tuple[float, ...] = (0.5,)  #: fractions of the run at which pruning happens
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    backend: str = "auto"
    device: str = "cpu"  #: where the Gaussians and images live during the optimisation


def camera_extent(cameras: Cameras) -> float:
    """1.1 × the largest distance of a camera centre from their mean (3DGS's scene extent), at least 1e-6."""
    centers = camera_centers(cameras.w2c)
    return max(1.1 * float((centers - centers.mean(0)).norm(dim=-1).max()), 1e-6)


def box_ssim(x: Tensor, y: Tensor, window: int = 7) -> Tensor:
    """Mean SSIM of ``[C, H, W]`` images with a uniform ``window²`` window (float32, "same" size, edge-clipped).

    A training loss only: the box window is several times cheaper to differentiate on a CPU than the 11-tap
    Gaussian of the reported metric (:func:`twoxplat.metrics.image.ssim`).
    """
    # One pooling call over all five moment images: a third of the time of five separate calls on a CPU.
    moments = torch.cat([x, y, x * x, y * y, x * y])[None]
    mx, my, mxx, myy, mxy = F.avg_pool2d(
        moments, window, stride=1, padding=window // 2, count_include_pad=False
    )[0].chunk(5)
    vx = mxx - mx * mx
    vy = myy - my * my
    cxy = mxy - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.mean()


def _progress(step: int, elapsed: float, config: OptimiseConfig) -> tuple[float, bool]:
    """Fraction of the run done (by steps when a step limit is set, so schedules stay reproducible; else by time)
    and whether to stop (step limit reached or budget spent)."""
    by_time = elapsed / config.budget_s if config.budget_s > 0 else math.inf
    if config.iterations is None:
        return min(by_time, 1.0), by_time >= 1.0
    return step / max(config.iterations, 1), step >= config.iterations or by_time >= 1.0


def optimise_gaussians(
    gaussians: Gaussians,
    images: Tensor,
    cameras: Cameras,
    config: OptimiseConfig | None = None,
    generator: torch.Generator | None = None,
) -> tuple[Gaussians, dict]:
    """Fit ``gaussians`` to ``images`` ``[V, 3, H, W]`` (in ``[0, 1]``) seen by ``cameras`` (intrinsics at ``H × W``).

    Returns the optimised Gaussians (same frame, SH degree unchanged) and stats: ``iterations``, ``seconds``,
    ``final_loss`` (mean of the last 10 steps), ``pruned``.
    """
    config = config or OptimiseConfig()
    generator = generator or torch.Generator().manual_seed(0)
    extent = camera_extent(cameras)
    device = torch.device(config.device)
    params = {
        name: getattr(gaussians, name).detach().to(device=device, dtype=torch.float32).clone().requires_grad_(True)
        for name in ("means", "quats", "log_scales", "opacity_logits", "sh")
    }
    lrs = {
        "means": config.lr_means * extent, "quats": config.lr_quats, "log_scales": config.lr_scales,
        "opacity_logits": config.lr_opacity, "sh": config.lr_colors,
    }

    optimizer = torch.optim.Adam([{"params": [p], "lr": lrs[k], "name": k} for k, p in params.items()], eps=1e-15)
    full = images.to(device=device, dtype=torch.float32)
    levels = [(full, cameras)]  # (targets [V, 3, h, w], cameras at h × w): full resolution, then the coarse level
    if config.coarse_fraction > 0 and config.coarse_factor > 1:
        small = F.avg_pool2d(full, config.coarse_factor)
        levels.append((small, _rescaled(cameras, small.shape[-1], small.shape[-2])))
    threads = torch.get_num_threads()
    # The per-step tensors are small: one torch thread is as fast on a free machine and several times faster when
    # other processes (or the rasterizer's own numba threads) share the cores.
    torch.set_num_threads(1)
    try:
        params, step, pruned, losses, seconds = _fit(gaussians, params, optimizer, lrs, levels, config, generator)
    finally:
        torch.set_num_threads(threads)
    result = replace(gaussians, **{k: p.detach().cpu() for k, p in params.items()}, opacity_sh=None)
    stats = {
        "iterations": step, "seconds": seconds, "pruned": pruned,
        "final_loss": sum(losses[-10:]) / max(len(losses[-10:]), 1),
    }
    return result, stats


def _fit(
    gaussians: Gaussians, params: dict[str, Tensor], optimizer: torch.optim.Adam, lrs: dict[str, float],
    levels: list[tuple[Tensor, Cameras]], config: OptimiseConfig, generator: torch.Generator,
) -> tuple[dict[str, Tensor], int, int, list[float], float]:
    """The optimisation loop of :func:`optimise_gaussians`; returns the final parameters, steps, number pruned,
    per-step losses and wall seconds."""
    cameras = levels[0][1]
    prune_points = sorted(config.prune_at)
    order: list[int] = []
    losses: list[float] = []
    pruned = 0
    step = 0
    first = start = time.perf_counter()
    while True:
        progress, done = _progress(step, time.perf_counter() - start, config)
        if done:
            break
        if prune_points and progress >= prune_points[0]:
            prune_points.pop(0)
            keep = torch.sigmoid(params["opacity_logits"].detach()) >= config.prune_opacity
            if not keep.all():
                pruned += int((~keep).sum())
                params = _prune(params, optimizer, keep)
                optimizer = _rebuild(params, optimizer)
        for group in optimizer.param_groups:  # exponential decay of the position step, 100x over the run
            if group["name"] == "means":
                group["lr"] = lrs["means"] * 0.01**progress
        if not order:
            order = torch.randperm(len(cameras), generator=generator).tolist()
        v = order.pop()
        targets, cams = levels[-1] if progress < config.coarse_fraction else levels[0]
        g = replace(gaussians, **params, opacity_sh=None)
        out = render_gaussians(g, cams.select([v]), background=config.background, render_mode="RGB",
                               backend=config.backend)
        pred = out["rgb"][0].permute(2, 0, 1)
        gt = targets[v]
        loss = (1 - config.ssim_weight) * (pred - gt).abs().mean()
        if config.ssim_weight > 0:
            loss = loss + config.ssim_weight * (1 - box_ssim(pred, gt))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        step += 1
        if step == 1:
            start = time.perf_counter()
    return params, step, pruned, losses, time.perf_counter() - first


def _rescaled(cameras: Cameras, width: int, height: int) -> Cameras:
    """The same cameras with intrinsics for images resized to ``width × height``."""
    K = scale_intrinsics(cameras.K, width / int(cameras.width[0]), height / int(cameras.height[0]))
    n = len(cameras)
    return Cameras(cameras.names, cameras.w2c, K, torch.full((n,), width), torch.full((n,), height))


def _prune(params: dict[str, Tensor], optimizer: torch.optim.Adam, keep: Tensor) -> dict[str, Tensor]:
    """Keep rows ``keep`` of every parameter and of its Adam moments (stored on the new tensors)."""
    out = {}
    for group in optimizer.param_groups:
        old = group["params"][0]
        new = old.detach()[keep].clone().requires_grad_(True)
        state = optimizer.state.get(old)
        if state:
            new._adam_state = {k: (v[keep] if torch.is_tensor(v) and v.ndim > 0 else v) for k, v in state.items()}
        out[group["name"]] = new
    return out


def _rebuild(params: dict[str, Tensor], old: torch.optim.Adam) -> torch.optim.Adam:
    """A new Adam over ``params`` that continues from the pruned moments."""
    optimizer = torch.optim.Adam(
        [{"params": [p], "lr": g["lr"], "name": g["name"]} for g, p in zip(old.param_groups, params.values())],
        eps=1e-15,
    )
    for p in params.values():
        state = getattr(p, "_adam_state", None)
        if state is not None:
            optimizer.state[p] = state
            del p._adam_state
    return optimizer
