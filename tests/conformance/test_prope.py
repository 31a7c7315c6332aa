"""PRoPE and RoPE-only frame attention against `functions/prope_attention` (all 6 cases)."""

from __future__ import annotations

import json

import pytest
from safetensors.torch import load_file

from twoxplat.experts.appearance.mvp.prope import PropeAttention, prope_qkv, rope_qk

CASES = [
    "prope_regs2_hd16",
    "prope_regs0_hd16",
    "prope_regs4_hd64",
    "gta_noK_regs2_hd16",
    "rope_frame_regs2_hd16",
    "rope_frame_regs0_hd16",
]


@pytest.fixture(scope="module")
def fixture(conformance_dir):
    d = conformance_dir / "functions" / "prope_attention"
    cases = json.loads((d / "config.json").read_text())["cases"]
    return cases, load_file(d / "inputs.safetensors"), load_file(d / "outputs.safetensors")


@pytest.mark.parametrize("name", CASES)
def test_prope_case(fixture, name, close):
    cases, inputs, outputs = fixture
    c = cases[name]
    module = PropeAttention(
        c["head_dim"], c["patches_x"], c["patches_y"], c["image_width"], c["image_height"], c["num_register_tokens"]
    )
    q, k, v = (inputs[f"{name}/{x}"] for x in "qkv")
    expected = {key.split("/", 1)[1]: t for key, t in outputs.items() if key.startswith(name + "/")}
    rope_only = name.startswith("rope_frame")
    suffix = "_single" if rope_only else ""
    produced = {
        f"buffer_coeffs_{a}{suffix}_{i}": getattr(module, f"coeffs_{a}{suffix}_{i}") for a in "xy" for i in "01"
    }
    if rope_only:
        produced["out"] = module(q, k, v)
        produced["q_transformed"], produced["k_transformed"] = rope_qk(q, k, module.tables(single=True))
    else:
        viewmats, Ks = inputs[f"{name}/viewmats_w2c"], inputs.get(f"{name}/Ks")
        assert (Ks is None) == (not c["with_Ks"])
        produced["out"] = module(q, k, v, viewmats, Ks)
        q_t, k_t, v_t, _ = prope_qkv(
            q, k, v, viewmats, Ks, module.tables(single=False), c["image_width"], c["image_height"]
        )
        produced.update(q_transformed=q_t, k_transformed=k_t, v_transformed=v_t)
    assert set(produced) == set(expected)
    for key, value in expected.items():
        close(produced[key], value)


def test_tables_are_not_persistent_and_follow_the_resolution(fixture, close):
    cases, _, outputs = fixture
    c = cases["prope_regs2_hd16"]
    module = PropeAttention(c["head_dim"], 2, 2, 16, 16, c["num_register_tokens"])
    assert module.state_dict() == {}
    module.set_resolution(c["patches_x"], c["patches_y"], c["image_width"], c["image_height"])
    close(module.coeffs_y_1, outputs["prope_regs2_hd16/buffer_coeffs_y_1"])
    assert module.coeffs_x_single_0.shape == (1, 1, 2 + 12, c["head_dim"] // 4)
