"""Refine stage: a .ply + its COLMAP model + images -> aligned cameras (EPA) or post-optimised Gaussians.

``mode="epa"`` aligns the target cameras to their images with the Gaussians frozen (:mod:`twoxplat.experts.refinement.epa`,
both official parametrisations). ``mode="gaussians"`` is the "post-optimisation" of pose-free methods: the
Gaussians (and with ``with_poses`` every camera, jointly) are optimised against the views for a number of steps or
a time budget.

Output workspace ``OUT/``, written atomically as a whole:

* ``sparse/0``: the COLMAP model of every camera of the input model, targets aligned (epa) or all cameras
  (gaussians + poses); intrinsics and points3D unchanged;
* ``scene.ply`` (gaussians mode): INRIA layout, the input's metadata plus a ``refine`` record;
* ``renders/<name>.png``: renders of the optimised views from the **final** parameters (re-rendered after the
  last step), at the working resolution;
* ``2xplat.json``: ``{"refine": {...}}`` with every setting (EPA variant, lr, loss, iterations, frame, ...) and
  per-view results.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Iterable

import torch
from torch import Tensor

from twoxplat import __version__, console
from twoxplat.cameras import Cameras, camera_centers
from twoxplat.errors import MissingWeightsError, UsageError, bad_input
from twoxplat.gaussians import Gaussians
from twoxplat.io.atomic import MANIFEST, Owned, atomic_path, check_writable
from twoxplat.io.colmap import find_model_dir, read_model, write_model
from twoxplat.io.undistort import pinhole_inputs
from twoxplat.io.images import load_image, size_mismatch, write_image
from twoxplat.io.masks import check_folder, load_mask, load_view_masks
from twoxplat.io.preprocess import load_views
from twoxplat.io.layout import REFINED, model_file
from twoxplat.io.ply import read_ply, write_ply
from twoxplat.metrics.image import finite_or_none
from twoxplat.experts.refinement.optimize import POST_OPTIMIZATION, optimize_gaussians
from twoxplat.io.layout import output_name
from twoxplat.experts.refinement.epa import (
    LOSSES,
    VARIANTS,
    EPAConfig,
    align_cameras,
    image_loss,
    parameter_frame,
    pose_change,
)
from twoxplat.render import pick_backend
from twoxplat.render.scene import render_gaussians
from twoxplat.runtime import resolve_device, resolve_precision

MODES = ("epa", "gaussians")
FRAMES = ("context", "world")
#: Metadata key (list of image names) under which a producer records the views the Gaussians were made from.
CONTEXT_KEY = "context_views"
SIDECAR = "2xplat.json"
#: Where the output's COLMAP model lies in it (written by :func:`write_model`, with its own manifest).
MODEL = "sparse/0/"


def owned_renders(names: Iterable[str]) -> Owned:
    """Whether a file in an existing output folder is one that refining the views ``names`` writes (an existing
    folder holding others is not replaced)."""
    renders = {f"renders/{output_name(n)}" for n in names}

    def ours(relative: str) -> bool:
        model = relative.removeprefix(MODEL)
        return (relative in (SIDECAR, "scene.ply", MODEL + MANIFEST) or relative in renders
                or (model != relative and model_file(model)))

    return ours


@dataclass
class RefineConfig:
    """Options of ``2xplat refine`` (the CLI flags of the same names)."""

    mode: str = "epa"  #: epa | gaussians
    targets: list[str] | None = None  #: views to optimise (epa default: every non-context camera; gaussians: all)
    epa: str = "2xplat"  #: EPA parametrisation and defaults: 2xplat | yonosplat
    iterations: int | None = None  #: epa: 100; gaussians: 300
    lr: float | None = None  #: EPA learning rate (default per variant: 2xplat 1e-4, yonosplat 5e-3)
    loss: str | None = None  #: mse | mse+lpips | l1+ssim (default: epa per variant; gaussians l1+ssim)
    lpips_weight: float | None = None  #: weight of LPIPS in mse+lpips (0.05)
    size: int | None = 224  #: work at the paper's resize-and-centre-crop to size² (None: the stored images)
    frame: str = "context"  #: EPA parameter frame: the variant's normalisation of the context cameras, or world
    budget_s: float | None = None  #: gaussians: wall-clock limit in seconds (with the step limit)
    with_poses: bool = False  #: gaussians: optimise every camera jointly with the Gaussians
    pose_lr: float = 1e-3  #: gaussians + poses: Adam lr of the per-step camera twists (rad; extent units)
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    #: folder of keep masks, DIR/<image name>.png (:mod:`twoxplat.io.masks`): masked pixels count in no loss
    masks: str | None = None
    lpips_weights: Path | None = None
    vgg_weights: Path | None = None
    write_renders: bool = True
    precision: str = "auto"  #: the LPIPS network of mse+lpips: auto (bf16 on CUDA, fp32 on CPU) | fp32 | bf16
    backend: str = "auto"
    #: a model with lens distortion is undistorted (pycolmap) into OUTPUT_undistorted/ and used from there
    undistort: bool = True
    device: str = "auto"
    overwrite: bool = False
    seed: int = 0


# ------------------------------------------------------------------------------------------------- inputs
def context_views(gaussians: Gaussians, cameras: Cameras) -> list[str]:
    """The context (input) views recorded in the .ply metadata that are cameras of the model."""
    recorded = gaussians.metadata.get(CONTEXT_KEY) or []
    return [n for n in recorded if n in cameras.names]


def choose_targets(gaussians: Gaussians, cameras: Cameras, config: RefineConfig, poses: Path) -> list[str]:
    """Target names: ``config.targets`` (checked), else (epa) the non-context cameras, else (gaussians) all."""
    if config.targets:
        missing = [n for n in config.targets if n not in cameras.names]
        if missing:
            raise bad_input(poses, f"no camera named {missing[0]!r} in the model ({len(missing)} --targets not found)")
        return list(dict.fromkeys(config.targets))
    if config.mode == "gaussians":
        return list(cameras.names)
    context = set(context_views(gaussians, cameras))
    if not context:
        console.warn(f"the .ply records no context views ({CONTEXT_KEY!r}); aligning every camera of the model")
    targets = [n for n in cameras.names if n not in context]
    if not targets:
        raise UsageError("every camera of the model is a context view; name the views to align with --targets")
    return targets


def load_working_views(images: Path, cameras: Cameras, size: int | None, masks: str | Path | None = None
                       ) -> tuple[list[Tensor], Cameras, list[Tensor] | None]:
    """Images ``[3, H, W]`` in [0, 1] and the cameras at the working resolution (``size²`` crop or stored), and the
    keep masks ``[H, W]`` bool of ``masks`` on the same grids (None without a mask folder)."""
    if size:
        views = load_views(images, cameras, size)
        working = replace(cameras, K=views.K, width=torch.full((len(cameras),), size, dtype=torch.int64),
                          height=torch.full((len(cameras),), size, dtype=torch.int64))
        return list(views.images), working, None if masks is None else list(load_view_masks(masks, views))
    out = []
    for i, name in enumerate(cameras.names):
        pixels = load_image(images / name)
        expected = (int(cameras.height[i]), int(cameras.width[i]))
        if pixels.shape[:2] != expected:
            raise size_mismatch(images / name, (pixels.shape[1], pixels.shape[0]), (expected[1], expected[0]))
        out.append(torch.from_numpy(pixels).permute(2, 0, 1).contiguous())
    if masks is None:
        return out, cameras, None
    folder = check_folder(masks)
    return out, cameras, [torch.from_numpy(load_mask(folder, n, img.shape[1:])) for n, img in zip(cameras.names, out)]


def load_perceptual(loss: str, config: RefineConfig, device: torch.device):
    """LPIPS-VGG for ``mse+lpips`` or None; returns ``(model, loss actually used, reason)``."""
    if loss != "mse+lpips":
        return None, loss, None
    from twoxplat.metrics.lpips import load_lpips_vgg

    try:
        model = load_lpips_vgg(config.vgg_weights, config.lpips_weights, device)
    except MissingWeightsError as exc:
        console.warn(f"loss mse+lpips falls back to mse: {exc}")
        return None, "mse", str(exc)
    dtype = resolve_precision(config.precision, device)
    return (model if dtype is None else Autocast(model, device.type, dtype)), loss, None


class Autocast(torch.nn.Module):
    """``module`` run under autocast to ``dtype``, its result back in float32 (the losses stay float32)."""

    def __init__(self, module: torch.nn.Module, device_type: str, dtype: torch.dtype) -> None:
        super().__init__()
        self.module, self.device_type, self.dtype = module, device_type, dtype

    def forward(self, *args, **kwargs):
        with torch.autocast(self.device_type, dtype=self.dtype):
            return self.module(*args, **kwargs).float()


def _psnr(mse: float) -> float | None:
    return finite_or_none(-10.0 * math.log10(mse)) if mse > 0 else None


def _validate(config: RefineConfig) -> None:
    resolve_precision(config.precision, "cpu")  # only its check of the name; the device decides later
    if config.mode not in MODES:
        raise UsageError(f"--mode {config.mode!r}: expected one of {', '.join(MODES)}")
    if config.epa not in VARIANTS:
        raise UsageError(f"--epa {config.epa!r}: expected one of {', '.join(VARIANTS)}")
    if config.loss is not None and config.loss not in LOSSES:
        raise UsageError(f"--loss {config.loss!r}: expected one of {', '.join(LOSSES)}")
    if config.frame not in FRAMES:
        raise UsageError(f"--frame {config.frame!r}: expected one of {', '.join(FRAMES)}")
    if config.iterations is not None and config.iterations < 0:
        raise UsageError(f"--iters must be >= 0, got {config.iterations}")
    if config.size is not None and config.size < 16:
        raise UsageError(f"--size must be at least 16 (or 0 for the stored resolution), got {config.size}")


# ---------------------------------------------------------------------------------------------------- EPA
def run_epa(gaussians: Gaussians, cameras: Cameras, targets: list[str], images: Path, config: RefineConfig,
            device: torch.device) -> tuple[Cameras, list[Tensor], dict]:
    """Align ``targets``; returns all cameras (targets replaced), the final renders and the record."""
    target_cams = cameras.select_names(targets)
    gt, working, masks = load_working_views(images, target_cams, config.size, config.masks)
    epa = EPAConfig(variant=config.epa, iterations=100 if config.iterations is None else config.iterations,
                    lr=config.lr, loss=config.loss, lpips_weight=config.lpips_weight)
    requested = epa.resolved().loss
    perceptual, used_loss, lpips_reason = load_perceptual(requested, config, device)
    epa = replace(epa, loss=used_loss)
    norm, frame_views = None, []
    if config.frame == "context":
        frame_views = context_views(gaussians, cameras) or [n for n in cameras.names if n not in targets]
        if len(frame_views) < 2:
            frame_views = list(cameras.names)
            console.warn("fewer than 2 context cameras: the EPA frame is normalised by every camera of the model")
        norm = parameter_frame(config.epa, cameras.select_names(frame_views).c2w)
    g = gaussians.to(device, torch.float32)
    aligned, result = align_cameras(g, working, gt, epa, norm, perceptual, config.background, config.backend, masks)
    w2c = cameras.w2c.clone()
    for i, name in enumerate(targets):
        w2c[cameras.index(name)] = aligned.w2c[i]
    out = replace(cameras, w2c=w2c)

    with torch.no_grad():  # the losses before any step, per target
        before = render_gaussians(g, working, background=config.background, render_mode="RGB",
                                  backend=config.backend, device=device)["rgb"]
        _, mse0 = image_loss([b.permute(2, 0, 1) for b in before], [t.to(before) for t in gt], masks=masks)
        mse0 = mse0.tolist()
    rot, dist = pose_change(target_cams.w2c, aligned.w2c)
    extent = _extent(cameras)
    per_view = [
        {
            "name": name, "mse_before": mse0[i], "mse_after": float(result.per_target_mse[i]),
            "psnr_before": _psnr(mse0[i]), "psnr_after": _psnr(float(result.per_target_mse[i])),
            "rotation_change_deg": float(rot[i]), "center_change": float(dist[i]),
            "center_change_rel": float(dist[i]) / extent,
        }
        for i, name in enumerate(targets)
    ]
    record = {
        "epa": {
            **epa.record(), "loss_requested": requested,
            "lpips_unavailable": lpips_reason,
            "frame": "world" if norm is None else (
                "2xplat: average context camera, translations / max |component| over the context cameras"
                if config.epa == "2xplat" else "yonosplat: first context camera, translations / max pairwise "
                "distance of the context centres"),
            "frame_views": frame_views,
            "view_dependent_opacity": "re-evaluated from the camera centre at every step"
            if gaussians.opacity_sh is not None else "static opacity (the .ply has no opacity_sh)",
        },
        "loss_curve": result.losses, "seconds": result.seconds, "per_view": per_view,
        "extent": extent, "extent_definition": "largest distance between two camera centres of the model",
    }
    return out, result.renders, record


def _extent(cameras: Cameras) -> float:
    c = camera_centers(cameras.w2c)
    return max(float(torch.cdist(c, c).max()), 1e-12)


# ----------------------------------------------------------------------------------------- post-optimisation
def run_gaussians(gaussians: Gaussians, cameras: Cameras, views: list[str], images: Path, config: RefineConfig,
                  device: torch.device) -> tuple[Gaussians, Cameras, list[Tensor], dict]:
    """Post-optimise on ``views``; returns the Gaussians, all cameras, final renders and the record."""
    cams = cameras.select_names(views)
    gt, working, masks = load_working_views(images, cams, config.size, config.masks)
    post = replace(
        POST_OPTIMIZATION, iterations=POST_OPTIMIZATION.iterations if config.iterations is None else config.iterations,
        budget_s=config.budget_s, loss=config.loss or POST_OPTIMIZATION.loss,
        lpips_weight=POST_OPTIMIZATION.lpips_weight if config.lpips_weight is None else config.lpips_weight,
        with_poses=config.with_poses, pose_lr=config.pose_lr, background=tuple(config.background),
        backend=config.backend, device=str(device),
    )
    perceptual, used_loss, lpips_reason = load_perceptual(post.loss, config, device)
    requested = post.loss
    post = replace(post, loss=used_loss)
    generator = torch.Generator().manual_seed(config.seed)
    refined, new_working, stats = optimize_gaussians(gaussians, gt, working, post, generator, perceptual, masks=masks)
    refined = refined.to(device, torch.float32)
    w2c = cameras.w2c.clone()
    for i, name in enumerate(views):
        w2c[cameras.index(name)] = new_working.w2c[i]
    all_cams = replace(cameras, w2c=w2c)
    with torch.no_grad():
        renders = render_gaussians(refined, new_working, background=config.background, render_mode="RGB",
                                   backend=config.backend, device=device)["rgb"]
        renders = [r.permute(2, 0, 1) for r in renders]
        _, mse = image_loss(renders, [t.to(r) for t, r in zip(gt, renders)], masks=masks)
    rot, dist = pose_change(cams.w2c, new_working.w2c.double())
    record = {
        "post_optimisation": {
            **asdict(post), "loss_requested": requested, "lpips_unavailable": lpips_reason,
            "optimised": ["means", "quats", "log_scales", "sh",
                          "opacity_sh" if gaussians.opacity_sh is not None else "opacity_logits"]
                         + (["poses (all views)"] if config.with_poses else []),
            "intrinsics": "fixed", "schedule": "one view per step, seeded random passes; Adam",
            "lr_means_definition": "lr_means x 1.1 x largest distance of a camera centre from their mean (3DGS)",
            "ssim": "7x7 box window (training loss)",
        },
        "iterations": stats["steps_done"], "seconds": stats["seconds"], "loss_curve": stats["loss_curve"],
        "per_view": [
            {"name": n, "mse_after": float(mse[i]), "psnr_after": _psnr(float(mse[i])),
             "rotation_change_deg": float(rot[i]), "center_change": float(dist[i])}
            for i, n in enumerate(views)
        ],
    }
    return refined, all_cams, renders, record


# --------------------------------------------------------------------------------------------------- main
def main(ply: Path, poses: Path, images: Path, output: Path, config: RefineConfig | None = None) -> dict[str, Any]:
    """Refine ``ply`` against ``images`` seen by the COLMAP model ``poses``; write the workspace ``output``.

    A model with lens distortion is undistorted first (:func:`twoxplat.io.undistort.pinhole_inputs`); the written
    model is then the undistorted one. Returns the summary (also stored under ``"refine"`` in
    ``output/2xplat.json``). Raises UsageError,
    BadInputError or OutputExistsError before any work; nothing is written on an error.
    """
    config = config or RefineConfig()
    _validate(config)
    ply, poses, images, output = Path(ply), Path(poses), Path(images), Path(output)
    gaussians = read_ply(ply)
    poses, images, masks, undistorted = pinhole_inputs(poses, images, output, config.undistort, config.overwrite,
                                                       config.masks)
    given_masks, config = config.masks, replace(config, masks=masks)  # the undistorted ones with such a model
    model = read_model(poses)
    cameras = model.cameras
    targets = choose_targets(gaussians, cameras, config, poses)
    ours = owned_renders(targets)  # the renders it writes are named after the targets
    check_writable(output, config.overwrite, is_dir=True, inputs=[ply, find_model_dir(poses), images], owned=ours,
                   by=REFINED)
    device = resolve_device(config.device)
    pick_backend(config.backend, device)
    torch.manual_seed(config.seed)
    with console.stage(f"refine ({config.mode})") as timing:
        if config.mode == "epa":
            out_cams, renders, record = run_epa(gaussians, cameras, targets, images, config, device)
            refined = None
        else:
            refined, out_cams, renders, record = run_gaussians(gaussians, cameras, targets, images, config, device)
    summary = {
        "mode": config.mode, "input": str(ply), "poses": str(poses), "images": str(images), "output": str(output),
        "targets": targets, "size": config.size or "stored", "seed": config.seed,
        "masks": None if given_masks is None else str(given_masks),
        "background": list(config.background), "versions": {"twoxplat": __version__, "torch": torch.__version__},
        **record, "total_seconds": timing["seconds"], "undistorted": None if undistorted is None else str(undistorted),
    }
    with atomic_path(output, overwrite=config.overwrite, is_dir=True, owned=ours, by=REFINED) as tmp:
        write_model(out_cams, tmp / MODEL, points=model.points, colors=model.colors)
        if refined is not None:
            refined = replace(refined, metadata={**gaussians.metadata, "refine": {
                "mode": "gaussians", "iterations": record["iterations"], "with_poses": config.with_poses,
                "seed": config.seed, "masks": summary["masks"]}})
            write_ply(tmp / "scene.ply", refined)
        if config.write_renders:
            for name, img in zip(targets, renders):
                write_image(tmp / "renders" / output_name(name), img.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
        (tmp / SIDECAR).write_text(json.dumps({"refine": summary}, indent=2, allow_nan=False, default=str) + "\n")
    psnr = [r.get("psnr_after") for r in record["per_view"]]
    shown = [p for p in psnr if p is not None]
    console.log(f"refine ({config.mode}): {len(targets)} view(s)"
                + (f", mean PSNR {sum(shown) / len(shown):.2f} dB" if shown else "") + f" -> {output}")
    return summary
