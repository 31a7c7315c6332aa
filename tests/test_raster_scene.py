"""render_gaussians (activations, view-dependent opacity, mixed image sizes) and backend selection."""

from __future__ import annotations

import inspect

import torch

from twoxplat.cameras import Cameras
from twoxplat.gaussians import Gaussians
from twoxplat.render import rasterization, render_gaussians, view_dependent_opacity
from twoxplat.render.backends import REGISTRY, get_backend
from twoxplat.render.backends.base import Backend
from twoxplat.sh import eval_sh


def make_gaussians(n=60, opacity_sh=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g) * 0.5 + torch.tensor([0.0, 0.0, 3.0]),
        quats=torch.randn(n, 4, generator=g) * 3.0,  # not unit: render_gaussians normalises
        log_scales=torch.rand(n, 3, generator=g) * 1.5 - 3.5,
        opacity_logits=torch.randn(n, generator=g),
        sh=torch.randn(n, 4, 3, generator=g) * 0.3,
        opacity_sh=torch.randn(n, 9, generator=g) if opacity_sh else None,
    )


def make_cameras(sizes=((32, 24), (32, 24), (20, 28))):
    n = len(sizes)
    w2c = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    w2c[:, 0, 3] = torch.linspace(-0.3, 0.3, n, dtype=torch.float64)
    K = torch.zeros(n, 3, 3, dtype=torch.float64)
    for i, (w, h) in enumerate(sizes):
        K[i] = torch.tensor([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])
    return Cameras(names=[f"v{i}.png" for i in range(n)], w2c=w2c, K=K,
                   width=torch.tensor([s[0] for s in sizes]), height=torch.tensor([s[1] for s in sizes]))


def direct(gs, cams, idx, opacities):
    vm, K = cams.w2c[idx].float(), cams.K[idx].float()
    w, h = int(cams.width[idx[0]]), int(cams.height[idx[0]])
    return rasterization(
        gs.means, torch.nn.functional.normalize(gs.quats, dim=-1), gs.log_scales.exp(), opacities, gs.sh, vm, K,
        w, h, sh_degree=1, backgrounds=torch.ones(len(idx), 3), render_mode="RGB+ED", backend="cpu",
    )


def test_render_gaussians_static_opacity_matches_rasterization():
    gs, cams = make_gaussians(), make_cameras(((32, 24), (32, 24)))
    out = render_gaussians(gs, cams, backend="cpu")
    colors, alphas, _ = direct(gs, cams, [0, 1], torch.sigmoid(gs.opacity_logits))
    assert set(out) == {"rgb", "alpha", "depth"}
    torch.testing.assert_close(out["rgb"], colors[..., :3])
    torch.testing.assert_close(out["depth"], colors[..., 3:])
    torch.testing.assert_close(out["alpha"], alphas)
    assert out["alpha"].max() > 0.5  # the scene is actually visible


def test_view_dependent_opacity():
    gs, cams = make_gaussians(opacity_sh=True), make_cameras(((32, 24), (32, 24)))
    centers = cams.centers.float()
    alpha = view_dependent_opacity(gs.opacity_sh, gs.means, centers)
    assert alpha.shape == (2, 60)
    d = torch.nn.functional.normalize(gs.means[5] - centers[1], dim=-1)
    expected = torch.sigmoid(eval_sh(gs.opacity_sh[5][:, None], d)[0])
    torch.testing.assert_close(alpha[1, 5], expected)
    assert not torch.allclose(alpha[0], alpha[1])  # genuinely view dependent
    out = render_gaussians(gs, cams, backend="cpu")
    colors, alphas, _ = direct(gs, cams, [0, 1], alpha)
    torch.testing.assert_close(out["rgb"], colors[..., :3])
    torch.testing.assert_close(out["alpha"], alphas)


def test_mixed_sizes_render_in_groups_and_keep_camera_order():
    gs, cams = make_gaussians(opacity_sh=True, seed=1), make_cameras()
    out = render_gaussians(gs, cams, render_mode="RGB", backend="cpu")
    assert set(out) == {"rgb", "alpha"}
    assert [tuple(t.shape) for t in out["rgb"]] == [(24, 32, 3), (24, 32, 3), (28, 20, 3)]
    alone = render_gaussians(gs, cams.select([2]), render_mode="RGB", backend="cpu")
    torch.testing.assert_close(out["rgb"][2], alone["rgb"][0])


def test_render_gaussians_gradients_reach_parameters():
    gs = make_gaussians(opacity_sh=True, seed=2)
    for name in ("means", "quats", "log_scales", "sh", "opacity_sh"):
        getattr(gs, name).requires_grad_()
    out = render_gaussians(gs, make_cameras(((16, 16),)), render_mode="RGB+D", backend="cpu")
    (out["rgb"].sum() + out["depth"].sum()).backward()
    for name in ("means", "quats", "log_scales", "sh", "opacity_sh"):
        assert getattr(gs, name).grad.abs().sum() > 0, name


def test_auto_backend_on_cpu_tensors_uses_cpu_and_gsplat_is_import_safe():
    gs, cams = make_gaussians(), make_cameras(((16, 16),))
    _, _, meta = direct(gs, cams, [0], torch.sigmoid(gs.opacity_logits))
    assert meta["backend"] == "cpu"
    assert get_backend("gsplat").unavailable(torch.device("cpu"), True) == "it needs CUDA tensors, not cpu"
    _, _, meta = rasterization(gs.means, gs.quats, gs.log_scales.exp(), torch.sigmoid(gs.opacity_logits), gs.sh,
                               cams.w2c.float(), cams.K.float(), 16, 16, sh_degree=1, backend="auto")
    assert meta["backend"] == "cpu"


def test_every_registered_backend_takes_the_interface_parameters():
    """Each backend's project, sh_colors, rasterize and unavailable take the parameters of the Backend protocol,
    in its order (rasterization calls them positionally)."""
    for name in REGISTRY:
        backend = get_backend(name)
        for method in ("unavailable", "project", "sh_colors", "rasterize"):
            want = list(inspect.signature(getattr(Backend, method)).parameters)[1:]  # without self
            got = list(inspect.signature(getattr(backend, method)).parameters)
            assert got[:len(want)] == want, (name, method, got)
