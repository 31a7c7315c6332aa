"""CUDA compositing through gsplat's low-level kernels (optional dependency ``gsplat>=1.5``).

Only tile intersection and compositing run in gsplat; projection and SH stay in our torch code
(:mod:`twoxplat.render.projection`). Upstream ``gsplat.rasterization`` does not differentiate w.r.t. ``Ks``; this
way gradients reach Ks (and viewmats) through ``means2d``/``conics`` by autograd.

Importing this module never imports gsplat; :func:`gsplat_available` does, once per device, and checks a
one-Gaussian render against the CPU backend before gsplat is trusted.
"""

from __future__ import annotations

import torch
from torch import Tensor

from twoxplat.console import warn

TILE_SIZE = 16
_status: dict[str, bool] = {}
_failures: dict[str, str] = {}  #: device -> why gsplat could not be used there


def _kernels():
    from gsplat.cuda._wrapper import isect_offset_encode, isect_tiles
    from gsplat.cuda._wrapper import rasterize_to_pixels as gs_rasterize

    return isect_tiles, isect_offset_encode, gs_rasterize


def rasterize_to_pixels(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    features: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    backgrounds: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Same contract as :func:`twoxplat.render.backends.cpu.rasterize_to_pixels`, on CUDA tensors (float32 inside)."""
    isect_tiles, isect_offset_encode, gs_rasterize = _kernels()
    C, N = depths.shape
    tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
    m2 = means2d.float().contiguous()
    radii = radii.to(torch.int32).contiguous()
    _, isect_ids, flatten_ids = isect_tiles(m2.detach(), radii, depths.detach().float().contiguous(),
                                            TILE_SIZE, tiles_x, tiles_y)
    offsets = isect_offset_encode(isect_ids, C, tiles_x, tiles_y)
    bg = None if backgrounds is None else backgrounds.float().contiguous()
    colors, alphas = gs_rasterize(
        m2, conics.float().contiguous(), features.float().contiguous(), opacities.expand(C, N).float().contiguous(),
        width, height, TILE_SIZE, offsets, flatten_ids, backgrounds=bg,
    )
    return colors.to(features.dtype), alphas.to(features.dtype)


def _smoke_test(device: torch.device) -> None:
    """Render one Gaussian with gsplat and with the CPU backend; raise if they disagree."""
    from twoxplat.render.backends.cpu import rasterize_to_pixels as cpu_rasterize

    args = (
        torch.tensor([[[8.3, 7.6]]]), torch.tensor([[[0.12, 0.02, 0.09]]]), torch.tensor([[0.8]]),
        torch.tensor([[[0.2, 0.5, 0.9]]]), torch.tensor([[[6, 7]]], dtype=torch.int32), torch.tensor([[2.0]]),
    )
    ref, ref_alpha = cpu_rasterize(*args, 16, 16)
    out, alpha = rasterize_to_pixels(*(a.to(device) for a in args), 16, 16)
    if not (torch.allclose(out.cpu(), ref, atol=1e-4) and torch.allclose(alpha.cpu(), ref_alpha, atol=1e-4)):
        raise RuntimeError("one-Gaussian render disagrees with the CPU backend")


def gsplat_failure(device: torch.device) -> str:
    """Why :func:`gsplat_available` said no for ``device`` (after it was asked)."""
    return _failures.get(str(device), "gsplat is not usable")


def gsplat_available(device: torch.device, warn_on_failure: bool = True) -> bool:
    """True when ``device`` is CUDA, gsplat imports (and JIT-builds) and the smoke render passes. Cached."""
    if device.type != "cuda":
        return False
    key = str(device)
    if key not in _status:
        try:
            import gsplat  # noqa: F401

            _smoke_test(device)
            _status[key] = True
        except Exception as exc:  # ImportError, JIT build errors, CUDA errors: all mean "use the CPU backend"
            _status[key] = False
            _failures[key] = f"gsplat is not usable on {key} ({type(exc).__name__}: {exc})"
            if warn_on_failure:
                warn(f"gsplat is not usable on {key} ({type(exc).__name__}: {exc}); using the CPU rasteriser")
    return _status[key]
