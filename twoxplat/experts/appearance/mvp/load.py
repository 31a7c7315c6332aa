"""Loading MVP weights (the published MVP and 2Xplat checkpoints) into
:class:`~twoxplat.experts.appearance.mvp.model.MVP`."""

from __future__ import annotations

import torch
from torch import Tensor

from twoxplat.experts.appearance.mvp.model import MVP, MVP_2XPLAT, MVP_PRESETS, RAYMAP_CHANNELS, MVPConfig
from twoxplat.experts.checkpoints import LoadReport, load_into, read_state_dict


#: Keys of the geometry expert inside a 2Xplat checkpoint (``TwoExpertModel.pose_regressor``).
POSE_REGRESSOR_PREFIX = "pose_regressor."
#: Training-EMA extras that an unstripped ``ema`` may hold (the VGG perceptual loss); ignored on load.
TRAINING_EXTRAS = ("loss_computer.*",)
WEIGHTS_HINT = (
    "mvp_dl3dv_lr.pt / 2xplat_dl3dv_lr.pt / 2xplat_large_dl3dv_lr.pt are published on Hugging Face "
    "HwasikJeong/2Xplat, the original mvp.pt on Gynjn/MVP"
)


def appearance_state_dict(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """The MVP part of an MVP or 2Xplat state dict: every key not under ``pose_regressor.`` (keys unchanged)."""
    return {k: v for k, v in state.items() if not k.startswith(POSE_REGRESSOR_PREFIX)}


def load_mvp_state(model: MVP, state: dict[str, Tensor], source: str | None = None) -> LoadReport:
    """Strictly load an MVP / 2Xplat state dict into ``model``.

    ``pose_regressor.*`` (the geometry expert) is left out and ``loss_computer.*`` ignored; any other missing,
    unexpected or wrong-shape key raises :class:`~twoxplat.errors.BadInputError` listing them.
    """
    return load_into(model, appearance_state_dict(state), ignore=TRAINING_EXTRAS, source=source)


def config_for_state(state: dict[str, Tensor]) -> MVPConfig:
    """The preset whose parameter shapes equal those of ``state`` (``pose_regressor.*`` and extras aside).

    The group size is not visible in the weights: patch 4 means the 2Xplat expert (group 2), patch 8 the
    original MVP (group 4). Without an exact match, the preset with the same patch size (else 2Xplat's) is
    returned and loading reports the differences.
    """
    shapes = {k: tuple(v.shape) for k, v in appearance_state_dict(state).items() if not k.startswith("loss_computer.")}
    tokenizer = shapes.get("image_tokenizer.1.weight", (0, 0))
    same_patch = [c for c in MVP_PRESETS.values() if tokenizer[1] == RAYMAP_CHANNELS * c.patch_size**2]
    for config in same_patch:
        if tokenizer[0] != config.dims[0]:
            continue
        with torch.device("meta"):
            expected = {k: tuple(v.shape) for k, v in MVP(config).state_dict().items()}
        if expected == shapes:
            return config
    return same_patch[0] if same_patch else MVP_2XPLAT


def load_mvp(source: str, config: MVPConfig | None = None, device: torch.device | str = "cpu") -> MVP:
    """An MVP network in eval mode with the weights of ``source``.

    ``source`` is a ``.pt`` training checkpoint (its ``"ema"`` entry; ``mvp_dl3dv_lr.pt``, ``mvp.pt``, or the
    appearance half of ``2xplat_*.pt``), a ``.safetensors`` state dict, a folder or a cached hub id
    (:func:`twoxplat.experts.checkpoints.read_state_dict`). ``config`` defaults to :func:`config_for_state`.
    """
    state = read_state_dict(source, hint=WEIGHTS_HINT, expert="appearance")
    model = MVP(config or config_for_state(state))
    load_mvp_state(model, state, source=str(source))
    return model.to(device).eval()
