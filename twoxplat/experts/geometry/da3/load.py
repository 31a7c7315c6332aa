"""Loading DA3 weights from every published layout into :class:`~twoxplat.experts.geometry.da3.model.DA3Net`."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from twoxplat.errors import NotAvailableError, bad_input
from twoxplat.experts.checkpoints import LoadReport, load_into, read_config, read_state_dict, select_prefix
from twoxplat.experts.geometry.da3.model import PRESETS, DepthAnything3


#: Where each known layout keeps the DA3 network, tried in order: a 2Xplat checkpoint (TwoExpertModel),
#: an HF ``model.safetensors`` / the 2Xplat ``da3_*.safetensors``, a bare DA3Net state dict.
NETWORK_PREFIXES = ("pose_regressor.model.", "model.", "")
PRUNED_KEYS = ("head.*", "cam_enc.*")
GS_HEAD_KEYS = ("gs_head.*", "gs_adapter.*")  # giant's GS head: not implemented, always ignored
PUBLISHED = "DA3 weights: HF depth-anything/DA3-LARGE-1.1 or DA3-GIANT-1.1 (model.safetensors + config.json)"


def network_state(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """The DA3Net part of a checkpoint state dict (keys ``backbone.*``, ``cam_dec.*``, ...)."""
    for prefix in NETWORK_PREFIXES:
        if prefix + "backbone.pretrained.pos_embed" in state:
            return select_prefix(state, prefix)
    raise ValueError("no DA3 network in this checkpoint (no '*backbone.pretrained.pos_embed' key)")


def infer_preset(state: dict[str, Tensor]) -> str:
    """The preset whose architecture matches a DA3Net state dict (width, depth, FFN, first q/k-norm block,
    and the head widths when the head is present)."""
    C = state["backbone.pretrained.pos_embed"].shape[-1]
    depth = len({k.split(".")[3] for k in state if k.startswith("backbone.pretrained.blocks.")})
    ffn = "swiglu" if "backbone.pretrained.blocks.0.mlp.w12.weight" in state else "mlp"
    qk = [i for i in range(depth) if f"backbone.pretrained.blocks.{i}.attn.q_norm.weight" in state]
    found = [
        name for name, cfg in PRESETS.items()
        if (cfg.embed_dim, cfg.depth, cfg.ffn) == (C, depth, ffn) and qk[:1] == [cfg.alt_start]
        and ("head.scratch.layer1_rn.weight" not in state
             or tuple(state[f"head.projects.{j}.weight"].shape[0] for j in range(4)) == cfg.head_out_channels)
    ]
    if len(found) != 1:
        raise ValueError(f"the weights (width {C}, {depth} blocks, {ffn}) match {len(found)} DA3 presets")
    return found[0]


def load_da3(source: str | Path, preset: str | None = None, *, prune: bool = True, download: bool = False,
             ref_view_strategy: str = "middle", autocast_dtype: torch.dtype | None = None,
             ) -> tuple[DepthAnything3, LoadReport]:
    """Build a :class:`DepthAnything3` from a checkpoint and load it strictly.

    Args:
        source: HF folder or ``model.safetensors`` (keys ``model.*``, ``config.json`` names the preset),
            a 2Xplat ``.pt`` (keys ``pose_regressor.model.*`` under ``ema``), a bare DA3Net state dict, or a
            hub id in the local cache (see :func:`twoxplat.experts.checkpoints.resolve_checkpoint`).
        preset: overrides ``config.json`` / the preset inferred from the weights.
        prune: keep only backbone + cam_dec (2Xplat); the file's ``head.*``/``cam_enc.*`` are then ignored.
    Returns:
        the model in eval mode and the :class:`LoadReport` (module keys are relative to ``model.model``).
    """
    state = read_state_dict(source, download=download, hint=PUBLISHED, expert="geometry")
    try:
        net_state = network_state(state)
        preset = preset or read_config(source).get("model_name") or infer_preset(net_state)
    except ValueError as err:
        raise bad_input(source, str(err)) from err
    if preset not in PRESETS:
        raise NotAvailableError(f"{source}: DA3 model {preset!r} is not supported (any-view presets: "
                                f"{', '.join(PRESETS)})")
    with torch.device("meta"):  # no random init, no second copy of the weights: adopt the file's tensors
        geometry = DepthAnything3(preset, prune=prune, ref_view_strategy=ref_view_strategy,
                                  autocast_dtype=autocast_dtype)
    net_state = {k: v.float() if v.is_floating_point() else v for k, v in net_state.items()}
    ignore = GS_HEAD_KEYS + (PRUNED_KEYS if prune else ())
    report = load_into(geometry.model, net_state, ignore=ignore, source=source, assign=True)
    return geometry.eval(), report
