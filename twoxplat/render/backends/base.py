"""The interface of a rasteriser backend (:class:`Backend`) and the expected-depth step backends share.

Conventions of every tensor (gsplat 1.5 "classic"): ``N`` Gaussians, ``C`` views, images ``H × W`` with pixel
centres at ``(x + 0.5, y + 0.5)``; viewmats ``[C, 4, 4]`` world-to-camera with OpenCV axes (x right, y down, z
forward); Ks ``[C, 3, 3]`` pinhole intrinsics in pixels; quats wxyz, not necessarily unit; scales and opacities
activated (exp'd, sigmoid'ed). All tensors of one call are on one device, in one floating dtype.
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor


class Backend(Protocol):
    """A rasteriser: :func:`twoxplat.render.api.rasterization` checks the inputs, then calls :meth:`project`,
    :meth:`sh_colors` (with ``sh_degree``) and :meth:`rasterize`, in that order, with these parameters for every
    backend. Each method is differentiable w.r.t. its float tensor inputs (any way the backend likes)."""

    def unavailable(self, device: torch.device, warn_on_failure: bool) -> str | None:
        """Why this backend cannot render tensors on ``device``, or None when it can. A backend that has to try
        first (import, build, smoke render) does it once per device and warns, if ``warn_on_failure``, when the
        try fails."""
        ...

    def project(
        self, means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor, Ks: Tensor,
        width: int, height: int, near_plane: float, far_plane: float, eps2d: float, radius_clip: float,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """EWA projection of the Gaussians into every view.

        Args:
            means: ``[N, 3]`` world centres. quats: ``[N, 4]`` wxyz. scales: ``[N, 3]`` standard deviations.
            opacities: ``[C, N]`` per-view opacities (they set the footprint radii).
            viewmats: ``[C, 4, 4]`` world-to-camera. Ks: ``[C, 3, 3]``. width, height: image size in pixels.
            near_plane, far_plane: Gaussians with camera z outside ``(near, far)`` are culled.
            eps2d: low-pass dilation added to the 2D covariance diagonal.
            radius_clip: cull Gaussians whose radii are both ≤ this (pixels).
        Returns:
            ``means2d [C, N, 2]`` pixel positions, ``conics [C, N, 3]`` upper triangle (a, b, c) of the inverse
            dilated 2D covariance, ``depths [C, N]`` camera z, ``radii [C, N, 2]`` int32 per-axis footprint radii
            (0 = culled: outside the depth range, transparent, too small or off the image).
        """
        ...

    def sh_colors(self, coeffs: Tensor, means: Tensor, viewmats: Tensor, sh_degree: int) -> Tensor:
        """View-dependent RGB ``[C, N, 3]`` = ``max(Σ_k c_k·Y_k(normalize(μ − camera centre)) + 0.5, 0)``.

        Args:
            coeffs: ``[N, K, 3]`` SH coefficients, coefficient-major, ``K ≥ (sh_degree + 1)²`` (extra ones unused).
            means: ``[N, 3]`` world centres. viewmats: ``[C, 4, 4]`` world-to-camera (centre ``-Rᵀt``).
        """
        ...

    def rasterize(
        self, means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, radii: Tensor, depths: Tensor,
        width: int, height: int, backgrounds: Tensor | None, expected_depth: bool,
    ) -> tuple[Tensor, Tensor]:
        """Front-to-back alpha compositing of the projected Gaussians (as :meth:`project` returns them).

        Args:
            opacities: ``[C, N]``. features: ``[C, N, D]`` per-view features (RGB, depth, ...).
            depths: ``[C, N]`` sort keys, front to back (ties keep the Gaussian order).
            backgrounds: ``[C, D]`` colour behind the Gaussians, or None (zeros).
            expected_depth: return the last channel divided by ``max(alpha, 1e-10)`` (gsplat's "ED" modes).
        Returns:
            ``colors [C, H, W, D]`` = Σ wᵢ·fᵢ + T·background and ``alphas [C, H, W, 1]`` = 1 − T, with T the
            final transmittance.
        """
        ...


def divide_expected_depth(colors: Tensor, alphas: Tensor) -> Tensor:
    """``colors [C, H, W, D]`` with the last channel (Σ wᵢ·zᵢ) divided by ``max(alphas [C, H, W, 1], 1e-10)``."""
    depth = colors[..., -1:] / alphas.clamp_min(1e-10)
    return torch.cat([colors[..., :-1], depth], dim=-1)
