"""The MVP appearance expert with random weights: shapes, frames, loading, resolution changes, chunking."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from twoxplat.cameras import invert_se3, normalize_scene
from twoxplat.errors import BadInputError
from twoxplat.experts.appearance.mvp.decode import opacity_logits_per_target
from twoxplat.experts.appearance.mvp.model import MVP, MVP_2XPLAT, MVP_ORIGINAL, MVP_TINY
from twoxplat.experts.appearance.mvp.load import config_for_state, load_mvp
from twoxplat.experts.appearance.mvp.cost import estimate_peak_memory
from twoxplat.experts.appearance.mvp.run import predict_world_gaussians
from twoxplat.gaussians import Gaussians

V, H, W = 2, 32, 48


def rotation(axis, angle):
    axis = torch.nn.functional.normalize(torch.tensor(axis, dtype=torch.float64), dim=0)
    Kx = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def world_scene(views=V, height=H, width=W, seed=0):
    """Images in [0, 1], world c2w [V, 4, 4] (float64) looking roughly at the origin from ~5 units, pixel K."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(views, 3, height, width, generator=g)
    c2w = torch.eye(4, dtype=torch.float64).repeat(views, 1, 1)
    for i in range(views):
        c2w[i, :3, :3] = rotation([0.2, 1.0, 0.1 * i], 0.3 * i + 0.2)
        c2w[i, :3, 3] = torch.tensor([3.0 + i, -1.0, 2.0], dtype=torch.float64) + c2w[i, :3, :3] @ torch.tensor(
            [0.0, 0.0, -5.0], dtype=torch.float64
        )
    fxfycxcy = torch.tensor([[40.0, 42.0, width / 2 + 0.5, height / 2 - 1.0]]).repeat(views, 1)
    return images, c2w, fxfycxcy


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return MVP(MVP_TINY).eval()


def test_world_gaussians_one_per_pixel_on_the_input_rays(tiny):
    images, c2w, fxfycxcy = world_scene()
    g = predict_world_gaussians(tiny, images, c2w, fxfycxcy)
    assert isinstance(g, Gaussians)
    n = V * H * W
    assert len(g) == n and g.sh.shape == (n, 4, 3) and g.opacity_sh.shape == (n, 9)
    for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh, g.opacity_sh):
        assert torch.isfinite(t).all()
    world_scale = 1.0 / float(normalize_scene(c2w)[2].scale)  # normalised -> world length factor
    assert g.log_scales.max() <= MVP_TINY.gaussians.scale_max + math.log(world_scale) + 1e-4
    # Every Gaussian lies on the world ray of its pixel, in front of its camera: (v, row, col) order.
    centers = c2w[:, :3, 3].float().repeat_interleave(H * W, dim=0)
    offsets = g.means - centers
    w2c = invert_se3(c2w).float().repeat_interleave(H * W, dim=0)
    cam = (w2c[:, :3, :3] @ offsets[:, :, None])[:, :, 0]
    assert (cam[:, 2] > 0).all()
    u = (torch.arange(W) + 0.5).repeat(V * H)
    v = (torch.arange(H) + 0.5).repeat_interleave(W).repeat(V)
    f = fxfycxcy.repeat_interleave(H * W, dim=0)
    pix_u = f[:, 0] * cam[:, 0] / cam[:, 2] + f[:, 2]
    pix_v = f[:, 1] * cam[:, 1] / cam[:, 2] + f[:, 3]
    assert torch.allclose(pix_u, u, atol=2e-3) and torch.allclose(pix_v, v, atol=2e-3)


def test_world_frame_keeps_view_dependent_opacity(tiny):
    images, c2w, fxfycxcy = world_scene()
    world = predict_world_gaussians(tiny, images, c2w, fxfycxcy)
    c2w_norm, _, norm = normalize_scene(c2w)
    with torch.no_grad():
        out = tiny(images[None], c2w_norm[None].float(), fxfycxcy[None])
    target_world = torch.tensor([[[1.0, 2.0, -4.0], [6.0, -2.0, 0.5]]], dtype=torch.float64)
    frame_inv = torch.linalg.inv(norm.frame)
    target_norm = norm.scale * (target_world @ frame_inv[:3, :3].T + frame_inv[:3, 3])
    expected = out.gaussians.opacity_logits(target_norm.float())
    got = opacity_logits_per_target(world.means[None], world.opacity_sh[None], target_world.float())
    assert torch.allclose(got, expected, atol=1e-4)
    assert torch.allclose(world.opacity_logits, 0.28209479177387814 * world.opacity_sh[:, 0])


