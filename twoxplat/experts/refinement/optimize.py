"""Photometric optimisation of Gaussians (and optionally of the cameras) against posed images, through our rasteriser.

One loop serves the classical appearance expert (a short fit from its MVS start, :data:`CLASSICAL`) and
``2xplat refine --mode gaussians`` (the post-optimisation of pose-free methods, :data:`POST_OPTIMIZATION`); they
differ only in their settings.

3DGS-style: Adam on means, log-scales, rotations, opacity and colour SH; one view per step, the views in seeded
random passes; the position learning rate (times the camera extent) decays exponentially to ``lr_means_final`` of
its start. Optional: coarse-to-fine ``levels`` (a step at half resolution costs about a quarter), pruning of
near-transparent Gaussians at fixed points of the run, removal of Gaussians in front of the cameras' near bounds
(when given), and a per-camera left se(3) twist per step
(``with_poses``; folded into the camera and reset, as YoNoSplat's EPA does).

View-dependent opacity (``opacity_sh``) is optimised as such and re-evaluated from the camera centre at every step;
``opacity_logits`` is reset to its sphere average ``SH_C0·a_0`` afterwards so that ordinary viewers see it.

The run follows a fixed schedule of ``iterations`` steps (learning-rate decay, coarse levels and pruning points are
fractions of it), so the same seed gives the same result bit for bit. ``budget_s`` is an optional wall-clock cap:
the clock starts before the first step (so first-run kernel compilation counts) and is read between steps; once it
is reached the run stops there, at most one step over, and says so. The loop runs with one torch thread (restored
afterwards): its tensors are small, and the rasteriser's numba threads share the cores.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from twoxplat import console
from twoxplat.cameras import Cameras, camera_centers, project_points, quat_wxyz_to_rotmat, scale_intrinsics
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.experts.refinement.epa import image_loss, perturb_left
from twoxplat.io.masks import kept
from twoxplat.metrics.image import fill_masked, masked_mean
from twoxplat.render.scene import render_gaussians

LOSSES = ("l1+ssim", "mse", "mse+lpips")
#: Steps of the classical expert's fit (at the images' own size, densified, antialiased; :data:`CLASSICAL`). Held-out
#: PSNR on 2 cores at the stored size, 1000 / 900 / 800 steps: fern (17 views, 504x378) 26.37 / 26.35 / 26.24 dB in
#: 165 / 169 / 148 s; lego (24 views, 400²) 29.26 / 29.11 / 29.08 dB in 85 / 86 / 77 s. 800 keeps fern well inside
#: three minutes on a loaded box (the plain-3DGS baseline reaches 25.84 and 28.74 dB in 180 s).
CLASSICAL_STEPS = 800
#: The clock of ``budget_s`` (a module attribute so that tests can drive it).
_clock = time.perf_counter


@dataclass(frozen=True)
class OptimizeConfig:
    """Settings of :func:`optimize_gaussians`; the defaults are :data:`CLASSICAL`'s."""

    iterations: int = CLASSICAL_STEPS  #: the step schedule (0: no optimisation)
    budget_s: float | None = None  #: optional wall-clock cap in seconds, checked between steps (None: no cap)
    #: ``l1+ssim``: (1-λ)·L1 + λ·(1-SSIM) with a 7×7 box-window SSIM (cheap to differentiate on a CPU);
    #: ``mse``; ``mse+lpips``: + ``lpips_weight``·LPIPS (a perceptual model is required).
    loss: str = "l1+ssim"
    ssim_weight: float = 0.2
    lpips_weight: float = 0.05
    # Far above the usual 3DGS rates: the classical runs are a few hundred steps from an MVS start, not 30k from
    # SfM points. On fern (256x192, 17 views), held-out PSNR after 150 / 500 steps: 25.2 / 27.1 dB with these,
    # 23.6 / 25.9 dB with a quarter of the means/scales/colour rates and half the opacity rate.
    lr_means: float = 2e-3  #: times the camera extent (:func:`camera_extent`)
    lr_means_final: float = 0.01  #: fraction of ``lr_means`` reached at the end of the run (exponential decay)
    lr_quats: float = 1e-3
    lr_scales: float = 4e-2
    lr_opacity: float = 1e-1
    lr_sh: float = 4e-2
    #: Coarse-to-fine: ``(until, factor)`` pairs, in order: steps before fraction ``until`` of the run render at
    #: 1/``factor`` of the images' resolution (box-downsampled targets); the rest at full resolution.
    levels: tuple[tuple[float, int], ...] = ((0.5, 2),)
    prune_opacity: float = 0.005  #: Gaussians below this opacity are dropped at the pruning points
    prune_at: tuple[float, ...] = (0.5,)  #: fractions of the run at which pruning happens
    #: 3DGS densification every ``densify_every`` steps (0: never) until fraction ``densify_until`` of the run:
    #: Gaussians whose mean 2D positional gradient (NDC units) exceeds ``densify_grad`` are cloned when small
    #: (largest std ≤ 1 % of the camera extent) and split in two 1.6x smaller ones when large; at most
    #: ``densify_max`` in all (the strongest gradients first), transparent ones are pruned at the same time.
    densify_every: int = 0
    densify_until: float = 0.6
    densify_grad: float = 2e-4
    densify_max: int = 1_000_000
    prune_near_every: int = 100  #: steps between removals of Gaussians in front of a camera's near bound (0: never)
    with_poses: bool = False  #: optimise every camera jointly (a left se(3) twist per step)
    pose_lr: float = 1e-3  #: Adam lr of the twists (radians; translation in camera-extent units)
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    backend: str = "auto"
    #: "classic", "antialiased" (:func:`twoxplat.render.api.rasterization`) or "auto": as the Gaussians' metadata says
    rasterize_mode: str = "auto"
    device: str = "cpu"  #: where the Gaussians and images live during the optimisation


