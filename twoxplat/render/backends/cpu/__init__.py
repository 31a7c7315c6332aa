"""CPU backend: numba projection, binning and exact alpha compositing, each with its backward pass.

Design (REFERENCE.md §8.2, "B2/C"): one stable depth sort per view (a radix sort, :mod:`.sort`; Gaussians are
relabelled by depth rank and packed into one cache-line record each, :mod:`.pack`), a counting sort into 16×16 tiles
(:mod:`.bins`; every tile list stays front to back), then per tile a Gaussian-outer loop over the 4×4-pixel blocks
of its footprint box ∩ tile with per-pixel state in tile-local buffers (:mod:`.forward`, :mod:`.backward`); each
block is processed as 16 vectorised lanes (:mod:`.lanes`), and blocks whose pixels are all done are skipped. Tiles
are split into one contiguous band per thread slot, and the backward pass accumulates per-Gaussian gradients into
per-slot buffers that are summed at the end: no atomics, deterministic for a fixed thread count. Memory is
O(Gaussians + intersections + pixels); nothing is stored per (pixel, Gaussian) pair.

:func:`project_gaussians_cpu` (:mod:`.project`) is the numba twin of
:func:`twoxplat.render.projection.project_gaussians` (same maths, hand-written backward to means, quats, scales,
viewmats and Ks) and :func:`sh_colors_cpu` (:mod:`.sh`) that of :func:`twoxplat.render.projection.sh_colors`;
:func:`rasterize_to_pixels` composites projected Gaussians with gradients to ``means2d``, ``conics``, ``opacities``,
``features`` and ``backgrounds``. All three are ``torch.autograd.Function``s over numpy views (:mod:`.autograd`).
numba itself is set up in :mod:`.jit`. :data:`BACKEND` is this package's
:class:`~twoxplat.render.backends.base.Backend`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from twoxplat.render.backends.cpu.autograd import project_gaussians_cpu, rasterize_to_pixels, sh_colors_cpu


class CpuBackend:
    """:class:`~twoxplat.render.backends.base.Backend` on CPU tensors, float32 or float64 (projection and SH in
    float64 inside, compositing in float32)."""

    sh_colors = staticmethod(sh_colors_cpu)
    rasterize = staticmethod(rasterize_to_pixels)

    def unavailable(self, device: torch.device, warn_on_failure: bool) -> str | None:
        return None

    def project(
        self, means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor, Ks: Tensor,
        width: int, height: int, near_plane: float, far_plane: float, eps2d: float, radius_clip: float,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        proj = project_gaussians_cpu(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, eps2d,
                                     opacities, radius_clip)
        return proj.means2d, proj.conics, proj.depths, proj.radii


BACKEND = CpuBackend()

__all__ = ["BACKEND", "CpuBackend", "project_gaussians_cpu", "rasterize_to_pixels", "sh_colors_cpu"]
