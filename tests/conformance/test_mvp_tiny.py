"""The tiny MVP of `models/twoxplat_tiny` against the official intermediates and outputs.

Model tolerance of conformance/README.md §6: |a - b| <= 1e-4 + 1e-4 |b|.
"""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from twoxplat.cameras import intrinsics_matrix, invert_se3
from twoxplat.experts.appearance.mvp.model import MVP, MVP_TINY, build_raymap
from twoxplat.experts.appearance.mvp.load import appearance_state_dict, load_mvp_state


def close(a, b, rtol=1e-4, atol=1e-4):
    a = a.reshape(b.shape)
    assert torch.all((a - b).abs() <= atol + rtol * b.abs()), (a - b).abs().max()


@pytest.fixture(scope="module")
def tiny_dir(conformance_dir):
    return conformance_dir / "models" / "twoxplat_tiny"


@pytest.fixture(scope="module")
def tiny_state(tiny_dir):
    return load_file(tiny_dir / "weights.safetensors")


@pytest.fixture(scope="module")
def tiny_mvp(tiny_state):
    model = MVP(MVP_TINY).eval()
    report = load_mvp_state(model, tiny_state)
    assert report.ok, report
    return model


def test_tiny_config_matches_fixture(tiny_dir):
    hp = json.loads((tiny_dir / "config.json").read_text())["hyperparameters"]
    c = MVP_TINY
    assert list(c.dims) == [hp["dim1"], hp["dim2"], hp["dim3"]]
    assert list(c.depths) == hp["stage_blocks"]
    assert (c.head_dim, c.patch_size, c.group_size, c.num_registers) == (
        hp["head_dim"], hp["patch_size"], hp["group_size"], hp["num_register_tokens"]
    )
    assert c.dpt_features == hp["dpt"]["features"] and c.gaussians.channels == hp["gaussian_channels"]


def test_strict_load_of_the_mvp_part(tiny_state):
    appearance = appearance_state_dict(tiny_state)
    assert len(appearance) == len(MVP(MVP_TINY).state_dict())
    strict = MVP(MVP_TINY)
    strict.load_state_dict(appearance, strict=True)
    report = load_mvp_state(MVP(MVP_TINY), tiny_state)
    assert report.ok and not report.missing and not report.unexpected and not report.mismatched


def capture_intermediates(model: MVP) -> tuple[dict, list]:
    """Forward hooks that record the tensors the fixture stores, under the fixture's names."""
    captured, handles = {}, []

    def hook(module, name, use_input=False):
        def record(_, inputs, output):
            captured[name] = (inputs[0] if use_input else output).detach().clone()

        handles.append(module.register_forward_hook(record))

    hook(model.image_tokenizer, "tokenizer_out")
    for s in (1, 2, 3):
        for i, block in enumerate(getattr(model, f"stage{s}")):
            hook(block, f"stage{s}/block{i}_in", use_input=True)
            hook(block, f"stage{s}/block{i}_out")
    for i in (1, 2):
        hook(getattr(model, f"merge_block{i}"), f"merge{i}_out")
        hook(getattr(model, f"resize_block{i}"), f"resize{i}_out")
    scratch = model.dpt_head.scratch
    for i in (1, 2, 3):
        hook(getattr(scratch, f"layer{i}_rn"), f"dpt/layer{i}_in_with_pos", use_input=True)
        hook(getattr(scratch, f"layer{i}_rn"), f"dpt/layer{i}_rn_out")
        hook(getattr(scratch, f"refinenet{i}"), f"dpt/refinenet{i}_out")
    hook(scratch.output_conv1, "dpt/output_conv1_out")
    hook(model.dpt_head, "dpt_out")
    hook(model.gaussian_decoder, "head_raw")
    return captured, handles


@pytest.fixture(scope="module")
def appearance_run(tiny_dir, tiny_mvp):
    d = tiny_dir / "appearance_gt_cams_32x48"
    inputs, outputs = load_file(d / "inputs.safetensors"), load_file(d / "outputs.safetensors")
    captured, handles = capture_intermediates(tiny_mvp)
    try:
        with torch.no_grad():
            out = tiny_mvp(inputs["image"], inputs["i_c2w"], inputs["i_fxfycxcy"])
    finally:
        for h in handles:
            h.remove()
    return inputs, outputs, captured, out


