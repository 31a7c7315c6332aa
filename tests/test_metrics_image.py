"""PSNR and SSIM (skimage/pixelSplat form), checked against closed forms and an independent scipy filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from twoxplat.metrics.image import SSIM_SIGMA, gaussian_window, psnr, ssim


def _images(seed: int = 0, shape=(3, 24, 31)) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(shape, generator=g)
    b = (a + 0.1 * torch.randn(shape, generator=g)).clamp(0, 1)
    return a, b


def test_psnr_matches_the_mse_formula_and_clamps():
    gt = torch.full((3, 8, 8), 0.5)
    pred = gt + 0.1
    assert float(psnr(pred, gt)) == pytest.approx(20.0, abs=1e-4)  # mse = 0.01
    over = torch.full((3, 8, 8), 1.7)  # clamped to 1 -> error 0.5
    assert float(psnr(over, gt)) == pytest.approx(-10 * math.log10(0.25), abs=1e-4)
    assert math.isinf(float(psnr(gt, gt)))
    batch = psnr(torch.stack([pred, over]), torch.stack([gt, gt]))
    assert batch.shape == (2,)


def test_gaussian_window_is_the_normalized_sigma_1_5_kernel():
    w = gaussian_window()
    assert w.shape == (11,) and float(w.sum()) == pytest.approx(1.0)
    x = torch.arange(11, dtype=torch.float64) - 5
    expected = torch.exp(-x**2 / (2 * SSIM_SIGMA**2))
    torch.testing.assert_close(w, expected / expected.sum())


def test_ssim_identical_symmetric_and_batched():
    a, b = _images()
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-12)
    assert float(ssim(a, b)) == pytest.approx(float(ssim(b, a)), abs=1e-12)
    assert 0.0 < float(ssim(a, b)) < 1.0
    batch = ssim(torch.stack([a, b]), torch.stack([b, b]))
    assert batch.shape == (2,) and float(batch[1]) == pytest.approx(1.0)
    assert float(batch[0]) == pytest.approx(float(ssim(a, b)), abs=1e-12)


def test_ssim_equals_an_independent_scipy_gaussian_filter_implementation():
    ndimage = pytest.importorskip("scipy.ndimage")
    a, b = _images(seed=3, shape=(3, 40, 33))
    x, y = a.double().numpy(), b.double().numpy()
    blur = lambda z: ndimage.gaussian_filter(z, sigma=1.5, truncate=3.5, mode="reflect")  # noqa: E731
    per_channel = []
    for c in range(3):
        mx, my = blur(x[c]), blur(y[c])
        norm = 121 / 120  # skimage's sample covariance
        vx, vy = norm * (blur(x[c] ** 2) - mx**2), norm * (blur(y[c] ** 2) - my**2)
        vxy = norm * (blur(x[c] * y[c]) - mx * my)
        s = ((2 * mx * my + 1e-4) * (2 * vxy + 9e-4)) / ((mx**2 + my**2 + 1e-4) * (vx + vy + 9e-4))
        per_channel.append(s[5:-5, 5:-5].mean())
    assert float(ssim(a, b)) == pytest.approx(float(np.mean(per_channel)), abs=1e-12)


def test_ssim_of_a_constant_shift_has_the_closed_form_luminance_term():
    gt = torch.full((3, 16, 16), 0.4)
    pred = torch.full((3, 16, 16), 0.6)
    # No variance: SSIM reduces to (2 mu_x mu_y + C1) / (mu_x² + mu_y² + C1).
    c1 = 1e-4
    expected = (2 * 0.4 * 0.6 + c1) / (0.4**2 + 0.6**2 + c1)
    assert float(ssim(pred, gt)) == pytest.approx(expected, abs=1e-7)


def test_ssim_rejects_mismatched_or_tiny_images():
    with pytest.raises(ValueError, match="shapes differ"):
        ssim(torch.zeros(3, 20, 20), torch.zeros(3, 20, 21))
    with pytest.raises(ValueError, match="window"):
        ssim(torch.zeros(3, 10, 20), torch.zeros(3, 10, 20))
