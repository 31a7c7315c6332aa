"""The classical appearance expert's adapter: MVS Gaussians plus optimisation (:mod:`.`), for the ``splat``
stage, at a working size whose long side is ``--resolution`` (default :data:`DEFAULT_RESOLUTION`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from twoxplat import console
from twoxplat.cameras import Cameras
from twoxplat.errors import UsageError
from twoxplat.experts.appearance import classical
from twoxplat.experts.base import AppearanceResult, check_gaussian_count
from twoxplat.experts.refinement.optimize import CLASSICAL
from twoxplat.io.masks import load_view_masks
from twoxplat.io.preprocess import load_views, working_size
from twoxplat.runtime import resolve_device


#: Default ``--resolution``: the cap on the long side of the working images, which are the stored images when
#: smaller (never upsampled), so that the fit is scored at the size ``render`` writes. On 2 cores fern (17 views at
#: 504x378) takes about 135 s at this size and reaches 26.2 dB held-out PSNR there (22.7 dB when fitted at 256 px).
DEFAULT_RESOLUTION = 512
#: The smallest side of the MVS grid (``--mvs-scale`` × the working size) that the expert can match on.
MIN_MVS_PX = 4


def check_mvs_grid(height: int, width: int, mvs_scale: float) -> None:
    """The MVS grid (``mvs_scale`` × the working size, floored) must hold :data:`MIN_MVS_PX` pixels a side."""
    h, w = math.floor(height * mvs_scale), math.floor(width * mvs_scale)
    if min(h, w) < MIN_MVS_PX:
        raise UsageError(f"--mvs-scale {mvs_scale:g} of {width}x{height} px working images gives a {w}x{h} px MVS "
                         f"grid; it needs at least {MIN_MVS_PX} px a side (raise --mvs-scale or --resolution)")


@dataclass(frozen=True)
class ClassicalOptions:
    """What the classical expert reads of the ``splat`` options; the stage fills each field from its option of the
    same name (:class:`twoxplat.pipeline.splat.SplatConfig`, where each is documented)."""

    optimise: bool = True
    iterations: int | None = None  #: None: the fixed schedule, CLASSICAL.iterations
    budget_s: float | None = None
    mvs_scale: float = 0.5
    prune_opacity: float = 0.005
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rasterize_mode: str = "antialiased"
    max_gaussians: int = 5_000_000
    masks: str | None = None  #: folder of keep masks (:mod:`twoxplat.io.masks`), resized with the working images
    seed: int = 0
    device: str = "auto"


def run(images: Path, cams: Cameras, points, config: ClassicalOptions, checkpoint: str | None, resolution: int
        ) -> AppearanceResult:
    """Classical Gaussians of the context views ``cams`` (world frame) from images whose long side is
    ``resolution`` (never upsampled), the pixels outside ``config.masks`` ignored; ``points`` ``[P, 3]`` bound the MVS
    depth range (``checkpoint``: unused)."""
    start = time.perf_counter()
    h, w = working_size(int(cams.height.max()), int(cams.width.max()), resolution)
    check_mvs_grid(h, w, config.mvs_scale)
    views = load_views(images, cams, (h, w), square_crop=False)
    masks = None if config.masks is None else load_view_masks(config.masks, views)
    h, w = views.images.shape[-2:]
    work = Cameras(cams.names, cams.w2c, views.K, torch.full((len(cams),), w), torch.full((len(cams),), h))
    timings = {"load": time.perf_counter() - start}
    console.log(f"{len(cams)} context views at {w}x{h} px (classical expert)")
    steps = CLASSICAL.iterations if config.iterations is None else config.iterations
    expert_config = classical.ClassicalConfig(
        mvs_scale=config.mvs_scale, optimise=config.optimise and steps > 0,
        optimizer=replace(
            CLASSICAL, budget_s=config.budget_s, iterations=steps, prune_opacity=config.prune_opacity,
            background=tuple(config.background), rasterize_mode=config.rasterize_mode,
            device=str(resolve_device(config.device)),
        ),
    )
    pts = torch.from_numpy(points) if points is not None and len(points) else None
    generator = torch.Generator().manual_seed(config.seed)
    gaussians, stats = classical.classical_gaussians(views.images, work, pts, expert_config, generator, masks=masks)
    timings.update({"mvs": stats["mvs_seconds"], "init": stats["init_seconds"]})
    if "optimise" in stats:
        timings["optimise"] = stats["optimise"]["seconds"]
    stats["resolution"] = [int(w), int(h)]
    stats["rasterize_mode"] = config.rasterize_mode
    check_gaussian_count(len(gaussians), config.max_gaussians, "the classical expert produced")
    return AppearanceResult(gaussians, stats, timings)
