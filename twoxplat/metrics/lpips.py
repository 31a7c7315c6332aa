"""LPIPS v0.1 with the VGG16 backbone, in plain torch (no torchvision, no ``lpips`` package).

The network is the published one: torchvision's VGG16 ``features`` (ImageNet weights ``vgg16-397923af.pth``),
tapped after relu1_2, relu2_2, relu3_3, relu4_3 and relu5_3, each tap unit-normalised over channels, the squared
difference weighted by the LPIPS v0.1 linear heads (``vgg.pth``: ``lin0..lin4.model.1.weight``, ``[1, C, 1, 1]``),
averaged over pixels and summed over taps.

Weights are never downloaded. :func:`load_lpips_vgg` looks for them in documented places and raises
:class:`MissingWeightsError` with the reason when they are absent; callers then report LPIPS as unavailable
rather than substituting another number.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from twoxplat.errors import MissingWeightsError, bad_input

VGG16_FILE = "vgg16-397923af.pth"
HEADS_FILE = "vgg.pth"
ENV_VGG16 = "TWOXPLAT_VGG16_WEIGHTS"
ENV_HEADS = "TWOXPLAT_LPIPS_WEIGHTS"

# VGG16 `features`: (conv index in torchvision's Sequential, in, out); "M" = 2x2 max pool.
_VGG16_LAYOUT: list = [
    (0, 3, 64), (2, 64, 64), "M",
    (5, 64, 128), (7, 128, 128), "M",
    (10, 128, 256), (12, 256, 256), (14, 256, 256), "M",
    (17, 256, 512), (19, 512, 512), (21, 512, 512), "M",
    (24, 512, 512), (26, 512, 512), (28, 512, 512),
]
# The last conv of each block; LPIPS taps the ReLU after it.
_TAP_CONVS = (2, 7, 14, 21, 28)
TAP_CHANNELS = (64, 128, 256, 512, 512)
# LPIPS input scaling, applied to images in [-1, 1].
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


class VGG16Features(nn.Module):
    """VGG16 convolutional trunk with torchvision's ``features.{i}.weight/bias`` key names."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.ModuleDict()
        for layer in _VGG16_LAYOUT:
            if layer != "M":
                idx, cin, cout = layer
                self.features[str(idx)] = nn.Conv2d(cin, cout, 3, padding=1)

    def forward(self, x: Tensor) -> list[Tensor]:
        """``[B, 3, H, W]`` (ImageNet-scaled) -> the five ReLU taps ``[B, C_k, H/2^k, W/2^k]``."""
        taps = []
        for layer in _VGG16_LAYOUT:
            if layer == "M":
                x = F.max_pool2d(x, 2, 2)
                continue
            idx = layer[0]
            x = F.relu(self.features[str(idx)](x))
            if idx in _TAP_CONVS:
                taps.append(x)
        return taps


class LPIPSVGG(nn.Module):
    """LPIPS v0.1 (VGG): ``forward(pred, gt)`` on ``[B, 3, H, W]`` images in ``[0, 1]`` -> distances ``[B]``."""

    def __init__(self) -> None:
        super().__init__()
        self.net = VGG16Features()
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, 1, bias=False) for c in TAP_CHANNELS)
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()
        #: (backbone file, heads file) once real weights are loaded.
        self.weight_files: tuple[Path, Path] | None = None

    def _taps(self, img: Tensor) -> list[Tensor]:
        x = (2.0 * img - 1.0 - self.shift) / self.scale
        return [f / (f.square().sum(dim=1, keepdim=True).sqrt() + 1e-10) for f in self.net(x)]

    def forward(self, pred: Tensor, gt: Tensor) -> Tensor:
        total = 0.0
        for lin, a, b in zip(self.lins, self._taps(pred), self._taps(gt)):
            total = total + lin((a - b).square()).mean(dim=(-2, -1))
        return total[:, 0]

    def load_weights(self, vgg16: dict[str, Tensor], heads: dict[str, Tensor], vgg16_path: Path, heads_path: Path):
        """Load torchvision VGG16 ``features.*`` (other keys, e.g. the classifier, ignored) and the v0.1 heads."""
        wanted = set(self.net.state_dict())
        trunk = {k: v for k, v in vgg16.items() if k.startswith("features.")}
        if set(trunk) != wanted:
            missing = sorted(wanted - set(trunk))[:3]
            raise bad_input(vgg16_path, f"not a torchvision VGG16 state dict (missing {missing or 'nothing'}, "
                            f"unexpected {sorted(set(trunk) - wanted)[:3] or 'nothing'})")
        lin_keys = {f"lin{i}.model.1.weight": i for i in range(len(TAP_CHANNELS))}
        if set(lin_keys) - set(heads):
            raise bad_input(heads_path, f"not LPIPS v0.1 VGG heads (need keys {sorted(lin_keys)})")
        try:
            self.net.load_state_dict(trunk, strict=True)
        except RuntimeError as exc:
            raise bad_input(vgg16_path, f"weight shapes do not match VGG16 ({str(exc).splitlines()[-1].strip()})")
        for key, i in lin_keys.items():
            if heads[key].numel() != TAP_CHANNELS[i]:
                raise bad_input(heads_path, f"{key} has {heads[key].numel()} values, expected {TAP_CHANNELS[i]}")
            self.lins[i].weight.copy_(heads[key].reshape(self.lins[i].weight.shape))
        self.weight_files = (vgg16_path, heads_path)
        return self


