"""EPA core (twoxplat.experts.refinement.epa): parametrisations, defaults, final renders, and recovery of a perturbed camera
on a scene whose Gaussians are known exactly (the target image is their render from the true camera)."""

from __future__ import annotations

import pytest
import torch

from twoxplat.cameras import (
    Cameras,
    first_camera_normalization,
    invert_se3,
    look_at_c2w,
    scene_normalization,
    se3_exp,
    skew,
)
from twoxplat.gaussians import Gaussians
from twoxplat.experts.refinement.epa import (
    EPAConfig,
    align_cameras,
    gaussian_renderer,
    optimize_poses,
    perturb_left,
    pose_change,
    quat_center_from_w2c,
    w2c_from_quat_center,
)
from twoxplat.render.scene import render_gaussians

F64 = torch.float64
#: ~4 degrees and 0.09 scene units (3.5 % of the 2.6-unit camera distance) off the true pose.
PERTURBATION = torch.tensor([[0.06, -0.05, 0.05, 0.05, -0.04, 0.03]], dtype=F64)


def make_scene(n: int = 200, views: int = 4, width: int = 32, height: int = 24, seed: int = 0):
    """A random Gaussian cloud in [-1.2, 1.2]x[-0.9, 0.9]x[-1, 1] seen by ``views`` cameras on an arc at distance
    2.6, with view-dependent opacity and SH-1 colour. Returns (gaussians, cameras, exact renders [V, 3, H, W])."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) * 2 - 1) * torch.tensor([1.2, 0.9, 1.0])
    opacity_sh = torch.randn(n, 9, generator=g) * 0.5
    opacity_sh[:, 0] += 5.0
    gaussians = Gaussians(
        means=means, quats=torch.randn(n, 4, generator=g),
        log_scales=torch.full((n, 3), -2.0) + 0.3 * torch.randn(n, 3, generator=g),
        opacity_logits=torch.full((n,), 2.0), sh=torch.randn(n, 4, 3, generator=g) * 0.6, opacity_sh=opacity_sh,
        metadata={"context_views": [f"{i:02d}.png" for i in range(views) if i != 1]},
    )
    ang = torch.linspace(-0.5, 0.5, views, dtype=F64)
    eye = torch.stack([2.6 * torch.sin(ang), torch.full((views,), -0.4, dtype=F64), -2.6 * torch.cos(ang)], -1)
    c2w = look_at_c2w(eye, torch.zeros(views, 3, dtype=F64), torch.tensor([0.0, -1.0, 0.0], dtype=F64))
    f = 0.55 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=F64).expand(views, 3, 3).clone()
    cameras = Cameras([f"{i:02d}.png" for i in range(views)], invert_se3(c2w), K,
                      torch.full((views,), width), torch.full((views,), height))
    images = render_gaussians(gaussians, cameras, render_mode="RGB", backend="cpu")["rgb"].permute(0, 3, 1, 2)
    return gaussians, cameras, images


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def test_se3_exp_matches_the_matrix_exponential_and_is_smooth_at_zero():
    for tau in (torch.tensor([0.1, 0.2, -0.3, 0.3, -0.2, 0.5], dtype=F64),
                torch.tensor([0.1, 0.2, -0.3, 1e-4, -2e-4, 5e-4], dtype=F64)):
        M = torch.zeros(4, 4, dtype=F64)
        M[:3, :3], M[:3, 3] = skew(tau[3:]), tau[:3]
        torch.testing.assert_close(se3_exp(tau), torch.linalg.matrix_exp(M), atol=1e-12, rtol=0)
    zero = torch.zeros(6, dtype=F64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lambda t: se3_exp(t)[:3].reshape(-1), zero)
    assert torch.isfinite(jac).all()
    # d/d rho of the translation column is the identity at 0; d/d theta of R is the skew generator.
    torch.testing.assert_close(jac.reshape(3, 4, 6)[:, 3, :3], torch.eye(3, dtype=F64))
    torch.testing.assert_close(jac.reshape(3, 4, 6)[:, :3, 3 + 2], skew(torch.tensor([0.0, 0, 1], dtype=F64)))


def test_parametrisations_round_trip(scene):
    _, cameras, _ = scene
    q, center = quat_center_from_w2c(cameras.w2c)
    assert q.shape == (4, 4) and (q[:, 3] >= 0).all()
    torch.testing.assert_close(center, cameras.centers)
    torch.testing.assert_close(w2c_from_quat_center(3.0 * q, center), cameras.w2c)  # any quaternion norm
    torch.testing.assert_close(perturb_left(cameras.w2c, torch.zeros(4, 6, dtype=F64)), cameras.w2c)


def test_first_camera_normalization_is_yonosplat_max_pairwise_d(scene):
    _, cameras, _ = scene
    norm = first_camera_normalization(cameras.c2w)
    out = norm.apply(cameras.c2w)
    torch.testing.assert_close(out[0], torch.eye(4, dtype=F64))
    centers = out[:, :3, 3]
    assert torch.cdist(centers, centers).max() == pytest.approx(1.0)
    torch.testing.assert_close(norm.invert(out), cameras.c2w)


def test_defaults_are_the_official_ones():
    a = EPAConfig().resolved()
    assert (a.variant, a.iterations, a.lr, a.loss, a.lpips_weight) == ("2xplat", 100, 1e-4, "mse", 0.0)
    b = EPAConfig(variant="yonosplat").resolved()
    assert (b.iterations, b.lr, b.loss, b.lpips_weight) == (100, 5e-3, "mse+lpips", 0.05)
    record = EPAConfig(variant="yonosplat").record()
    assert record["intrinsics"] == "fixed" and "se(3)" in record["parametrisation"]
    with pytest.raises(ValueError):
        EPAConfig(variant="nope").resolved()


def test_renderer_reevaluates_view_dependent_opacity(scene):
    gaussians, cameras, images = scene
    render = gaussian_renderer(gaussians, cameras.K, [(32, 24)] * 4, backend="cpu")
    out = render(cameras.w2c.float())
    torch.testing.assert_close(torch.stack(out), images)
    static = render_gaussians(Gaussians(**{**gaussians.__dict__, "opacity_sh": None}), cameras, render_mode="RGB",
                              backend="cpu")["rgb"].permute(0, 3, 1, 2)
    assert (static - images).abs().max() > 1e-3  # the renders do depend on the per-view opacity


def _perturbed_target(cameras: Cameras) -> tuple[Cameras, Cameras]:
    target = cameras.select([1])
    return target, Cameras(target.names, se3_exp(PERTURBATION) @ target.w2c, target.K, target.width, target.height)


@pytest.mark.parametrize("variant,iterations,lr", [("2xplat", 100, 2e-3), ("yonosplat", 60, None)])
def test_epa_recovers_a_perturbed_camera(scene, variant, iterations, lr):
    """Start ~4 deg / 3.5 % of the camera distance off; the official lr 1e-4 of the 2xplat variant moves at most
    ~1 deg in 100 steps, so that variant runs with a larger lr here (the yonosplat variant uses its default)."""
    gaussians, cameras, images = scene
    target, start = _perturbed_target(cameras)
    rot0, dist0 = pose_change(target.w2c, start.w2c)
    assert rot0.item() > 3.5 and dist0.item() > 0.08
    norm = (scene_normalization if variant == "2xplat" else first_camera_normalization)(cameras.select([0, 2, 3]).c2w)
    config = EPAConfig(variant=variant, iterations=iterations, lr=lr, loss="mse")
    aligned, result = align_cameras(gaussians, start, [images[1]], config, normalization=norm, backend="cpu")
    rot, dist = pose_change(target.w2c, aligned.w2c)
    assert rot.item() < 1.0 and dist.item() < 0.03, (rot, dist)
    assert result.losses[-1] < 0.01 * result.losses[0]
    torch.testing.assert_close(aligned.K, start.K)  # intrinsics stay fixed
    # The returned renders come from the final poses (re-rendered after the last step).
    final = gaussian_renderer(gaussians, start.K, [(32, 24)], norm, backend="cpu")(result.w2c)
    torch.testing.assert_close(result.renders[0], final[0])
    assert result.losses[-1] == pytest.approx(float((final[0] - images[1]).square().mean()), rel=1e-5)


def test_optimize_poses_zero_iterations_is_the_initial_render(scene):
    gaussians, cameras, images = scene
    render = gaussian_renderer(gaussians, cameras.K[:2], [(32, 24)] * 2, backend="cpu")
    result = optimize_poses(render, cameras.w2c[:2].float(), list(images[:2]), EPAConfig(iterations=0))
    torch.testing.assert_close(result.w2c.double(), cameras.w2c[:2], atol=1e-6, rtol=0)
    assert result.losses[0] < 1e-10 and len(result.losses) == 1
    with pytest.raises(ValueError, match="perceptual"):
        optimize_poses(render, cameras.w2c[:2].float(), list(images[:2]),
                       EPAConfig(variant="yonosplat", iterations=1))


def test_epa_is_deterministic(scene):
    gaussians, cameras, images = scene
    _, start = _perturbed_target(cameras)
    runs = [align_cameras(gaussians, start, [images[1]], EPAConfig(variant=v, iterations=5, loss="mse"),
                          backend="cpu")[1] for v in ("2xplat", "2xplat", "yonosplat", "yonosplat")]
    assert torch.equal(runs[0].w2c, runs[1].w2c) and runs[0].losses == runs[1].losses
    assert torch.equal(runs[2].w2c, runs[3].w2c) and runs[2].losses == runs[3].losses
    assert not torch.equal(runs[0].w2c, runs[2].w2c)


def test_yonosplat_loss_adds_the_weighted_perceptual_term(scene):
    """MSE + 0.05 LPIPS with an LPIPS-VGG network (random weights here: the term, not its calibration, is tested)."""
    from twoxplat.metrics.lpips import LPIPSVGG

    gaussians, cameras, images = scene
    _, start = _perturbed_target(cameras)
    torch.manual_seed(0)
    lpips = LPIPSVGG()
    with torch.no_grad():
        for lin in lpips.lins:  # non-negative heads, as in the published weights
            lin.weight.abs_()
    render = gaussian_renderer(gaussians, start.K, [(32, 24)], backend="cpu")
    result = optimize_poses(render, start.w2c.float(), [images[1]], EPAConfig(variant="yonosplat", iterations=2),
                            lpips)
    first = render(start.w2c.float())[0].detach()
    mse = float((first - images[1]).square().mean())
    expected = mse + 0.05 * float(lpips(first[None], images[1][None])[0])
    assert result.losses[0] == pytest.approx(expected, rel=1e-5) and expected > mse
