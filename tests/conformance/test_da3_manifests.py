"""DA3 state_dict names and shapes against the published-checkpoint manifests (modules built on ``meta``)."""

from __future__ import annotations

import json

import pytest
import torch

from twoxplat.experts.geometry.da3.model import DA3Net, DepthAnything3
from twoxplat.experts.geometry.da3.cost import parameter_count

# The three DualDPT aliases of the shared aux LayerNorm: in our state_dict, never in a file.
ALIASES = {f"head.scratch.output_conv2_aux.{i}.2.{p}" for i in (1, 2, 3) for p in ("weight", "bias")}


def manifest(conformance_dir, name: str) -> dict:
    return json.loads((conformance_dir / "manifests" / f"{name}.json").read_text())


def shapes(module: torch.nn.Module, prefix: str = "") -> dict[str, list]:
    return {prefix + k: [*v.shape, str(v.dtype).removeprefix("torch.")] for k, v in module.state_dict().items()}


def meta(factory):
    with torch.device("meta"):
        return factory()


@pytest.mark.parametrize("name,preset", [("da3_large", "da3-large"), ("da3_giant", "da3-giant")])
def test_upstream_file_layout(conformance_dir, name, preset):
    m = manifest(conformance_dir, name)
    ours = shapes(meta(lambda: DA3Net(preset)), "model.")
    assert set(m["keys_expected_by_2xplat_but_absent_from_file"]) == {"model." + k for k in ALIASES}
    for alias in m["keys_expected_by_2xplat_but_absent_from_file"]:
        ours.pop(alias)
    gs_head = {k: v for k, v in m["tensors"].items() if k.startswith("model.gs_head.")}
    theirs = {k: v for k, v in m["tensors"].items() if k not in gs_head}
    assert ours == theirs
    status = m["status_per_key"]
    pruned = shapes(meta(lambda: DA3Net(preset, prune=True)), "model.")
    assert {k for k, s in status.items() if s == "used"} == set(pruned)
    assert {k for k, s in status.items() if s == "loaded_then_pruned"} == set(theirs) - set(pruned)
    assert {k for k, s in status.items() if s == "unexpected_ignored"} == set(gs_head)
    # Our network lacks only the GS head (giant); the shared LayerNorm counts once.
    gs_params = sum(torch.Size(v[:-1]).numel() for v in gs_head.values())
    assert parameter_count(preset, with_head=True) + gs_params == m["param_count"]
    assert parameter_count(preset) == m["used_param_count"]


@pytest.mark.parametrize("name,preset", [("2xplat_dl3dv_lr", "da3-giant"), ("2xplat_large_dl3dv_lr", "da3-large")])
def test_twoxplat_pose_regressor_layout(conformance_dir, name, preset):
    m = manifest(conformance_dir, name)
    theirs = {k: v for k, v in m["tensors"].items() if k.startswith("pose_regressor.")}
    ours = shapes(meta(lambda: DepthAnything3(preset)), "pose_regressor.")
    assert ours == theirs


@pytest.mark.parametrize(
    "preset,millions", [("da3-small", 34.3), ("da3-base", 135.4), ("da3-large", 410.9), ("da3-giant", 1355.7 - 35.6)]
)
def test_preset_parameter_counts(preset, millions):
    # REFERENCE §3.2; its giant count includes the 35.6 M GS head, which we do not build.
    assert parameter_count(preset, with_head=True) / 1e6 == pytest.approx(millions, abs=0.1)


def test_small_preset_breakdown():
    net = meta(lambda: DA3Net("da3-small"))
    count = {name: sum(p.numel() for p in getattr(net, name).parameters()) / 1e6
             for name in ("backbone", "head", "cam_dec", "cam_enc")}
    assert count == pytest.approx({"backbone": 22.1, "head": 3.9, "cam_dec": 1.2, "cam_enc": 7.2}, abs=0.06)
