"""Training losses of joint 2Xplat fine-tuning (REFERENCE.md §5.1, conformance quirk 13).

* :func:`camera_losses` -- relative-pose translation (Huber, δ = 0.1) and rotation (clamped geodesic) over all
  ordered view pairs, and the focal-length MSE divided by a fixed 224; reproduces ``functions/camera_losses``.
* :func:`opacity_regularizer` -- mean view-dependent opacity seen from a random direction per Gaussian.
* :class:`VGGPerceptualLoss` -- the VGG-19 perceptual loss of the official code (Long-LRM/LVSM/CRN recipe), in plain
  torch. Its weights are not bundled: :func:`load_vgg19_features` reads them from a file (formats listed there).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from twoxplat.cameras import invert_se3
from twoxplat.errors import MissingWeightsError, bad_input
from twoxplat.sh import sh_basis

#: The intrinsics loss divides focal lengths by this constant whatever the resolution (quirk 13).
FOCAL_NORMALIZER = 224.0
#: acos is evaluated on the cosine clamped to ``[-1 + ε, 1 - ε]`` (so the rotation term never reaches 0).
ACOS_EPS = 1e-6


@dataclass(frozen=True)
class CameraLossWeights:
    """Weights of the camera terms (``train_update_dynamic.yaml``)."""

    translation: float = 10.0
    rotation: float = 0.1
    intrinsics: float = 0.5
    huber_delta: float = 0.1


# ------------------------------------------------------------------------------------------------ cameras
def ordered_pairs(num_views: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Indices ``(i, j)`` ``[N(N-1)]`` of all ordered pairs ``i != j`` (row-major over i, then j)."""
    i, j = torch.meshgrid(torch.arange(num_views, device=device), torch.arange(num_views, device=device),
                          indexing="ij")
    keep = i != j
    return i[keep], j[keep]


def relative_poses(c2w: Tensor) -> Tensor:
    """``T_ij = T_i⁻¹ · T_j`` ``[B, N(N-1), 4, 4]`` for camera-to-world ``[B, N, 4, 4]`` (analytic SE(3) inverse)."""
    i, j = ordered_pairs(c2w.shape[1], c2w.device)
    return invert_se3(c2w[:, i]) @ c2w[:, j]