#: The classical appearance expert's fit: the defaults, antialiased, densified every 100 steps for the first 40 % up
#: to 300k Gaussians. Fern at 504x378 (17 views, 2 cores, 1000 steps), held-out PSNR at 504 px / 256 px: classic
#: 25.92 / 25.15 dB, antialiased 26.05 / 28.45, + densification 26.37 / 28.59; lego 28.56 -> 29.26 dB with it.
CLASSICAL = OptimizeConfig(rasterize_mode="antialiased", densify_every=100, densify_until=0.4, densify_max=300_000)
#: ``refine --mode gaussians``: 3DGS's learning rates, constant, full resolution, no pruning, 300 steps.
POST_OPTIMIZATION = OptimizeConfig(
    iterations=300, budget_s=None, lr_means=1.6e-4, lr_means_final=1.0, lr_quats=1e-3, lr_scales=5e-3,
    lr_opacity=2.5e-2, lr_sh=2.5e-3, levels=(), prune_at=(),
)


def camera_extent(cameras: Cameras) -> float:
    """3DGS's scene extent: 1.1 × the largest distance of a camera centre from their mean (1 for one camera)."""
    if len(cameras) < 2:
        return 1.0
    centers = camera_centers(cameras.w2c)
    return max(1.1 * float((centers - centers.mean(0)).norm(dim=-1).max()), 1e-6)