def test_every_appearance_output_is_produced(appearance_run):
    inputs, outputs, captured, out = appearance_run
    b, v = inputs["image"].shape[:2]
    r, g = MVP_TINY.num_registers, MVP_TINY.group_size
    produced = dict(captured)
    for s in (1, 2, 3):
        last = captured[f"stage{s}/block{MVP_TINY.depths[s - 1] - 1}_out"]
        produced[f"s{s}_patch_tokens"] = last.reshape(b * v, -1, last.shape[-1])[:, r:]
    produced["stage1_to_stage2_tokens"] = captured["stage2/block0_in"].reshape(b * v // g, -1, MVP_TINY.dims[1])
    produced["stage2_to_stage3_tokens"] = captured["stage3/block0_in"].reshape(b, -1, MVP_TINY.dims[2])
    produced["raymap"] = build_raymap(inputs["image"], inputs["i_c2w"], inputs["i_fxfycxcy"])[0]
    produced["Ks"] = intrinsics_matrix(inputs["i_fxfycxcy"])
    produced["i_w2c"] = invert_se3(inputs["i_c2w"])
    gs = out.gaussians
    produced.update(
        gaussians_raw_per_pixel=out.raw, xyz=gs.means, sh_color=gs.sh, log_scale_clamped=gs.log_scales,
        quat_raw=gs.quats, opacity_sh=gs.opacity_sh[..., None],
        opacity_logit_per_target=gs.opacity_logits(inputs["t_c2w"][..., :3, 3])[..., None],
    )
    assert set(outputs) <= set(produced), set(outputs) - set(produced)
    failures = []
    for name, expected in outputs.items():
        got = produced[name]
        assert got.numel() == expected.numel(), name
        if not torch.all((got.reshape(expected.shape) - expected).abs() <= 1e-4 + 1e-4 * expected.abs()):
            failures.append((name, float((got.reshape(expected.shape) - expected).abs().max())))
    assert not failures, failures


def test_shapes_follow_the_fixture_layouts(appearance_run):
    _, outputs, captured, _ = appearance_run
    for name in ("stage1/block0_in", "stage2/block0_in", "stage2/block1_in", "stage3/block1_in", "merge1_out",
                 "resize2_out", "dpt/refinenet3_out", "dpt_out", "tokenizer_out"):
        assert captured[name].shape == outputs[name].shape, name


def _close_gaussians(gs, outputs, target_c2w):
    """The decoded Gaussians against the e2e fixture's outputs (opacity seen from each target centre)."""
    close(gs.means, outputs["xyz"])
    close(gs.sh, outputs["sh_color"])
    close(gs.log_scales, outputs["log_scale_clamped"])
    close(gs.quats, outputs["quat_raw"])
    close(gs.opacity_sh[..., None], outputs["opacity_sh"])
    close(gs.opacity_logits(target_c2w[..., :3, 3])[..., None], outputs["opacity_logit_per_target"])


def test_e2e_appearance_part_from_predicted_cameras(tiny_dir, tiny_mvp):
    d = tiny_dir / "e2e_pred_cams_112"
    inputs, outputs = load_file(d / "inputs.safetensors"), load_file(d / "outputs.safetensors")
    c2w, fxfycxcy = outputs["pred_i_c2w"], outputs["pred_i_fxfycxcy"]
    with torch.no_grad():
        out = tiny_mvp(inputs["input_image"], c2w, fxfycxcy)  # rebuilds the PRoPE tables for 112²
    assert (tiny_mvp.attention2.patches_x, tiny_mvp.attention3.patches_y) == (14, 7)
    close(build_raymap(inputs["input_image"], c2w, fxfycxcy)[0], outputs["raymap"])
    close(intrinsics_matrix(fxfycxcy), outputs["Ks"])
    close(invert_se3(c2w), outputs["i_w2c"])
    _close_gaussians(out.gaussians, outputs, outputs["pred_t_c2w"])


def test_e2e_full_pipeline_with_the_geometry_expert(tiny_dir, tiny_mvp):
    from twoxplat.experts.geometry.da3.load import load_da3
    from twoxplat.experts.geometry.da3.normalize import run_da3_and_normalize

    d = tiny_dir / "e2e_pred_cams_112"
    inputs, outputs = load_file(d / "inputs.safetensors"), load_file(d / "outputs.safetensors")
    geometry, report = load_da3(tiny_dir / "weights.safetensors", preset="da3-tiny-g")
    assert report.ok
    with torch.no_grad():
        cams = run_da3_and_normalize(geometry, inputs["input_image"], inputs["target_image"])
        out = tiny_mvp(inputs["input_image"], cams["input_c2w"], cams["input_fxfycxcy"])
    close(cams["input_c2w"], outputs["pred_i_c2w"])
    close(cams["input_fxfycxcy"], outputs["pred_i_fxfycxcy"])
    close(cams["target_c2w"], outputs["pred_t_c2w"])
    close(cams["target_fxfycxcy"], outputs["pred_t_fxfycxcy"])
    _close_gaussians(out.gaussians, outputs, cams["target_c2w"])
