"""Decoding MVP's per-pixel raw channels into pixel-aligned 3D Gaussians (REFERENCE.md §4.5).

Each input pixel gets one Gaussian, ordered (view, row, col). Its 31 raw channels are split as
``[xyz-raw 3 | colour SH 12, channel-major | log-scale 3 | quaternion 4 (wxyz) | opacity SH 9]`` and decoded:

* centre: ``o + 500·σ(mean(xyz-raw))·d̂`` along the unit ray of the pixel (Euclidean distance, not z-depth);
* log-scale: ``min(raw − 6.9, −1.2)`` (the renderer applies ``exp``);
* rotation: the raw wxyz 4-vector, not normalised (the renderer normalises, README quirk 7);
* colour: degree-1 SH, ``[R0..R3, G0..G3, B0..B3] -> [4, 3]``, colour = ``max(Σ c_k Y_k + 0.5, 0)``;
* opacity: degree-2 SH with ``−2`` added to coefficient 0; the logit seen from camera centre ``C`` is
  ``Σ a_k Y_k(normalize(μ − C))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from einops import rearrange
from torch import Tensor

from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.sh import num_coeffs, sh_basis


@dataclass(frozen=True)
class GaussianHeadConfig:
    """Constants of the official ``gaussians:`` block (train_update_dynamic.yaml)."""

    sh_degree: int = 1
    opacity_degree: int = 2
    max_dist: float = 500.0
    scale_bias: float = -6.9
    scale_max: float = -1.2
    opacity_bias: float = -2.0

    @property
    def channels(self) -> int:
        """Raw channels per Gaussian: ``3 + 3(L+1)² + 3 + 4 + (Lα+1)²`` (31 for the shipped config)."""
        return 3 + 3 * num_coeffs(self.sh_degree) + 3 + 4 + num_coeffs(self.opacity_degree)


@dataclass
class DecodedGaussians:
    """Batched pixel-aligned Gaussians in the frame of the cameras MVP was given (normalised scene frame).

    Attributes (B scenes, N = V·H·W Gaussians ordered (view, row, col)):
        means: ``[B, N, 3]``.
        distance: ``[B, N, 1]`` distance along the unit ray.
        sh: ``[B, N, K, 3]`` colour SH, ``K = (sh_degree+1)²``.
        log_scales: ``[B, N, 3]`` clamped log standard deviations.
        quats: ``[B, N, 4]`` wxyz, unnormalised.
        opacity_sh: ``[B, N, M]`` opacity SH logits with the bias already on coefficient 0.
    """

    means: Tensor
    distance: Tensor
    sh: Tensor
    log_scales: Tensor
    quats: Tensor
    opacity_sh: Tensor

    def opacity_logits(self, centers: Tensor) -> Tensor:
        """Per-target opacity logits ``[B, T, N]`` seen from camera centres ``[B, T, 3]``."""
        return opacity_logits_per_target(self.means, self.opacity_sh, centers)

    def to_gaussians(self, batch_index: int = 0) -> Gaussians:
        """One scene as a :class:`~twoxplat.gaussians.Gaussians` (static logit = sphere average ``C0·a0``)."""
        b = batch_index
        return Gaussians(
            means=self.means[b],
            quats=self.quats[b],
            log_scales=self.log_scales[b],
            opacity_logits=SH_C0 * self.opacity_sh[b, :, 0],
            sh=self.sh[b],
            opacity_sh=self.opacity_sh[b],
        )


def unpatchify(tokens: Tensor, batch: int, views: int, height: int, width: int, patch_size: int) -> Tensor:
    """Decoder tokens -> per-pixel raw channels ``[B, V·H·W, C]`` in (view, row, col) order.

    ``tokens`` is ``[B·V, (H/p)(W/p), p²·C]`` or ``[B, V·(H/p)(W/p), p²·C]`` with the last axis ordered
    ``(ph, pw, C)``.
    """
    p = patch_size
    return rearrange(
        tokens.reshape(batch, views * (height // p) * (width // p), -1),
        "b (v hh ww) (ph pw c) -> b (v hh ph ww pw) c",
        v=views, hh=height // p, ww=width // p, ph=p, pw=p,
    )


def decode_gaussians(raw: Tensor, rays_o: Tensor, rays_d: Tensor, config: GaussianHeadConfig) -> DecodedGaussians:
    """Decode raw channels ``[B, N, C]`` given per-pixel ray origins and unit directions ``[B, N, 3]``.

    The raw channels are decoded in float32 whatever the network precision, as the official code does.
    """
    if raw.shape[-1] != config.channels:
        raise ValueError(f"expected {config.channels} raw Gaussian channels, got {raw.shape[-1]}")
    raw = raw.float()
    k_color = num_coeffs(config.sh_degree)
    xyz_raw, color, scale, quat, opacity = raw.split([3, 3 * k_color, 3, 4, num_coeffs(config.opacity_degree)], -1)
    distance = config.max_dist * torch.sigmoid(xyz_raw.mean(-1, keepdim=True))
    means = rays_o + distance * rays_d
    sh = color.unflatten(-1, (3, k_color)).transpose(-1, -2)
    log_scales = torch.clamp_max(scale + config.scale_bias, config.scale_max)
    opacity_sh = torch.cat([opacity[..., :1] + config.opacity_bias, opacity[..., 1:]], dim=-1)
    return DecodedGaussians(
        means=means, distance=distance, sh=sh, log_scales=log_scales, quats=quat, opacity_sh=opacity_sh
    )


def opacity_logits_per_target(means: Tensor, opacity_sh: Tensor, centers: Tensor) -> Tensor:
    """View-dependent opacity logits ``[B, T, N]``: ``Σ_k a_k Y_k(normalize(μ − C_t))``.

    Args:
        means: ``[B, N, 3]``; opacity_sh: ``[B, N, M]``; centers: ``[B, T, 3]`` target camera centres.
    """
    degree = int(round(opacity_sh.shape[-1] ** 0.5)) - 1
    dirs = torch.nn.functional.normalize(means[:, None] - centers[:, :, None], dim=-1)
    return (sh_basis(dirs, degree) * opacity_sh[:, None]).sum(-1)
