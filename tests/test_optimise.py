"""The Gaussian optimiser shared by the classical expert and ``refine --mode gaussians``: it fits, it is
reproducible, pruning keeps the optimiser consistent, view-dependent opacity survives, poses move only when asked."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from twoxplat.cameras import Cameras, invert_se3, look_at_c2w
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.optimise import CLASSICAL, POST_OPTIMISATION, camera_extent, optimise_gaussians
from twoxplat.render.scene import render_gaussians

W, H, VIEWS = 32, 24, 4


def _gaussians(n: int, seed: int, opacity_sh: bool) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    vdo = None
    if opacity_sh:
        vdo = torch.randn(n, 4, generator=g) * 0.3
        vdo[:, 0] += 4.0
    return Gaussians(
        means=(torch.rand(n, 3, generator=g) * 2 - 1) * torch.tensor([1.2, 0.9, 0.8]),
        quats=torch.randn(n, 4, generator=g), log_scales=torch.full((n, 3), -2.2) + 0.3 * torch.randn(n, 3, generator=g),
        opacity_logits=torch.full((n,), 1.5), sh=torch.randn(n, 1, 3, generator=g) * 0.8, opacity_sh=vdo,
        metadata={"producer": "test"},
    )


@pytest.fixture(scope="module")
def scene():
    ang = torch.linspace(-0.5, 0.5, VIEWS, dtype=torch.float64)
    eye = torch.stack([2.6 * torch.sin(ang), torch.full((VIEWS,), -0.3, dtype=torch.float64), -2.6 * torch.cos(ang)], -1)
    c2w = look_at_c2w(eye, torch.zeros(VIEWS, 3, dtype=torch.float64), torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    K = torch.tensor([[0.55 * W, 0, W / 2], [0, 0.55 * W, H / 2], [0, 0, 1]], dtype=torch.float64).expand(VIEWS, 3, 3)
    cameras = Cameras([f"{i}.png" for i in range(VIEWS)], invert_se3(c2w), K.clone(), torch.full((VIEWS,), W),
                      torch.full((VIEWS,), H))
    truth = _gaussians(150, 0, opacity_sh=False)
    images = [img.permute(2, 0, 1) for img in render_gaussians(truth, cameras, render_mode="RGB", backend="cpu")["rgb"]]
    return cameras, images


def _mse(gaussians: Gaussians, cameras: Cameras, images) -> float:
    with torch.no_grad():
        out = render_gaussians(gaussians, cameras, render_mode="RGB", backend="cpu")["rgb"]
    return float(torch.stack([(o.permute(2, 0, 1) - t).square().mean() for o, t in zip(out, images)]).mean())


@pytest.mark.parametrize("preset", ["classical", "post"])
def test_fits_and_is_reproducible(scene, preset):
    cameras, images = scene
    start = _gaussians(150, 1, opacity_sh=False)
    config = replace(CLASSICAL if preset == "classical" else POST_OPTIMISATION, iterations=40, budget_s=None,
                     backend="cpu")
    runs = [optimise_gaussians(start, images, cameras, config, torch.Generator().manual_seed(3)) for _ in range(2)]
    (g1, cams1, stats1), (g2, _, _) = runs
    assert stats1["iterations"] == 40 and len(stats1["loss_curve"]) == 40
    assert _mse(g1, cameras, images) < 0.7 * _mse(start, cameras, images)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(g1, name), getattr(g2, name)), name
    assert cams1 is cameras and g1.metadata == start.metadata


def test_pruning_keeps_rows_consistent_and_view_dependent_opacity(scene):
    cameras, images = scene
    start = _gaussians(150, 2, opacity_sh=True)
    start.opacity_sh[:40, 0] = -20.0  # transparent from every direction
    config = replace(CLASSICAL, iterations=20, budget_s=None, backend="cpu", prune_at=(0.5,))
    g, _, stats = optimise_gaussians(start, images, cameras, config)
    assert stats["pruned"] >= 40 and len(g) == 150 - stats["pruned"]
    assert all(getattr(g, k).shape[0] == len(g) for k in ("means", "quats", "log_scales", "sh", "opacity_sh"))
    torch.testing.assert_close(g.opacity_logits, SH_C0 * g.opacity_sh[:, 0])


def test_poses_move_only_with_poses(scene):
    cameras, images = scene
    start = _gaussians(150, 1, opacity_sh=False)
    config = replace(POST_OPTIMISATION, iterations=8, backend="cpu")
    _, fixed, _ = optimise_gaussians(start, images, cameras, config)
    _, moved, _ = optimise_gaussians(start, images, cameras, replace(config, with_poses=True))
    assert torch.equal(fixed.w2c, cameras.w2c)
    assert not torch.equal(moved.w2c, cameras.w2c) and moved.w2c.dtype == cameras.w2c.dtype
    R = moved.w2c[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-5, rtol=0)


def test_camera_extent_is_3dgs_radius(scene):
    cameras, _ = scene
    centres = torch.linalg.inv(cameras.w2c)[:, :3, 3]
    expected = 1.1 * float((centres - centres.mean(0)).norm(dim=-1).max())
    assert camera_extent(cameras) == pytest.approx(expected, rel=1e-9)
    assert camera_extent(cameras.select([0])) == 1.0