def box_ssim(x: Tensor, y: Tensor, window: int = 7, mask: Tensor | None = None) -> Tensor:
    """Mean SSIM of ``[C, H, W]`` images with a uniform ``window²`` window (float32, "same" size, edge-clipped); with
    ``mask`` ``[H, W]`` (bool, True = kept) the mean over the kept pixels of the SSIM map.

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
    return s.mean() if mask is None else masked_mean(s, mask)


def optimize_gaussians(
    gaussians: Gaussians,
    images: Sequence[Tensor],
    cameras: Cameras,
    config: OptimizeConfig = CLASSICAL,
    generator: torch.Generator | None = None,
    perceptual=None,
    near: Tensor | None = None,
    masks: Sequence[Tensor] | None = None,
) -> tuple[Gaussians, Cameras, dict]:
    """Fit ``gaussians`` to ``images`` (``[3, H_i, W_i]`` in ``[0, 1]`` at the cameras' sizes) seen by ``cameras``.

    Returns the Gaussians (float32 on the CPU; same frame, SH degree and metadata), the cameras (optimised with
    ``with_poses``, else unchanged) and stats: ``steps_done``, ``steps_planned``,
    ``stopped_by_budget``, ``seconds``, ``pruned``, ``final_loss`` (mean of the last 10 steps) and ``loss_curve``.
    Shows a progress bar (loss and PSNR of the step's view, Gaussian count) and warns when ``budget_s`` cut the
    schedule short.

    ``near`` ``[V]`` (optional): each camera's near bound in camera z, in front of which it sees no surface (e.g. the
    MVS sweep's near plane). Every ``prune_near_every`` steps, Gaussians that some camera sees (centre inside its
    image) nearer than its bound are removed: floaters that cover a context view's pixels from close by, which the
    photometric loss alone keeps, and which sit in front of novel views.

    ``masks`` (optional): per image ``[H_i, W_i]`` bool, True = kept (:mod:`twoxplat.io.masks`); masked pixels weigh
    nothing in the loss, which is normalised by the kept pixels, at every coarse level too.
    """
    if config.iterations < 0 or (config.budget_s is not None and not config.budget_s > 0):
        raise ValueError(f"iterations must be >= 0 and budget_s None or > 0, got {config.iterations}, "
                         f"{config.budget_s}")
    if config.loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {config.loss!r}")
    generator = generator or torch.Generator().manual_seed(0)
    device = torch.device(config.device)
    gaussians = gaussians.to(device, torch.float32)  # the fields that are not optimised ride along
    extent = camera_extent(cameras)
    opacity_key = "opacity_sh" if gaussians.opacity_sh is not None else "opacity_logits"
    lrs = {"means": config.lr_means * extent, "quats": config.lr_quats, "log_scales": config.lr_scales,
           opacity_key: config.lr_opacity, "sh": config.lr_sh}
    params = {k: getattr(gaussians, k).detach().clone().requires_grad_(True) for k in lrs}
    optimizer = _adam(params, lrs)
    w2c = cameras.w2c.to(device, torch.float32).clone()
    tau = torch.zeros(len(cameras), 6, device=device, requires_grad=True)
    pose_opt = torch.optim.Adam([tau], lr=config.pose_lr) if config.with_poses else None
    twist_scale = torch.tensor([extent] * 3 + [1.0] * 3, device=device)
    full = [img.to(device, torch.float32) for img in images]
    full_masks = None if masks is None else [m.to(device) for m in masks]
    levels = [(until, _level(full, cameras.K, factor, device, full_masks)) for until, factor in config.levels
              if factor > 1]
    # (until, (targets, intrinsics, masks or None))
    levels.append((math.inf, (full, cameras.K.to(device, torch.float32), full_masks)))

    prune_points = sorted(config.prune_at)
    grad_sum = torch.zeros(len(gaussians), device=device)
    seen = torch.zeros(len(gaussians), device=device)
    densified = 0
    order: list[int] = []
    losses: list[float] = []
    pruned = pruned_near = step = 0
    planned, budget = config.iterations, config.budget_s
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = _clock()
    try:
        with console.progress("optimising", total=planned, unit="steps") as advance:
            while step < planned and (budget is None or _clock() - start < budget):
                progress = step / planned
                if near is not None and config.prune_near_every and step and step % config.prune_near_every == 0:
                    keep = ~in_front_of_near(params["means"].detach(), cameras, near)
                    pruned_near += int((~keep).sum())
                    if not keep.all():
                        params, optimizer, gaussians, grad_sum, seen = _keep_rows(
                            keep, params, optimizer, lrs, gaussians, grad_sum, seen)
                if prune_points and progress >= prune_points[0]:
                    prune_points.pop(0)
                    keep = torch.sigmoid(_opacity_logit(params, opacity_key)) >= config.prune_opacity
                    pruned += int((~keep).sum())
                    if not keep.all():
                        params, optimizer, gaussians, grad_sum, seen = _keep_rows(
                            keep, params, optimizer, lrs, gaussians, grad_sum, seen)
                for group in optimizer.param_groups:
                    if group["name"] == "means":
                        group["lr"] = lrs["means"] * config.lr_means_final**progress
                if not order:
                    order = torch.randperm(len(cameras), generator=generator).tolist()
                v = order.pop()
                targets, K, level_masks = next(level for until, level in levels if progress < until)
                gt, mask = targets[v], None if level_masks is None else level_masks[v]
                view_w2c = perturb_left(w2c[v : v + 1], tau[v : v + 1] * twist_scale) if pose_opt else w2c[v : v + 1]
                view = Cameras([cameras.names[v]], view_w2c, K[v : v + 1], torch.tensor([gt.shape[-1]]),
                               torch.tensor([gt.shape[-2]]))
                meta: list = []
                out = render_gaussians(replace(gaussians, **params), view, background=config.background,
                                       render_mode="RGB", backend=config.backend,
                                       rasterize_mode=config.rasterize_mode, meta=meta if config.densify_every else None)
                pred = out["rgb"][0].permute(2, 0, 1)
                loss = _loss(pred, gt, config, perceptual, mask)
                optimizer.zero_grad(set_to_none=True)
                if pose_opt:
                    pose_opt.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                if pose_opt:
                    pose_opt.step()
                    with torch.no_grad():
                        w2c[v : v + 1] = perturb_left(w2c[v : v + 1], tau[v : v + 1] * twist_scale)
                        tau.zero_()
                losses.append(float(loss.detach()))
                step += 1
                if config.densify_every:
                    norm, visible = screen_gradient(meta[0][1])
                    grad_sum += norm
                    seen += visible
                    if step % config.densify_every == 0 and step / planned < config.densify_until:
                        rows, params, optimizer = densify(params, optimizer, lrs, grad_sum / seen.clamp_min(1),
                                                          opacity_key, extent, config, generator)
                        gaussians = gaussians.subset(rows)
                        grad_sum, seen = torch.zeros(len(rows), device=device), torch.zeros(len(rows), device=device)
                        densified += 1
                psnr = -10 * math.log10(max(float(F.mse_loss(pred.detach(), gt)), 1e-10))
                advance(status=f"loss {losses[-1]:.4f}, {psnr:.2f} dB on {cameras.names[v]}, "
                        f"{len(gaussians):,} Gaussians")
    finally:
        torch.set_num_threads(threads)
    seconds = _clock() - start
    if step < planned:
        console.warn(f"stopped at step {step} of {planned}: --budget-s {budget:g} reached")
    result = replace(gaussians, **{k: p.detach() for k, p in params.items()}).to("cpu")
    if result.opacity_sh is not None:
        result = replace(result, opacity_logits=SH_C0 * result.opacity_sh[:, 0])
    out_cams = replace(cameras, w2c=w2c.detach().to(cameras.w2c)) if config.with_poses else cameras
    stats = {"steps_done": step, "steps_planned": planned, "stopped_by_budget": step < planned,
             "seconds": seconds, "pruned": pruned, "pruned_near": pruned_near, "densifications": densified,
             "final_loss": sum(losses[-10:]) / max(len(losses[-10:]), 1),
             "loss_curve": losses}
    return result, out_cams, stats


def in_front_of_near(means: Tensor, cameras: Cameras, near: Tensor) -> Tensor:
    """``[N]`` bool: some camera (w2c ``[V, 4, 4]``, K at its width × height) sees the point ``means`` ``[N, 3]``
    inside its image, in front of it, nearer than its ``near`` ``[V]`` (camera z)."""
    out = torch.zeros(len(means), dtype=torch.bool, device=means.device)
    w2c, K = cameras.w2c.to(means), cameras.K.to(means)
    for v in range(len(cameras)):
        uv, z = project_points(means, w2c[v], K[v])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < float(cameras.width[v])) & (uv[:, 1] >= 0) & (
            uv[:, 1] < float(cameras.height[v]))
        out |= inside & (z > 0) & (z < float(near[v]))
    return out


def _level(full: list[Tensor], K: Tensor, factor: int, device: torch.device, masks: list[Tensor] | None
           ) -> tuple[list[Tensor], Tensor, list[Tensor] | None]:
    """Targets box-downsampled by ``factor``, the intrinsics ``[V, 3, 3]`` of their pixel grids and the ``masks``
    ``[H, W]`` on those grids (:func:`twoxplat.io.masks.kept` of the same pooling; None without masks)."""
    small = [F.avg_pool2d(img[None], factor)[0] for img in full]
    Ks = torch.stack([scale_intrinsics(K[v], s.shape[-1] / f.shape[-1], s.shape[-2] / f.shape[-2])
                      for v, (s, f) in enumerate(zip(small, full))])
    small_masks = None if masks is None else [kept(F.avg_pool2d(m[None].float(), factor)[0]) for m in masks]
    return small, Ks.to(device, torch.float32), small_masks


def _loss(pred: Tensor, gt: Tensor, config: OptimizeConfig, perceptual, mask: Tensor | None = None) -> Tensor:
    """The step's loss of ``pred`` against ``gt`` ``[3, H, W]``, over the pixels ``mask`` ``[H, W]`` keeps (all when
    None; the render stands in for the target elsewhere, so that SSIM windows see no masked content)."""
    if config.loss != "l1+ssim":
        return image_loss([pred], [gt], config.loss, perceptual, config.lpips_weight,
                          masks=None if mask is None else [mask])[0]
    if mask is not None:
        gt = fill_masked(pred, gt, mask)
    loss = (1 - config.ssim_weight) * masked_mean((pred - gt).abs(), mask)
    if config.ssim_weight > 0:
        loss = loss + config.ssim_weight * (1 - box_ssim(pred, gt, mask=mask))
    return loss


def _opacity_logit(params: dict[str, Tensor], key: str) -> Tensor:
    """The opacity logit the pruning looks at: the sphere average for view-dependent opacity."""
    p = params[key].detach()
    return SH_C0 * p[:, 0] if key == "opacity_sh" else p


def _adam(params: dict[str, Tensor], lrs: dict[str, float]) -> torch.optim.Adam:
    return torch.optim.Adam([{"params": [p], "lr": lrs[k], "name": k} for k, p in params.items()], eps=1e-15)


def screen_gradient(meta: dict) -> tuple[Tensor, Tensor]:
    """After a backward pass through one view's :func:`~twoxplat.render.api.rasterization` (``meta`` with
    ``means2d`` retaining its gradient): each Gaussian's 2D positional gradient norm in NDC units ``[N]`` (0 where
    unseen) and whether the view saw it ``[N]`` (float 0/1): the statistics 3DGS densifies on."""
    with torch.no_grad():
        g2d = meta["means2d"].grad[0] * torch.tensor([meta["width"] / 2, meta["height"] / 2])
        visible = (meta["radii"][0] > 0).all(-1)
        return torch.where(visible, g2d.norm(dim=-1), 0.0), visible.float()


def densify(params: dict[str, Tensor], optimizer: torch.optim.Adam, lrs: dict[str, float], grad: Tensor,
            opacity_key: str, extent: float, config: OptimizeConfig, generator: torch.Generator
            ) -> tuple[Tensor, dict[str, Tensor], torch.optim.Adam]:
    """One 3DGS densification (thresholds of ``config``, see :class:`OptimizeConfig`) of the Adam-optimised
    ``params`` (``[N, ...]`` each, learning rates ``lrs``) given each Gaussian's mean NDC gradient ``grad`` ``[N]``.

    Returns the source row ``[M]`` of every new row (for the fields that are not optimised), the parameters and an
    Adam that keeps the moments of the kept rows (new rows start at zero). Split children are sampled inside their
    parent (its std and rotation) and 1.6x smaller."""
    with torch.no_grad():
        n = len(grad)
        alive = torch.sigmoid(_opacity_logit(params, opacity_key)) >= config.prune_opacity
        room = max(config.densify_max - int(alive.sum()), 0)
        hot = (grad > config.densify_grad) & alive
        if int(hot.sum()) > room:  # the strongest gradients first
            hot = torch.zeros_like(hot).index_fill_(0, torch.argsort(grad, descending=True)[:room], True) & hot
        big = params["log_scales"].exp().amax(-1) > 0.01 * extent
        clone, split = (hot & ~big).nonzero()[:, 0], (hot & big).nonzero()[:, 0]
        keep = (alive & ~(hot & big)).nonzero()[:, 0]
        rows = torch.cat([keep, clone, split, split])
        new = {k: p.detach()[rows].clone() for k, p in params.items()}
        children = slice(len(keep) + len(clone), len(rows))
        R = quat_wxyz_to_rotmat(F.normalize(new["quats"][children], dim=-1))
        std = new["log_scales"][children].exp()
        offset = torch.randn(std.shape, generator=generator).to(std) * std
        new["means"][children] += (R @ offset[..., None])[..., 0]
        new["log_scales"][children] -= math.log(1.6)
        is_old = torch.arange(len(rows)) < len(keep)
    new_params = {k: v.requires_grad_(True) for k, v in new.items()}
    new_opt = _adam(new_params, lrs)
    for old_group, group in zip(optimizer.param_groups, new_opt.param_groups):
        group["lr"] = old_group["lr"]
        state = optimizer.state.get(old_group["params"][0])
        if state:
            new_opt.state[group["params"][0]] = {
                k: (torch.where(is_old.view(-1, *[1] * (v.ndim - 1)), v[rows], 0) if torch.is_tensor(v) and v.ndim > 0
                    and v.shape[0] == n else v) for k, v in state.items()}
    return rows, new_params, new_opt


def _keep_rows(keep: Tensor, params: dict[str, Tensor], optimizer: torch.optim.Adam, lrs: dict[str, float],
               gaussians: Gaussians, *stats: Tensor) -> tuple:
    """Rows ``keep`` of every parameter (a new Adam continues from the kept rows of the moments), of the Gaussians'
    other fields and of each per-Gaussian statistic in ``stats``: ``(params, optimizer, gaussians, *stats)``."""
    new_params, states = {}, {}
    for group in optimizer.param_groups:
        old = group["params"][0]
        new = old.detach()[keep].clone().requires_grad_(True)
        state = optimizer.state.get(old)
        if state:
            states[group["name"]] = {k: (v[keep] if torch.is_tensor(v) and v.ndim > 0 else v) for k, v in state.items()}
        new_params[group["name"]] = new
    new_opt = _adam(new_params, lrs)
    for group in new_opt.param_groups:
        group["lr"] = next(g["lr"] for g in optimizer.param_groups if g["name"] == group["name"])
        if group["name"] in states:
            new_opt.state[group["params"][0]] = states[group["name"]]
    return (new_params, new_opt, gaussians.subset(keep), *(stat[keep] for stat in stats))
