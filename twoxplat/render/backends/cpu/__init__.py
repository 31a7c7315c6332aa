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
numba itself is set up in :mod:`.jit`.
"""

from __future__ import annotations

from twoxplat.render.backends.cpu.autograd import project_gaussians_cpu, rasterize_to_pixels, sh_colors_cpu

__all__ = ["project_gaussians_cpu", "rasterize_to_pixels", "sh_colors_cpu"]
