"""Image metrics in the convention of the pose-free splatting papers (REFERENCE.md §7.3).

Images are ``[..., 3, H, W]`` RGB tensors in ``[0, 1]``; every metric returns one value per image ``[...]``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

#: SSIM window: 11 taps, Gaussian σ = 1.5 (skimage ``gaussian_weights=True``, truncate 3.5 -> radius 5).
SSIM_WIN_SIZE = 11
SSIM_SIGMA = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03

SSIM_PROTOCOL = (
    "skimage.metrics.structural_similarity(win_size=11, gaussian_weights=True (sigma 1.5), data_range=1.0, "
    "channel_axis=0): sample covariance (x 121/120), mean over the valid (border-cropped by 5 px) window "
    "positions and over channels"
)
PSNR_PROTOCOL = "-10 log10(mean squared error over c, h, w), both images clamped to [0, 1]"
#: What ``mask`` changes (``eval --masks``).
MASKED_PROTOCOL = {
    "psnr": "the mean squared error over the kept pixels only (and c)",
    "ssim": "the SSIM map averaged over the valid window positions whose centre pixel is kept (and c)",
}


def masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    """Mean ``[...]`` of ``values`` ``[..., C, H, W]`` over c, h, w; with ``mask`` (``[..., H, W]`` bool, True = kept)
    over the kept pixels only (0 when none is kept, so that a loss stays finite)."""
    if mask is None:
        return values.mean(dim=(-3, -2, -1))
    weight = mask.to(values.device, values.dtype)[..., None, :, :].expand_as(values)
    return (values * weight).sum(dim=(-3, -2, -1)) / weight.sum(dim=(-3, -2, -1)).clamp_min(1)


def fill_masked(pred: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """``gt`` ``[..., C, H, W]`` with its masked pixels (``mask`` ``[..., H, W]`` False) set to the render's (detached):
    windowed and learned metrics (SSIM windows, LPIPS) then see no difference there."""
    return torch.where(mask.to(gt.device)[..., None, :, :], gt, pred.detach().to(gt.dtype))


def psnr(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> Tensor:
    """Peak signal-to-noise ratio in dB ``[...]`` of ``[..., 3, H, W]`` images, both clamped to ``[0, 1]``; with
    ``mask`` ``[..., H, W]`` (bool, True = kept) over the kept pixels only.

    Identical images give ``inf``.
    """
    mse = masked_mean((pred.clamp(0, 1) - gt.clamp(0, 1)).square(), mask)
    return -10.0 * torch.log10(mse)


def gaussian_window(win_size: int = SSIM_WIN_SIZE, sigma: float = SSIM_SIGMA, dtype=torch.float64) -> Tensor:
    """Normalised 1-D Gaussian taps ``[win_size]`` centred on the middle tap."""
    x = torch.arange(win_size, dtype=dtype) - (win_size - 1) / 2
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _blur_valid(x: Tensor, taps: list[float]) -> Tensor:
    """Separable blur over the last two axes keeping only positions where the window fits (no padding).

    A sum of shifted slices: exact, and faster than a grouped float64 convolution on CPU.
    """
    n = len(taps)
    h, w = x.shape[-2] - n + 1, x.shape[-1] - n + 1
    rows = x[..., :, 0:w] * taps[0]
    for k in range(1, n):
        rows.add_(x[..., :, k : k + w], alpha=taps[k])
    out = rows[..., 0:h, :] * taps[0]
    for k in range(1, n):
        out.add_(rows[..., k : k + h, :], alpha=taps[k])
    return out


def ssim(pred: Tensor, gt: Tensor, data_range: float = 1.0, mask: Tensor | None = None) -> Tensor:
    """Structural similarity ``[...]`` of ``[..., C, H, W]`` images, skimage/pixelSplat form (see SSIM_PROTOCOL);
    with ``mask`` ``[..., H, W]`` (bool, True = kept) the map is averaged over the window positions whose centre
    pixel is kept (:data:`MASKED_PROTOCOL`).

    Computed in float64. Images must be at least 11 px on each side.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"ssim: shapes differ, {tuple(pred.shape)} vs {tuple(gt.shape)}")
    lead, (C, H, W) = pred.shape[:-3], pred.shape[-3:]
    if H < SSIM_WIN_SIZE or W < SSIM_WIN_SIZE:
        raise ValueError(f"ssim: images of {H}x{W} px are smaller than the {SSIM_WIN_SIZE}-px window")
    x = pred.reshape(-1, C, H, W).double()
    y = gt.reshape(-1, C, H, W).double()
    taps = gaussian_window().tolist()
    mu_x, mu_y, m_xx, m_yy, m_xy = _blur_valid(torch.stack([x, y, x * x, y * y, x * y]), taps)
    # skimage applies the sample-covariance factor NP/(NP-1) even with Gaussian weights.
    n = SSIM_WIN_SIZE**2
    cov_norm = n / (n - 1)
    var_x = cov_norm * (m_xx - mu_x * mu_x)
    var_y = cov_norm * (m_yy - mu_y * mu_y)
    cov_xy = cov_norm * (m_xy - mu_x * mu_y)
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov_xy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    if mask is not None:  # the valid positions are the pixels 5 px or more inside the border
        r = SSIM_WIN_SIZE // 2
        mask = mask.reshape(-1, H, W)[:, r : H - r, r : W - r]
    return masked_mean(s, mask).reshape(lead)


def finite_or_none(value: float) -> float | None:
    """JSON-safe float: ``None`` for inf/NaN (e.g. the infinite PSNR of identical images)."""
    return value if math.isfinite(value) else None