def test_deterministic_and_chunked_head_agrees(tiny):
    images, c2w, fxfycxcy = world_scene(views=4)
    c2w_norm = normalize_scene(c2w)[0].float()[None]
    with torch.no_grad():
        a = tiny(images[None], c2w_norm, fxfycxcy[None])
        b = tiny(images[None], c2w_norm, fxfycxcy[None])
        c = tiny(images[None], c2w_norm, fxfycxcy[None], dpt_chunk=1)
    assert torch.equal(a.raw, b.raw)
    assert torch.allclose(a.raw, c.raw, atol=1e-5, rtol=1e-5)  # conv kernels may differ by batch size


def test_resolution_change_rebuilds_the_prope_tables(tiny):
    fresh = MVP(replace(MVP_TINY, image_size=(48, 32)))
    fresh.load_state_dict(tiny.state_dict())
    images, c2w, fxfycxcy = world_scene(height=48, width=32)
    c2w_norm = normalize_scene(c2w)[0].float()[None]
    with torch.no_grad():
        a = tiny(images[None], c2w_norm, fxfycxcy[None])
        b = fresh(images[None], c2w_norm, fxfycxcy[None])
    assert (tiny.attention2.patches_x, tiny.attention2.patches_y) == (4, 6)
    assert (tiny.attention3.image_width, tiny.attention3.image_height) == (32, 48)
    assert torch.equal(a.raw, b.raw)
    assert "attention2.coeffs_x_0" not in tiny.state_dict()


def test_input_checks(tiny):
    images, c2w, fxfycxcy = world_scene(views=3)
    with pytest.raises(ValueError, match="group size"):
        tiny(images[None], c2w[None].float(), fxfycxcy[None])
    with pytest.raises(ValueError, match="divisible by 16"):
        tiny(torch.rand(1, 2, 3, 30, 48), c2w[None, :2].float(), fxfycxcy[None, :2])


def test_load_training_checkpoint_with_extras(tiny, tmp_path):
    state = dict(tiny.state_dict())
    ema = {**state, "pose_regressor.model.backbone.pretrained.cls_token": torch.zeros(1, 1, 8),
           "loss_computer.perceptual_loss_module.vgg.0.weight": torch.zeros(2, 3, 3, 3)}
    path = tmp_path / "ckpt_0000000000000001.pt"
    torch.save({"ema": ema, "fwdbwd_pass_step": 1}, path)
    model = load_mvp(str(path))
    assert model.config == MVP_TINY and not model.training
    for k, v in state.items():
        assert torch.equal(model.state_dict()[k], v), k


def test_mismatched_checkpoints_are_reported(tiny, tmp_path):
    state = dict(tiny.state_dict())
    state.pop("stage1.0.ln1.weight")
    state["stage9.0.ln1.weight"] = torch.zeros(3)
    state["gaussian_decoder.1.weight"] = torch.zeros(7, MVP_TINY.dpt_features)
    path = tmp_path / "broken.pt"
    torch.save({"ema": state}, path)
    with pytest.raises(BadInputError) as err:
        load_mvp(str(path), config=MVP_TINY)
    report = err.value.report
    assert report.missing == ["stage1.0.ln1.weight"]
    assert report.unexpected == ["stage9.0.ln1.weight"]
    assert [m[0] for m in report.mismatched] == ["gaussian_decoder.1.weight"]
    assert "broken.pt" in str(err.value)


def test_config_inference_from_weight_shapes():
    for config in (MVP_2XPLAT, MVP_ORIGINAL, MVP_TINY):
        with torch.device("meta"):
            state = MVP(config).state_dict()
        assert config_for_state(state) == config


def test_peak_memory_estimate_grows_with_views_and_shrinks_with_chunks():
    one = estimate_peak_memory(MVP_2XPLAT, 2, 224, 224)
    many = estimate_peak_memory(MVP_2XPLAT, 24, 224, 224)
    chunked = estimate_peak_memory(MVP_2XPLAT, 24, 224, 224, dpt_chunk=2)
    assert 239_554_048 * 4 < one < many and chunked < many
    with pytest.raises(ValueError):
        estimate_peak_memory(MVP_2XPLAT, 3, 224, 224)


def test_bf16_autocast_stays_close_to_float32(tiny):
    images, c2w, fxfycxcy = world_scene()
    c2w_norm = normalize_scene(c2w)[0].float()[None]
    with torch.no_grad():
        ref = tiny(images[None], c2w_norm, fxfycxcy[None])
        low = tiny(images[None], c2w_norm, fxfycxcy[None], autocast_dtype=torch.bfloat16)
    assert low.raw.dtype == torch.float32 and torch.isfinite(low.raw).all()
    assert (low.raw - ref.raw).abs().max() < 0.05 * ref.raw.abs().max()
    assert torch.equal(low.rays_d, ref.rays_d)  # rays are built outside autocast
