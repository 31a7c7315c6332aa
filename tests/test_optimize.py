"""The Gaussian optimiser shared by the classical expert and ``refine --mode gaussians``: it fits, it is
reproducible, pruning keeps the optimiser consistent, view-dependent opacity survives, poses move only when asked,
the schedule is fixed in steps and a time budget is a limit (tested on a fake clock), progress is reported."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from twoxplat.cameras import Cameras, invert_se3, look_at_c2w
from twoxplat.gaussians import SH_C0, Gaussians
from twoxplat.experts.refinement import optimize
from twoxplat.experts.refinement.optimize import CLASSICAL, POST_OPTIMIZATION, camera_extent, optimize_gaussians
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
    config = replace(CLASSICAL if preset == "classical" else POST_OPTIMIZATION, iterations=40, budget_s=None,
                     backend="cpu")
    runs = [optimize_gaussians(start, images, cameras, config, torch.Generator().manual_seed(3)) for _ in range(2)]
    (g1, cams1, stats1), (g2, _, _) = runs
    assert stats1["steps_done"] == 40 and len(stats1["loss_curve"]) == 40
    assert _mse(g1, cameras, images) < 0.7 * _mse(start, cameras, images)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(g1, name), getattr(g2, name)), name
    assert cams1 is cameras and g1.metadata == start.metadata


def test_coarse_to_fine_levels_render_at_their_resolution(scene, monkeypatch):
    cameras, images = scene
    sizes, real = [], optimize.render_gaussians

    def spy(gaussians, view, **kw):
        sizes.append((int(view.width[0]), int(view.height[0])))
        return real(gaussians, view, **kw)

    monkeypatch.setattr(optimize, "render_gaussians", spy)
    config = replace(CLASSICAL, iterations=8, budget_s=None, backend="cpu", levels=((0.25, 4), (0.5, 2)))
    optimize_gaussians(_gaussians(50, 1, opacity_sh=False), images, cameras, config)
    assert sizes == [(8, 6)] * 2 + [(16, 12)] * 2 + [(W, H)] * 4


@pytest.mark.parametrize("opacity_sh", [False, True])
def test_densification_grows_within_its_cap_and_is_reproducible(scene, opacity_sh):
    cameras, images = scene
    start = _gaussians(40, 1, opacity_sh=opacity_sh)
    config = replace(CLASSICAL, iterations=30, budget_s=None, backend="cpu", densify_every=10, densify_grad=1e-5,
                     densify_max=150, prune_at=(0.5,))
    (g, _, stats), (again, _, _) = (optimize_gaussians(start, images, cameras, config) for _ in range(2))
    assert stats["densifications"] == 1 and 40 < len(g) <= 150  # step 10 only: 20 >= 0.6 of 30
    for k in ("means", "quats", "log_scales", "opacity_logits", "sh") + (("opacity_sh",) if opacity_sh else ()):
        assert getattr(g, k).shape[0] == len(g) and torch.isfinite(getattr(g, k)).all(), k
        assert torch.equal(getattr(g, k), getattr(again, k)), k
    assert _mse(g, cameras, images) < _mse(start, cameras, images)


def test_pruning_keeps_rows_consistent_and_view_dependent_opacity(scene):
    cameras, images = scene
    start = _gaussians(150, 2, opacity_sh=True)
    start.opacity_sh[:40, 0] = -20.0  # transparent from every direction
    config = replace(CLASSICAL, iterations=20, budget_s=None, backend="cpu", prune_at=(0.5,))
    g, _, stats = optimize_gaussians(start, images, cameras, config)
    assert stats["pruned"] >= 40 and len(g) == 150 - stats["pruned"]
    assert all(getattr(g, k).shape[0] == len(g) for k in ("means", "quats", "log_scales", "sh", "opacity_sh"))
    torch.testing.assert_close(g.opacity_logits, SH_C0 * g.opacity_sh[:, 0])


def test_poses_move_only_with_poses(scene):
    cameras, images = scene
    start = _gaussians(150, 1, opacity_sh=False)
    config = replace(POST_OPTIMIZATION, iterations=8, backend="cpu")
    _, fixed, _ = optimize_gaussians(start, images, cameras, config)
    _, moved, _ = optimize_gaussians(start, images, cameras, replace(config, with_poses=True))
    assert torch.equal(fixed.w2c, cameras.w2c)
    assert not torch.equal(moved.w2c, cameras.w2c) and moved.w2c.dtype == cameras.w2c.dtype
    R = moved.w2c[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-5, rtol=0)


def test_camera_extent_is_3dgs_radius(scene):
    cameras, _ = scene
    centers = torch.linalg.inv(cameras.w2c)[:, :3, 3]
    expected = 1.1 * float((centers - centers.mean(0)).norm(dim=-1).max())
    assert camera_extent(cameras) == pytest.approx(expected, rel=1e-9)
    assert camera_extent(cameras.select([0])) == 1.0


class FakeClock:
    """Seconds that pass only when a step renders: ``first`` for the first (kernel compilation), ``step`` after."""

    def __init__(self, monkeypatch, first: float, step: float) -> None:
        self.now, self.first, self.step, self.renders = 1000.0, first, step, 0
        real_render = optimize.render_gaussians

        def render(*args, **kwargs):
            self.now += self.first if self.renders == 0 else self.step
            self.renders += 1
            return real_render(*args, **kwargs)

        monkeypatch.setattr(optimize, "_clock", lambda: self.now)
        monkeypatch.setattr(optimize, "render_gaussians", render)


def test_the_schedule_is_in_steps_whatever_the_clock_says(scene, monkeypatch):
    cameras, images = scene
    start = _gaussians(150, 1, opacity_sh=False)
    config = replace(CLASSICAL, iterations=12, backend="cpu")
    assert CLASSICAL.budget_s is None and CLASSICAL.iterations == optimize.CLASSICAL_STEPS
    fast, _, _ = optimize_gaussians(start, images, cameras, config, torch.Generator().manual_seed(3))
    FakeClock(monkeypatch, first=500.0, step=100.0)  # a slow machine: no budget, so nothing may change
    slow, _, stats = optimize_gaussians(start, images, cameras, config, torch.Generator().manual_seed(3))
    assert (stats["steps_done"], stats["steps_planned"], stats["stopped_by_budget"]) == (12, 12, False)
    assert stats["seconds"] == 500.0 + 11 * 100.0
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(fast, name), getattr(slow, name)), name


@pytest.mark.parametrize("first, budget, steps_done", [
    (1.0, 10.5, 11),  # checked between steps: 11 s after step 11 >= 10.5, so no 12th step
    (1.0, 10.0, 10),  # reached exactly: stop
    (30.0, 10.0, 1),  # first-run compilation alone spends the budget: counted, and the run stops after it
])
def test_the_budget_is_a_limit(scene, monkeypatch, capsys, first, budget, steps_done):
    cameras, images = scene
    clock = FakeClock(monkeypatch, first=first, step=1.0)
    config = replace(CLASSICAL, iterations=40, budget_s=budget, backend="cpu")
    _, _, stats = optimize_gaussians(_gaussians(150, 1, opacity_sh=False), images, cameras, config)
    assert (stats["steps_done"], stats["steps_planned"], stats["stopped_by_budget"]) == (steps_done, 40, True)
    assert len(stats["loss_curve"]) == steps_done
    assert clock.renders == steps_done
    # Overshoot: at most 5 % plus one step (here the last step's length).
    last_step = first if steps_done == 1 else 1.0
    assert stats["seconds"] <= 1.05 * budget + last_step
    err = capsys.readouterr().err
    assert err.count(f"warning: stopped at step {steps_done} of 40: --budget-s {budget:g} reached") == 1


def test_progress_reports_steps_loss_psnr_and_gaussians(scene, capsys):
    cameras, images = scene
    config = replace(CLASSICAL, iterations=6, backend="cpu")
    _, _, stats = optimize_gaussians(_gaussians(150, 1, opacity_sh=False), images, cameras, config)
    lines = [line for line in capsys.readouterr().err.splitlines() if "optimising" in line]
    assert len(lines) == 1, lines  # piped: one closing line, not one per step
    assert "optimising: 6/6 steps in" in lines[0] and "warning" not in lines[0]
    loss = float(lines[0].split("loss ")[1].split(",")[0])
    assert loss == pytest.approx(stats["loss_curve"][-1], abs=1e-4)
    assert " dB on " in lines[0] and lines[0].endswith("150 Gaussians")


def test_zero_steps_return_the_input(scene):
    cameras, images = scene
    start = _gaussians(150, 1, opacity_sh=False)
    g, _, stats = optimize_gaussians(start, images, cameras, replace(CLASSICAL, iterations=0, backend="cpu"))
    assert (stats["steps_done"], stats["stopped_by_budget"]) == (0, False)
    assert torch.equal(g.means, start.means) and torch.equal(g.sh, start.sh)


@pytest.mark.parametrize("change", [{"iterations": -1}, {"budget_s": 0.0}, {"budget_s": -1.0}])
def test_bad_schedules_are_refused(scene, change):
    cameras, images = scene
    with pytest.raises(ValueError, match="iterations must be >= 0 and budget_s None or > 0"):
        optimize_gaussians(_gaussians(10, 1, opacity_sh=False), images, cameras, replace(CLASSICAL, **change))


def test_in_front_of_near_flags_only_points_a_camera_sees_too_close(scene):
    cameras, _ = scene
    c2w = invert_se3(cameras.w2c[:1].double())[0]
    forward, centre = c2w[:3, 2].float(), c2w[:3, 3].float()
    right = c2w[:3, 0].float()
    points = torch.stack([
        centre + 0.5 * forward,  # on the axis, nearer than the bound: flagged
        centre + 2.0 * forward,  # beyond the bound
        centre - 0.5 * forward,  # behind the camera
        centre + 0.5 * forward + 5.0 * right,  # near but outside the image
    ])
    near = torch.tensor([1.0] + [1e-3] * (VIEWS - 1))  # only the first camera has a bound that matters
    assert optimize.in_front_of_near(points, cameras, near).tolist() == [True, False, False, False]


def test_near_pruning_removes_a_floater_in_front_of_a_camera(scene):
    """A large opaque Gaussian just in front of camera 0: removed at the first pruning step, the rest kept."""
    cameras, images = scene
    start = _gaussians(150, 1, opacity_sh=False)
    c2w = invert_se3(cameras.w2c[:1].double())[0].float()
    means = torch.cat([start.means, (c2w[:3, 3] + 0.3 * c2w[:3, 2])[None]])
    g = replace(start.subset(torch.arange(151) % 150), means=means)  # row 150: a copy of row 0, moved
    config = replace(CLASSICAL, iterations=3, densify_every=0, prune_near_every=2, prune_at=())
    near = torch.full((VIEWS,), 1.0)
    out, _, stats = optimize_gaussians(g, images, cameras, config, near=near)
    assert stats["pruned_near"] == 1 and len(out) == len(g) - 1
    assert not optimize.in_front_of_near(out.means, cameras, near).any()
    _, _, stats = optimize_gaussians(g, images, cameras, config)  # no bounds given: nothing of the kind
    assert stats["pruned_near"] == 0
