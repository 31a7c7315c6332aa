"""Differentiable Gaussian rasterisation with a gsplat-compatible functional API.

:func:`rasterization` follows gsplat 1.5 ``rasterization(..., packed=False, rasterize_mode="classic")``: it checks
the inputs, picks a backend by name (:func:`pick_backend`, from :mod:`twoxplat.render.backends`) and runs its
projection, SH colours and compositing (the :class:`~twoxplat.render.backends.base.Backend` interface).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from twoxplat.errors import NotAvailableError, UsageError
from twoxplat.render.backends import AUTO_ORDER, REGISTRY, get_backend
from twoxplat.render.backends.base import Backend

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
BACKENDS = ("auto", *REGISTRY)


def _features(
    colors: Tensor, means: Tensor, viewmats: Tensor, sh_degree: int | None, C: int, N: int, backend: Backend
) -> Tensor:
    """Per-view features ``[C, N, D]`` from ``colors`` (see :func:`rasterization`)."""
    if sh_degree is not None:
        if colors.ndim != 3 or colors.shape[0] != N or colors.shape[-1] != 3:
            raise ValueError(f"with sh_degree, colors must be [N, K, 3], got {tuple(colors.shape)}")
        return backend.sh_colors(colors, means, viewmats, sh_degree)
    if colors.ndim == 2 and colors.shape[0] == N:
        return colors[None].expand(C, N, colors.shape[-1])
    if colors.ndim == 3 and colors.shape[:2] == (C, N):
        return colors
    raise ValueError(f"colors must be [N, D] or [C, N, D] without sh_degree, got {tuple(colors.shape)}")


def pick_backend(backend: str, device: torch.device) -> str:
    """The name of the rasteriser that renders tensors on ``device``: ``auto`` takes the first of
    :data:`~twoxplat.render.backends.AUTO_ORDER` that can (gsplat on CUDA when it works, else the CPU one; a
    failing gsplat warns); an explicit backend that cannot run raises :class:`~twoxplat.errors.NotAvailableError`
    (exit 7) with the reason, never falling back silently. An unknown name is a :class:`~twoxplat.errors.UsageError`."""
    if backend not in BACKENDS:
        raise UsageError(f"--backend {backend}: expected one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return next(name for name in AUTO_ORDER if get_backend(name).unavailable(device, True) is None)
    reason = get_backend(backend).unavailable(device, False)
    if reason is not None:
        raise NotAvailableError(f"--backend {backend} cannot run: {reason} (use --backend auto or cpu)")
    return backend


def rasterization(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor, viewmats: Tensor, Ks: Tensor,
    width: int, height: int, near_plane: float = 0.01, far_plane: float = 1e10, radius_clip: float = 0.0,
    eps2d: float = 0.3, sh_degree: int | None = None, backgrounds: Tensor | None = None, render_mode: str = "RGB",
    backend: str = "auto",
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Render ``N`` 3D Gaussians into ``C`` pinhole views (gsplat 1.5 "classic" semantics).

    Args:
        means: ``[N, 3]`` world centres. quats: ``[N, 4]`` wxyz, not necessarily unit.
        scales: ``[N, 3]`` activated (exp'd) standard deviations.
        opacities: ``[N]`` or per-view ``[C, N]`` activated opacities.
        colors: with ``sh_degree``: ``[N, K, 3]`` SH coefficients (coefficient-major, RGB last, K ≥ (d+1)²),
            evaluated at ``normalize(μ − camera centre)`` as ``max(Σ + 0.5, 0)``; otherwise ``[N, D]`` or
            ``[C, N, D]`` post-activation features.
        viewmats: ``[C, 4, 4]`` world-to-camera, OpenCV axes. Ks: ``[C, 3, 3]`` intrinsics in pixels.
        width, height: image size in pixels; pixel centres at ``(x + 0.5, y + 0.5)``.
        near_plane, far_plane: Gaussians with camera z outside ``(near, far)`` are culled.
        radius_clip: cull Gaussians whose radii are both ≤ this (pixels).
        eps2d: low-pass dilation added to the 2D covariance diagonal.
        backgrounds: ``[C, D]`` colour behind the Gaussians (depth channels get 0), or None (black).
        render_mode: "RGB", "D" (Σ wᵢ zᵢ, camera z), "ED" (D / alpha), "RGB+D", "RGB+ED" (depth last).
        backend: "auto" (gsplat for CUDA tensors when it works, else CPU) or a name of
            :data:`~twoxplat.render.backends.REGISTRY`: "cpu", "gsplat", "reference".
    Returns:
        ``render_colors [C, H, W, D']``, ``render_alphas [C, H, W, 1]`` and ``meta`` with ``means2d [C,N,2]``,
        ``radii [C,N,2]`` int32, ``depths [C,N]``, ``conics [C,N,3]``, ``opacities [C,N]``, ``width``,
        ``height`` and ``backend`` (the name that rendered).
        Differentiable w.r.t. means, quats, scales, opacities, colors, backgrounds, viewmats and Ks.
    """
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    N = means.shape[0]
    C = viewmats.shape[0]
    if Ks.shape != (C, 3, 3) or viewmats.shape != (C, 4, 4):
        raise ValueError(f"viewmats must be [C, 4, 4] and Ks [C, 3, 3], got {tuple(viewmats.shape)}, {tuple(Ks.shape)}")
    if opacities.shape not in ((N,), (C, N)):
        raise ValueError(f"opacities must be [N] or [C, N], got {tuple(opacities.shape)}")
    width, height = int(width), int(height)
    name = pick_backend(backend, means.device)
    impl = get_backend(name)
    opac = opacities.expand(C, N)
    means2d, conics, depths, radii = impl.project(means, quats, scales, opac, viewmats, Ks, width, height,
                                                  near_plane, far_plane, eps2d, radius_clip)

    feats = None
    if render_mode in ("RGB", "RGB+D", "RGB+ED"):
        feats = _features(colors, means, viewmats, sh_degree, C, N, impl)
    n_color = 0 if feats is None else feats.shape[-1]
    bg = None
    if backgrounds is not None and n_color > 0:
        if backgrounds.shape != (C, n_color):
            raise ValueError(f"backgrounds must be [C, {n_color}], got {tuple(backgrounds.shape)}")
        bg = backgrounds
    if render_mode != "RGB":
        z = depths[..., None].to(means.dtype)
        feats = z if feats is None else torch.cat([feats, z], dim=-1)
        if bg is not None:
            bg = torch.cat([bg, bg.new_zeros(C, 1)], dim=-1)

    render, alphas = impl.rasterize(means2d, conics, opac, feats, radii, depths, width, height, bg,
                                    render_mode in ("ED", "RGB+ED"))
    meta = {
        "means2d": means2d, "radii": radii, "depths": depths, "conics": conics, "opacities": opac,
        "width": width, "height": height, "backend": name,
    }
    return render, alphas, meta
