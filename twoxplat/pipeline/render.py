"""Render stage: a Gaussian .ply seen from every camera of a COLMAP model -> PNG (+ depth EXR, alpha PNG)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from twoxplat import console
from twoxplat.errors import UsageError, bad_input
from twoxplat.io.atomic import atomic_path, check_writable
from twoxplat.io.layout import RENDERS, output_name
from twoxplat.io.colmap import find_model_dir, read_cameras, read_poses
from twoxplat.io.images import write_image
from twoxplat.io.undistort import pinhole_inputs
from twoxplat.io.ply import read_ply
from twoxplat.render import RASTERIZE_MODES, pick_backend
from twoxplat.render.scene import fitted_mode, render_gaussians
from twoxplat.runtime import resolve_device


@dataclass
class RenderConfig:
    names: list[str] | None = None  #: subset of image names (default: every camera)
    depth: bool = False  #: also write expected camera-z depth as EXR in depth/
    alpha: bool = False  #: also write the alpha mask as PNG in alpha/
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    backend: str = "auto"  #: auto | cpu | gsplat
    resolution: int | None = None  #: long side of the written images in pixels (aspect kept); None: the model's size
    downscale: float | None = None  #: each side divided by this (> 0; 2: half size), instead of ``resolution``
    rasterize_mode: str = "auto"  #: auto (as the .ply was fitted, classic if it does not say) | classic | antialiased
    #: a model with lens distortion: render its undistorted cameras (model written to OUTPUT_undistorted/sparse/0)
    undistort: bool = True
    device: str = "auto"
    overwrite: bool = False


def check_scale(resolution: int | None, downscale: float | None, upscale: bool = True) -> None:
    """``--resolution`` (16..16384 px) or ``--downscale`` (> 0; >= 1 unless ``upscale``), not both: else a
    :class:`UsageError` (exit 2)."""
    if resolution is not None and downscale is not None:
        raise UsageError("--resolution and --downscale set the same size: give one of them")
    if resolution is not None and not 16 <= resolution <= 16384:
        raise UsageError(f"--resolution {resolution}: expected 16..16384 pixels (the long side)")
    if downscale is not None and not (math.isfinite(downscale) and (downscale > 0 if upscale else downscale >= 1)):
        raise UsageError(f"--downscale {downscale:g}: expected a factor " + ("> 0" if upscale else ">= 1 (eval never "
                         "upsamples)"))


def main(ply: Path, poses: Path, output: Path, config: RenderConfig | None = None) -> dict:
    """Render ``ply`` at the cameras of the COLMAP model ``poses`` into the folder ``output``.

    The images have the cameras' stored size, or the size that ``resolution`` / ``downscale`` give
    (:meth:`~twoxplat.cameras.Cameras.scaled`: intrinsics scaled with the pixel grid). Returns a summary dict
    (``images``, ``gaussians``, ``seconds``, ``output``, ``sizes`` [[width, height], ...] written, ``undistorted``:
    where the undistorted cameras of a model with lens distortion were written, else None). An existing
    ``output`` is replaced (with ``overwrite``) only when it holds nothing but files 2xplat wrote there (its
    manifest).
    """
    config = config or RenderConfig()
    check_scale(config.resolution, config.downscale)
    if not Path(ply).is_file():  # the inputs first, in the order a user fixes them: then the output
        raise bad_input(ply, "PLY file not found")
    # Only the manifest says which files are ours: renders are named like the photos (a.jpg -> a.png), so a folder
    # of PNG photos would otherwise look like old renders.
    # the model folder itself, not the workspace it may be given as (WS/renders beside WS/sparse/0 is fine)
    output = check_writable(output, config.overwrite, is_dir=True, inputs=[ply, find_model_dir(poses)], by=RENDERS)
    if config.names:  # checked on the model as given, before an undistorted copy is written
        registered = read_poses(poses)
        missing = [n for n in config.names if n not in registered]
        if missing:
            raise bad_input(poses, f"no camera named {missing[0]!r} in the model ({len(missing)} names not found)")
    device = resolve_device(config.device)
    pick_backend(config.backend, device)  # an explicit backend that cannot run fails before any work
    poses, _, _, undistorted = pinhole_inputs(poses, None, output, config.undistort, config.overwrite)
    cameras = read_cameras(poses)
    if config.names:
        cameras = cameras.select_names(config.names)
    cameras = cameras.scaled(config.resolution, config.downscale)
    if int(torch.maximum(cameras.width, cameras.height).max()) > 16384:
        raise UsageError(f"--downscale {config.downscale:g}: the images would be "
                         f"{int(cameras.width.max())}x{int(cameras.height.max())} px, more than 16384 a side")
    gaussians = read_ply(ply)
    mode = config.rasterize_mode
    if mode not in ("auto", *RASTERIZE_MODES):
        raise UsageError(f"--rasterize-mode {mode}: expected auto, {', '.join(RASTERIZE_MODES)}")
    try:
        mode = fitted_mode(gaussians) if mode == "auto" else mode
    except ValueError as exc:
        raise bad_input(ply, str(exc)) from None
    gaussians = gaussians.to(device, torch.float32)
    with console.stage("render") as timing, atomic_path(output, overwrite=config.overwrite, is_dir=True,
                                                        by=RENDERS) as tmp:
        for i in console.track(range(len(cameras)), "render", total=len(cameras), unit="views"):
            view = cameras.select([i])
            out = render_gaussians(
                gaussians, view, background=config.background,
                render_mode="RGB+ED" if config.depth else "RGB", backend=config.backend, device=device,
                rasterize_mode=mode,
            )
            name = view.names[0]
            write_image(tmp / output_name(name), out["rgb"][0].clamp(0, 1).cpu().numpy())
            if config.depth:
                write_image(tmp / "depth" / output_name(name, ".exr"), out["depth"][0].cpu().numpy().astype(np.float32))
            if config.alpha:
                write_image(tmp / "alpha" / output_name(name), out["alpha"][0].clamp(0, 1).cpu().numpy())
    views = f"{len(cameras)} view{'s' if len(cameras) != 1 else ''}"
    console.log(f"rendered {views} of {len(gaussians)} Gaussians into {output}")
    sizes = sorted({(int(w), int(h)) for w, h in zip(cameras.width, cameras.height)})
    return {"output": str(output), "images": len(cameras), "gaussians": len(gaussians), "seconds": timing["seconds"],
            "sizes": [list(s) for s in sizes], "rasterize_mode": mode,
            "undistorted": None if undistorted is None else str(undistorted)}