def _resolve(explicit: str | os.PathLike | None, env: str, filename: str, defaults: list[Path]) -> Path | None:
    """First existing candidate: explicit path (file or folder), the environment variable, the defaults."""
    candidates = [Path(p) for p in (explicit, os.environ.get(env)) if p] + defaults
    for c in candidates:
        path = c / filename if c.is_dir() else c
        if path.is_file():
            return path
    return None


def _lpips_package_dir() -> list[Path]:
    """The heads bundled with an installed ``lpips`` package (found without importing it), if any."""
    spec = importlib.util.find_spec("lpips")
    if spec is None or not spec.submodule_search_locations:
        return []
    return [Path(loc) / "weights" / "v0.1" for loc in spec.submodule_search_locations]


def find_lpips_weights(
    vgg16: str | os.PathLike | None = None, heads: str | os.PathLike | None = None
) -> tuple[Path, Path]:
    """Locate ``vgg16-397923af.pth`` and the LPIPS ``vgg.pth`` heads, or raise :class:`MissingWeightsError`.

    Search order, backbone: ``vgg16`` (file or folder), ``$TWOXPLAT_VGG16_WEIGHTS``, then
    ``torch.hub.get_dir()/checkpoints`` (``$TORCH_HOME/hub/checkpoints``, default ``~/.cache/torch``).
    Heads: ``heads`` (file or folder), ``$TWOXPLAT_LPIPS_WEIGHTS``, then an installed ``lpips`` package's data.
    """
    vgg_path = _resolve(vgg16, ENV_VGG16, VGG16_FILE, [Path(torch.hub.get_dir()) / "checkpoints"])
    heads_path = _resolve(heads, ENV_HEADS, HEADS_FILE, _lpips_package_dir())
    missing = []
    if vgg_path is None:
        missing.append(f"{VGG16_FILE} (pass --vgg-weights or put it in {Path(torch.hub.get_dir()) / 'checkpoints'})")
    if heads_path is None:
        missing.append(f"LPIPS v0.1 heads {HEADS_FILE} (pass --lpips-weights or set ${ENV_HEADS})")
    if missing:
        raise MissingWeightsError("LPIPS-VGG weights not found: " + "; ".join(missing))
    return vgg_path, heads_path


def _load_state(path: Path) -> dict[str, Tensor]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a bad input
        raise bad_input(path, f"cannot read the weights ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})")
    if not isinstance(state, dict):
        raise bad_input(path, "expected a state dict")
    return state


def load_lpips_vgg(
    vgg16: str | os.PathLike | None = None,
    heads: str | os.PathLike | None = None,
    device: torch.device | str = "cpu",
) -> LPIPSVGG:
    """Build LPIPS-VGG with real weights (see :func:`find_lpips_weights`); ``torch.load(weights_only=True)``."""
    vgg_path, heads_path = find_lpips_weights(vgg16, heads)
    model = LPIPSVGG().load_weights(_load_state(vgg_path), _load_state(heads_path), vgg_path, heads_path)
    return model.to(device)