def geodesic_angle(R_pred: Tensor, R_gt: Tensor) -> Tensor:
    """``acos(clamp((tr(R̂ᵀR) - 1)/2, -1+1e-6, 1-1e-6))`` in radians, ``[...]`` from ``[..., 3, 3]`` pairs."""
    cos = ((R_pred.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.acos(cos.clamp(-1.0 + ACOS_EPS, 1.0 - ACOS_EPS))


def camera_losses(pred_c2w: Tensor, gt_c2w: Tensor, pred_fxfycxcy: Tensor, gt_fxfycxcy: Tensor,
                  weights: CameraLossWeights = CameraLossWeights()) -> dict[str, Tensor]:
    """The camera part of the official objective.

    Args:
        pred_c2w, gt_c2w: ``[B, N, 4, 4]`` camera-to-world of all views (inputs and targets), each set normalised
            with its own input views (REFERENCE §2.6).
        pred_fxfycxcy, gt_fxfycxcy: ``[B, N, 4]`` pixels at the model resolution (only fx, fy are compared).
    Returns:
        ``translation`` (Huber mean over B × pairs × xyz), ``rotation`` (mean angle over B × pairs, radians),
        ``intrinsics`` (MSE of (fx, fy)/224) and ``total`` = weighted sum, all 0-d.
    """
    rel_pred, rel_gt = relative_poses(pred_c2w), relative_poses(gt_c2w)
    trans = F.huber_loss(rel_pred[..., :3, 3], rel_gt[..., :3, 3], delta=weights.huber_delta)
    rot = geodesic_angle(rel_pred[..., :3, :3], rel_gt[..., :3, :3]).mean()
    intr = F.mse_loss(pred_fxfycxcy[..., :2] / FOCAL_NORMALIZER, gt_fxfycxcy[..., :2] / FOCAL_NORMALIZER)
    total = weights.translation * trans + weights.rotation * rot + weights.intrinsics * intr
    return {"translation": trans, "rotation": rot, "intrinsics": intr, "total": total}


# ------------------------------------------------------------------------------------------------ opacity
def random_unit_vectors(shape: tuple[int, ...], generator: torch.Generator | None = None,
                        device: torch.device | str = "cpu") -> Tensor:
    """Directions ``[*shape, 3]`` uniform on the sphere (normalised Gaussian samples, drawn on the CPU so that a
    CPU generator gives the same values on every device)."""
    v = torch.randn(*shape, 3, generator=generator)
    return F.normalize(v, dim=-1).to(device)


def opacity_regularizer(opacity_sh: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Mean over Gaussians of ``σ(Σ_k a_k Y_k(r))`` with ``r`` a random unit direction per Gaussian.

    ``opacity_sh`` ``[B, N, M]`` holds the opacity-logit SH coefficients (bias included, ``M = (Lα+1)²``).
    """
    degree = int(round(opacity_sh.shape[-1] ** 0.5)) - 1
    dirs = random_unit_vectors(opacity_sh.shape[:-1], generator, opacity_sh.device).to(opacity_sh.dtype)
    return torch.sigmoid((sh_basis(dirs, degree) * opacity_sh).sum(-1)).mean()


# --------------------------------------------------------------------------------------------- perceptual
#: ``torchvision.models.vgg19().features`` indices of the 3x3 convolutions up to conv5_2 (ReLU after each).
VGG19_CONVS = {0: (3, 64), 2: (64, 64), 5: (64, 128), 7: (128, 128), 10: (128, 256), 12: (256, 256),
               14: (256, 256), 16: (256, 256), 19: (256, 512), 21: (512, 512), 23: (512, 512), 25: (512, 512),
               28: (512, 512), 30: (512, 512)}
VGG19_POOLS = (4, 9, 18, 27)
#: MatConvNet layer names of the same convolutions, in order.
MATCONVNET_CONVS = ("conv1_1", "conv1_2", "conv2_1", "conv2_2", "conv3_1", "conv3_2", "conv3_3", "conv3_4",
                    "conv4_1", "conv4_2", "conv4_3", "conv4_4", "conv5_1", "conv5_2")
#: Feature slices (relu1_2, relu2_2, relu3_2, relu4_2, relu5_2) and the factor applied to each block's L1 error.
PERCEPTUAL_SLICES = ((0, 4), (4, 9), (9, 14), (14, 23), (23, 32))
PERCEPTUAL_FACTORS = (1 / 2.6, 1 / 4.8, 1 / 3.7, 1 / 5.6, 10 / 1.5)
#: MatConvNet ImageNet mean (RGB, 0-255 scale), subtracted instead of the torchvision mean/std.
MATCONVNET_MEAN = (123.68, 116.779, 103.939)
#: Prefixes under which a state dict may hold the torchvision-layout ``features.*`` keys: bare, the official
#: loss module, and an unstripped 2Xplat/MVP training EMA.
VGG_PREFIXES = ("", "vgg.", "perceptual_loss_module.vgg.", "loss_computer.perceptual_loss_module.vgg.")
VGG_HINT = (
    "the VGG-19 perceptual loss needs ImageNet VGG-19 weights, which are not bundled: pass --vgg-weights PATH "
    "(torchvision vgg19 state dict, e.g. vgg19-dcbb9e9d.pth, or MatConvNet imagenet-vgg-verydeep-19.mat), "
    "or --perceptual-weight 0 to train without it"
)


def vgg19_features() -> nn.Sequential:
    """``vgg19().features[:32]`` with **average** pooling (the official loss swaps the max-pools)."""
    layers: list[nn.Module] = []
    for i in range(32):
        if i in VGG19_CONVS:
            layers.append(nn.Conv2d(*VGG19_CONVS[i], kernel_size=3, padding=1))
        elif i in VGG19_POOLS:
            layers.append(nn.AvgPool2d(2, 2))
        else:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _matconvnet_state(path: Path) -> dict[str, Tensor]:
    """``features.{i}.*`` tensors from MatConvNet's ``imagenet-vgg-verydeep-19.mat`` (a ``layers`` cell array of
    structs with ``name`` and ``weights`` = {W [kh, kw, in, out], b [out]}). Read with scipy.io.loadmat."""
    try:
        from scipy.io import loadmat
    except ImportError as err:
        raise bad_input(path, "reading a MatConvNet .mat file needs scipy (pip install scipy)") from err
    try:
        layers = loadmat(str(path), squeeze_me=True, struct_as_record=False)["layers"]
    except Exception as err:  # noqa: BLE001 - scipy raises many kinds on a wrong file
        raise bad_input(path, f"not a MatConvNet VGG .mat file ({type(err).__name__}: {err})") from err
    by_name = {str(layer.name): layer for layer in layers}
    state = {}
    for index, name in zip(VGG19_CONVS, MATCONVNET_CONVS):
        if name not in by_name:
            raise bad_input(path, f"no layer {name!r}: not the VGG-19 (verydeep-19) network")
        w, b = by_name[name].weights
        state[f"features.{index}.weight"] = torch.from_numpy(w.astype("float32")).permute(3, 2, 0, 1).contiguous()
        state[f"features.{index}.bias"] = torch.from_numpy(b.astype("float32")).reshape(-1)
    return state


def load_vgg19_features(path: str | os.PathLike) -> dict[str, Tensor]:
    """The convolution weights ``features.{i}.{weight,bias}`` (i in :data:`VGG19_CONVS`) from ``path``.

    Supported files:

    * torchvision layout (``.pth``/``.pt``/``.safetensors``): ``features.{i}.*`` keys, bare or under ``vgg.`` /
      ``loss_computer.perceptual_loss_module.vgg.`` (an unstripped official training EMA); the classifier and
      ``features.32``/``.34`` are ignored;
    * MatConvNet ``imagenet-vgg-verydeep-19.mat`` (needs scipy). The official loss uses these MatConvNet weights,
      whose input convention (RGB x·255 minus :data:`MATCONVNET_MEAN`) :class:`VGGPerceptualLoss` applies. The
      torchvision weights expect another normalisation, so they give a different (still valid) perceptual loss.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingWeightsError(f"{path}: VGG-19 weights not found; {VGG_HINT}")
    if path.suffix == ".mat":
        return _matconvnet_state(path)
    from twoxplat.experts.checkpoints import read_state_dict, select_prefix

    state = read_state_dict(path)
    for prefix in VGG_PREFIXES:
        sub = select_prefix(state, prefix + "features.")
        if all(f"{i}.weight" in sub and f"{i}.bias" in sub for i in VGG19_CONVS):
            return {f"features.{i}.{p}": sub[f"{i}.{p}"].float() for i in VGG19_CONVS for p in ("weight", "bias")}
    raise bad_input(path, "no VGG-19 'features.N.weight' tensors (torchvision layout) in this file")


class VGGPerceptualLoss(nn.Module):
    """The official perceptual loss (not LPIPS), for images ``[N, 3, H, W]`` RGB in ``[0, 1]``.

    Both images become ``255·x - mean``; the loss is ``(|Δpixels| + Σ_k f_k·|Δfeatures_k|) / 255`` with mean
    absolute errors, blocks relu1_2 ... relu5_2 of VGG-19 (average pooling) and factors
    :data:`PERCEPTUAL_FACTORS`. The network is frozen and always in eval mode; gradients flow to the images.
    """

    def __init__(self, weights: dict[str, Tensor] | None = None) -> None:
        super().__init__()
        self.features = vgg19_features()
        if weights is not None:
            self.features.load_state_dict({k.removeprefix("features."): v for k, v in weights.items()})
        self.requires_grad_(False)
        self.register_buffer("mean", torch.tensor(MATCONVNET_MEAN).reshape(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "VGGPerceptualLoss":
        return cls(load_vgg19_features(path))

    def train(self, mode: bool = True) -> "VGGPerceptualLoss":
        return super().train(False)

    def _blocks(self, images: Tensor) -> list[Tensor]:
        """``[255·x − mean, relu1_2, relu2_2, relu3_2, relu4_2, relu5_2]`` of ``[N, 3, H, W]`` images."""
        x = images.float() * 255.0 - self.mean
        out = [x]
        for start, end in PERCEPTUAL_SLICES:
            x = self.features[start:end](x)
            out.append(x)
        return out

    def forward(self, pred: Tensor, target: Tensor) -> Tensor:
        with torch.no_grad():  # the targets need no graph: half the saved activations
            reference = self._blocks(target)
        loss = 0.0
        for factor, a, b in zip((1.0,) + PERCEPTUAL_FACTORS, self._blocks(pred), reference):
            loss = loss + factor * (a - b).abs().mean()
        return loss / 255.0
