"""The dense oracle itself: finite differences (float64), analytic single-Gaussian values, block independence,
and agreement of the elementwise torch projection with the oracle's matrix-form projection."""

from __future__ import annotations

import math

import pytest
import torch

from twoxplat.render import rasterization
from twoxplat.render.projection import compute_radii, project_gaussians
from twoxplat.render.backends.reference import reference_projection, reference_rasterize

D64 = torch.float64


def tiny_scene(n=3, views=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = (torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.5])).to(D64)
    quats = torch.randn(n, 4, generator=g).to(D64)
    scales = torch.exp(torch.rand(n, 3, generator=g) - 2.0).to(D64)
    opacities = (torch.rand(views, n, generator=g) * 0.6 + 0.3).to(D64)
    sh = (torch.randn(n, 4, 3, generator=g) * 0.3).to(D64)
    viewmats = torch.eye(4, dtype=D64).repeat(views, 1, 1)
    viewmats[1:, :3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=D64)
    viewmats[1:, :3, :3] = torch.tensor([[0.995, 0, 0.0998], [0, 1, 0], [-0.0998, 0, 0.995]], dtype=D64)
    Ks = torch.tensor([[9.0, 0, 4.2], [0, 8.0, 3.1], [0, 0, 1]], dtype=D64).repeat(views, 1, 1)
    bg = torch.rand(views, 3, generator=g).to(D64)
    return [means, quats, scales, opacities, sh, viewmats, Ks, bg]


def test_oracle_finite_differences():
    """gradcheck of the whole float64 oracle (projection, SH, compositing, ED) w.r.t. every input."""
    inputs = [t.clone().requires_grad_() for t in tiny_scene()]

    def fn(means, quats, scales, opacities, sh, viewmats, Ks, bg):
        colors, alphas, _ = rasterization(means, quats, scales, opacities, sh, viewmats, Ks, 8, 6, sh_degree=1,
                                          backgrounds=bg, render_mode="RGB+ED", backend="reference")
        return colors, alphas

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_cpu_gradients_match_finite_differences():
    """The CPU backend (float32 inside) against central differences of the float64 oracle."""
    inputs = tiny_scene(n=4, seed=1)
    w = torch.randn(2, 6, 8, 4, generator=torch.Generator().manual_seed(3), dtype=D64)

    def loss(backend, *xs):
        colors, alphas, _ = rasterization(*xs[:7], 8, 6, sh_degree=1, backgrounds=xs[7], render_mode="RGB+D",
                                          backend=backend)
        return (colors * w).sum() + alphas.sum()

    xs = [t.clone().requires_grad_() for t in inputs]
    grads = torch.autograd.grad(loss("cpu", *xs), xs)
    for i, (x, gx) in enumerate(zip(inputs, grads)):
        fd = torch.zeros_like(x).reshape(-1)
        picks = torch.randperm(x.numel(), generator=torch.Generator().manual_seed(i))[:5]
        for j in picks.tolist():
            hi, lo = [t.clone() for t in inputs], [t.clone() for t in inputs]
            hi[i].view(-1)[j] += 1e-6
            lo[i].view(-1)[j] -= 1e-6
            fd[j] = (loss("reference", *hi) - loss("reference", *lo)) / 2e-6
        err = (gx.reshape(-1)[picks] - fd[picks]).abs().max().item()
        assert err <= 2e-3 * fd.abs().max().item() + 1e-5, f"input {i}: {err}"


def test_single_gaussian_analytic():
    """Isotropic Gaussian on the optical axis: α at the centre pixel is o·exp(-σ) with σ from eps2d-dilated σ²."""
    f, s, z, o = 10.0, 0.3, 2.0, 0.7
    means = torch.tensor([[0.0, 0.0, z]], dtype=D64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=D64)
    scales = torch.full((1, 3), s, dtype=D64)
    Ks = torch.tensor([[[f, 0, 6.0], [0, f, 6.0], [0, 0, 1]]], dtype=D64)
    colors, alphas, meta = rasterization(means, quats, scales, torch.tensor([o], dtype=D64),
                                         torch.ones(1, 1, dtype=D64), torch.eye(4, dtype=D64)[None], Ks, 12, 12,
                                         backend="reference")
    var = (f * s / z) ** 2 + 0.3
    for px, py in [(6, 6), (7, 6), (8, 5)]:
        dx, dy = 6.0 - (px + 0.5), 6.0 - (py + 0.5)
        expected = o * math.exp(-0.5 * (dx * dx + dy * dy) / var)
        assert alphas[0, py, px, 0].item() == pytest.approx(expected, rel=1e-12)
    assert alphas[0, 0, 0, 0].item() == 0.0  # o·exp(-σ) < 1/255 there: skipped
    r = math.ceil(min(3.33, math.sqrt(2 * math.log(255 * o))) * math.sqrt(var))
    assert meta["radii"][0, 0].tolist() == [r, r]


def test_blocks_do_not_change_the_result():
    x = tiny_scene(n=12, seed=2)
    means2d, conics, depths, radii = reference_projection(x[0], x[1], x[2], x[3], x[5], x[6], 40, 24)
    feats = torch.rand(2, 12, 2, dtype=D64)
    a = reference_rasterize(means2d, conics, x[3], feats, radii, depths, 40, 24, block=7)
    b = reference_rasterize(means2d, conics, x[3], feats, radii, depths, 40, 24, block=64)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_elementwise_projection_matches_matrix_projection():
    x = [t.clone().requires_grad_() for t in tiny_scene(n=50, views=3, seed=4)]
    means, quats, scales, opac, _, viewmats, Ks, _ = x
    means.data[:5, 0] += 3.0  # outside the clamped field of view: exercises the Jacobian clamp
    proj = project_gaussians(means, quats, scales, viewmats, Ks, 8, 6)
    radii = compute_radii(proj, opac, 8, 6)
    m2, co, de, rr = reference_projection(means, quats, scales, opac, viewmats, Ks, 8, 6)
    assert torch.equal(radii, rr)
    vis = (rr > 0).all(-1)
    w = torch.randn(7, generator=torch.Generator().manual_seed(0), dtype=D64)
    ours = torch.cat([proj.means2d, proj.conics, proj.depths[..., None], torch.zeros_like(proj.conics[..., :1])], -1)
    ref = torch.cat([m2, co, de[..., None], torch.zeros_like(co[..., :1])], -1)
    torch.testing.assert_close(ours[vis], ref[vis], rtol=1e-10, atol=1e-10)
    g1 = torch.autograd.grad((ours[vis] * w).sum(), [means, quats, scales, viewmats, Ks])
    g2 = torch.autograd.grad((ref[vis] * w).sum(), [means, quats, scales, viewmats, Ks])
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8)
