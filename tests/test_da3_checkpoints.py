"""Checkpoint reading and strict loading (twoxplat.experts.checkpoints) with DA3-layout files in tmp folders."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from twoxplat.errors import BadInputError, MissingWeightsError
from twoxplat.experts.checkpoints import (
    load_into,
    read_config,
    read_state_dict,
    resolve_checkpoint,
    select_prefix,
)
from twoxplat.experts.geometry.da3.model import DA3Net, DepthAnything3
from twoxplat.experts.geometry.da3.load import load_da3


@pytest.fixture(scope="module")
def tiny_full_state():
    """An upstream-layout state dict (``model.*``) of a random tiny full network, shared LayerNorm once."""
    torch.manual_seed(0)
    state = {"model." + k: v.clone() for k, v in DA3Net("da3-tiny-l").state_dict().items()}
    for i in (1, 2, 3):
        for p in ("weight", "bias"):
            del state[f"model.head.scratch.output_conv2_aux.{i}.2.{p}"]
    return state


def same_weights(module: torch.nn.Module, state: dict, prefix: str) -> bool:
    return all(torch.equal(v, state[prefix + k]) for k, v in module.state_dict().items() if prefix + k in state)


def test_hf_folder_with_config(tmp_path, tiny_full_state):
    save_file(tiny_full_state, tmp_path / "model.safetensors")
    (tmp_path / "config.json").write_text(json.dumps({"model_name": "da3-tiny-l"}))
    assert read_config(tmp_path) == read_config(tmp_path / "model.safetensors") == {"model_name": "da3-tiny-l"}
    geometry, report = load_da3(tmp_path)
    assert same_weights(geometry.model, tiny_full_state, "model.")
    assert len(report.loaded) == 117 and len(report.ignored) == 220
    full, report = load_da3(tmp_path / "model.safetensors", prune=False)
    assert len(report.aliased) == 6 and not report.ignored
    assert same_weights(full.model, tiny_full_state, "model.")


def test_loaded_model_is_fp32_on_cpu(tmp_path, tiny_full_state):
    save_file({k: v.bfloat16() for k, v in tiny_full_state.items()}, tmp_path / "half.safetensors")
    geometry, _ = load_da3(tmp_path / "half.safetensors", "da3-tiny-l", prune=False)
    tensors = list(geometry.parameters())
    assert all(t.device.type == "cpu" and t.dtype == torch.float32 and t.requires_grad for t in tensors)
    with torch.no_grad():
        assert torch.isfinite(geometry(torch.rand(1, 3, 3, 28, 42))["c2w"]).all()


def test_gs_head_keys_are_ignored(tmp_path, tiny_full_state):
    state = dict(tiny_full_state, **{"model.gs_head.scratch.output_conv1.weight": torch.zeros(2, 2)})
    save_file(state, tmp_path / "giant_like.safetensors")
    _, report = load_da3(tmp_path / "giant_like.safetensors", "da3-tiny-l", prune=False)
    assert report.ignored == ["gs_head.scratch.output_conv1.weight"]


def test_twoxplat_pt_with_ema(tmp_path, tiny_full_state):
    geometry = DepthAnything3("da3-tiny-l")
    ema = {"pose_regressor." + k: v for k, v in geometry.state_dict().items()}
    ema["stage1.0.attn.qkv.weight"] = torch.zeros(3, 3)  # appearance-expert keys are not the DA3 loader's
    torch.save({"ema": ema, "model": ema, "param_update_step": torch.tensor(3)}, tmp_path / "2xplat.pt")
    loaded, report = load_da3(tmp_path / "2xplat.pt")
    assert same_weights(loaded, ema, "pose_regressor.") and not report.ignored
    # a bare state dict (no "ema") is the dict itself
    torch.save(ema, tmp_path / "bare.pt")
    assert read_state_dict(tmp_path / "bare.pt").keys() == ema.keys()


def test_directory_picks_last_pt(tmp_path):
    for step in (100, 200):
        torch.save({"ema": {"x": torch.full((1,), float(step))}}, tmp_path / f"ckpt_{step:06d}.pt")
    assert resolve_checkpoint(tmp_path) == [tmp_path / "ckpt_000200.pt"]
    assert read_state_dict(tmp_path)["x"].item() == 200


def test_hub_id_from_local_cache_only(tmp_path, monkeypatch, tiny_full_state):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(MissingWeightsError, match="not in the local Hugging Face cache") as info:
        resolve_checkpoint("depth-anything/DA3-LARGE-1.1")
    assert "\n" not in str(info.value) and "huggingface-cli download depth-anything/DA3-LARGE-1.1" in str(info.value)
    repo = tmp_path / "hub" / "models--owner--tiny-da3"
    snapshot = repo / "snapshots" / "abc123"
    snapshot.mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("abc123")
    save_file(tiny_full_state, snapshot / "model.safetensors")
    (snapshot / "config.json").write_text(json.dumps({"model_name": "da3-tiny-l"}))
    assert resolve_checkpoint("owner/tiny-da3") == [snapshot / "model.safetensors"]
    geometry, _ = load_da3("owner/tiny-da3")
    assert same_weights(geometry.model, tiny_full_state, "model.")


def test_missing_file_names_the_file(tmp_path):
    path = tmp_path / "weights" / "da3_large.safetensors"
    with pytest.raises(MissingWeightsError) as info:
        load_da3(path)
    message = str(info.value)
    assert str(path) in message and "\n" not in message and "DA3-LARGE-1.1" in message
    with pytest.raises(MissingWeightsError, match="no model.safetensors"):
        read_state_dict(tmp_path)


def test_wrong_shape_key(tmp_path, tiny_full_state):
    state = dict(tiny_full_state)
    state["model.cam_dec.fc_t.weight"] = torch.zeros(3, 64)
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(BadInputError) as info:
        load_da3(tmp_path / "model.safetensors", "da3-tiny-l")
    message = str(info.value)
    assert "1 wrong-shape (cam_dec.fc_t.weight: file [3, 64] vs model [3, 128])" in message
    assert str(tmp_path / "model.safetensors") in message and "\n" not in message


def test_wrong_files(tmp_path):
    mvp_like = {"image_tokenizer.0.weight": torch.zeros(4, 4), "stage1.0.attn.qkv.weight": torch.zeros(4, 4)}
    save_file(mvp_like, tmp_path / "mvp.safetensors")
    with pytest.raises(BadInputError, match="no DA3 network"):
        load_da3(tmp_path / "mvp.safetensors")
    with pytest.raises(BadInputError, match=r"wrong checkpoint for this model\?.*2 unexpected"):
        load_into(DepthAnything3("da3-tiny-l"), mvp_like, source="mvp.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(BadInputError, match="not a readable .safetensors"):
        read_state_dict(tmp_path / "junk.safetensors")
    torch.save({"step": 3, "note": "no tensors"}, tmp_path / "meta.pt")
    with pytest.raises(BadInputError, match="expected a state dict"):
        read_state_dict(tmp_path / "meta.pt")
    torch.save(torch.nn.Linear(2, 2), tmp_path / "pickled_module.pt")  # needs full unpickling: refused
    with pytest.raises(BadInputError, match="weights_only=True"):
        read_state_dict(tmp_path / "pickled_module.pt")


def test_unknown_architecture(tmp_path):
    state = {"model.backbone.pretrained.pos_embed": torch.zeros(1, 1370, 48)}
    save_file(state, tmp_path / "odd.safetensors")
    with pytest.raises(BadInputError, match="match 0 DA3 presets"):
        load_da3(tmp_path / "odd.safetensors")


def test_select_prefix_and_patterns():
    state = {"a.x": torch.zeros(1), "a.y": torch.zeros(2), "b.x": torch.zeros(1)}
    assert list(select_prefix(state, "a.")) == ["x", "y"] and select_prefix(state, "") == state
    module = torch.nn.Linear(2, 3)
    weight = {"weight": torch.ones(3, 2)}
    with pytest.raises(BadInputError, match="1 missing"):
        load_into(module, weight)
    report = load_into(module, dict(weight, extra=torch.zeros(1)), ignore=("ex*",), allowed_missing=("bias",))
    assert report.loaded == ["weight"] and report.ignored == ["extra"] and report.missing_allowed == ["bias"]
    assert torch.equal(module.weight, torch.ones(3, 2))
