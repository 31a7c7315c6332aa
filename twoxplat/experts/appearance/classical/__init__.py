"""The classical appearance expert: no learned weights, posed images in, Gaussians out.

1. Plane-sweep MVS (:mod:`.mvs`) over the context views at ``mvs_scale`` × the working resolution: a depth map
   per view with confidence and cross-view consistency filtering; holes are filled by push-pull interpolation.
2. Pixel-aligned Gaussians (:mod:`.init`): confident pixels first, then filled (textured) pixels where nothing
   covers them, then every pixel still uncovered on a far shell beyond all cameras (:func:`shell_depths`), which
   stands for the background: left empty, the optimisation grows dark blobs near the cameras to paint it, and those
   blobs sit in front of novel views (lego on a dark table, ``benchmarks/scenes.py``: 17.5 -> 21.9 dB held out).
3. Unless disabled, a short photometric optimisation (:func:`twoxplat.experts.refinement.optimize.optimize_gaussians`,
   settings :data:`twoxplat.experts.refinement.optimize.CLASSICAL`) against the context images at the working
   resolution (the first half at half of it), antialiased, with 3DGS densification in its first 40 % and removal of
   Gaussians that a context view sees nearer than its MVS near plane: a fixed schedule of
   :data:`twoxplat.experts.refinement.optimize.CLASSICAL_STEPS` steps, optionally capped by a wall-clock budget.

With masks (``splat --masks``), masked pixels place no Gaussian (neither matched nor filled nor on the shell) and
weigh nothing in the optimisation.

Everything runs in the world frame of the input cameras, so the Gaussians need no transform on export.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from twoxplat.cameras import Cameras, camera_centers, scale_intrinsics
from twoxplat.experts.appearance.classical.init import gaussians_from_depths
from twoxplat.experts.appearance.classical.mvs import MVSConfig, fill_depth, plane_sweep_mvs, textured, to_gray
from twoxplat.gaussians import Gaussians
from twoxplat.io.masks import kept
from twoxplat.experts.refinement.optimize import CLASSICAL, OptimizeConfig, optimize_gaussians


#: Pixel spacing of the far shell's Gaussians (:func:`shell_depths`), which are this much wider.
SHELL_STRIDE = 2
#: How far (max over RGB, in [0, 1]) a pixel's colour must be from the render background to need a shell Gaussian.
BACKGROUND_TOLERANCE = 0.02


@dataclass
class ClassicalConfig:
    mvs_scale: float = 0.5  #: MVS (and Gaussian-grid) resolution relative to the working images
    fill_holes: bool = True  #: give unmatched textured pixels a Gaussian at a push-pull interpolated depth
    far_shell: bool = True  #: give the remaining uncovered pixels a Gaussian beyond every camera (:func:`shell_depths`)
    footprint_scale: float = 0.8  #: Gaussian std in pixel footprints of the MVS grid
    opacity: float = 0.8  #: initial opacity
    #: relative depth within which a pixel counts as covered by an earlier view's Gaussian; 0.05 -> 0.1 halves the
    #: start on many overlapping views (fox-ends 313k -> 175k) and makes room for densification: fox-ends 24.5 ->
    #: 26.3 dB in 60 s, fern 26.38 -> 26.24 dB in 127 s instead of 155 s, lego 29.0 dB either way
    dedup_tol: float = 0.1
    optimise: bool = True  #: run the photometric optimisation after the initialisation
    mvs: MVSConfig = field(default_factory=MVSConfig)
    optimizer: OptimizeConfig = CLASSICAL


def contribution_order(cameras: Cameras) -> list[int]:
    """Views ordered centre-out: the camera nearest the mean centre first, so that shared surface is taken
    from central views (which see it least obliquely on average)."""
    centers = camera_centers(cameras.w2c)
    return torch.argsort((centers - centers.mean(0)).norm(dim=-1), stable=True).tolist()


def shell_depths(cameras: Cameras, far: Tensor) -> Tensor:
    """Per view ``[V]``, a depth at which its uncovered (unmatched, textureless) pixels stand for the far background:
    beyond its MVS far bound ``far`` ``[V]`` and twice as far as its farthest fellow camera, so that no background
    Gaussian ends up in front of another camera (in a 360° capture one view's background lies past the cameras
    on the other side)."""
    centers = camera_centers(cameras.w2c.double())
    return torch.maximum(far.double(), 2 * torch.cdist(centers, centers).amax(-1)).to(far.dtype)


def classical_gaussians(
    images: Tensor,
    cameras: Cameras,
    points: Tensor | None = None,
    config: ClassicalConfig | None = None,
    generator: torch.Generator | None = None,
    masks: Tensor | None = None,
) -> tuple[Gaussians, dict]:
    """Gaussians for the context views ``images`` ``[V, 3, H, W]`` in ``[0, 1]`` seen by ``cameras`` (K at H × W);
    ``masks`` ``[V, H, W]`` bool (optional, True = kept): no Gaussian starts from a masked pixel, and masked pixels
    weigh nothing in the optimisation.

    ``points`` ``[P, 3]`` (optional sparse world points) bound the MVS depth range. Returns the Gaussians (SH degree
    0, the cameras' world frame) and stats: ``mvs_seconds``, ``init_seconds``, ``optimise`` (see
    :func:`~twoxplat.experts.refinement.optimize.optimize_gaussians`, without the loss curve), ``matched_fraction``, ``initial_gaussians``.
    """
    config = config or ClassicalConfig()
    H, W = images.shape[-2:]
    start = time.perf_counter()
    if config.mvs_scale != 1.0:
        small = F.interpolate(images.float(), scale_factor=config.mvs_scale, mode="area")
    else:
        small = images.float()
    h, w = small.shape[-2:]
    K_small = scale_intrinsics(cameras.K, w / W, h / H)
    depth_maps = plane_sweep_mvs(small, cameras.w2c, K_small, config.mvs, points)
    mvs_seconds = time.perf_counter() - start
    # The mask on the MVS grid, pooled as the images were: a masked pixel keeps no depth and gets no guess.
    keep = (torch.ones_like(depth_maps.mask) if masks is None
            else kept(F.interpolate(masks[:, None].float(), size=(h, w), mode="area")[:, 0]))
    depth_maps.mask &= keep

    start = time.perf_counter()
    fills = []
    if config.fill_holes:
        # Textureless pixels (sky, backdrop) get no interpolated guess: a wrong finite depth there would occlude
        # other views.
        interpolated = torch.stack([fill_depth(depth_maps.depth[v], depth_maps.mask[v]) for v in range(len(cameras))])
        fills.append((interpolated, textured(to_gray(small), config.mvs.min_texture) & keep, 1.0))
    if config.far_shell:
        # The background is smooth (or it would have matched): every SHELL_STRIDE-th pixel with a wider footprint
        # covers it, and pixels that already show the render background need nothing (lego's white backdrop).
        shell = shell_depths(cameras, depth_maps.depth_range[:, 1]).to(depth_maps.depth)
        grid = torch.zeros_like(depth_maps.mask)
        grid[:, ::SHELL_STRIDE, ::SHELL_STRIDE] = True
        background = torch.tensor(config.optimizer.background, dtype=small.dtype)[None, :, None, None]
        visible = ((small - background).abs().amax(1) > BACKGROUND_TOLERANCE) & keep
        fills.append((shell[:, None, None].expand_as(depth_maps.depth), grid & visible, float(SHELL_STRIDE)))
    gaussians = gaussians_from_depths(
        small, cameras.w2c.float(), K_small.float(), depth_maps.depth, depth_maps.mask,
        order=contribution_order(cameras), fills=fills,
        footprint_scale=config.footprint_scale, opacity=config.opacity, dedup_tol=config.dedup_tol,
    )
    stats = {
        "mvs_seconds": mvs_seconds, "init_seconds": time.perf_counter() - start,
        "mvs_resolution": [int(w), int(h)], "matched_fraction": float(depth_maps.mask.float().mean()),
        "initial_gaussians": len(gaussians),
    }
    if config.optimise:
        gaussians, _, stats["optimise"] = optimize_gaussians(
            gaussians, list(images), cameras, config.optimizer, generator, near=depth_maps.depth_range[:, 0],
            masks=None if masks is None else list(masks))
        del stats["optimise"]["loss_curve"]
    return gaussians, stats
