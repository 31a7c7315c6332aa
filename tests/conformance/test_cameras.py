"""Camera conventions against the official implementation's fixtures (raymap, scene normalisation)."""

from __future__ import annotations

import pytest
from safetensors.torch import load_file

from twoxplat.cameras import intrinsics_matrix, invert_se3, normalize_scene, pixel_rays


@pytest.fixture(scope="module")
def raymap(conformance_dir):
    d = conformance_dir / "functions" / "raymap"
    return load_file(d / "inputs.safetensors"), load_file(d / "outputs.safetensors")


@pytest.fixture(scope="module")
def scene_norm(conformance_dir):
    d = conformance_dir / "functions" / "scene_normalization"
    return load_file(d / "inputs.safetensors"), load_file(d / "outputs.safetensors")


def test_intrinsics_and_analytic_inverse(raymap, close):
    inputs, outputs = raymap
    close(intrinsics_matrix(inputs["fxfycxcy"]), outputs["Ks"])
    close(invert_se3(inputs["c2w"]), outputs["w2c"])


def test_pixel_center_rays(raymap, close):
    inputs, outputs = raymap
    B, V, _, H, W = inputs["image"].shape
    origins, dirs = pixel_rays(inputs["c2w"], intrinsics_matrix(inputs["fxfycxcy"]), H, W)
    close(dirs.reshape(B, V * H * W, 3), outputs["rays_d_flat"])
    close(origins.reshape(B, V * H * W, 3), outputs["rays_o_flat"])


@pytest.mark.parametrize("scene_scale,suffix", [(1.0, ""), (0.5, "_scene_scale_0p5")])
def test_scene_normalization(scene_norm, scene_scale, suffix, close):
    inputs, outputs = scene_norm
    inp, tgt, norm = normalize_scene(inputs["input_c2w"], inputs["target_c2w"], scene_scale)
    close(inp, outputs[f"input_c2w_norm{suffix}"])
    close(tgt, outputs[f"target_c2w_norm{suffix}"])
    if scene_scale == 1.0:
        close(norm.frame, outputs["avg_frame"])
        close(norm.scale, outputs["translation_scale"])
        close(inp, outputs["dataset_input_c2w_norm"])
        close(tgt, outputs["dataset_target_c2w_norm"])


def test_scene_normalization_unbatched_input_only(scene_norm, close):
    inputs, outputs = scene_norm
    inp, tgt, _ = normalize_scene(inputs["input_c2w"][0])
    assert tgt is None
    close(inp, outputs["input_only_unbatched"])
