"""Strict loading of the tiny DA3 fixture files, with exactly the documented key counts (README §5, §6.2)."""

from __future__ import annotations

import json

import pytest
import torch

from twoxplat.errors import BadInputError
from twoxplat.experts.checkpoints import load_into, read_state_dict, select_prefix
from twoxplat.experts.geometry.da3.model import DepthAnything3
from twoxplat.experts.geometry.da3.load import load_da3

ALIASES = sorted(f"head.scratch.output_conv2_aux.{i}.2.{p}" for i in (1, 2, 3) for p in ("weight", "bias"))


def test_twoxplat_tiny_pose_regressor_loads_strictly(conformance_dir):
    path = conformance_dir / "models/twoxplat_tiny/weights.safetensors"
    state = select_prefix(read_state_dict(path), "pose_regressor.")
    geometry = DepthAnything3("da3-tiny-g")
    report = load_into(geometry, state, source=path)
    assert sorted(report.loaded) == sorted(state) == sorted(geometry.state_dict())
    assert not (report.aliased or report.ignored or report.missing_allowed)
    # the same through the DA3 loader, which finds the prefix and infers the preset
    loaded, report = load_da3(path)
    assert loaded.cfg.ffn == "swiglu" and len(report.loaded) == len(state) and not report.ignored
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, state[k])


def test_da3_tiny_l_file_pruned(conformance_dir):
    path = conformance_dir / "models/da3_tiny_l_file/weights.safetensors"
    file_keys = read_state_dict(path).keys()
    geometry, report = load_da3(path, prune=True)
    assert geometry.model.head is None and geometry.model.cam_enc is None
    assert geometry.cfg.ffn == "mlp"
    # 0 missing; exactly 220 dropped keys, all head (156) or cam_enc (64); all 117 backbone + cam_dec used.
    assert not report.missing_allowed and not report.aliased
    assert len(report.ignored) == 220
    assert sum(k.startswith("head.") for k in report.ignored) == 156
    assert sum(k.startswith("cam_enc.") for k in report.ignored) == 64
    used = [k for k in file_keys if k.startswith(("model.backbone.", "model.cam_dec."))]
    assert len(used) == 117 and sorted("model." + k for k in report.loaded) == sorted(used)


def test_da3_tiny_l_file_full_network(conformance_dir):
    path = conformance_dir / "models/da3_tiny_l_file/weights.safetensors"
    official = json.loads((path.parent / "config.json").read_text())["official_load_report"]
    _, report = load_da3(path, "da3-tiny-l", prune=False)
    assert sorted("model." + k for k in report.aliased) == sorted(official["missing_keys"])
    assert report.ignored == official["unexpected_keys"] == []
    assert len(report.loaded) == 337


def test_da3_tiny_full_loads_with_only_the_aliases_missing(conformance_dir):
    path = conformance_dir / "models/da3_tiny_full/weights.safetensors"
    geometry, report = load_da3(path, prune=False)
    assert geometry.cfg.alt_start == 3 and geometry.cfg.global_blocks == (3, 5)
    assert sorted(report.aliased) == ALIASES
    assert not report.ignored and len(report.loaded) == 333
    net = geometry.model
    assert sum(p.numel() for p in net.parameters()) == 988_595
    # the aliases really are the loaded LayerNorm
    file_norm = read_state_dict(path)["model.head.scratch.output_conv2_aux.0.2.weight"]
    assert torch.equal(net.head.scratch.output_conv2_aux[3][2].weight, file_norm)


def test_wrong_prefix_is_reported_not_ignored(conformance_dir):
    # strict=False would hide this: the 2Xplat file loaded without stripping 'pose_regressor.'
    path = conformance_dir / "models/twoxplat_tiny/weights.safetensors"
    with pytest.raises(BadInputError, match="missing") as info:
        load_into(DepthAnything3("da3-tiny-g"), read_state_dict(path), source=path)
    assert str(path) in str(info.value)
