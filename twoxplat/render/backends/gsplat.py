"""CUDA compositing through gsplat's tile intersection and rasterisation kernels (optional ``gsplat>=1.5``).

Only tile intersection and compositing run in gsplat; projection and SH stay in our torch code
(:mod:`twoxplat.render.projection`). Upstream ``gsplat.rasterization`` does not differentiate w.r.t. ``Ks``; this
way gradients reach Ks (and viewmats) through ``means2d``/``conics`` by autograd. The kernels are gsplat's public
functions (``gsplat.isect_tiles``, ``gsplat.isect_offset_encode``, ``gsplat.rasterize_to_pixels``, exported at the
top level since gsplat 1.0).

Importing this module never imports gsplat; :meth:`GsplatBackend.unavailable` does, once per device, and checks a
one-Gaussian render against the CPU backend before gsplat is trusted.
"""

from __future__ import annotations

import torch
from torch import Tensor

from twoxplat.console import warn
from twoxplat.render.backends.base import divide_expected_depth
from twoxplat.render.projection import compute_radii, project_gaussians, sh_colors

TILE_SIZE = 16
_failures: dict[str, str | None] = {}  #: device -> why gsplat cannot render there (None: it can); tried once


def _project(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor, Ks: Tensor, width: int,
    height: int, near_plane: float, far_plane: float, eps2d: float, radius_clip: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:meth:`~twoxplat.render.backends.base.Backend.project` in torch autograd (gradients reach viewmats and Ks)."""
    proj = project_gaussians(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, eps2d)
    return proj.means2d, proj.conics, proj.depths, compute_radii(proj, opacities, width, height, radius_clip)


def _rasterize(
    means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, radii: Tensor, depths: Tensor,
    width: int, height: int, backgrounds: Tensor | None = None, expected_depth: bool = False,
) -> tuple[Tensor, Tensor]:
    """:meth:`~twoxplat.render.backends.base.Backend.rasterize` on CUDA tensors (float32 inside)."""
    import gsplat

    C, N = depths.shape
    tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
    m2 = means2d.float().contiguous()
    radii = radii.to(torch.int32).contiguous()
    _, isect_ids, flatten_ids = gsplat.isect_tiles(m2.detach(), radii, depths.detach().float().contiguous(),
                                                   TILE_SIZE, tiles_x, tiles_y)
    offsets = gsplat.isect_offset_encode(isect_ids, C, tiles_x, tiles_y)
    bg = None if backgrounds is None else backgrounds.float().contiguous()
    colors, alphas = gsplat.rasterize_to_pixels(
        m2, conics.float().contiguous(), features.float().contiguous(), opacities.expand(C, N).float().contiguous(),
        width, height, TILE_SIZE, offsets, flatten_ids, backgrounds=bg,
    )
    colors, alphas = colors.to(features.dtype), alphas.to(features.dtype)
    return (divide_expected_depth(colors, alphas) if expected_depth else colors), alphas


def _smoke_test(device: torch.device) -> None:
    """Render one Gaussian with gsplat and with the CPU backend; raise if they disagree."""
    from twoxplat.render.backends.cpu import rasterize_to_pixels as cpu_rasterize

    args = (
        torch.tensor([[[8.3, 7.6]]]), torch.tensor([[[0.12, 0.02, 0.09]]]), torch.tensor([[0.8]]),
        torch.tensor([[[0.2, 0.5, 0.9]]]), torch.tensor([[[6, 7]]], dtype=torch.int32), torch.tensor([[2.0]]),
    )
    ref, ref_alpha = cpu_rasterize(*args, 16, 16)
    out, alpha = _rasterize(*(a.to(device) for a in args), 16, 16)
    if not (torch.allclose(out.cpu(), ref, atol=1e-4) and torch.allclose(alpha.cpu(), ref_alpha, atol=1e-4)):
        raise RuntimeError("one-Gaussian render disagrees with the CPU backend")


class GsplatBackend:
    """:class:`~twoxplat.render.backends.base.Backend` on CUDA tensors: torch projection and SH, gsplat compositing."""

    project = staticmethod(_project)
    sh_colors = staticmethod(sh_colors)
    rasterize = staticmethod(_rasterize)

    def unavailable(self, device: torch.device, warn_on_failure: bool) -> str | None:
        if device.type != "cuda":
            return f"it needs CUDA tensors, not {device.type}"
        key = str(device)
        if key not in _failures:
            try:
                import gsplat  # noqa: F401  (a missing gsplat fails before the CPU reference render)

                _smoke_test(device)
                _failures[key] = None
            except Exception as exc:  # ImportError, JIT build errors, CUDA errors: all mean "use the CPU backend"
                _failures[key] = f"gsplat is not usable on {key} ({type(exc).__name__}: {exc})"
                if warn_on_failure:
                    warn(f"{_failures[key]}; using the CPU rasteriser")
        return _failures[key]


BACKEND = GsplatBackend()
