"""Differentiable Gaussian rasterisation with a gsplat-compatible functional API.

:func:`rasterization` follows gsplat 1.5 ``rasterization(..., packed=False)`` with ``rasterize_mode`` "classic" or
"antialiased" (Mip-Splatting's 2D filter: the opacity scaled by the ratio of the covariance determinants before and
after the ``eps2d`` dilation, so a Gaussian covers the same area at every resolution): it checks the inputs, picks a backend by name (:func:`pick_backend`, from :mod:`twoxplat.render.backends`) and runs its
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
RASTERIZE_MODES = ("classic", "antialiased")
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


def antialiasing_compensation(conics: Tensor, eps2d: float, visible: Tensor | None = None) -> Tensor:
    """gsplat's ``antialiased`` opacity factor ``sqrt(det Σ / det(Σ + eps2d·I))`` ``[C, N]`` from the dilated inverse
    covariances ``conics`` ``[C, N, 3]`` (upper triangle a, b, c); 0 where a Gaussian is culled: ``visible``
    ``[C, N]`` False (radii 0: its conic may be anything) or a conic that is not positive definite."""
    if visible is not None:  # culled rows get a harmless conic, so no NaN reaches the backward pass
        conics = torch.where(visible[..., None], conics, conics.new_tensor([1.0, 0.0, 1.0]))
    a, b, c = conics.unbind(-1)
    det_conic = a * c - b * b  # = 1 / det(Σ + eps2d·I)
    culled = ~(det_conic > 0) if visible is None else ~visible | ~(det_conic > 0)
    inv = 1 / torch.where(culled, torch.ones_like(det_conic), det_conic)
    det_cov = (c * inv - eps2d) * (a * inv - eps2d) - (b * inv) ** 2  # det Σ: the dilation taken off again
    return torch.where(culled, torch.zeros_like(det_conic), (det_cov * det_conic).clamp_min(1e-20).sqrt())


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
    rasterize_mode: str = "classic", backend: str = "auto",
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Render ``N`` 3D Gaussians into ``C`` pinhole views (gsplat 1.5 semantics).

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
        rasterize_mode: "classic", or "antialiased" (opacities times :func:`antialiasing_compensation`).
        backend: "auto" (gsplat for CUDA tensors when it works, else CPU) or a name of
            :data:`~twoxplat.render.backends.REGISTRY`: "cpu", "gsplat", "reference".
    Returns:
        ``render_colors [C, H, W, D']``, ``render_alphas [C, H, W, 1]`` and ``meta`` with ``means2d [C,N,2]``,
        ``radii [C,N,2]`` int32, ``depths [C,N]``, ``conics [C,N,3]``, ``opacities [C,N]`` (compensated when
        antialiased), ``width``,
        ``height`` and ``backend`` (the name that rendered).
        Differentiable w.r.t. means, quats, scales, opacities, colors, backgrounds, viewmats and Ks.
    """
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    if rasterize_mode not in RASTERIZE_MODES:
        raise ValueError(f"rasterize_mode must be one of {RASTERIZE_MODES}, got {rasterize_mode!r}")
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
    if rasterize_mode == "antialiased":  # the radii above keep the uncompensated (larger) footprint
        opac = opac * antialiasing_compensation(conics, eps2d, (radii > 0).any(-1))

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
