"""MVP state_dict names and shapes against the checkpoint manifests (built on the meta device)."""

from __future__ import annotations

import json

import pytest
import torch

from twoxplat.experts.appearance.mvp.model import MVP, MVP_2XPLAT, MVP_ORIGINAL
from twoxplat.experts.appearance.mvp.cost import count_parameters

POSE_PREFIX = "pose_regressor."


def manifest(conformance_dir, name):
    return json.loads((conformance_dir / "manifests" / f"{name}.json").read_text())


def meta_state(config):
    with torch.device("meta"):
        model = MVP(config)
    return {k: [*v.shape, str(v.dtype).removeprefix("torch.")] for k, v in model.state_dict().items()}


@pytest.mark.parametrize(
    "name,config", [("mvp_dl3dv_lr", MVP_2XPLAT), ("mvp", MVP_ORIGINAL)], ids=["mvp_dl3dv_lr", "mvp"]
)
def test_manifest_keys_shapes_order_and_count(conformance_dir, name, config):
    m = manifest(conformance_dir, name)
    state = meta_state(config)
    assert list(state) == list(m["tensors"])  # same names, in the official order
    assert state == m["tensors"]
    assert count_parameters(config) == m["param_count"]
    assert not set(m["non_persistent_buffers_excluded"]) & set(state)
    with torch.device("meta"):
        buffers = {k for k, _ in MVP(config).named_buffers()}
    assert buffers == set(m["non_persistent_buffers_excluded"])


@pytest.mark.parametrize("name", ["2xplat_dl3dv_lr", "2xplat_large_dl3dv_lr"])
def test_appearance_half_of_2xplat_checkpoints(conformance_dir, name):
    tensors = manifest(conformance_dir, name)["tensors"]
    appearance = {k: v for k, v in tensors.items() if not k.startswith(POSE_PREFIX)}
    assert appearance == meta_state(MVP_2XPLAT)


def test_parameter_count_mvp_dl3dv_lr():
    assert abs(count_parameters(MVP_2XPLAT) / 1e6 - 239.55) < 0.01
