"""MVP ray map and Gaussian decoding against `functions/raymap` and `functions/gaussian_decode`."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from twoxplat.experts.appearance.mvp.decode import GaussianHeadConfig, decode_gaussians, unpatchify
from twoxplat.experts.appearance.mvp.model import build_raymap
from twoxplat.sh import eval_sh


def load(conformance_dir, name):
    d = conformance_dir / "functions" / name
    config = json.loads((d / "config.json").read_text())
    return config, load_file(d / "inputs.safetensors"), load_file(d / "outputs.safetensors")


def test_raymap(conformance_dir, close):
    _, inputs, outputs = load(conformance_dir, "raymap")
    raymap, rays_o, rays_d = build_raymap(inputs["image"], inputs["c2w"], inputs["fxfycxcy"])
    close(raymap, outputs["raymap"])
    close(rays_o, outputs["rays_o_flat"])
    close(rays_d, outputs["rays_d_flat"])


@pytest.fixture(scope="module")
def decoded(conformance_dir):
    config, inputs, outputs = load(conformance_dir, "gaussian_decode")
    b, v, h, w = config["B"], config["V"], config["H"], config["W"]
    head = GaussianHeadConfig(
        sh_degree=config["sh_degree"], opacity_degree=config["opacity_degree"], max_dist=config["max_dist"],
        scale_bias=config["scale_bias"], scale_max=config["scale_max"], opacity_bias=config["opacity_bias_on_sh0"],
    )
    assert head.channels == config["channels"] == 31
    raw = unpatchify(inputs["raw_tokens"], b, v, h, w, config["patch_size"])
    image = torch.zeros(b, v, 3, h, w)
    _, rays_o, rays_d = build_raymap(image, inputs["i_c2w"], inputs["i_fxfycxcy"])
    return inputs, outputs, raw, rays_o, rays_d, decode_gaussians(raw, rays_o, rays_d, head)


def test_unpatchify_and_rays(decoded, close):
    _, outputs, raw, rays_o, rays_d, _ = decoded
    close(raw, outputs["gaussians_raw_per_pixel"])
    close(rays_o, outputs["rays_o"])
    close(rays_d, outputs["rays_d"])


def test_decoded_fields(decoded, close):
    _, outputs, _, _, _, g = decoded
    close(g.distance, outputs["distance"])
    close(g.means, outputs["xyz"])
    close(g.sh, outputs["sh_color"])
    close(g.log_scales, outputs["log_scale_clamped"])
    close(g.log_scales.exp(), outputs["scale"])
    close(g.quats, outputs["quat_raw"])
    close(torch.nn.functional.normalize(g.quats, dim=-1), outputs["quat_normalized"])
    close(g.opacity_sh[..., None], outputs["opacity_sh"])


def test_per_target_opacity_and_color(decoded, close):
    inputs, outputs, _, _, _, g = decoded
    centers = inputs["t_c2w"][..., :3, 3]
    logits = g.opacity_logits(centers)
    close(logits[..., None], outputs["opacity_logit_per_target"])
    close(torch.sigmoid(logits)[..., None], outputs["opacity_per_target"])
    # gsplat-style colour (renderer convention, not MVP code): max(SH(dir) + 0.5, 0) with dir = μ − C_target.
    dirs = g.means[:, None] - centers[:, :, None]
    color = (eval_sh(g.sh[:, None].expand(-1, centers.shape[1], -1, -1, -1), dirs) + 0.5).clamp_min(0.0)
    close(color, outputs["color_per_target_gsplat_style"])
